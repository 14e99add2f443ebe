"""
Message <-> array conversion, in one place, with the input checks of the estimator.

The conventions (``msgs_spec/topics.md``), the input checks and the conversions that need
no ROS live in :mod:`insar_metrology.core.messages` and are re-exported here; this module
adds what builds ROS messages and the CDR path.

The nodes' per-sample paths take and publish the serialized bytes (``cdr_to_*``, ``*_cdr``,
codec in :mod:`.cdr`); the message-object functions are the same conversions and checks for
everything else (tests, replay, probes).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PointStamped, PoseStamped, PoseWithCovarianceStamped

from insar_metrology.core.estimator import BaselineOutput
from insar_metrology.core.frames import quat_from_dcm
from insar_metrology.core.messages import (  # noqa: F401  (re-exported: the ROS-free half)
    FRAME_ATT, FRAME_EDM, FRAME_ICS, MeasurementError, baseline_covariance, baseline_from_values, baseline_values,
    check_header, image_point, msg_to_baseline, msg_to_pose, point_from_values, point_to_array, pose_from_values,
    stamp_ns)
from insar_metrology.nodes import cdr

__all__ = ['MeasurementError', 'image_point', 'stamp_ns', 'time_msg', 'pose_to_msg', 'msg_to_pose', 'point_to_array',
           'point_msg', 'baseline_to_msg', 'baseline_covariance', 'msg_to_baseline', 'cdr_to_pose',
           'cdr_to_point', 'cdr_to_baseline', 'cdr_to_diagnostics', 'cdr_to_imu', 'cdr_to_pose_with_covariance', 'point_cdr', 'pose_cdr', 'baseline_cdr', 'FRAME_ICS', 'FRAME_ATT',
           'FRAME_EDM']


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
    elif layout is cdr.IMU:
        o, w, a = msg.orientation, msg.angular_velocity, msg.linear_acceleration
        values = (o.x, o.y, o.z, o.w, *msg.orientation_covariance, w.x, w.y, w.z, *msg.angular_velocity_covariance,
                  a.x, a.y, a.z, *msg.linear_acceleration_covariance)
    elif msg_type is PoseWithCovarianceStamped:
        p, o = msg.pose.pose.position, msg.pose.pose.orientation
        values = (p.x, p.y, p.z, o.x, o.y, o.z, o.w, *msg.pose.covariance)
    else:
        p, o = msg.pose.position, msg.pose.orientation
        values = (p.x, p.y, p.z, o.x, o.y, o.z, o.w)
    return stamp_ns(msg.header.stamp), msg.header.frame_id, values


def cdr_to_pose(data: bytes, what: str = 'pose') -> tuple[int, np.ndarray, np.ndarray]:
    """Serialized ``PoseStamped`` -> ``(t_ns, m, M)``: :func:`msg_to_pose` on the bytes."""
    return pose_from_values(*_decode(cdr.POSE_STAMPED, PoseStamped, data, what), what)


def cdr_to_point(data: bytes, frame: str, what: str) -> tuple[int, np.ndarray]:
    """Serialized ``PointStamped`` -> ``(t_ns, xyz)``: :func:`point_to_array` on the bytes."""
    t_ns, frame_id, v = _decode(cdr.POINT_STAMPED, PointStamped, data, what)
    return point_from_values(t_ns, frame_id, v, frame, what)


def cdr_to_baseline(data: bytes, what: str = 'baseline') -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """Serialized ``PoseWithCovarianceStamped`` -> ``(t_ns, m, M, cov6)``: :func:`msg_to_baseline` on the bytes."""
    t_ns, _, values = _decode(cdr.POSE_WITH_COVARIANCE_STAMPED, PoseWithCovarianceStamped, data, what)
    return baseline_from_values(t_ns, values)


def point_cdr(xyz: Sequence[float] | np.ndarray, t_ns: int, frame_id: str) -> bytes:
    """The serialized ``PointStamped`` of :func:`point_msg` (for ``publish``)."""
    return cdr.POINT_STAMPED.encode(t_ns, frame_id, xyz)


def pose_cdr(m: np.ndarray, M: np.ndarray, t_ns: int, frame_id: str = FRAME_ICS) -> bytes:
    """The serialized ``PoseStamped`` of :func:`pose_to_msg` (for ``publish``)."""
    return cdr.POSE_STAMPED.encode(t_ns, frame_id, (*m, *quat_from_dcm(np.asarray(M).T)))


def point_msg(xyz: Sequence[float] | np.ndarray, t_ns: int, frame_id: str, out: PointStamped | None = None) -> PointStamped:
    """``PointStamped`` of ``xyz`` [m] in ``frame_id`` (``out``: fill this message in place)."""
    msg = PointStamped() if out is None else out
    _set_stamp(msg.header, t_ns)
    msg.header.frame_id = frame_id
    msg.point.x, msg.point.y, msg.point.z = (float(v) for v in xyz)
    return msg


def baseline_to_msg(out: BaselineOutput, t_ns: int, msg: PoseWithCovarianceStamped | None = None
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


def baseline_cdr(out: BaselineOutput, t_ns: int, cov: np.ndarray) -> bytes:
    """The serialized :func:`baseline_to_msg` with ``cov`` = :func:`baseline_covariance` of ``out``."""
    return cdr.POSE_WITH_COVARIANCE_STAMPED.encode(t_ns, FRAME_ICS, baseline_values(out, cov))


def cdr_to_pose_with_covariance(data: bytes, what: str = 'baseline') -> tuple[int, str, tuple[float, ...]]:
    """Serialized ``PoseWithCovarianceStamped`` -> ``(t_ns, frame_id, its 43 float64)`` (position, orientation
    x y z w, covariance[36]), unchecked (:func:`cdr_to_baseline` checks them); :class:`MeasurementError` naming
    ``what`` if unreadable."""
    return _decode(cdr.POSE_WITH_COVARIANCE_STAMPED, PoseWithCovarianceStamped, data, what)


def cdr_to_imu(data: bytes, what: str = 'attitude') -> tuple[int, str, tuple[float, ...]]:
    """Serialized ``sensor_msgs/Imu`` -> ``(t_ns, frame_id, its 37 float64)`` (:data:`.cdr.IMU` order);
    :class:`MeasurementError` naming ``what`` if unreadable."""
    from sensor_msgs.msg import Imu

    return _decode(cdr.IMU, Imu, data, what)


def cdr_to_diagnostics(data: bytes) -> tuple[int, str, list]:
    """
    Serialized ``DiagnosticArray`` -> ``(t_ns, frame_id, statuses)``, each status ``(level (int),
    name, message, hardware_id, [(key, value), ...])``: :func:`.cdr.decode_diagnostic_array`, or
    rclpy's deserialiser for another encapsulation.  Raises :class:`.cdr.CdrError` (a ValueError)
    naming the field if the bytes are not well formed.
    """
    dec = cdr.decode_diagnostic_array(data)
    if dec is not None:
        return dec
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message

    msg = deserialize_message(data, DiagnosticArray)
    return stamp_ns(msg.header.stamp), msg.header.frame_id, [
        (int.from_bytes(st.level, 'little') if isinstance(st.level, bytes) else int(st.level), st.name, st.message,
         st.hardware_id, [(kv.key, kv.value) for kv in st.values]) for st in msg.status]
