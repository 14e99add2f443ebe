"""
The onboard baseline estimator (paper A section 4): one filter, fed sensor measurements at their
own time stamps.  This is what the ROS ``estimator`` node and ``replay`` run; the batched
Monte Carlo in :mod:`insar_metrology.core.simulation` runs the same algorithm over many runs and
is tested equal to this one.

Algorithm, per measurement of one sensor at time ``t`` [s]:

1. predict from the last time to ``t`` (any ``dt >= 0``; ``Phi(dt)``, ``Q(dt)`` exact; with
   ``noise_spec: per_step`` a gap of two or more nominal steps is the composition of those steps,
   as the truth adds its noise once per step, then the remainder), and bound P by the covariance
   ceilings if any;
2. form the measurement: KF (paper A) ``Z = z - h(0)`` with the fixed ``H``; EKF
   ``z - h(x) + H(x) x`` with ``H(x)`` the Jacobian at the prediction;
3. gate the innovation with the chi^2 quantile of its dimension; the lock-out guard widens the
   gate or re-initialises P after ``lockout_count`` consecutive rejections of the sensor
   (:class:`insar_metrology.core.kalman.LockoutGuard`);
4. Joseph-form update.

Camera and laser are separate, sequential updates.  Outputs (:class:`BaselineOutput`) follow
eq. (8) and paper B's ``C_L``, ``C_J`` (eqs 6 and 9).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from insar_metrology.core import kalman
from insar_metrology.core.config import ScenarioConfig
from insar_metrology.core.frames import dcm_from_rotvec
from insar_metrology.core.geometry import Geometry
from insar_metrology.core.mast import MastModel
from insar_metrology.core.measurement import CAMERA_ROWS, LASER_ROWS, MeasurementModel, jacobian_batch

__all__ = ['FilterModel', 'BaselineOutput', 'BaselineEstimator', 'length_angle', 'length_angle_gradients',
           'SENSORS']

SENSORS = ('camera', 'laser')
_ROWS = {'camera': CAMERA_ROWS, 'laser': LASER_ROWS}


def length_angle(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    Baseline length ``L = |m|`` [m] and angle ``J = atan(m_z / sqrt(m_x^2 + m_y^2))`` [rad] to the
    ICS x-y plane (paper B eqs 3-4, with ``T_A1A2 = m`` in ICS axes).  Shapes (..., 3) -> (...).
    """
    m = np.asarray(m, dtype=float)
    return np.linalg.norm(m, axis=-1), np.arctan2(m[..., 2], np.hypot(m[..., 0], m[..., 1]))


def length_angle_gradients(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    Paper B's ``C_L`` (eq. 6) and ``C_J`` (eq. 9, with the minus signs of the derivative):
    ``dL = C_L dm``, ``dJ = C_J dm``; each shape (3,) [1] and [rad/m].
    """
    x, y, z = np.asarray(m, dtype=float)
    L2 = x * x + y * y + z * z
    Ls = np.hypot(x, y)
    C_L = np.array([x, y, z]) / np.sqrt(L2)
    C_J = np.array([-z * x / (L2 * Ls), -z * y / (L2 * Ls), Ls / L2])
    return C_L, C_J


@dataclass
class FilterModel:
    """
    Everything the estimator knows: its mast model, its measurement model, R, P0, gate settings.
    Built once from a :class:`ScenarioConfig` by :meth:`from_config`.
    """

    geom: Geometry
    mast: MastModel
    meas: MeasurementModel
    R: np.ndarray                 # (9, 9): camera (focal plane, m^2) then laser (m^2)
    P0: np.ndarray                # (16, 16)
    kind: str                     # 'kf' or 'ekf'
    q_scale: float
    gate: kalman.ChiSquareGate | None
    lockout_count: int
    lockout_action: str
    lockout_widen: float

    @classmethod
    def from_config(cls, cfg: ScenarioConfig) -> 'FilterModel':
        geom = Geometry.from_config(cfg.geometry)
        f = cfg.filter
        mast = MastModel.from_config(cfg.mast, cfg.simulation.dt_s, geom.m, geom.M,
                                     frequency_scale=f.frequency_scale, damping_scale=f.damping_scale)
        meas = MeasurementModel(geom, mast.T, cfg.camera.focal_length_m)
        R = np.diag([cfg.camera.centroid_sigma_m ** 2] * 6 + [cfg.laser.sigma_m ** 2] * 3)
        return cls(geom=geom, mast=mast, meas=meas, R=R, P0=initial_covariance(cfg), kind=f.kind,
                   q_scale=f.process_noise_scale,
                   gate=kalman.ChiSquareGate(f.gate_probability) if f.gate_enabled else None,
                   lockout_count=f.lockout_count, lockout_action=f.lockout_action,
                   lockout_widen=f.lockout_widen)

    def discretise(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The filter's ``Phi(dt)`` and ``Q(dt)`` (with its process-noise inflation)."""
        Phi, Q = self.mast.discretise(dt)
        return Phi, Q * self.q_scale

    def linearise(self, sensor: str, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Measurement rows of ``sensor`` in the linear form used by :func:`kalman.update`
        (``innovation = z_lin - H x``), for one state ``x`` (16,) or a batch (N, 16).

        :param z: raw measurement of the sensor: (6,) focal-plane coordinates [m] or (3,) laser
            vector [m] (or batched (N, 6) / (N, 3)).
        :return: ``(z_lin, H)``.
        """
        rows = _ROWS[sensor]
        if self.kind == 'kf':
            return z - self.meas.z0[rows], self.meas.H0[rows]
        if np.ndim(x) == 1:
            H = self.meas.jacobian(x)[rows]
            return z - self.meas.h(x)[rows] + H @ x, H
        H = jacobian_batch(self.meas, x)[:, rows]
        return z - self.meas.h(x)[:, rows] + np.einsum('kij,kj->ki', H, x), H


def initial_covariance(cfg: ScenarioConfig) -> np.ndarray:
    """
    ``P0 = diag(p_pos w, p_att I3, p_modal I10)`` (paper A section 5.1; ``w`` the per-axis
    weights ``initial.bias_pos_axis_weights``, 1 in paper A).
    """
    i = cfg.initial
    pos = [i.bias_pos_var_m2 * w for w in i.bias_pos_axis_weights]
    return np.diag(pos + [i.bias_att_var_rad2] * 3 + [i.modal_var] * 10)


@dataclass(frozen=True)
class BaselineOutput:
    """
    The estimator's output at time ``t``.

    :ivar t: time of the estimate [s].
    :ivar error: ``[dm (ICS, m); mu (OCS, rad)]`` = T x (eq. 8), shape (6,).
    :ivar error_cov: its covariance ``T P T^T``, (6, 6).
    :ivar m: estimated baseline vector, ICS origin -> OCS origin in ICS axes [m], (3,).
    :ivar M: estimated baseline attitude dcm_ocs_from_ics, (3, 3).
    :ivar length_m: ``|m|`` [m]; ``sigma_length_m`` its 1-sigma [m] by ``C_L``.
    :ivar angle_rad: baseline angle J [rad]; ``sigma_angle_rad`` its 1-sigma by ``C_J``.
    """

    t: float
    error: np.ndarray
    error_cov: np.ndarray
    m: np.ndarray
    M: np.ndarray
    length_m: float
    sigma_length_m: float
    angle_rad: float
    sigma_angle_rad: float


class BaselineEstimator:
    """
    Paper A's 16-state baseline filter, one run, measurements at arbitrary times.

    :param model: the :class:`FilterModel`.
    :param t0: time of the initial estimate ``x0 = 0``, ``P0`` [s].
    :param var_ceiling: optional covariance ceilings, shape (16,), in the squared units of each
        state: after every prediction a state whose variance exceeds its ceiling has its row and
        column of P scaled by ``sqrt(ceiling / variance)`` (a congruence ``S P S`` with a
        positive diagonal ``S``: P stays symmetric positive definite, the variance lands on the
        ceiling and the correlation coefficients are kept).  None: no ceilings.
    """

    def __init__(self, model: FilterModel, t0: float = 0.0,
                 var_ceiling: np.ndarray | None = None) -> None:
        self.model = model
        self.guard = kalman.LockoutGuard(model.lockout_count, model.lockout_action, model.lockout_widen)
        self.var_ceiling = None if var_ceiling is None else np.asarray(var_ceiling, dtype=float)
        self.ceiling_hits = 0            # predictions whose covariance was capped
        self._multi_step: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        # counters of the whole life of the filter (a reset keeps them)
        self.updates = {s: 0 for s in SENSORS}
        self.rejections = {s: 0 for s in SENSORS}
        self.reinits = 0
        self.last_nis = {s: float('nan') for s in SENSORS}
        self.reset(t0)

    def reset(self, t0: float) -> None:
        """Re-initialise: ``x = 0``, ``P = P0`` at ``t0`` [s]; counters kept."""
        n = self.model.P0.shape[0]
        self.x = np.zeros(n)
        self.P = self.model.P0.copy()
        self.t = float(t0)
        self.guard.reset()

    def predict_to(self, t: float) -> None:
        """Propagate to time ``t`` [s] (``t >= self.t``; a negative step raises ValueError)."""
        dt = float(t) - self.t
        if not dt >= 0.0:
            raise ValueError(f'cannot predict backwards: t = {t!r} < current time {self.t!r}')
        if dt > 0.0:
            Phi, Q = self._transition(dt)
            self.x, self.P = kalman.predict(self.x, self.P, Phi, Q)
            if self.var_ceiling is not None:
                self.P = self._cap(self.P)
            self.t = float(t)

    def _transition(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """
        ``(Phi, Q)`` over ``dt`` [s].  With ``per_step`` noise, ``Q`` is the covariance the truth
        adds in one nominal step ``dt0``; over ``n >= 2`` whole steps the filter composes them
        (``Phi_n = Phi^n``, ``Q_n = sum_i Phi^i Q Phi^iT``, by repeated squaring), then the
        remainder ``dt - n dt0`` by ``discretise``.  A single ``discretise(dt)`` would add
        ``Q dt / dt0`` at the end of the gap only: right for the bias random walk, but it leaves
        the modal amplitudes without the noise their rates carried during the gap (an
        over-confident P after an outage).  Below two steps, and for ``continuous`` noise (exact
        for any dt), ``discretise(dt)`` as it is.
        """
        mast = self.model.mast
        dt0 = mast.dt0
        n = int(dt / dt0 + 1e-9)
        if mast.noise_spec != 'per_step' or n < 2:
            return self.model.discretise(dt)
        Phi, Q = self._steps(n)
        rest = dt - n * dt0
        if rest > 1e-9 * dt0:
            Phi_r, Q_r = self.model.discretise(rest)
            Phi, Q = Phi_r @ Phi, kalman.symmetrise(Phi_r @ Q @ Phi_r.T + Q_r)
        return Phi, Q

    def _steps(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """``(Phi, Q)`` of ``n`` nominal steps (cached, at most 64 gap lengths)."""
        hit = self._multi_step.get(n)
        if hit is not None:
            return hit
        base = self.model.discretise(self.model.mast.dt0)
        out = None
        k = n
        while k:
            if k & 1:
                out = base if out is None else (base[0] @ out[0],
                                                 kalman.symmetrise(base[0] @ out[1] @ base[0].T + base[1]))
            k >>= 1
            if k:
                base = (base[0] @ base[0], kalman.symmetrise(base[0] @ base[1] @ base[0].T + base[1]))
        if len(self._multi_step) < 64:
            self._multi_step[n] = out
        return out

    def _cap(self, P: np.ndarray) -> np.ndarray:
        """Apply the covariance ceilings (see the class docstring) to P (16, 16)."""
        var = np.diag(P)
        over = var > self.var_ceiling
        if not over.any():
            return P
        self.ceiling_hits += 1
        s = np.ones(var.size)
        s[over] = np.sqrt(self.var_ceiling[over] / var[over])
        return kalman.symmetrise(s[:, None] * P * s[None, :])

    def predicted_output(self, t: float) -> BaselineOutput:
        """
        The output predicted to time ``t`` [s] (``t >= self.t``) without changing the filter:
        its state, covariance and time stay those of the last update (coasting).
        """
        saved = (self.x, self.P, self.t, self.ceiling_hits)
        try:
            self.predict_to(t)
            return self.output()
        finally:
            self.x, self.P, self.t, self.ceiling_hits = saved

    def update(self, sensor: str, t: float, z: np.ndarray, mask: np.ndarray | None = None
               ) -> kalman.UpdateResult:
        """
        Predict to ``t`` and fuse one measurement of ``sensor`` ('camera' or 'laser').

        :param z: raw measurement: camera (6,) ``[x1, y1, x2, y2, x3, y3]`` on the focal plane [m];
            laser (3,) ``v`` in ATT axes [m].
        :param mask: camera only: (6,) bool, rows present (markers in the field of view).
        """
        self.predict_to(t)
        model = self.model
        rows = _ROWS[sensor]
        z = np.asarray(z, dtype=float)
        if mask is not None:
            z = np.where(mask, z, 0.0)
        z_lin, H = model.linearise(sensor, self.x, z)
        R = model.R[rows, rows]
        if model.gate is None:
            threshold = np.inf
        else:
            dim = int(np.sum(mask)) if mask is not None else z.size
            threshold = self.guard.threshold(sensor, model.gate.threshold(dim)) if dim else np.inf
        res = kalman.update(self.x, self.P, z_lin, H, R, gate=threshold, mask=mask)
        self.last_nis[sensor] = res.nis
        if res.accepted:
            self.x, self.P = res.x, res.P
            self.updates[sensor] += 1
        else:
            self.rejections[sensor] += 1
        if model.gate is not None and self.guard.record(sensor, res.accepted) == 'reinit':
            self.P = model.P0.copy()
            self.reinits += 1
        return res

    def update_camera(self, t: float, xy: np.ndarray, visible: np.ndarray) -> kalman.UpdateResult:
        """Fuse a camera frame: ``xy`` (3, 2) focal-plane coordinates [m], ``visible`` (3,) bool."""
        mask = np.repeat(np.asarray(visible, dtype=bool), 2)
        return self.update('camera', t, np.asarray(xy, dtype=float).reshape(6), mask)

    def update_laser(self, t: float, v: np.ndarray) -> kalman.UpdateResult:
        """Fuse a laser vector ``v`` (3,) [m], ATT axes."""
        return self.update('laser', t, v)

    def output(self) -> BaselineOutput:
        """Eq. (8) and the derived baseline, length and angle with their 1-sigma."""
        T = self.model.mast.T
        e = T @ self.x
        E = kalman.symmetrise(T @ self.P @ T.T)
        m = self.model.geom.m + e[:3]
        M = dcm_from_rotvec(e[3:]) @ self.model.geom.M
        C_L, C_J = length_angle_gradients(m)
        length, angle = length_angle(m)
        return BaselineOutput(t=self.t, error=e, error_cov=E, m=m, M=M, length_m=float(length),
                              sigma_length_m=float(np.sqrt(C_L @ E[:3, :3] @ C_L)),
                              angle_rad=float(angle), sigma_angle_rad=float(np.sqrt(C_J @ E[:3, :3] @ C_J)))
