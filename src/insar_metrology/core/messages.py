"""
The topic contract's messages as numbers, without ROS: frame names, stamps, and the estimator's
input checks and conversions.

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

The functions read messages by their ROS field names only (``header.stamp.sec``,
``pose.position.x``, ``point.x``, ``pose.covariance``), so they take rclpy's message objects and
rosbags' decoded dataclasses alike, and the ``*_from_values`` ones take the
``(t_ns, frame_id, values)`` the CDR codec unpacks.  :mod:`insar_metrology.nodes.convert`
re-exports them next to what builds ROS messages; the offline tools (``replay``, ``analyze``) use
them from here and so never import rclpy.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from insar_metrology.core.frames import dcm_from_quat, quat_from_dcm

__all__ = ['MeasurementError', 'FRAME_ICS', 'FRAME_ATT', 'FRAME_EDM', 'N_BASELINE_VALUES',
           'stamp_ns', 'check_header', 'pose_from_values', 'point_from_values', 'msg_to_pose',
           'image_point', 'point_to_array', 'baseline_covariance', 'baseline_values',
           'baseline_from_values', 'msg_to_baseline']

FRAME_ICS = 'ics'
FRAME_ATT = 'att'
FRAME_EDM = 'edm'

#: float64 of a published baseline: position (3), quaternion x y z w (4), covariance 6 x 6 (36)
N_BASELINE_VALUES = 43

_POSE_FIELDS = ('pose.position.x', 'pose.position.y', 'pose.position.z', 'pose.orientation.x',
                'pose.orientation.y', 'pose.orientation.z', 'pose.orientation.w')
_POINT_FIELDS = ('point.x', 'point.y', 'point.z')


class MeasurementError(ValueError):
    """A message was rejected: the message says which field and why."""


def stamp_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` (any object with ``sec``, ``nanosec``) -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _finite(values, what: str) -> None:
    for name, v in values:
        if not math.isfinite(v):
            raise MeasurementError(f'{what}.{name} is not finite ({v!r})')


def _check_stamp_frame(t_ns: int, frame_id: str, expected_frame: str, what: str) -> int:
    if frame_id != expected_frame:
        raise MeasurementError(f'{what}: header.frame_id is {frame_id!r}, expected {expected_frame!r}')
    if t_ns <= 0:
        raise MeasurementError(f'{what}: header.stamp is ' + ('zero' if t_ns == 0 else f'negative ({t_ns} ns)'))
    return t_ns


def check_header(header: Any, expected_frame: str, what: str) -> int:
    """Validate ``frame_id`` and a non-zero stamp; return the stamp [ns]."""
    return _check_stamp_frame(stamp_ns(header.stamp), header.frame_id, expected_frame, what)


def pose_from_values(t_ns: int, frame_id: str, v: Sequence[float],
                     what: str) -> tuple[int, np.ndarray, np.ndarray]:
    """
    The checks and conversion of a pose in frame ``ics``: ``v`` = position x, y, z, orientation
    x, y, z, w -> ``(t_ns, m, M)``; raises :class:`MeasurementError` on bad input.
    """
    _finite(zip(_POSE_FIELDS, v), what)
    qx, qy, qz, qw = v[3:7]
    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if abs(norm - 1.0) > 1e-6:
        raise MeasurementError(f'{what}.pose.orientation is not a unit quaternion (norm {norm!r})')
    t = _check_stamp_frame(t_ns, frame_id, FRAME_ICS, what)
    M = dcm_from_quat(np.array(v[3:7])).T
    return t, np.array(v[:3]), M


def point_from_values(t_ns: int, frame_id: str, v: Sequence[float], frame: str,
                      what: str) -> tuple[int, np.ndarray]:
    """The checks and conversion of a point ``v`` = x, y, z in ``frame`` -> ``(t_ns, xyz)``."""
    _finite(zip(_POINT_FIELDS, v), what)
    return _check_stamp_frame(t_ns, frame_id, frame, what), np.array(v)


def msg_to_pose(msg: Any, what: str = 'pose') -> tuple[int, np.ndarray, np.ndarray]:
    """``PoseStamped`` -> ``(t_ns, m, M)``; raises :class:`MeasurementError` on bad input."""
    p, o = msg.pose.position, msg.pose.orientation
    return pose_from_values(stamp_ns(msg.header.stamp), msg.header.frame_id,
                            (p.x, p.y, p.z, o.x, o.y, o.z, o.w), what)


def image_point(p: np.ndarray, focal_length_m: float, what: str) -> tuple[float, float]:
    """
    The focal-plane coordinates ``(x, y)`` [m] of a camera point ``p = (x, -f, y)`` in ATT axes
    (msgs_spec: the image point is published as a 3-D point on the focal plane); raises
    :class:`MeasurementError` when ``p`` is not on the focal plane ``y = -f``.
    """
    f = focal_length_m
    if abs(p[1] + f) > 1e-9 * max(1.0, f):
        raise MeasurementError(f'{what}: point.y is {float(p[1])!r}, expected -f = {-f!r} '
                               '(an image point on the focal plane)')
    return float(p[0]), float(p[2])


def point_to_array(msg: Any, frame: str, what: str) -> tuple[int, np.ndarray]:
    """``PointStamped`` -> ``(t_ns, xyz)``; raises :class:`MeasurementError` on bad input."""
    p = msg.point
    return point_from_values(stamp_ns(msg.header.stamp), msg.header.frame_id, (p.x, p.y, p.z),
                             frame, what)


def baseline_covariance(out: Any) -> np.ndarray:
    """The published 6 x 6 covariance of ``[dm; M^T mu]`` (ICS axes) of a :class:`BaselineOutput`."""
    J = np.eye(6)
    J[3:, 3:] = out.M.T
    C = J @ out.error_cov @ J.T
    return 0.5 * (C + C.T)


def baseline_values(out: Any, cov: np.ndarray) -> tuple[float, ...]:
    """
    The :data:`N_BASELINE_VALUES` float64 that the ``baseline`` message of a
    :class:`~insar_metrology.core.estimator.BaselineOutput` carries: position ``m_hat``,
    orientation of OCS in ICS ``quat_from_dcm(M^T)`` (x y z w), then ``cov`` (normally
    :func:`baseline_covariance` of ``out``) row-major.
    """
    return (*out.m, *quat_from_dcm(out.M.T), *np.asarray(cov).ravel().tolist())


def baseline_from_values(t_ns: int, v: Sequence[float]) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """The :data:`N_BASELINE_VALUES` values of a baseline -> ``(t_ns, m, M, cov6)``."""
    if len(v) != N_BASELINE_VALUES:
        raise MeasurementError(f'baseline: {len(v)} values, expected {N_BASELINE_VALUES} '
                               '(position 3, orientation 4, covariance 36)')
    M = dcm_from_quat(np.array(v[3:7], dtype=float)).T
    return (int(t_ns), np.array(v[:3], dtype=float), M,
            np.array(v[7:], dtype=float).reshape(6, 6))


def msg_to_baseline(msg: Any) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """``PoseWithCovarianceStamped`` -> ``(t_ns, m, M, cov6)`` (covariance in ICS axes)."""
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    return baseline_from_values(stamp_ns(msg.header.stamp),
                                (p.x, p.y, p.z, o.x, o.y, o.z, o.w, *msg.pose.covariance))
