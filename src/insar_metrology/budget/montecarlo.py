"""
Monte Carlo synthesis of the baseline error (paper B section 5, Table 5) and its linear twin.

Every error source of every DOF is an independent zero-mean normal (the 3-sigma inputs of the
allocation, divided by 3).  The sum of independent normals is one normal with the summed variance,
so one standard normal is drawn per DOF per sample and scaled by the combined 1-sigma; the per-source
breakdown is reported through the linear model (:func:`linear_budget`).  The calibration residual
is systematic over an epoch but, in a single-epoch synthesis, it is drawn once per sample like the
others, which is why it combines the same way.

Each sample goes through the *exact* chain (:meth:`Chain.output_errors`); samples are processed in
fixed-size chunks, so memory does not grow with ``N``.  Results are ``k``-sigma values of the sample
standard deviations (the paper's "std", confidence coefficient ``k`` = 1.6).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .allocation import SOURCES, Allocation, sigma_by_source
from .chain import Chain, output_errors_loop
from .geometry import DOFS, LINKS, N_DOF
from .sensitivity import ARCSEC

__all__ = ['MonteCarloResult', 'LinearBudget', 'run_montecarlo', 'run_montecarlo_loop', 'linear_budget',
           'draw_standard_normals', 'make_rng', 'DEFAULT_CHUNK']

DEFAULT_CHUNK = 16384


@dataclass
class MonteCarloResult:
    """
    Monte Carlo summary.  ``std_length_m`` [m] and ``std_angle_rad`` [rad] are sample standard
    deviations (ddof=1); ``mean_*`` the sample means; the ``k_sigma`` values are ``confidence * std``.
    """

    samples: int
    confidence: float
    seed: int | None
    mean_length_m: float
    mean_angle_rad: float
    std_length_m: float
    std_angle_rad: float
    wall_s: float
    kept_length_m: np.ndarray | None = field(default=None, repr=False)   # first samples, for plots
    kept_angle_rad: np.ndarray | None = field(default=None, repr=False)

    @property
    def length_k_sigma_mm(self) -> float:
        return self.confidence * self.std_length_m * 1e3

    @property
    def angle_k_sigma_arcsec(self) -> float:
        return self.confidence * self.std_angle_rad / ARCSEC

    def std_standard_error(self) -> tuple[float, float]:
        """Standard error of the two std estimates for normal data, ``std / sqrt(2 (N - 1))``."""
        f = 1.0 / math.sqrt(2.0 * (self.samples - 1))
        return self.std_length_m * f, self.std_angle_rad * f

    def summary(self) -> dict:
        return dict(length_k_sigma_mm=self.length_k_sigma_mm, angle_k_sigma_arcsec=self.angle_k_sigma_arcsec,
                    samples=self.samples, confidence=self.confidence, seed=self.seed, wall_s=self.wall_s,
                    length_mean_um=self.mean_length_m * 1e6, angle_mean_arcsec=self.mean_angle_rad / ARCSEC)


class _Moments:
    """Chan/Welford combination of chunk means and sums of squared deviations (stable for any N)."""

    def __init__(self) -> None:
        self.n = 0
        self.mean = 0.0
        self.m2 = 0.0

    def add(self, x: np.ndarray) -> None:
        nb = x.size
        if nb == 0:
            return
        mb = float(np.mean(x))
        m2b = float(np.sum((x - mb) ** 2))
        n = self.n + nb
        delta = mb - self.mean
        self.mean += delta * nb / n
        self.m2 += m2b + delta * delta * self.n * nb / n
        self.n = n

    @property
    def std(self) -> float:
        return math.sqrt(self.m2 / (self.n - 1)) if self.n > 1 else float('nan')


def make_rng(seed: int | None) -> np.random.Generator:
    """
    The budget's random generator: ``numpy.random.Generator(SFC64(seed))``.  SFC64 is numpy's
    fastest bit generator here (the Monte Carlo is bound by drawing normals); it passes PractRand /
    TestU01 BigCrush like the default PCG64.
    """
    return np.random.Generator(np.random.SFC64(seed))


def draw_standard_normals(rng: np.random.Generator, n: int, out: np.ndarray | None = None) -> np.ndarray:
    """The random numbers of ``n`` samples: standard normals, shape (42, n), one row per DOF."""
    if out is not None and out.shape == (N_DOF, n):
        return rng.standard_normal(out=out)
    return rng.standard_normal((N_DOF, n))


def run_montecarlo(chain: Chain, sigma_si: np.ndarray, samples: int, *, confidence: float = 1.6,
                   seed: int | None = 0, chunk: int = DEFAULT_CHUNK, keep: int = 0,
                   progress=None) -> MonteCarloResult:
    """
    Vectorised Monte Carlo of the exact chain.

    :param chain: the nominal geometry.
    :param sigma_si: combined 1-sigma of every DOF, shape (42,) [m, rad] (:func:`sigma_total`).
    :param samples: number of samples ``N`` (processed ``chunk`` at a time).
    :param confidence: the confidence coefficient ``k`` of the ``k``-sigma results.
    :param seed: seed of :func:`make_rng`; the chunks consume one stream in order, so
        the result depends on ``seed`` and ``chunk`` only.
    :param keep: keep the first ``keep`` sample errors (for histograms).
    :param progress: optional callable ``(done, total)``.
    """
    if samples < 2:
        raise ValueError('samples must be >= 2')
    sigma = np.asarray(sigma_si, dtype=float).reshape(N_DOF, 1)
    rng = make_rng(seed)
    buf = np.empty((N_DOF, min(chunk, samples)))
    ml, mj = _Moments(), _Moments()
    kept_l, kept_j = [], []
    n_kept = 0
    t0 = time.perf_counter()
    done = 0
    while done < samples:
        n = min(chunk, samples - done)
        dx = draw_standard_normals(rng, n, buf)
        dx *= sigma
        dl, dj = chain.output_errors(dx)
        ml.add(dl)
        mj.add(dj)
        if n_kept < keep:
            take = min(keep - n_kept, n)
            kept_l.append(dl[:take].copy())
            kept_j.append(dj[:take].copy())
            n_kept += take
        done += n
        if progress is not None:
            progress(done, samples)
    wall = time.perf_counter() - t0
    return MonteCarloResult(samples, confidence, seed, ml.mean, mj.mean, ml.std, mj.std, wall,
                            np.concatenate(kept_l) if kept_l else None,
                            np.concatenate(kept_j) if kept_j else None)


def run_montecarlo_loop(chain: Chain, sigma_si: np.ndarray, samples: int, *, confidence: float = 1.6,
                        seed: int | None = 0, chunk: int = DEFAULT_CHUNK) -> MonteCarloResult:
    """
    The reference oracle: the same random draws as :func:`run_montecarlo` (same seed and chunk),
    pushed through the chain one sample at a time (:func:`output_errors_loop`).
    """
    sigma = np.asarray(sigma_si, dtype=float).reshape(N_DOF, 1)
    rng = make_rng(seed)
    dls, djs = [], []
    t0 = time.perf_counter()
    done = 0
    while done < samples:
        n = min(chunk, samples - done)
        dx = draw_standard_normals(rng, n) * sigma
        dl, dj = output_errors_loop(chain, dx)
        dls.append(dl)
        djs.append(dj)
        done += n
    wall = time.perf_counter() - t0
    dl, dj = np.concatenate(dls), np.concatenate(djs)
    return MonteCarloResult(samples, confidence, seed, float(np.mean(dl)), float(np.mean(dj)),
                            float(np.std(dl, ddof=1)), float(np.std(dj, ddof=1)), wall, dl, dj)


@dataclass
class LinearBudget:
    """
    Linear (first-order) budget ``J Sigma J^T``: ``cov`` is the 2x2 covariance of (dL [m], dJ [rad]);
    ``by_source`` and ``by_link`` the variance contributions (2,) of each source and each link.
    """

    cov: np.ndarray
    confidence: float
    by_source: dict[str, np.ndarray]
    by_link: dict[str, np.ndarray]

    @property
    def std_length_m(self) -> float:
        return math.sqrt(self.cov[0, 0])

    @property
    def std_angle_rad(self) -> float:
        return math.sqrt(self.cov[1, 1])

    @property
    def length_k_sigma_mm(self) -> float:
        return self.confidence * self.std_length_m * 1e3

    @property
    def angle_k_sigma_arcsec(self) -> float:
        return self.confidence * self.std_angle_rad / ARCSEC

    def summary(self) -> dict:
        k = self.confidence

        def contrib(var: np.ndarray) -> dict:
            return dict(length_k_sigma_mm=k * math.sqrt(var[0]) * 1e3,
                        angle_k_sigma_arcsec=k * math.sqrt(var[1]) / ARCSEC,
                        length_variance_share=float(var[0] / self.cov[0, 0]) if self.cov[0, 0] else 0.0,
                        angle_variance_share=float(var[1] / self.cov[1, 1]) if self.cov[1, 1] else 0.0)

        return dict(length_k_sigma_mm=self.length_k_sigma_mm, angle_k_sigma_arcsec=self.angle_k_sigma_arcsec,
                    confidence=k, correlation=float(self.cov[0, 1] / math.sqrt(self.cov[0, 0] * self.cov[1, 1]))
                    if self.cov[0, 0] > 0 and self.cov[1, 1] > 0 else 0.0,
                    by_source={s: contrib(v) for s, v in self.by_source.items()},
                    by_link={s: contrib(v) for s, v in self.by_link.items() if np.any(v > 0)})


def linear_budget(chain: Chain, alloc: Allocation, confidence: float = 1.6,
                  sens_si: np.ndarray | None = None) -> LinearBudget:
    """
    ``J Sigma J^T`` with ``J`` the analytic sensitivities (2, 42) and ``Sigma`` the diagonal DOF
    covariance of the allocation (all sources independent), plus per-source and per-link shares.
    """
    g = chain.sensitivities() if sens_si is None else sens_si
    by_src = sigma_by_source(alloc)
    var_dof = sum(v * v for v in by_src.values())
    cov = (g * var_dof) @ g.T
    by_source = {s: (g * g) @ (v * v) for s, v in by_src.items()}
    link_of = np.array([LINKS.index(d.link) for d in DOFS])
    by_link = {link: (g[:, link_of == li] ** 2) @ var_dof[link_of == li] for li, link in enumerate(LINKS)}
    assert set(by_source) == set(SOURCES)
    return LinearBudget(cov, confidence, by_source, by_link)
