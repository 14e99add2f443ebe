"""
Closed-loop Monte Carlo simulation of the metrology system and its estimator, batched over runs.

Every array carries the run as its first (or second, after the step) axis; one Python loop runs
over time steps, none over runs.  The estimator is :class:`insar_metrology.core.estimator`'s
algorithm expressed on batches (tested equal to :class:`BaselineEstimator` to 1e-12).

Per step ``k`` (time ``t_k = k dt``):

1. truth: ``X_k = Phi X_{k-1} + w_k`` (+ thruster impulse; + the nonlinear roll mode if enabled);
2. sensors that fire at ``k`` measure: ``linear`` model ``z = h(0) + H X + U``; ``exact`` model the
   true nonlinear geometry (with the run's structural errors) through the camera and the laser;
3. filter: predict to ``t_k``, then the camera update, then the laser update (sequential).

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
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from insar_metrology.core import kalman
from insar_metrology.core.config import ScenarioConfig, sensor_decimation
from insar_metrology.core.configtools import ConfigError
from insar_metrology.core.estimator import FilterModel, length_angle, SENSORS
from insar_metrology.core.frames import ARCSEC, dcm_from_rotvec
from insar_metrology.core.mast import MastModel
from insar_metrology.core.measurement import CAMERA_ROWS, LASER_ROWS, Camera, Laser, jacobian_batch
from insar_metrology.core.state import BIAS
from insar_metrology.core.truth import MastTruth, SensorTruth, draw_structural, stream

__all__ = ['SimResult', 'simulate', 'TruthModel']

_ROWS = {'camera': CAMERA_ROWS, 'laser': LASER_ROWS}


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


@dataclass
class SimResult:
    """Outcome of :func:`simulate`.  Arrays are indexed ``[step, run, ...]`` with step 0 = t0."""

    cfg: ScenarioConfig
    runs: int
    steps: int
    seed: int
    t: np.ndarray                  # (K+1,) [s]
    x_true: np.ndarray             # (K+1, N, 16) apparent true state X_app
    x_filt: np.ndarray             # (K+1, N, 16)
    nees: np.ndarray               # (K+1, N)
    nis: np.ndarray                # (K+1, N) camera + laser NIS of the step
    nis_dof: np.ndarray            # (K+1, N)
    crlb: np.ndarray               # (K+1, 16, 16) posterior CRLB
    P_diag: np.ndarray             # (K+1, N, 16) filter variances
    kept_P: np.ndarray             # (K+1, n_keep, 16, 16) full P of the first runs
    kept_x_pred: np.ndarray        # (K+1, n_keep, 16)
    kept_P_pred: np.ndarray        # (K+1, n_keep, 16, 16)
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


def simulate(cfg: ScenarioConfig, runs: int = 100, seed: int | None = None,
             duration_s: float | None = None, keep_runs: int = 10,
             progress: Callable[[int, int], None] | None = None) -> SimResult:
    """
    Run ``runs`` Monte Carlo runs of the closed loop, batched.

    :param cfg: the scenario.
    :param runs: number of runs N >= 1.
    :param seed: overrides ``cfg.simulation.seed``.
    :param duration_s: overrides ``cfg.simulation.duration_s`` [s].
    :param keep_runs: full covariances (and predictions, for the smoother) are kept for this many
        runs (memory: 16 kB per step and run).
    :param progress: called as ``progress(k, K)`` every 100 steps.
    """
    if runs < 1:
        raise ValueError(f'runs must be >= 1, got {runs}')
    wall0 = time.perf_counter()
    sim = cfg.simulation
    seed = sim.seed if seed is None else int(seed)
    duration = sim.duration_s if duration_s is None else float(duration_s)
    dt = sim.dt_s
    K = int(round(duration / dt))
    N = int(runs)
    n_keep = min(keep_runs, N)
    rng = stream(seed, 'truth')
    rng_sensor = {'camera': stream(seed, 'camera'), 'laser': stream(seed, 'laser')}

    fm = FilterModel.from_config(cfg)
    truth = TruthModel.from_config(cfg, fm)
    geom = fm.geom
    n = 16
    Phi_t, Q_t = truth.mast.discretise(dt)
    Phi_f, Q_f = fm.discretise(dt)
    exact = sim.measurement_model == 'exact'
    every = sensor_decimation(cfg)

    # --- per-run structural errors and the apparent-state offset s6 (eqs 3-4, first order)
    structural = draw_structural(cfg, geom, stream(seed, 'structural'), N)
    s6 = structural.s6
    offset = np.zeros((N, n))
    offset[:, BIAS] = s6
    sensors = SensorTruth(cfg, structural)

    # --- initial truth and filter
    P0 = fm.P0
    mast_truth = MastTruth(cfg, truth.mast)
    X = mast_truth.initial(rng, N, P0)
    Xf = np.zeros((N, n))
    # Covariances: per run (N, n, n), or -- with a fixed H (KF on the linear model) -- shared by
    # the runs of a covariance group (gid -> Pg), which is exact and much cheaper (update_grouped).
    grouped = fm.kind == 'kf' and not exact
    if grouped:
        gid = np.zeros(N, dtype=int)
        P = P0[None].copy()
    else:
        gid = np.arange(N)
        P = np.broadcast_to(P0, (N, n, n)).copy()
    reject_count = {s: np.zeros(N, dtype=int) for s in SENSORS}

    # --- storage
    x_true = np.zeros((K + 1, N, n))
    x_filt = np.zeros((K + 1, N, n))
    nees_h = np.zeros((K + 1, N))
    nis_h = np.zeros((K + 1, N))
    dof_h = np.zeros((K + 1, N), dtype=int)
    Pdiag = np.zeros((K + 1, N, n))
    kept_P = np.zeros((K + 1, n_keep, n, n))
    kept_xp = np.zeros((K + 1, n_keep, n))
    kept_Pp = np.zeros((K + 1, n_keep, n, n))
    crlb = np.zeros((K + 1, n, n))
    acc_h = {s: np.ones((K + 1, N), dtype=bool) for s in SENSORS}
    width = {'camera': 6, 'laser': 3}
    raw0 = {s: (np.full((K + 1, width[s]), np.nan), np.zeros((K + 1, width[s]), dtype=bool),
                np.zeros(K + 1, dtype=bool)) for s in SENSORS}
    x_true[0] = X - offset
    x_filt[0] = Xf
    Pdiag[0] = np.diagonal(P, axis1=1, axis2=2)[gid]
    kept_P[0] = P[gid[:n_keep]]
    kept_xp[0] = Xf[:n_keep]
    kept_Pp[0] = P[gid[:n_keep]]
    nees_h[0] = kalman.nees_grouped(x_true[0] - Xf, gid, P)
    crlb[0] = P0
    C_crlb = P0.copy()
    Rinv = {s: np.linalg.inv(fm.R[_ROWS[s], _ROWS[s]]) for s in SENSORS}
    info_linear = {s: fm.meas.H0[_ROWS[s]].T @ Rinv[s] @ fm.meas.H0[_ROWS[s]] for s in SENSORS}
    base_thr = fm.gate

    for k in range(1, K + 1):
        # 1. truth
        X = mast_truth.step(X, k, rng)
        X_app = X - offset

        # 2. sensors (from the true outboard pose, as the ROS sensor nodes do)
        meas = {}
        e_pose = X @ fm.mast.T.T                               # [dm; mu] = T X (eq. 8)
        view = None
        if exact:
            view = sensors.view(geom.m + e_pose[:, :3], dcm_from_rotvec(e_pose[:, 3:]) @ geom.M)
        for s in SENSORS:
            if k % every[s] == 0:
                meas[s] = sensors.measure(s, e_pose, view, rng_sensor[s])

        # 3. filter: predict, then sequential updates
        Xf, P = kalman.predict_batch(Xf, P, Phi_f, Q_f)
        kept_xp[k] = Xf[:n_keep]
        kept_Pp[k] = P[gid[:n_keep]]
        C_prior = Phi_t @ C_crlb @ Phi_t.T + Q_t
        info = np.zeros((n, n))
        for s in SENSORS:
            if s not in meas:
                continue
            z, mask = meas[s]
            full = bool(mask.all())
            z0 = z if full else np.where(mask, z, 0.0)
            z_lin, H = fm.linearise(s, Xf, z0)
            dof = mask.sum(axis=1)
            if base_thr is None:
                thr = np.full(N, np.inf)
            else:
                thr = base_thr.thresholds(dof)
                if fm.lockout_action == 'widen':
                    thr = np.where(reject_count[s] >= fm.lockout_count, thr * fm.lockout_widen, thr)
            if grouped:
                res = kalman.update_grouped(Xf, gid, P, z_lin, H, fm.R[_ROWS[s], _ROWS[s]],
                                            gate_threshold=thr)
                Xf, gid, P = res.X, res.gid, res.Pg
                res_dof = np.full(N, z_lin.shape[1])
            else:
                res = kalman.update_batch(Xf, P, z_lin, H, fm.R[_ROWS[s], _ROWS[s]],
                                          mask=None if full else mask, gate_threshold=thr)
                Xf, P = res.X, res.P
                res_dof = res.dof
            nis_h[k] += res.nis
            dof_h[k] += res_dof
            acc_h[s][k] = res.accepted
            if base_thr is not None:
                reject_count[s] = np.where(res.accepted, 0, reject_count[s] + 1)
                if fm.lockout_action == 'reinit':
                    hit = reject_count[s] >= fm.lockout_count
                    if hit.any():
                        if grouped:          # re-initialised runs form a new group with P0
                            P = np.concatenate([P, P0[None]])
                            used, gid = np.unique(np.where(hit, P.shape[0] - 1, gid), return_inverse=True)
                            P = P[used]
                        else:
                            P = np.where(hit[:, None, None], P0, P)
                        reject_count[s] = np.where(hit, 0, reject_count[s])
            # CRLB information of this sensor along the true trajectories
            if exact:
                Hm = jacobian_batch(fm.meas, X_app)[:, _ROWS[s]] * mask[:, :, None]
                info += Hm.reshape(-1, n).T @ (Rinv[s] @ Hm).reshape(-1, n) / N
            elif mask.all():
                info += info_linear[s]
            r0 = raw0[s]
            r0[0][k] = z[0]
            r0[1][k] = mask[0]
            r0[2][k] = True
        C_crlb = _information_update(C_prior, info)
        crlb[k] = C_crlb

        x_true[k] = X_app
        x_filt[k] = Xf
        Pdiag[k] = np.diagonal(P, axis1=1, axis2=2)[gid]
        kept_P[k] = P[gid[:n_keep]]
        nees_h[k] = kalman.nees_grouped(X_app - Xf, gid, P)
        if progress is not None and (k % 100 == 0 or k == K):
            progress(k, K)

    result = SimResult(cfg=cfg, runs=N, steps=K, seed=seed, t=np.arange(K + 1) * dt, x_true=x_true,
                       x_filt=x_filt, nees=nees_h, nis=nis_h, nis_dof=dof_h, crlb=crlb, P_diag=Pdiag,
                       kept_P=kept_P, kept_x_pred=kept_xp, kept_P_pred=kept_Pp, structural=s6,
                       accepted=acc_h, raw_run0=raw0, wall_s=0.0, fm=fm)
    result.wall_s = time.perf_counter() - wall0
    result.metrics = compute_metrics(result)
    return result


def _length_angle_errors(fm: FilterModel, x_est: np.ndarray, x_ref: np.ndarray):
    Tp = fm.mast.T[:3]
    L_e, J_e = length_angle(fm.geom.m + x_est @ Tp.T)
    L_r, J_r = length_angle(fm.geom.m + x_ref @ Tp.T)
    return L_e - L_r, J_e - J_r


def fraction_in_band(values_sum: np.ndarray, dof_sum: np.ndarray, runs: int, p: float = 0.95) -> float:
    """
    Fraction of steps whose run-averaged statistic ``values_sum / runs`` lies in the two-sided
    ``p`` chi^2 band of ``dof_sum`` total degrees of freedom (steps with no dof are skipped).
    """
    ok = dof_sum > 0
    lo, hi = kalman.chi2_band_total(dof_sum[ok], runs, p)
    avg = values_sum[ok] / runs
    return float(np.mean((avg >= lo) & (avg <= hi)))


def compute_metrics(r: SimResult) -> dict:
    """The ``simulate --json`` metrics (see the module docstring)."""
    fm = r.fm
    settled = r.t >= r.cfg.simulation.settle_s
    settled[0] = False
    dL, dJ = _length_angle_errors(fm, r.x_filt[settled], r.x_true[settled])
    rmse_L = float(np.sqrt(np.mean(dL ** 2)))
    rmse_J = float(np.sqrt(np.mean(dJ ** 2)))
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
    nees_frac = fraction_in_band(r.nees[steps].sum(axis=1), np.full(r.steps, 16 * N), N)
    nis_frac = fraction_in_band(r.nis[steps].sum(axis=1), r.nis_dof[steps].sum(axis=1), N)
    # filter-reported 1-sigma of length and angle (mean over settled steps, kept runs)
    P_k = r.kept_P[settled]
    sig_L = float(np.sqrt(np.mean(np.einsum('i,krij,j->kr', aL, P_k, aL))))
    sig_J = float(np.sqrt(np.mean(np.einsum('i,krij,j->kr', aJ, P_k, aJ))))
    rejected = {s: int((~r.accepted[s][1:]).sum()) for s in SENSORS}
    T = fm.mast.T
    att_err = (r.x_filt[settled] - r.x_true[settled]) @ T[3:].T      # mu, OCS axes [rad]
    pos_err = (r.x_filt[settled] - r.x_true[settled]) @ T[:3].T      # dm, ICS axes [m]
    att_xyz = np.sqrt(np.mean(att_err ** 2, axis=(0, 1)))
    pos_xyz = np.sqrt(np.mean(pos_err ** 2, axis=(0, 1)))
    rmse_mu = float(np.sqrt(np.mean(att_xyz ** 2)))                 # pooled over the three axes
    var_mu = np.einsum('ij,kjl,il->k', T[3:], crlb, T[3:]) / 3.0     # mean per-axis bound
    sig_mu = np.sqrt(np.mean(np.einsum('ij,krjl,il->kr', T[3:], P_k, T[3:]) / 3.0))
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
        'nees_mean': float(r.nees[steps].mean()),
        'nis_mean_per_dof': float(r.nis[steps].sum() / max(1, r.nis_dof[steps].sum())),
        'crlb_ratio_length': rmse_L / float(np.sqrt(np.mean(var_L))),
        'crlb_ratio_baseline_angle': rmse_J / float(np.sqrt(np.mean(var_J))),
        'crlb_ratio_pointing': rmse_mu / float(np.sqrt(np.mean(var_mu))),
        'rejected': rejected,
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


def dump_run0(r: SimResult, path) -> None:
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
