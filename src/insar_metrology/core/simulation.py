"""
Closed-loop Monte Carlo simulation of the metrology system and its estimator, batched over runs.

Every array carries the run as its first (or second, after the step) axis; Python loops run
over time steps, none over runs.  Four parts, each a function of the one before:

1. truth (:func:`simulate_truth`): ``X_k = Phi X_{k-1} + w_k`` (+ thruster impulse; + the
   nonlinear roll mode if enabled), ``t_k = k dt``;
2. measurements (:func:`simulate_measurements`): the sensors that fire at ``k``; ``linear`` model
   ``z = h(0) + H X + U``; ``exact`` model the true nonlinear geometry (with the run's structural
   errors) through the camera and the laser;
3. filter (:func:`run_filter`): the estimator's own driver
   (:class:`insar_metrology.core.driver.FilterDriver`, the one :class:`BaselineEstimator` is)
   over all runs: predict to ``t_k`` under the covariance ceilings, then the camera update, then
   the laser update, each gated, with the lock-out guard (tested equal to the single-run
   estimator to 1e-12, ceilings binding and lock-outs firing included);
4. bound (:func:`posterior_bound`): the posterior CRLB along the true trajectories.

Truth seen by the estimator.  Static structural errors are unobservable (paper A, below eq. 4):
the best the estimator can do is the *apparent* state ``X_app = X - [s6; 0]`` with ``s6`` the
structural part of eq. (3)-(4).  NEES, RMSE and the CRLB use ``X_app``; the structural part is
reported separately (``structural_*``).

Metrics (``settle_s`` <= t), each an RMSE over runs and settled steps:

- the estimation error of paper A's outputs ``[dm; mu]`` (eq. 8): the baseline vector error ``dm``
  per ICS axis (``position_rmse_mm_xyz``, the three curves of paper A's Fig. 5; ``x`` is Fig. 4)
  and the **pointing** error ``mu`` of ``M`` (eq. 4, OCS axes) per axis
  (``pointing_rmse_arcsec_xyz``, the three curves of Fig. 6: "基线指向用坐标系转换矩阵M表示", the
  pointing is the matrix M).  ``pointing_rmse_arcsec`` is the RMS over the three axes pooled,
  ``sqrt(mean(mu_x^2 + mu_y^2 + mu_z^2) / 3)``: the size of one of Fig. 6's curves, not of
  ``|mu|`` (which is sqrt(3) larger);
- paper B's baseline length error ``|m_hat| - |m|`` (``length_rmse_mm``, eq. 3) and baseline
  angle error ``J(m_hat) - J(m)`` (``baseline_angle_rmse_arcsec``, eq. 4: the angle of the
  baseline to the horizontal plane, not paper A's pointing).  NEES/NIS fractions: fraction of steps (all k >= 1) whose run-averaged NEES (16 dof) /
NIS (the camera and laser NIS of the step summed, with their summed dof) lies inside the two-sided
95 % chi^2 band.  CRLB: the posterior Cramer-Rao bound by Tichavsky's recursion in covariance
form along the true trajectories, ``P_{k}^-1 = (Phi P_{k-1} Phi' + Q)^-1 + E[H_k' R^-1 H_k]``
(equal to the Riccati covariance for the linear model); ``crlb_ratio = RMSE / sqrt(mean bound)``.
The sums over runs and steps are taken by blocks of steps (:class:`MetricSums`), so the batched
loop can reduce every run's states as it goes instead of recording them (``records=False``:
the per-run series of the kept runs only, the metrics the same bit for bit).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from insar_metrology.core import kalman
from insar_metrology.core.config import ScenarioConfig, sensor_decimation
from insar_metrology.core.configtools import ConfigError
from insar_metrology.core.driver import SENSOR_ROWS, SENSORS, FilterDriver, variance_ceilings
from insar_metrology.core.estimator import FilterModel, length_angle
from insar_metrology.core.frames import ARCSEC, dcm_from_rotvec
from insar_metrology.core.mast import MastModel
from insar_metrology.core.measurement import Camera, Laser, jacobian_batch
from insar_metrology.core.state import BIAS
from insar_metrology.core.truth import MastTruth, SensorTruth, StructuralErrors, draw_structural, stream

__all__ = ['SimResult', 'simulate', 'TruthModel', 'Truth', 'SensorStream', 'FilterHistory', 'simulate_truth',
           'simulate_measurements', 'run_filter', 'posterior_bound', 'PER_RUN_SERIES', 'MetricSums', 'metric_sums',
           'compute_metrics', 'kept_runs_only']



@dataclass
class TruthModel:
    """The truth side: mast (unscaled), sensors and structural-error statistics."""

    mast: MastModel
    camera: Camera
    laser: Laser
    cfg: ScenarioConfig

    @classmethod
    def from_config(cls, cfg: ScenarioConfig, fm: FilterModel) -> 'TruthModel':
        mast = MastModel.from_config(cfg.mast, cfg.simulation.dt_s, fm.geom.m, fm.geom.M)
        return cls(mast=mast,
                   camera=Camera(cfg.camera.focal_length_m, cfg.camera.centroid_sigma_m,
                                 cfg.camera.fov_half_angle_rad),
                   laser=Laser(cfg.laser.sigma_m), cfg=cfg)


#: The per-run series of a :class:`SimResult` (besides ``accepted``): every run's, or with
#: ``records=False`` the kept runs' only.
PER_RUN_SERIES = ('x_true', 'x_filt', 'nees', 'nis', 'nis_dof', 'P_diag')


@dataclass
class SimResult:
    """
    Outcome of :func:`simulate`.  Arrays are indexed ``[step, run, ...]`` with step 0 = t0.  With
    ``records=False`` the per-run series (:data:`PER_RUN_SERIES`, ``accepted``) hold the kept runs
    only (``n_keep`` on the run axis, the runs of ``kept_P``); ``metrics`` are over every run.
    """

    cfg: ScenarioConfig
    runs: int
    steps: int
    seed: int
    t: np.ndarray                  # (K+1,) [s]
    x_true: np.ndarray             # (K+1, N, 16) apparent true state X_app
    x_filt: np.ndarray             # (K+1, N, 16) estimate (a step without measurements: the prediction)
    nees: np.ndarray               # (K+1, N)
    nis: np.ndarray                # (K+1, N) camera + laser NIS of the step
    nis_dof: np.ndarray            # (K+1, N)
    crlb: np.ndarray               # (K+1, 16, 16) posterior CRLB
    P_diag: np.ndarray             # (K+1, N, 16) filter variances
    kept_P: np.ndarray             # (K+1, n_keep, 16, 16) full P of the first runs
    kept_x_pred: np.ndarray        # (K+1, n_keep, 16)
    kept_P_pred: np.ndarray        # (K+1, n_keep, 16, 16) prediction, under the covariance ceilings
    structural: np.ndarray         # (N, 6) s6 per run (structural offset of [dm; mu])
    accepted: dict                 # sensor -> (K+1, N) bool (True where no measurement)
    raw_run0: dict                 # sensor -> (z (K+1, m), mask (K+1, m), fired (K+1,))
    wall_s: float
    fm: FilterModel = field(repr=False, default=None)
    metrics: dict = field(default_factory=dict)


def _information_update(P_prior: np.ndarray, info: np.ndarray) -> np.ndarray:
    """
    ``(P_prior^-1 + info)^-1`` without inverting ``P_prior``: factor ``info = U^T U`` (eigen-
    decomposition, rank-revealing) and apply one Joseph update with the pseudo-measurement
    ``H = U``, ``R = I``.
    """
    e, V = np.linalg.eigh(kalman.symmetrise(info))
    keep = e > 1e-14 * max(e.max(), 0.0)
    if not keep.any():
        return P_prior
    U = np.sqrt(e[keep])[:, None] * V[:, keep].T
    res = kalman.update(np.zeros(P_prior.shape[0]), P_prior, np.zeros(U.shape[0]), U, np.eye(U.shape[0]))
    return res.P


@dataclass
class Truth:
    """
    The true trajectories of the runs.

    :ivar X: true states, (K+1, N, 16), step 0 = t0.
    :ivar offset: ``[s6; 0]`` per run, (N, 16): the apparent state is ``X - offset``.
    :ivar structural: the runs' structural errors.
    """

    X: np.ndarray
    offset: np.ndarray
    structural: StructuralErrors


@dataclass
class SensorStream:
    """
    One sensor's measurements of every run.

    :ivar fired: (K+1,) bool, the steps at which it measured.
    :ivar z: (K+1, N, m) raw measurements (NaN where it did not fire or a marker was out of view).
    :ivar mask: (K+1, N, m) bool, the components present.
    """

    fired: np.ndarray
    z: np.ndarray
    mask: np.ndarray


@dataclass
class FilterHistory:
    """What :func:`run_filter` records per step (see :class:`SimResult` for the shapes)."""

    x_filt: np.ndarray
    nees: np.ndarray
    nis: np.ndarray
    nis_dof: np.ndarray
    P_diag: np.ndarray
    kept_P: np.ndarray
    kept_x_pred: np.ndarray
    kept_P_pred: np.ndarray
    accepted: dict


def simulate_truth(cfg: ScenarioConfig, fm: FilterModel, truth: TruthModel, runs: int, steps: int,
                   seed: int) -> Truth:
    """
    The truth: per-run structural errors (eqs 3-4, first order), the initial state and ``steps``
    steps of the mast (random streams ``'structural'`` and ``'truth'`` of ``seed``).
    """
    structural = draw_structural(cfg, fm.geom, stream(seed, 'structural'), runs)
    n = fm.P0.shape[0]
    offset = np.zeros((runs, n))
    offset[:, BIAS] = structural.s6
    rng = stream(seed, 'truth')
    mast = MastTruth(cfg, truth.mast)
    X = np.empty((steps + 1, runs, n))
    X[0] = mast.initial(rng, runs, fm.P0)
    for k in range(1, steps + 1):
        X[k] = mast.step(X[k - 1], k, rng)
    return Truth(X, offset, structural)


def simulate_measurements(cfg: ScenarioConfig, fm: FilterModel, truth: Truth, seed: int
                          ) -> dict[str, SensorStream]:
    """
    Every sensor at its rate (:func:`sensor_decimation`), from the true outboard pose as the ROS
    sensor nodes measure it: ``linear`` model ``z = h(0) + H X + U``; ``exact`` model the true
    nonlinear geometry (with the run's structural errors) through the camera and the laser
    (random streams ``'camera'`` and ``'laser'`` of ``seed``).
    """
    sensors = SensorTruth(cfg, truth.structural)
    every = sensor_decimation(cfg)
    exact = cfg.simulation.measurement_model == 'exact'
    rng = {s: stream(seed, s) for s in SENSORS}
    K1, N, _ = truth.X.shape
    width = {s: SENSOR_ROWS[s].stop - SENSOR_ROWS[s].start for s in SENSORS}
    out = {s: SensorStream(np.zeros(K1, dtype=bool), np.full((K1, N, width[s]), np.nan),
                           np.zeros((K1, N, width[s]), dtype=bool)) for s in SENSORS}
    geom = fm.geom
    for k in range(1, K1):
        fired = [s for s in SENSORS if k % every[s] == 0]
        if not fired:
            continue
        e_pose = truth.X[k] @ fm.mast.T.T                       # [dm; mu] = T X (eq. 8)
        view = None
        if exact:
            view = sensors.view(geom.m + e_pose[:, :3], dcm_from_rotvec(e_pose[:, 3:]) @ geom.M)
        for s in fired:
            st = out[s]
            st.z[k], st.mask[k] = sensors.measure(s, e_pose, view, rng[s])
            st.fired[k] = True
    return out


def run_filter(cfg: ScenarioConfig, fm: FilterModel, x_app: np.ndarray, streams: dict[str, SensorStream],
               t: np.ndarray, keep_runs: int, progress: Callable[[int, int], None] | None = None
               ) -> FilterHistory:
    """
    The estimator on every run: one :class:`FilterDriver` over the runs, fed each stamp's
    measurements (camera, then laser) as the node is, under the configured covariance ceilings.
    At a step without measurements the stored estimate is the prediction from the last update
    (the node's coasting); the filter itself moves on at the next measurement.  With the fixed
    ``H`` of the linear model, runs share covariance groups (exact, and much cheaper).
    """
    K1, N, n = x_app.shape
    n_keep = min(keep_runs, N)
    exact = cfg.simulation.measurement_model == 'exact'
    drv = FilterDriver(fm, runs=N, var_ceiling=variance_ceilings(cfg, fm.P0),
                       shared_covariance=fm.kind == 'kf' and not exact)
    h = FilterHistory(x_filt=np.zeros((K1, N, n)), nees=np.zeros((K1, N)), nis=np.zeros((K1, N)),
                      nis_dof=np.zeros((K1, N), dtype=int), P_diag=np.zeros((K1, N, n)),
                      kept_P=np.zeros((K1, n_keep, n, n)), kept_x_pred=np.zeros((K1, n_keep, n)),
                      kept_P_pred=np.zeros((K1, n_keep, n, n)),
                      accepted={s: np.ones((K1, N), dtype=bool) for s in SENSORS})
    X, Pg = drv.X, drv.Pg
    h.kept_P_pred[0] = Pg[drv.gid[:n_keep]]
    for k in range(K1):
        parts = [(s, st.z[k], st.mask[k]) for s, st in streams.items() if k and st.fired[k]]
        if parts:
            drv.predict_to(t[k])
            h.kept_x_pred[k], h.kept_P_pred[k] = drv.X[:n_keep], drv.Pg[drv.gid[:n_keep]]
            for (s, _, _), res in zip(parts, drv.fuse(t[k], parts)):
                h.nis[k] += res.nis
                h.nis_dof[k] += res.dim
                h.accepted[s][k] = res.accepted
            X, Pg = drv.X, drv.Pg
        elif k:
            X, Pg = drv.predicted(t[k])
            h.kept_x_pred[k], h.kept_P_pred[k] = X[:n_keep], Pg[drv.gid[:n_keep]]
        h.x_filt[k] = X
        h.P_diag[k] = np.diagonal(Pg, axis1=1, axis2=2)[drv.gid]
        h.kept_P[k] = Pg[drv.gid[:n_keep]]
        h.nees[k] = kalman.nees_grouped(x_app[k] - X, drv.gid, Pg)
        if progress is not None and k and (k % 100 == 0 or k == K1 - 1):
            progress(k, K1 - 1)
    return h


def posterior_bound(fm: FilterModel, truth: TruthModel, x_app: np.ndarray, streams: dict[str, SensorStream],
                    exact: bool) -> np.ndarray:
    """
    The posterior Cramer-Rao bound (K+1, 16, 16) by Tichavsky's recursion in covariance form
    along the true (apparent) trajectories: ``P_k^-1 = (Phi P_{k-1} Phi' + Q)^-1 + E[H_k' R^-1 H_k]``
    with the truth's ``Phi``, ``Q`` and the measurements' masks (the Fisher information of the
    exact model at each run's state, averaged over runs).
    """
    K1, N, n = x_app.shape
    Phi, Q = truth.mast.discretise(truth.cfg.simulation.dt_s)
    Rinv = {s: np.linalg.inv(fm.R[SENSOR_ROWS[s], SENSOR_ROWS[s]]) for s in SENSORS}
    info_linear = {s: fm.meas.H0[SENSOR_ROWS[s]].T @ Rinv[s] @ fm.meas.H0[SENSOR_ROWS[s]] for s in SENSORS}
    crlb = np.zeros((K1, n, n))
    C = crlb[0] = fm.P0
    for k in range(1, K1):
        info = np.zeros((n, n))
        for s, st in streams.items():
            if not st.fired[k]:
                continue
            mask = st.mask[k]
            if exact:
                Hm = jacobian_batch(fm.meas, x_app[k])[:, SENSOR_ROWS[s]] * mask[:, :, None]
                info += Hm.reshape(-1, n).T @ (Rinv[s] @ Hm).reshape(-1, n) / N
            elif mask.all():
                info += info_linear[s]
        C = crlb[k] = _information_update(Phi @ C @ Phi.T + Q, info)
    return crlb


def simulate(cfg: ScenarioConfig, runs: int = 100, seed: int | None = None,
             duration_s: float | None = None, keep_runs: int = 10,
             progress: Callable[[int, int], None] | None = None, records: bool = True) -> SimResult:
    """
    Run ``runs`` Monte Carlo runs of the closed loop, batched: the truth
    (:func:`simulate_truth`), the measurements (:func:`simulate_measurements`), the filter
    (:func:`run_filter`) and the bound (:func:`posterior_bound`), then the metrics.  A scenario
    that :func:`insar_metrology.core.batch.batchable` accepts (linear sensors, ``kf``) runs as
    :func:`insar_metrology.core.batch.simulate_cases` of one case (the same closed loop, tested
    equal to this one and to the single-run estimator; a campaign's chunk is that call over cases).

    :param cfg: the scenario.
    :param runs: number of runs N >= 1.
    :param seed: overrides ``cfg.simulation.seed``.
    :param duration_s: overrides ``cfg.simulation.duration_s`` [s].
    :param keep_runs: full covariances (and predictions, for the smoother) are kept for this many
        runs (memory: 16 kB per step and run).
    :param progress: called as ``progress(k, K)`` every 100 steps of the filter.
    :param records: False: the per-run series (``x_true``, ``x_filt``, ``P_diag``, ``nees``,
        ``nis``, ``nis_dof``, ``accepted``) of the kept runs only (the first ``keep_runs``), the
        metrics still over every run and the same (see :class:`SimResult`).
    """
    if runs < 1:
        raise ValueError(f'runs must be >= 1, got {runs}')
    wall0 = time.perf_counter()
    sim = cfg.simulation
    seed = sim.seed if seed is None else int(seed)
    duration = sim.duration_s if duration_s is None else float(duration_s)
    from insar_metrology.core.batch import batchable, simulate_cases
    if batchable(cfg):                  # linear KF: the cross-case batched loop with one case
        return simulate_cases([cfg], int(runs), [seed], duration, keep_runs, progress, records=records)[0]
    K = int(round(duration / sim.dt_s))
    t = np.arange(K + 1) * sim.dt_s
    fm = FilterModel.from_config(cfg)
    truth_model = TruthModel.from_config(cfg, fm)
    truth = simulate_truth(cfg, fm, truth_model, int(runs), K, seed)
    streams = simulate_measurements(cfg, fm, truth, seed)
    x_app = truth.X - truth.offset
    del truth.X                                           # only the apparent state is kept
    h = run_filter(cfg, fm, x_app, streams, t, keep_runs, progress)
    crlb = posterior_bound(fm, truth_model, x_app, streams, sim.measurement_model == 'exact')
    raw0 = {s: (st.z[:, 0], st.mask[:, 0], st.fired) for s, st in streams.items()}
    result = SimResult(cfg=cfg, runs=int(runs), steps=K, seed=seed, t=t, x_true=x_app, x_filt=h.x_filt,
                       nees=h.nees, nis=h.nis, nis_dof=h.nis_dof, crlb=crlb, P_diag=h.P_diag,
                       kept_P=h.kept_P, kept_x_pred=h.kept_x_pred, kept_P_pred=h.kept_P_pred,
                       structural=truth.structural.s6, accepted=h.accepted, raw_run0=raw0, wall_s=0.0, fm=fm)
    result.wall_s = time.perf_counter() - wall0
    result.metrics = compute_metrics(result)
    return result if records else kept_runs_only(result)


def kept_runs_only(r: SimResult) -> SimResult:
    """``r`` with its per-run series cut to its kept runs (``records=False``; the metrics kept)."""
    n = r.kept_P.shape[1]
    cut = {name: getattr(r, name)[:, :n] for name in PER_RUN_SERIES}
    return dataclasses.replace(r, **cut, accepted={s: a[:, :n] for s, a in r.accepted.items()})


def _length_angle_errors(fm: FilterModel, x_est: np.ndarray, x_ref: np.ndarray):
    Tp = fm.mast.T[:3]
    L_e, J_e = length_angle(fm.geom.m + x_est @ Tp.T)
    L_r, J_r = length_angle(fm.geom.m + x_ref @ Tp.T)
    return L_e - L_r, J_e - J_r


def _length_angle_differences(m0: np.ndarray, dm_est: np.ndarray, dm_ref: np.ndarray):
    """``L(m0 + dm_est) - L(m0 + dm_ref)`` and the same of ``J`` (:func:`length_angle`, elementwise)."""
    def la(dm):
        x, y, z = m0[0] + dm[..., 0], m0[1] + dm[..., 1], m0[2] + dm[..., 2]
        x *= x                                           # (in place on the fresh temporaries: the same values)
        y *= y
        h2 = np.add(x, y, out=x)
        z2 = np.multiply(z, z, out=y)
        z2 += h2
        return np.sqrt(z2, out=z2), np.arctan2(z, np.sqrt(h2, out=h2), out=z)
    L_e, J_e = la(dm_est)
    L_r, J_r = la(dm_ref)
    L_e -= L_r
    J_e -= J_r
    return L_e, J_e


def fraction_in_band(values_sum: np.ndarray, dof_sum: np.ndarray, runs: int, p: float = 0.95) -> float:
    """
    Fraction of steps whose run-averaged statistic ``values_sum / runs`` lies in the two-sided
    ``p`` chi^2 band of ``dof_sum`` total degrees of freedom (steps with no dof are skipped).
    """
    ok = dof_sum > 0
    lo, hi = kalman.chi2_band_total(dof_sum[ok], runs, p)
    avg = values_sum[ok] / runs
    return float(np.mean((avg >= lo) & (avg <= hi)))


class MetricSums:
    """
    What :func:`compute_metrics` reduces over the runs and steps: the states' errors as running
    sums over blocks of steps (:meth:`add`), so that a simulation need not keep every run's states
    (:func:`insar_metrology.core.batch.simulate_cases` with ``records=False``), and the NEES, NIS
    and rejections (small: a number per step and run) at once (:meth:`add_steps`).  The blocks are
    those of :func:`insar_metrology.core.batch.metric_blocks` (a function of the runs and steps
    only): the same blocks from the full records (:func:`compute_metrics`) or from the loop's
    give the same sums, bit for bit.
    """

    def __init__(self, fm: FilterModel, t: np.ndarray, settle_s: float) -> None:
        settled = t >= settle_s
        settled[0] = False
        # the first settled step (the grid increases: the settled steps are its tail; none: K+1)
        self.k_settled = int(np.argmax(settled)) if settled.any() else settled.size
        self.TT = np.ascontiguousarray(fm.mast.T.T)                      # (the BLAS is faster on C order)
        self.m0 = fm.geom.m
        self.nees = self.nis = self.nis_dof = None   # per step: the NEES, NIS and its dof summed over the runs
        self.rejected: dict = {}                  # per sensor: the rejected updates (:meth:`add_steps`)
        self.sq_L = self.sq_J = 0.0               # settled steps: squared length, angle errors summed
        self.sq6 = np.zeros(6)                    # and those of [dm; mu] per axis
        self.count = np.int64(0)                  # settled (step, run) pairs (none: the RMSEs NaN)

    def add(self, k: int, x_true: np.ndarray, x_filt: np.ndarray) -> None:
        """Steps ``k .. k + b - 1`` (k >= 1) of every run: the true and estimated states (b, N, 16), C order."""
        first = max(0, self.k_settled - k)
        if first >= x_true.shape[0]:
            return
        e_est = x_filt[first:].reshape(-1, 16) @ self.TT                  # [dm; mu] = T X (eq. 8)
        e_ref = x_true[first:].reshape(-1, 16) @ self.TT
        dL, dJ = _length_angle_differences(self.m0, e_est[:, :3], e_ref[:, :3])
        self.sq_L += float(dL @ dL)
        self.sq_J += float(dJ @ dJ)
        err6 = np.subtract(e_est, e_ref, out=e_est)
        self.sq6 += np.ones(err6.shape[0]) @ np.square(err6, out=err6)
        self.count += err6.shape[0]

    def add_steps(self, nees: np.ndarray, nis: np.ndarray, nis_dof: np.ndarray, accepted: dict) -> None:
        """Every step and run (K+1, N): the NEES, NIS and its dof summed over the runs, the rejections counted."""
        ones = np.ones(nees.shape[1])
        self.nees = nees @ ones
        self.nis = nis @ ones
        self.nis_dof = nis_dof.sum(axis=1)
        self.rejected = {s: int((~a[1:]).sum()) for s, a in accepted.items()}


def metric_sums(r: SimResult) -> MetricSums:
    """:class:`MetricSums` of a result's full records (every run), by the blocks of steps of the loop."""
    from insar_metrology.core.batch import metric_blocks
    sums = MetricSums(r.fm, r.t, r.cfg.simulation.settle_s)
    for k, k1 in metric_blocks(r.runs, r.steps):
        sums.add(k, r.x_true[k:k1], r.x_filt[k:k1])
    sums.add_steps(r.nees, r.nis, r.nis_dof, r.accepted)
    return sums


def _mean(a: np.ndarray) -> float:
    """``np.mean(a)``, NaN (no warning) for no values: the settled metrics of a run too short to settle."""
    return float(np.mean(a)) if np.size(a) else math.nan


def compute_metrics(r: SimResult, sums: MetricSums | None = None) -> dict:
    """
    The ``simulate --json`` metrics (see the module docstring), from the sums over runs and steps
    (:func:`metric_sums` of the full records unless given), the bound, the kept runs' covariances
    and the structural errors.
    """
    if sums is None:
        sums = metric_sums(r)
    fm = r.fm
    settled = slice(sums.k_settled, None)
    T = fm.mast.T
    count = sums.count if sums.count else math.nan                 # (no settled step: the RMSEs NaN)
    rmse_L = float(np.sqrt(sums.sq_L / count))
    rmse_J = float(np.sqrt(sums.sq_J / count))
    # bound of the length/angle: gradients at the nominal baseline (first order)
    from insar_metrology.core.estimator import length_angle_gradients
    C_L, C_J = length_angle_gradients(fm.geom.m)
    Tp = fm.mast.T[:3]
    aL = C_L @ Tp
    aJ = C_J @ Tp
    crlb = r.crlb[settled]
    var_L = np.einsum('i,kij,j->k', aL, crlb, aL)
    var_J = np.einsum('i,kij,j->k', aJ, crlb, aJ)
    N = r.runs
    steps = slice(1, None)
    nees_frac = fraction_in_band(sums.nees[steps], np.full(r.steps, 16 * N), N)
    nis_frac = fraction_in_band(sums.nis[steps], sums.nis_dof[steps], N)
    # filter-reported 1-sigma of length and angle (mean over settled steps, kept runs)
    P_k = r.kept_P[settled]
    sig_L = float(np.sqrt(_mean(np.einsum('i,krij,j->kr', aL, P_k, aL))))
    sig_J = float(np.sqrt(_mean(np.einsum('i,krij,j->kr', aJ, P_k, aJ))))
    ms6 = sums.sq6 / count                                      # mean squares of dm, mu per axis
    att_xyz = np.sqrt(ms6[3:])                                       # mu, OCS axes [rad]
    pos_xyz = np.sqrt(ms6[:3])                                       # dm, ICS axes [m]
    rmse_mu = float(np.sqrt(np.mean(att_xyz ** 2)))                 # pooled over the three axes
    var_mu = np.einsum('ij,kjl,il->k', T[3:], crlb, T[3:]) / 3.0     # mean per-axis bound
    sig_mu = np.sqrt(_mean(np.einsum('ij,krjl,il->kr', T[3:], P_k, T[3:]) / 3.0))
    return {
        'scenario': r.cfg.name,
        'measurement_model': r.cfg.simulation.measurement_model,
        'filter': fm.kind,
        'length_rmse_mm': rmse_L * 1e3,
        'baseline_angle_rmse_arcsec': rmse_J / ARCSEC,
        'length_1p6sigma_mm': 1.6 * rmse_L * 1e3,
        'baseline_angle_1p6sigma_arcsec': 1.6 * rmse_J / ARCSEC,
        'length_sigma_filter_mm': sig_L * 1e3,
        'baseline_angle_sigma_filter_arcsec': sig_J / ARCSEC,
        'position_rmse_mm_xyz': [float(v) for v in pos_xyz * 1e3],
        'pointing_rmse_arcsec': rmse_mu / ARCSEC,
        'pointing_rmse_arcsec_xyz': [float(v) for v in att_xyz / ARCSEC],
        'pointing_sigma_filter_arcsec': float(sig_mu) / ARCSEC,
        'nees_fraction_in_band': nees_frac,
        'nis_fraction_in_band': nis_frac,
        'nees_mean': float(sums.nees[steps].sum() / (r.steps * N)),
        'nis_mean_per_dof': float(sums.nis[steps].sum() / max(1, sums.nis_dof[steps].sum())),
        'crlb_ratio_length': rmse_L / float(np.sqrt(_mean(var_L))),
        'crlb_ratio_baseline_angle': rmse_J / float(np.sqrt(_mean(var_J))),
        'crlb_ratio_pointing': rmse_mu / float(np.sqrt(_mean(var_mu))),
        'rejected': dict(sums.rejected),
        'structural_length_rms_mm': float(np.sqrt(np.mean((C_L @ r.structural[:, :3].T) ** 2))) * 1e3,
        'runs': r.runs,
        'steps': r.steps,
        'settled_from_s': r.cfg.simulation.settle_s,
        'wall_s': r.wall_s,
        'seed': r.seed,
    }


def smooth_kept_runs(r: SimResult) -> np.ndarray:
    """RTS-smoothed states of the kept runs, shape (K+1, n_keep, 16)."""
    Phi, _ = r.fm.discretise(r.cfg.simulation.dt_s)
    n_keep = r.kept_P.shape[1]
    return kalman.rts_smooth_batch(r.x_filt[:, :n_keep], r.kept_P, r.kept_x_pred, r.kept_P_pred, Phi).x


def smoother_metrics(r: SimResult, x_smooth: np.ndarray) -> dict:
    """Length and baseline-angle RMSE of the RTS smoother and of the filter on the same (kept) runs."""
    n_keep = x_smooth.shape[1]
    settled = r.t >= r.cfg.simulation.settle_s
    settled[0] = False
    ref = r.x_true[settled, :n_keep]
    dL_s, dJ_s = _length_angle_errors(r.fm, x_smooth[settled], ref)
    dL_f, dJ_f = _length_angle_errors(r.fm, r.x_filt[settled, :n_keep], ref)
    rms = lambda a: float(np.sqrt(np.mean(a ** 2)))  # noqa: E731
    return {
        'smoother_runs': n_keep,
        'smoother_length_rmse_mm': rms(dL_s) * 1e3,
        'smoother_baseline_angle_rmse_arcsec': rms(dJ_s) / ARCSEC,
        'filter_length_rmse_mm_kept': rms(dL_f) * 1e3,
        'filter_baseline_angle_rmse_arcsec_kept': rms(dJ_f) / ARCSEC,
    }


def dump_run0(r: SimResult, path: str | Path) -> None:
    """
    Write run 0 as an npz for independent checking (``--dump``).  Linear model only, where the
    filter input is exactly ``Z = H X_app + U``.

    Keys: ``Phi``, ``Q`` (filter, per step), ``H`` (9 x 16), ``R`` (9 x 9), ``P0``, ``x0``, ``dt``,
    ``Z`` (K x 9, deviations ``z - h(0)`` fed to the filter), ``x_filt`` (K x 16), ``P_filt``
    (K x 16 x 16), ``x_true`` (K x 16, apparent truth), ``t`` (K,), ``order``.
    """
    if r.cfg.simulation.measurement_model != 'linear':
        raise ConfigError('--dump: only the linear measurement model can be dumped as Z = H X + U '
                          f'(scenario {r.cfg.name!r} uses {r.cfg.simulation.measurement_model!r})')
    fm = r.fm
    Phi, Q = fm.discretise(r.cfg.simulation.dt_s)
    zc, mc, fc = r.raw_run0['camera']
    zl, ml, fl = r.raw_run0['laser']
    if not (fc[1:].all() and fl[1:].all() and mc[1:].all() and ml[1:].all()):
        raise ConfigError('--dump: run 0 has steps without a full measurement (sensor rates differ '
                          'from the step rate); Z = H X + U needs one full measurement per step')
    Z = np.hstack([zc[1:], zl[1:]]) - fm.meas.z0
    np.savez(path, Phi=Phi, Q=Q, H=fm.meas.H0, R=fm.R, P0=fm.P0, x0=np.zeros(16),
             dt=r.cfg.simulation.dt_s, Z=Z, x_filt=r.x_filt[1:, 0], P_filt=r.kept_P[1:, 0],
             x_true=r.x_true[1:, 0], t=r.t[1:],
             order=np.array('x0, P0 at t = 0; at each step k = 1..K (t = k dt): predict '
                            'x = Phi x, P = Phi P Phi^T + Q; update with the camera rows Z[k, 0:6] '
                            '(H[0:6], R[0:6, 0:6]); then update with the laser rows Z[k, 6:9]; '
                            'Joseph form; chi^2 gate (filter.gate_probability) per sensor update; '
                            'x_filt[k-1], P_filt[k-1] are the result at t = k dt'))
