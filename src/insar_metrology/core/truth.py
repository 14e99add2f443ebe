"""
The truth side shared by the batched simulation and the ROS sensor nodes, so that both draw the
same random numbers and compute the same measurements.

Random streams.  Every source of randomness has its own generator, seeded by the scenario seed
and a stream number (:func:`stream`): the mast truth (initial state and process noise), the
static structural errors, the camera noise and the laser noise.  A node owns one stream; the
simulation with ``runs=1`` draws the same numbers in the same order.

Sensor models from the outboard pose.  Both sensors need only the true pose ``(m, M)`` of the
outboard antenna (what ``mast_dynamics`` publishes) and the true metrology geometry:

- ``linear`` model (paper A's simulation): ``z = h(0) + G S^-1 (e - s6) + U`` with
  ``e = [m - m0; mu]`` the pose error (eq. 8: ``e = T X``) and ``s6`` the structural offset;
  this equals ``h(0) + H X_app + U`` with ``H = G S^-1 T`` (eq. 18);
- ``exact`` model: the camera view ``(l, L)`` of the pose through the structurally perturbed
  geometry, the pinhole projection of the markers with the field-of-view check, and eq. (6).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import ScenarioConfig
from .frames import dcm_from_rotvec, rotvec_from_dcm
from .geometry import Geometry, error_map_full
from .measurement import CAMERA_ROWS, LASER_ROWS, Camera, Laser, MeasurementModel

__all__ = ['STREAMS', 'stream', 'StructuralErrors', 'draw_structural', 'pose_error', 'SensorTruth']

STREAMS = {'truth': 0, 'structural': 1, 'camera': 2, 'laser': 3}


def stream(seed: int, name: str) -> np.random.Generator:
    """The generator of one randomness stream of a scenario seed."""
    return np.random.default_rng([int(seed), STREAMS[name]])


@dataclass(frozen=True)
class StructuralErrors:
    """
    Static structural errors of eq. (3), one row per run: ``da`` (ICS, m), ``alpha`` (ATT, rad),
    ``dd`` (OCS, m), ``delta`` (LED, rad), each (N, 3); ``s6`` (N, 6): their first-order effect
    on ``[dm; mu]``, which the estimator cannot separate from the baseline error.
    """

    da: np.ndarray
    alpha: np.ndarray
    dd: np.ndarray
    delta: np.ndarray
    s6: np.ndarray


def draw_structural(cfg: ScenarioConfig, geom: Geometry, rng: np.random.Generator, runs: int
                    ) -> StructuralErrors:
    """Draw the structural errors of ``runs`` runs from the configured 1-sigma values."""
    st = cfg.structural
    da = st.sigma_a_m * rng.standard_normal((runs, 3))
    alpha = st.sigma_alpha_rad * rng.standard_normal((runs, 3))
    dd = st.sigma_d_m * rng.standard_normal((runs, 3))
    delta = st.sigma_delta_rad * rng.standard_normal((runs, 3))
    b = error_map_full(geom.a, geom.A, geom.l, geom.L, geom.D, geom.d)
    s6 = da @ b['da'].T + alpha @ b['alpha'].T + dd @ b['dd'].T + delta @ b['delta'].T
    return StructuralErrors(da, alpha, dd, delta, s6)


def pose_error(m: np.ndarray, M: np.ndarray, geom: Geometry) -> np.ndarray:
    """``e = [m - m0; mu]`` with ``M = dcm_from_rotvec(mu) M0`` (the inverse of eq. 8's pose)."""
    return np.concatenate([m - geom.m, rotvec_from_dcm(M @ geom.M.T)], axis=-1)


@dataclass
class SensorTruth:
    """
    Truth-side sensor models for ``N`` runs (N = 1 in a node).

    :param cfg: the scenario.  :param structural: the runs' structural errors.
    """

    cfg: ScenarioConfig
    structural: StructuralErrors

    def __post_init__(self) -> None:
        cfg = self.cfg
        self.geom = Geometry.from_config(cfg.geometry)
        g = self.geom
        self.model = MeasurementModel(g, np.hstack([np.eye(6), np.zeros((6, 10))]),
                                      cfg.camera.focal_length_m)
        self.GSi = self.model.G(g.l, g.L) @ g.S_inv          # (9, 6): d z / d [dm; mu]
        self.camera = Camera(cfg.camera.focal_length_m, cfg.camera.centroid_sigma_m,
                             cfg.camera.fov_half_angle_rad)
        self.laser = Laser(cfg.laser.sigma_m)
        s = self.structural
        self.a = g.a + s.da
        self.A = dcm_from_rotvec(s.alpha) @ g.A
        self.d = g.d + s.dd
        self.D = dcm_from_rotvec(s.delta) @ g.D
        self.exact = cfg.simulation.measurement_model == 'exact'

    def view(self, m: np.ndarray, M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True camera view per run: ``L = D M A^T``, ``l = A (m - a) + L^T D d``; (N, 3), (N, 3, 3)."""
        L = self.D @ M @ np.swapaxes(self.A, -1, -2)
        Dd = np.einsum('nij,nj->ni', self.D, self.d)
        l = np.einsum('nij,nj->ni', self.A, m - self.a) + np.einsum('nji,nj->ni', L, Dd)
        return l, L

    def measure(self, sensor: str, e: np.ndarray, view, rng: np.random.Generator
                ) -> tuple[np.ndarray, np.ndarray]:
        """
        One measurement of ``sensor`` for each run.

        :param e: pose errors ``[dm; mu]`` (N, 6) (used by the linear model).
        :param view: ``(l, L)`` from :meth:`view` (used by the exact model), or None if linear.
        :return: ``(z, mask)``: camera (N, 6) focal-plane coordinates [m] with NaN where a marker
            is outside the field of view, laser (N, 3) [m]; mask (N, m) bool.
        """
        N = e.shape[0]
        if not self.exact:
            rows = CAMERA_ROWS if sensor == 'camera' else LASER_ROWS
            sigma = self.cfg.camera.centroid_sigma_m if sensor == 'camera' else self.cfg.laser.sigma_m
            z = self.model.z0[rows] + (e - self.structural.s6) @ self.GSi[rows].T
            z = z + sigma * rng.standard_normal(z.shape)
            return z, np.ones(z.shape, dtype=bool)
        l, L = view
        if sensor == 'camera':
            xy, vis = self.camera.measure(l, L, self.geom.markers, rng)
            return xy.reshape(N, 6), np.repeat(vis, 2, axis=1)
        v = self.laser.measure(l, L, self.geom, rng)
        return v, np.ones((N, 3), dtype=bool)
