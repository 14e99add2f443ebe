"""
Sensors and measurement model of paper A (section 3.2): camera (12)-(14), laser (6), (15), and
``H = G S^-1 T`` (16)-(18).

Measurement vector (9,), paper A eq. (16), for raw measurements::

    z = [x1, y1, x2, y2, x3, y3, v_x, v_y, v_z]

``(x_j, y_j)`` is the image of LED marker j on the focal plane [m] (eq. 12, ``f`` in m) and
``v`` the laser vector EDM -> OCC in ATT axes [m] (eq. 6).  Paper A's ``Z`` is the deviation of
these from their nominal values, ``Z = z - h(0)``.

Jacobians.  With ``lambda`` in LED axes (as in eqs 3-5), marker ``j`` at ``l_j = l + L^-1 p_j``
(``p_j`` in LED axes) moves by ``dl - L^-1 [p_j x] lambda``, so::

    K_j = -(f / l_yj) [[1, x_j/f, 0], [0, y_j/f, 1]] [I3, -L^-1 [p_j x]]

Paper A prints the second block as ``-(l_j - l)x = -[(L^-1 p_j) x]``, which is the same map with
``lambda`` expressed in ATT axes (``L^-1 [p x] = [(L^-1 p) x] L^-1``); the two agree when
``L = I``.  We keep LED axes for ``lambda`` throughout so that (5), (13) and (15) compose.
The laser block is (15), ``[I3, -L^-1 [u x]]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from insar_metrology.core.frames import dcm_from_rotvec, right_jacobian, skew
from insar_metrology.core.geometry import Geometry, error_map_S_inv

__all__ = ['N_MEAS', 'CAMERA_ROWS', 'LASER_ROWS', 'project', 'in_field_of_view', 'pose_from_state',
           'view_from_pose', 'marker_points', 'camera_jacobian', 'laser_jacobian', 'MeasurementModel',
           'Camera', 'Laser', 'jacobian_batch']

N_MEAS = 9
CAMERA_ROWS = slice(0, 6)
LASER_ROWS = slice(6, 9)


def project(points_att: np.ndarray, f: float) -> np.ndarray:
    """
    Pinhole image (eq. 12) ``[x, y] = [-l_x/l_y, -l_z/l_y] f`` on the focal plane [m].

    :param points_att: points in ATT axes [m], shape (..., 3); the optical axis is ATT +y.
    :param f: focal length [m].
    :return: shape (..., 2) [m].
    """
    p = np.asarray(points_att, dtype=float)
    return -f * p[..., [0, 2]] / p[..., 1:2]


def in_field_of_view(points_att: np.ndarray, half_angle_rad: float) -> np.ndarray:
    """True where a point lies in front of the lens within ``half_angle_rad`` of ATT +y."""
    p = np.asarray(points_att, dtype=float)
    lateral = np.hypot(p[..., 0], p[..., 2])
    return (p[..., 1] > 0.0) & (np.arctan2(lateral, p[..., 1]) <= half_angle_rad)


def pose_from_state(X: np.ndarray, geom: Geometry, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    Outboard pose for state ``X``: ``m = m0 + dm``, ``M = dcm_from_rotvec(mu) M0`` with
    ``[dm; mu] = T X`` (eq. 8; the exact rotation of the first-order ``(I - mu x) M0``).

    :param X: state(s), shape (..., 16).
    :return: ``m`` (..., 3) ICS [m] and ``M`` (..., 3, 3) dcm_ocs_from_ics.
    """
    e = np.asarray(X) @ T.T
    return geom.m + e[..., :3], dcm_from_rotvec(e[..., 3:]) @ geom.M


def view_from_pose(m: np.ndarray, M: np.ndarray, geom: Geometry) -> tuple[np.ndarray, np.ndarray]:
    """Batched :func:`geometry.camera_view`: ``L = D M A^-1``, ``l = A (m - a) + L^-1 D d``."""
    L = geom.D @ M @ geom.A.T
    l = (m - geom.a) @ geom.A.T + np.einsum('...ji,j->...i', L, geom.D @ geom.d)
    return l, L


def marker_points(l: np.ndarray, L: np.ndarray, markers_led: np.ndarray) -> np.ndarray:
    """Markers in ATT axes, ``l_j = l + L^-1 p_j``: shape (..., 3 markers, 3)."""
    return l[..., None, :] + np.einsum('...ik,ji->...jk', L, markers_led)


def _laser(l, L, geom):
    return -geom.q + l + np.einsum('...ji,j->...i', L, geom.u)


def camera_jacobian(l: np.ndarray, L: np.ndarray, markers_led: np.ndarray, f: float) -> np.ndarray:
    """
    ``K`` (6 x 6) of eqs (13)-(14): image deviations of the three markers per ``[dl; lambda]``.
    """
    K = np.zeros((6, 6))
    for j, p in enumerate(markers_led):
        lj = l + L.T @ p
        xs, ys = -lj[0] / lj[1], -lj[2] / lj[1]          # image coordinates / f
        proj = np.array([[1.0, xs, 0.0], [0.0, ys, 1.0]])
        move = np.hstack([np.eye(3), -L.T @ skew(p)])    # d l_j / d [dl; lambda]
        K[2 * j:2 * j + 2] = -(f / lj[1]) * proj @ move
    return K


def laser_jacobian(L: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``[I3, -L^-1 [u x]]`` of eq. (15), shape (3, 6)."""
    return np.hstack([np.eye(3), -L.T @ skew(u)])


@dataclass
class MeasurementModel:
    """
    The estimator's measurement model on the nominal geometry.

    :param geom: nominal geometry.
    :param T: state map of eq. (8), (6 x 16).
    :param f: camera focal length [m].
    """

    geom: Geometry
    T: np.ndarray
    f: float

    def __post_init__(self) -> None:
        self.z0 = self.h(np.zeros(self.T.shape[1]))
        self.H0 = self.jacobian(np.zeros(self.T.shape[1]))

    def G(self, l: np.ndarray, L: np.ndarray) -> np.ndarray:
        """``G = [K; [I3, -L^-1 u x]]`` (9 x 6) of eq. (17)."""
        return np.vstack([camera_jacobian(l, L, self.geom.markers, self.f),
                          laser_jacobian(L, self.geom.u)])

    def h(self, X: np.ndarray) -> np.ndarray:
        """Exact measurement ``z`` (..., 9) for state(s) ``X`` (..., 16), no noise."""
        m, M = pose_from_state(X, self.geom, self.T)
        l, L = view_from_pose(m, M, self.geom)
        img = project(marker_points(l, L, self.geom.markers), self.f)
        return np.concatenate([img.reshape(img.shape[:-2] + (6,)), _laser(l, L, self.geom)], axis=-1)

    def jacobian(self, X: np.ndarray) -> np.ndarray:
        """
        ``dh/dX`` (9 x 16) at ``X``: ``G(X) S^-1(X) [T_pos; J_r(mu) T_att]``.  At ``X = 0`` this is
        paper A's ``H = G S^-1 [I6, C E1, 0, ...]`` (eq. 18).  ``J_r`` is the SO(3) right Jacobian,
        which turns an additive change of ``mu`` into a frame rotation (``I`` at ``mu = 0``).
        """
        X = np.asarray(X, dtype=float)
        e = self.T @ X
        m, M = pose_from_state(X, self.geom, self.T)
        l, L = view_from_pose(m, M, self.geom)
        Si = error_map_S_inv(self.geom.A, L, self.geom.D, self.geom.d)
        Te = self.T.copy()
        Te[3:] = right_jacobian(e[3:]) @ self.T[3:]
        return self.G(l, L) @ Si @ Te

    @property
    def H(self) -> np.ndarray:
        """Paper A's fixed ``H`` (9 x 16) at the nominal geometry."""
        return self.H0


@dataclass
class Camera:
    """
    Truth-side camera: images the markers of the *true* geometry, adds centroid noise and drops
    markers outside the field of view.

    :param f: focal length [m].  :param sigma_m: centroid noise, 1 sigma per axis [m].
    :param half_angle_rad: field-of-view half-angle [rad].
    """

    f: float
    sigma_m: float
    half_angle_rad: float

    def measure(self, l: np.ndarray, L: np.ndarray, markers_led: np.ndarray, rng: np.random.Generator | None
                ) -> tuple[np.ndarray, np.ndarray]:
        """
        :param l: (..., 3) ATT [m]. :param L: (..., 3, 3). :param rng: noise source (None: none).
        :return: ``(xy, visible)``: image coordinates (..., 3, 2) [m], and (..., 3) bool.  A marker
            outside the field has ``visible = False`` and ``xy = NaN``: a missing measurement.
        """
        pts = marker_points(l, L, markers_led)
        visible = in_field_of_view(pts, self.half_angle_rad)
        with np.errstate(divide='ignore', invalid='ignore'):
            xy = project(pts, self.f)
        if rng is not None:
            xy = xy + self.sigma_m * rng.standard_normal(xy.shape)
        return np.where(visible[..., None], xy, np.nan), visible


@dataclass
class Laser:
    """Truth-side laser rangefinder: ``v = -q + l + L^-1 u`` (eq. 6) plus white noise [m]."""

    sigma_m: float

    def measure(self, l: np.ndarray, L: np.ndarray, geom: Geometry, rng: np.random.Generator | None) -> np.ndarray:
        v = _laser(l, L, geom)
        if rng is not None:
            v = v + self.sigma_m * rng.standard_normal(v.shape)
        return v


def jacobian_batch(model: MeasurementModel, X: np.ndarray) -> np.ndarray:
    """
    :meth:`MeasurementModel.jacobian` for a batch of states, vectorised.

    :param X: states, shape (N, 16).
    :return: ``dh/dX``, shape (N, 9, 16).
    """
    g = model.geom
    X = np.asarray(X, dtype=float)
    e = X @ model.T.T
    m, M = pose_from_state(X, g, model.T)
    l, L = view_from_pose(m, M, g)
    Lt = np.swapaxes(L, -1, -2)
    N = X.shape[0]
    # G: camera rows
    G = np.zeros((N, 9, 6))
    pts = marker_points(l, L, g.markers)                      # (N, 3, 3)
    for j, p in enumerate(g.markers):
        lj = pts[:, j]
        xs, ys = -lj[:, 0] / lj[:, 1], -lj[:, 2] / lj[:, 1]
        proj = np.zeros((N, 2, 3))
        proj[:, 0, 0] = 1.0
        proj[:, 0, 1] = xs
        proj[:, 1, 1] = ys
        proj[:, 1, 2] = 1.0
        move = np.concatenate([np.broadcast_to(np.eye(3), (N, 3, 3)), -Lt @ skew(p)], axis=-1)
        G[:, 2 * j:2 * j + 2] = -(model.f / lj[:, 1])[:, None, None] * (proj @ move)
    G[:, 6:, :3] = np.eye(3)
    G[:, 6:, 3:] = -Lt @ skew(g.u)
    # S^-1 at the current L
    Si = np.zeros((N, 6, 6))
    Si[:, :3, :3] = g.A
    Si[:, :3, 3:] = -Lt @ skew(g.D @ g.d) @ g.D
    Si[:, 3:, 3:] = g.D
    Te = np.broadcast_to(model.T, (N,) + model.T.shape).copy()
    Te[:, 3:] = right_jacobian(e[:, 3:]) @ model.T[3:]
    return G @ Si @ Te
