"""``insar-metrology bench budget``: throughput of the Monte Carlo, measured in one run."""

from __future__ import annotations

import time

import numpy as np

from insar_metrology.budget.chain import Chain
from insar_metrology.budget.geometry import N_DOF
from insar_metrology.budget.montecarlo import DEFAULT_CHUNK, draw_standard_normals, make_rng, run_montecarlo, run_montecarlo_loop

__all__ = ['bench_budget', 'format_bench']


def _best_of(fn, repeats: int) -> float:
    best = float('inf')
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def bench_budget(chain: Chain, sigma_si: np.ndarray, samples: int = 1_000_000, loop_samples: int = 2000,
                 chunk: int = DEFAULT_CHUNK, repeats: int = 3, seed: int = 0) -> dict:
    """
    Time, in one run: drawing the random numbers alone, the vectorised MC (same N, same chunks) and
    the per-sample loop oracle; and the 84 analytic sensitivities.  Best of ``repeats`` for the
    fast parts.  Returns samples/s and the ratios.
    """
    def draws() -> None:
        rng = make_rng(seed)
        buf = np.empty((N_DOF, min(chunk, samples)))
        done = 0
        while done < samples:
            n = min(chunk, samples - done)
            draw_standard_normals(rng, n, buf)
            done += n

    t_draw = _best_of(draws, repeats)
    t_mc = _best_of(lambda: run_montecarlo(chain, sigma_si, samples, seed=seed, chunk=chunk), repeats)
    t_loop = run_montecarlo_loop(chain, sigma_si, loop_samples, seed=seed, chunk=min(chunk, loop_samples)).wall_s
    t_sens = _best_of(chain.sensitivities, 20)
    t_sens_cold = _best_of(lambda: Chain(chain.config).sensitivities(), 20)
    r = dict(samples=samples, loop_samples=loop_samples, chunk=chunk,
             draw_samples_per_s=samples / t_draw, draw_normals_per_s=samples * N_DOF / t_draw,
             mc_samples_per_s=samples / t_mc, loop_samples_per_s=loop_samples / t_loop,
             sensitivities_ms=t_sens * 1e3, sensitivities_with_setup_ms=t_sens_cold * 1e3)
    r['mc_cost_over_draw'] = t_mc / t_draw
    r['mc_speedup_over_loop'] = r['mc_samples_per_s'] / r['loop_samples_per_s']
    return r


def format_bench(r: dict) -> str:
    return '\n'.join([
        f'budget Monte Carlo benchmark (N = {r["samples"]}, chunk = {r["chunk"]}, 42 normals/sample)',
        f'  random numbers alone : {r["draw_samples_per_s"]:>12,.0f} samples/s '
        f'({r["draw_normals_per_s"] / 1e6:.1f} M normals/s)',
        f'  vectorised MC        : {r["mc_samples_per_s"]:>12,.0f} samples/s   '
        f'cost / drawing = {r["mc_cost_over_draw"]:.2f}  (target <= 2)',
        f'  per-sample loop      : {r["loop_samples_per_s"]:>12,.0f} samples/s   '
        f'(N = {r["loop_samples"]})',
        f'  vectorised / loop    : {r["mc_speedup_over_loop"]:>12,.0f} x   (target >= 100)',
        f'  84 analytic sensitivities: {r["sensitivities_ms"]:.3f} ms '
        f'({r["sensitivities_with_setup_ms"]:.3f} ms with chain setup; target <= 10 ms)',
    ])
