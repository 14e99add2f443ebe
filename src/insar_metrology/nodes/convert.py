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

The nodes' per-sample paths take and publish the serialized bytes (``cdr_to_*``, ``*_cdr``,
codec in :mod:`.cdr`); the message-object functions are the same conversions and checks for
everything else (tests, replay, probes).
"""

from __future__ import annotations

import math

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PointStamped, PoseStamped, PoseWithCovarianceStamped

from insar_metrology.core.frames import dcm_from_quat, quat_from_dcm
from insar_metrology.nodes import cdr

__all__ = ['MeasurementError', 'image_point', 'stamp_ns', 'time_msg', 'pose_to_msg', 'msg_to_pose', 'point_to_array',
           'point_msg', 'baseline_to_msg', 'baseline_covariance', 'msg_to_baseline', 'cdr_to_pose',
           'cdr_to_point', 'point_cdr', 'pose_cdr', 'baseline_cdr', 'FRAME_ICS', 'FRAME_ATT', 'FRAME_EDM']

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


def _check_stamp_frame(t_ns: int, frame_id: str, expected_frame: str, what: str) -> int:
    if frame_id != expected_frame:
        raise MeasurementError(f'{what}: header.frame_id is {frame_id!r}, expected {expected_frame!r}')
    if t_ns <= 0:
        raise MeasurementError(f'{what}: header.stamp is ' + ('zero' if t_ns == 0 else f'negative ({t_ns} ns)'))
    return t_ns


def check_header(header, expected_frame: str, what: str) -> int:
    """Validate ``frame_id`` and a non-zero stamp; return the stamp [ns]."""
    return _check_stamp_frame(stamp_ns(header.stamp), header.frame_id, expected_frame, what)


_POSE_FIELDS = ('pose.position.x', 'pose.position.y', 'pose.position.z', 'pose.orientation.x',
                'pose.orientation.y', 'pose.orientation.z', 'pose.orientation.w')
_POINT_FIELDS = ('point.x', 'point.y', 'point.z')


def _pose(t_ns: int, frame_id: str, v, what: str) -> tuple[int, np.ndarray, np.ndarray]:
    """The checks and conversion of a pose: ``v`` = position x, y, z, orientation x, y, z, w."""
    _finite(zip(_POSE_FIELDS, v), what)
    qx, qy, qz, qw = v[3:7]
    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if abs(norm - 1.0) > 1e-6:
        raise MeasurementError(f'{what}.pose.orientation is not a unit quaternion (norm {norm!r})')
    t = _check_stamp_frame(t_ns, frame_id, FRAME_ICS, what)
    M = dcm_from_quat(np.array(v[3:7])).T
    return t, np.array(v[:3]), M


def _point(t_ns: int, frame_id: str, v, frame: str, what: str) -> tuple[int, np.ndarray]:
    _finite(zip(_POINT_FIELDS, v), what)
    return _check_stamp_frame(t_ns, frame_id, frame, what), np.array(v)


def msg_to_pose(msg: PoseStamped, what: str = 'pose') -> tuple[int, np.ndarray, np.ndarray]:
    """``PoseStamped`` -> ``(t_ns, m, M)``; raises :class:`MeasurementError` on bad input."""
    p, o = msg.pose.position, msg.pose.orientation
    return _pose(stamp_ns(msg.header.stamp), msg.header.frame_id, (p.x, p.y, p.z, o.x, o.y, o.z, o.w), what)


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


def point_to_array(msg: PointStamped, frame: str, what: str) -> tuple[int, np.ndarray]:
    """``PointStamped`` -> ``(t_ns, xyz)``; raises :class:`MeasurementError` on bad input."""
    p = msg.point
    return _point(stamp_ns(msg.header.stamp), msg.header.frame_id, (p.x, p.y, p.z), frame, what)


def _decode(layout: cdr.Layout, msg_type, data: bytes, what: str):
    """``(t_ns, frame_id, values)`` of serialized ``data`` (:mod:`.cdr`, else rclpy's deserialiser)."""
    try:
        out = layout.decode(data)
    except cdr.CdrError as err:
        raise MeasurementError(f'{what}: {err}') from None
    if out is not None:
        return out
    from rclpy.serialization import deserialize_message
    try:
        msg = deserialize_message(data, msg_type)
    except Exception as err:  # noqa: BLE001  (rmw raises RuntimeError-like types)
        raise MeasurementError(f'{what}: cannot deserialise {layout.type_name} ({bytes(data[:4]).hex()} '
                               f'encapsulation): {err}') from None
    if msg_type is PointStamped:
        values = (msg.point.x, msg.point.y, msg.point.z)
    else:
        p, o = msg.pose.position, msg.pose.orientation
        values = (p.x, p.y, p.z, o.x, o.y, o.z, o.w)
    return stamp_ns(msg.header.stamp), msg.header.frame_id, values


def cdr_to_pose(data: bytes, what: str = 'pose') -> tuple[int, np.ndarray, np.ndarray]:
    """Serialized ``PoseStamped`` -> ``(t_ns, m, M)``: :func:`msg_to_pose` on the bytes."""
    return _pose(*_decode(cdr.POSE_STAMPED, PoseStamped, data, what), what)


def cdr_to_point(data: bytes, frame: str, what: str) -> tuple[int, np.ndarray]:
    """Serialized ``PointStamped`` -> ``(t_ns, xyz)``: :func:`point_to_array` on the bytes."""
    t_ns, frame_id, v = _decode(cdr.POINT_STAMPED, PointStamped, data, what)
    return _point(t_ns, frame_id, v, frame, what)


def point_cdr(xyz, t_ns: int, frame_id: str) -> bytes:
    """The serialized ``PointStamped`` of :func:`point_msg` (for ``publish``)."""
    return cdr.POINT_STAMPED.encode(t_ns, frame_id, xyz)


def pose_cdr(m: np.ndarray, M: np.ndarray, t_ns: int, frame_id: str = FRAME_ICS) -> bytes:
    """The serialized ``PoseStamped`` of :func:`pose_to_msg` (for ``publish``)."""
    return cdr.POSE_STAMPED.encode(t_ns, frame_id, (*m, *quat_from_dcm(np.asarray(M).T)))


def point_msg(xyz, t_ns: int, frame_id: str, out: PointStamped | None = None) -> PointStamped:
    """``PointStamped`` of ``xyz`` [m] in ``frame_id`` (``out``: fill this message in place)."""
    msg = PointStamped() if out is None else out
    _set_stamp(msg.header, t_ns)
    msg.header.frame_id = frame_id
    msg.point.x, msg.point.y, msg.point.z = (float(v) for v in xyz)
    return msg


def baseline_covariance(out) -> np.ndarray:
    """The published 6 x 6 covariance of ``[dm; M^T mu]`` (ICS axes) of a :class:`BaselineOutput`."""
    J = np.eye(6)
    J[3:, 3:] = out.M.T
    C = J @ out.error_cov @ J.T
    return 0.5 * (C + C.T)


def baseline_to_msg(out, t_ns: int, msg: PoseWithCovarianceStamped | None = None
                    ) -> PoseWithCovarianceStamped:
    """
    :class:`insar_metrology.core.estimator.BaselineOutput` -> ``PoseWithCovarianceStamped``:
    position ``m_hat``, orientation of OCS in ICS, and the 6 x 6 covariance of
    ``[dm; M^T mu]`` (ICS axes), row-major (:func:`baseline_covariance`).
    """
    msg = PoseWithCovarianceStamped() if msg is None else msg
    _set_stamp(msg.header, t_ns)
    msg.header.frame_id = FRAME_ICS
    pose = msg.pose.pose
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in out.m)
    q = quat_from_dcm(out.M.T)
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (float(v) for v in q)
    msg.pose.covariance = baseline_covariance(out).ravel()
    return msg


def baseline_cdr(out, t_ns: int, cov: np.ndarray) -> bytes:
    """The serialized :func:`baseline_to_msg` with ``cov`` = :func:`baseline_covariance` of ``out``."""
    return cdr.POSE_WITH_COVARIANCE_STAMPED.encode(t_ns, FRAME_ICS, (*out.m, *quat_from_dcm(out.M.T),
                                                                     *cov.ravel().tolist()))


def msg_to_baseline(msg: PoseWithCovarianceStamped) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """``PoseWithCovarianceStamped`` -> ``(t_ns, m, M, cov6)`` (covariance in ICS axes)."""
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    M = dcm_from_quat(np.array([o.x, o.y, o.z, o.w])).T
    return (stamp_ns(msg.header.stamp), np.array([p.x, p.y, p.z]), M,
            np.array(msg.pose.covariance, dtype=float).reshape(6, 6))
