"""
Command-line front end of the paper-B budget: ``insar-metrology budget ...`` and
``insar-metrology bench budget``.  Wire into ``insar_metrology.cli`` with
:func:`add_budget_commands` and :func:`add_bench_budget`.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import sys
import time
from typing import Any, Callable, Mapping

import numpy as np

from insar_metrology.core.configtools import ConfigError, SubParsers
from insar_metrology.core.frames import ARCSEC

__all__ = ['add_budget_commands', 'add_bench_budget']


def _load_chain(path):
    from insar_metrology.budget.chain import Chain
    from insar_metrology.budget.geometry import DualSideConfig, load_dual_side

    return Chain(load_dual_side(path) if path else DualSideConfig())


def _load_alloc(path):
    from insar_metrology.budget.allocation import load_allocation, paper_b_allocation

    return load_allocation(path) if path else paper_b_allocation()


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument('--config', help='geometry YAML (config/dual_side.yaml); default: the built-in '
                                    'paper-B geometry, identical to that file')


#: the largest ``--confidence`` k: the range of the dual-side file's ``combiner.k_sigma``
#: (``core.config``, (0, 100]), which ``--measurement-from`` hands it to
CONFIDENCE_MAX = 100.0


def _confidence_problem(args: argparse.Namespace) -> str | None:
    """The one-line error of a ``--confidence`` that is not a finite number in (0, 100], or None."""
    import math

    k = getattr(args, 'confidence', None)
    if k is None or (math.isfinite(k) and 0.0 < k <= CONFIDENCE_MAX):
        return None
    return f'--confidence must be a finite number > 0 and <= {CONFIDENCE_MAX:g}, got {k:g}'


def _err(args: argparse.Namespace, msg: str) -> int:
    """Print ``insar-metrology <command>: error: msg`` (as every command does); exit code 2."""
    words = [getattr(args, k, None) for k in ('command', 'budget_command', 'bench')]
    name = ' '.join(w for w in words if isinstance(w, str))
    print(f'insar-metrology {name}: error: {msg}' if name else f'insar-metrology: error: {msg}',
          file=sys.stderr)
    return 2


def _signature_defaults(func: Callable[..., Any], **options: str) -> dict[str, Any]:
    """``{option dest: func's default of its parameter}`` (``options``: dest -> parameter): a mode
    option's default has its one home in the function the mode calls."""
    params = inspect.signature(func).parameters
    return {dest: params[name].default for dest, name in options.items()}


def _mode_options(args: argparse.Namespace, mode: str, defaults: Mapping[str, Any]) -> str | None:
    """
    The options of ``--mode`` (``defaults``: dest -> default; the parser's default is None, so
    given is told from not given), as ``bench graph``'s: given without the mode, the one-line
    error (``--starts, --seed: only with --refit``; refused, not ignored); else None, and with the
    mode those not given take their defaults.
    """
    given = [dest for dest in defaults if getattr(args, dest) is not None]
    if given and not getattr(args, mode):
        return f"{', '.join('--' + dest.replace('_', '-') for dest in given)}: only with --{mode}"
    for dest, default in defaults.items():
        if getattr(args, dest) is None:
            setattr(args, dest, default)
    return None


# -- sensitivity -----------------------------------------------------------------------------------
def _cmd_sensitivity(args) -> int:
    from insar_metrology.budget.paper import PAPER_SENSITIVITIES
    from insar_metrology.budget.sensitivity import format_tables, rows, to_csv, to_display

    try:
        chain = _load_chain(args.config)
    except ConfigError as e:
        return _err(args, str(e))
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
        from insar_metrology.plots.budget import plot_sensitivities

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
    from insar_metrology.budget import sweep as sw

    try:
        chain = _load_chain(args.config)
        alloc = _load_alloc(args.allocation) if args.synthesise else None
    except ConfigError as e:
        return _err(args, str(e))
    d = sw.DEFAULT_READING
    try:
        # --axis keeps its per-side curves of both sides unless --sides says otherwise
        sides = args.sides or ('both' if args.axis else d.sides)
        reading = sw.Reading(args.quantity or d.quantity, args.hold or d.hold, sides)
        bounds = sw.parse_bounds(args.bounds_deg)
        if (msg := _confidence_problem(args)) is not None:
            raise ValueError(msg)
        if args.readings:
            table = sw.evaluate_readings(chain.config, args.step, start_deg=args.start, stop_deg=args.stop)
            if args.json:
                print(json.dumps([dict(reading=dataclasses.asdict(r), score=sc, features=[x.as_dict() for x in rows])
                                  for r, rows, sc in table], indent=1))
            else:
                print(sw.format_readings(table))
            return 0
        if args.axis:
            return _sweep_one_axis(args, chain, reading, sw)
        sweeps = {a: sw.sweep_install_angle(chain.config, a, args.start, args.stop, args.step, reading.hold,
                                            sw.SIDES[reading.sides]) for a in 'xyz'}
        feats = sw.sweep_features(chain.config, reading, args.start, args.stop, args.step,
                                  sweeps={(a, reading.hold, reading.sides): r for a, r in sweeps.items()})
        rows = sw.compare_with_paper(feats)
        score = sw.score_rows(rows)
        # the synthesis sets the install angles of both devices (identical systems, Tables 3-4 have
        # both at 1 deg) unless --sides names one
        syn = (sw.synthesise_install_angles(chain.config, alloc, bounds, reading.hold, sw.SIDES[args.sides or 'both'],
                                            args.confidence, axis_step_deg=args.step, grid_step_deg=args.grid_step)
               if args.synthesise else None)
    except ValueError as e:
        return _err(args, str(e))
    plot = args.plot or 'budget_sweep_features.png'
    from insar_metrology.plots.budget import plot_sweep_features

    plot_sweep_features(sweeps, reading.quantity, plot, reading.label)
    if args.json:
        out = dict(reading=dataclasses.asdict(reading), plot=str(plot), score=score,
                   features=[r.as_dict() for r in rows],
                   curve_features={f'{o} {a}': f.as_dict() for (o, a), f in feats.items()})
        if syn is not None:
            out['synthesis'] = syn.summary()
        print(json.dumps(out, indent=1))
        return 0
    print(f'install-angle sweeps about x, y, z from {args.start} to {args.stop} deg step {args.step}; '
          f'plot: {plot}')
    print(sw.format_features(reading, rows, score))
    if syn is not None:
        print()
        print(sw.format_synthesis(syn))
    return 0


def _sweep_one_axis(args, chain, reading, sw) -> int:
    res = sw.sweep_install_angle(chain.config, args.axis, args.start, args.stop, args.step, hold=reading.hold,
                                 sides=sw.SIDES[reading.sides])
    ext = res.extrema()
    plot = args.plot or f'budget_sweep_{args.axis}.png'
    from insar_metrology.plots.budget import plot_sweep

    plot_sweep(res, plot)
    f = {o: sw.curve_features(res.angles_deg, res.quantity_per_deg(reading.quantity, o)) for o in ('length', 'angle')}
    if args.json:
        print(json.dumps(dict(axis=res.axis, hold=res.hold, sides=list(res.sides), plot=str(plot), extrema=ext,
                              reading=dataclasses.asdict(reading),
                              features={o: v.as_dict() for o, v in f.items()},
                              angles_deg=res.angles_deg.tolist(),
                              curves={k: v.tolist() for k, v in res.curves.items()}), indent=1))
        return 0
    print(f'install-angle sweep about {args.axis} from {args.start} to {args.stop} deg step {args.step} '
          f'(hold={res.hold}, sides={reading.sides}); plot: {plot}')
    print(f'  {"curve":<20}{"min |s|":>12}{"at [deg]":>10}{"max |s|":>12}{"at [deg]":>10}')
    for name, e in ext.items():
        print(f'  {name:<20}{e["min"]:>12.5g}{e["min_at_deg"]:>10.2f}{e["max"]:>12.5g}{e["max_at_deg"]:>10.2f}')
    print('  units: length curves um/arcsec, angle curves arcsec/arcsec')
    for o, v in f.items():
        unit = 'um/deg' if o == 'length' else 'arcsec/deg'
        pk, vl = v.peak_near_zero, v.valley_near_zero
        print(f'  {reading.quantity} {o} [{unit}]: max {v.max_value:.4g} at {v.max_at_deg:.2f}, min {v.min_value:.4g} '
              f'at {v.min_at_deg:.2f}; local max nearest 0: {"none" if pk is None else f"{pk.at_deg:.2f}"}, '
              f'local min nearest 0: {"none" if vl is None else f"{vl.at_deg:.2f}"} deg')
    return 0


# -- montecarlo / covariance -----------------------------------------------------------------------
def _print_montecarlo(args: argparse.Namespace, res: Any, lin: Any, alloc: Any, engine: Any, out: dict) -> None:
    """``budget montecarlo``'s text output (``out``: its JSON, the standard errors and the repeats)."""
    from insar_metrology.cli.budget_blocked import engine_line

    k = args.confidence
    print(f'Monte Carlo, rule {args.rule}: {res.samples} samples, seed {res.seed}, {res.wall_s:.3f} s; '
          f'allocation: {alloc.description}')
    print(f'  baseline length error: {res.length_k_sigma_mm:.4f} mm ({k} sigma) '
          f'+- {out["length_k_sigma_se_mm"]:.4f} (std. error); linear {lin.length_k_sigma_mm:.4f} mm')
    print(f'  baseline angle error : {res.angle_k_sigma_arcsec:.4f} arcsec ({k} sigma) '
          f'+- {out["angle_k_sigma_se_arcsec"]:.4f}; linear {lin.angle_k_sigma_arcsec:.4f} arcsec')
    if engine is not None:
        print(engine_line(engine))
    if args.repeat is not None:
        r = out['repeat']
        print(f'  {r["repeats"]} runs of {r["samples"]} samples (seeds {r["seeds"][0]}..{r["seeds"][1]}): '
              f'length {r["length_k_sigma_mm"]["mean"]:.4f} +- {r["length_k_sigma_mm"]["std"]:.4f} mm '
              f'[{r["length_k_sigma_mm"]["min"]:.4f}, {r["length_k_sigma_mm"]["max"]:.4f}], '
              f'angle {r["angle_k_sigma_arcsec"]["mean"]:.4f} +- {r["angle_k_sigma_arcsec"]["std"]:.4f} arcsec '
              f'[{r["angle_k_sigma_arcsec"]["min"]:.4f}, {r["angle_k_sigma_arcsec"]["max"]:.4f}] (mean +- std)')
    if lin.systematic_cov[0, 0] > 0:
        s = lin.summary()
        print(f'  systematic (one offset per run, not in the std): {s["systematic_length_k_sigma_mm"]:.4f} mm, '
              f'{s["systematic_angle_k_sigma_arcsec"]:.4f} arcsec ({k} sigma of the offset); this run\'s mean '
              f'{res.mean_length_m * 1e3:+.4f} mm, {res.mean_angle_rad / ARCSEC:+.4f} arcsec')
    if args.plot:
        print(f'  histograms: {args.plot}')


def _cmd_montecarlo(args) -> int:
    from insar_metrology.budget.montecarlo import linear_budget, repeat_montecarlo, run_rule_montecarlo

    try:
        chain = _load_chain(args.config)
        alloc = _load_alloc(args.allocation)
    except ConfigError as e:
        return _err(args, str(e))
    if (msg := _confidence_problem(args)) is not None:
        return _err(args, msg)
    if args.samples < 2:
        return _err(args, '--samples must be >= 2')
    if args.repeat is not None and args.repeat < 2:
        return _err(args, '--repeat must be >= 2')
    from insar_metrology.cli.budget_blocked import PLOT_KEEP, check_blocked, run_engine

    if (msg := check_blocked(args)) is not None:
        return _err(args, msg)

    def legacy():                   # the one-stream in-process run, a progress line about every 10 %
        step = max(args.samples // 10, 1)

        def progress(done, total):
            if not args.json and total >= 5 * args.chunk and (done % step < args.chunk or done == total):
                print(f'\r  {done}/{total} samples', end='', file=sys.stderr, flush=True)

        keep = min(args.samples, PLOT_KEEP) if args.plot else 0
        r = run_rule_montecarlo(chain, alloc, args.samples, rule=args.rule, confidence=args.confidence,
                                seed=args.seed, chunk=args.chunk, keep=keep, progress=progress)
        if not args.json and args.samples >= 5 * args.chunk:
            print(file=sys.stderr)
        return r

    try:
        res, engine = run_engine(args, chain, alloc, legacy)
    except ConfigError as e:
        return _err(args, str(e))
    lin = linear_budget(chain, alloc, args.confidence, rule=args.rule)
    se_l, se_j = res.std_standard_error()
    out = dict(rule=args.rule, **res.summary(), **({} if engine is None else {'engine': engine}))
    if args.repeat is not None:
        out['repeat'] = repeat_montecarlo(chain, alloc, args.repeat_samples, args.repeat, rule=args.rule,
                                          confidence=args.confidence, seed0=args.seed,
                                          chunk=args.chunk).summary()
    out.update(linear_length_k_sigma_mm=lin.length_k_sigma_mm, linear_angle_k_sigma_arcsec=lin.angle_k_sigma_arcsec,
               length_k_sigma_se_mm=args.confidence * se_l * 1e3,
               angle_k_sigma_se_arcsec=args.confidence * se_j / ARCSEC,
               allocation=alloc.description)
    if args.plot:
        from insar_metrology.plots.budget import plot_histograms

        plot_histograms(res.kept_length_m, res.kept_angle_rad, res.std_length_m, res.std_angle_rad,
                        args.confidence, args.plot)
        out['plot'] = str(args.plot)
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    _print_montecarlo(args, res, lin, alloc, engine, out)
    return 0


def _cmd_live_budget(args) -> int:
    """``budget covariance --measurement-from BAG``: the B-T measurement column from the recorded posteriors."""
    from insar_metrology.bag.errors import BagError
    from insar_metrology.budget.geometry import load_dual_side
    from insar_metrology.core.resources import config_path
    from insar_metrology.offline.dual import (DualBagError, bag_live_budget, check_dual_bag, dual_setup,
                                              format_live_budget, recorded_dual_scenario)

    try:
        if _is_bag(args.measurement_from):       # a damaged bag: refused first, one line (as analyze does)
            check_dual_bag(args.measurement_from)
        alloc = _load_alloc(args.allocation)
        geometry = load_dual_side(args.config) if args.config else None
        if args.live_config:
            scenario, source = args.live_config, args.live_config
        else:
            scenario = recorded_dual_scenario(args.measurement_from) if _is_bag(args.measurement_from) else None
            source = 'recorded in the bag'
            if scenario is None:
                scenario, source = config_path('dual_side_live.yaml'), 'config/dual_side_live.yaml'
        setup = dual_setup(scenario, static=alloc, geometry=geometry, rule=args.rule, k_sigma=args.confidence)
        lb, info = bag_live_budget(args.measurement_from, setup, verify=False)
    except (ConfigError, DualBagError, BagError, ValueError) as e:
        return _err(args, str(e))
    info['dual_side_config'] = str(source)
    if args.json:
        print(json.dumps(dict(lb.summary(), **info, allocation=alloc.description), indent=1))
        return 0
    print(format_live_budget(lb, info, alloc.description))
    return 0


def _is_bag(path) -> bool:
    from pathlib import Path

    return (Path(path) / 'metadata.yaml').is_file()


def _cmd_covariance(args) -> int:
    from insar_metrology.budget.montecarlo import linear_budget

    if (msg := _confidence_problem(args)) is not None:         # every path, --measurement-from too
        return _err(args, msg)
    if getattr(args, 'measurement_from', None):
        return _cmd_live_budget(args)
    if getattr(args, 'live_config', None):
        return _err(args, '--live-config applies to --measurement-from only')
    try:
        chain = _load_chain(args.config)
        alloc = _load_alloc(args.allocation)
    except ConfigError as e:
        return _err(args, str(e))
    lin = linear_budget(chain, alloc, args.confidence, rule=args.rule)
    s = lin.summary()
    if args.json:
        print(json.dumps(s, indent=1))
        return 0
    k = args.confidence
    print(f'linear budget J Sigma J^T, rule {args.rule} ({alloc.description})')
    print(f'  baseline length error: {s["length_k_sigma_mm"]:.4f} mm ({k} sigma)')
    print(f'  baseline angle error : {s["angle_k_sigma_arcsec"]:.4f} arcsec ({k} sigma)')
    print(f'  correlation(dL, dJ) = {s["correlation"]:.3f}')
    if lin.systematic_cov[0, 0] > 0:
        print(f'  systematic offset (not in the std): {s["systematic_length_k_sigma_mm"]:.4f} mm, '
              f'{s["systematic_angle_k_sigma_arcsec"]:.4f} arcsec ({k} sigma)')
    for title, group in (('source', s['by_source']), ('link', s['by_link'])):
        print(f'  by {title}: {"length [mm]":>14}{"share":>8}{"angle [arcsec]":>16}{"share":>8}')
        for name, c in group.items():
            print(f'    {name:<14}{c["length_k_sigma_mm"]:>12.4f}{c["length_variance_share"]:>8.1%}'
                  f'{c["angle_k_sigma_arcsec"]:>16.4f}{c["angle_variance_share"]:>8.1%}')
    return 0


# -- allocate --------------------------------------------------------------------------------------
def _iterate_defaults() -> dict[str, Any]:
    """The ``--iterate`` options' defaults: :func:`~insar_metrology.budget.allocate.iterate_allocation`'s
    (``--adjust``: its ``sources``, comma-separated as the option takes them)."""
    from insar_metrology.budget.allocate import iterate_allocation

    d = _signature_defaults(iterate_allocation, rule='rule', adjust='sources', tol='tol', max_iter='max_iter')
    return {**d, 'adjust': ','.join(d['adjust'])}


def _cmd_allocate(args) -> int:
    from insar_metrology.budget.allocate import InfeasibleError, invert_allocation
    from insar_metrology.budget.allocation import dump_allocation, load_allocation, sigma_total
    from insar_metrology.budget.montecarlo import run_montecarlo

    if (msg := _confidence_problem(args)) is not None:
        return _err(args, msg)
    if (msg := _mode_options(args, 'iterate', _iterate_defaults())) is not None:
        return _err(args, msg)
    if args.iterate:
        return _cmd_allocate_iterate(args)

    try:
        chain = _load_chain(args.config)
        base = None if args.base == 'none' else _load_alloc(args.base)
    except ConfigError as e:
        return _err(args, str(e))
    links = tuple(s.strip() for s in args.links.split(',')) if args.links else None
    try:
        inv = invert_allocation(chain, args.length_req_mm, args.angle_req_arcsec, args.confidence, base=base,
                                links=links, margin=args.margin)
    except (InfeasibleError, ValueError) as e:
        return _err(args, str(e))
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


def _cmd_allocate_iterate(args) -> int:
    from insar_metrology.budget.allocate import InfeasibleError, iterate_allocation
    from insar_metrology.budget.allocation import dump_allocation, load_allocation
    from insar_metrology.budget.montecarlo import run_rule_montecarlo

    try:
        chain = _load_chain(args.config)
        if args.base == 'none':
            return _err(args, '--iterate needs a pre-allocation: --base FILE or the default Table 5')
        base = _load_alloc(args.base)
    except ConfigError as e:
        return _err(args, str(e))
    links = tuple(s.strip() for s in args.links.split(',')) if args.links else None
    sources = tuple(s.strip() for s in args.adjust.split(',') if s.strip())
    if args.verify_samples < 2:
        return _err(args, '--verify-samples must be >= 2')
    try:
        it = iterate_allocation(chain, args.length_req_mm, args.angle_req_arcsec, args.confidence, base=base,
                                rule=args.rule, sources=sources, links=links, margin=args.margin, tol=args.tol,
                                max_iter=args.max_iter, samples=args.verify_samples, seed=args.seed)
    except (InfeasibleError, ValueError) as e:
        return _err(args, str(e))
    last = it.rows[-1]
    header = (f'Written by `insar-metrology budget allocate --iterate` (paper B Fig. 4 loop), rule {it.rule}.\n'
              f'{len(it.rows)} passes; final MC ({args.verify_samples} samples, seed {args.seed}): '
              f'{last.mc_k_sigma[0]:.4f} mm, {last.mc_k_sigma[1]:.4f} arcsec at {args.confidence} sigma; '
              f'target {it.target_k_sigma[0]:.4f} mm / {it.target_k_sigma[1]:.4f} arcsec '
              f'(margin {args.margin}).\n3-sigma values, units in the key names.')
    dump_allocation(it.allocation, args.out, header)
    back = load_allocation(args.out)        # verify what was written, not what is in memory
    res = run_rule_montecarlo(chain, back, args.verify_samples, rule=it.rule, confidence=args.confidence,
                              seed=args.seed)
    ok = res.length_k_sigma_mm <= args.length_req_mm and res.angle_k_sigma_arcsec <= args.angle_req_arcsec
    from insar_metrology.budget.allocation import sigma_by_source
    from insar_metrology.budget.geometry import DOFS
    from insar_metrology.budget.sensitivity import UM

    def meas(alloc):                         # the adjusted terms of the first adjusted link, display units
        by = sigma_by_source(alloc)
        first = links[0] if links else DOFS[0].link
        return {d.parameter: 3.0 * sum(by[s][d.index] for s in sources) / (ARCSEC if d.kind == 'angle' else UM)
                for d in DOFS if d.link == first}

    out = dict(rule=it.rule, converged=it.converged, target_length_mm=it.target_k_sigma[0],
               target_angle_arcsec=it.target_k_sigma[1], margin=args.margin, tol=args.tol,
               adjusted_sources=list(sources), adjusted_links=list(links) if links else 'all',
               iterations=[dict(r.as_dict(), adjusted_3sigma=meas(r.allocation)) for r in it.rows],
               allocation=str(args.out), verify=res.summary(), meets_requirement=ok)
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        first = links[0] if links else 'first link'
        print(f'Fig. 4 loop, rule {it.rule}: requirement {args.length_req_mm} mm / {args.angle_req_arcsec} arcsec '
              f'at {args.confidence} sigma, target x{args.margin} = {it.target_k_sigma[0]:.4f} mm / '
              f'{it.target_k_sigma[1]:.4f} arcsec, accept when the binding output is within {args.tol:.1%} below; '
              f'MC {args.verify_samples} samples, seed {args.seed} every pass')
        print(f'  adjusted: {", ".join(sources)} on {", ".join(links) if links else "all links"}; '
              f'3-sigma shown for {first} (X Y Z um, Jx Jy Jz arcsec)')
        print(f'  {"it":>2} {"scale":>8} {"X":>7} {"Y":>7} {"Z":>7} {"Jx":>6} {"Jy":>6} {"Jz":>6}'
              f' {"MC L mm":>8} {"MC J as":>8} {"lin L":>8} {"lin J":>8} {"L/tgt":>6} {"J/tgt":>6}  action')
        for r in it.rows:
            m = meas(r.allocation)
            print(f'  {r.iteration:>2} {r.scale:>8.4f} {m["X"]:>7.1f} {m["Y"]:>7.1f} {m["Z"]:>7.1f} {m["Jx"]:>6.1f}'
                  f' {m["Jy"]:>6.1f} {m["Jz"]:>6.1f} {r.mc_k_sigma[0]:>8.4f} {r.mc_k_sigma[1]:>8.4f}'
                  f' {r.linear_k_sigma[0]:>8.4f} {r.linear_k_sigma[1]:>8.4f} {r.ratio[0]:>6.3f} {r.ratio[1]:>6.3f}'
                  f'  {r.action}')
        print(f'wrote {args.out}; read back: MC {res.length_k_sigma_mm:.4f} mm, {res.angle_k_sigma_arcsec:.4f} arcsec '
              f'-> {"meets" if ok else "FAILS"} {args.length_req_mm} mm / {args.angle_req_arcsec} arcsec'
              f'{"" if it.converged else " (loop did not converge within --max-iter)"}')
    return 0 if ok and it.converged else 1


# -- fit (issue #12 item 4: Tables 3-4 by a fitted chain) ------------------------------------------
def _cmd_fit(args) -> int:
    from insar_metrology.budget.fit import HAND_DERIVED, fit, format_report, report, score
    from insar_metrology.budget.geometry import dump_dual_side

    if (msg := _mode_options(args, 'refit', _signature_defaults(fit, starts='starts', seed='seed',
                                                                 anchor_weight='anchor_weight'))) is not None:
        return _err(args, msg)
    try:
        chain = _load_chain(args.config)
    except ConfigError as e:
        return _err(args, str(e))
    before = score(HAND_DERIVED)
    if args.refit:
        res = fit(starts=args.starts, seed=args.seed, anchor_weight=args.anchor_weight,
                  progress=None if args.json else (lambda t: print(f'  {t}', file=sys.stderr, flush=True)))
        cfg, after = res.config, res.after
        note = (f'refit: 216 convention combinations, {args.starts} random starts (seed {args.seed}), '
                f'anchor weight {args.anchor_weight:g}, {res.wall_s:.0f} s')
    else:
        cfg, after = chain.config, score(chain.config)
        note = f'geometry: {args.config or "built-in (= config/dual_side.yaml)"}; --refit re-runs the search'
    if args.out:
        dump_dual_side(cfg, args.out, f'Written by `insar-metrology budget fit`: {note}.\n'
                       f'RMS ln(|model|/paper) over the 83 nonzero entries of paper B Tables 3-4: '
                       f'{after.rms_83:.4f} (hand-derived geometry: {before.rms_83:.4f}).')
    if args.json:
        out = report(before, after, cfg)
        out.update(note=note, out=args.out)
        print(json.dumps(out, indent=1))
    else:
        print(f'paper B Tables 3-4 against the chain; before = the hand-derived geometry, fitted = {note}\n')
        print(format_report(before, after, cfg))
        if args.out:
            print(f'wrote {args.out}')
    return 0


def _add_fit_parser(sub) -> None:
    from insar_metrology.budget.fit import fit

    d = _signature_defaults(fit, starts='starts', seed='seed', anchor_weight='anchor_weight')
    p = sub.add_parser('fit', help='fit geometry and error-axes conventions to Tables 3-4')
    _common(p)
    p.add_argument('--refit', action='store_true', help='re-run the search (216 conventions x least '
                   'squares, 5-10 min on a shared 2-core machine) instead of scoring --config')
    # the --refit options: None, so that one given without --refit is refused (_mode_options); their
    # defaults are fit()'s
    p.add_argument('--starts', type=int, default=None,
                   help=f"--refit: random starts per refined combination (default {d['starts']})")
    p.add_argument('--seed', type=int, default=None, help=f"--refit: seed of the random starts (default {d['seed']})")
    p.add_argument('--anchor-weight', type=float, default=None,
                   help="--refit: objective weight of the entries the paper's text singles out (fit.ANCHORS) "
                        f"(1 = plain; default {d['anchor_weight']:g})")
    p.add_argument('--out', metavar='FILE.yaml', help='write the (fitted) geometry as YAML')
    p.add_argument('--json', action='store_true')
    p.set_defaults(func=_cmd_fit)


# -- bench -----------------------------------------------------------------------------------------
def _cmd_bench(args) -> int:
    from insar_metrology.budget.allocation import sigma_total
    from insar_metrology.bench.budget import bench_budget, format_bench

    try:
        chain = _load_chain(args.config)
        alloc = _load_alloc(args.allocation)
    except ConfigError as e:
        return _err(args, str(e))
    r = bench_budget(chain, sigma_total(alloc), args.samples, args.loop_samples, args.chunk)
    print(json.dumps(r, indent=1) if args.json else format_bench(r))
    return 0


def _add_sensitivity_parser(sub) -> None:
    p = sub.add_parser('sensitivity', help='the 84 sensitivities (Tables 3-4)')
    _common(p)
    p.add_argument('--json', action='store_true', help='list of {output, link, parameter, value, unit}')
    p.add_argument('--csv', nargs='?', const='-', default=None, metavar='PATH',
                   help='CSV to PATH (or stdout without PATH)')
    p.add_argument('--paper', action='store_true', help="add the paper's |value| column")
    p.add_argument('--plot', metavar='PNG', help='bar chart of the sensitivities')
    p.set_defaults(func=_cmd_sensitivity)


def _add_sweep_parser(sub) -> None:
    p = sub.add_parser('sweep', help='install-angle sweep (figures 5-6)')
    _common(p)
    p.add_argument('--axis', choices=('x', 'y', 'z'),
                   help='one axis: its per-side curves; default: all three, with the paper\'s named features')
    p.add_argument('--from', dest='start', type=float, default=-90.0, help='[deg]')
    p.add_argument('--to', dest='stop', type=float, default=90.0, help='[deg]')
    p.add_argument('--step', type=float, default=0.1, help='[deg]')
    p.add_argument('--hold', choices=('chain', 'target'), default=None,
                   help="chain (default): T_BT, R_BT fixed in B (the paper's eq. 1); target: antenna fixed in S")
    p.add_argument('--quantity', default=None, metavar='Q',
                   help='what the figures plot: error (S-B rotation-error sensitivity, RSS over the swept '
                        'sides), error-B1, error-B2, error-xyz (RSS over the three axes too), install '
                        '(d L / d install angle); default: the best-scoring reading (docs/budget.md)')
    p.add_argument('--sides', choices=('both', '1', '2'), default=None,
                   help='sides whose install angle turns (default: the default reading; both with --axis)')
    p.add_argument('--readings', action='store_true',
                   help='score every reading against the paper and print the table (slow: 18 sweeps)')
    p.add_argument('--synthesise', action='store_true',
                   help='install angles minimising the k-sigma angle error of the linear budget within --bounds-deg')
    p.add_argument('--bounds-deg', default=None, metavar='LO,HI[;LO,HI;LO,HI]',
                   help='installation bounds, all axes or x;y;z [deg] (default -30,30: see docs/budget.md)')
    p.add_argument('--grid-step', type=float, default=None, help='joint-search grid step [deg]')
    p.add_argument('--allocation', help='allocation YAML for --synthesise (default: Table 5 on both B-T links)')
    p.add_argument('--confidence', type=float, default=1.6, help='k of the k-sigma results')
    p.add_argument('--plot', metavar='PNG',
                   help='plot path (default budget_sweep_<axis>.png, or budget_sweep_features.png)')
    p.add_argument('--json', action='store_true')
    p.set_defaults(func=_cmd_sweep)


def _add_synthesis_parsers(sub) -> None:
    """``montecarlo`` and ``covariance``: the same inputs, sampled or linear."""
    from insar_metrology.budget.allocation import DEFAULT_RULE, RULES

    for name, func, helptext in (('montecarlo', _cmd_montecarlo, 'Monte Carlo synthesis (Table 5, fig. 7)'),
                                 ('covariance', _cmd_covariance, 'linear J Sigma J^T budget')):
        p = sub.add_parser(name, help=helptext)
        _common(p)
        p.add_argument('--allocation', help='allocation YAML (default: Table 5 on both B-T links, '
                                            '= config/budget_paper_b.yaml)')
        p.add_argument('--confidence', type=float, default=1.6, help='k of the k-sigma results')
        p.add_argument('--rule', choices=RULES, default=DEFAULT_RULE,
                       help='physical (default): sigma = 3-sigma value / 3, sources independent, calibration '
                            'drawn per sample; paper: section 5 as written, sigma = sum of the random terms '
                            '(measurement + thermal + drift) as printed, calibration one offset per run')
        p.add_argument('--json', action='store_true')
        if name == 'covariance':
            p.add_argument('--measurement-from', metavar='BAG',
                           help="a dual-side recording (run --config config/dual_side_live.yaml --bag DIR): each "
                                "side's B-T measurement error from its estimator's posterior covariance (the last "
                                'paired side1/side2/attitude triple) instead of the allocation\'s measurement column')
            p.add_argument('--live-config', metavar='FILE',
                           help='--measurement-from: the dual-side file (placement, combiner settings); default: '
                                'the one recorded in the bag, else config/dual_side_live.yaml')
        if name == 'montecarlo':
            p.add_argument('--repeat', type=int, default=None, metavar='K',
                           help='also K seeded runs (seeds SEED..SEED+K-1) of --repeat-samples: mean +- std')
            p.add_argument('--repeat-samples', type=int, default=2000,
                           help='samples per repeated run (default 2000, the paper\'s)')
            from insar_metrology.cli.budget_blocked import add_blocked_options, sample_count

            p.add_argument('--samples', type=sample_count, default=100_000, help='a whole number (1e9 too)')
            p.add_argument('--seed', type=int, default=0)
            p.add_argument('--chunk', type=int, default=16384,
                           help='samples per chunk (memory bound; the in-process one-stream engine only)')
            p.add_argument('--plot', metavar='PNG', help='histograms with the k-sigma lines')
            add_blocked_options(p)
        p.set_defaults(func=func)


def _add_allocate_parser(sub) -> None:
    from insar_metrology.budget.allocation import RULES

    d = _iterate_defaults()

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
    p.add_argument('--verify-samples', type=int, default=200_000,
                   help='MC samples of the check (and of every --iterate pass)')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--json', action='store_true')
    p.add_argument('--iterate', action='store_true',
                   help="the paper's Fig. 4 loop instead of the one-shot inversion: pre-allocation (--base), "
                        'synthesis, check, adjustment, repeated')
    # the --iterate options: None, so that one given without --iterate is refused (_mode_options);
    # their defaults are iterate_allocation()'s
    p.add_argument('--rule', choices=RULES, default=None, help='--iterate: how the allocation '
                   f"becomes MC inputs (see budget montecarlo --rule; default {d['rule']})")
    p.add_argument('--adjust', default=None,
                   help=f"--iterate: comma-separated sources scaled on --links (default {d['adjust']})")
    p.add_argument('--tol', type=float, default=None,
                   help='--iterate: accept when the binding output is within this fraction below its target '
                        f"(default {d['tol']:g})")
    p.add_argument('--max-iter', type=int, default=None,
                   help=f"--iterate: maximum adjustments (default {d['max_iter']})")
    p.set_defaults(func=_cmd_allocate)


def add_budget_commands(subparsers: SubParsers) -> None:
    """Register ``budget`` with its sub-commands on an argparse ``subparsers`` object."""
    budget = subparsers.add_parser('budget', help='paper-B error budget (sensitivities, MC, allocation)',
                                   description='Paper-B error budget of the dual-side baseline measurement.')
    sub = budget.add_subparsers(dest='budget_command', required=True)
    _add_sensitivity_parser(sub)
    _add_sweep_parser(sub)
    _add_synthesis_parsers(sub)
    _add_allocate_parser(sub)
    _add_fit_parser(sub)


def add_bench_budget(bench_subparsers: SubParsers) -> None:
    """Register ``budget`` on the ``bench`` sub-parsers: ``insar-metrology bench budget``."""
    p = bench_subparsers.add_parser('budget', help='Monte Carlo throughput: vectorised vs loop vs drawing alone')
    _common(p)
    p.add_argument('--allocation')
    p.add_argument('--samples', type=int, default=1_000_000)
    p.add_argument('--loop-samples', type=int, default=2000)
    p.add_argument('--chunk', type=int, default=16384)
    p.add_argument('--json', action='store_true')
    p.set_defaults(func=_cmd_bench)
