"""
The offline decoding path without ROS: rosbags' type store (``bag.decode``) and the checks of
``core.messages`` on its dataclasses.  Two implementations agree: the nodes' CDR codec and rclpy's
serialiser write the bytes, rosbags reads them, and the conversions give the same numbers as on
rclpy's own message objects; bad input fails by topic, type and field.  Only the rclpy agreement
test needs ROS.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from insar_metrology.bag import BagError, SegmentedBagWriter, TopicSpec, TypeResolver
from insar_metrology.bag.decode import decode_message
from insar_metrology.bag.read import BagMessage
from insar_metrology.core.estimator import BaselineOutput
from insar_metrology.core.frames import dcm_from_rotvec, quat_from_dcm
from insar_metrology.core.messages import (
    FRAME_ATT,
    FRAME_ICS,
    MeasurementError,
    baseline_covariance,
    baseline_from_values,
    baseline_values,
    msg_to_baseline,
    msg_to_pose,
    point_to_array,
)
from insar_metrology.nodes import cdr
from insar_metrology.offline.replay import RecordingError, load_recording

STORE = get_typestore(Stores.ROS2_JAZZY)
T = STORE.types
POINT = 'geometry_msgs/msg/PointStamped'
POSE = 'geometry_msgs/msg/PoseStamped'
BASELINE = 'geometry_msgs/msg/PoseWithCovarianceStamped'
DIAG = 'diagnostic_msgs/msg/DiagnosticArray'
T_NS = 1_700_000_123_456_789_012


def _output(seed: int = 13) -> BaselineOutput:
    """A seeded estimator output: a turned OCS, an SPD error covariance."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(6, 6)) * 1e-4
    M = dcm_from_rotvec(rng.normal(size=3) * 1e-3)
    m = np.array([0.0, 60.0, 0.0]) + rng.normal(size=3) * 1e-3
    return BaselineOutput(t=1.0, error=np.zeros(6), error_cov=A @ A.T + 1e-12 * np.eye(6), m=m, M=M,
                          length_m=float(np.linalg.norm(m)), sigma_length_m=0.0, angle_rad=0.0,
                          sigma_angle_rad=0.0)


def _header(t_ns: int, frame: str):
    return T['std_msgs/msg/Header'](T['builtin_interfaces/msg/Time'](t_ns // 10**9, t_ns % 10**9), frame)


def _point(t_ns: int, frame: str, xyz) -> object:
    return T[POINT](_header(t_ns, frame), T['geometry_msgs/msg/Point'](*map(float, xyz)))


def _bag_message(topic: str, msgtype: str, data: bytes, stamp_ns: int = 5) -> BagMessage:
    return BagMessage(topic, msgtype, stamp_ns, bytes(data))


# ---------------------------------------------------------------------------- codec bytes
def test_rosbags_reads_the_bytes_the_nodes_publish():
    """The nodes' codec writes, rosbags reads: the same stamp, frame and float64, bit for bit."""
    xyz = (0.0123456789, -0.5, 3.25e-4)
    msg = decode_message(_bag_message('/camera/led1', POINT, cdr.POINT_STAMPED.encode(T_NS, FRAME_ATT, xyz)))
    assert point_to_array(msg, FRAME_ATT, 'led1')[0] == T_NS
    assert tuple(point_to_array(msg, FRAME_ATT, 'led1')[1]) == xyz
    out = _output()
    values = baseline_values(out, baseline_covariance(out))
    data = cdr.POSE_WITH_COVARIANCE_STAMPED.encode(T_NS, FRAME_ICS, values)
    got = msg_to_baseline(decode_message(_bag_message('/baseline', BASELINE, data)))
    want = baseline_from_values(T_NS, values)
    assert got[0] == want[0] == T_NS
    for a, b in zip(got[1:], want[1:]):
        assert np.array_equal(a, b)
    assert np.array_equal(got[3], baseline_covariance(out))        # the published covariance, exact
    assert np.abs(got[2] - out.M).max() < 1e-15                     # M through its quaternion


def test_big_endian_cdr_decodes_to_the_same_numbers():
    pose = T[POSE](_header(T_NS, FRAME_ICS),
                   T['geometry_msgs/msg/Pose'](T['geometry_msgs/msg/Point'](0.1, 60.0, -0.2),
                                               T['geometry_msgs/msg/Quaternion'](*quat_from_dcm(_output().M.T))))
    le = bytes(STORE.serialize_cdr(pose, POSE, little_endian=True))
    be = bytes(STORE.serialize_cdr(pose, POSE, little_endian=False))
    assert le[:2] == b'\x00\x01' and be[:2] == b'\x00\x00' and le != be
    a = msg_to_pose(decode_message(_bag_message('/truth/outboard_pose', POSE, le)))
    b = msg_to_pose(decode_message(_bag_message('/truth/outboard_pose', POSE, be)))
    assert a[0] == b[0] == T_NS
    assert np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2])


def test_diagnostics_decode_with_their_key_values():
    status = T['diagnostic_msgs/msg/DiagnosticStatus'](
        level=0, name='estimator', message='OK', hardware_id='mast',
        values=[T['diagnostic_msgs/msg/KeyValue']('nis_camera', '5.25'),
                T['diagnostic_msgs/msg/KeyValue']('stamp_ns', str(T_NS))])
    data = STORE.serialize_cdr(T[DIAG](_header(T_NS, ''), [status]), DIAG)
    msg = decode_message(_bag_message('/diagnostics', DIAG, data))
    assert [{kv.key: kv.value for kv in st.values} for st in msg.status] == [
        {'nis_camera': '5.25', 'stamp_ns': str(T_NS)}]


# ---------------------------------------------------------------------------- the checks
@pytest.mark.parametrize('msg, error', [
    (_point(T_NS, 'edm', (0.0, -0.5, 0.0)), "led1: header.frame_id is 'edm', expected 'att'"),
    (_point(0, FRAME_ATT, (0.0, -0.5, 0.0)), 'led1: header.stamp is zero'),
    (_point(T_NS, FRAME_ATT, (0.0, math.nan, 0.0)), 'led1.point.y is not finite (nan)'),
])
def test_the_checks_reject_rosbags_messages_by_field(msg, error):
    with pytest.raises(MeasurementError) as err:
        point_to_array(msg, FRAME_ATT, 'led1')
    assert str(err.value) == error


def test_a_pose_with_a_non_unit_quaternion_is_rejected():
    pose = T[POSE](_header(T_NS, FRAME_ICS),
                   T['geometry_msgs/msg/Pose'](T['geometry_msgs/msg/Point'](0.0, 60.0, 0.0),
                                               T['geometry_msgs/msg/Quaternion'](0.0, 0.0, 0.0, 2.0)))
    with pytest.raises(MeasurementError) as err:
        msg_to_pose(pose, '/truth/outboard_pose')
    assert str(err.value) == '/truth/outboard_pose.pose.orientation is not a unit quaternion (norm 2.0)'


# ---------------------------------------------------------------------------- decode errors
def test_decode_errors_name_the_topic_and_the_type():
    with pytest.raises(BagError) as err:
        decode_message(_bag_message('/x', 'my_pkg/msg/Thing', b'\x00\x01\x00\x00'))
    assert str(err.value) == ("/x: message type 'my_pkg/msg/Thing' is not one of the ROS 2 Jazzy "
                              'types rosbags knows; cannot decode it')
    good = cdr.POINT_STAMPED.encode(T_NS, FRAME_ATT, (0.0, -0.5, 0.0))
    with pytest.raises(BagError) as err:                          # XCDR2 (PLAIN_CDR2 LE) header
        decode_message(_bag_message('/camera/led1', POINT, b'\x00\x07' + good[2:], stamp_ns=42))
    assert str(err.value).startswith('/camera/led1: cannot decode the geometry_msgs/msg/PointStamped '
                                     'received at 42 ns (00070000 encapsulation): ')
    with pytest.raises(BagError, match=r'^/camera/led1: cannot decode the geometry_msgs/msg/PointStamped'):
        decode_message(_bag_message('/camera/led1', POINT, good[:20]))             # truncated


# ---------------------------------------------------------------------------- load_recording
def _write_bag(path, topics: list[tuple[str, str, bytes]]):
    resolver = TypeResolver()
    with SegmentedBagWriter(path) as writer:
        for i, (topic, msgtype, data) in enumerate(topics):
            definition, _ = resolver.resolve(msgtype)
            handle = writer.add_topic(TopicSpec(topic, msgtype, definition.msgdef, definition.rihs01))
            writer.write(handle, T_NS + i, data)
    return path


def test_a_topic_of_another_type_than_the_contract_is_refused(tmp_path):
    pose = STORE.serialize_cdr(T[POSE](_header(T_NS, FRAME_ICS), T['geometry_msgs/msg/Pose'](
        T['geometry_msgs/msg/Point'](0.0, 60.0, 0.0), T['geometry_msgs/msg/Quaternion'](0., 0., 0., 1.))), POSE)
    bag = _write_bag(tmp_path / 'bag', [('/baseline', POSE, bytes(pose))])
    with pytest.raises(RecordingError) as err:
        load_recording(bag)
    assert str(err.value) == (f'{bag}: /baseline was recorded as geometry_msgs/msg/PoseStamped, the '
                              'contract (msgs_spec/topics.yaml) says '
                              'geometry_msgs/msg/PoseWithCovarianceStamped')


def test_an_undecodable_message_names_the_bag_and_the_topic(tmp_path):
    bag = _write_bag(tmp_path / 'bag', [('/baseline', BASELINE, b'\x00\x01\x00\x00\x01\x02')])
    with pytest.raises(RecordingError) as err:
        load_recording(bag)
    assert str(err.value).startswith(f'{bag}: /baseline: cannot decode the '
                                     'geometry_msgs/msg/PoseWithCovarianceStamped received at ')


def test_a_recording_decodes_without_rclpy_objects(tmp_path):
    """A bag written without ROS (codec bytes) loads: estimates, truth and sensors as numbers."""
    out = _output()
    values = baseline_values(out, baseline_covariance(out))
    pose = cdr.POSE_STAMPED.encode(T_NS, FRAME_ICS, (*out.m, *quat_from_dcm(out.M.T)))
    bag = _write_bag(tmp_path / 'bag', [
        ('/baseline', BASELINE, cdr.POSE_WITH_COVARIANCE_STAMPED.encode(T_NS, FRAME_ICS, values)),
        ('/truth/outboard_pose', POSE, pose),
        ('/camera/led1', POINT, cdr.POINT_STAMPED.encode(T_NS, FRAME_ATT, (1e-3, -0.5, 2e-3)))])
    rec = load_recording(bag)
    assert rec.namespace == '' and set(rec.estimates) == set(rec.truth) == {T_NS}
    assert np.array_equal(rec.estimates[T_NS][2], baseline_covariance(out))
    assert np.array_equal(rec.truth[T_NS][0], out.m)
    ((kind, j, receive_ns, msg),) = rec.sensors
    assert (kind, j, receive_ns) == ('led', 0, T_NS + 2)
    assert type(msg).__module__.startswith('rosbags')                # a rosbags dataclass, no rclpy
    assert rec.counts == {'/baseline': 1, '/truth/outboard_pose': 1, '/camera/led1': 1}


# ---------------------------------------------------------------------------- vs rclpy
def test_rosbags_and_rclpy_give_the_same_numbers():
    """rclpy serialises its own messages; rosbags' objects convert exactly like rclpy's."""
    pytest.importorskip('rclpy')
    from rclpy.serialization import serialize_message

    from insar_metrology.nodes.convert import baseline_to_msg, point_msg, pose_to_msg

    out = _output(7)
    cases = [
        (POINT, point_msg((1.5e-3, -0.5, -2.5e-3), T_NS, FRAME_ATT),
         lambda msg: point_to_array(msg, FRAME_ATT, 'led1')),
        (POSE, pose_to_msg(out.m, out.M, T_NS), msg_to_pose),
        (BASELINE, baseline_to_msg(out, T_NS), msg_to_baseline),
    ]
    for msgtype, ros_msg, convert in cases:
        decoded = decode_message(_bag_message('/t', msgtype, serialize_message(ros_msg)))
        a, b = convert(ros_msg), convert(decoded)
        assert a[0] == b[0] == T_NS, msgtype
        for x, y in zip(a[1:], b[1:]):
            assert np.array_equal(x, y), msgtype
