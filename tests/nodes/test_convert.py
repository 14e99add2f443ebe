"""
Message <-> array conversion (``insar_metrology.nodes.convert``): round trips, the conventions of
``msgs_spec/topics.md`` against hand-worked values and scipy, and every rejection by its message.
No node is started: these are plain functions on message objects.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip('geometry_msgs')

from builtin_interfaces.msg import Time  # noqa: E402
from geometry_msgs.msg import PointStamped  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from insar_metrology.core.estimator import BaselineOutput  # noqa: E402
from insar_metrology.nodes.convert import (  # noqa: E402
    FRAME_ATT,
    FRAME_EDM,
    FRAME_ICS,
    MeasurementError,
    baseline_to_msg,
    msg_to_baseline,
    msg_to_pose,
    point_msg,
    point_to_array,
    pose_to_msg,
    stamp_ns,
    time_msg,
)

# OCS turned +90 deg about ICS z: OCS x = ICS y, OCS y = -ICS x.  dcm_ocs_from_ics, rows = the
# OCS axes in ICS components.
M_Z90 = np.array([[0.0, 1.0, 0.0],
                  [-1.0, 0.0, 0.0],
                  [0.0, 0.0, 1.0]])
T_NS = 1_700_000_000_123_456_789


def random_dcms(n: int, seed: int = 7) -> np.ndarray:
    """``n`` random dcm_ocs_from_ics (scipy's active matrices, transposed)."""
    return Rotation.random(n, random_state=seed).as_matrix().transpose(0, 2, 1)


# ------------------------------------------------------------------------- stamps
@pytest.mark.parametrize('t_ns, sec, nanosec', [
    (1, 0, 1),
    (999_999_999, 0, 999_999_999),
    (1_000_000_000, 1, 0),
    (50_000_000, 0, 50_000_000),                   # the first step of a 0.05 s scenario
    (T_NS, 1_700_000_000, 123_456_789),
    ((2**31 - 1) * 1_000_000_000 + 999_999_999, 2**31 - 1, 999_999_999),   # the last int32 second
])
def test_stamp_round_trip(t_ns, sec, nanosec):
    msg = time_msg(t_ns)
    assert isinstance(msg, Time)
    assert (msg.sec, msg.nanosec) == (sec, nanosec)
    assert stamp_ns(msg) == t_ns
    assert isinstance(stamp_ns(msg), int)


def test_stamp_of_float_nanoseconds_is_exact_integer():
    assert stamp_ns(time_msg(np.int64(T_NS))) == T_NS
    assert stamp_ns(time_msg(25e9)) == 25_000_000_000


# ------------------------------------------------------------------------- pose
def test_pose_hand_worked_quaternion():
    """OCS turned +90 deg about ICS z: orientation (0, 0, sin 45, cos 45), x y z w."""
    m = np.array([0.1, 60.0, -0.2])
    msg = pose_to_msg(m, M_Z90, T_NS)
    q = msg.pose.orientation
    s = math.sqrt(0.5)
    assert (q.x, q.y, q.z, q.w) == pytest.approx((0.0, 0.0, s, s), abs=1e-15)
    assert msg.header.frame_id == FRAME_ICS
    assert stamp_ns(msg.header.stamp) == T_NS
    assert (msg.pose.position.x, msg.pose.position.y, msg.pose.position.z) == (0.1, 60.0, -0.2)


def test_pose_round_trip_and_quaternion_is_that_of_M_transpose():
    rng = np.random.default_rng(11)
    for k, M in enumerate(random_dcms(50)):
        m = rng.normal(0.0, 30.0, 3)
        t_ns = 50_000_000 * (k + 1)
        msg = pose_to_msg(m, M, t_ns)
        o = msg.pose.orientation
        q = np.array([o.x, o.y, o.z, o.w])
        # orientation of OCS in ICS = the active rotation carrying ICS axes onto OCS axes:
        # scipy's matrix of it is dcm_ics_from_ocs = M^T
        np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), M.T, atol=1e-14)
        assert abs(np.linalg.norm(q) - 1.0) < 1e-15
        assert o.w >= 0.0
        t_back, m_back, M_back = msg_to_pose(msg)
        assert t_back == t_ns
        np.testing.assert_array_equal(m_back, m)
        np.testing.assert_allclose(M_back, M, atol=1e-14)
        np.testing.assert_allclose(M_back @ M_back.T, np.eye(3), atol=1e-14)
        assert np.linalg.det(M_back) == pytest.approx(1.0, abs=1e-14)


def test_pose_maps_ocs_axes_into_ics():
    """A vector along OCS x, in ICS components, is the rotated ICS x: M^T e_x = ICS y here."""
    _, _, M = msg_to_pose(pose_to_msg(np.zeros(3), M_Z90, T_NS))
    np.testing.assert_allclose(M.T @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)


# ------------------------------------------------------------------------- baseline covariance
def baseline_output(m, M, E) -> BaselineOutput:
    return BaselineOutput(t=1.0, error=np.zeros(6), error_cov=E, m=np.asarray(m, float), M=M,
                          length_m=float(np.linalg.norm(m)), sigma_length_m=0.0, angle_rad=0.0,
                          sigma_angle_rad=0.0)


def test_baseline_covariance_hand_worked_rotation_block():
    """Variances (1, 4, 9) about OCS x, y, z, with OCS x = ICS y: about ICS x, y, z (4, 1, 9)."""
    E = np.diag([1e-8, 2e-8, 3e-8, 1e-10, 4e-10, 9e-10])
    msg = baseline_to_msg(baseline_output([0.0, 60.0, 0.0], M_Z90, E), T_NS)
    C = np.array(msg.pose.covariance).reshape(6, 6)
    np.testing.assert_allclose(np.diag(C), [1e-8, 2e-8, 3e-8, 4e-10, 1e-10, 9e-10], rtol=1e-15)
    np.testing.assert_allclose(C - np.diag(np.diag(C)), 0.0, atol=1e-25)


def test_baseline_covariance_mapping_and_round_trip():
    rng = np.random.default_rng(5)
    for M in random_dcms(20, seed=3):
        A = rng.normal(size=(6, 6)) * np.array([1e-4, 1e-4, 1e-4, 1e-5, 1e-5, 1e-5])
        E = A @ A.T                                   # [dm (ICS); mu (OCS)], m^2, m rad, rad^2
        m = np.array([0.0, 60.0, 0.0]) + rng.normal(0, 0.01, 3)
        msg = baseline_to_msg(baseline_output(m, M, E), T_NS)
        assert msg.header.frame_id == FRAME_ICS
        assert len(msg.pose.covariance) == 36
        C = np.array(msg.pose.covariance).reshape(6, 6)       # row-major
        scale = np.abs(E).max()
        np.testing.assert_allclose(C[:3, :3], E[:3, :3], atol=1e-15 * scale)   # position: as is
        np.testing.assert_allclose(C[3:, 3:], M.T @ E[3:, 3:] @ M, atol=1e-15 * scale)
        np.testing.assert_allclose(C[:3, 3:], E[:3, 3:] @ M, atol=1e-15 * scale)
        np.testing.assert_array_equal(C, C.T)
        assert np.linalg.eigvalsh(C).min() > 0.0
        t_back, m_back, M_back, C_back = msg_to_baseline(msg)
        assert t_back == T_NS
        np.testing.assert_array_equal(m_back, m)
        np.testing.assert_allclose(M_back, M, atol=1e-14)
        np.testing.assert_array_equal(C_back, C)
        q = msg.pose.pose.orientation
        np.testing.assert_allclose(Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix(), M.T,
                                   atol=1e-14)


# ------------------------------------------------------------------------- points
@pytest.mark.parametrize('frame', [FRAME_ATT, FRAME_EDM])
def test_point_round_trip(frame):
    xyz = (1.25e-4, -0.5, -3.5e-5)
    t_ns, p = point_to_array(point_msg(xyz, T_NS, frame), frame, 'camera/led1')
    assert t_ns == T_NS
    np.testing.assert_array_equal(p, xyz)


# ------------------------------------------------------------------------- rejections
def good_pose():
    return pose_to_msg(np.array([0.0, 60.0, 0.0]), np.eye(3), T_NS)


@pytest.mark.parametrize('field, value', [
    ('x', math.nan), ('y', math.inf), ('z', -math.inf),
])
def test_point_rejects_non_finite(field, value):
    msg = point_msg((0.0, -0.5, 0.0), T_NS, FRAME_ATT)
    setattr(msg.point, field, value)
    with pytest.raises(MeasurementError, match=rf'^camera/led2\.point\.{field} is not finite'):
        point_to_array(msg, FRAME_ATT, 'camera/led2')


@pytest.mark.parametrize('section, field', [
    ('position', 'x'), ('position', 'z'), ('orientation', 'y'), ('orientation', 'w'),
])
def test_pose_rejects_non_finite(section, field):
    msg = good_pose()
    setattr(getattr(msg.pose, section), field, math.nan)
    with pytest.raises(MeasurementError, match=rf'truth pose\.pose\.{section}\.{field} is not finite'):
        msg_to_pose(msg, 'truth pose')
    setattr(getattr(msg.pose, section), field, math.inf)
    with pytest.raises(MeasurementError, match=rf'pose\.{section}\.{field} is not finite \(inf\)'):
        msg_to_pose(msg, 'truth pose')


@pytest.mark.parametrize('frame_id', ['', 'base_link', 'ATT', 'edm'])
def test_point_rejects_wrong_frame(frame_id):
    msg = point_msg((0.0, -0.5, 0.0), T_NS, frame_id)
    with pytest.raises(MeasurementError,
                       match=rf"camera/led1: header\.frame_id is '{frame_id}', expected 'att'"):
        point_to_array(msg, FRAME_ATT, 'camera/led1')


def test_pose_rejects_wrong_frame():
    msg = good_pose()
    msg.header.frame_id = 'map'
    with pytest.raises(MeasurementError, match=r"header\.frame_id is 'map', expected 'ics'"):
        msg_to_pose(msg)


def test_rejects_zero_stamp():
    msg = point_msg((0.0, 0.0, 60.0), 0, FRAME_EDM)
    with pytest.raises(MeasurementError, match=r'laser/reflector: header\.stamp is zero'):
        point_to_array(msg, FRAME_EDM, 'laser/reflector')
    pose = good_pose()
    pose.header.stamp = Time(sec=0, nanosec=0)
    with pytest.raises(MeasurementError, match=r'header\.stamp is zero'):
        msg_to_pose(pose)


def test_rejects_negative_stamp():
    msg = point_msg((0.0, 0.0, 60.0), 0, FRAME_EDM)
    msg.header.stamp = Time(sec=-1, nanosec=0)
    with pytest.raises(MeasurementError, match=r'laser/reflector: header\.stamp'):
        point_to_array(msg, FRAME_EDM, 'laser/reflector')


@pytest.mark.parametrize('q, norm', [
    ((0.0, 0.0, 0.0, 0.0), 0.0),
    ((0.0, 0.0, 0.0, 2.0), 2.0),
    ((0.5, 0.5, 0.5, 0.5 + 1e-5), None),         # off by 5e-6 in norm: beyond the 1e-6 tolerance
])
def test_pose_rejects_non_unit_quaternion(q, norm):
    msg = good_pose()
    o = msg.pose.orientation
    o.x, o.y, o.z, o.w = q
    with pytest.raises(MeasurementError, match=r'pose\.orientation is not a unit quaternion') as err:
        msg_to_pose(msg)
    if norm is not None:
        assert f'(norm {norm!r})' in str(err.value)


def test_pose_accepts_quaternion_within_tolerance():
    msg = good_pose()
    msg.pose.orientation.w = 1.0 + 5e-7
    _, _, M = msg_to_pose(msg)
    np.testing.assert_allclose(M, np.eye(3), atol=2e-6)


def test_measurement_error_is_a_value_error():
    assert issubclass(MeasurementError, ValueError)
    with pytest.raises(ValueError):
        point_to_array(PointStamped(), FRAME_ATT, 'camera/led3')     # '' frame, zero stamp


def test_image_point_is_on_the_focal_plane():
    from insar_metrology.nodes.convert import image_point

    assert image_point(np.array([1e-3, -0.5, -2e-3]), 0.5, 'camera/led1') == (1e-3, -2e-3)
    with pytest.raises(MeasurementError, match=r'^camera/led2: point\.y is -0\.4, expected -f = -0\.5 '
                                               r'\(an image point on the focal plane\)$'):
        image_point(np.array([0.0, -0.4, 0.0]), 0.5, 'camera/led2')
