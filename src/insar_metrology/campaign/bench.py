"""
``insar-metrology bench campaign``: the campaign engine's figures, measured in one run (ratios
against baselines measured beside them, never absolute goals asserted in tests).

1. per-core throughput of the batched core simulation (paper_a, linear KF, ``--runs`` runs x
   ``--steps`` steps) in run-steps/s, beside the time to draw its random numbers alone (25 normals
   per run-step: 16 process, 9 sensor); the cost ratio;
2. the campaign's own per-case throughput (``runs_per_case`` 1) in the same units: its chunks
   as :func:`run_chunk` runs them (one cross-case batched core call per chunk,
   :func:`insar_metrology.core.batch.simulate_cases`), beside the same cases as one core call each
   (:func:`run_case`, what a chunk did before), with their ratios to 1 and to each other;
3. Dask overhead: ``--cases`` cases through :func:`run_chunk` directly in this process (chunks of
   ``--chunk``) against the same cases as a campaign on one worker (the cluster's start-up,
   with one warm-up case per worker for its imports and first calls, is reported apart);
4. scaling: the same campaign on two workers against one;
5. memory: the peak RSS of each worker after campaigns of ``--memory-cases`` short cases.
"""

from __future__ import annotations

import argparse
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


def _batched(runs: int, steps: int) -> dict:
    cfg = replace_path(load_scenario(config_path('paper_a.yaml')), 'simulation.settle_s', steps * 0.025)
    simulate(cfg, runs=min(runs, 50), duration_s=steps * 0.05, keep_runs=1)          # warm-up
    rng = np.random.default_rng(0)
    sim_s = draw_s = math.inf
    for _ in range(3):                  # each the best of three, taken in turn (a shared machine)
        t0 = time.perf_counter()
        simulate(cfg, runs=runs, duration_s=steps * 0.05, keep_runs=1)
        sim_s = min(sim_s, time.perf_counter() - t0)
        t0 = time.perf_counter()
        for _ in range(steps):
            rng.standard_normal((runs, 25))
        draw_s = min(draw_s, time.perf_counter() - t0)
    return {'batched_run_steps_per_s': runs * steps / sim_s, 'draw_only_run_steps_per_s': runs * steps / draw_s,
            'batched_cost_over_draw': sim_s / draw_s}


def _per_case(cs: CampaignSpec, args: argparse.Namespace) -> dict:
    """The campaign's cases through :func:`run_chunk` (chunk by chunk) and one by one (:func:`run_case`)."""
    run_chunk(cs, range(min(5, args.cases)))                                         # warm-up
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


def _warm_worker(cs: CampaignSpec) -> float:
    """In a worker: run one short case (the imports, scipy's first calls), then its peak RSS [MB]."""
    run_chunk(cs, [0])
    return peak_rss_mb()


def _campaign_s(cs: CampaignSpec, workers: int, chunk: int) -> tuple[float, float, list[float]]:
    from insar_metrology.campaign.run import run_campaign, start_client

    t0 = time.perf_counter()
    client, cluster = start_client(workers=workers)
    start_s = time.perf_counter() - t0
    try:
        client.run(_warm_worker, cs)        # imports and first-call caches: start-up, not overhead
        start_s = time.perf_counter() - t0
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            res = run_campaign(cs, Path(d) / 'a', chunk_size=chunk, client=client)
            wall = time.perf_counter() - t0
        assert res.ok + res.failed == cs.config.cases
        rss = sorted(client.run(peak_rss_mb).values())
    finally:
        client.close()
        cluster.close()
    return wall, start_s, rss


def bench_campaign(args: argparse.Namespace) -> int:
    """Print the figures of the module docstring (``--json``: one object)."""
    out = _batched(args.runs, args.steps)
    cs = bench_spec(args.cases, args.steps, args.chunk)
    out.update(_per_case(cs, args))
    direct = out['direct_s']
    out['campaign_case_over_batched'] = out['campaign_case_run_steps_per_s'] / out['batched_run_steps_per_s']
    out['per_case_calls_over_batched'] = out['per_case_calls_run_steps_per_s'] / out['batched_run_steps_per_s']
    one, start1, _ = _campaign_s(cs, 1, args.chunk)
    two, start2, _ = _campaign_s(cs, 2, args.chunk)
    out.update({'cases': args.cases, 'steps': args.steps, 'chunk': args.chunk,
                'one_worker_s': one, 'two_workers_s': two, 'cluster_start_s': [start1, start2],
                'dask_overhead': one / direct - 1.0, 'scaling_1_to_2': one / two})
    rss = {}
    for n in args.memory_cases:
        _, _, r = _campaign_s(bench_spec(n, args.memory_steps, args.chunk), 2, args.chunk)
        rss[str(n)] = r
    out['peak_rss_mb_per_worker'] = rss
    out['memory_steps'] = args.memory_steps
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"batched core simulation: {out['batched_run_steps_per_s'] / 1e6:.3f} M run-steps/s "
          f"({args.runs} runs x {args.steps} steps); drawing its normals alone "
          f"{out['draw_only_run_steps_per_s'] / 1e6:.2f} M run-steps/s; cost ratio {out['batched_cost_over_draw']:.2f}")
    print(f"campaign per case (1 run each), chunks of {args.chunk} as one cross-case batched call: "
          f"{out['campaign_case_run_steps_per_s'] / 1e6:.4f} M run-steps/s = {out['campaign_case_over_batched']:.3f} x batched")
    print(f"  the same cases one core call each ({out['per_case_calls_cases']} cases): "
          f"{out['per_case_calls_run_steps_per_s'] / 1e6:.4f} M run-steps/s = "
          f"{out['per_case_calls_over_batched']:.4f} x batched; cross-case / per-case calls "
          f"{out['cross_case_over_per_case_calls']:.2f}x")
    print(f"dask overhead: {args.cases} cases direct {direct:.2f} s, 1 worker {one:.2f} s "
          f"({100 * out['dask_overhead']:+.1f} %; cluster start {start1:.2f} s apart)")
    print(f"scaling: 2 workers {two:.2f} s, {out['scaling_1_to_2']:.2f}x of 1 worker")
    for n, r in rss.items():
        print(f"peak RSS per worker, {n} cases x {args.memory_steps} steps: " + ', '.join(f'{v:.0f} MB' for v in r))
    return 0


def add_bench_campaign(bench_subparsers: SubParsers) -> None:
    """Register ``bench campaign``."""
    b = bench_subparsers.add_parser('campaign', help='campaign engine: throughput, Dask overhead, scaling, memory')
    b.add_argument('--runs', type=int, default=1000, help='runs of the batched core call')
    b.add_argument('--steps', type=int, default=200, help='steps per run / case')
    b.add_argument('--cases', type=int, default=200, help='cases of the overhead and scaling runs')
    b.add_argument('--chunk', type=int, default=100, help='cases per task')
    b.add_argument('--memory-cases', type=lambda s: [int(x) for x in s.split(',')], default=[1000, 10000],
                   help='campaign sizes for the peak RSS (comma-separated)')
    b.add_argument('--memory-steps', type=int, default=20, help='steps per case of the memory runs')
    b.add_argument('--json', action='store_true')
    b.set_defaults(func=_bench)


def _bench(args: argparse.Namespace) -> int:
    from insar_metrology.campaign.cli import _need_extra

    _need_extra()
    return bench_campaign(args)
