"""
The ``campaign`` commands (``run``, ``rerun``, ``report``).  Dask and pyarrow are imported only inside the
handlers, so the command line (and the core) work without the ``campaign`` extra installed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Callable

from insar_metrology.core.configtools import ConfigError, SubParsers


def add_bench_campaign(bench_subparsers: SubParsers) -> None:
    """Register ``bench campaign`` (:mod:`insar_metrology.campaign.bench`)."""
    from insar_metrology.campaign.bench import add_bench_campaign as add

    add(bench_subparsers)

__all__ = ['add_campaign_commands', 'add_bench_campaign']

_MISSING = ("the campaign commands need the 'campaign' extra (dask[distributed], pyarrow): "
            "pip install 'insar_metrology[campaign]'")


def _need_extra() -> None:
    try:
        import dask.distributed  # noqa: F401
        import pyarrow  # noqa: F401
    except ImportError as err:
        raise ConfigError(f'{_MISSING} ({err})') from None


def _run(args: argparse.Namespace) -> int:
    _need_extra()
    from insar_metrology.campaign.run import Progress, run_campaign
    from insar_metrology.campaign.spec import load_campaign

    if args.workers is not None and args.workers < 1:
        raise ConfigError(f'--workers: must be >= 1, got {args.workers}')
    if args.chunk_size is not None and args.chunk_size < 1:
        raise ConfigError(f'--chunk-size: must be >= 1, got {args.chunk_size}')
    out = Path(args.out)
    if os.path.lexists(out) and not out.is_dir():
        raise ConfigError(f'--out {args.out}: not a directory (an archive is a directory); nothing was changed')
    cs = load_campaign(args.spec)
    workers = args.workers or 2
    progress = Progress(cs.config.name, cs.config.cases, 0, as_json=args.json)
    from insar_metrology.campaign.archive import open_archive
    progress.already = len(open_archive(args.out, cs))       # refuses a foreign archive before a cluster starts
    res = run_campaign(cs, args.out, workers=workers, scheduler=args.scheduler,
                       chunk_size=args.chunk_size, progress=progress)
    if args.json:
        print(json.dumps(res.as_dict(), indent=2))
    else:
        state = 'interrupted (run the same command to resume)' if res.interrupted else 'complete'
        print(f'[campaign] {cs.config.name}: {state}: {res.ok} ok, {res.failed} failed, {res.lost} lost, '
              f'{res.resumed} resumed, of {res.total}; retained {len(res.retained)} time series; '
              f'{res.wall_s:.1f} s -> {res.out}')
    if res.interrupted:
        return 130
    return 1 if res.lost else 0


def _inside(path: Path, directory: Path) -> bool:
    """True when ``path`` (resolved, symlinks followed) is ``directory`` or under it."""
    p, d = path.resolve(), directory.resolve()
    return p == d or d in p.parents


def _check_output(option: str, value: str, archive: Path, what: str) -> Path:
    """
    A new output path of ``campaign rerun`` (``--trace``, ``--plots``, ``--bag``): not existing,
    not inside the archive, its parent an existing directory.  :raises ConfigError: naming ``option``.
    """
    path = Path(value)
    where = f'campaign rerun: {option} {value}'
    if os.path.lexists(path):
        raise ConfigError(f'{where}: exists ({what} is never overwritten)')
    if _inside(path, archive):
        raise ConfigError(f'{where}: inside the archive {archive} (nothing is written into an archive)')
    parent = path.parent
    if not parent.is_dir():
        raise ConfigError(f'{where}: {parent} is not an existing directory')
    return path


def _write_output(option: str, value: str, write, directory: bool) -> None:
    """``write(tmp)`` into the new ``value`` (whole or nothing); an OSError is an error naming ``option``."""
    from insar_metrology.campaign.archive import write_new

    try:
        write_new(Path(value), write, directory=directory)
    except OSError as err:
        raise ConfigError(f'campaign rerun: {option} {value}: cannot write ({err.strerror or err}); '
                          'nothing was written') from None


def _rerun(args: argparse.Namespace) -> int:
    _need_extra()
    from insar_metrology.campaign.archive import load_archive_spec
    from insar_metrology.campaign.rerun import archived_row, rerun_case

    if args.bag and not args.graph:
        raise ConfigError('campaign rerun: --bag needs --graph (a bag records the graph\'s topics; '
                          'the core re-run has none)')
    if args.graph and args.through_graph is None:
        raise ConfigError('campaign rerun: --graph: no graph runner was registered with this command line')
    archive = Path(args.dir)
    for option, value, what in (('--bag', args.bag, 'a recording'), ('--trace', args.trace, 'a file'),
                                ('--plots', args.plots, 'a directory')):
        if value is not None:
            _check_output(option, value, archive, what)
    outputs = [o for o, v in (('--trace', args.trace), ('--plots', args.plots), ('--graph', args.graph),
                              ('--bag', args.bag)) if v]
    if outputs:
        load_archive_spec(archive)                  # (an archive at all, before its rows)
        ref = archived_row(archive, args.case)
    if outputs and ref['status'] != 'ok':
        raise ConfigError(f"campaign rerun: case {args.case} failed in the archive ({ref['reason']}): "
                          f"{', '.join(outputs)} not written (only an ok case has them; re-run it without "
                          'them to check it bit for bit)')
    r = rerun_case(archive, args.case)
    rec = {'case': args.case, 'seed': r.row['seed'], 'status': r.row['status'], 'reason': r.row['reason'],
           'identical': r.identical, 'differences': r.differences, 'params': r.row['params'],
           'metrics': r.row['metrics'], 'schema_changes': r.schema_changes}
    usable = r.row['status'] == 'ok' and r.result is not None
    if outputs and not usable:          # archived ok, failed here: it differs (exit 1); say what is missing
        rec['not_written'] = outputs
    if args.plots and usable:
        from insar_metrology.plots.simulation import plot_simulation
        written: list = []
        _write_output('--plots', args.plots,
                      lambda tmp: written.extend(p.name for p in plot_simulation(r.result, tmp)), directory=True)
        rec['plots'] = [str(Path(args.plots) / name) for name in written]
    if args.trace and usable:
        from insar_metrology.campaign.case import case_series

        import pyarrow as pa
        import pyarrow.parquet as pq
        table = pa.table({k: pa.array(v) for k, v in case_series(r.result).items()})
        _write_output('--trace', args.trace, lambda tmp: pq.write_table(table, tmp), directory=False)
        rec['trace'] = args.trace
    if args.graph and usable:
        from insar_metrology.campaign.spec import case_scenario
        cfg = case_scenario(r.spec, args.case, r.row['seed'], r.row['params'])
        rec['graph'] = args.through_graph(cfg, args.bag)
    if args.json:
        print(json.dumps(rec, indent=2))
    else:
        if 'graph' in rec:
            g = rec['graph']
            print(f"[campaign] case {args.case} through the graph: length RMSE {g['length_rmse_mm']:.4g} mm "
                  f"(core: {r.row['metrics']['length_rmse_mm']:.4g} mm), final state {g['final_state']}"
                  + (f", recorded to {g['bag']}" if g['bag'] else ''))
        verdict = 'bit-identical to the archive' if r.identical else 'DIFFERS from the archive'
        print(f"[campaign] case {args.case} (seed {rec['seed']}, {rec['status']}): {verdict}")
        for line in r.differences:
            print(f'  {line}', file=sys.stderr)
        if 'not_written' in rec:
            print(f"  {', '.join(rec['not_written'])} not written: the case failed in this re-run "
                  f"({r.row['reason']})", file=sys.stderr)
        if r.schema_changes:
            print(f"  the scenario schema changed since the archive: {', '.join(r.schema_changes)}", file=sys.stderr)
    return 0 if r.identical else 1


def _report(args: argparse.Namespace) -> int:
    _need_extra()
    from insar_metrology.campaign.report import campaign_report

    req = {}
    for item in args.require or ():
        key, sep, value = item.partition('=')
        try:
            req[key.strip()] = float(value)
        except ValueError:
            sep = ''
        if not sep:
            raise ConfigError(f'--require {item!r}: expected METRIC=VALUE (a number)')
        if not math.isfinite(req[key.strip()]):
            raise ConfigError(f'--require {item!r}: VALUE must be a finite number')
    rep = campaign_report(args.dir, req)
    if args.json:
        print(json.dumps(rep, indent=2))
        return 0
    print(f"[campaign] {rep['name']}: {rep['ok']} ok, {len(rep['failures'])} failed of {rep['cases']}")
    for m, st in rep['stats'].items():
        meet = f", {100 * st['fraction_meeting']:.1f} % <= {st['requirement']:g}" if 'requirement' in st else ''
        top = rep['sensitivities'][m][:1]
        drv = f"; driven most by {top[0]['param']} (rho {top[0]['spearman_rho']:+.2f})" if top else ''
        print(f"  {m}: mean {st['mean']:.4g}, sigma {st['sigma']:.3g}, p95 {st['p95']:.4g}, "
              f"mean+1.6sigma {st['mean_plus_1p6sigma']:.4g}{meet}{drv}")
    print(f"  -> {args.dir}/report/index.html")
    return 0


def add_campaign_commands(subparsers: SubParsers, through_graph: Callable[..., dict] | None = None) -> None:
    """
    Register ``campaign run``, ``rerun`` and ``report`` on the top-level parser's ``subparsers``.

    :param through_graph: ``rerun --graph``: runs a case scenario through the ROS 2 graph,
        ``(cfg, bag) -> run summary`` (:func:`insar_metrology.cli.campaign_graph.case_through_graph`;
        given by the command line, since the campaign engine does not import the graph).
    """
    top = subparsers.add_parser('campaign', help='Monte Carlo campaigns with dispersions, on Dask',
                                description='Indexed dispersed cases of a scenario on dask.distributed, '
                                            'archived in Parquet (docs/campaign.md).')
    sub = top.add_subparsers(dest='campaign_command', required=True)
    p = sub.add_parser('run', help='run or resume a campaign')
    p.add_argument('spec', metavar='SPEC', help='campaign spec YAML (config/campaign_*.yaml)')
    p.add_argument('--out', required=True, metavar='DIR', help='archive directory (resumed if it exists)')
    p.add_argument('--workers', type=int, help='local worker processes (default 2; without --scheduler)')
    p.add_argument('--scheduler', metavar='ADDRESS', help='an existing Dask scheduler, tcp://host:8786')
    p.add_argument('--chunk-size', type=int, help="cases per task (default: the spec's chunk_size)")
    p.add_argument('--json', action='store_true', help='JSON progress lines on stderr, the outcome on stdout')
    p.set_defaults(func=_run)
    r = sub.add_parser('rerun', help='re-run one archived case here, bit for bit',
                       description="Re-run one archived case in this process and compare it bit for bit with "
                                   "its archived row.  --trace, --plots and --bag are new paths outside the "
                                   "archive (an existing path is never overwritten).",
                       epilog='exit status: 0 bit-identical to the archive; 1 it differs (and, if the case '
                              'failed in this re-run, the requested outputs were not written); 2 refused, '
                              'nothing written: bad input, a case not archived, an output path that '
                              'exists, is inside the archive or cannot be written, or --trace/--plots/'
                              '--graph/--bag of a case that failed in the archive (its reason is printed)')
    r.add_argument('dir', metavar='DIR', help='the archive directory')
    r.add_argument('case', metavar='CASE', type=int, help='case index')
    r.add_argument('--trace', metavar='PATH.parquet', help="write the case's full time series (a new file)")
    r.add_argument('--plots', metavar='DIR',
                   help="write the case's figures (paper A's 3-6, NEES/NIS) into a new directory")
    r.add_argument('--graph', action='store_true',
                   help='also run the case through the ROS 2 graph (its own noise draws; metrics beside)')
    r.add_argument('--bag', metavar='BAG', help='with --graph: record the graph run to this rosbag2 directory')
    r.add_argument('--json', action='store_true', help='print one JSON object')
    r.set_defaults(func=_rerun, through_graph=through_graph)
    q = sub.add_parser('report', help='statistics, histograms, sensitivities, failures: DIR/report/')
    q.add_argument('dir', metavar='DIR', help='the archive directory')
    q.add_argument('--require', action='append', metavar='METRIC=VALUE',
                   help='a requirement: the fraction of cases with METRIC <= VALUE (repeatable)')
    q.add_argument('--json', action='store_true', help='print the report as JSON')
    q.set_defaults(func=_report)
