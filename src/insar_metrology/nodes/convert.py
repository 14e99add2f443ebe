"""
Message <-> array conversion, in one place, with the input checks of the estimator.

Conventions (see ``msgs_spec/topics.md``):

- ``PoseStamped`` / ``PoseWithCovarianceStamped`` in frame ``ics``: ``position`` = the baseline
  vector m (ICS origin -> OCS origin, ICS axes) [m]; ``orientation`` = the orientation of OCS in
  ICS, ``quat_from_dcm(M^T)`` (REP-103: child in parent, x y z w).
- Pose covariance: 6 x 6 row-major, order (x, y, z, rot x, rot y, rot z) (REP-103), the rotation
  error being a small rotation of OCS expressed in ICS axes: ``theta_ics = M^T mu``.
- Camera centroid of marker j: ``PointStamped`` in frame ``att``, the image point on the focal
  plane in ATT axes: ``(x_j, -f, y_j)`` [m] (paper A eq. 12: the image of ``l_j`` is
  ``-(f / l_yj) l_j``).
- Laser: ``PointStamped`` in frame ``edm`` (EDM origin, axes parallel to ATT): ``v`` [m] (eq. 6).
- Stamps are acquisition times; internally integer nanoseconds.
"""

from __future__ import annotations

import math

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PointStamped, PoseStamped, PoseWithCovarianceStamped

from ..core.frames import dcm_from_quat, quat_from_dcm

__all__ = ['MeasurementError', 'stamp_ns', 'time_msg', 'pose_to_msg', 'msg_to_pose', 'point_to_array',
           'baseline_to_msg', 'FRAME_ICS', 'FRAME_ATT', 'FRAME_EDM']

FRAME_ICS = 'ics'
FRAME_ATT = 'att'
FRAME_EDM = 'edm'


class MeasurementError(ValueError):
    """A message was rejected: the message says which field and why."""


def stamp_ns(stamp: Time) -> int:
    """``builtin_interfaces/Time`` -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def time_msg(t_ns: int) -> Time:
    """Integer nanoseconds -> ``builtin_interfaces/Time``."""
    t_ns = int(t_ns)
    return Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)


def _set_stamp(header, t_ns: int) -> None:
    t_ns = int(t_ns)
    header.stamp.sec = t_ns // 1_000_000_000
    header.stamp.nanosec = t_ns % 1_000_000_000


def pose_to_msg(m: np.ndarray, M: np.ndarray, t_ns: int, frame_id: str = FRAME_ICS,
                out: PoseStamped | None = None) -> PoseStamped:
    """
    Outboard pose ``(m, M)`` -> ``PoseStamped`` (see the module docstring).  ``out``: a message
    to fill in place (publishers reuse one; ``publish`` serialises it at once).
    """
    msg = PoseStamped() if out is None else out
    _set_stamp(msg.header, t_ns)
    msg.header.frame_id = frame_id
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in m)
    q = quat_from_dcm(np.asarray(M).T)
    o = msg.pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in q)
    return msg


def _finite(values, what: str) -> None:
    for name, v in values:
        if not math.isfinite(v):
            raise MeasurementError(f'{what}.{name} is not finite ({v!r})')


def check_header(header, expected_frame: str, what: str) -> int:
    """Validate ``frame_id`` and a non-zero stamp; return the stamp [ns]."""
    if header.frame_id != expected_frame:
        raise MeasurementError(f'{what}: header.frame_id is {header.frame_id!r}, expected '
                               f'{expected_frame!r}')
    t = stamp_ns(header.stamp)
    if t <= 0:
        raise MeasurementError(f'{what}: header.stamp is ' + ('zero' if t == 0 else f'negative ({t} ns)'))
    return t


def msg_to_pose(msg: PoseStamped, what: str = 'pose') -> tuple[int, np.ndarray, np.ndarray]:
    """``PoseStamped`` -> ``(t_ns, m, M)``; raises :class:`MeasurementError` on bad input."""
    p, o = msg.pose.position, msg.pose.orientation
    _finite([('pose.position.x', p.x), ('pose.position.y', p.y), ('pose.position.z', p.z),
             ('pose.orientation.x', o.x), ('pose.orientation.y', o.y), ('pose.orientation.z', o.z),
             ('pose.orientation.w', o.w)], what)
    norm = math.sqrt(o.x * o.x + o.y * o.y + o.z * o.z + o.w * o.w)
    if abs(norm - 1.0) > 1e-6:
        raise MeasurementError(f'{what}.pose.orientation is not a unit quaternion (norm {norm!r})')
    t = check_header(msg.header, FRAME_ICS, what)
    M = dcm_from_quat(np.array([o.x, o.y, o.z, o.w])).T
    return t, np.array([p.x, p.y, p.z]), M


def point_to_array(msg: PointStamped, frame: str, what: str) -> tuple[int, np.ndarray]:
    """``PointStamped`` -> ``(t_ns, xyz)``; raises :class:`MeasurementError` on bad input."""
    p = msg.point
    _finite([('point.x', p.x), ('point.y', p.y), ('point.z', p.z)], what)
    t = check_header(msg.header, frame, what)
    return t, np.array([p.x, p.y, p.z])


def point_msg(xyz, t_ns: int, frame_id: str, out: PointStamped | None = None) -> PointStamped:
    """``PointStamped`` of ``xyz`` [m] in ``frame_id`` (``out``: fill this message in place)."""
    msg = PointStamped() if out is None else out
    _set_stamp(msg.header, t_ns)
    msg.header.frame_id = frame_id
    msg.point.x, msg.point.y, msg.point.z = (float(v) for v in xyz)
    return msg


def baseline_to_msg(out, t_ns: int, msg: PoseWithCovarianceStamped | None = None
                    ) -> PoseWithCovarianceStamped:
    """
    :class:`insar_metrology.core.estimator.BaselineOutput` -> ``PoseWithCovarianceStamped``:
    position ``m_hat``, orientation of OCS in ICS, and the 6 x 6 covariance of
    ``[dm; M^T mu]`` (ICS axes), row-major.
    """
    msg = PoseWithCovarianceStamped() if msg is None else msg
    _set_stamp(msg.header, t_ns)
    msg.header.frame_id = FRAME_ICS
    pose = msg.pose.pose
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in out.m)
    q = quat_from_dcm(out.M.T)
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (float(v) for v in q)
    J = np.eye(6)
    J[3:, 3:] = out.M.T
    C = J @ out.error_cov @ J.T
    msg.pose.covariance = (0.5 * (C + C.T)).ravel()
    return msg


def msg_to_baseline(msg: PoseWithCovarianceStamped) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """``PoseWithCovarianceStamped`` -> ``(t_ns, m, M, cov6)`` (covariance in ICS axes)."""
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    M = dcm_from_quat(np.array([o.x, o.y, o.z, o.w])).T
    return (stamp_ns(msg.header.stamp), np.array([p.x, p.y, p.z]), M,
            np.array(msg.pose.covariance, dtype=float).reshape(6, 6))
