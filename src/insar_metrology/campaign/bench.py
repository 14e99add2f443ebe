"""
``insar-metrology bench campaign``: the campaign engine's figures, measured in one run (ratios
against baselines measured beside them, never absolute goals asserted in tests).

1. per-core throughput of the batched core simulation (paper_a, linear KF, ``--runs`` runs x
   ``--steps`` steps: the metrics of every run, the series of one kept run, ``records=False``, so
   every run's states are reduced block by block and never recorded) in run-steps/s, beside the
   time to draw its random numbers alone (25 normals per run-step: 16 process, 9 sensor); the
   cost ratio; the same call recording every run's series (``records=True``, the default of
   :func:`insar_metrology.core.simulation.simulate`); and the same call with the gate off (no run
   split off its case's covariance group by a rejection: the cost of those runs' own
   covariances); each the median of ``--repeats`` taken in turn (a shared machine);
2. the campaign's own per-case throughput (``runs_per_case`` 1) in the same units: its chunks
   as :func:`run_chunk` runs them (one cross-case batched core call per chunk,
   :func:`insar_metrology.core.batch.simulate_cases`), beside the same cases as one core call each
   (:func:`run_case`, what a chunk did before), with their ratios to 1 and to each other;
3. Dask overhead: ``--cases`` cases through :func:`run_chunk` directly in this process (chunks of
   ``--chunk``) against the same cases as a campaign on one worker, ``--dask-repeats`` of each
   taken in turn on the one cluster (medians; ``--cases`` 400 by default, so that the campaign's
   fixed costs, its archive's opening and closing, weigh as in a campaign of several chunks per
   worker rather than of one or two).  The cluster's start-up and
   its warm-up are reported apart: the workers' malloc tuned as ``campaign run`` tunes it, then
   one chunk of ``--chunk`` cases per worker (imports, first calls, the heap grown to a chunk's
   size: costs of a worker's first task, not of each chunk).  The campaign's time outside the
   chunks' own compute (archive, scheduling, results) is printed too, and stays in the figure;
4. scaling: the same campaign on two workers against one;
5. memory: the peak RSS of each worker after campaigns of ``--memory-cases`` short cases.

Everything timed in this process runs numpy's BLAS on one thread, as the workers do
(``OPENBLAS_NUM_THREADS=1``): the figures are per core.
"""

from __future__ import annotations

import argparse
import contextlib
from typing import Iterator
import ctypes
import json
import math
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from insar_metrology.campaign.case import run_case, run_chunk
from insar_metrology.campaign.spec import CampaignSpec, spec_from_mapping
from insar_metrology.core.config import load_scenario
from insar_metrology.core.configtools import SubParsers, replace_path
from insar_metrology.core.resources import config_path
from insar_metrology.core.simulation import simulate

__all__ = ['bench_spec', 'bench_campaign', 'peak_rss_mb', 'add_bench_campaign']


def bench_spec(cases: int, steps: int, chunk: int) -> CampaignSpec:
    """paper_a with its first modal frequency dispersed by 2 %, ``steps`` steps of 0.05 s per case."""
    data = {'name': 'bench', 'scenario': 'paper_a.yaml', 'cases': cases, 'seed': 8, 'chunk_size': chunk,
            'set': {'simulation.duration_s': steps * 0.05, 'simulation.settle_s': steps * 0.025},
            'dispersions': [{'key': 'mast.frequencies_hz[0]', 'dist': 'normal', 'sigma': 0.02, 'relative': True}]}
    cfg_dir = config_path('paper_a.yaml').parent
    return spec_from_mapping(data, '<bench campaign>', cfg_dir)


def peak_rss_mb() -> float:
    """This process's peak resident set size [MB] (Linux ru_maxrss is in kB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


_BLAS_SET = ('scipy_openblas_set_num_threads64_', 'scipy_openblas_set_num_threads', 'openblas_set_num_threads64_',
             'openblas_set_num_threads')
_BLAS_GET = ('scipy_openblas_get_num_threads64_', 'scipy_openblas_get_num_threads', 'openblas_get_num_threads64_',
             'openblas_get_num_threads')


def _openblas_libraries() -> list:
    """``(get, set)`` of every OpenBLAS this process has loaded (Linux: from /proc/self/maps)."""
    try:
        with open('/proc/self/maps') as f:
            paths = sorted({line.split()[-1] for line in f if 'openblas' in line.lower() and '.so' in line})
    except OSError:
        return []
    out = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        get = next((getattr(lib, n) for n in _BLAS_GET if hasattr(lib, n)), None)
        put = next((getattr(lib, n) for n in _BLAS_SET if hasattr(lib, n)), None)
        if get is not None and put is not None:
            get.restype = ctypes.c_int
            out.append((get, put))
    return out


@contextlib.contextmanager
def blas_threads(n: int) -> Iterator[None]:
    """numpy's OpenBLAS on ``n`` threads inside (the workers run ``OPENBLAS_NUM_THREADS=1``); a no-op without it."""
    libs = _openblas_libraries()
    before = [get() for get, _ in libs]
    for _, put in libs:
        put(int(n))
    try:
        yield bool(libs)
    finally:
        for (_, put), b in zip(libs, before):
            put(int(b))


def _batched(runs: int, steps: int, repeats: int) -> dict:
    cfg = replace_path(load_scenario(config_path('paper_a.yaml')), 'simulation.settle_s', steps * 0.025)
    ungated = replace_path(cfg, 'filter.gate_enabled', False)
    for records in (False, True):       # warm-up
        simulate(cfg, runs=min(runs, 50), duration_s=steps * 0.05, keep_runs=1, records=records)
    rng = np.random.default_rng(0)
    sim, draw, full, free = [], [], [], []
    for _ in range(repeats):            # taken in turn (a shared machine): the medians
        t0 = time.perf_counter()
        r = simulate(cfg, runs=runs, duration_s=steps * 0.05, keep_runs=1, records=False)
        sim.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        for _ in range(steps):
            rng.standard_normal((runs, 25))
        draw.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        simulate(cfg, runs=runs, duration_s=steps * 0.05, keep_runs=1, records=True)
        full.append(time.perf_counter() - t0)
        t0 = time.perf_counter()        # the gate off: no run splits off its case's covariance group
        simulate(ungated, runs=runs, duration_s=steps * 0.05, keep_runs=1, records=False)
        free.append(time.perf_counter() - t0)
    sim_s, draw_s, full_s, free_s = (float(np.median(v)) for v in (sim, draw, full, free))
    ratios = [a / b for a, b in zip(sim, draw)]
    return {'batched_run_steps_per_s': runs * steps / sim_s, 'draw_only_run_steps_per_s': runs * steps / draw_s,
            'batched_cost_over_draw': sim_s / draw_s, 'batched_s': sim, 'draw_s': draw,
            'batched_cost_over_draw_range': [min(ratios), max(ratios)], 'repeats': repeats,
            'batched_records_run_steps_per_s': runs * steps / full_s, 'batched_records_s': full,
            'rejected_updates': r.metrics['rejected'], 'ungated_s': free,
            'ungated_cost_over_draw': free_s / draw_s}


def _per_case(cs: CampaignSpec, args: argparse.Namespace) -> dict:
    """The campaign's cases through :func:`run_chunk` (chunk by chunk) and one by one (:func:`run_case`)."""
    run_chunk(cs, range(min(args.chunk, args.cases)))          # warm-up: one chunk, as each worker's
    t0 = time.perf_counter()
    for start in range(0, args.cases, args.chunk):
        run_chunk(cs, range(start, min(args.cases, start + args.chunk)))
    direct = time.perf_counter() - t0
    few = min(args.cases, 40)                       # (one call each is slow: a sample of the cases)
    t0 = time.perf_counter()
    for i in range(few):
        run_case(cs, i)
    single = few * args.steps / (time.perf_counter() - t0)
    cross = args.cases * args.steps / direct
    return {'direct_s': direct, 'campaign_case_run_steps_per_s': cross, 'per_case_calls_cases': few,
            'per_case_calls_run_steps_per_s': single, 'cross_case_over_per_case_calls': cross / single}


def _warm_worker(cs: CampaignSpec, chunk: int = 1) -> float:
    """
    In a worker: run the first ``chunk`` cases as one chunk (the imports, the first calls, the
    heap grown to a chunk's size), then its peak RSS [MB].
    """
    run_chunk(cs, range(min(chunk, cs.config.cases)))
    return peak_rss_mb()


def _direct(cs: CampaignSpec, chunk: int) -> float:
    """The campaign's cases through :func:`run_chunk` in this process, chunk by chunk: the wall time [s]."""
    n = cs.config.cases
    t0 = time.perf_counter()
    with blas_threads(1):
        for start in range(0, n, chunk):
            run_chunk(cs, range(start, min(n, start + chunk)))
    return time.perf_counter() - t0


def _campaign_s(cs: CampaignSpec, workers: int, chunk: int, repeats: int = 1, direct: bool = False) -> dict:
    """
    Campaigns of ``cs`` on a new local cluster of ``workers``, ``repeats`` times (medians), each
    after the same cases run directly in this process if ``direct`` (taken in turn: a shared
    machine): their wall times, the start-up (cluster, malloc tuning, one warm-up chunk per
    worker) apart, the time outside the chunks' own compute (the wall time less the chunks'
    summed ``wall_s`` over the workers), the workers' peak RSS.
    """
    from insar_metrology.budget.blocks import DEFAULT_BLOCKED
    from insar_metrology.campaign.archive import read_cases
    from insar_metrology.campaign.run import run_campaign, start_client, tune_malloc

    t0 = time.perf_counter()
    client, cluster = start_client(workers=workers)
    walls, outside, directs = [], [], []
    try:
        if DEFAULT_BLOCKED.worker_mmap_threshold:        # as campaign run tunes them (again inside it)
            client.run(tune_malloc, DEFAULT_BLOCKED.worker_mmap_threshold)
        client.run(_warm_worker, cs, chunk)   # a worker's first task: start-up, not per-chunk overhead
        start_s = time.perf_counter() - t0
        for _ in range(repeats):
            if direct:
                directs.append(_direct(cs, chunk))
            with tempfile.TemporaryDirectory() as d:
                t0 = time.perf_counter()
                res = run_campaign(cs, Path(d) / 'a', chunk_size=chunk, client=client)
                wall = time.perf_counter() - t0
                compute = sum(read_cases(Path(d) / 'a').column('wall_s').to_pylist())     # the chunks' own time
            assert res.ok + res.failed == cs.config.cases
            walls.append(wall)
            outside.append(wall - compute / workers)
        rss = sorted(client.run(peak_rss_mb).values())
    finally:
        client.close()
        cluster.close()
    med = lambda v: float(np.median(v)) if v else math.nan  # noqa: E731
    return {'wall_s': med(walls), 'walls_s': walls, 'direct_s': med(directs), 'directs_s': directs,
            'start_s': start_s, 'rss': rss, 'outside_chunks_s': med(outside)}


def bench_campaign(args: argparse.Namespace) -> int:
    """Print the figures of the module docstring (``--json``: one object)."""
    with blas_threads(1) as one_thread:
        out = _batched(args.runs, args.steps, args.repeats)
        cs = bench_spec(args.cases, args.steps, args.chunk)
        out.update(_per_case(cs, args))
    out['blas_one_thread'] = one_thread
    out['campaign_case_over_batched'] = out['campaign_case_run_steps_per_s'] / out['batched_run_steps_per_s']
    out['per_case_calls_over_batched'] = out['per_case_calls_run_steps_per_s'] / out['batched_run_steps_per_s']
    one = _campaign_s(cs, 1, args.chunk, args.dask_repeats, direct=True)
    two = _campaign_s(cs, 2, args.chunk, args.dask_repeats)
    direct = one['direct_s']
    out.update({'cases': args.cases, 'steps': args.steps, 'chunk': args.chunk, 'dask_repeats': args.dask_repeats,
                'direct_campaign_s': one['directs_s'], 'one_worker_runs_s': one['walls_s'],
                'two_workers_runs_s': two['walls_s'], 'direct_median_s': direct,
                'one_worker_s': one['wall_s'], 'two_workers_s': two['wall_s'],
                'cluster_start_s': [one['start_s'], two['start_s']],
                'outside_chunks_s': [one['outside_chunks_s'], two['outside_chunks_s']],
                'dask_overhead': one['wall_s'] / direct - 1.0, 'scaling_1_to_2': one['wall_s'] / two['wall_s']})
    rss = {}
    for n in args.memory_cases:
        rss[str(n)] = _campaign_s(bench_spec(n, args.memory_steps, args.chunk), 2, args.chunk)['rss']
    out['peak_rss_mb_per_worker'] = rss
    out['memory_steps'] = args.memory_steps
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    lo, hi = out['batched_cost_over_draw_range']
    print(f"batched core simulation: {out['batched_run_steps_per_s'] / 1e6:.3f} M run-steps/s "
          f"({args.runs} runs x {args.steps} steps); drawing its normals alone "
          f"{out['draw_only_run_steps_per_s'] / 1e6:.2f} M run-steps/s; cost ratio {out['batched_cost_over_draw']:.2f} "
          f"(medians of {args.repeats} in turn, ratios {lo:.2f}-{hi:.2f}; BLAS on one thread"
          f"{'' if one_thread else ' NOT set: no OpenBLAS found'}, as the workers; metrics of every run, "
          f"series of 1; recording every run's: {out['batched_records_run_steps_per_s'] / 1e6:.3f} M run-steps/s)")
    rej = ', '.join(f'{s} {n}' for s, n in out['rejected_updates'].items())
    print(f"  the gate's rejections ({rej} updates) split runs off their covariance group, each then its own "
          f"covariance; the same call with the gate off (none split): cost ratio {out['ungated_cost_over_draw']:.2f}")
    print(f"campaign per case (1 run each), chunks of {args.chunk} as one cross-case batched call: "
          f"{out['campaign_case_run_steps_per_s'] / 1e6:.4f} M run-steps/s = {out['campaign_case_over_batched']:.3f} x batched")
    print(f"  the same cases one core call each ({out['per_case_calls_cases']} cases): "
          f"{out['per_case_calls_run_steps_per_s'] / 1e6:.4f} M run-steps/s = "
          f"{out['per_case_calls_over_batched']:.4f} x batched; cross-case / per-case calls "
          f"{out['cross_case_over_per_case_calls']:.2f}x")
    print(f"dask overhead: {args.cases} cases in chunks of {args.chunk}, medians of {args.dask_repeats} in turn: "
          f"direct {direct:.2f} s, 1 worker {one['wall_s']:.2f} s ({100 * out['dask_overhead']:+.1f} %; of which "
          f"{one['outside_chunks_s']:.2f} s outside the chunks' own compute: archive, scheduling, results); "
          f"apart: cluster start and warm-up {one['start_s']:.2f} s (workers' malloc tuned, then one chunk of "
          f"{args.chunk} cases per worker: its first task)")
    print(f"scaling: 2 workers {two['wall_s']:.2f} s, {out['scaling_1_to_2']:.2f}x of 1 worker")
    for n, r in rss.items():
        print(f"peak RSS per worker, {n} cases x {args.memory_steps} steps: " + ', '.join(f'{v:.0f} MB' for v in r))
    return 0


def add_bench_campaign(bench_subparsers: SubParsers) -> None:
    """Register ``bench campaign``."""
    b = bench_subparsers.add_parser('campaign', help='campaign engine: throughput, Dask overhead, scaling, memory')
    b.add_argument('--runs', type=int, default=1000, help='runs of the batched core call')
    b.add_argument('--steps', type=int, default=200, help='steps per run / case')
    b.add_argument('--cases', type=int, default=400, help='cases of the overhead and scaling runs')
    b.add_argument('--chunk', type=int, default=100, help='cases per task')
    b.add_argument('--memory-cases', type=lambda s: [int(x) for x in s.split(',')], default=[1000, 10000],
                   help='campaign sizes for the peak RSS (comma-separated)')
    b.add_argument('--memory-steps', type=int, default=20, help='steps per case of the memory runs')
    b.add_argument('--repeats', type=int, default=5, help='timings of the batched core and of the drawing, in turn')
    b.add_argument('--dask-repeats', type=int, default=5,
                   help='campaigns on 1 (each after the direct run) and on 2 workers, in turn')
    b.add_argument('--json', action='store_true')
    b.set_defaults(func=_bench)


def _bench(args: argparse.Namespace) -> int:
    from insar_metrology.campaign.cli import _need_extra

    _need_extra()
    return bench_campaign(args)
