"""
One case of a campaign, and a chunk of cases: what a worker runs (numpy and the core only).

A case is the base scenario with its dispersions drawn, simulated by one batched core call of
``runs_per_case`` noise runs (:func:`insar_metrology.core.simulation.simulate`) seeded by the
case's own seed, so its result depends on the master seed and its index only: not on the chunk,
the worker, the order of completion or a retry.  A case that raises, goes non-finite or diverges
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
from insar_metrology.core.simulation import SimResult, simulate

__all__ = ['flat_metrics', 'run_case', 'run_chunk', 'case_series', 'SERIES_FIELDS']

#: The per-step arrays a retained case stores (per run), from :class:`SimResult`.
SERIES_FIELDS = ('x_true', 'x_filt', 'P_diag')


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


def _simulate_case(cs: CampaignSpec, index: int, row: dict) -> SimResult | None:
    cfg = case_scenario(cs, index, row['seed'], row['params'])
    result = simulate(cfg, runs=cs.config.runs_per_case, seed=row['seed'], keep_runs=1)
    metrics = flat_metrics(result.metrics)
    row['metrics'] = metrics
    bad = [k for k, v in metrics.items() if not math.isfinite(v)]
    limit = cs.config.divergence_nees_mean
    if bad:
        row['status'], row['reason'] = 'failed', f'non-finite metric {bad[0]}'
    elif limit > 0 and metrics['nees_mean'] > limit:
        row['status'] = 'failed'
        row['reason'] = f"diverged: mean NEES {metrics['nees_mean']:.6g} > divergence_nees_mean {limit:g}"
    return result


def run_case(cs: CampaignSpec, index: int) -> tuple[dict, SimResult | None]:
    """
    Case ``index``: its row (``index``, ``seed``, ``params``, ``metrics``, ``status``, ``reason``,
    ``wall_s``) and its simulation result (None if it raised).
    """
    t0 = time.perf_counter()
    seed, params = case_draws(cs, index)
    row: dict[str, Any] = {'index': int(index), 'seed': seed, 'params': params,
                           'metrics': {k: math.nan for k in METRICS}, 'status': 'ok', 'reason': ''}
    result = None
    try:
        result = _simulate_case(cs, index, row)
    except Exception as err:                        # noqa: BLE001 - a failed case is data
        row['status'] = 'failed'
        last = traceback.extract_tb(err.__traceback__)[-1]
        row['reason'] = f'{type(err).__name__}: {err} (at {last.name}, line {last.lineno})'
    row['wall_s'] = time.perf_counter() - t0
    return row, result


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


def run_chunk(cs: CampaignSpec, indices: Sequence[int], series: bool = False) -> list[dict]:
    """
    The task of a worker: the cases ``indices``, in order.  ``series``: each row also carries
    ``series`` (:func:`case_series`, None for a failed case).
    """
    rows = []
    host = socket.gethostname()
    for i in indices:
        row, result = run_case(cs, i)
        row['host'] = host
        if series:
            row['series'] = case_series(result) if result is not None and row['status'] == 'ok' else None
        rows.append(row)
    return rows
