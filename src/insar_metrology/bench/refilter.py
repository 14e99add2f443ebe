"""
The cost of out-of-sequence measurements in the fusion engine (``bench graph``, #14 item 3),
measured in this process without ROS, as ratios against the in-order fusion of the same stream:

* the cost of keeping the history (``filter.max_lag_s`` 1 s against 0: a snapshot per set);
* the re-filter cost per late part: the same stream with every ``every``-th laser sample
  arriving ``k`` sets late, (its time - the in-order time) / late parts, for several ``k``.

Times are this process's CPU time (``time.process_time``: a loop of one thread, so the other
load on a shared machine counts less), the median of runs that alternate with their baseline.
"""

from __future__ import annotations

import time

import numpy as np

from insar_metrology.core.config import ScenarioConfig, load_scenario
from insar_metrology.core.configtools import replace_path
from insar_metrology.core.fusion import FusionEngine
from insar_metrology.core.resources import config_path

__all__ = ['refilter_cost']

_T0 = 5_000_000_000


def _stream(cfg: ScenarioConfig, n: int) -> list[tuple]:
    """``(arrival_ns, stamp_ns, part, value)`` in stamp order: parts 0..2 markers, 3 the laser."""
    eng = FusionEngine(cfg)
    fm = eng.model
    rng = np.random.default_rng(5)
    z = fm.meas.z0 + np.sqrt(np.diag(fm.R)) * rng.standard_normal((n, fm.meas.z0.size))
    out = []
    for k in range(n):
        t_ns = _T0 + k * eng.dt_ns
        out += [(t_ns, t_ns, j, z[k, 2 * j:2 * j + 2]) for j in range(3)]
        out.append((t_ns, t_ns, 3, z[k, 6:]))
    return out


def _feed(cfg: ScenarioConfig, parts: list[tuple]) -> tuple[float, FusionEngine]:
    eng = FusionEngine(cfg)
    t0 = time.process_time()
    for now, t_ns, j, v in parts:
        if j < 3:
            eng.add_marker(j, t_ns, v, now)
        else:
            eng.add_laser(t_ns, v, now)
        eng.release(now)
    eng.release(parts[-1][0] + 10**9, flush=True)
    return time.process_time() - t0, eng


def _delayed(parts: list[tuple], dt_ns: int, k: int, every: int) -> list[tuple]:
    """Every ``every``-th laser sample arrives ``k`` sets (plus 1 ms) late."""
    out = []
    for i, (now, t_ns, j, v) in enumerate(parts):
        late = j == 3 and (i // 4) % every == 0 and i > 4 * k
        out.append((now + (k * dt_ns + 1_000_000 if late else 0), t_ns, j, v))
    out.sort(key=lambda p: p[0])
    return out


def refilter_cost(sets: int = 2000, lags: tuple[int, ...] = (1, 5, 19), every: int = 10,
                  repeats: int = 5) -> dict:
    """The figures of the module docstring (medians of ``repeats`` alternating pairs); times in us."""
    base = load_scenario(config_path('paper_a.yaml'))
    cfg = replace_path(base, 'filter.max_lag_s', 1.0)
    no_lag = replace_path(base, 'filter.max_lag_s', 0.0)
    parts = _stream(cfg, sets)
    dt_ns = int(round(cfg.simulation.dt_s * 1e9))
    _feed(cfg, parts[:400])                                              # warm-up
    pairs = [(_feed(no_lag, parts)[0], _feed(cfg, parts)[0]) for _ in range(repeats)]
    t_nolag, t_inorder = (float(np.median(v)) for v in zip(*pairs))
    res = {'sets': sets, 'repeats': repeats, 'set_us_no_history': 1e6 * t_nolag / sets,
           'set_us': 1e6 * t_inorder / sets,
           'history_cost': float(np.median([b / a for a, b in pairs])) - 1.0, 'late': []}
    for k in lags:
        stream = _delayed(parts, dt_ns, k, every)
        diffs, eng = [], None
        for _ in range(repeats):
            t_ref = _feed(cfg, parts)[0]
            t_late, eng = _feed(cfg, stream)
            diffs.append(t_late - t_ref)
        n_late = eng.assembler.late_parts['laser']
        per = float(np.median(diffs)) / max(n_late, 1)
        res['late'].append({'sets_late': k, 'late_parts': n_late, 'refiltered_sets': eng.refiltered_sets,
                            'us_per_late_part': 1e6 * per, 'sets_per_late_part': per / (t_inorder / sets)})
    return res


def print_refilter_cost(r: dict) -> None:
    """The figures as ``bench graph`` prints them."""
    print(f"  out-of-sequence parts (fusion engine, no ROS, {r['sets']} sets, CPU time, median of "
          f"{r['repeats']}): "
          f"{r['set_us']:.1f} us per set with the 1 s history, {r['set_us_no_history']:.1f} us without "
          f"(history cost {100 * r['history_cost']:+.1f} %)")
    for e in r['late']:
        print(f"    a laser part {e['sets_late']:2d} sets late: re-filter {e['us_per_late_part']:.0f} us per late "
              f"part = {e['sets_per_late_part']:.1f} in-order sets ({e['late_parts']} late parts, "
              f"{e['refiltered_sets']} sets re-fused)")
