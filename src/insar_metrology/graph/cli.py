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

import numpy as np

from insar_metrology.graph.launch import run_graph
from insar_metrology.metrics import graph_metrics


def _run(args: argparse.Namespace) -> int:
    stop = threading.Event()

    def on_signal(signum, frame):  # noqa: ARG001
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    tty = sys.stderr.isatty()

    def progress(k, K, wall):
        if args.json and not tty:
            return
        sim = k * run_dt
        rtf = sim / wall if wall > 0 else 0.0
        print(f'\r[run] step {k}/{K}  sim {sim:7.2f} s  wall {wall:6.2f} s  x{rtf:7.1f}', end='',
              file=sys.stderr, flush=True)

    from insar_metrology.core.config import load_scenario
    run_dt = load_scenario(args.config).simulation.dt_s
    try:
        run = run_graph(args.config, seed=args.seed, duration=args.duration, realtime=args.realtime,
                        bag=args.bag, progress=progress, stop=stop, executor_kind=args.executor)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    print('', file=sys.stderr)
    m = graph_metrics(run)
    m.update({'messages': run.counts, 'drops': run.drops, 'wall_s': run.wall_s, 'sim_s': run.sim_s,
              'real_time_factor': run.sim_s / run.wall_s if run.wall_s > 0 else 0.0,
              'interrupted': run.interrupted, 'clock': 'realtime' if args.realtime else 'accelerated',
              'final_state': run.diagnostics.get('state')})
    if run.latencies_ns:
        lat = np.array(run.latencies_ns) * 1e-6
        m['latency_ms_p50'] = float(np.percentile(lat, 50))
        m['latency_ms_p99'] = float(np.percentile(lat, 99))
    if run.bag:
        m['bag'] = run.bag
    if args.json:
        print(json.dumps(m, indent=2))
        return 0
    print(f"run {m['scenario']} ({m['measurement_model']} model, {m['filter']}), seed {m['seed']}, "
          f"{m['clock']} clock{' (interrupted)' if run.interrupted else ''}")
    if 'error' in m:
        print(f"  {m['error']}")
    else:
        print(f"  length RMSE        {m['length_rmse_mm']:.4f} mm")
        print(f"  baseline angle RMSE {m['baseline_angle_rmse_arcsec']:.4f} arcsec (paper B's J)")
        print(f"  pointing RMSE      {m['pointing_rmse_arcsec']:.4f} arcsec per axis (paper A's mu; x y z "
              f"{' '.join(f'{v:.3f}' for v in m['pointing_rmse_arcsec_xyz'])})")
        print(f"  NEES (6 dof) in band {m['nees_fraction_in_band']:.3f} of {m['steps']} estimates; "
              f"NIS in band {m['nis_fraction_in_band']:.3f}")
    print(f"  messages           {', '.join(f'{k} {v}' for k, v in run.counts.items())}")
    print(f"  drops              {', '.join(f'{k} {v}' for k, v in run.drops.items())}")
    print(f"  wall {run.wall_s:.2f} s for {run.sim_s:.2f} s simulated: real-time factor "
          f"{m['real_time_factor']:.1f}")
    if 'latency_ms_p50' in m:
        print(f"  latency stamp -> estimate: p50 {m['latency_ms_p50']:.3f} ms, p99 {m['latency_ms_p99']:.3f} ms")
    return 0


def add_graph_commands(subparsers) -> None:
    p = subparsers.add_parser('run', help='the whole ROS 2 graph in one process')
    p.add_argument('--config', required=True, help='scenario / parameters file (config/*.yaml)')
    p.add_argument('--duration', type=float, help='simulated time [s]')
    p.add_argument('--realtime', action='store_true', help='wall-clock timers instead of sim time')
    p.add_argument('--bag', metavar='DIR', help='record the contract topics to this rosbag2 directory')
    p.add_argument('--seed', type=int)
    p.add_argument('--json', action='store_true')
    p.add_argument('--executor', choices=('events', 'single'), default=None,
                   help="rclpy executor: 'events' (EventsExecutor; the default when accelerated) or "
                        "'single' (SingleThreadedExecutor; the default with --realtime, see "
                        "graph.launch.default_executor)")
    p.set_defaults(func=_run)
