"""
Command-line front end of the paper-B budget: ``insar-metrology budget ...`` and
``insar-metrology bench budget``.  Wire into ``insar_metrology.cli`` with
:func:`add_budget_commands` and :func:`add_bench_budget`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from ..core.configtools import ConfigError
from ..core.frames import ARCSEC

__all__ = ['add_budget_commands', 'add_bench_budget']


def _load_chain(path):
    from .chain import Chain
    from .geometry import DualSideConfig, load_dual_side

    return Chain(load_dual_side(path) if path else DualSideConfig())


def _load_alloc(path):
    from .allocation import load_allocation, paper_b_allocation

    return load_allocation(path) if path else paper_b_allocation()


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument('--config', help='geometry YAML (config/dual_side.yaml); default: the built-in '
                                    'paper-B geometry, identical to that file')


def _err(msg: str) -> int:
    print(f'error: {msg}', file=sys.stderr)
    return 2


# -- sensitivity -----------------------------------------------------------------------------------
def _cmd_sensitivity(args) -> int:
    from .paper import PAPER_SENSITIVITIES
    from .sensitivity import format_tables, rows, to_csv, to_display

    try:
        chain = _load_chain(args.config)
    except ConfigError as e:
        return _err(str(e))
    t0 = time.perf_counter()
    sens = chain.sensitivities()
    t_ms = (time.perf_counter() - t0) * 1e3
    num = chain.exact_sensitivities()
    scale = np.max(np.abs(num), axis=1, keepdims=True)
    rel = float(np.max(np.abs(sens - num) / np.maximum(np.abs(num), 1e-9 * scale)))
    if args.csv is not None:
        text = to_csv(sens)
        if args.csv == '-':
            sys.stdout.write(text)
        else:
            with open(args.csv, 'w', encoding='utf-8') as f:
                f.write(text)
    if args.plot:
        from .plots import plot_sensitivities

        plot_sensitivities(to_display(sens), args.plot)
    if args.json:
        print(json.dumps([r.as_dict() for r in rows(sens)], indent=1))
    elif args.csv != '-':
        print(f'baseline L = {chain.length_m:.4f} m, J = {np.degrees(chain.angle_rad):.4f} deg; '
              f'84 analytic sensitivities in {t_ms:.3f} ms; max relative difference analytic vs '
              f'central differences of the exact chain: {rel:.2e}')
        print('values are signed d(output)/d(parameter); sorted by |value| (the paper prints |value|)\n')
        print(format_tables(sens, PAPER_SENSITIVITIES if args.paper else None))
    return 0


# -- sweep -----------------------------------------------------------------------------------------
def _cmd_sweep(args) -> int:
    from .sweep import sweep_install_angle

    try:
        chain = _load_chain(args.config)
    except ConfigError as e:
        return _err(str(e))
    try:
        res = sweep_install_angle(chain.config, args.axis, args.start, args.stop, args.step, hold=args.hold)
    except ValueError as e:
        return _err(str(e))
    ext = res.extrema()
    plot = args.plot or f'budget_sweep_{args.axis}.png'
    from .plots import plot_sweep

    plot_sweep(res, plot)
    if args.json:
        print(json.dumps(dict(axis=res.axis, hold=res.hold, plot=str(plot), extrema=ext,
                              angles_deg=res.angles_deg.tolist(),
                              curves={k: v.tolist() for k, v in res.curves.items()}), indent=1))
        return 0
    print(f'install-angle sweep about {args.axis} from {args.start} to {args.stop} deg step {args.step} '
          f'(hold={args.hold}); plot: {plot}')
    print(f'  {"curve":<20}{"min |s|":>12}{"at [deg]":>10}{"max |s|":>12}{"at [deg]":>10}')
    for name, e in ext.items():
        print(f'  {name:<20}{e["min"]:>12.5g}{e["min_at_deg"]:>10.2f}{e["max"]:>12.5g}{e["max_at_deg"]:>10.2f}')
    print('  units: length curves um/arcsec, angle curves arcsec/arcsec')
    return 0


# -- montecarlo / covariance -----------------------------------------------------------------------
def _cmd_montecarlo(args) -> int:
    from .allocation import sigma_total
    from .montecarlo import linear_budget, run_montecarlo

    try:
        chain = _load_chain(args.config)
        alloc = _load_alloc(args.allocation)
    except ConfigError as e:
        return _err(str(e))
    if args.samples < 2:
        return _err('--samples must be >= 2')

    step = max(args.samples // 10, 1)

    def progress(done, total):      # a progress line on stderr, about every 10 %
        if not args.json and total >= 5 * args.chunk and (done % step < args.chunk or done == total):
            print(f'\r  {done}/{total} samples', end='', file=sys.stderr, flush=True)

    keep = min(args.samples, 1_000_000) if args.plot else 0
    res = run_montecarlo(chain, sigma_total(alloc), args.samples, confidence=args.confidence, seed=args.seed,
                         chunk=args.chunk, keep=keep, progress=progress)
    if not args.json and args.samples >= 5 * args.chunk:
        print(file=sys.stderr)
    lin = linear_budget(chain, alloc, args.confidence)
    se_l, se_j = res.std_standard_error()
    out = res.summary()
    out.update(linear_length_k_sigma_mm=lin.length_k_sigma_mm, linear_angle_k_sigma_arcsec=lin.angle_k_sigma_arcsec,
               length_k_sigma_se_mm=args.confidence * se_l * 1e3,
               angle_k_sigma_se_arcsec=args.confidence * se_j / ARCSEC,
               allocation=alloc.description)
    if args.plot:
        from .plots import plot_histograms

        plot_histograms(res.kept_length_m, res.kept_angle_rad, res.std_length_m, res.std_angle_rad,
                        args.confidence, args.plot)
        out['plot'] = str(args.plot)
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    k = args.confidence
    print(f'Monte Carlo: {res.samples} samples, seed {res.seed}, {res.wall_s:.3f} s; allocation: {alloc.description}')
    print(f'  baseline length error: {res.length_k_sigma_mm:.4f} mm ({k} sigma) '
          f'+- {out["length_k_sigma_se_mm"]:.4f} (std. error); linear {lin.length_k_sigma_mm:.4f} mm')
    print(f'  baseline angle error : {res.angle_k_sigma_arcsec:.4f} arcsec ({k} sigma) '
          f'+- {out["angle_k_sigma_se_arcsec"]:.4f}; linear {lin.angle_k_sigma_arcsec:.4f} arcsec')
    if args.plot:
        print(f'  histograms: {args.plot}')
    return 0


def _cmd_covariance(args) -> int:
    from .montecarlo import linear_budget

    try:
        chain = _load_chain(args.config)
        alloc = _load_alloc(args.allocation)
    except ConfigError as e:
        return _err(str(e))
    lin = linear_budget(chain, alloc, args.confidence)
    s = lin.summary()
    if args.json:
        print(json.dumps(s, indent=1))
        return 0
    k = args.confidence
    print(f'linear budget J Sigma J^T ({alloc.description})')
    print(f'  baseline length error: {s["length_k_sigma_mm"]:.4f} mm ({k} sigma)')
    print(f'  baseline angle error : {s["angle_k_sigma_arcsec"]:.4f} arcsec ({k} sigma)')
    print(f'  correlation(dL, dJ) = {s["correlation"]:.3f}')
    for title, group in (('source', s['by_source']), ('link', s['by_link'])):
        print(f'  by {title}: {"length [mm]":>14}{"share":>8}{"angle [arcsec]":>16}{"share":>8}')
        for name, c in group.items():
            print(f'    {name:<14}{c["length_k_sigma_mm"]:>12.4f}{c["length_variance_share"]:>8.1%}'
                  f'{c["angle_k_sigma_arcsec"]:>16.4f}{c["angle_variance_share"]:>8.1%}')
    return 0


# -- allocate --------------------------------------------------------------------------------------
def _cmd_allocate(args) -> int:
    from .allocate import InfeasibleError, invert_allocation
    from .allocation import dump_allocation, load_allocation, sigma_total
    from .montecarlo import run_montecarlo

    try:
        chain = _load_chain(args.config)
        base = None if args.base == 'none' else _load_alloc(args.base)
    except ConfigError as e:
        return _err(str(e))
    links = tuple(s.strip() for s in args.links.split(',')) if args.links else None
    try:
        inv = invert_allocation(chain, args.length_req_mm, args.angle_req_arcsec, args.confidence, base=base,
                                links=links, margin=args.margin)
    except (InfeasibleError, ValueError) as e:
        return _err(str(e))
    header = (f'Written by `insar-metrology budget allocate`: {inv.allocation.description}.\n'
              f'Linear prediction: {inv.predicted_k_sigma[0]:.4f} mm, {inv.predicted_k_sigma[1]:.4f} arcsec '
              f'at {args.confidence} sigma. 3-sigma values, units in the key names.')
    dump_allocation(inv.allocation, args.out, header)
    alloc = load_allocation(args.out)       # verify what was written, not what is in memory
    res = run_montecarlo(chain, sigma_total(alloc), args.verify_samples, confidence=args.confidence,
                         seed=args.seed)
    ok = res.length_k_sigma_mm <= args.length_req_mm and res.angle_k_sigma_arcsec <= args.angle_req_arcsec
    out = dict(allocation=str(args.out), predicted_length_k_sigma_mm=inv.predicted_k_sigma[0],
               predicted_angle_k_sigma_arcsec=inv.predicted_k_sigma[1],
               fixed_length_k_sigma_mm=inv.fixed_k_sigma[0], fixed_angle_k_sigma_arcsec=inv.fixed_k_sigma[1],
               mc=res.summary(), meets_requirement=ok)
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        print(f'wrote {args.out}: {inv.allocation.description}')
        print(f'  fixed sources alone : {inv.fixed_k_sigma[0]:.4f} mm, {inv.fixed_k_sigma[1]:.4f} arcsec')
        print(f'  linear prediction   : {inv.predicted_k_sigma[0]:.4f} mm, {inv.predicted_k_sigma[1]:.4f} arcsec')
        print(f'  MC check ({res.samples} samples, seed {res.seed}): {res.length_k_sigma_mm:.4f} mm, '
              f'{res.angle_k_sigma_arcsec:.4f} arcsec at {args.confidence} sigma -> '
              f'{"meets" if ok else "FAILS"} {args.length_req_mm} mm / {args.angle_req_arcsec} arcsec')
    return 0 if ok else 1


# -- bench -----------------------------------------------------------------------------------------
def _cmd_bench(args) -> int:
    from .allocation import sigma_total
    from .bench import bench_budget, format_bench

    try:
        chain = _load_chain(args.config)
        alloc = _load_alloc(args.allocation)
    except ConfigError as e:
        return _err(str(e))
    r = bench_budget(chain, sigma_total(alloc), args.samples, args.loop_samples, args.chunk)
    print(json.dumps(r, indent=1) if args.json else format_bench(r))
    return 0


def add_budget_commands(subparsers) -> None:
    """Register ``budget`` with its sub-commands on an argparse ``subparsers`` object."""
    budget = subparsers.add_parser('budget', help='paper-B error budget (sensitivities, MC, allocation)',
                                   description='Paper-B error budget of the dual-side baseline measurement.')
    sub = budget.add_subparsers(dest='budget_command', required=True)

    p = sub.add_parser('sensitivity', help='the 84 sensitivities (Tables 3-4)')
    _common(p)
    p.add_argument('--json', action='store_true', help='list of {output, link, parameter, value, unit}')
    p.add_argument('--csv', nargs='?', const='-', default=None, metavar='PATH',
                   help='CSV to PATH (or stdout without PATH)')
    p.add_argument('--paper', action='store_true', help="add the paper's |value| column")
    p.add_argument('--plot', metavar='PNG', help='bar chart of the sensitivities')
    p.set_defaults(func=_cmd_sensitivity)

    p = sub.add_parser('sweep', help='install-angle sweep (figures 5-6)')
    _common(p)
    p.add_argument('--axis', choices=('x', 'y', 'z'), required=True)
    p.add_argument('--from', dest='start', type=float, default=-90.0, help='[deg]')
    p.add_argument('--to', dest='stop', type=float, default=90.0, help='[deg]')
    p.add_argument('--step', type=float, default=0.5, help='[deg]')
    p.add_argument('--hold', choices=('chain', 'target'), default='chain',
                   help="chain: T_BT, R_BT fixed in B (the paper's eq. 1); target: antenna fixed in S")
    p.add_argument('--plot', metavar='PNG', help='plot path (default budget_sweep_<axis>.png)')
    p.add_argument('--json', action='store_true')
    p.set_defaults(func=_cmd_sweep)

    for name, func, helptext in (('montecarlo', _cmd_montecarlo, 'Monte Carlo synthesis (Table 5, fig. 7)'),
                                 ('covariance', _cmd_covariance, 'linear J Sigma J^T budget')):
        p = sub.add_parser(name, help=helptext)
        _common(p)
        p.add_argument('--allocation', help='allocation YAML (default: Table 5 on both B-T links, '
                                            '= config/budget_paper_b.yaml)')
        p.add_argument('--confidence', type=float, default=1.6, help='k of the k-sigma results')
        p.add_argument('--json', action='store_true')
        if name == 'montecarlo':
            p.add_argument('--samples', type=int, default=100_000)
            p.add_argument('--seed', type=int, default=0)
            p.add_argument('--chunk', type=int, default=16384, help='samples per chunk (memory bound)')
            p.add_argument('--plot', metavar='PNG', help='histograms with the k-sigma lines')
        p.set_defaults(func=func)

    p = sub.add_parser('allocate', help='invert requirements into an allocation (equal contribution)')
    _common(p)
    p.add_argument('--length-req-mm', type=float, required=True)
    p.add_argument('--angle-req-arcsec', type=float, required=True)
    p.add_argument('--confidence', type=float, default=1.6)
    p.add_argument('--base', default=None,
                   help="allocation whose non-measurement sources are kept fixed (default: Table 5); 'none'")
    p.add_argument('--links', default='B1-T1,B2-T2',
                   help="comma-separated links to allocate (default B1-T1,B2-T2; '' = all 42 DOF)")
    p.add_argument('--margin', type=float, default=0.95, help='fraction of the requirement targeted')
    p.add_argument('--out', default='budget_allocated.yaml', help='allocation YAML to write')
    p.add_argument('--verify-samples', type=int, default=200_000)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--json', action='store_true')
    p.set_defaults(func=_cmd_allocate)


def add_bench_budget(subparsers) -> None:
    """
    Register ``budget`` on a ``bench`` parser: ``insar-metrology bench budget``.  ``subparsers`` is
    the top-level subparsers object; a ``bench`` parser is created unless one exists.
    """
    bench = subparsers.choices.get('bench') if hasattr(subparsers, 'choices') else None
    if bench is None:
        bench = subparsers.add_parser('bench', help='benchmarks (figures measured in one run)')
    bsub = None
    for action in bench._actions:                      # reuse bench's subparsers if already there
        if isinstance(action, argparse._SubParsersAction):
            bsub = action
    if bsub is None:
        bsub = bench.add_subparsers(dest='bench_command', required=True)
    p = bsub.add_parser('budget', help='Monte Carlo throughput: vectorised vs loop vs drawing alone')
    _common(p)
    p.add_argument('--allocation')
    p.add_argument('--samples', type=int, default=1_000_000)
    p.add_argument('--loop-samples', type=int, default=2000)
    p.add_argument('--chunk', type=int, default=16384)
    p.add_argument('--json', action='store_true')
    p.set_defaults(func=_cmd_bench)
