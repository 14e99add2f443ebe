"""
``budget montecarlo`` on the block engine (issue #15 item 7): the options ``--workers``,
``--scheduler``, ``--block``, ``--task-blocks``, and the run.  With ``--workers`` or ``--scheduler``
the seeded blocks (:mod:`insar_metrology.budget.blocks`) run on Dask
(:mod:`insar_metrology.campaign.budget_mc`); with ``--block`` or ``--task-blocks`` alone they run in
this process, with the same result bit for bit; with none of them the run is the in-process
:func:`.montecarlo.run_rule_montecarlo` as before (one stream, ``--chunk``).
"""

from __future__ import annotations

import argparse
import time
from typing import Any, Callable

from insar_metrology.budget.allocation import Allocation
from insar_metrology.budget.blocks import DEFAULT_BLOCKED, config_bounds
from insar_metrology.budget.chain import Chain
from insar_metrology.budget.montecarlo import MonteCarloResult
from insar_metrology.core.configtools import ConfigError

__all__ = ['sample_count', 'add_blocked_options', 'uses_blocks', 'check_blocked', 'run_engine', 'engine_line']

#: Samples kept for the histograms of ``--plot``.
PLOT_KEEP = 1_000_000


def sample_count(text: str) -> int:
    """An argparse type: a whole number, also written as a float literal (``1e9``, ``2.5e6``)."""
    try:
        return int(text)
    except ValueError:
        pass
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'expected a whole number, got {text!r}') from None
    if not value.is_integer():
        raise argparse.ArgumentTypeError(f'expected a whole number, got {text!r}')
    return int(value)


def add_blocked_options(p: argparse.ArgumentParser) -> None:
    """The block engine's options on the ``montecarlo`` parser."""
    lo, hi = config_bounds('block')
    p.add_argument('--workers', type=int, default=None, metavar='N',
                   help='run the seeded blocks on a local Dask cluster of N worker processes')
    p.add_argument('--scheduler', metavar='ADDRESS', default=None,
                   help='run the seeded blocks on an existing Dask cluster, tcp://host:8786')
    p.add_argument('--block', type=sample_count, default=None, metavar='B',
                   help=f'samples per seeded block, {lo}..{hi} (default {DEFAULT_BLOCKED.block}; part of the '
                        'result; alone: the block engine in this process, equal to the Dask result)')
    p.add_argument('--task-blocks', type=int, default=None, metavar='K',
                   help=f'blocks per Dask task (default {DEFAULT_BLOCKED.task_blocks}; does not change the result)')


def uses_blocks(args: argparse.Namespace) -> bool:
    """Whether the run goes through the block engine."""
    return any(getattr(args, k) is not None for k in ('workers', 'scheduler', 'block', 'task_blocks'))


def check_blocked(args: argparse.Namespace) -> str | None:
    """The first error of the block engine's options, or None."""
    lo, hi = config_bounds('block')
    tlo, thi = config_bounds('task_blocks')
    if args.workers is not None and args.workers < 1:
        return f'--workers: must be >= 1, got {args.workers}'
    if args.workers is not None and args.scheduler:
        return '--workers: not with --scheduler (the cluster at --scheduler has its own workers)'
    if args.block is not None and not lo <= args.block <= hi:
        return f'--block: must be in [{lo}, {hi}], got {args.block}'
    if args.task_blocks is not None and not tlo <= args.task_blocks <= thi:
        return f'--task-blocks: must be in [{tlo}, {thi}], got {args.task_blocks}'
    if uses_blocks(args) and args.seed < 0:
        return f'--seed: must be >= 0 with the block engine, got {args.seed}'
    return None


def run_engine(args: argparse.Namespace, chain: Chain, alloc: Allocation,
               legacy: Callable[[], MonteCarloResult]) -> tuple[MonteCarloResult, dict[str, Any] | None]:
    """The run of ``args``: ``legacy()`` without the block options, else the block engine (and how it ran)."""
    if not uses_blocks(args):
        return legacy(), None
    from insar_metrology.budget.blocks import BlockPlan, SampleProgress, blocked_inputs, kept_samples

    inp = blocked_inputs(chain, alloc, args.rule, args.seed)
    plan = BlockPlan(args.samples, args.block or DEFAULT_BLOCKED.block)
    progress = SampleProgress(plan.samples, as_json=args.json)
    if args.workers is not None or args.scheduler:
        from insar_metrology.campaign.cli import _need_extra

        _need_extra()
        from insar_metrology.campaign.budget_mc import run_budget_campaign

        try:
            run = run_budget_campaign(inp, plan, confidence=args.confidence, workers=args.workers,
                                      scheduler=args.scheduler, progress=progress,
                                      task_blocks=args.task_blocks or DEFAULT_BLOCKED.task_blocks)
        except OSError as err:                # no scheduler at that address
            raise ConfigError(f'--scheduler {args.scheduler}: {err}') from None
        res, engine = run.result, run.summary()
    else:
        from insar_metrology.budget.blocks import run_blocked_montecarlo

        cpu0 = time.process_time()
        res = run_blocked_montecarlo(inp, plan, confidence=args.confidence, progress=progress)
        engine = dict(engine='in-process', block=plan.block, blocks=plan.blocks,
                      samples_per_s=res.samples / res.wall_s if res.wall_s > 0 else None,
                      samples_per_cpu_s=res.samples / max(time.process_time() - cpu0, 1e-9))
    if args.plot:
        res.kept_length_m, res.kept_angle_rad = kept_samples(inp, plan, min(args.samples, PLOT_KEEP))
    return res, engine


def engine_line(engine: dict[str, Any]) -> str:
    """One line on how the block engine ran."""
    rate = engine.get('samples_per_s') or 0.0
    text = (f'  block engine ({engine["engine"]}): {engine["blocks"]} blocks of {engine["block"]}, '
            f'{rate:.3g} samples/s ({engine["samples_per_cpu_s"]:.3g} per CPU second)')
    if engine['engine'] == 'dask':
        rss = engine['worker_peak_rss_mb'].values()
        text += (f'; {engine["workers"]} workers ({engine["scheduler"]}), {engine["tasks"]} tasks of '
                 f'{engine["task_blocks"]} blocks, {len(engine["used_by"])} workers used, peak RSS per worker '
                 f'{max(rss, default=float("nan")):.0f} MB')
    return text

