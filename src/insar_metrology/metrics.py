"""
Everything computed against the truth, in one place: the metrics of a graph run or a replayed
bag (estimate against truth, consistency, the filter's own bound).  numpy only, no ROS.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class GraphRun:
    """
    What a graph run produced (for the summary and the tests), or the same read from a bag.  A
    live run fills it from the messages on the topics (:mod:`insar_metrology.graph.monitor`):
    the truth and the estimates by stamp [ns], the NIS and the real-time latencies from the
    estimator's ``diagnostics`` (``fused_sets``); the lists of latencies [ns, wall clock] are in
    the order of the estimates' stamps.
    """

    cfg: object
    truth: dict = field(default_factory=dict)          # stamp -> (m, M)
    estimates: dict = field(default_factory=dict)      # stamp -> (m, M, cov6)
    nis: dict = field(default_factory=dict)            # stamp -> (nis sum, dof sum)
    counts: dict = field(default_factory=dict)         # topic -> messages
    drops: dict = field(default_factory=dict)          # 'topic->subscriber' -> messages lost
    wall_s: float = 0.0
    sim_s: float = 0.0
    interrupted: bool = False
    diagnostics: dict = field(default_factory=dict)    # the last diagnostics message's values
    latencies_ns: list = field(default_factory=list)   # real time: stamp -> publication (estimator)
    processing_ns: list = field(default_factory=list)  # estimator: last part taken -> publication
    receipt_ns: list = field(default_factory=list)     # real time: stamp -> receipt by the monitor
    computed_ahead: int = 0                            # real time: poses the mast computed ahead
    bag: str | None = None
    recording: object = None
    integrity: list = field(default_factory=list)     # graph integrity findings (core.integrity), '' -free


def latency_metrics(run: GraphRun) -> dict:
    """
    p50 and p99 [ms] of the real-time latencies of ``run`` (empty when there are none):
    ``latency_ms_*`` stamp -> publication, ``receipt_latency_ms_*`` stamp -> receipt by the run's
    monitor, ``processing_ms_*`` the estimator's own share.
    """
    out = {}
    for name, values in (('latency_ms', run.latencies_ns), ('receipt_latency_ms', run.receipt_ns),
                         ('processing_ms', run.processing_ns)):
        if len(values):
            ms = np.asarray(values, dtype=float) * 1e-6
            out[f'{name}_p50'] = float(np.percentile(ms, 50))
            out[f'{name}_p99'] = float(np.percentile(ms, 99))
    return out



def graph_metrics(run: GraphRun) -> dict:
    """The ``simulate`` metrics of one graph run (estimate against truth, settled part)."""
    from insar_metrology.core import kalman
    from insar_metrology.core.kalman import chi2_band, chi2_band_total

    from insar_metrology.core.estimator import FilterModel, length_angle, length_angle_gradients
    from insar_metrology.core.frames import ARCSEC
    from insar_metrology.core.frames import rotvec_from_dcm

    cfg = run.cfg
    fm = FilterModel.from_config(cfg)
    stamps = sorted(t for t in run.estimates if t in run.truth)
    if not stamps:
        return {'error': 'no estimate could be aligned with the truth'}
    t0 = min(run.truth) - int(round(cfg.simulation.dt_s * 1e9))
    ts = np.array([(t - t0) * 1e-9 for t in stamps])
    settled = ts >= cfg.simulation.settle_s
    if not settled.any():
        settled = np.ones_like(ts, dtype=bool)
    m_est = np.array([run.estimates[t][0] for t in stamps])
    m_true = np.array([run.truth[t][0] for t in stamps])
    L_e, J_e = length_angle(m_est)
    L_t, J_t = length_angle(m_true)
    dL, dJ = (L_e - L_t)[settled], (J_e - J_t)[settled]
    # NEES of the published 6-dof pose error with the published covariance (ICS axes)
    nees, mu = [], []
    for t in stamps:
        m, M, C = run.estimates[t]
        mt, Mt = run.truth[t]
        rot = rotvec_from_dcm(M.T @ Mt)            # OCS turn estimate -> truth, in ICS axes
        e = np.concatenate([m - mt, -rot])         # the axes of the published covariance
        nees.append(kalman.nees(e, C))
        # pointing error mu_hat - mu (paper A eq. 4) in OCS axes: M_hat M^T = R(mu_hat - mu)
        mu.append(rotvec_from_dcm(M @ Mt.T))
    nees = np.array(nees)
    mu_xyz = np.sqrt(np.mean(np.array(mu)[settled] ** 2, axis=0))
    lo, hi = chi2_band(6, 1, 0.95)
    nis_pairs = np.array([run.nis[t] for t in stamps if t in run.nis and run.nis[t][1] > 0]).reshape(-1, 2)
    nis_lo, nis_hi = chi2_band_total(nis_pairs[:, 1], 1, 0.95)
    nis_in = (nis_lo <= nis_pairs[:, 0]) & (nis_pairs[:, 0] <= nis_hi)
    C_L, C_J = length_angle_gradients(fm.geom.m)
    var_L = np.mean([C_L @ run.estimates[t][2][:3, :3] @ C_L for t in np.array(stamps)[settled]])
    var_J = np.mean([C_J @ run.estimates[t][2][:3, :3] @ C_J for t in np.array(stamps)[settled]])
    rms = lambda a: float(np.sqrt(np.mean(a ** 2)))  # noqa: E731
    return {
        'scenario': cfg.name, 'measurement_model': cfg.simulation.measurement_model,
        'filter': cfg.filter.kind,
        'length_rmse_mm': rms(dL) * 1e3, 'baseline_angle_rmse_arcsec': rms(dJ) / ARCSEC,
        'pointing_rmse_arcsec': float(np.sqrt(np.mean(mu_xyz ** 2))) / ARCSEC,
        'pointing_rmse_arcsec_xyz': [float(v) / ARCSEC for v in mu_xyz],
        'nees_fraction_in_band': float(np.mean((nees >= lo) & (nees <= hi))),
        'nis_fraction_in_band': float(np.mean(nis_in)) if nis_in.size else float('nan'),
        'nees_mean_6dof': float(nees.mean()),
        # one run: the bound is the filter's own covariance (the Riccati covariance for the
        # linear model); see simulate for the Monte Carlo PCRLB
        'crlb_ratio_length': rms(dL) / float(np.sqrt(var_L)),
        'crlb_ratio_baseline_angle': rms(dJ) / float(np.sqrt(var_J)),
        'runs': 1, 'steps': len(stamps), 'settled_from_s': cfg.simulation.settle_s,
        'seed': cfg.simulation.seed,
    }
