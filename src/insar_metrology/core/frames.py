"""
Rotation convention, written once for the whole project.

Direction cosine matrices (DCMs)
--------------------------------
``dcm_b_from_a`` (a 3x3 orthonormal matrix, det +1) maps the components of a
vector in frame ``a`` to its components in frame ``b``::

    v_b = dcm_b_from_a @ v_a

Paper A's "rotation matrix from frame X to frame Y" is exactly this object:
``A`` (ICS -> ATT) is ``dcm_att_from_ics``, ``L`` (ATT -> LED) is
``dcm_led_from_att``, ``D`` (OCS -> LED) is ``dcm_led_from_ocs`` and the
baseline attitude ``M = D^-1 L A`` is ``dcm_ocs_from_ics``.  Inverses are
transposes.

Rotation vectors and small angles
---------------------------------
A frame ``b`` obtained by turning frame ``a`` by the rotation vector ``theta``
(right-hand rule, angle ``|theta|`` [rad] about the unit axis
``theta/|theta|``) has ``dcm_b_from_a = dcm_from_rotvec(theta)``.  To first
order this is ``I - [theta x]``: this is paper A's small-angle convention, in
which a DCM ``A`` perturbed by the angle-error vector ``alpha`` becomes
``(I - alpha x) A`` (so ``alpha`` is expressed in the *new* frame's axes, and
``A^-1`` becomes ``A^-1 (I + alpha x)``).

Relation to ``scipy.spatial.transform.Rotation``: scipy's matrices are active
(they turn vectors).  The active rotation that carries frame ``a``'s axes onto
frame ``b``'s axes, ``R``, gives ``dcm_b_from_a = R.as_matrix().T`` and
``dcm_a_from_b = R.as_matrix()``.

Quaternions
-----------
Hamilton quaternions, scalar last ``(x, y, z, w)`` as in ROS
``geometry_msgs/Quaternion`` and scipy, unit norm, with ``w >= 0`` returned.
A quaternion describes the *orientation of a child frame in its parent frame*
(REP-103 / tf2): ``quat_from_dcm(dcm_parent_from_child)``; equivalently the
active rotation carrying the parent's axes onto the child's.  For example the
pose of OCS in ICS carries ``quat_from_dcm(M.T)``.

All functions accept a single vector / matrix or a leading batch dimension.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    'ARCSEC', 'DEG',
    'skew',
    'unskew',
    'small_rotation',
    'dcm_from_rotvec',
    'rotvec_from_dcm',
    'dcm_from_quat',
    'quat_from_dcm',
    'is_dcm',
    'right_jacobian',
    'rotvec_from_quat',
]

ARCSEC = math.pi / (180.0 * 3600.0)     # [rad] per arcsec: reports and config edges only
DEG = math.pi / 180.0                   # [rad] per degree: reports and config edges only


def skew(v: np.ndarray) -> np.ndarray:
    """
    Cross-product matrix ``[v x]``, so that ``skew(a) @ b == np.cross(a, b)``.

    :param v: vector(s), shape (..., 3).
    :return: skew-symmetric matrix(es), shape (..., 3, 3).
    """
    v = np.asarray(v, dtype=float)
    if v.shape == (3,):                                # one vector: plain floats (hot path)
        x, y, z = v.tolist()
        return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def unskew(m: np.ndarray) -> np.ndarray:
    """
    Inverse of :func:`skew` (uses the antisymmetric part).

    :param m: matrix(es), shape (..., 3, 3).
    :return: vector(s), shape (..., 3).
    """
    m = np.asarray(m, dtype=float)
    return 0.5 * np.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]],
        axis=-1,
    )


def small_rotation(theta: np.ndarray) -> np.ndarray:
    """
    First-order DCM ``I - [theta x]`` of a frame turned by the small angle vector ``theta`` [rad].

    This is paper A's perturbation ``A -> (I - alpha x) A``.  It is not orthonormal; use
    :func:`dcm_from_rotvec` for the exact rotation.
    """
    theta = np.asarray(theta, dtype=float)
    return np.eye(3) - skew(theta)


def dcm_from_rotvec(theta: np.ndarray) -> np.ndarray:
    """
    Exact DCM ``dcm_b_from_a`` of frame ``b`` = frame ``a`` turned by the rotation vector ``theta``.

    Rodrigues: ``C = I - sin(t)/t [theta x] + (1 - cos(t))/t^2 [theta x]^2`` with ``t = |theta|``
    (the transpose of the active rotation matrix), equal to ``I - [theta x]`` to first order.

    :param theta: rotation vector(s) [rad], shape (..., 3).
    :return: DCM(s), shape (..., 3, 3).
    """
    theta = np.asarray(theta, dtype=float)
    if theta.shape in ((3,), (1, 3)):                  # one rotation: plain floats (hot path)
        return _dcm_from_rotvec_one(theta.reshape(3)).reshape(theta.shape[:-1] + (3, 3))
    t2 = np.einsum('...i,...i->...', theta, theta)
    t = np.sqrt(t2)
    small = t < 1e-4
    # Taylor series below 1e-4 rad keep full double precision.
    with np.errstate(invalid='ignore', divide='ignore'):
        s = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(t) / np.where(small, 1.0, t))
        c = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0,
                     (1.0 - np.cos(t)) / np.where(small, 1.0, t2))
    k = skew(theta)
    return np.eye(3) - s[..., None, None] * k + c[..., None, None] * (k @ k)


def _dcm_from_rotvec_one(theta: np.ndarray) -> np.ndarray:
    """:func:`dcm_from_rotvec` of one vector, same formulas in plain floats."""
    a, b, c = theta.tolist()
    t2 = a * a + b * b + c * c
    if t2 < 1e-8:
        s = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        k = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
    else:
        t = math.sqrt(t2)
        s = math.sin(t) / t
        k = (1.0 - math.cos(t)) / t2
    # C = I - s [theta x] + k [theta x]^2, [theta x]^2 = theta theta^T - t2 I
    return np.array([[1.0 + k * (a * a - t2), s * c + k * a * b, -s * b + k * a * c],
                     [-s * c + k * a * b, 1.0 + k * (b * b - t2), s * a + k * b * c],
                     [s * b + k * a * c, -s * a + k * b * c, 1.0 + k * (c * c - t2)]])


def rotvec_from_dcm(dcm: np.ndarray) -> np.ndarray:
    """
    Inverse of :func:`dcm_from_rotvec`: the rotation vector [rad], angle in [0, pi].

    :param dcm: DCM(s), shape (..., 3, 3).
    :return: rotation vector(s), shape (..., 3).
    """
    dcm = np.asarray(dcm, dtype=float)
    if dcm.shape == (1, 3, 3):                       # the ROS nodes' hot path
        return rotvec_from_quat(_quat_from_dcm_one(dcm[0].T))[None]
    return rotvec_from_quat(quat_from_dcm(np.swapaxes(dcm, -1, -2)))


def rotvec_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation vector [rad] of the active rotation of quaternion ``q`` (x, y, z, w)."""
    q = np.asarray(q, dtype=float)
    if q.shape == (4,):                                # one quaternion: plain floats (hot path)
        x, y, z, w = q.tolist()
        if w < 0.0:
            x, y, z, w = -x, -y, -z, -w
        sin_half = math.sqrt(x * x + y * y + z * z)
        if sin_half < 1e-12:
            scale = 2.0 / max(w, 1e-300)
        else:
            scale = 2.0 * math.atan2(sin_half, w) / sin_half
        return np.array([x * scale, y * scale, z * scale])
    q = np.where(q[..., 3:4] < 0.0, -q, q)
    vec = q[..., :3]
    sin_half = np.linalg.norm(vec, axis=-1)
    angle = 2.0 * np.arctan2(sin_half, q[..., 3])
    with np.errstate(invalid='ignore', divide='ignore'):
        scale = np.where(sin_half < 1e-12, 2.0 / np.maximum(q[..., 3], 1e-300),
                         angle / np.where(sin_half < 1e-12, 1.0, sin_half))
    return vec * scale[..., None]


def dcm_from_quat(q: np.ndarray) -> np.ndarray:
    """
    Matrix of the unit quaternion ``q = (x, y, z, w)``: ``dcm_parent_from_child`` for the
    orientation of a child frame in its parent (the active rotation matrix of ``q``).

    :param q: quaternion(s), shape (..., 4); normalised here.
    :return: matrix(es), shape (..., 3, 3).
    """
    q = np.asarray(q, dtype=float)
    if q.shape == (4,):                                # one quaternion: plain floats (hot path)
        x, y, z, w = q.tolist()
        n = math.sqrt(x * x + y * y + z * z + w * w)
        x, y, z, w = x / n, y / n, z / n, w / n
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - z * w)
    out[..., 0, 2] = 2 * (x * z + y * w)
    out[..., 1, 0] = 2 * (x * y + z * w)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - x * w)
    out[..., 2, 0] = 2 * (x * z - y * w)
    out[..., 2, 1] = 2 * (y * z + x * w)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def quat_from_dcm(m: np.ndarray) -> np.ndarray:
    """
    Inverse of :func:`dcm_from_quat` (Shepperd's method, robust for all angles), ``w >= 0``.

    :param m: ``dcm_parent_from_child``, shape (..., 3, 3).
    :return: quaternion(s) (x, y, z, w), shape (..., 4).
    """
    m = np.asarray(m, dtype=float)
    if m.shape == (3, 3):
        return _quat_from_dcm_one(m)
    batch = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    q = np.empty((m.shape[0], 4))
    tr = np.trace(m, axis1=1, axis2=2)
    diag = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], tr], axis=1)
    choice = np.argmax(diag, axis=1)
    for i in range(m.shape[0]):
        r = m[i]
        c = choice[i]
        if c == 3:
            s = 2.0 * np.sqrt(1.0 + tr[i])
            q[i] = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
        elif c == 0:
            s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
            q[i] = [0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
        elif c == 1:
            s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
            q[i] = [(r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
            q[i] = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q.reshape(batch + (4,))


def _quat_from_dcm_one(r: np.ndarray) -> np.ndarray:
    """Shepperd's method for one matrix, in plain floats (the hot path of the ROS nodes)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r.tolist()
    tr = r00 + r11 + r22
    c = max(range(4), key=(r00, r11, r22, tr).__getitem__)
    if c == 3:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [(r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s, 0.25 * s]
    elif c == 0:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = [0.25 * s, (r01 + r10) / s, (r02 + r20) / s, (r21 - r12) / s]
    elif c == 1:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = [(r01 + r10) / s, 0.25 * s, (r12 + r21) / s, (r02 - r20) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = [(r02 + r20) / s, (r12 + r21) / s, 0.25 * s, (r10 - r01) / s]
    n = math.sqrt(sum(v * v for v in q))
    sign = -1.0 if q[3] < 0 else 1.0
    return np.array([sign * v / n for v in q])


def is_dcm(m: np.ndarray, tol: float = 1e-9) -> bool:
    """True when ``m`` is orthonormal with determinant +1 (to ``tol``)."""
    m = np.asarray(m, dtype=float)
    eye = np.eye(3)
    return bool(np.all(np.abs(np.swapaxes(m, -1, -2) @ m - eye) <= tol)
                and np.all(np.abs(np.linalg.det(m) - 1.0) <= tol))


def right_jacobian(theta: np.ndarray) -> np.ndarray:
    """
    Right Jacobian of SO(3) in this module's passive convention.

    ``dcm_from_rotvec(theta + eps) = (I - [J eps x]) dcm_from_rotvec(theta) + O(eps^2)`` with
    ``J = right_jacobian(theta) = I - (1 - cos t)/t^2 [theta x] + (t - sin t)/t^3 [theta x]^2``:
    an additive change ``eps`` of a rotation vector turns the frame by the small angle
    ``J eps``, expressed in the turned frame's axes.  Equals ``I`` at ``theta = 0``.

    :param theta: rotation vector [rad], shape (..., 3).
    :return: shape (..., 3, 3).
    """
    theta = np.asarray(theta, dtype=float)
    t2 = np.einsum('...i,...i->...', theta, theta)
    t = np.sqrt(t2)
    small = t < 1e-4
    with np.errstate(invalid='ignore', divide='ignore'):
        tt = np.where(small, 1.0, t)
        c1 = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(t)) / (tt * tt))
        c2 = np.where(small, 1.0 / 6.0 - t2 / 120.0, (t - np.sin(t)) / (tt * tt * tt))
    k = skew(theta)
    return np.eye(3) - c1[..., None, None] * k + c2[..., None, None] * (k @ k)
