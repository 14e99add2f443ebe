"""
The budget Monte Carlo as a campaign (issue #15 item 7): ``budget montecarlo --workers N`` /
``--scheduler ADDR`` runs the seeded blocks of :mod:`insar_metrology.budget.blocks` on
dask.distributed, on the campaign's cluster (:func:`.run.start_client`: a :class:`LocalCluster` of
``workers`` one-thread processes, or the cluster at ``scheduler``).

A task is a run of consecutive blocks (``task_blocks``) returning their moments (a few floats per
block); at most ``in_flight_per_thread`` tasks per worker thread are queued, so neither the
workers, the scheduler nor the client hold more than a fixed amount whatever ``samples`` is.  The
client merges the blocks strictly in block order (:class:`.blocks.BlockMerger`), so the result is
the in-process :func:`.blocks.run_blocked_montecarlo`'s, bit for bit, for any number of workers and
any ``task_blocks``.  A lost worker's task is re-run elsewhere (``retries``) with the same result.
"""

from __future__ import annotations

import math
import os
import resource
import socket
import time
import uuid
from dataclasses import dataclass, field

import numpy as np
from dask.distributed import Client, as_completed

from insar_metrology.budget.blocks import (DEFAULT_BLOCKED, BlockedInputs, BlockMerger, BlockPlan,
                                           SampleProgress, montecarlo_blocks)
from insar_metrology.budget.montecarlo import MonteCarloResult
from insar_metrology.campaign.run import campaign_client, tune_malloc

__all__ = ['BlockedRun', 'tune_malloc', 'peak_rss_mb', 'worker_peak_rss_mb', 'run_budget_campaign']

#: Retries of a task whose worker died (its result does not depend on where it runs).
TASK_RETRIES = 3


@dataclass
class BlockedRun:
    """A distributed budget Monte Carlo: the result and how it ran."""

    result: MonteCarloResult
    plan: BlockPlan
    task_blocks: int
    tasks: int
    workers: int                                   # worker processes of the cluster
    used_by: dict[str, int] = field(default_factory=dict)           # worker (host:pid) -> blocks
    worker_peak_rss_mb: dict[str, float] = field(default_factory=dict)
    scheduler: str | None = None
    worker_cpu_s: dict[str, float] = field(default_factory=dict)     # user + system CPU time in the run

    @property
    def samples_per_s(self) -> float:
        return self.result.samples / self.result.wall_s if self.result.wall_s > 0 else math.inf

    def summary(self) -> dict:
        """A JSON-ready mapping of how it ran (the figures are in ``result.summary()``)."""
        return dict(engine='dask', scheduler=self.scheduler or 'local', workers=self.workers,
                    block=self.plan.block, blocks=self.plan.blocks, task_blocks=self.task_blocks,
                    tasks=self.tasks, samples_per_s=self.samples_per_s, used_by=dict(self.used_by),
                    worker_peak_rss_mb=dict(self.worker_peak_rss_mb), worker_cpu_s=dict(self.worker_cpu_s),
                    samples_per_cpu_s=self.result.samples / max(sum(self.worker_cpu_s.values()), 1e-9))


def peak_rss_mb() -> float:
    """This process's peak resident set size [MB] (``ru_maxrss``, kB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _whoami() -> str:
    return f'{socket.gethostname()}:{os.getpid()}'


def _who_rss() -> tuple[str, float]:
    return _whoami(), peak_rss_mb()


def _who_cpu() -> tuple[str, float]:
    t = os.times()
    return _whoami(), t.user + t.system


def _worker_cpu_s(client: Client) -> dict[str, float]:
    return dict(client.run(_who_cpu).values())


def worker_peak_rss_mb(client: Client) -> dict[str, float]:
    """The peak RSS [MB] of every worker process of ``client``'s cluster, by ``host:pid``."""
    return dict(client.run(_who_rss).values())


def _task(inp: BlockedInputs, plan: BlockPlan, first: int, count: int) -> tuple[int, np.ndarray, str]:
    """One task on a worker: the moments of its blocks, and who computed them."""
    return first, montecarlo_blocks(inp, plan, first, count), _whoami()


def _gather(client: Client, inp_f: object, plan: BlockPlan, parts: list[tuple[int, int]], window: int,
            merger: BlockMerger, used_by: dict[str, int], progress: SampleProgress | None) -> None:
    """Submit ``parts`` keeping ``window`` in flight; merge each result as it comes (in block order)."""
    todo = iter(parts)
    run_id = uuid.uuid4().hex[:12]

    def submit(part: tuple[int, int]):
        return client.submit(_task, inp_f, plan, part[0], part[1], pure=False, retries=TASK_RETRIES,
                             key=f'budget-mc-{run_id}-{part[0]}')

    first = [submit(p) for _, p in zip(range(window), todo)]
    queue = as_completed(first)
    computed = 0
    try:
        for fut in queue:
            start, rows, who = fut.result()
            fut.release()
            merger.add(start, rows)
            used_by[who] = used_by.get(who, 0) + rows.shape[0]
            computed += int(rows[:, 0].sum())
            nxt = next(todo, None)
            if nxt is not None:
                queue.add(submit(nxt))
            if progress is not None:
                progress(computed, plan.samples)
    except BaseException:
        client.cancel(list(queue.futures))
        raise


def run_budget_campaign(inp: BlockedInputs, plan: BlockPlan, *, confidence: float = 1.6,
                        workers: int | None = None, scheduler: str | None = None,
                        task_blocks: int = DEFAULT_BLOCKED.task_blocks, client: Client | None = None,
                        progress: SampleProgress | None = None) -> BlockedRun:
    """
    The blocked budget Monte Carlo of ``inp`` on Dask; see the module docstring.

    :param client: an existing client (then ``workers`` / ``scheduler`` are unused and it stays open).
    """
    if task_blocks < 1:
        raise ValueError(f'task_blocks must be >= 1, got {task_blocks}')
    with campaign_client(workers, scheduler, client) as client:
        t0 = time.perf_counter()
        if progress is not None:
            progress.t0 = t0                     # the rate of the work, not of the cluster start
        info = client.scheduler_info()['workers']
        threads = sum(w.get('nthreads', 1) for w in info.values()) or 1
        inp_f = client.scatter(inp, broadcast=True, hash=False)
        merger, used_by, cpu0 = BlockMerger(plan), {}, _worker_cpu_s(client)
        parts = plan.tasks(task_blocks)
        _gather(client, inp_f, plan, parts, threads * DEFAULT_BLOCKED.in_flight_per_thread, merger, used_by,
                progress)
        res = merger.result(confidence, inp.seed, time.perf_counter() - t0)
        cpu = {k: v - cpu0.get(k, 0.0) for k, v in _worker_cpu_s(client).items()}
        return BlockedRun(res, plan, task_blocks, len(parts), len(info), used_by, worker_peak_rss_mb(client),
                          scheduler, cpu)
