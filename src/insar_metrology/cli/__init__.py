"""
The ``insar-metrology`` command.

Sub-commands::

    simulate   closed-loop Monte Carlo of the metrology system and the estimator (core, no ROS)
    bench      benchmarks (filter, graph, budget)
    budget     paper B error budget (sensitivity, fit, sweep, montecarlo, covariance, allocate)
    study      model studies (mismatch, nonlinear) and paper A's unit reading (reading)
    run        the whole ROS 2 graph in one process
    bag        rosbag2 helpers (salvage)
    analyze    metrics and plots of a recorded bag
    replay     re-run the estimator on a recorded bag
    campaign   Monte Carlo campaigns with dispersions on Dask (run, rerun, report)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from insar_metrology.core.configtools import ConfigError


def _fmt_table(rows: list[tuple[str, str]]) -> str:
    width = max(len(k) for k, _ in rows)
    return '\n'.join(f'  {k:<{width}}  {v}' for k, v in rows)


def _load_with_overrides(args: argparse.Namespace):
    from insar_metrology.core.config import load_scenario
    from insar_metrology.core.configtools import apply_overrides, replace_path

    cfg = load_scenario(args.config)
    if getattr(args, 'seed', None) is not None:
        cfg = replace_path(cfg, 'simulation.seed', args.seed, source='--seed')
    if getattr(args, 'duration', None) is not None:
        cfg = replace_path(cfg, 'simulation.duration_s', args.duration, source='--duration')
    return apply_overrides(cfg, getattr(args, 'set', None))


def _simulate(args: argparse.Namespace) -> int:
    from insar_metrology.core.simulation import simulate

    cfg = _load_with_overrides(args)
    if args.runs < 1:
        raise ConfigError(f'--runs: must be >= 1, got {args.runs}')

    def progress(k: int, K: int) -> None:
        if not args.json and sys.stderr.isatty() or (not args.json and k == K):
            print(f'\r[simulate] {cfg.name}: step {k}/{K} ({100 * k / K:5.1f} %), {args.runs} runs',
                  end='' if k < K else '\n', file=sys.stderr, flush=True)

    result = simulate(cfg, runs=args.runs, progress=progress)
    m = dict(result.metrics)
    if args.smooth or args.plots:
        from insar_metrology.core.simulation import smooth_kept_runs, smoother_metrics
        m.update(smoother_metrics(result, smooth_kept_runs(result)))
    if args.dump:
        from insar_metrology.core.simulation import dump_run0
        dump_run0(result, args.dump)
    if args.plots:
        from insar_metrology.plots.simulation import plot_simulation
        m['plots'] = [str(p) for p in plot_simulation(result, Path(args.plots))]
    if args.json:
        print(json.dumps(m, indent=2))
        return 0
    rows = [
        ('scenario', f"{m['scenario']} ({m['measurement_model']} model, {m['filter']})"),
        ('runs x steps', f"{m['runs']} x {m['steps']}  (settled from t = {m['settled_from_s']} s)"),
        ('length RMSE', f"{m['length_rmse_mm']:.4f} mm   (1.6 sigma {m['length_1p6sigma_mm']:.4f} mm)"),
        ('baseline angle RMSE', f"{m['baseline_angle_rmse_arcsec']:.4f} arcsec   (1.6 sigma "
                                f"{m['baseline_angle_1p6sigma_arcsec']:.4f} arcsec; paper B's J)"),
        ('position RMSE x y z', '  '.join(f'{v:.4f}' for v in m['position_rmse_mm_xyz'])
         + ' mm   (dm, ICS; paper A figs 4-5)'),
        ('pointing RMSE x y z', '  '.join(f'{v:.3f}' for v in m['pointing_rmse_arcsec_xyz'])
         + f" arcsec   (mu, OCS; per axis pooled {m['pointing_rmse_arcsec']:.3f}; paper A fig 6)"),
        ('NEES in 95 % band', f"{m['nees_fraction_in_band']:.3f} of steps (mean {m['nees_mean']:.2f}, 16 dof)"),
        ('NIS in 95 % band', f"{m['nis_fraction_in_band']:.3f} of steps (mean/dof {m['nis_mean_per_dof']:.3f})"),
        ('CRLB ratio', f"length {m['crlb_ratio_length']:.3f}, baseline angle {m['crlb_ratio_baseline_angle']:.3f}, "
                       f"pointing {m['crlb_ratio_pointing']:.3f}"),
        ('gate rejections', ', '.join(f'{k} {v}' for k, v in m['rejected'].items())),
    ]
    if 'smoother_length_rmse_mm' in m:
        rows.append(('RTS smoother', f"length {m['smoother_length_rmse_mm']:.4f} mm, baseline angle "
                                     f"{m['smoother_baseline_angle_rmse_arcsec']:.4f} arcsec "
                                     f"(filter on the same runs: {m['filter_length_rmse_mm_kept']:.4f} mm, "
                                     f"{m['filter_baseline_angle_rmse_arcsec_kept']:.4f} arcsec)"))
    rows.append(('wall time', f"{m['wall_s']:.2f} s, seed {m['seed']}"))
    print(_fmt_table(rows))
    return 0


def _bench_filter(args: argparse.Namespace) -> int:
    from insar_metrology.bench.filter import bench_filter

    return bench_filter(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='insar-metrology',
                                     description='Baseline metrology simulation and estimator for '
                                                 'dual-antenna InSAR.')
    sub = parser.add_subparsers(dest='command', required=True)

    p = sub.add_parser('simulate', help='closed-loop Monte Carlo (batched over runs)')
    p.add_argument('--config', required=True, help='scenario YAML (config/*.yaml)')
    p.add_argument('--runs', type=int, default=100, help='Monte Carlo runs (default 100)')
    p.add_argument('--duration', type=float, help='simulated time [s] (default: config)')
    p.add_argument('--seed', type=int, help='seed (default: config simulation.seed)')
    p.add_argument('--set', action='append', metavar='KEY=VALUE',
                   help='override a config value, e.g. --set filter.kind=ekf (repeatable)')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.add_argument('--plots', metavar='DIR', help="write paper A's figures 3-6 and NEES/NIS as PNGs")
    p.add_argument('--dump', metavar='PATH.npz', help='write run 0 (linear model) as npz')
    p.add_argument('--smooth', action='store_true', help='also run the RTS smoother (kept runs)')
    p.set_defaults(func=_simulate)

    bench = sub.add_parser('bench', help='benchmarks that print figures')
    bsub = bench.add_subparsers(dest='bench', required=True)
    b = bsub.add_parser('filter', help='filter and batched-simulation throughput')
    b.add_argument('--runs', type=int, default=1000)
    b.add_argument('--steps', type=int, default=200)
    b.add_argument('--loop-runs', type=int, default=20, help='runs of the per-run loop baseline')
    b.add_argument('--json', action='store_true')
    b.set_defaults(func=_bench_filter)

    # every sub-command of the tool, registered explicitly (a module that fails to import fails here)
    from insar_metrology.offline.analysis import add_analysis_commands
    from insar_metrology.cli.bag import add_bag_commands
    from insar_metrology.bench.graph import add_bench_graph
    from insar_metrology.cli.budget import add_bench_budget, add_budget_commands
    from insar_metrology.graph.cli import add_graph_commands
    from insar_metrology.offline.studies import add_study_commands
    from insar_metrology.campaign.cli import add_bench_campaign, add_campaign_commands

    add_bench_graph(bsub)
    add_bench_budget(bsub)
    add_bench_campaign(bsub)
    add_budget_commands(sub)
    add_bag_commands(sub)
    add_graph_commands(sub)
    add_study_commands(sub)
    add_analysis_commands(sub)
    from insar_metrology.cli.campaign_graph import case_through_graph

    add_campaign_commands(sub, through_graph=case_through_graph)
    return parser


#: exit code of a command that refuses to start ROS 2 nodes unsecured (as every node's own: nodes.common.run_node)
EXIT_SECURITY = 3


def _security_error() -> tuple[type[BaseException], ...]:
    """
    The ``except`` clause of :func:`main` for ``nodes.common.SecurityError`` (``run``, ``bench graph``,
    ``campaign rerun --graph`` with ``ROS_SECURITY_ENABLE=true``), without importing rclpy here: only
    the nodes' module raises it, so while it is not imported nothing can (the empty tuple matches no
    exception).
    """
    common = sys.modules.get('insar_metrology.nodes.common')
    return (common.SecurityError,) if common is not None else ()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as err:
        print(f'insar-metrology: error: {err}', file=sys.stderr)
        return 2
    except _security_error() as err:          # (evaluated only when an exception gets here)
        print(f'insar-metrology: error: {err}', file=sys.stderr)
        return EXIT_SECURITY
    except KeyboardInterrupt:
        print('insar-metrology: interrupted', file=sys.stderr)
        return 130


if __name__ == '__main__':
    sys.exit(main())
