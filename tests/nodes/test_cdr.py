"""
The nodes' CDR codec (``insar_metrology.nodes.cdr`` and the ``*_cdr`` / ``cdr_to_*`` functions of
``nodes.convert``) against rclpy's own serialiser (Fast CDR): the bytes the nodes publish are the
bytes rclpy would publish, what rclpy serialises decodes to the same fields, other encodings go
through rclpy's deserialiser, and malformed payloads are rejected by their field.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

pytest.importorskip('geometry_msgs')

from geometry_msgs.msg import PointStamped, PoseStamped, PoseWithCovarianceStamped  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402

from insar_metrology.core.estimator import BaselineOutput  # noqa: E402
from insar_metrology.core.frames import dcm_from_quat, dcm_from_rotvec  # noqa: E402
from insar_metrology.nodes import cdr  # noqa: E402
from insar_metrology.nodes.convert import (  # noqa: E402
    FRAME_ATT,
    FRAME_EDM,
    FRAME_ICS,
    MeasurementError,
    baseline_cdr,
    baseline_covariance,
    baseline_to_msg,
    cdr_to_point,
    cdr_to_pose,
    msg_to_pose,
    point_cdr,
    point_msg,
    point_to_array,
    pose_cdr,
    pose_to_msg,
)

# frame_id lengths 0..9 and multi-byte UTF-8: every padding 0..7 before the float64 block
FRAMES = ['', 'a', 'ab', 'abc', 'att', 'abcde', 'abcdef', 'abcdefg', 'abcdefgh', 'abcdefghi', 'ünï']
STAMPS = [1, 999_999_999, 1_000_000_000, 1_700_000_000_123_456_789, (2**31 - 1) * 1_000_000_000 + 999_999_999]


def _msg(kind: str, t_ns: int, frame: str, v: np.ndarray):
    """The rclpy message with header (t_ns, frame) and the layout's float64 ``v``, field by field."""
    msg = {'point': PointStamped, 'pose': PoseStamped, 'pwcs': PoseWithCovarianceStamped}[kind]()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t_ns, 1_000_000_000)
    msg.header.frame_id = frame
    if kind == 'point':
        msg.point.x, msg.point.y, msg.point.z = (float(x) for x in v)
        return msg
    pose = msg.pose if kind == 'pose' else msg.pose.pose
    pose.position.x, pose.position.y, pose.position.z = (float(x) for x in v[:3])
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (float(x) for x in v[3:7])
    if kind == 'pwcs':
        msg.pose.covariance = v[7:]
    return msg


def _values(kind: str, msg) -> list[float]:
    if kind == 'point':
        return [msg.point.x, msg.point.y, msg.point.z]
    pose = msg.pose if kind == 'pose' else msg.pose.pose
    p, o = pose.position, pose.orientation
    out = [p.x, p.y, p.z, o.x, o.y, o.z, o.w]
    return out + (list(msg.pose.covariance) if kind == 'pwcs' else [])


LAYOUTS = {'point': (cdr.POINT_STAMPED, PointStamped), 'pose': (cdr.POSE_STAMPED, PoseStamped),
           'pwcs': (cdr.POSE_WITH_COVARIANCE_STAMPED, PoseWithCovarianceStamped)}


@pytest.mark.parametrize('kind', sorted(LAYOUTS))
def test_encode_is_what_rclpy_deserialises_and_decode_reads_what_rclpy_serialises(kind):
    layout, msg_type = LAYOUTS[kind]
    rng = np.random.default_rng(3)
    for frame in FRAMES:
        for t_ns in STAMPS:
            v = rng.standard_normal(layout.n) * 10.0 ** rng.integers(-9, 9, layout.n)
            ours = layout.encode(t_ns, frame, v)
            theirs = serialize_message(_msg(kind, t_ns, frame, v))
            # same size; rclpy reads our bytes back to the same message ...
            assert len(ours) == len(theirs), (frame, t_ns)
            back = deserialize_message(ours, msg_type)
            assert (back.header.stamp.sec * 1_000_000_000 + back.header.stamp.nanosec, back.header.frame_id) == (t_ns, frame)
            assert _values(kind, back) == list(v)
            # ... and we read rclpy's bytes to the same fields, bit for bit
            t_back, frame_back, v_back = layout.decode(theirs)
            assert (t_back, frame_back) == (t_ns, frame)
            assert list(v_back) == list(v)


@pytest.mark.parametrize('kind', sorted(LAYOUTS))
@pytest.mark.parametrize('frame', [FRAME_ATT, FRAME_EDM, FRAME_ICS])
def test_the_graphs_frames_encode_byte_for_byte_as_rclpy(kind, frame):
    """Three-letter frames leave no padding (Fast CDR leaves padding bytes unset): every byte equal."""
    layout, _ = LAYOUTS[kind]
    v = np.random.default_rng(4).standard_normal(layout.n)
    assert layout.encode(STAMPS[3], frame, v) == serialize_message(_msg(kind, STAMPS[3], frame, v))


def test_big_endian_payload_is_decoded():
    """A CDR_BE payload written by hand from the XCDR1 rules (alignment from the body start)."""
    frame = b'edm\x00'
    body = struct.pack('>iII4s', 12, 345, len(frame), frame) + struct.pack('>3d', 1.5, -2.25, 60.125)
    t_ns, frame_id, v = cdr.POINT_STAMPED.decode(b'\x00\x00\x00\x00' + body)
    assert (t_ns, frame_id, v) == (12_000_000_345, 'edm', (1.5, -2.25, 60.125))
    # a 1-character frame ('e' + NUL ends at body offset 14): 2 padding bytes to offset 16
    body = struct.pack('>iII2s2x', 1, 2, 2, b'e\x00') + struct.pack('>3d', 1.0, 2.0, 3.0)
    assert cdr.POINT_STAMPED.decode(b'\x00\x00\x00\x00' + body) == (1_000_000_002, 'e', (1.0, 2.0, 3.0))


def test_other_encapsulations_go_through_rclpy():
    """XCDR2 little-endian (0x0007) is not ours to decode: None, and cdr_to_point uses rclpy's."""
    plain = serialize_message(point_msg((1e-3, -0.5, 2e-3), STAMPS[3], FRAME_ATT))
    xcdr2 = b'\x00\x07' + plain[2:]         # the same body is valid XCDR2 here (no 8-byte alignment gap)
    assert cdr.POINT_STAMPED.decode(xcdr2) is None
    t_ns, p = cdr_to_point(xcdr2, FRAME_ATT, 'camera/led1')
    assert t_ns == STAMPS[3] and list(p) == [1e-3, -0.5, 2e-3]
    with pytest.raises(MeasurementError, match=r'^camera/led1: cannot deserialise geometry_msgs/msg/PointStamped '
                                               r'\(12340000 encapsulation\)'):
        cdr_to_point(b'\x12\x34' + plain[2:], FRAME_ATT, 'camera/led1')


def test_malformed_payloads_are_rejected_by_what_is_wrong():
    good = point_cdr((0.0, -0.5, 0.0), STAMPS[3], FRAME_ATT)
    with pytest.raises(MeasurementError, match=r'^camera/led2: geometry_msgs/msg/PointStamped: 10 bytes, '
                                               r'too short for a header$'):
        cdr_to_point(good[:10], FRAME_ATT, 'camera/led2')
    with pytest.raises(MeasurementError, match=r'^camera/led2: geometry_msgs/msg/PointStamped: 43 bytes, too '
                                               r'short for a header.frame_id of 4 bytes and 3 float64$'):
        cdr_to_point(good[:-1], FRAME_ATT, 'camera/led2')
    unterminated = good[:19] + b'x' + good[20:]
    with pytest.raises(MeasurementError, match=r'header.frame_id is not NUL-terminated'):
        cdr_to_point(unterminated, FRAME_ATT, 'camera/led2')
    bad_utf8 = good[:16] + b'\xff\xfe\x00\x00' + good[20:]
    bad_utf8 = bad_utf8[:12] + struct.pack('<I', 3) + bad_utf8[16:]
    with pytest.raises(MeasurementError, match=r'header.frame_id is not UTF-8'):
        cdr_to_point(bad_utf8, FRAME_ATT, 'camera/led2')
    with pytest.raises(cdr.CdrError, match=r'header.stamp.sec 2147483648 does not fit int32'):
        cdr.POINT_STAMPED.encode(2**31 * 1_000_000_000, FRAME_ATT, (0.0, 0.0, 0.0))
    with pytest.raises(cdr.CdrError, match=r'expected 3 float values'):
        cdr.POINT_STAMPED.encode(1, FRAME_ATT, (0.0, 0.0))


@pytest.mark.parametrize('bad, message', [
    (dict(xyz=(math.nan, -0.5, 0.0)), r"^camera/led1\.point\.x is not finite \(nan\)$"),
    (dict(frame='edm'), r"^camera/led1: header\.frame_id is 'edm', expected 'att'$"),
    (dict(t_ns=0), r'^camera/led1: header\.stamp is zero$'),
])
def test_point_checks_on_bytes_are_those_on_messages(bad, message):
    args = dict(xyz=(0.0, -0.5, 0.0), t_ns=STAMPS[3], frame=FRAME_ATT) | bad
    for convert in (lambda: point_to_array(point_msg(args['xyz'], args['t_ns'], args['frame']), FRAME_ATT, 'camera/led1'),
                    lambda: cdr_to_point(point_cdr(args['xyz'], args['t_ns'], args['frame']), FRAME_ATT, 'camera/led1')):
        with pytest.raises(MeasurementError, match=message):
            convert()


def test_pose_bytes_round_trip_like_the_message():
    rng = np.random.default_rng(5)
    for _ in range(20):
        m = rng.standard_normal(3) * 30.0
        q = rng.standard_normal(4)
        M = dcm_from_quat(q / np.linalg.norm(q)).T
        t_ns = int(rng.integers(1, 2**31 * 1_000_000_000))
        assert pose_cdr(m, M, t_ns) == serialize_message(pose_to_msg(m, M, t_ns))
        t_b, m_b, M_b = cdr_to_pose(pose_cdr(m, M, t_ns), 'truth pose')
        t_o, m_o, M_o = msg_to_pose(pose_to_msg(m, M, t_ns), 'truth pose')
        assert t_b == t_o == t_ns
        np.testing.assert_array_equal(m_b, m_o)
        np.testing.assert_array_equal(M_b, M_o)
    with pytest.raises(MeasurementError, match=r'^truth pose\.pose\.orientation is not a unit quaternion'):
        cdr_to_pose(cdr.POSE_STAMPED.encode(1, FRAME_ICS, (0, 0, 0, 0, 0, 0, 2.0)), 'truth pose')


def test_baseline_bytes_are_the_baseline_message():
    rng = np.random.default_rng(6)
    A = rng.standard_normal((6, 6))
    M = dcm_from_rotvec(np.array([0.1, -0.2, 0.3]))
    out = BaselineOutput(t=1.0, error=np.zeros(6), error_cov=A @ A.T, m=np.array([0.1, 60.0, -0.2]), M=M,
                         length_m=60.0, sigma_length_m=0.0, angle_rad=0.0, sigma_angle_rad=0.0)
    cov = baseline_covariance(out)
    assert baseline_cdr(out, STAMPS[3], cov) == serialize_message(baseline_to_msg(out, STAMPS[3]))
