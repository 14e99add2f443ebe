"""
One case of a campaign, and a chunk of cases: what a worker runs (numpy and the core only).

A case is the base scenario with its dispersions drawn, ``runs_per_case`` noise runs seeded by
the case's own seed.  A chunk's cases run as one numpy-batched core call across cases
(:func:`insar_metrology.core.batch.simulate_cases`, each case with its own model matrices and
random streams), and a case alone (:func:`run_case`, ``campaign rerun``) is that call with one
case, bit for bit the same: its result depends on the master seed and its index only, not on the
chunk, the worker, the order of completion or a retry.  A case that raises, goes non-finite or diverges
(mean NEES above ``divergence_nees_mean``) is a failed row with its reason and seed.
"""

from __future__ import annotations

import math
import socket
import time
import traceback
from typing import Any, Sequence

import numpy as np

from insar_metrology.campaign.spec import METRICS, CampaignSpec, case_draws, case_scenario
from insar_metrology.core.batch import batch_groups, batchable, case_bytes, simulate_cases
from insar_metrology.core.config import ScenarioConfig
from insar_metrology.core.simulation import SimResult, simulate

__all__ = ['flat_metrics', 'run_case', 'run_chunk', 'case_series', 'SERIES_FIELDS']

#: The per-step arrays a retained case stores (per run), from :class:`SimResult`.
SERIES_FIELDS = ('x_true', 'x_filt', 'P_diag')

#: Memory of one cross-case batched call's records [bytes] (a chunk runs as several if need be).
_BATCH_BYTES = 256 << 20


def flat_metrics(m: dict) -> dict[str, float]:
    """The :data:`METRICS` of a core metrics dict, as floats."""
    out = {k: float(m[k]) for k in METRICS if k in m}
    for name, key in (('position_rmse_mm', 'position_rmse_mm_xyz'),
                      ('pointing_rmse_arcsec', 'pointing_rmse_arcsec_xyz')):
        for axis, v in zip('xyz', m[key]):
            out[f'{name}_{axis}'] = float(v)
    for s, v in m['rejected'].items():
        out[f'rejected_{s}'] = float(v)
    return {k: out[k] for k in METRICS}


def _judge(cs: CampaignSpec, row: dict, result: SimResult) -> None:
    """The row's metrics and status from its simulation result."""
    metrics = flat_metrics(result.metrics)
    row['metrics'] = metrics
    bad = [k for k, v in metrics.items() if not math.isfinite(v)]
    limit = cs.config.divergence_nees_mean
    if bad:
        row['status'], row['reason'] = 'failed', f'non-finite metric {bad[0]}'
    elif limit > 0 and metrics['nees_mean'] > limit:
        row['status'] = 'failed'
        row['reason'] = f"diverged: mean NEES {metrics['nees_mean']:.6g} > divergence_nees_mean {limit:g}"


def _fail(row: dict, err: Exception) -> None:
    row['status'] = 'failed'
    last = traceback.extract_tb(err.__traceback__)[-1]
    row['reason'] = f'{type(err).__name__}: {err} (at {last.name}, line {last.lineno})'


def _prepare(cs: CampaignSpec, index: int) -> tuple[dict, ScenarioConfig | None]:
    """Case ``index``'s row (metrics NaN, status ok) and scenario (None: the draws failed it)."""
    seed, params = case_draws(cs, index)
    row: dict[str, Any] = {'index': int(index), 'seed': seed, 'params': params,
                           'metrics': {k: math.nan for k in METRICS}, 'status': 'ok', 'reason': ''}
    try:
        return row, case_scenario(cs, index, seed, params)
    except Exception as err:                        # noqa: BLE001 - a failed case is data
        _fail(row, err)
        return row, None


def _simulate_one(cs: CampaignSpec, row: dict, cfg: ScenarioConfig, records: bool = True) -> SimResult | None:
    try:
        result = simulate(cfg, runs=cs.config.runs_per_case, seed=row['seed'], keep_runs=1, records=records)
    except Exception as err:                        # noqa: BLE001 - a failed case is data
        _fail(row, err)
        return None
    _judge(cs, row, result)
    return result


def run_case(cs: CampaignSpec, index: int) -> tuple[dict, SimResult | None]:
    """
    Case ``index`` alone: its row (``index``, ``seed``, ``params``, ``metrics``, ``status``,
    ``reason``, ``wall_s``) and its simulation result (None if it raised).  Bit for bit the case
    of any chunk (:func:`run_chunk`).
    """
    t0 = time.perf_counter()
    row, cfg = _prepare(cs, index)
    result = None if cfg is None else _simulate_one(cs, row, cfg)
    row['wall_s'] = time.perf_counter() - t0
    return row, result


def _batch_size(cs: CampaignSpec, cfg: ScenarioConfig, records: bool = True) -> int:
    """Cases per batched call: their records within :data:`_BATCH_BYTES` (memory flat in the chunk size)."""
    steps = int(round(cfg.simulation.duration_s / cfg.simulation.dt_s))
    return max(1, _BATCH_BYTES // case_bytes(cs.config.runs_per_case, steps, keep_runs=1, predictions=False,
                                             records=records))


def _simulate_batch(cs: CampaignSpec, rows: list[dict], cfgs: list[ScenarioConfig],
                    records: bool = True) -> list[SimResult | None]:
    """
    Cases of one structure as one batched call (:func:`simulate_cases`): bit for bit each case
    alone.  If the call raises (a case whose filter breaks), each case runs alone instead, so
    the error fails its own case only.  ``records``: every run's series kept (:func:`case_series`
    needs them); False: the metrics only (the same, bit for bit).
    """
    t0 = time.perf_counter()
    try:
        results = simulate_cases(cfgs, cs.config.runs_per_case, [r['seed'] for r in rows], keep_runs=1,
                                 predictions=False, records=records)   # (the smoother's predictions: not used here)
    except Exception:                               # noqa: BLE001 - redo one by one, below
        return [_simulate_one(cs, row, cfg, records) for row, cfg in zip(rows, cfgs)]
    share = (time.perf_counter() - t0) / len(rows)
    for row, result in zip(rows, results):
        _judge(cs, row, result)
        row['wall_s'] = share
    return results


def run_chunk(cs: CampaignSpec, indices: Sequence[int], series: bool = False) -> list[dict]:
    """
    The task of a worker: the cases ``indices`` (rows in that order).  The cases of one
    structure (:func:`insar_metrology.core.batch.batch_groups`: all of them unless a dispersion
    changes the structure) run as one batched core call across cases
    (:func:`insar_metrology.core.batch.simulate_cases`, per-case model matrices), each case bit
    for bit as :func:`run_case` runs it alone; others one by one.  ``series``: each row also
    carries ``series`` (:func:`case_series`, None for a failed case); without it the core keeps
    no per-run series (``records=False``: the metrics only, bit for bit the same).
    """
    host = socket.gethostname()
    t0 = time.perf_counter()
    prepared = [_prepare(cs, i) for i in indices]
    share = (time.perf_counter() - t0) / max(1, len(prepared))
    results: list[SimResult | None] = [None] * len(prepared)
    live = [j for j, (_, cfg) in enumerate(prepared) if cfg is not None]
    for group in batch_groups([prepared[j][1] for j in live]):
        members = [live[g] for g in group]
        cfg0 = prepared[members[0]][1]
        if not batchable(cfg0):
            for j in members:
                t1 = time.perf_counter()
                result = _simulate_one(cs, prepared[j][0], prepared[j][1], series)
                results[j] = result if series else None
                prepared[j][0]['wall_s'] = time.perf_counter() - t1
            continue
        size = _batch_size(cs, cfg0, series)
        for b in range(0, len(members), size):
            part = members[b:b + size]
            got = _simulate_batch(cs, [prepared[j][0] for j in part], [prepared[j][1] for j in part], series)
            for j, result in zip(part, got):
                results[j] = result if series else None          # (memory: a chunk's results only if needed)
    rows = []
    for (row, _), result in zip(prepared, results):
        row['wall_s'] = row.get('wall_s', 0.0) + share
        row['host'] = host
        if series:
            row['series'] = case_series(result) if result is not None and row['status'] == 'ok' else None
        rows.append(row)
    return rows


def case_series(result: SimResult) -> dict[str, np.ndarray]:
    """The full time series of a case, long format (one row per step and run): columns of arrays."""
    K1, N, n = result.x_true.shape
    out = {'t': np.repeat(result.t, N), 'run': np.tile(np.arange(N), K1),
           'nees': result.nees.reshape(-1)}
    for name in SERIES_FIELDS:
        arr = getattr(result, name).reshape(K1 * N, n)
        for j in range(n):
            out[f'{name}_{j}'] = arr[:, j]
    return out
