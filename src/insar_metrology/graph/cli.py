"""
``insar-metrology run``: the command around :func:`~insar_metrology.graph.launch.run_graph`
(signals, progress, the printed summary).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from insar_metrology.bag.errors import BagError
from insar_metrology.core.configtools import SubParsers
from insar_metrology.graph.dual import dual_metrics
from insar_metrology.graph.launch import DualRun, run_graph
from insar_metrology.metrics import GraphRun, graph_metrics, latency_metrics
from insar_metrology.view.config import add_view_arguments, view_config

#: exit code of ``run`` when the graph was not alone on its topics (graph integrity, core.integrity)
EXIT_INTEGRITY = 4


def _run(args: argparse.Namespace) -> int:
    stop = threading.Event()

    def on_signal(signum, frame):  # noqa: ARG001
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    tty = sys.stderr.isatty()

    def progress(k: int, K: int, sim: float, wall: float) -> None:
        if args.json and not tty:
            return
        rtf = sim / wall if wall > 0 else 0.0
        print(f'\r[run] step {k}/{K}  sim {sim:7.2f} s  wall {wall:6.2f} s  x{rtf:7.1f}', end='',
              file=sys.stderr, flush=True)

    try:
        run = run_graph(args.config, seed=args.seed, duration=args.duration, realtime=args.realtime,
                        bag=args.bag, progress=progress, stop=stop, executor_kind=args.executor,
                        view=view_config(args))
    except BagError as err:              # (the recorder's output refused before the run: nothing written)
        print(f'insar-metrology run: error: --bag: {err}', file=sys.stderr)
        return 2
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    print('', file=sys.stderr)
    if isinstance(run, DualRun) and len(run.sides) != 2:
        print(f'insar-metrology run: note: {len(run.sides)} side(s), so no baseline_combiner (it combines '
              'exactly two sides): no dual-side baseline', file=sys.stderr)
    m = summary(run)
    if args.json:
        print(json.dumps(m, indent=2))
    else:
        print('\n'.join(summary_lines(m)))
    if m['integrity']:
        print(f'run: error: graph integrity: {len(m["integrity"])} finding(s) (another graph or publisher '
              'on this ROS_DOMAIN_ID?); see "integrity" above', file=sys.stderr)
        return EXIT_INTEGRITY
    return 0


def summary(run: GraphRun | DualRun) -> dict:
    """
    The ``run`` summary: :func:`graph_metrics`, the messages, drops, times and latencies; a
    dual-side run (:class:`DualRun`): that per side (``sides``), the star sensor's and sim_clock's
    counters and every integrity finding.
    """
    if isinstance(run, DualRun):
        return dual_summary(run)
    m = graph_metrics(run)
    m.update({'messages': run.counts, 'drops': run.drops, 'wall_s': run.wall_s, 'sim_s': run.sim_s,
              'real_time_factor': run.sim_s / run.wall_s if run.wall_s > 0 else 0.0,
              'interrupted': run.interrupted, 'clock': run.cfg.graph.clock,
              'final_state': run.diagnostics.get('state'), 'integrity': list(run.integrity)})
    m.update(latency_metrics(run))
    if run.bag:
        m['bag'] = run.bag
    return m


def dual_summary(run: DualRun) -> dict:
    """The summary of a multi-side run: one :func:`summary` per side, and the graph's own figures."""
    live = run.live
    first = live.sides[0][1]
    return {'scenario': live.config.name, 'seed': live.config.seed, 'clock': first.graph.clock,
            'sides': {name: summary(side) for name, side in run.sides.items()},
            'star_sensor': dict(run.star_sensor), 'sim_clock': dict(run.sim_clock),
            'wall_s': run.wall_s, 'sim_s': run.sim_s,
            'real_time_factor': run.sim_s / run.wall_s if run.wall_s > 0 else 0.0,
            'interrupted': run.interrupted, 'integrity': list(run.integrity),
            **({'dual': dual_metrics(run), 'combiner_drops': run.combiner['drops']} if run.combiner else {}),
            **({'bag': run.bag, 'drops': dict(run.drops)} if run.bag else {})}


def summary_lines(m: dict) -> list[str]:
    """The printed lines of a :func:`summary` (a dual-side one: each side's, indented)."""
    if 'sides' in m:
        out = [f"run {m['scenario']}: {len(m['sides'])} sides, seed {m['seed']}, {m['clock']} clock"
               f"{' (interrupted)' if m['interrupted'] else ''}"]
        for name, side in m['sides'].items():
            out += [f'  [{name}] {line.strip()}' for line in summary_lines(side)
                    if not line.strip().startswith(('integrity', 'wall'))]
        star = m['star_sensor']
        out.append(f"  star sensor        {star['published']} attitudes at {star['rate_hz']} Hz")
        out += dual_lines(m.get('dual'))
        if m['sim_clock']:
            out.append(f"  sim_clock          {m['sim_clock']['clocks_published']} clock messages, forwarded "
                       + ', '.join(f'{k} {v}' for k, v in m['sim_clock']['forwarded'].items()))
        out.append(f"  wall {m['wall_s']:.2f} s for {m['sim_s']:.2f} s simulated: real-time factor "
                   f"{m['real_time_factor']:.1f}")
        if m.get('bag'):
            out.append(f"  bag                {m['bag']} (recorder drops {m['drops'].get('recorder', 0)})")
        out += [f"  integrity          {r}" for r in m['integrity']]
        return out
    out = [f"run {m['scenario']} ({m['measurement_model']} model, {m['filter']}), seed {m['seed']}, "
           f"{m['clock']} clock{' (interrupted)' if m['interrupted'] else ''}"]
    if 'error' in m:
        out.append(f"  {m['error']}")
    else:
        out += [f"  length RMSE        {m['length_rmse_mm']:.4f} mm",
                f"  baseline angle RMSE {m['baseline_angle_rmse_arcsec']:.4f} arcsec (paper B's J)",
                f"  pointing RMSE      {m['pointing_rmse_arcsec']:.4f} arcsec per axis (paper A's mu; x y z "
                f"{' '.join(f'{v:.3f}' for v in m['pointing_rmse_arcsec_xyz'])})",
                f"  NEES (6 dof) in band {m['nees_fraction_in_band']:.3f} of {m['steps']} estimates; "
                f"NIS in band {m['nis_fraction_in_band']:.3f}"]
    out += [f"  messages           {', '.join(f'{k} {v}' for k, v in m['messages'].items())}",
            f"  drops              {', '.join(f'{k} {v}' for k, v in m['drops'].items())}",
            f"  wall {m['wall_s']:.2f} s for {m['sim_s']:.2f} s simulated: real-time factor "
            f"{m['real_time_factor']:.1f}"]
    out += [f"  integrity          {r}" for r in m.get('integrity', ())]
    for key, what in (('latency_ms', 'latency stamp -> estimate published'),
                      ('receipt_latency_ms', 'latency stamp -> estimate received by the monitor'),
                      ('processing_ms', "the estimator's own share (last part taken -> published)")):
        if f'{key}_p50' in m:
            out.append(f"  {what}: p50 {m[f'{key}_p50']:.3f} ms, p99 {m[f'{key}_p99']:.3f} ms")
    return out


def dual_lines(d: dict | None) -> list[str]:
    """The printed lines of the dual-side figures (:func:`~insar_metrology.graph.dual.dual_metrics`,
    their definitions: :func:`insar_metrology.metrics.dual_figures`)."""
    if not d:
        return []
    head = (f"  [dual] combiner   {d['published']} baselines published, final state {d['final_state']}"
            f"{' (' + d['final_reason'] + ')' if d['final_reason'] else ''}; rejected inputs {d['rejected']}")
    if 'error' in d:
        return [head, f"  [dual] {d['error']}"]
    k = d['k_sigma']
    return [head,
            f"  [dual] length RMSE {d['length_rmse_mm']:.4f} mm; {k:g} sigma {d['length_k_sigma_mm']:.4f} mm "
            f"(RMS published sigma), {d['length_k_sigma_empirical_mm']:.4f} mm ({k:g} x RMSE); requirement "
            f"{d['requirement_length_mm']:g} mm: margin {d['margin_length_mm']:+.4f} mm",
            f"  [dual] angle J RMSE {d['angle_rmse_arcsec']:.4f} arcsec; {k:g} sigma {d['angle_k_sigma_arcsec']:.4f} "
            f"arcsec (RMS published sigma), {d['angle_k_sigma_empirical_arcsec']:.4f} arcsec ({k:g} x RMSE); "
            f"requirement {d['requirement_angle_arcsec']:g} arcsec: margin {d['margin_angle_arcsec']:+.4f} arcsec",
            f"  [dual] NEES (3 dof) in band {d['nees_fraction_in_band']:.3f} of {d['settled_steps']} (mean "
            f"{d['nees_mean']:.2f}); inside 3 sigma: L {d['inside_3sigma_fraction_length']:.3f}, "
            f"J {d['inside_3sigma_fraction_angle']:.3f}; requirement {'holds' if d['requirement_holds'] else 'not met'}"]


def add_graph_commands(subparsers: SubParsers) -> None:
    p = subparsers.add_parser('run', help='the whole ROS 2 graph in one process')
    p.add_argument('--config', required=True, help='scenario / parameters file (config/*.yaml)')
    p.add_argument('--duration', type=float, help='simulated time [s]')
    p.add_argument('--realtime', action='store_true', help='wall-clock timers instead of sim time')
    p.add_argument('--bag', metavar='DIR', help='record the contract topics to this rosbag2 directory')
    p.add_argument('--seed', type=int)
    p.add_argument('--json', action='store_true')
    p.add_argument('--executor', choices=('events', 'single'), default=None,
                   help="rclpy executor: 'events' (EventsExecutor) or "
                        "'single' (SingleThreadedExecutor); default: events, see "
                        "graph.launch.default_executor")
    add_view_arguments(p)
    p.set_defaults(func=_run)
