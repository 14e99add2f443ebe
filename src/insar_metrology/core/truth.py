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

from insar_metrology.core.config import ScenarioConfig
from insar_metrology.core.frames import dcm_from_rotvec, rotvec_from_dcm
from insar_metrology.core.geometry import Geometry, error_map_full
from insar_metrology.core.mast import MastModel, noise_factor
from insar_metrology.core.measurement import CAMERA_ROWS, LASER_ROWS, Camera, Laser, MeasurementModel
from insar_metrology.core.state import mode_amplitude, mode_rate

__all__ = ['STREAMS', 'stream', 'nonlinear_roll', 'StructuralErrors', 'draw_structural', 'pose_error', 'SensorTruth',
           'MastTruth']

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

    def measure(self, sensor: str, e: np.ndarray, view: tuple[np.ndarray, np.ndarray], rng: np.random.Generator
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


def nonlinear_roll(x: np.ndarray, v: np.ndarray, w: float, xi: float, dt: float, k_stiff: float, c_fric: float,
                   substeps: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """
    RK4 of the SRTM-like nonlinear first roll mode over ``dt``:
    ``a'' = -2 xi w a' - w^2 (1 + k a^2) a - c tanh(a' / 1e-4)`` (amplitude-dependent frequency,
    Coulomb-like friction giving a near-linear decay envelope).
    """
    h = dt / substeps

    def acc(x, v):
        return -2.0 * xi * w * v - w * w * (1.0 + k_stiff * x * x) * x - c_fric * np.tanh(v / 1e-4)

    for _ in range(substeps):
        k1x, k1v = v, acc(x, v)
        k2x, k2v = v + 0.5 * h * k1v, acc(x + 0.5 * h * k1x, v + 0.5 * h * k1v)
        k3x, k3v = v + 0.5 * h * k2v, acc(x + 0.5 * h * k2x, v + 0.5 * h * k2v)
        k4x, k4v = v + h * k3v, acc(x + h * k3x, v + h * k3v)
        x = x + h / 6.0 * (k1x + 2 * k2x + 2 * k3x + k4x)
        v = v + h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
    return x, v


class MastTruth:
    """
    The true mast state, batched over runs: ``X_k = Phi X_{k-1} + w_k`` (exact discretisation of
    the truth's own mast model), a thruster impulse every ``impulse_period_s``, and optionally
    the SRTM-like nonlinear first roll mode in place of the linear one.

    :param cfg: the scenario.  :param mast: the truth's :class:`MastModel` (unscaled).
    """

    def __init__(self, cfg: ScenarioConfig, mast: MastModel) -> None:
        self.cfg = cfg
        self.mast = mast
        self.dt = cfg.simulation.dt_s
        self.Phi, self.Q = mast.discretise(self.dt)
        self.G = noise_factor(self.Q)
        self.PhiT = np.ascontiguousarray(self.Phi.T)
        self.GT = np.ascontiguousarray(self.G.T)
        p = cfg.mast.impulse_period_s
        self.impulse_every = int(round(p / self.dt)) if p > 0 else 0
        self.du = mast.impulse()

    def initial(self, rng: np.random.Generator, runs: int, P0: np.ndarray) -> np.ndarray:
        """Initial states (runs, 16): drawn from N(0, P0), or zero (``truth_from_prior: false``)."""
        if self.cfg.initial.truth_from_prior:
            return rng.standard_normal((runs, P0.shape[0])) @ np.linalg.cholesky(P0).T
        return np.zeros((runs, P0.shape[0]))

    def step(self, X: np.ndarray, k: int, rng: np.random.Generator, dt: float | None = None
             ) -> np.ndarray:
        """
        The state at step ``k`` from the state at ``k - 1``; X (runs, 16).  ``dt`` [s]: the
        length of this step when it is not the nominal one (a real-time run steps by the time
        that actually elapsed; Phi and Q are then exact for that dt).
        """
        if dt is None or dt == self.dt:
            PhiT, GT, dt = self.PhiT, self.GT, self.dt
        else:
            Phi, Q = self.mast.discretise(dt)
            PhiT, GT = Phi.T, noise_factor(Q).T
        W = rng.standard_normal(X.shape) @ GT
        Xn = X @ PhiT + W
        m = self.cfg.mast
        if m.nonlinear_roll_mode:
            ia, iv = mode_amplitude(0), mode_rate(0)               # the 1st roll mode
            a, v = nonlinear_roll(X[:, ia], X[:, iv], 2.0 * np.pi * m.frequencies_hz[0], m.damping[0],
                                  dt, m.nonlinear_stiffening, m.nonlinear_friction)
            Xn[:, ia] = a + W[:, ia]
            Xn[:, iv] = v + W[:, iv]
        if self.impulse_every and k % self.impulse_every == 0:
            Xn = Xn + self.du
        return Xn
