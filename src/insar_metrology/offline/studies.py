"""
Two model studies on the closed-loop Monte Carlo (:func:`insar_metrology.core.simulation.simulate`).

``mismatch_study``
    The truth differs from the filter model: (a) SRTM's nonlinear first roll mode in the truth
    only, (b) modal frequencies off by 5 %, (c) damping ratios off by 50 % (x 1.5 and x 0.5).  For
    each case: the NEES of the mismatched filter, and the smallest uniform process-noise inflation
    ``filter.process_noise_scale`` that restores consistency, with its RMSE cost.
``bending_study``
    Paper A's fixed-H filter (``filter.kind: kf``, H at the nominal geometry) against the EKF
    (``ekf``) with the exact measurement model, when the baseline carries a large static thermal
    bending of tip deflection ``A`` (sigma, on every position axis) and tip slope ``2 A / L``
    (uniform curvature of a cantilever of length ``L``), drawn from the prior.

Consistency criterion (both studies).  Over the settled steps (``t >= simulation.settle_s``) the
run-averaged NEES of the 16 states is averaged over time; the filter is *consistent* when that
mean lies in the two-sided 95 % band of one step, ``chi2.ppf((1 -/+ 0.95)/2, 16 N) / N``.  The
band of a single step is wider than that of a time average, so this is a loose test that still
separates a 10 % NEES excess at N = 30 from a 200 % one.  The fraction of settled steps in the
band is reported beside it (it is a noisy statistic: the run-averaged NEES is strongly correlated
in time, and even a matched filter shows 0.8-1.0 over 30 runs x 40 s).

All variants of one study share the seed, so they see the same truth noise draws (common random
numbers): an RMSE difference between two variants is the effect of the variant, not of the draws
(the filter itself draws nothing; the nonlinear-truth case changes the truth trajectory).

CLI: :func:`add_study_commands` registers ``study mismatch`` and ``study nonlinear``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np

from insar_metrology.core.configtools import ConfigError, SubParsers, replace_path
from insar_metrology.core.frames import ARCSEC
from insar_metrology.core.state import BIAS_ATT, BIAS_POS, N_MODES, mode_block
from insar_metrology.plots.figure import pyplot, save_figure

if TYPE_CHECKING:
    from insar_metrology.core.config import ScenarioConfig
    from insar_metrology.core.simulation import SimResult

__all__ = ['ARCSEC', 'MismatchCase', 'default_mismatch_cases', 'consistency_summary', 'nees_band',
           'find_inflation', 'mismatch_study', 'bending_config', 'bending_study', 'along_mast_sigma',
           'roll_free_decay',
           'zero_crossing_period', 'decay_peaks', 'plot_mismatch', 'plot_bending',
           'plot_roll_decay', 'add_study_commands', 'NONLINEAR_ROLL']


# SRTM-like nonlinear first roll mode for the ``srtm`` amplitude range (roll-1 tip amplitude of
# 0.5-4 mm; the prior gives sigma 1 mm and 1 mm/s, i.e. ~2 mm of oscillation amplitude):
#   * viscous damping 1 % (a bare deployable truss; paper A's 14.6 % is the damped design), shared
#     by truth and filter, so the case isolates what the linear filter cannot model:
#   * cubic stiffening k = 5e4 1/m^2: the Duffing frequency sqrt(1 + 3/4 k a^2) rises by 1.9 %,
#     7 % and 16 % at a = 1, 2 and 3 mm (the 10-20 % shift over the amplitude seen);
#   * Coulomb friction c = 4e-5 m/s^2: a constant amplitude decrement of 4 c / w^2 = 0.44 mm per
#     cycle (0.042 mm/s, a 2 mm oscillation dies in ~45 s), larger than the viscous decrement
#     2 pi xi a = 0.13 mm at 2 mm: the decay envelope is near-linear, as SRTM's was in flight.
NONLINEAR_ROLL = {'damping_roll1': 0.01, 'stiffening_1pm2': 5.0e4, 'friction_mps2': 4.0e-5}

_BANDS_P = 0.95


# --------------------------------------------------------------------------------------------
# consistency statistics of one simulation
# --------------------------------------------------------------------------------------------
def nees_band(runs: int, dof: int = 16, p: float = _BANDS_P) -> tuple[float, float]:
    """Two-sided ``p`` band of a run-averaged chi^2(dof) statistic over ``runs`` runs (:func:`kalman.chi2_band`)."""
    from insar_metrology.core.kalman import chi2_band

    return chi2_band(dof, runs, p)


_BLOCKS = [('bias_pos', BIAS_POS), ('bias_att', BIAS_ATT)] + [
    (f'mode{i + 1}', mode_block(i)) for i in range(N_MODES)]


def _mahalanobis(e: np.ndarray, P: np.ndarray) -> np.ndarray:
    return np.einsum('...i,...i->...', e, np.linalg.solve(P, e[..., None])[..., 0])


def consistency_summary(result: SimResult) -> dict:
    """
    NEES, RMSE and rejections of one :class:`SimResult` over its settled steps.

    :return: ``nees_mean`` (16 dof, mean over settled steps and runs), ``nees_fraction`` (settled
        steps whose run-averaged NEES is in the band), ``band`` (lo, hi), ``consistent``,
        ``nees_fraction_all_steps`` (the simulator's metric over all k >= 1), ``baseline_nees_mean``
        (6 dof NEES of the baseline error ``T x``, kept runs), ``nees_blocks`` (mean NEES of each
        state block on the kept runs, with its dof), ``nis_mean_per_dof``, ``length_rmse_mm``,
        ``baseline_angle_rmse_arcsec`` (paper B J), ``rejected``.
    """
    N = result.runs
    settled = result.t >= result.cfg.simulation.settle_s
    settled[0] = False
    avg = result.nees[settled].mean(axis=1)
    lo, hi = nees_band(N)
    mean = float(result.nees[settled].mean())
    n_keep = result.kept_P.shape[1]
    e = (result.x_filt - result.x_true)[settled, :n_keep]
    P = result.kept_P[settled]
    T = result.fm.mast.T
    out6 = _mahalanobis(e @ T.T, np.einsum('ij,knjl,ml->knim', T, P, T))
    blocks = {name: {'mean': float(_mahalanobis(e[..., sl], P[..., sl, sl]).mean()),
                     'dof': sl.stop - sl.start} for name, sl in _BLOCKS}
    m = result.metrics
    return {
        'nees_mean': mean,
        'nees_fraction': float(np.mean((avg >= lo) & (avg <= hi))),
        'band': [lo, hi],
        'consistent': bool(lo <= mean <= hi),
        'blocks_consistent': all(b['mean'] <= nees_band(n_keep, b['dof'])[1] for b in blocks.values()),
        'nees_fraction_all_steps': m['nees_fraction_in_band'],
        'baseline_nees_mean': float(out6.mean()),
        'baseline_nees_runs': int(n_keep),
        'nees_blocks': blocks,
        'nis_mean_per_dof': m['nis_mean_per_dof'],
        'length_rmse_mm': m['length_rmse_mm'],
        'baseline_angle_rmse_arcsec': m['baseline_angle_rmse_arcsec'],
        'length_sigma_filter_mm': m['length_sigma_filter_mm'],
        'baseline_angle_sigma_filter_arcsec': m['baseline_angle_sigma_filter_arcsec'],
        'rejected': m['rejected'],
        'wall_s': m['wall_s'],
    }


def _run(cfg, runs: int, seed: int, duration_s: float | None) -> dict:
    from insar_metrology.core.simulation import simulate

    r = simulate(cfg, runs=runs, seed=seed, duration_s=duration_s, keep_runs=runs)
    return consistency_summary(r)


def _apply(cfg, overrides: Sequence[tuple[str, object]], source: str):
    for key, value in overrides:
        cfg = replace_path(cfg, key, value, source=source)
    return cfg


# --------------------------------------------------------------------------------------------
# process-noise inflation search
# --------------------------------------------------------------------------------------------
CRITERIA = ('mean', 'blocks')


def _passes(res: dict, criterion: str) -> bool:
    if criterion == 'mean':
        return res['nees_mean'] <= res['band'][1]
    return res['blocks_consistent']


def find_inflation(cfg: ScenarioConfig, runs: int, seed: int, duration_s: float | None = None, factor: float = 4.0,
                   max_scale: float = 1e6, refine: int = 3, at_one: dict | None = None,
                   criterion: str = 'mean', log: Callable[[str], None] | None = None) -> dict:
    """
    Smallest ``filter.process_noise_scale`` s >= 1 that passes ``criterion``: ``'mean'``, the mean
    settled NEES (16 dof) is at or below the upper band edge (:func:`consistency_summary`);
    ``'blocks'``, the mean NEES of every state block (bias position, bias attitude, each mode) is
    at or below the upper edge of its own band.  Search: a geometric grid ``1, f, f^2, ...`` up to
    ``max_scale``, then ``refine`` bisections in log(s) between the last failing and the first
    passing scale (resolution ``f^(2^-refine)``).  The NEES falls monotonically with s in every
    case studied (more Q, larger P).

    :param at_one: the summary at s = 1 if already computed (saves one simulation).
    :return: ``scale`` (None if even ``max_scale`` fails), ``summary`` at that scale, ``at_one``
        (the summary at s = 1), ``trace`` [(s, nees_mean)] of every simulation, in order.
    """
    def at(s: float) -> dict:
        c = replace_path(cfg, 'filter.process_noise_scale', float(s), source='find_inflation')
        res = _run(c, runs, seed, duration_s)
        trace.append((float(s), res['nees_mean']))
        if log:
            worst = max(res['nees_blocks'].items(), key=lambda kv: kv[1]['mean'] / kv[1]['dof'])
            log(f'    q x {s:10.4g}: NEES mean {res["nees_mean"]:10.3f} (band <= {res["band"][1]:.2f}), '
                f'worst block {worst[0]} {worst[1]["mean"]:.2f}/{worst[1]["dof"]} dof, '
                f'length RMSE {res["length_rmse_mm"]:.4f} mm')
        return res

    trace: list[tuple[float, float]] = []
    base = at_one if at_one is not None else at(1.0)
    if at_one is not None:
        trace.append((1.0, at_one['nees_mean']))
    if criterion not in CRITERIA:
        raise ValueError(f'criterion: expected one of {CRITERIA}, got {criterion!r}')
    hi = lambda res: _passes(res, criterion)  # noqa: E731
    if hi(base):
        return {'scale': 1.0, 'summary': base, 'at_one': base, 'trace': trace}
    s_fail, s_pass, pass_res = 1.0, None, None
    s = 1.0
    while s * factor <= max_scale * (1 + 1e-9):
        s *= factor
        res = at(s)
        if hi(res):
            s_pass, pass_res = s, res
            break
        s_fail = s
    if s_pass is None:
        return {'scale': None, 'summary': None, 'at_one': base, 'trace': trace}
    for _ in range(refine):
        mid = math.sqrt(s_fail * s_pass)
        res = at(mid)
        if hi(res):
            s_pass, pass_res = mid, res
        else:
            s_fail = mid
    return {'scale': s_pass, 'summary': pass_res, 'at_one': base, 'trace': trace}


# --------------------------------------------------------------------------------------------
# the mismatch study
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MismatchCase:
    """
    One model-mismatch case.

    :ivar common: overrides applied to both the matched reference and the mismatched run.
    :ivar mismatch: overrides that make the truth and the filter model differ.
    """

    name: str
    description: str
    common: tuple[tuple[str, object], ...]
    mismatch: tuple[tuple[str, object], ...]


def default_mismatch_cases(base_cfg: ScenarioConfig) -> list[MismatchCase]:
    """The four cases of the study (a: nonlinear roll, b: frequency +5 %, c: damping x1.5, x0.5)."""
    nl = NONLINEAR_ROLL
    damping = (nl['damping_roll1'],) + tuple(base_cfg.mast.damping[1:])
    return [
        MismatchCase('nonlinear_roll',
                     f"truth: 1st roll mode nonlinear (stiffening {nl['stiffening_1pm2']:g} 1/m^2, "
                     f"Coulomb {nl['friction_mps2']:g} m/s^2), xi_1 = {nl['damping_roll1']} in both",
                     (('mast.damping', damping),),
                     (('mast.nonlinear_roll_mode', True),
                      ('mast.nonlinear_stiffening', nl['stiffening_1pm2']),
                      ('mast.nonlinear_friction', nl['friction_mps2']))),
        MismatchCase('frequency_x1.05', "filter's modal frequencies 5 % high", (),
                     (('filter.frequency_scale', 1.05),)),
        MismatchCase('damping_x1.5', "filter's damping ratios 50 % high", (),
                     (('filter.damping_scale', 1.5),)),
        MismatchCase('damping_x0.5', "filter's damping ratios 50 % low", (),
                     (('filter.damping_scale', 0.5),)),
    ]


def mismatch_study(base_cfg: ScenarioConfig, runs: int = 30, seed: int | None = None, duration_s: float | None = 40.0,
                   cases: Sequence[MismatchCase] | None = None, factor: float = 4.0,
                   max_scale: float = 1e6, refine: int = 3, criterion: str = 'mean',
                   log: Callable[[str], None] | None = None) -> list[dict]:
    """
    For each case: the matched reference, the mismatched filter at ``process_noise_scale`` 1 and
    the smallest inflation that restores consistency (:func:`find_inflation`).

    :param base_cfg: the scenario (its own ``filter.process_noise_scale`` is reset to 1).
    :param runs: Monte Carlo runs per simulation.
    :param seed: common seed of every simulation (default ``base_cfg.simulation.seed``).
    :param duration_s: simulated time per run [s] (None: the config's).
    :return: one dict per case: ``case``, ``description``, ``scenario``, ``runs``, ``seed``,
        ``duration_s``, ``reference``, ``mismatched`` and ``inflated`` (each a
        :func:`consistency_summary`, ``inflated`` None if no scale up to ``max_scale`` works),
        ``inflation``, ``trace``, and the RMSE cost ``length_rmse_ratio`` /
        ``baseline_angle_rmse_ratio`` (inflated over reference).
    """
    seed = base_cfg.simulation.seed if seed is None else int(seed)
    base_cfg = replace_path(base_cfg, 'filter.process_noise_scale', 1.0, source='mismatch_study')
    cases = default_mismatch_cases(base_cfg) if cases is None else cases
    rows = []
    for case in cases:
        if log:
            log(f'[study mismatch] {base_cfg.name}: {case.name} ({case.description})')
        ref_cfg = _apply(base_cfg, case.common, f'case {case.name}')
        bad_cfg = _apply(ref_cfg, case.mismatch, f'case {case.name}')
        ref = _run(ref_cfg, runs, seed, duration_s)
        if log:
            log(f'    matched reference: NEES mean {ref["nees_mean"]:.3f}, '
                f'length RMSE {ref["length_rmse_mm"]:.4f} mm')
        found = find_inflation(bad_cfg, runs, seed, duration_s, factor=factor, max_scale=max_scale,
                               refine=refine, criterion=criterion, log=log)
        inf = found['summary']
        rows.append({
            'case': case.name, 'description': case.description, 'scenario': base_cfg.name,
            'filter': base_cfg.filter.kind, 'measurement_model': base_cfg.simulation.measurement_model,
            'runs': runs, 'seed': seed, 'criterion': criterion,
            'duration_s': duration_s if duration_s is not None else base_cfg.simulation.duration_s,
            'overrides': [list(o) for o in case.common + case.mismatch],
            'reference': ref, 'mismatched': found['at_one'], 'inflation': found['scale'],
            'inflated': inf, 'trace': found['trace'],
            'length_rmse_ratio': inf['length_rmse_mm'] / ref['length_rmse_mm'] if inf else None,
            'baseline_angle_rmse_ratio': inf['baseline_angle_rmse_arcsec'] / ref['baseline_angle_rmse_arcsec'] if inf else None,
        })
    return rows


# --------------------------------------------------------------------------------------------
# KF vs EKF under large static bending
# --------------------------------------------------------------------------------------------
ALONG_MAST = ('foreshortening', 'same')


def along_mast_sigma(amplitude_m: float, length_m: float, along_mast: str = 'foreshortening') -> float:
    """
    1-sigma of the along-mast (ICS y) position bias that goes with a bending of tip deflection
    ``A``: ``'foreshortening'`` the uniform-curvature shortening of the tip's projection,
    ``int_0^L (w')^2 / 2 ds = 2 A^2 / (3 L)`` (28 um at 5 cm, 11 mm at 1 m), or ``'same'``: ``A``
    (what the scalar ``initial.bias_pos_var_m2`` gives: a length change as large as the bending).
    """
    if along_mast == 'foreshortening':
        return 2.0 * amplitude_m ** 2 / (3.0 * length_m)
    if along_mast == 'same':
        return float(amplitude_m)
    raise ConfigError(f'along_mast: expected one of {ALONG_MAST}, got {along_mast!r}')


def bending_config(base_cfg: ScenarioConfig, amplitude_m: float, kind: str) -> ScenarioConfig:
    """
    ``base_cfg`` with a static bending prior of tip deflection sigma ``A`` (``bias_pos_var_m2 =
    A^2``) and tip slope sigma ``2 A / L`` on the attitude axes (uniform curvature ``kappa = 2 A /
    L^2`` of the cantilever, ``L = mast.length_m``), the truth drawn from it, the exact
    measurement model and filter ``kind``.  The along-mast axis is set by :func:`bending_study`.
    """
    L = base_cfg.mast.length_m
    A = float(amplitude_m)
    return _apply(base_cfg, (('initial.bias_pos_var_m2', A * A),
                             ('initial.bias_att_var_rad2', (2.0 * A / L) ** 2),
                             ('initial.truth_from_prior', True),
                             ('simulation.measurement_model', 'exact'),
                             ('filter.kind', kind)), f'bending A = {A} m')


def _run_bending(cfg, A: float, along_mast: str, runs: int, seed: int, duration_s):
    sig_y = along_mast_sigma(A, cfg.mast.length_m, along_mast)
    weights = (1.0, (sig_y / A) ** 2, 1.0)
    cfg = replace_path(cfg, 'initial.bias_pos_axis_weights', weights, source='bending_study')
    return _run(cfg, runs, seed, duration_s)


def bending_study(base_cfg: ScenarioConfig, amplitudes_m: Sequence[float] = (0.01, 0.05, 0.2, 0.5, 1.0, 2.0),
                  runs: int = 30, seed: int | None = None, duration_s: float | None = 40.0,
                  along_mast: str = 'foreshortening',
                  log: Callable[[str], None] | None = None) -> list[dict]:
    """
    KF (fixed H at the nominal geometry) vs EKF at each bending amplitude (:func:`bending_config`),
    the along-mast position sigma by :func:`along_mast_sigma`.

    :return: one dict per amplitude: ``amplitude_m``, ``tip_slope_sigma_deg``,
        ``along_mast_sigma_m``, ``kf``, ``ekf`` (:func:`consistency_summary` each),
        ``length_rmse_ratio_kf_ekf``, ``baseline_angle_rmse_ratio_kf_ekf``.
    """
    seed = base_cfg.simulation.seed if seed is None else int(seed)
    rows = []
    for A in amplitudes_m:
        row = {'amplitude_m': float(A),
               'tip_slope_sigma_deg': float(np.degrees(2.0 * A / base_cfg.mast.length_m)),
               'along_mast': along_mast,
               'along_mast_sigma_m': along_mast_sigma(A, base_cfg.mast.length_m, along_mast),
               'scenario': base_cfg.name, 'runs': runs, 'seed': seed,
               'duration_s': duration_s if duration_s is not None else base_cfg.simulation.duration_s}
        for kind in ('kf', 'ekf'):
            row[kind] = _run_bending(bending_config(base_cfg, A, kind), A, along_mast, runs, seed,
                                     duration_s)
            if log:
                s = row[kind]
                log(f'[study nonlinear] A = {A:g} m, {kind:3s}: NEES mean {s["nees_mean"]:10.3f} '
                    f'(in band {s["nees_fraction"]:.2f}), length RMSE {s["length_rmse_mm"]:.4f} mm, '
                    f'baseline angle RMSE {s["baseline_angle_rmse_arcsec"]:.4f} arcsec, rejected {s["rejected"]}, '
                    f'{s["wall_s"]:.1f} s')
        row['length_rmse_ratio_kf_ekf'] = row['kf']['length_rmse_mm'] / row['ekf']['length_rmse_mm']
        row['baseline_angle_rmse_ratio_kf_ekf'] = (row['kf']['baseline_angle_rmse_arcsec']
                                             / row['ekf']['baseline_angle_rmse_arcsec'])
        rows.append(row)
    return rows


# --------------------------------------------------------------------------------------------
# the nonlinear roll truth, on its own
# --------------------------------------------------------------------------------------------
def roll_free_decay(a0_m: float, duration_s: float = 60.0, dt_s: float = 0.05,
                    frequency_hz: float = 0.096, damping: float | None = None,
                    stiffening: float | None = None, friction: float | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """
    Free decay of the truth's nonlinear first roll mode
    (:func:`insar_metrology.core.truth.nonlinear_roll`) from amplitude ``a0_m`` at rest.
    Defaults: :data:`NONLINEAR_ROLL`.

    :return: ``t`` (K+1,) [s], ``a`` (K+1,) tip amplitude [m].
    """
    from insar_metrology.core.truth import nonlinear_roll

    nl = NONLINEAR_ROLL
    xi = nl['damping_roll1'] if damping is None else damping
    k = nl['stiffening_1pm2'] if stiffening is None else stiffening
    c = nl['friction_mps2'] if friction is None else friction
    w = 2.0 * np.pi * frequency_hz
    K = int(round(duration_s / dt_s))
    x, v = np.array([float(a0_m)]), np.array([0.0])
    out = np.empty(K + 1)
    out[0] = x[0]
    for i in range(1, K + 1):
        x, v = nonlinear_roll(x, v, w, xi, dt_s, k, c)
        out[i] = x[0]
    return np.arange(K + 1) * dt_s, out


def zero_crossing_period(t: np.ndarray, a: np.ndarray, crossings: int = 4) -> float:
    """Mean period [s] from the first ``crossings`` + 1 zero crossings (linear interpolation)."""
    i = np.nonzero(np.sign(a[:-1]) * np.sign(a[1:]) < 0)[0]
    if len(i) < crossings + 1:
        raise ValueError(f'only {len(i)} zero crossings; need {crossings + 1}')
    i = i[:crossings + 1]
    tc = t[i] + (t[i + 1] - t[i]) * a[i] / (a[i] - a[i + 1])
    return float(2.0 * np.mean(np.diff(tc)))


def decay_peaks(t: np.ndarray, a: np.ndarray, floor: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Positive local maxima ``(t_peak, a_peak)`` above ``floor`` (the envelope of a free decay)."""
    i = np.nonzero((a[1:-1] > a[:-2]) & (a[1:-1] >= a[2:]) & (a[1:-1] > floor))[0] + 1
    return t[i], a[i]


# --------------------------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------------------------
def plot_mismatch(rows: list[dict], path: str | Path) -> Path:
    """NEES mean vs process-noise scale for each case, with the band and the matched reference."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    ax = axes[0]
    for j, row in enumerate(rows):
        tr = sorted(row['trace'])
        ax.loglog([s for s, _ in tr], [v for _, v in tr], 'o-', color=f'C{j}', ms=3,
                  label=f"{row['case']} (x{row['inflation']:.3g})" if row['inflation'] else row['case'])
        ax.axhline(row['reference']['nees_mean'], color=f'C{j}', lw=0.6, ls=':')
    lo, hi = rows[0]['reference']['band']
    ax.axhspan(lo, hi, color='0.85', label='95 % band (mean NEES)')
    ax.set_xlabel('filter.process_noise_scale [1]')
    ax.set_ylabel('mean NEES, settled steps [1] (16 dof)')
    ax.grid(True, which='both', alpha=0.3)
    ax.legend(fontsize=7)
    r0 = rows[0]
    ax.set_title(f"model mismatch: NEES vs Q inflation (criterion {r0['criterion']})\n"
                 f"{r0['scenario']} ({r0['filter']}), "
                 f"{r0['runs']} runs x {r0['duration_s']:g} s, seed {r0['seed']}", fontsize=9)
    ax = axes[1]
    names = [r['case'] for r in rows]
    x = np.arange(len(rows))
    ref = [r['reference']['length_rmse_mm'] for r in rows]
    bad = [r['mismatched']['length_rmse_mm'] for r in rows]
    inf = [r['inflated']['length_rmse_mm'] if r['inflated'] else np.nan for r in rows]
    for off, vals, lab in ((-0.27, ref, 'matched'), (0.0, bad, 'mismatched, q x 1'),
                           (0.27, inf, 'mismatched, inflated')):
        ax.bar(x + off, vals, width=0.26, label=lab)
    ax.set_xticks(x)
    ax.set_xticklabels(names, fontsize=8)
    ax.set_ylabel('baseline length RMSE [mm]')
    ax.set_title('RMSE cost of the inflation (same truth draws)', fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(True, axis='y', alpha=0.3)
    return save_figure(fig, path)


def plot_roll_decay(path: str | Path, amplitudes_m: Sequence[float] = (1e-3, 3e-3)) -> Path:
    """Free decay of the nonlinear roll truth at two amplitudes beside the linear model's."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.8))
    for j, a0 in enumerate(amplitudes_m):
        t, a = roll_free_decay(a0)
        p = zero_crossing_period(t, a, crossings=2)
        ax.plot(t, a * 1e3, color=f'C{j}', lw=0.9, label=f'nonlinear truth, a0 = {a0 * 1e3:g} mm '
                                                           f'(period {p:.2f} s)')
        tl, al = roll_free_decay(a0, stiffening=0.0, friction=0.0)
        ax.plot(tl, al * 1e3, color=f'C{j}', lw=0.6, ls=':', label=f'linear model, a0 = {a0 * 1e3:g} mm')
        tp, ap = decay_peaks(t, a, floor=0.05 * a0)
        ax.plot(tp, ap * 1e3, 'k.', ms=4)
    nl = NONLINEAR_ROLL
    ax.set_xlabel('time [s]')
    ax.set_ylabel('1st roll tip amplitude [mm]')
    ax.set_title(f"Nonlinear 1st roll mode (truth): xi = {nl['damping_roll1']}, k = "
                 f"{nl['stiffening_1pm2']:g} 1/m², Coulomb c = {nl['friction_mps2']:g} m/s²; "
                 'linear model period 10.42 s', fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc='upper right')
    return save_figure(fig, path)


def plot_bending(rows: list[dict], path: str | Path) -> Path:
    """NEES mean and length and baseline-angle RMSE of KF and EKF against the bending amplitude."""
    plt = pyplot()
    A = np.array([r['amplitude_m'] for r in rows])
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.0))
    for kind, mk in (('kf', 'o-'), ('ekf', 's--')):
        axes[0].loglog(A, [r[kind]['nees_mean'] for r in rows], mk, label=kind.upper())
        axes[1].loglog(A, [r[kind]['length_rmse_mm'] for r in rows], mk, label=kind.upper())
        axes[2].loglog(A, [r[kind]['baseline_angle_rmse_arcsec'] for r in rows], mk, label=kind.upper())
    lo, hi = rows[0]['kf']['band']
    axes[0].axhspan(lo, hi, color='0.85', label='95 % band')
    for ax, ylab in zip(axes, ('mean NEES, settled [1] (16 dof)', 'baseline length RMSE [mm]',
                               'baseline angle RMSE [arcsec]')):
        ax.set_xlabel('static bending: tip deflection sigma A [m]')
        ax.set_ylabel(ylab)
        ax.grid(True, which='both', alpha=0.3)
        ax.legend(fontsize=8)
    r0 = rows[0]
    axes[0].set_title(f"KF (fixed H) vs EKF, exact model\n{r0['scenario']}, {r0['runs']} runs x "
                      f"{r0['duration_s']:g} s, seed {r0['seed']}, along-mast: {r0['along_mast']}",
                      fontsize=9)
    return save_figure(fig, path)


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------
def _log(args) -> Callable[[str], None] | None:
    return (lambda s: print(s, file=sys.stderr, flush=True)) if not args.quiet else None


def _load(args):
    from insar_metrology.core.config import load_scenario

    if args.runs < 2:
        raise ConfigError(f'--runs: must be >= 2, got {args.runs}')
    return load_scenario(args.config)


def _fmt(v, spec='.3f'):
    return '-' if v is None else format(v, spec)


def _study_mismatch(args: argparse.Namespace) -> int:
    cfg = _load(args)
    rows = mismatch_study(cfg, runs=args.runs, seed=args.seed, duration_s=args.duration,
                          max_scale=args.max_scale, criterion=args.criterion, log=_log(args))
    plots = []
    if args.plots:
        out = Path(args.plots)
        out.mkdir(parents=True, exist_ok=True)
        plots = [str(plot_mismatch(rows, out / f'mismatch_{cfg.name}_{args.criterion}.png')),
                 str(plot_roll_decay(out / 'nonlinear_roll_decay.png'))]
    if args.json:
        print(json.dumps({'study': 'mismatch', 'rows': rows, 'plots': plots}, indent=2))
        return 0
    lo, hi = rows[0]['reference']['band']
    print(f"model mismatch, {rows[0]['scenario']} ({rows[0]['measurement_model']} model, "
          f"{rows[0]['filter']}), {args.runs} runs x {rows[0]['duration_s']:g} s, seed {rows[0]['seed']}; "
          f'mean-NEES band [{lo:.2f}, {hi:.2f}], criterion {args.criterion}')
    print(f"  {'case':<16} {'NEES ref':>9} {'NEES q=1':>10} {'in band':>7} {'q scale':>9} "
          f"{'NEES':>7} {'in band':>7} {'L RMSE ref/infl [mm]':>22} {'J RMSE ref/infl [arcsec]':>24}")
    for r in rows:
        inf = r['inflated'] or {}
        print(f"  {r['case']:<16} {r['reference']['nees_mean']:9.2f} {r['mismatched']['nees_mean']:10.2f} "
              f"{r['mismatched']['nees_fraction']:7.2f} {_fmt(r['inflation'], '9.3g')} "
              f"{_fmt(inf.get('nees_mean'), '7.2f')} {_fmt(inf.get('nees_fraction'), '7.2f')} "
              f"{r['reference']['length_rmse_mm']:11.4f}/{_fmt(inf.get('length_rmse_mm'), '.4f'):<10} "
              f"{r['reference']['baseline_angle_rmse_arcsec']:10.4f}/{_fmt(inf.get('baseline_angle_rmse_arcsec'), '.4f')}")
    for p in plots:
        print(f'  wrote {p}')
    return 0


def _study_nonlinear(args: argparse.Namespace) -> int:
    cfg = _load(args)
    try:
        amps = [float(a) for a in args.amplitudes.split(',')]
    except ValueError:
        raise ConfigError(f'--amplitudes: expected comma-separated metres, got {args.amplitudes!r}') from None
    if not amps or min(amps) <= 0:
        raise ConfigError(f'--amplitudes: must be > 0, got {args.amplitudes!r}')
    rows = bending_study(cfg, amps, runs=args.runs, seed=args.seed, duration_s=args.duration,
                         along_mast=args.along_mast, log=_log(args))
    plots = []
    if args.plots:
        out = Path(args.plots)
        out.mkdir(parents=True, exist_ok=True)
        plots = [str(plot_bending(rows, out / f'bending_kf_ekf_{cfg.name}_{args.along_mast}.png'))]
    if args.json:
        print(json.dumps({'study': 'nonlinear', 'rows': rows, 'plots': plots}, indent=2))
        return 0
    lo, hi = rows[0]['kf']['band']
    print(f"KF (fixed H) vs EKF under static bending, {cfg.name} (exact model), {args.runs} runs x "
          f"{rows[0]['duration_s']:g} s, seed {rows[0]['seed']}, along-mast sigma: {args.along_mast}; "
          f"mean-NEES band [{lo:.2f}, {hi:.2f}]")
    print(f"  {'A [m]':>6} {'slope [deg]':>11} {'NEES kf':>10} {'ekf':>8} {'in band kf':>10} {'ekf':>5} "
          f"{'L RMSE kf':>10} {'ekf [mm]':>9} {'J RMSE kf':>10} {'ekf [arcsec]':>12}")
    for r in rows:
        k, e = r['kf'], r['ekf']
        print(f"  {r['amplitude_m']:6g} {r['tip_slope_sigma_deg']:11.3f} {k['nees_mean']:10.2f} "
              f"{e['nees_mean']:8.2f} {k['nees_fraction']:10.2f} {e['nees_fraction']:5.2f} "
              f"{k['length_rmse_mm']:10.4f} {e['length_rmse_mm']:9.4f} {k['baseline_angle_rmse_arcsec']:10.4f} "
              f"{e['baseline_angle_rmse_arcsec']:8.4f}")
    for p in plots:
        print(f'  wrote {p}')
    return 0


def add_study_commands(subparsers: SubParsers) -> None:
    """Register ``study mismatch`` and ``study nonlinear`` on the top-level sub-parsers."""
    study = subparsers.add_parser('study', help='model studies: mismatch, KF vs EKF under bending')
    ssub = study.add_subparsers(dest='study', required=True)

    def common(p, runs: int, duration: float):
        p.add_argument('--config', required=True, help='scenario YAML (config/*.yaml)')
        p.add_argument('--runs', type=int, default=runs, help=f'Monte Carlo runs (default {runs})')
        p.add_argument('--duration', type=float, default=duration,
                       help=f'simulated time per run [s] (default {duration:g})')
        p.add_argument('--seed', type=int, help='common seed (default: config simulation.seed)')
        p.add_argument('--json', action='store_true', help='print one JSON object')
        p.add_argument('--plots', metavar='DIR', help='write the study figures as PNGs')
        p.add_argument('--quiet', action='store_true', help='no progress lines on stderr')

    p = ssub.add_parser('mismatch', help='truth differs from the filter model: NEES and the Q '
                                         'inflation that restores consistency')
    common(p, 30, 40.0)
    p.add_argument('--max-scale', type=float, default=1e6, help='largest Q inflation tried')
    p.add_argument('--criterion', choices=CRITERIA, default='mean',
                   help="consistency: 'mean' 16-state mean NEES in band (default), 'blocks' every "
                        'state block in its own band')
    p.set_defaults(func=_study_mismatch)

    p = ssub.add_parser('nonlinear', help='fixed-H KF vs EKF under a large static thermal bending')
    common(p, 30, 40.0)
    p.add_argument('--amplitudes', default='0.01,0.05,0.2,0.5,1,2',
                   help='tip deflection sigmas A [m], comma-separated (default 0.01,...,2)')
    p.add_argument('--along-mast', choices=ALONG_MAST, default='foreshortening',
                   help="along-mast (y) position sigma: 'foreshortening' 2 A^2 / (3 L) (pure "
                        "bending, default) or 'same' A (the scalar initial.bias_pos_var_m2)")
    p.set_defaults(func=_study_nonlinear)
    from insar_metrology.offline.reading import add_reading_command    # study reading: paper A's unit reading (issue #12)
    add_reading_command(ssub)
    from insar_metrology.offline.faults import add_faults_command      # study faults (issue #14)
    add_faults_command(ssub)
