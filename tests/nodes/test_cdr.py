"""
The nodes' CDR codec (``insar_metrology.nodes.cdr`` and the ``*_cdr`` / ``cdr_to_*`` functions of
``nodes.convert``) against rclpy's own serialiser (Fast CDR): the bytes the nodes publish are the
bytes rclpy would publish, what rclpy serialises decodes to the same fields, other encodings go
through rclpy's deserialiser, and malformed payloads are rejected by their field.  The same for
``diagnostic_msgs/DiagnosticArray`` (``cdr.encode_diagnostic_array`` / ``decode_diagnostic_array``),
checked against rclpy and against a slow reference serialiser written here from the XCDR1 rules.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

pytest.importorskip('geometry_msgs')

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from geometry_msgs.msg import PointStamped, PoseStamped, PoseWithCovarianceStamped  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from sensor_msgs.msg import Imu  # noqa: E402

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
    msg = {'point': PointStamped, 'pose': PoseStamped, 'pwcs': PoseWithCovarianceStamped, 'imu': Imu}[kind]()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t_ns, 1_000_000_000)
    msg.header.frame_id = frame
    if kind == 'imu':
        o, w, a = msg.orientation, msg.angular_velocity, msg.linear_acceleration
        o.x, o.y, o.z, o.w = (float(x) for x in v[:4])
        msg.orientation_covariance = v[4:13]
        w.x, w.y, w.z = (float(x) for x in v[13:16])
        msg.angular_velocity_covariance = v[16:25]
        a.x, a.y, a.z = (float(x) for x in v[25:28])
        msg.linear_acceleration_covariance = v[28:37]
        return msg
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
    if kind == 'imu':
        o, w, a = msg.orientation, msg.angular_velocity, msg.linear_acceleration
        return [o.x, o.y, o.z, o.w, *msg.orientation_covariance, w.x, w.y, w.z, *msg.angular_velocity_covariance,
                a.x, a.y, a.z, *msg.linear_acceleration_covariance]
    if kind == 'point':
        return [msg.point.x, msg.point.y, msg.point.z]
    pose = msg.pose if kind == 'pose' else msg.pose.pose
    p, o = pose.position, pose.orientation
    out = [p.x, p.y, p.z, o.x, o.y, o.z, o.w]
    return out + (list(msg.pose.covariance) if kind == 'pwcs' else [])


LAYOUTS = {'point': (cdr.POINT_STAMPED, PointStamped), 'pose': (cdr.POSE_STAMPED, PoseStamped),
           'pwcs': (cdr.POSE_WITH_COVARIANCE_STAMPED, PoseWithCovarianceStamped), 'imu': (cdr.IMU, Imu)}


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



# --- diagnostic_msgs/msg/DiagnosticArray ---------------------------------------------------------

# strings of 0..9 bytes (every padding after a string, every misalignment of the next level octet),
# multi-byte UTF-8 ('σ' 2 bytes, '″' 3 bytes, '🛰' 4 bytes)
TEXTS = ['', 'a', 'ab', 'abc', 'abcd', 'abcde', 'abcdef', 'abcdefg', 'abcdefgh', 'abcdefghi', 'σ_L', '″', 'σ″🛰x']
DIAG_STAMPS = [0, 1, -1, 999_999_999, STAMPS[3], (2**31 - 1) * 1_000_000_000 + 999_999_999, -2**31 * 1_000_000_000]


def _diag_msg(t_ns: int, frame: str, statuses) -> DiagnosticArray:
    msg = DiagnosticArray()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t_ns, 1_000_000_000)
    msg.header.frame_id = frame
    msg.status = [DiagnosticStatus(level=bytes((level,)), name=name, message=message, hardware_id=hw,
                                   values=[KeyValue(key=k, value=v) for k, v in values])
                  for level, name, message, hw, values in statuses]
    return msg


def _diag_fields(msg: DiagnosticArray):
    """``(t_ns, frame_id, statuses)`` of an rclpy message, in the decoder's form."""
    return (msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec, msg.header.frame_id,
            [(s.level[0], s.name, s.message, s.hardware_id, [(kv.key, kv.value) for kv in s.values])
             for s in msg.status])


def _reference(t_ns: int, frame: str, statuses, order: str = '<') -> tuple[bytes, set[int]]:
    """
    The CDR payload written field by field from the XCDR1 rules (slow and plain), and the offsets
    of its padding bytes (zero here; Fast CDR leaves them unset, so rclpy's are compared elsewhere).
    """
    out, padding = bytearray(b'\x00\x01\x00\x00' if order == '<' else b'\x00\x00\x00\x00'), set()

    def align4():
        while (len(out) - 4) % 4:
            padding.add(len(out))
            out.append(0)

    def u32(x):
        align4()
        out.extend(struct.pack(order + 'I', x))

    def string(s):
        raw = s.encode('utf-8') + b'\x00'
        u32(len(raw))
        out.extend(raw)

    sec, nanosec = divmod(t_ns, 1_000_000_000)
    out.extend(struct.pack(order + 'iI', sec, nanosec))
    string(frame)
    u32(len(statuses))
    for level, name, message, hw, values in statuses:
        out.append(level)                   # octet: no alignment
        for s in (name, message, hw):
            string(s)
        u32(len(values))
        for k, v in values:
            string(k)
            string(v)
    return bytes(out), padding


def _random_statuses(rng: np.random.Generator, n_max: int = 3, pairs_max: int = 6):
    def text():
        return TEXTS[rng.integers(len(TEXTS))] if rng.random() < 0.7 else ''.join(
            rng.choice(list('xyz_019σ″🛰'), rng.integers(0, 12)))
    return [(int(rng.choice([0, 1, 2, 3, 255])), text(), text(), text(),
             [(text(), text()) for _ in range(rng.integers(0, pairs_max + 1))]) for _ in range(rng.integers(0, n_max + 1))]


def _assert_cdr_equal(ours: bytes, theirs: bytes, padding: set[int]) -> None:
    """Every byte equal but the padding, which is zero in ours (Fast CDR's is whatever was in its buffer)."""
    assert len(ours) == len(theirs)
    for at in range(len(ours)):
        if at in padding:
            assert ours[at] == 0, at
        else:
            assert ours[at] == theirs[at], (at, ours[max(0, at - 8):at + 8], theirs[max(0, at - 8):at + 8])


DIAG_CASES = [
    ('empty status list', 0, '', []),
    ('one status, no values', STAMPS[3], 'att', [(0, 'mast', 'OK', 'edm', [])]),
    ('two statuses, several values', STAMPS[2], 'ics', [
        (1, 'insar_metrology/baseline', 'sigma_L above bound', 'mast',
         [('σ_L [m]', '1.2e-05'), ('bound ″', '3'), ('', ''), ('n', '7')]),
        (2, 'camera/led1', 'no frame for 0.5 s', '', [('age [s]', '0.5'), ('stale', 'true')])]),
    ('every string length in every field', DIAG_STAMPS[-2], 'abcde', [
        (i % 4, a, TEXTS[(i + 3) % len(TEXTS)], TEXTS[(i + 5) % len(TEXTS)],
         [(b, TEXTS[(j + i) % len(TEXTS)]) for j, b in enumerate(TEXTS[:i])]) for i, a in enumerate(TEXTS)]),
    ('one status of 50 pairs', STAMPS[3], 'ics', [
        (3, 'estimator', 'stale', 'hw', [(f'key_{j}_σ', f'{j * 0.123:.6g}') for j in range(50)])]),
]


@pytest.mark.parametrize('case', DIAG_CASES, ids=[c[0] for c in DIAG_CASES])
def test_diagnostic_array_is_rclpys_bytes_and_reads_rclpys_bytes(case):
    _, t_ns, frame, statuses = case
    for t in [t_ns, *DIAG_STAMPS]:
        ours = cdr.encode_diagnostic_array(t, frame, statuses)
        msg = _diag_msg(t, frame, statuses)
        theirs = serialize_message(msg)
        reference, padding = _reference(t, frame, statuses)
        assert ours == reference
        _assert_cdr_equal(ours, theirs, padding)
        fields = (t, frame, [(lv, n, m, h, list(v)) for lv, n, m, h, v in statuses])
        assert _diag_fields(msg) == fields
        assert cdr.decode_diagnostic_array(theirs) == fields
        assert cdr.decode_diagnostic_array(ours) == fields
        assert _diag_fields(deserialize_message(ours, DiagnosticArray)) == fields


def test_diagnostic_array_random_messages_against_rclpy():
    rng = np.random.default_rng(11)
    for _ in range(300):
        t_ns = int(rng.integers(-2**31, 2**31)) * 1_000_000_000 + int(rng.integers(0, 1_000_000_000))
        frame = TEXTS[rng.integers(len(TEXTS))]
        statuses = _random_statuses(rng)
        ours = cdr.encode_diagnostic_array(t_ns, frame, statuses)
        reference, padding = _reference(t_ns, frame, statuses)
        assert ours == reference
        msg = _diag_msg(t_ns, frame, statuses)
        theirs = serialize_message(msg)
        _assert_cdr_equal(ours, theirs, padding)
        fields = _diag_fields(msg)
        assert cdr.decode_diagnostic_array(theirs) == fields == _diag_fields(deserialize_message(ours, DiagnosticArray))
        assert cdr.decode_diagnostic_array(memoryview(ours)) == fields
        assert cdr.decode_diagnostic_array(ours + b'\x00\x00\x00') == fields      # payload padded by rmw: ignored


def test_diagnostic_array_big_endian_is_decoded_and_xcdr2_is_not_ours():
    rng = np.random.default_rng(12)
    for _ in range(100):
        t_ns = int(rng.integers(-2**31, 2**31)) * 1_000_000_000 + int(rng.integers(0, 1_000_000_000))
        frame, statuses = TEXTS[rng.integers(len(TEXTS))], _random_statuses(rng)
        big, _ = _reference(t_ns, frame, statuses, '>')
        assert cdr.decode_diagnostic_array(big) == (t_ns, frame, [(*s[:4], list(s[4])) for s in statuses])
    plain = cdr.encode_diagnostic_array(1, 'a', [])
    for kind in (b'\x00\x07', b'\x00\x03', b'\x12\x34'):    # XCDR2 LE, PL_CDR_LE, nonsense: rclpy's to read
        assert cdr.decode_diagnostic_array(kind + plain[2:]) is None


def test_diagnostic_array_levels_and_encode_errors_name_the_field():
    for level, given in [(0, 0), (1, DiagnosticStatus.WARN), (2, np.uint8(2)), (3, 3), (255, 255)]:
        assert cdr.decode_diagnostic_array(cdr.encode_diagnostic_array(1, '', [(given, '', '', '', [])]))[2][0][0] == level
    ok = (0, 'n', 'm', 'h', [('k', 'v')])
    for statuses, message in [
        ([ok, (256, 'n', 'm', 'h', [])], r'status\[1\]\.level 256 is not an octet 0\.\.255'),
        ([(-1, 'n', 'm', 'h', [])], r'status\[0\]\.level -1 is not an octet 0\.\.255'),
        ([(1.5, 'n', 'm', 'h', [])], r'status\[0\]\.level 1\.5 is not an octet'),
        ([([1], 'n', 'm', 'h', [])], r'status\[0\]\.level \[1\] is not an octet'),
        ([(b'\x01\x02', 'n', 'm', 'h', [])], r'status\[0\]\.level .* is not an octet'),
        ([(0, 'n', None, 'h', [])], r'status\[0\]\.message is a NoneType, not a str'),
        ([(0, 'n', 'm', b'h', [])], r'status\[0\]\.hardware_id is a bytes, not a str'),
        ([ok, (0, 'n', 'm', 'h', [('a', 'b'), ('c', 'd'), ('e', 'f'), (3, 'g')])], r'status\[1\]\.values\[3\]\.key is a int'),
        ([(0, 'n', 'm', 'h', [('k', '\ud800')])], r'status\[0\]\.values\[0\]\.value is not encodable as UTF-8'),
        ([(0, 'n', 'm', 'h', [('k',)])], r'status\[0\]\.values\[0\] is not \(key, value\)'),
        ([(0, 'n', 'm', 'h', [('k', 'v'), ('new key\x00', 'v')])], r'status\[0\]\.values\[1\]\.key has a NUL character'),
        ([(0, 'n', 'm', 'h', [('k', 'v\x00')])], r'status\[0\]\.values\[0\]\.value has a NUL character'),
        ([(0, '\x00', 'm', 'h', [])], r'status\[0\]\.name has a NUL character'),
        ([(0, 'n', 'm', 'h', iter([]))], r'status\[0\]\.values is a list_iterator, not a sequence'),
        ([(0, 'n', 'm', 'h')], r'status\[0\] is not \(level, name, message, hardware_id, values\)'),
    ]:
        with pytest.raises(cdr.CdrError, match=r'^diagnostic_msgs/msg/DiagnosticArray: ' + message):
            cdr.encode_diagnostic_array(1, 'f', statuses)
    with pytest.raises(cdr.CdrError, match=r'header\.frame_id is a int, not a str'):
        cdr.encode_diagnostic_array(1, 3, [])
    with pytest.raises(cdr.CdrError, match=r'header\.stamp\.sec 2147483648 does not fit int32'):
        cdr.encode_diagnostic_array(2**31 * 1_000_000_000, 'f', [])


def test_diagnostic_array_decode_errors_name_the_field():
    good = cdr.encode_diagnostic_array(STAMPS[3], 'ics', [(0, 'n', 'ok', 'hw', []), (
        1, 'name', 'message', 'hw', [('a', 'b'), ('c', 'd'), ('e', 'f'), ('key', 'value')])])
    key3 = good.rindex(b'key\x00')          # status[1].values[3].key: length at key3 - 4
    prefix = r'^diagnostic_msgs/msg/DiagnosticArray: '
    for data, message in [
        (good[:3], r'3 bytes, too short for the encapsulation header$'),
        (good[:15], r'15 bytes, too short for a header$'),
        (good[:key3 - 2], rf'{key3 - 2} bytes, too short for status\[1\]\.values\[3\]\.key$'),
        (good[:key3 + 2], rf'status\[1\]\.values\[3\]\.key of 4 bytes \(NUL included\) runs past the end at {key3 + 2} bytes$'),
        (good[:key3 + 3] + b'!' + good[key3 + 4:], r'status\[1\]\.values\[3\]\.key is not NUL-terminated$'),
        (good[:key3] + b'\xff' + good[key3 + 1:], r'status\[1\]\.values\[3\]\.key is not UTF-8$'),
        (good[:key3 - 4] + struct.pack('<I', 2**31) + good[key3:],
         r'status\[1\]\.values\[3\]\.key of 2147483648 bytes \(NUL included\) runs past the end'),
        (good[:16] + b'\xed\xa0\x80\x00' + good[20:], r'header\.frame_id is not UTF-8$'),     # a surrogate
        (good[:16] + b'i\x00s\x00' + good[20:], r'header\.frame_id has a NUL before its end$'),  # rclpy: 'i'
        (good[:key3] + b'\x00ey\x00' + good[key3 + 4:], r'status\[1\]\.values\[3\]\.key has a NUL before its end$'),
        (good[:key3] + 'é'.encode() + b'\x00\x00' + good[key3 + 4:], r'status\[1\]\.values\[3\]\.key has a NUL before'),
        (good[:20] + struct.pack('<I', 10**6) + good[24:], r'status has 1000000 elements, more than the \d+ bytes'),
    ]:
        with pytest.raises(cdr.CdrError, match=prefix + message):
            cdr.decode_diagnostic_array(data)
    # a payload ending just before status[1].level (status[0] long enough for the count to pass)
    good = cdr.encode_diagnostic_array(STAMPS[3], 'ics', [(0, 'n', 'x' * 40, 'hw', []), (1, 'name', '', '', [])])
    level1 = good.index(b'\x01\x00\x00\x00\x05\x00\x00\x00name')     # status[1].level, then 'name'
    with pytest.raises(cdr.CdrError, match=rf'{prefix}{level1} bytes, too short for status\[1\]\.level$'):
        cdr.decode_diagnostic_array(good[:level1])
    with pytest.raises(cdr.CdrError, match=rf'{prefix}status\[1\]\.values has 9 elements, more than the 0 bytes'):
        cdr.decode_diagnostic_array(good[:-4] + struct.pack('<I', 9))


def _well_formed_or_cdr_error(data: bytes) -> None:
    """decode gives CdrError, or the fields rclpy (Fast CDR) reads from ``data`` too."""
    try:
        out = cdr.decode_diagnostic_array(data)
    except cdr.CdrError:
        return
    assert out is not None
    assert _diag_fields(deserialize_message(data, DiagnosticArray)) == out


def test_diagnostic_array_malformed_payloads_are_cdr_errors():
    rng = np.random.default_rng(13)
    payloads = [cdr.encode_diagnostic_array(t, f, s) for _, t, f, s in DIAG_CASES]
    payloads += [cdr.encode_diagnostic_array(1, TEXTS[rng.integers(len(TEXTS))], _random_statuses(rng)) for _ in range(20)]
    payloads += [serialize_message(_diag_msg(STAMPS[3], 'att', _random_statuses(rng))) for _ in range(10)]
    for good in payloads:
        for k in range(len(good)):          # every truncation is an error (a payload ends at its last field)
            with pytest.raises(cdr.CdrError):
                cdr.decode_diagnostic_array(good[:k])
        # every bit of every length and count (offsets from the reference walk), then random bit flips
        fields = cdr.decode_diagnostic_array(good)
        reference, padding = _reference(*fields)
        counts = [at for at in range(12, len(reference) - 3, 4) if at not in padding]
        for at in counts:
            for bit in range(32):
                flipped = bytearray(good)
                flipped[at + bit // 8] ^= 1 << (bit % 8)
                _well_formed_or_cdr_error(bytes(flipped))
        for _ in range(200):
            flipped = bytearray(good)
            for at in rng.integers(4, len(good), rng.integers(1, 4)):
                flipped[at] ^= 1 << int(rng.integers(8))
            _well_formed_or_cdr_error(bytes(flipped))
        big = b'\x00\x00' + good[2:]         # the little-endian body read as big-endian: lengths way off
        _well_formed_or_cdr_error(big)
    for _ in range(2000):                   # noise after a valid encapsulation header
        _well_formed_or_cdr_error(b'\x00' + bytes([rng.choice([0, 1])]) + rng.bytes(int(rng.integers(0, 80))))


def test_clock_is_rclpys_bytes():
    """``encode_clock`` (sim_clock's /clock) is serialize_message of the Clock, byte for byte; an
    out-of-range second is refused."""
    from rosgraph_msgs.msg import Clock

    from insar_metrology.nodes.convert import time_msg

    for t_ns in (0, 1, 50_000_000, 999_999_999, 123_456_789_012, (2**31 - 1) * 1_000_000_000 + 999_999_999):
        data = cdr.encode_clock(t_ns)
        assert data == serialize_message(Clock(clock=time_msg(t_ns))), t_ns
        msg = deserialize_message(data, Clock)
        assert msg.clock.sec * 1_000_000_000 + msg.clock.nanosec == t_ns
    with pytest.raises(cdr.CdrError, match='clock.sec'):
        cdr.encode_clock(2**31 * 1_000_000_000)
