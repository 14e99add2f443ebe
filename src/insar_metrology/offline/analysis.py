"""
``insar-metrology analyze BAG [--out DIR] [--config FILE] [--json]``: metrics, plots and a report
of a recording (``insar-metrology run --bag DIR``).

It reads the bag (:func:`insar_metrology.offline.replay.load_recording`: rosbags, no ROS), aligns
the live estimates (``baseline``) with the truth (``truth/outboard_pose``) by stamp (integer ns,
exact) and computes the metrics of ``run`` with the same function
(:func:`insar_metrology.metrics.graph_metrics`): length and pointing RMSE on
``t >= simulation.settle_s``, 6-dof NEES of the published pose with the published covariance, NIS
fraction in its 95 % chi^2 band.

NIS.  The estimator publishes its NIS only in the 1 Hz diagnostics, so the NIS is *recomputed by
replaying* the recorded sensor topics through the estimator core with the recorded config
(:mod:`insar_metrology.offline.replay`): every fused stamp, the same numbers as live.  The replay is
checked against the recorded estimates first; only if it does not reproduce them (to 1e-9) or the
bag has no sensor topics, the NIS falls back to the 1 Hz diagnostics.  ``nis_source`` says which.

A dual-side recording (``run --config config/dual_side_live.yaml --bag DIR``, issue #16) without
``--namespace``: each side as above (its namespace, its own recorded scenario, outputs in
``--out/<side>``) and the combiner's block (:func:`insar_metrology.offline.dual.analyze_dual`).

Outputs, in ``--out`` (default ``<BAG>_analysis`` next to the bag): paper A's figures 3-6 for the
recorded run (``fig3_x_error_before.png``, ``fig4_x_error_after.png``, ``fig5_length_error.png``,
``fig6_pointing_error.png``), ``length_angle_error.png`` (paper B's L and J) and ``nees_nis.png``,
errors with +-3 sigma of the *published* covariance; and ``report.html`` (one page: the plots, a
metrics table, the seed and the scenario).  Pointing errors are in ICS axes, as the published
covariance (:mod:`insar_metrology.core.messages`).
"""

from __future__ import annotations

import argparse
import html
import json
import math
import sys
from pathlib import Path

import numpy as np

from insar_metrology.core.config import ScenarioConfig
from insar_metrology.core.configtools import ConfigError, SubParsers
from insar_metrology.core.frames import ARCSEC
from insar_metrology.plots.simulation import PAPER_A_FIGURES
from insar_metrology.offline.replay import (
    CONFIG_KEY,
    REPRODUCE_TOL,
    RecordingError,
    add_replay_command,
    compare_estimates,
    load_recording,
    recorded_config,
    replay,
)

__all__ = ['analyze_bag', 'bag_plot_data', 'plot_bag', 'write_report', 'diagnostics_nis',
           'format_metrics', 'add_analysis_commands', 'PLOT_FILES', 'REPORT_FILE']

PLOT_FILES = PAPER_A_FIGURES + ('nees_nis.png',)
REPORT_FILE = 'report.html'


# ---------------------------------------------------------------------------- NIS
def diagnostics_nis(diagnostics: list) -> dict:
    """
    stamp [ns] -> ``(NIS camera + laser, their dof)`` from the estimator's diagnostics (1 Hz and
    at changes of state): the last NIS of each sensor that had dof at ``stamp_ns``.
    """
    out = {}
    for _, values in diagnostics:
        try:
            t = int(values['stamp_ns'])
            nis = {s: float(values[f'nis_{s}']) for s in ('camera', 'laser')}
            dof = {s: int(values[f'dof_{s}']) for s in ('camera', 'laser')}
        except (KeyError, ValueError):
            continue
        if t > 0 and sum(dof.values()) > 0:
            out[t] = (sum(nis[s] for s in nis if dof[s]), sum(dof.values()))
    return out


# ---------------------------------------------------------------------------- plot data
def bag_plot_data(cfg: ScenarioConfig, truth: dict, estimates: dict, nis: dict) -> dict:
    """
    Every array the figures draw, for the stamps with both an estimate and the truth.

    :param cfg: the scenario (nominal geometry, dt, settle time).
    :param truth: stamp [ns] -> ``(m, M)``; ``estimates``: stamp [ns] -> ``(m, M, cov6)``
        (published covariance, ICS axes); ``nis``: stamp [ns] -> ``(nis, dof)``.
    :return: dict with ``t`` (K,) [s] (``t = 0`` one step before the first truth, as ``run``);
        ``before_mm`` (K, 3) the true baseline deviation ``m - m_nominal`` (ICS) [mm];
        ``after_mm``, ``after_3sigma_mm`` (K, 3) the position error ``m_hat - m`` and 3 sqrt of the
        published variances [mm]; ``pointing_arcsec``, ``pointing_3sigma_arcsec`` (K, 3) the OCS
        turn error (ICS axes) [arcsec]; ``length_mm``, ``length_3sigma_mm``, ``angle_arcsec``,
        ``angle_3sigma_arcsec`` (K,) paper B's L and J errors and their 3-sigma by ``C_L``,
        ``C_J`` at the nominal baseline; ``nees`` (K,) 6-dof NEES with ``nees_lo``, ``nees_hi``
        (95 % band); ``t_nis``, ``nis``, ``nis_lo``, ``nis_hi`` per stamp with dof > 0.
    """
    from insar_metrology.core.estimator import FilterModel, length_angle, length_angle_gradients
    from insar_metrology.core.frames import rotvec_from_dcm
    from insar_metrology.core.kalman import chi2_band, chi2_band_total
    from insar_metrology.core.kalman import nees as kalman_nees

    fm = FilterModel.from_config(cfg)
    stamps = sorted(t for t in estimates if t in truth)
    if not stamps:
        raise RecordingError('no estimate could be aligned with the truth (no common stamps)')
    t0 = min(truth) - int(round(cfg.simulation.dt_s * 1e9))
    t = np.array([(s - t0) * 1e-9 for s in stamps])
    m_true = np.array([truth[s][0] for s in stamps])
    m_est = np.array([estimates[s][0] for s in stamps])
    C = np.array([estimates[s][2] for s in stamps])
    rot = np.array([-rotvec_from_dcm(estimates[s][1].T @ truth[s][1]) for s in stamps])
    sig = 3.0 * np.sqrt(np.clip(np.diagonal(C, axis1=1, axis2=2), 0.0, None))
    C_L, C_J = length_angle_gradients(fm.geom.m)
    L_e, J_e = length_angle(m_est)
    L_t, J_t = length_angle(m_true)
    Cp = C[:, :3, :3]
    e6 = np.concatenate([m_est - m_true, rot], axis=1)
    nees = np.array([kalman_nees(e, c) for e, c in zip(e6, C)])
    nis_st = [s for s in stamps if s in nis and nis[s][1] > 0]
    dof = np.array([nis[s][1] for s in nis_st], dtype=float)
    return {
        't': t,
        'settle_s': cfg.simulation.settle_s,
        'before_mm': (m_true - fm.geom.m) * 1e3,
        'after_mm': (m_est - m_true) * 1e3,
        'after_3sigma_mm': sig[:, :3] * 1e3,
        'pointing_arcsec': rot / ARCSEC,
        'pointing_3sigma_arcsec': sig[:, 3:] / ARCSEC,
        'length_mm': (L_e - L_t) * 1e3,
        'length_3sigma_mm': 3.0 * np.sqrt(np.einsum('i,kij,j->k', C_L, Cp, C_L)) * 1e3,
        'angle_arcsec': (J_e - J_t) / ARCSEC,
        'angle_3sigma_arcsec': 3.0 * np.sqrt(np.einsum('i,kij,j->k', C_J, Cp, C_J)) / ARCSEC,
        'nees': nees,
        'nees_lo': chi2_band(6, 1, 0.95)[0], 'nees_hi': chi2_band(6, 1, 0.95)[1],
        't_nis': np.array([(s - t0) * 1e-9 for s in nis_st]),
        'nis': np.array([nis[s][0] for s in nis_st]),
        'nis_lo': chi2_band_total(dof, 1, 0.95)[0],
        'nis_hi': chi2_band_total(dof, 1, 0.95)[1],
    }


# ---------------------------------------------------------------------------- figures
def plot_bag(d: dict, outdir: str | Path, title: str, nis_source: str = 'replay') -> list[Path]:
    """
    Write the figures of :func:`bag_plot_data` ``d`` as PNGs into ``outdir`` (created if needed);
    the names are :data:`PLOT_FILES`.  ``title`` goes under every figure title.
    """
    from insar_metrology.plots.figure import pyplot, save_figure
    from insar_metrology.plots.simulation import plot_paper_a_figures

    plt = pyplot()
    outdir = Path(outdir)
    t, st = d['t'], d['settle_s']
    paths = plot_paper_a_figures(d, outdir, title, settle_s=st, sigma_label='±3σ (published covariance)')

    fig, axes = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    ax = axes[0]
    ax.semilogy(t, d['nees'], lw=0.7, label='NEES (6 dof, published covariance)')
    ax.axhline(d['nees_lo'], color='k', ls='--', lw=0.7, label='95 % χ² band')
    ax.axhline(d['nees_hi'], color='k', ls='--', lw=0.7)
    inside = np.mean((d['nees'] >= d['nees_lo']) & (d['nees'] <= d['nees_hi']))
    ax.legend(loc='upper right', fontsize=7, title=f'{100 * inside:.1f} % of estimates in band',
              title_fontsize=7)
    ax = axes[1]
    if d['nis'].size:
        ax.semilogy(d['t_nis'], d['nis'], lw=0.7, marker='.' if d['nis'].size < 100 else None,
                    label=f'NIS camera + laser ({nis_source})')
        ax.plot(d['t_nis'], d['nis_lo'], 'k--', lw=0.7, label='95 % χ² band (its dof)')
        ax.plot(d['t_nis'], d['nis_hi'], 'k--', lw=0.7)
        inside = np.mean((d['nis'] >= d['nis_lo']) & (d['nis'] <= d['nis_hi']))
        ax.legend(loc='upper right', fontsize=7, title=f'{100 * inside:.1f} % of stamps in band',
                  title_fontsize=7)
    for ax, label in ((axes[0], 'NEES [1]'), (axes[1], 'NIS [1]')):
        ax.axvline(d['settle_s'], color='0.6', lw=0.6, ls=':')
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[1].set_xlabel('time [s]')
    axes[0].set_title(f'Filter consistency: NEES and NIS against their χ² bands\n{title}', fontsize=9)
    paths.append(save_figure(fig, outdir / PLOT_FILES[5]))
    return paths


# ---------------------------------------------------------------------------- report
def _fmt(v) -> str:
    if isinstance(v, float):
        return 'nan' if math.isnan(v) else f'{v:.6g}'
    if isinstance(v, dict):
        return ', '.join(f'{k} {_fmt(x)}' for k, x in v.items())
    return str(v)


def write_report(path: str | Path, metrics: dict, plots: list, config_text: str) -> Path:
    """One self-describing HTML page: title, seed, metrics table, the figures, the scenario."""
    path = Path(path)
    e = html.escape
    rows = '\n'.join(f'<tr><th>{e(str(k))}</th><td>{e(_fmt(v))}</td></tr>'
                     for k, v in metrics.items() if k not in ('plots', 'report', 'vs_replay'))
    cmp = metrics.get('vs_replay') or {}
    if cmp:
        rows += ('\n<tr><th>replay vs recorded</th><td>' +
                 e(f"{cmp['common']} common stamps, max |dm| {cmp['max_position_m']:.3g} m, "
                   f"covariance {cmp['max_covariance_rel']:.3g} (relative)") + '</td></tr>')
    figs = '\n'.join(f'<figure><img src="{e(Path(p).name)}" alt="{e(Path(p).stem)}">'
                     f'<figcaption>{e(Path(p).stem)}</figcaption></figure>' for p in plots)
    title = f"{metrics.get('scenario')} — {metrics.get('bag')}"
    text = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{e(title)}</title>
<style>
body {{ font-family: sans-serif; max-width: 1100px; margin: 1em auto; color: #222; }}
table {{ border-collapse: collapse; font-size: 0.9em; }}
th, td {{ border: 1px solid #ccc; padding: 2px 8px; text-align: left; }}
th {{ background: #f4f4f4; font-weight: normal; }}
figure {{ display: inline-block; margin: 4px; }} img {{ width: 520px; }}
figcaption {{ font-size: 0.8em; color: #666; }}
pre {{ background: #f8f8f8; padding: 8px; font-size: 0.8em; max-height: 30em; overflow: auto; }}
</style></head><body>
<h1>Recording {e(str(metrics.get('bag')))}</h1>
<p>scenario <b>{e(str(metrics.get('scenario')))}</b> ({e(str(metrics.get('measurement_model')))} model,
{e(str(metrics.get('filter')))}), seed <b>{e(str(metrics.get('seed')))}</b>;
NIS {e(str(metrics.get('nis_source')))}. Errors are estimate − truth, aligned by stamp; bands are
±3σ of the published covariance; metrics on t ≥ {e(_fmt(metrics.get('settled_from_s')))} s.</p>
<h2>Metrics</h2>
<table>
{rows}
</table>
<h2>Figures</h2>
{figs}
<h2>Scenario (insar_metrology.config)</h2>
<pre>{e(config_text)}</pre>
</body></html>
"""
    path.write_text(text, encoding='utf-8')
    return path


# ---------------------------------------------------------------------------- analysis
def analyze_bag(bag: str | Path, out: str | Path | None = None, *, config: str | Path | None = None,
                namespace: str | None = None, plots: bool = True) -> dict:
    """
    The metrics of a recording (module docstring), and its plots and report unless ``plots`` is
    False.

    :param config: scenario file for a bag that does not store its own (older recordings).
    :raises RecordingError: not a bag, no ``baseline`` or no truth, nothing to align (message
        names the path or the topic).
    """
    from insar_metrology.core.configtools import dump_yaml, to_mapping
    from insar_metrology.metrics import GraphRun, graph_metrics
    from insar_metrology.offline.replay import TRUTH

    rec = load_recording(bag, namespace)
    if not rec.truth:
        raise RecordingError(f'{rec.path}: no {rec.topic(TRUTH)} messages (the truth) in the bag: '
                             'nothing to compare the estimates with')
    cfg = recorded_config(rec, fallback=config)
    cmp = None
    nis, source = {}, 'none'
    if rec.sensors:
        result = replay(rec, cfg)
        cmp = compare_estimates(rec.estimates, result.estimates)
        if (cmp['only_reference'] == 0 and cmp['max_position_m'] <= REPRODUCE_TOL
                and cmp['max_covariance_rel'] <= REPRODUCE_TOL):
            nis, source = result.nis, 'recomputed by replay'
    if not nis:
        nis = diagnostics_nis(rec.diagnostics)
        source = 'from the 1 Hz diagnostics' if nis else 'none (no sensor topics, no diagnostics)'
    m = graph_metrics(GraphRun(cfg=cfg, truth=rec.truth, estimates=rec.estimates, nis=nis))
    if 'error' in m:
        raise RecordingError(f'{rec.path}: {m["error"]} ({rec.topic("baseline")} vs '
                             f'{rec.topic(TRUTH)})')
    m['nis_source'] = source
    m['bag'] = str(rec.path)
    m['messages'] = dict(sorted(rec.counts.items()))
    dropped = rec.custom_data.get('insar_metrology.dropped')
    if dropped:
        try:
            m['recorder_dropped'] = sum(json.loads(dropped).values())
        except (ValueError, AttributeError, TypeError):
            pass
    last = next((v for _, v in reversed(rec.diagnostics) if 'state' in v), None)
    if last is not None:
        m['final_state'] = last['state']
    if cmp is not None:
        m['vs_replay'] = cmp
    if plots:
        outdir = Path(out) if out is not None else rec.path.parent / f'{rec.path.name}_analysis'
        d = bag_plot_data(cfg, rec.truth, rec.estimates, nis)
        title = (f'{cfg.name} ({cfg.simulation.measurement_model} model, {cfg.filter.kind}), '
                 f'seed {cfg.simulation.seed}, {rec.path.name}')
        paths = plot_bag(d, outdir, title, nis_source=source.split(' (')[0])
        m['plots'] = [str(p) for p in paths]
        config_text = (rec.custom_data.get(f'{CONFIG_KEY}.{rec.namespace.strip("/")}')
                       or rec.custom_data.get(CONFIG_KEY) or dump_yaml(to_mapping(cfg)))
        m['report'] = str(write_report(outdir / REPORT_FILE, m, paths, config_text))
    return m


def format_metrics(m: dict) -> str:
    """The table ``analyze`` prints (the lines of ``run``)."""
    lines = [f"analyze {m['bag']}: {m['scenario']} ({m['measurement_model']} model, {m['filter']}), "
             f"seed {m['seed']}",
             f"  length RMSE        {m['length_rmse_mm']:.4f} mm",
             f"  baseline angle RMSE {m['baseline_angle_rmse_arcsec']:.4f} arcsec (paper B's J)",
             f"  pointing RMSE      {m['pointing_rmse_arcsec']:.4f} arcsec per axis (paper A's mu)",
             f"  NEES (6 dof) in band {m['nees_fraction_in_band']:.3f} of {m['steps']} estimates; "
             f"NIS in band {m['nis_fraction_in_band']:.3f} (NIS {m['nis_source']})",
             f"  messages           {', '.join(f'{k} {v}' for k, v in m['messages'].items())}"]
    if 'recorder_dropped' in m:
        lines.append(f"  recorder drops     {m['recorder_dropped']}")
    cmp = m.get('vs_replay')
    if cmp:
        lines.append(f"  replay vs live     max |dm| {cmp['max_position_m']:.3g} m, covariance "
                     f"{cmp['max_covariance_rel']:.3g} (relative), {cmp['common']} stamps")
    if 'report' in m:
        lines.append(f"  report             {m['report']} ({len(m['plots'])} plots)")
    return '\n'.join(lines)


def _analyze_cmd(args: argparse.Namespace) -> int:
    from insar_metrology.bag import BagError

    from insar_metrology.offline.dual import DualBagError, analyze_dual, format_dual_analysis, is_dual_bag

    try:
        if args.namespace is None and is_dual_bag(args.bag):      # issue #16: each side and the combiner
            if args.config:
                raise ConfigError('--config: a dual-side bag carries each side\'s scenario; analyse one side '
                                  'with another scenario with --namespace')
            m = analyze_dual(args.bag, args.out)
            print(json.dumps(m, indent=2) if args.json else format_dual_analysis(m))
            return 0
        m = analyze_bag(args.bag, args.out, config=args.config, namespace=args.namespace)
    except (RecordingError, BagError, ConfigError, DualBagError) as err:
        print(f'insar-metrology analyze: error: {err}', file=sys.stderr)
        return 2
    print(json.dumps(m, indent=2) if args.json else format_metrics(m))
    return 0


def add_analysis_commands(subparsers: SubParsers) -> None:
    """Register ``analyze`` and ``replay`` on the top-level parser's ``subparsers``."""
    p = subparsers.add_parser(
        'analyze', help='metrics, plots and an HTML report of a recorded bag',
        description='Align the recorded estimates with the recorded truth by stamp, print the '
                    'metrics of `run`, write the figures and report.html.')
    p.add_argument('bag', metavar='BAG', help='the bag directory (insar-metrology run --bag)')
    p.add_argument('--out', metavar='DIR', help='output directory (default: <BAG>_analysis)')
    p.add_argument('--config', metavar='FILE',
                   help='scenario, only for a bag that does not store its own')
    p.add_argument('--namespace', help="the mast's namespace (default: the only one in the bag; a dual-side "
                                       'bag: each side and the combiner)')
    p.add_argument('--json', action='store_true')
    p.set_defaults(func=_analyze_cmd)
    add_replay_command(subparsers)
