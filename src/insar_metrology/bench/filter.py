"""
``insar-metrology bench filter``: throughput figures, measured in one run (ratios, not absolutes,
are what to compare across machines).

1. microseconds per predict + camera update + laser update of one :class:`BaselineEstimator`;
2. run-steps per second of the batched Monte Carlo (:func:`simulate`) for ``--runs`` runs;
3. run-steps per second of a straightforward per-run loop doing the same work (truth, sensors,
   filter; one run at a time with the single-run estimator), and the ratio of 2 to 3.
"""

from __future__ import annotations

import json
import time

import numpy as np

from insar_metrology.core.config import ScenarioConfig, load_scenario
from insar_metrology.core.configtools import replace_path
from insar_metrology.core.estimator import BaselineEstimator, FilterModel
from insar_metrology.core.mast import noise_factor
from insar_metrology.core.simulation import TruthModel, simulate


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
            t = k * dt
            est.update_camera(t, z[:6].reshape(3, 2), np.ones(3, dtype=bool))
            est.update_laser(t, z[6:])
        out[n] = est.x
    return out


def _single_filter_us(cfg: ScenarioConfig, n: int = 3000) -> float:
    fm = FilterModel.from_config(cfg)
    est = BaselineEstimator(fm)
    rng = np.random.default_rng(1)
    zs = fm.meas.z0 + np.sqrt(np.diag(fm.R)) * rng.standard_normal((n, 9))
    vis = np.ones(3, dtype=bool)
    dt = cfg.simulation.dt_s
    t0 = time.perf_counter()
    for k in range(n):
        t = (k + 1) * dt
        est.update_camera(t, zs[k, :6].reshape(3, 2), vis)
        est.update_laser(t, zs[k, 6:])
    return (time.perf_counter() - t0) / n * 1e6


def bench_filter(args) -> int:
    cfg = load_scenario(getattr(args, 'config', None) or _default_config())
    cfg = replace_path(cfg, 'simulation.settle_s', 0.0)
    dt = cfg.simulation.dt_s
    steps = int(args.steps)
    us = _single_filter_us(cfg)
    t0 = time.perf_counter()
    simulate(cfg, runs=args.runs, duration_s=steps * dt, keep_runs=1)
    batched_s = time.perf_counter() - t0
    batched_rate = args.runs * steps / batched_s
    t0 = time.perf_counter()
    simulate_loop(cfg, runs=args.loop_runs, steps=steps)
    loop_s = time.perf_counter() - t0
    loop_rate = args.loop_runs * steps / loop_s
    t0 = time.perf_counter()
    full = simulate(replace_path(cfg, 'simulation.settle_s', 20.0), runs=100, duration_s=2000 * dt,
                    keep_runs=10)
    full_s = time.perf_counter() - t0
    res = {
        'scenario': cfg.name,
        'single_filter_us_per_step': us,
        'batched_runs': args.runs,
        'batched_steps': steps,
        'batched_run_steps_per_s': batched_rate,
        'loop_runs': args.loop_runs,
        'loop_run_steps_per_s': loop_rate,
        'batched_over_loop': batched_rate / loop_rate,
        'simulate_100x2000_wall_s': full_s,
        'simulate_100x2000_metrics_nees_fraction': full.metrics['nees_fraction_in_band'],
    }
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f'bench filter ({cfg.name}, {cfg.simulation.measurement_model} model, {cfg.filter.kind})')
    print(f'  single filter, predict + camera + laser update : {us:9.1f} us/step')
    print(f'  batched simulation, {args.runs} runs x {steps} steps   : {batched_rate:12,.0f} run-steps/s')
    print(f'  per-run loop, {args.loop_runs} runs x {steps} steps        : {loop_rate:12,.0f} run-steps/s')
    print(f'  batched / loop                                 : {batched_rate / loop_rate:9.1f} x')
    print(f'  simulate 100 runs x 2000 steps (with metrics)  : {full_s:9.2f} s')
    return 0


def _default_config() -> str:
    from insar_metrology.core.resources import config_path
    return str(config_path('paper_a.yaml'))
