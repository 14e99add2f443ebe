"""
``insar-metrology bench filter``: throughput figures, measured in one run (ratios, not absolutes,
are what to compare across machines).

1. microseconds per filter step of one :class:`BaselineEstimator` built as the node builds it
   (covariance ceilings on, gate and lock-out guard on): predict, camera update, laser update
   (gating, Joseph form).  Two ways in: one measurement set (``update_set``, what the node's
   :class:`~insar_metrology.core.fusion.FusionEngine` calls) and the two separate calls;
2. the same for filterpy's ``KalmanFilter`` (``predict()`` + ``update(z)``) on the same 16-state,
   9-measurement linear model (same ``F``, ``Q``, ``H``, ``R``, ``P0``) and the same
   measurements, timed in blocks interleaved with 1 (so a busy machine slows both alike); the
   ratio is the median of the per-block ratios.  filterpy is a benchmark-only extra
   (``pip install insar_metrology[bench]``); without it this part is skipped;
3. run-steps per second of the batched Monte Carlo (:func:`simulate`) for ``--runs`` runs;
4. run-steps per second of a straightforward per-run loop doing the same work (truth, sensors,
   filter; one run at a time with the single-run estimator), and the ratio of 3 to 4.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Callable

import numpy as np

from insar_metrology.core.config import ScenarioConfig, load_scenario
from insar_metrology.core.configtools import replace_path
from insar_metrology.core.driver import variance_ceilings
from insar_metrology.core.estimator import BaselineEstimator, FilterModel
from insar_metrology.core.mast import noise_factor
from insar_metrology.core.simulation import TruthModel, simulate

_BLOCK_STEPS = 200            # steps per timed block
_BLOCKS = 21                  # interleaved blocks per contender


def simulate_loop(cfg: ScenarioConfig, runs: int, steps: int, seed: int = 0) -> np.ndarray:
    """
    The per-run reference loop (linear measurement model): for each run, for each step, one truth
    step, one measurement, one filter step.  Returns the final estimates (runs, 16).
    """
    fm = FilterModel.from_config(cfg)
    truth = TruthModel.from_config(cfg, fm)
    dt = cfg.simulation.dt_s
    Phi, Q = truth.mast.discretise(dt)
    G = noise_factor(Q)
    sig = np.sqrt(np.diag(fm.R))
    rng = np.random.default_rng(seed)
    L0 = np.linalg.cholesky(fm.P0)
    out = np.zeros((runs, 16))
    for n in range(runs):
        x = L0 @ rng.standard_normal(16)
        est = BaselineEstimator(fm)
        for k in range(1, steps + 1):
            x = Phi @ x + G @ rng.standard_normal(16)
            z = fm.meas.z0 + fm.meas.H0 @ x + sig * rng.standard_normal(9)
            est.update_set(k * dt, (z[:6].reshape(3, 2), np.ones(3, dtype=bool)), z[6:])
        out[n] = est.x
    return out


def _measurements(fm: FilterModel, n: int, seed: int = 1) -> np.ndarray:
    """``n`` raw measurement sets (n, 9) around the nominal geometry (noise of R)."""
    rng = np.random.default_rng(seed)
    return fm.meas.z0 + np.sqrt(np.diag(fm.R)) * rng.standard_normal((n, 9))


def _contenders(cfg: ScenarioConfig, zs: np.ndarray) -> dict[str, Callable[[int, int], None]]:
    """name -> ``run(k0, k1)``, which feeds measurement sets ``zs[k0:k1]`` to that filter."""
    fm = FilterModel.from_config(cfg)
    dt = cfg.simulation.dt_s
    xy = [z[:6].reshape(3, 2) for z in zs]
    v = [z[6:].copy() for z in zs]
    vis = np.ones(3, dtype=bool)
    one = BaselineEstimator(fm, var_ceiling=variance_ceilings(cfg, fm.P0))
    two = BaselineEstimator(fm, var_ceiling=variance_ceilings(cfg, fm.P0))

    def run_set(k0: int, k1: int) -> None:
        for k in range(k0, k1):
            one.update_set((k + 1) * dt, (xy[k], vis), v[k])

    def run_calls(k0: int, k1: int) -> None:
        for k in range(k0, k1):
            t = (k + 1) * dt
            two.update_camera(t, xy[k], vis)
            two.update_laser(t, v[k])

    out = {'set': run_set, 'calls': run_calls}
    try:
        from filterpy.kalman import KalmanFilter
    except ImportError:
        return out
    Phi, Q = fm.discretise(dt)
    kf = KalmanFilter(dim_x=16, dim_z=9)
    kf.F, kf.Q, kf.H, kf.R, kf.P = Phi.copy(), Q.copy(), fm.meas.H0.copy(), fm.R.copy(), fm.P0.copy()
    zf = zs - fm.meas.z0

    def run_filterpy(k0: int, k1: int) -> None:
        for k in range(k0, k1):
            kf.predict()
            kf.update(zf[k])

    out['filterpy'] = run_filterpy
    out['_agreement'] = lambda: float(np.abs(one.x - kf.x[:, 0]).max() / np.abs(kf.x).max())
    out['_rejections'] = lambda: sum(one.rejections.values())
    return out


def single_step_figures(cfg: ScenarioConfig, blocks: int = _BLOCKS, block_steps: int = _BLOCK_STEPS) -> dict:
    """
    Per-step microseconds of each contender (median and minimum over the blocks) and the median
    per-block ratio to filterpy's; interleaved blocks over the same measurement sets.
    """
    zs = _measurements(FilterModel.from_config(cfg), blocks * block_steps)
    runs = _contenders(cfg, zs)
    names = [n for n in ('set', 'calls', 'filterpy') if n in runs]
    us = {n: [] for n in names}
    for b in range(blocks):
        k0, k1 = b * block_steps, (b + 1) * block_steps
        for n in names:
            t0 = time.perf_counter()
            runs[n](k0, k1)
            us[n].append((time.perf_counter() - t0) / block_steps * 1e6)
    out = {f'{n}_us_median': float(np.median(us[n])) for n in names}
    out.update({f'{n}_us_min': float(np.min(us[n])) for n in names})
    if 'filterpy' in runs:
        fp = np.array(us['filterpy'])
        out['set_over_filterpy'] = float(np.median(np.array(us['set']) / fp))
        out['calls_over_filterpy'] = float(np.median(np.array(us['calls']) / fp))
        out['state_agreement_rel'] = runs['_agreement']()
        out['gate_rejections'] = runs['_rejections']()
    return out


def bench_filter(args: argparse.Namespace) -> int:
    cfg = load_scenario(getattr(args, 'config', None) or _default_config())
    cfg = replace_path(cfg, 'simulation.settle_s', 0.0)
    dt = cfg.simulation.dt_s
    steps = int(args.steps)
    single = single_step_figures(cfg)
    t0 = time.perf_counter()
    simulate(cfg, runs=args.runs, duration_s=steps * dt, keep_runs=1)
    batched_rate = args.runs * steps / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    simulate_loop(cfg, runs=args.loop_runs, steps=steps)
    loop_rate = args.loop_runs * steps / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    full = simulate(replace_path(cfg, 'simulation.settle_s', 20.0), runs=100, duration_s=2000 * dt,
                    keep_runs=10)
    full_s = time.perf_counter() - t0
    res = {'scenario': cfg.name, 'single_filter_us_per_step': single['set_us_median'], **single,
           'batched_runs': args.runs, 'batched_steps': steps, 'batched_run_steps_per_s': batched_rate,
           'loop_runs': args.loop_runs, 'loop_run_steps_per_s': loop_rate,
           'batched_over_loop': batched_rate / loop_rate, 'simulate_100x2000_wall_s': full_s,
           'simulate_100x2000_metrics_nees_fraction': full.metrics['nees_fraction_in_band']}
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    _print(cfg, res, args)
    return 0


def _print(cfg: ScenarioConfig, r: dict, args) -> None:
    line = lambda label, value: print(f'  {label:<50s}: {value}')  # noqa: E731
    print(f'bench filter ({cfg.name}, {cfg.simulation.measurement_model} model, {cfg.filter.kind})')
    print(f'  single filter step (predict + camera + laser update, gating, Joseph) [us],')
    print(f'  median (min) of {_BLOCKS} interleaved blocks of {_BLOCK_STEPS} steps:')
    line('  ours, one measurement set (update_set)', f"{r['set_us_median']:8.1f} ({r['set_us_min']:.1f})")
    line('  ours, two calls (update_camera, update_laser)', f"{r['calls_us_median']:8.1f} ({r['calls_us_min']:.1f})")
    if 'filterpy_us_median' in r:
        line('  filterpy KalmanFilter, predict() + update(z)',
             f"{r['filterpy_us_median']:8.1f} ({r['filterpy_us_min']:.1f})")
        line('  ours (one set) / filterpy', f"{r['set_over_filterpy']:8.2f} x")
        line('  ours (two calls) / filterpy', f"{r['calls_over_filterpy']:8.2f} x")
        print(f"    same model: the final states agree to {r['state_agreement_rel']:.1e} relative "
              f"({r['gate_rejections']} gate rejections on our side)")
    else:
        print('    filterpy: not installed (pip install insar_metrology[bench]), comparison skipped')
    line(f'batched simulation, {args.runs} runs x {args.steps} steps',
         f"{r['batched_run_steps_per_s']:12,.0f} run-steps/s")
    line(f'per-run loop, {args.loop_runs} runs x {args.steps} steps', f"{r['loop_run_steps_per_s']:12,.0f} run-steps/s")
    line('batched / loop', f"{r['batched_over_loop']:8.1f} x")
    line('simulate 100 runs x 2000 steps (with metrics)', f"{r['simulate_100x2000_wall_s']:8.2f} s")


def _default_config() -> str:
    from insar_metrology.core.resources import config_path
    return str(config_path('paper_a.yaml'))
