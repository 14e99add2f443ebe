"""
The budget Monte Carlo in seeded blocks (issue #15 item 7): the unit of work of ``budget montecarlo
--workers N / --scheduler ADDR / --block B``, whether it runs in this process or on Dask
(:mod:`insar_metrology.campaign.budget_mc`).

The ``samples`` of a run are cut into ``ceil(samples / block)`` consecutive blocks of ``block``
samples (the last one shorter).  Block ``b`` draws from its own stream,
``SeedSequence(seed, spawn_key=(0, b))`` (= ``SeedSequence(seed).spawn(1)[0].spawn(b + 1)[b]``, as
the campaign spawns its cases, :func:`insar_metrology.campaign.spec.case_seeds`; key ``(1,)`` is the
rule's systematic offset, :func:`.montecarlo.systematic_offset`, so the two never share a stream),
in sub-chunks of :data:`INNER_CHUNK` samples, and reduces to its moments: ``(n, mean, M2)`` of the
length and the angle errors.  The run's moments are the blocks' merged in block order
(:meth:`._Moments.combine`, Chan et al.), so the result depends on ``(seed, samples, block)`` only:
not on how blocks are grouped into tasks, how many workers run them, or in which order they finish
(bit for bit, on machines that compute the chain alike).  A worker holds one sub-chunk at a time:
its memory does not grow with ``samples`` or ``block``.

The result is a :class:`.montecarlo.MonteCarloResult` (means and ``ddof=1`` standard deviations, so
the same ``k``-sigma figures); it is statistically, not numerically, equal to
:func:`.montecarlo.run_montecarlo` of the same seed, whose one stream is consumed differently.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, fields
from typing import IO

import numpy as np

from insar_metrology.budget.allocation import DEFAULT_RULE, Allocation, error_inputs
from insar_metrology.budget.chain import Chain
from insar_metrology.budget.geometry import N_DOF
from insar_metrology.budget.montecarlo import (DEFAULT_CHUNK, MonteCarloResult, _Moments, draw_standard_normals,
                                               make_rng, systematic_offset)
from insar_metrology.core.configtools import spec

__all__ = ['BlockedConfig', 'DEFAULT_BLOCKED', 'INNER_CHUNK', 'MOMENT_COLUMNS', 'BlockPlan', 'BlockedInputs',
           'config_bounds', 'block_seed', 'blocked_inputs', 'montecarlo_blocks', 'BlockMerger', 'kept_samples',
           'SampleProgress', 'run_blocked_montecarlo']

#: Samples per sub-chunk inside a block (memory bound; part of the result's identity).
INNER_CHUNK = DEFAULT_CHUNK
#: The columns of :func:`montecarlo_blocks`' rows.
MOMENT_COLUMNS = ('n', 'length_mean_m', 'length_m2', 'angle_mean_rad', 'angle_m2')


@dataclass(frozen=True)
class BlockedConfig:
    """The block engine's settings (defaults here only; the CLI options and the driver read them)."""

    block: int = spec(1 << 19, range=(256, 1 << 20), doc='samples per seeded block (part of the result)')
    task_blocks: int = spec(4, range=(1, 1 << 16), doc='blocks per Dask task (does not change the result)')
    in_flight_per_thread: int = spec(4, range=(1, 1024), doc='Dask tasks queued per worker thread')
    progress_every_s: float = spec(2.0, unit='s', range=(0.0, 3600.0), doc='progress line period (not a tty)')
    worker_mmap_threshold: int = spec(16 << 20, unit='B', range=(0, 32 << 20),
                                      doc="glibc mmap threshold set on the Dask workers by budget montecarlo "
                                          "and campaign run (0: leave them); Dask's MALLOC_TRIM_THRESHOLD_ "
                                          "otherwise unmaps every temporary")


DEFAULT_BLOCKED = BlockedConfig()


def config_bounds(name: str) -> tuple[int, int]:
    """The ``range`` of the :class:`BlockedConfig` field ``name`` (for the CLI's messages)."""
    return next(f.metadata['range'] for f in fields(BlockedConfig) if f.name == name)


@dataclass(frozen=True)
class BlockPlan:
    """How ``samples`` split into blocks of ``block``."""

    samples: int
    block: int

    def __post_init__(self) -> None:
        if self.samples < 2:
            raise ValueError(f'samples must be >= 2, got {self.samples}')
        if self.block < 1:
            raise ValueError(f'block must be >= 1, got {self.block}')

    @property
    def blocks(self) -> int:
        return -(-self.samples // self.block)

    def size(self, b: int) -> int:
        """Samples of block ``b``."""
        return min(self.block, self.samples - b * self.block)

    def tasks(self, task_blocks: int) -> list[tuple[int, int]]:
        """``(first block, count)`` of consecutive groups of at most ``task_blocks`` blocks."""
        return [(f, min(task_blocks, self.blocks - f)) for f in range(0, self.blocks, task_blocks)]


@dataclass(frozen=True)
class BlockedInputs:
    """What a block needs: the chain, the per-sample 1-sigma (42,) and the run's offset (42,) or None."""

    chain: Chain
    sigma_si: np.ndarray
    offset_si: np.ndarray | None
    seed: int


def blocked_inputs(chain: Chain, alloc: Allocation, rule: str = DEFAULT_RULE, seed: int = 0) -> BlockedInputs:
    """The inputs of ``alloc`` under ``rule``, the systematic offset drawn as :func:`run_rule_montecarlo` does."""
    inputs = error_inputs(alloc, rule)
    return BlockedInputs(chain, np.asarray(inputs.sigma_si, float), systematic_offset(inputs, seed), int(seed))


def block_seed(seed: int, b: int) -> np.random.SeedSequence:
    """The seed of block ``b``: ``SeedSequence(seed, spawn_key=(0, b))``."""
    return np.random.SeedSequence(int(seed), spawn_key=(0, int(b)))


def _block_errors(inp: BlockedInputs, b: int, n: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """The (dL, dJ) of block ``b`` (``n`` samples), one sub-chunk of :data:`INNER_CHUNK` at a time."""
    rng = make_rng(block_seed(inp.seed, b))
    sigma = inp.sigma_si.reshape(N_DOF, 1)
    offset = None if inp.offset_si is None else inp.offset_si.reshape(N_DOF, 1)
    buf = np.empty((N_DOF, min(INNER_CHUNK, n)))
    done = 0
    while done < n:
        m = min(INNER_CHUNK, n - done)
        dx = draw_standard_normals(rng, m, buf)
        dx *= sigma
        if offset is not None:
            dx += offset
        yield inp.chain.output_errors(dx)
        done += m


def montecarlo_blocks(inp: BlockedInputs, plan: BlockPlan, first: int, count: int) -> np.ndarray:
    """The moments of blocks ``first .. first + count - 1``: shape (count, 5), :data:`MOMENT_COLUMNS`."""
    if first < 0 or count < 1 or first + count > plan.blocks:
        raise ValueError(f'blocks {first}..{first + count - 1} outside 0..{plan.blocks - 1}')
    out = np.empty((count, len(MOMENT_COLUMNS)))
    for i, b in enumerate(range(first, first + count)):
        ml, mj = _Moments(), _Moments()
        for dl, dj in _block_errors(inp, b, plan.size(b)):
            ml.add(dl)
            mj.add(dj)
        out[i] = (ml.n, ml.mean, ml.m2, mj.mean, mj.m2)
    return out


class BlockMerger:
    """Merges block moments strictly in block order; parts may arrive in any order (held until due)."""

    def __init__(self, plan: BlockPlan) -> None:
        self.plan = plan
        self.length, self.angle = _Moments(), _Moments()
        self.next_block = 0
        self._pending: dict[int, np.ndarray] = {}

    def add(self, first: int, rows: np.ndarray) -> None:
        """The moments ``rows`` of blocks ``first ..``; merges every part that is now in order."""
        self._pending[int(first)] = np.asarray(rows, float)
        while self.next_block in self._pending:
            part = self._pending.pop(self.next_block)
            for n, mean_l, m2_l, mean_j, m2_j in part:
                self.length.combine(int(n), float(mean_l), float(m2_l))
                self.angle.combine(int(n), float(mean_j), float(m2_j))
            self.next_block += part.shape[0]

    @property
    def samples_done(self) -> int:
        """Samples merged so far."""
        return self.length.n

    def result(self, confidence: float, seed: int, wall_s: float) -> MonteCarloResult:
        """The run's summary; every block must have been merged."""
        if self.next_block != self.plan.blocks or self._pending:
            raise ValueError(f'merged {self.next_block} of {self.plan.blocks} blocks')
        ml, mj = self.length, self.angle
        return MonteCarloResult(ml.n, confidence, seed, ml.mean, mj.mean, ml.std, mj.std, wall_s)


def kept_samples(inp: BlockedInputs, plan: BlockPlan, keep: int) -> tuple[np.ndarray, np.ndarray]:
    """The first ``keep`` samples (dL, dJ) of the blocked run, recomputed here (for histograms)."""
    ls, js = [], []
    got, b = 0, 0
    while got < min(keep, plan.samples):
        for dl, dj in _block_errors(inp, b, plan.size(b)):
            take = min(keep - got, dl.size)
            ls.append(dl[:take].copy())
            js.append(dj[:take].copy())
            got += take
            if got >= keep:
                break
        b += 1
    return np.concatenate(ls), np.concatenate(js)


def run_blocked_montecarlo(inp: BlockedInputs, plan: BlockPlan, *, confidence: float = 1.6,
                           progress: Callable[[int, int], None] | None = None) -> MonteCarloResult:
    """The blocked run in this process, block after block: equal bit for bit to the Dask driver's."""
    t0 = time.perf_counter()
    merger = BlockMerger(plan)
    for b in range(plan.blocks):
        merger.add(b, montecarlo_blocks(inp, plan, b, 1))
        if progress is not None:
            progress(merger.samples_done, plan.samples)
    return merger.result(confidence, inp.seed, time.perf_counter() - t0)


class SampleProgress:
    """Samples done / total, the rate and the ETA on one line of ``stream`` (``as_json``: JSON lines)."""

    def __init__(self, total: int, as_json: bool = False, stream: IO[str] | None = None,
                 every_s: float = DEFAULT_BLOCKED.progress_every_s) -> None:
        self.total, self.as_json = total, as_json
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, 'isatty', lambda: False)())
        self.every_s = 0.0 if self.tty else every_s
        self.t0 = time.perf_counter()
        self.last = -math.inf

    def __call__(self, done: int, total: int, final: bool = False) -> None:
        """Report ``done`` of ``total`` samples (printed at most every ``every_s``, and when final)."""
        now = time.perf_counter()
        final = final or done >= total
        if not final and now - self.last < self.every_s:
            return
        self.last = now
        rate = done / max(now - self.t0, 1e-9)
        eta = (total - done) / rate if rate > 0 else math.inf
        if self.as_json:
            rec = {'budget': 'montecarlo', 'done': done, 'total': total, 'rate_samples_per_s': rate,
                   'eta_s': eta if math.isfinite(eta) else None}
            print(json.dumps(rec), file=self.stream, flush=True)
            return
        line = (f'[budget] montecarlo: {done}/{total} samples ({100 * done / total:.1f} %), '
                f'{rate:.3g} samples/s, ETA {eta:.0f} s')
        end = '\n' if final or not self.tty else ''
        print(('\r' if self.tty else '') + line, end=end, file=self.stream, flush=True)
