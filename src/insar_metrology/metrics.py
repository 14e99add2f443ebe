"""
Everything computed against the truth, in one place: the metrics of a graph run or a replayed
bag (estimate against truth, consistency, the filter's own bound), and the dual-side baseline's
figures (:func:`dual_figures`, issue #16: the live run report, the offline run and ``analyze``).
numpy only, no ROS.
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


# ---------------------------------------------------------------------------------------------
# paper B's dual-side baseline (issue #16): the one home of its figures
@dataclass(frozen=True)
class DualErrors:
    """
    Per-output errors of a dual-side baseline series (:func:`dual_errors`), all shape (n,).

    :ivar settled: ``t_s >= settle_s`` (all True when no output is settled).
    :ivar length_m: ``L_hat - L`` [m], ``L = |T_A1A2|`` (paper B eq. 3).
    :ivar angle_rad: ``J_hat - J`` [rad], ``J = atan(z / sqrt(x^2 + y^2))`` (eq. 4).
    :ivar nees: ``e^T P^-1 e`` [1] of the 3-D error ``e = b_hat - b_true`` with the published 3 x 3.
    :ivar inside_length, inside_angle: ``|L_hat - L| <= 3 sigma_L`` (and J); False where the
        published sigma is not finite.
    :ivar sigma_known_length, sigma_known_angle: the published sigma is finite.
    """

    settled: np.ndarray
    length_m: np.ndarray
    angle_rad: np.ndarray
    nees: np.ndarray
    inside_length: np.ndarray
    inside_angle: np.ndarray
    sigma_known_length: np.ndarray
    sigma_known_angle: np.ndarray


def dual_errors(t_s: np.ndarray, b_hat: np.ndarray, cov: np.ndarray, sigma_length_m: np.ndarray,
                sigma_angle_rad: np.ndarray, b_true: np.ndarray, settle_s: float) -> DualErrors:
    """
    The per-output errors of a dual-side run (:class:`DualErrors`): the inputs of
    :func:`dual_figures`, also what a study over many runs pools (``offline.dual.dual_evidence``).

    :param t_s: (n,) output times [s] since the run's start (side 1's stamps).
    :param b_hat: (n, 3) published ``T_A1A2`` [m], frame O (the combiner's output frame).
    :param cov: (n, 3, 3) its published covariance [m^2], frame O.
    :param sigma_length_m: (n,) published sigma_L [m] (NaN: not published).
    :param sigma_angle_rad: (n,) published sigma_J [rad] (NaN: not published).
    :param b_true: (n, 3) the true ``T_A1A2`` [m], frame O.
    :param settle_s: outputs with ``t_s >= settle_s`` are the settled ones [s].
    """
    from insar_metrology.core.estimator import length_angle
    from insar_metrology.core.kalman import nees

    t = np.asarray(t_s, dtype=float).reshape(-1)
    b_hat = np.asarray(b_hat, dtype=float).reshape(-1, 3)
    b_true = np.asarray(b_true, dtype=float).reshape(-1, 3)
    cov = np.asarray(cov, dtype=float).reshape(-1, 3, 3)
    s_l = np.asarray(sigma_length_m, dtype=float).reshape(-1)
    s_j = np.asarray(sigma_angle_rad, dtype=float).reshape(-1)
    if not (len(t) == len(b_hat) == len(b_true) == len(cov) == len(s_l) == len(s_j)):
        raise ValueError(f'dual_errors: arrays of different lengths ({len(t)}, {len(b_hat)}, {len(cov)}, '
                         f'{len(s_l)}, {len(s_j)}, {len(b_true)})')
    settled = t >= settle_s
    if not settled.any():
        settled[:] = True
    L_e, J_e = length_angle(b_hat)
    L_t, J_t = length_angle(b_true)
    dL, dJ = L_e - L_t, J_e - J_t
    known_l, known_j = np.isfinite(s_l), np.isfinite(s_j)
    with np.errstate(invalid='ignore'):
        in_l = known_l & (np.abs(dL) <= 3.0 * s_l)
        in_j = known_j & (np.abs(dJ) <= 3.0 * s_j)
    ne = np.asarray(nees(b_hat - b_true, cov), dtype=float).reshape(-1) if len(t) else np.zeros(0)
    return DualErrors(settled, dL, dJ, ne, in_l, in_j, known_l, known_j)


def dual_consistency(nees: np.ndarray, inside_length: np.ndarray, inside_angle: np.ndarray) -> dict:
    """
    The consistency figures of :func:`dual_figures` of any set of outputs (one run's settled ones,
    or several runs' pooled: ``offline.dual.DualEvidence.summary``); arrays of any shape:
    ``nees_mean`` of the 3-dof NEES values, ``nees_dof`` (3), ``nees_band`` the two-sided 95 %
    chi^2(3) band, ``nees_fraction_in_band`` the fraction inside it, ``inside_3sigma_fraction_length``
    / ``_angle`` the fraction of True in ``inside_length`` / ``inside_angle`` (NaN when empty).
    """
    from insar_metrology.core.kalman import chi2_band

    frac = lambda a: float(np.mean(a)) if np.size(a) else float('nan')  # noqa: E731
    ne = np.asarray(nees, dtype=float)
    lo, hi = chi2_band(3, 1, 0.95)
    return {'nees_mean': float(np.mean(ne)) if ne.size else float('nan'), 'nees_dof': 3,
            'nees_band': [float(lo), float(hi)], 'nees_fraction_in_band': frac((ne >= lo) & (ne <= hi)),
            'inside_3sigma_fraction_length': frac(np.asarray(inside_length, dtype=bool)),
            'inside_3sigma_fraction_angle': frac(np.asarray(inside_angle, dtype=bool))}


def dual_figures(t_s: np.ndarray, b_hat: np.ndarray, cov: np.ndarray, sigma_length_m: np.ndarray,
                 sigma_angle_rad: np.ndarray, b_true: np.ndarray, settle_s: float, k_sigma: float,
                 requirement_length_m: float, requirement_angle_rad: float) -> dict:
    """
    The dual-side figures of one run, the one definition the live ``run --json`` ``dual`` block
    (:func:`insar_metrology.graph.dual.dual_metrics`), the offline run (``offline.dual.DualRun.metrics``)
    and ``analyze`` of a dual-side bag report.  Inputs as :func:`dual_errors` (SI; ``b_hat``,
    ``cov``, ``b_true`` in frame O); ``k_sigma`` [1], the requirements [m], [rad] (the combiner's
    settings).  Every figure is over the **settled** outputs (``t_s >= settle_s``; all outputs
    when none is settled); mm and arcsec only in the keys:

    - ``steps`` (all outputs), ``settled_steps``, ``settle_s`` [s];
    - ``k_sigma``, ``requirement_length_mm``, ``requirement_angle_arcsec`` (the inputs, echoed);
    - the **requirement figures: the budget the combiner claims**. ``length_sigma_mm`` /
      ``angle_sigma_arcsec`` = RMS of the published sigma_L / sigma_J (outputs with a published
      sigma); ``length_k_sigma_mm`` / ``angle_k_sigma_arcsec`` = ``k_sigma`` x that;
      ``margin_length_mm`` / ``margin_angle_arcsec`` = requirement - ``k_sigma`` x that (>= 0:
      holds); ``requirement_holds`` = both margins >= 0;
    - the **errors seen** beside them: ``length_rmse_mm`` / ``angle_rmse_arcsec`` = RMS of
      ``L_hat - L`` / ``J_hat - J``; ``length_k_sigma_empirical_mm`` /
      ``angle_k_sigma_empirical_arcsec`` = ``k_sigma`` x RMSE (one run has one static draw: one
      sample of the static part);
    - **consistency** (:func:`dual_consistency`): ``nees_mean`` of the 3-dof NEES of
      ``b_hat - b_true`` with the published 3 x 3 (``nees_dof`` = 3), ``nees_band`` the two-sided
      95 % chi^2(3) band, ``nees_fraction_in_band`` the fraction of outputs inside it;
      ``inside_3sigma_fraction_length`` / ``_angle`` = fraction of the outputs with a published
      sigma with ``|L_hat - L| <= 3 sigma_L`` (and J).

    With no output at all only ``steps`` (0), ``settle_s`` and the echoed settings are returned.
    """
    from insar_metrology.core.frames import ARCSEC

    k = float(k_sigma)
    out = {'steps': int(np.asarray(t_s).size), 'settle_s': float(settle_s), 'k_sigma': k,
           'requirement_length_mm': float(requirement_length_m) * 1e3,
           'requirement_angle_arcsec': float(requirement_angle_rad) / ARCSEC}
    if out['steps'] == 0:
        return out
    e = dual_errors(t_s, b_hat, cov, sigma_length_m, sigma_angle_rad, b_true, settle_s)
    s = e.settled
    rms = lambda a: float(np.sqrt(np.mean(np.square(a)))) if np.size(a) else float('nan')  # noqa: E731
    s_l = np.asarray(sigma_length_m, dtype=float).reshape(-1)
    s_j = np.asarray(sigma_angle_rad, dtype=float).reshape(-1)
    kl, kj = s & e.sigma_known_length, s & e.sigma_known_angle
    rmse_l, rmse_j = rms(e.length_m[s]), rms(e.angle_rad[s])
    sig_l, sig_j = rms(s_l[kl]), rms(s_j[kj])
    margin_l, margin_j = float(requirement_length_m) - k * sig_l, float(requirement_angle_rad) - k * sig_j
    out.update({
        'settled_steps': int(s.sum()),
        'length_sigma_mm': sig_l * 1e3, 'angle_sigma_arcsec': sig_j / ARCSEC,
        'length_k_sigma_mm': k * sig_l * 1e3, 'angle_k_sigma_arcsec': k * sig_j / ARCSEC,
        'margin_length_mm': margin_l * 1e3, 'margin_angle_arcsec': margin_j / ARCSEC,
        'requirement_holds': bool(margin_l >= 0.0 and margin_j >= 0.0),
        'length_rmse_mm': rmse_l * 1e3, 'angle_rmse_arcsec': rmse_j / ARCSEC,
        'length_k_sigma_empirical_mm': k * rmse_l * 1e3, 'angle_k_sigma_empirical_arcsec': k * rmse_j / ARCSEC,
        **dual_consistency(e.nees[s], e.inside_length[kl], e.inside_angle[kj]),
    })
    return out
