"""
``campaign run``: the cases of a spec in chunks on dask.distributed, archived as they finish.

Without a scheduler address a :class:`LocalCluster` of ``workers`` processes (one thread each,
BLAS pinned to one thread) is started on this machine; with one (``tcp://host:8786``) the same
chunks go to that cluster (whose workers need this package installed).  A chunk is one task:
:func:`insar_metrology.campaign.case.run_chunk`, returning rows; the client writes each finished
chunk as one archive part, so a worker needs no shared file system.  A killed worker's tasks are
re-run by the scheduler (``retries``), and a case's result is the same wherever it runs.  On
SIGINT the tasks are cancelled and what is archived stays: the same command resumes.  After the
cases, the retained ones (spec ``retain``) are re-run with their time series, which are checked
equal to their archived metrics and written to ``series/``.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Iterator

import numpy as np
from dask.distributed import Client, LocalCluster, as_completed

from insar_metrology.budget.blocks import DEFAULT_BLOCKED
from insar_metrology.campaign.archive import (SERIES, add_hosts, open_archive, read_cases, rows_table,
                                              write_part, write_series)
from insar_metrology.campaign.case import run_chunk
from insar_metrology.campaign.spec import METRICS, CampaignSpec
from insar_metrology.core.configtools import ConfigError

__all__ = ['WORKER_ENV', 'CampaignOutcome', 'Progress', 'chunks', 'start_client', 'tune_malloc', 'campaign_client',
           'run_campaign',
           'select_retained']

#: Environment of the local workers: one BLAS thread per worker process.
WORKER_ENV = {'OPENBLAS_NUM_THREADS': '1', 'OMP_NUM_THREADS': '1', 'MKL_NUM_THREADS': '1'}
#: glibc's mallopt parameters (malloc.h).
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3


@dataclass
class CampaignOutcome:
    """What a ``campaign run`` did."""

    out: str
    total: int
    resumed: int = 0               # cases already archived when it started
    ok: int = 0
    failed: int = 0
    lost: int = 0                  # cases of tasks that failed (not archived; a resume re-runs them)
    interrupted: bool = False
    retained: list = field(default_factory=list)
    wall_s: float = 0.0

    def as_dict(self) -> dict:
        """A JSON-ready mapping."""
        return dict(self.__dict__)


class Progress:
    """Cases done / failed / total, the rate and the ETA, on one line (``as_json``: JSON lines)."""

    def __init__(self, name: str, total: int, already: int, as_json: bool = False,
                 stream: IO[str] | None = None, every_s: float = 2.0) -> None:
        self.name, self.total, self.already, self.as_json = name, total, already, as_json
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, 'isatty', lambda: False)())
        self.every_s = 0.0 if self.tty else every_s
        self.t0 = time.perf_counter()
        self.last = -math.inf

    def update(self, ok: int, failed: int, final: bool = False) -> None:
        """Report ``ok`` + ``failed`` cases finished in this run (printed at most every ``every_s``)."""
        now = time.perf_counter()
        if not final and now - self.last < self.every_s:
            return
        self.last = now
        ran = ok + failed
        rate = ran / max(now - self.t0, 1e-9)
        left = self.total - self.already - ran
        eta = left / rate if rate > 0 else math.inf
        done = self.already + ran
        if self.as_json:
            rec = {'campaign': self.name, 'done': done, 'failed': failed, 'total': self.total,
                   'rate_cases_per_s': rate, 'eta_s': eta if math.isfinite(eta) else None}
            print(json.dumps(rec), file=self.stream, flush=True)
            return
        line = (f'[campaign] {self.name}: {done}/{self.total} done, {failed} failed, '
                f'{rate:.2f} cases/s, ETA {eta:.0f} s')
        end = '\n' if final or not self.tty else ''
        print(('\r' if self.tty else '') + line, end=end, file=self.stream, flush=True)


def chunks(indices: list[int], size: int) -> list[list[int]]:
    """``indices`` in consecutive chunks of at most ``size``."""
    return [indices[i:i + size] for i in range(0, len(indices), size)]


def start_client(workers: int | None = None, scheduler: str | None = None) -> tuple[Client, LocalCluster | None]:
    """A client of the cluster at ``scheduler``, or of a new local cluster of ``workers`` processes."""
    if scheduler:
        return Client(scheduler), None
    cluster = LocalCluster(n_workers=workers or 1, threads_per_worker=1, processes=True,
                           dashboard_address=':0', silence_logs=logging.ERROR, env=dict(WORKER_ENV))
    return Client(cluster), cluster


def tune_malloc(mmap_threshold: int) -> bool:
    """
    On a worker (glibc): keep arrays below ``mmap_threshold`` bytes on the heap, trimmed above twice
    that.  Dask's nanny starts workers with ``MALLOC_TRIM_THRESHOLD_=65536``, which fixes glibc's mmap
    threshold at 128 kB: every numpy temporary of a sub-chunk is then mapped and unmapped, and the
    page faults cost about twice the chain's own time.  Returns whether it was set.
    """
    try:
        libc = ctypes.CDLL('libc.so.6')
    except OSError:
        return False
    return bool(libc.mallopt(M_MMAP_THRESHOLD, int(mmap_threshold))) and \
        bool(libc.mallopt(M_TRIM_THRESHOLD, 2 * int(mmap_threshold)))


@contextlib.contextmanager
def campaign_client(workers: int | None = None, scheduler: str | None = None,
                    client: Client | None = None) -> Iterator[Client]:
    """
    The client both engines (``campaign run``, ``budget montecarlo``) work through: ``client`` as
    given (left open), else :func:`start_client` (closed, with its cluster, at the end); its
    workers' malloc tuned (:func:`tune_malloc`, ``budget.blocks.BlockedConfig.worker_mmap_threshold``).
    """
    own = client is None
    cluster = None
    if own:
        client, cluster = start_client(workers, scheduler)
    try:
        if DEFAULT_BLOCKED.worker_mmap_threshold:      # measured: x1.5 the worker's CPU per case without
            client.run(tune_malloc, DEFAULT_BLOCKED.worker_mmap_threshold)
        yield client
    finally:
        if own:
            client.close()
            if cluster is not None:
                cluster.close()


def _submit(client: Client, cs: CampaignSpec, parts: list[list[int]], series: bool) -> list:
    tag = 'series' if series else 'cases'
    return [client.submit(run_chunk, cs, idx, series, key=f'campaign-{cs.digest()[:12]}-{tag}-{idx[0]}',
                          pure=False, retries=3) for idx in parts]


def _run_cases(client: Client, cs: CampaignSpec, out: Path, todo: list[int], size: int,
               res: CampaignOutcome, progress: Progress | None) -> set[str]:
    hosts: set[str] = set()
    parts = chunks(todo, size)
    futures = _submit(client, cs, parts, False)
    of = {f.key: idx for f, idx in zip(futures, parts)}
    try:
        for fut in as_completed(futures):
            try:
                rows = fut.result()
            except Exception as err:              # noqa: BLE001 - infrastructure failure of one task
                res.lost += len(of[fut.key])
                print(f'[campaign] task {fut.key} failed: {type(err).__name__}: {err}', file=sys.stderr)
                continue
            write_part(out, rows_table(cs, rows, host=''))
            hosts.update(r['host'] for r in rows)
            res.ok += sum(r['status'] == 'ok' for r in rows)
            res.failed += sum(r['status'] != 'ok' for r in rows)
            if progress is not None:
                progress.update(res.ok, res.failed)
    except KeyboardInterrupt:
        res.interrupted = True
        client.cancel(futures)
    return hosts


def select_retained(cs: CampaignSpec, table: Any) -> list[int]:
    """The cases whose time series are kept: by index, the worst ``k`` of a metric, a metric's percentiles."""
    r = cs.config.retain
    keep = set(r.indices)
    ok = np.asarray(table.column('status').to_pylist()) == 'ok'
    idx = np.asarray(table.column('index').to_pylist())[ok]
    if r.worst.k and idx.size:
        v = np.asarray(table.column(f'metric.{r.worst.metric}').to_pylist(), float)[ok]
        order = np.lexsort((idx, -v))               # largest first, ties by index
        keep.update(int(i) for i in idx[order[:r.worst.k]])
    if r.percentile.q and idx.size:
        v = np.asarray(table.column(f'metric.{r.percentile.metric}').to_pylist(), float)[ok]
        for q in r.percentile.q:
            p = np.percentile(v, q)
            keep.add(int(idx[np.lexsort((idx, np.abs(v - p)))[0]]))
    return sorted(keep)


def _retain(client: Client, cs: CampaignSpec, out: Path, res: CampaignOutcome) -> None:
    r = cs.config.retain
    if not (r.indices or r.worst.k or r.percentile.q):       # nothing retained: the archive is not read back
        res.retained = []
        return
    table = read_cases(out)
    keep = select_retained(cs, table)
    todo = [i for i in keep if not (out / SERIES / f'case-{i:09d}.parquet').exists()]
    archived = {int(i): row for i, row in zip(table.column('index').to_pylist(), table.to_pylist())}
    for fut in as_completed(_submit(client, cs, chunks(todo, 1), True)):
        for row in fut.result():
            ref = archived[row['index']]
            same = all(np.float64(row['metrics'][k]).tobytes() == np.float64(ref[f'metric.{k}']).tobytes()
                       for k in METRICS)
            if not same:
                raise ConfigError(f'{out}: case {row["index"]}: its re-run differs from its archived '
                                  'metrics (non-deterministic environment?)')
            if row.get('series') is not None:
                write_series(out, row['index'], row['series'])
    res.retained = keep


def run_campaign(cs: CampaignSpec, out: str | Path, workers: int | None = None, scheduler: str | None = None,
                 chunk_size: int | None = None, client: Client | None = None,
                 progress: Progress | None = None) -> CampaignOutcome:
    """
    Run (or resume) the campaign ``cs`` into the archive ``out``; see the module docstring.

    :param client: an existing client (then ``workers``/``scheduler`` are unused and it stays open).
    :param chunk_size: cases per task (default: the spec's).
    """
    t0 = time.perf_counter()
    out = Path(out)
    done = open_archive(out, cs)
    todo = [i for i in range(cs.config.cases) if i not in done]
    res = CampaignOutcome(out=str(out), total=cs.config.cases, resumed=len(done))
    size = chunk_size or cs.config.chunk_size
    if size < 1:
        raise ConfigError(f'--chunk-size: must be >= 1, got {size}')
    try:
        with campaign_client(workers, scheduler, client) as client:
            hosts = _run_cases(client, cs, out, todo, size, res, progress)
            if progress is not None:
                progress.update(res.ok, res.failed, final=True)
            if not res.interrupted and not res.lost:
                _retain(client, cs, out, res)
            add_hosts(out, hosts)
    except KeyboardInterrupt:
        res.interrupted = True
    res.wall_s = time.perf_counter() - t0
    return res
