"""
The onboard baseline estimator (paper A section 4): one filter, fed sensor measurements at their
own time stamps.  This is what the ROS ``estimator`` node and ``replay`` run.

:class:`BaselineEstimator` is :class:`insar_metrology.core.driver.FilterDriver` with one run: the
batched Monte Carlo (:mod:`insar_metrology.core.simulation`) runs the same driver over many runs
(and is tested equal to this one).  Algorithm, per measurement set at time ``t`` [s]:

1. predict from the last time to ``t`` (any ``dt >= 0``; ``Phi(dt)``, ``Q(dt)`` exact; with
   ``noise_spec: per_step`` a gap of two or more nominal steps is the composition of those steps,
   as the truth adds its noise once per step, then the remainder), and bound P by the covariance
   ceilings if any;
2. form the measurement: KF (paper A) ``Z = z - h(0)`` with the fixed ``H``; EKF
   ``z - h(x) + H(x) x`` with ``H(x)`` the Jacobian at the current state (the prediction for
   the camera, the camera-updated state for the laser of the same set);
3. gate each sensor's innovation with the chi^2 quantile of its dimension; the lock-out guard
   widens the gate or re-initialises P after ``lockout_count`` consecutive rejections of the
   sensor (:class:`insar_metrology.core.kalman.LockoutGuard`);
4. Joseph-form update.

Camera and laser are sequential updates, camera first (with the fixed ``H`` computed as one joint
update when both pass their gates: the same result, see :func:`kalman.update_blocks`).  Outputs
(:class:`BaselineOutput`) follow eq. (8) and paper B's ``C_L``, ``C_J`` (eqs 6 and 9).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from insar_metrology.core import kalman
from insar_metrology.core.config import ScenarioConfig
from insar_metrology.core.driver import SENSOR_ROWS, SENSORS, FilterDriver, SensorUpdate
from insar_metrology.core.frames import dcm_from_rotvec
from insar_metrology.core.geometry import Geometry
from insar_metrology.core.mast import MastModel
from insar_metrology.core.measurement import MeasurementModel, jacobian_batch

__all__ = ['FilterModel', 'BaselineOutput', 'BaselineEstimator', 'length_angle', 'length_angle_gradients',
           'output_with_covariance', 'SENSORS', 'SensorUpdate']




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
        rows = SENSOR_ROWS[sensor]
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


def _sigmas(m: np.ndarray, E: np.ndarray) -> tuple[float, float]:
    """The 1-sigma [m], [rad] of the length and angle of the baseline ``m`` by ``C_L``, ``C_J`` from the covariance ``E`` (6, 6)."""
    C_L, C_J = length_angle_gradients(m)
    return float(np.sqrt(C_L @ E[:3, :3] @ C_L)), float(np.sqrt(C_J @ E[:3, :3] @ C_J))


def output_with_covariance(out: BaselineOutput, E: np.ndarray) -> BaselineOutput:
    """``out`` with the error covariance ``E`` (6, 6) and the length and angle sigmas from it."""
    sigma_length, sigma_angle = _sigmas(out.m, E)
    return dataclasses.replace(out, error_cov=E, sigma_length_m=sigma_length, sigma_angle_rad=sigma_angle)


class BaselineEstimator(FilterDriver):
    """
    Paper A's 16-state baseline filter, one run, measurements at arbitrary times: the
    :class:`~insar_metrology.core.driver.FilterDriver` with ``runs = 1`` (its prediction,
    ceilings, gate, lock-out guard and counters), in the units of one run.

    :param model: the :class:`FilterModel`.
    :param t0: time of the initial estimate ``x0 = 0``, ``P0`` [s].
    :param var_ceiling: optional covariance ceilings, shape (16,), in the squared units of each
        state, applied after every prediction (:func:`kalman.cap_variances`: a state whose
        variance exceeds its ceiling has its row and column of P scaled by
        ``sqrt(ceiling / variance)``).  None: no ceilings.
    """

    def __init__(self, model: FilterModel, t0: float = 0.0,
                 var_ceiling: np.ndarray | None = None) -> None:
        super().__init__(model, runs=1, t0=t0, var_ceiling=var_ceiling)

    @property
    def x(self) -> np.ndarray:
        """The state estimate (16,), a view: writing into it writes the filter's state."""
        return self.X[0]

    @x.setter
    def x(self, value: np.ndarray) -> None:
        self.X = np.array(value, dtype=float).reshape(1, self.X.shape[1])

    @property
    def P(self) -> np.ndarray:
        """Its covariance (16, 16), a view like :attr:`x`."""
        return self.Pg[0]

    @P.setter
    def P(self, value: np.ndarray) -> None:
        self.Pg = np.array(value, dtype=float).reshape(1, *self.Pg.shape[1:])

    def cap(self, P: np.ndarray) -> np.ndarray:
        """P (16, 16) under the covariance ceilings (P itself if none applies or there are none)."""
        return P if self.var_ceiling is None else kalman.cap_variances(P, self.var_ceiling)[0]

    def update(self, sensor: str, t: float, z: np.ndarray, mask: np.ndarray | None = None) -> SensorUpdate:
        """
        Predict to ``t`` and fuse one measurement of ``sensor`` ('camera' or 'laser').

        :param z: raw measurement: camera (6,) ``[x1, y1, x2, y2, x3, y3]`` on the focal plane [m];
            laser (3,) ``v`` in ATT axes [m].
        :param mask: camera only: (6,) bool, rows present (markers in the field of view).
        :return: its :class:`SensorUpdate` (NIS, accepted, dimension).
        """
        if sensor not in SENSORS:
            raise ValueError(f"sensor must be one of {SENSORS}, got {sensor!r}")
        z = np.asarray(z, dtype=float)
        mask = None if mask is None else np.asarray(mask, dtype=bool)
        return self.fuse(t, [(sensor, z, mask)])[0]

    def update_camera(self, t: float, xy: np.ndarray, visible: np.ndarray) -> SensorUpdate:
        """Fuse a camera frame: ``xy`` (3, 2) focal-plane coordinates [m], ``visible`` (3,) bool."""
        return self.fuse(t, [_camera_part(xy, visible)])[0]

    def update_laser(self, t: float, v: np.ndarray) -> SensorUpdate:
        """Fuse a laser vector ``v`` (3,) [m], ATT axes."""
        return self.fuse(t, [('laser', np.asarray(v, dtype=float).reshape(3), None)])[0]

    def update_set(self, t: float, camera: tuple[np.ndarray, np.ndarray] | None = None,
                   laser: np.ndarray | None = None) -> dict[str, SensorUpdate]:
        """
        Fuse the measurements of one stamp: the camera frame ``(xy (3, 2), visible (3,))``, then
        the laser vector (3,), either may be None.  The same as :meth:`update_camera` then
        :meth:`update_laser` at ``t``; nothing (not even the prediction) if both are None.

        :return: sensor -> its :class:`SensorUpdate`, for the sensors given.
        """
        if laser is not None:
            laser = ('laser', np.asarray(laser, dtype=float).reshape(3), None)
        if camera is None:
            return {} if laser is None else {'laser': self.fuse(t, [laser])[0]}
        camera = _camera_part(camera[0], camera[1])
        if laser is None:
            return {'camera': self.fuse(t, [camera])[0]}
        res_camera, res_laser = self.fuse(t, [camera, laser])
        return {'camera': res_camera, 'laser': res_laser}

    def output(self) -> BaselineOutput:
        """Eq. (8) and the derived baseline, length and angle with their 1-sigma."""
        return self._output(self.x, self.P, self.t)

    def predicted_output(self, t: float) -> BaselineOutput:
        """
        The output predicted to time ``t`` [s] (``t >= self.t``) without changing the filter:
        its state, covariance and time stay those of the last update (coasting).
        """
        X, Pg = self.predicted(t)
        return self._output(X[0], Pg[0], float(t))

    def _output(self, x: np.ndarray, P: np.ndarray, t: float) -> BaselineOutput:
        T = self.model.mast.T
        e = T @ x
        E = kalman.symmetrise(T @ P @ T.T)
        m = self.model.geom.m + e[:3]
        M = dcm_from_rotvec(e[3:]) @ self.model.geom.M
        length, angle = length_angle(m)
        sigma_length, sigma_angle = _sigmas(m, E)
        return BaselineOutput(t=t, error=e, error_cov=E, m=m, M=M, length_m=float(length), sigma_length_m=sigma_length,
                              angle_rad=float(angle), sigma_angle_rad=sigma_angle)


# visible markers (3,) bool, as bytes -> the camera's component mask (6,), None if all are visible
_CAMERA_MASKS = {np.array(v, dtype=bool).tobytes(): None if all(v) else np.repeat(np.array(v, dtype=bool), 2)
                 for v in np.ndindex(2, 2, 2)}
for _mask in _CAMERA_MASKS.values():
    if _mask is not None:
        _mask.flags.writeable = False             # shared by every frame with that pattern


def _camera_part(xy: np.ndarray, visible: np.ndarray) -> tuple[str, np.ndarray, np.ndarray | None]:
    """``('camera', z (6,), mask (6,) or None if every marker is visible)`` of a camera frame."""
    visible = np.asarray(visible, dtype=bool)
    mask = _CAMERA_MASKS.get(visible.tobytes(), False)
    if mask is False:
        raise ValueError(f'visible must be 3 flags (one per marker), got shape {visible.shape}')
    return 'camera', np.asarray(xy, dtype=float).reshape(6), mask
