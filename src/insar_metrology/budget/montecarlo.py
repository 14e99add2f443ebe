"""
Monte Carlo synthesis of the baseline error (paper B section 5, Table 5) and its linear twin.

How an allocation becomes inputs is the *rule* (:func:`.allocation.error_inputs`, the one home of
it): ``physical`` draws every source as an independent zero-mean normal with sigma = (3-sigma
value) / 3, calibration included, per sample; ``paper`` follows section 5's text: the per-sample
sigma of a DOF is the sum of its random terms (measurement + thermal + drift, Table-5 values as
printed), and the calibration residual is systematic, one offset per run shared by all samples.
Independent normals of one DOF sum to one normal, so one standard normal is drawn per DOF per
sample and scaled by that DOF's sigma; the per-source breakdown comes from the linear model
(:func:`linear_budget`).

Each sample goes through the *exact* chain (:meth:`Chain.output_errors`); samples are processed in
fixed-size chunks, so memory does not grow with ``N``.  Results are ``k``-sigma values of the sample
standard deviations (the paper's "std", confidence coefficient ``k`` = 1.6).
"""

from __future__ import annotations

from collections.abc import Callable

import math
import time
from dataclasses import dataclass, field

import numpy as np

from insar_metrology.budget.allocation import DEFAULT_RULE, SOURCES, Allocation, ErrorInputs, error_inputs
from insar_metrology.budget.chain import Chain, output_errors_loop
from insar_metrology.budget.geometry import DOFS, LINKS, N_DOF
from insar_metrology.budget.sensitivity import ARCSEC

__all__ = ['MonteCarloResult', 'LinearBudget', 'run_montecarlo', 'run_montecarlo_loop', 'linear_budget',
           'draw_standard_normals', 'make_rng', 'DEFAULT_CHUNK', 'run_rule_montecarlo', 'RepeatedResult',
           'repeat_montecarlo', 'systematic_offset', 'residual_equivalents']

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
        self.combine(nb, mb, float(np.sum((x - mb) ** 2)))

    def combine(self, nb: int, mb: float, m2b: float) -> None:
        """Merge a part of ``nb`` samples of mean ``mb`` and sum of squared deviations ``m2b``."""
        if nb == 0:
            return
        n = self.n + nb
        delta = mb - self.mean
        self.mean += delta * nb / n
        self.m2 += m2b + delta * delta * self.n * nb / n
        self.n = n

    @property
    def std(self) -> float:
        return math.sqrt(self.m2 / (self.n - 1)) if self.n > 1 else float('nan')


def make_rng(seed: int | np.random.SeedSequence | None) -> np.random.Generator:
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
                   progress: Callable[[int, int], None] | None = None, offset_si: np.ndarray | None = None) -> MonteCarloResult:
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
    :param offset_si: a fixed DOF error added to every sample, shape (42,) [m, rad] (a systematic
        term, :func:`systematic_offset`); default none.
    """
    if samples < 2:
        raise ValueError('samples must be >= 2')
    sigma = np.asarray(sigma_si, dtype=float).reshape(N_DOF, 1)
    offset = None if offset_si is None else np.asarray(offset_si, dtype=float).reshape(N_DOF, 1)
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
        if offset is not None:
            dx += offset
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


def systematic_offset(inputs: ErrorInputs, seed: int | None) -> np.ndarray | None:
    """
    The one systematic offset of a run, shape (42,) [m, rad]: ``systematic_si`` times standard
    normals from its own stream (``SeedSequence(seed).spawn`` key 1, so the per-sample stream of
    ``seed`` is the same under both rules); ``None`` when the rule has no systematic term.
    """
    if not np.any(inputs.systematic_si > 0):
        return None
    ss = np.random.SeedSequence(seed).spawn(2)[1]
    return np.random.Generator(np.random.SFC64(ss)).standard_normal(N_DOF) * inputs.systematic_si


def run_rule_montecarlo(chain: Chain, alloc: Allocation, samples: int, *, rule: str = DEFAULT_RULE,
                        confidence: float = 1.6, seed: int | None = 0, chunk: int = DEFAULT_CHUNK,
                        keep: int = 0, progress: Callable[[int, int], None] | None = None) -> MonteCarloResult:
    """:func:`run_montecarlo` of ``alloc`` under ``rule`` (:func:`.allocation.error_inputs`)."""
    inputs = error_inputs(alloc, rule)
    return run_montecarlo(chain, inputs.sigma_si, samples, confidence=confidence, seed=seed, chunk=chunk,
                          keep=keep, progress=progress, offset_si=systematic_offset(inputs, seed))


@dataclass
class RepeatedResult:
    """``repeats`` seeded runs of ``samples`` each (seeds ``seed0 .. seed0 + repeats - 1``)."""

    samples: int
    repeats: int
    seed0: int
    confidence: float
    length_k_sigma_mm: np.ndarray        # (repeats,)
    angle_k_sigma_arcsec: np.ndarray     # (repeats,)

    def summary(self) -> dict:
        def stat(v: np.ndarray) -> dict:
            return dict(mean=float(np.mean(v)), std=float(np.std(v, ddof=1)) if v.size > 1 else 0.0,
                        min=float(np.min(v)), max=float(np.max(v)))

        return dict(samples=self.samples, repeats=self.repeats, seeds=[self.seed0, self.seed0 + self.repeats - 1],
                    confidence=self.confidence, length_k_sigma_mm=stat(self.length_k_sigma_mm),
                    angle_k_sigma_arcsec=stat(self.angle_k_sigma_arcsec))


def repeat_montecarlo(chain: Chain, alloc: Allocation, samples: int, repeats: int, *, rule: str = DEFAULT_RULE,
                      confidence: float = 1.6, seed0: int = 0, chunk: int = DEFAULT_CHUNK) -> RepeatedResult:
    """The spread of the ``k``-sigma figures over ``repeats`` runs of ``samples`` (e.g. the paper's 2000)."""
    if repeats < 1:
        raise ValueError('repeats must be >= 1')
    ls, js = np.empty(repeats), np.empty(repeats)
    for r in range(repeats):
        res = run_rule_montecarlo(chain, alloc, samples, rule=rule, confidence=confidence, seed=seed0 + r,
                                  chunk=chunk)
        ls[r], js[r] = res.length_k_sigma_mm, res.angle_k_sigma_arcsec
    return RepeatedResult(samples, repeats, seed0, confidence, ls, js)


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
    ``by_source`` and ``by_link`` the variance contributions (2,) of each source and each link
    (additive: they sum to the diagonal of ``cov``).  ``systematic_cov`` is the covariance of the one
    systematic offset of a run (``paper`` rule: calibration), which biases a run and is not in its std.
    """

    cov: np.ndarray
    confidence: float
    by_source: dict[str, np.ndarray]
    by_link: dict[str, np.ndarray]
    rule: str = DEFAULT_RULE
    systematic_cov: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))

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
            return dict(length_k_sigma_mm=k * math.sqrt(max(var[0], 0.0)) * 1e3,
                        angle_k_sigma_arcsec=k * math.sqrt(max(var[1], 0.0)) / ARCSEC,
                        length_variance_share=float(var[0] / self.cov[0, 0]) if self.cov[0, 0] else 0.0,
                        angle_variance_share=float(var[1] / self.cov[1, 1]) if self.cov[1, 1] else 0.0)

        return dict(rule=self.rule, length_k_sigma_mm=self.length_k_sigma_mm,
                    angle_k_sigma_arcsec=self.angle_k_sigma_arcsec,
                    confidence=k, correlation=float(self.cov[0, 1] / math.sqrt(self.cov[0, 0] * self.cov[1, 1]))
                    if self.cov[0, 0] > 0 and self.cov[1, 1] > 0 else 0.0,
                    systematic_length_k_sigma_mm=k * math.sqrt(self.systematic_cov[0, 0]) * 1e3,
                    systematic_angle_k_sigma_arcsec=k * math.sqrt(self.systematic_cov[1, 1]) / ARCSEC,
                    by_source={s: contrib(v) for s, v in self.by_source.items()},
                    by_link={s: contrib(v) for s, v in self.by_link.items() if np.any(v > 0)})


def linear_budget(chain: Chain, alloc: Allocation, confidence: float = 1.6,
                  sens_si: np.ndarray | None = None, rule: str = DEFAULT_RULE) -> LinearBudget:
    """
    ``J Sigma J^T`` with ``J`` the analytic sensitivities (2, 42) and ``Sigma`` the diagonal DOF
    covariance of the allocation under ``rule`` (:func:`.allocation.error_inputs`), plus per-source
    and per-link shares, and the covariance of the rule's systematic offset.
    """
    g = chain.sensitivities() if sens_si is None else sens_si
    inputs = error_inputs(alloc, rule)
    var_dof = inputs.sigma_si ** 2
    cov = (g * var_dof) @ g.T
    by_source = {s: (g * g) @ v for s, v in inputs.variance_parts.items()}
    link_of = np.array([LINKS.index(d.link) for d in DOFS])
    by_link = {link: (g[:, link_of == li] ** 2) @ var_dof[link_of == li] for li, link in enumerate(LINKS)}
    assert set(by_source) == set(SOURCES)
    sys_cov = (g * inputs.systematic_si ** 2) @ g.T
    return LinearBudget(cov, confidence, by_source, by_link, rule, sys_cov)


def residual_equivalents(chain: Chain, lin: LinearBudget, reference_k_sigma: tuple[float, float],
                         dofs: list[int], sens_si: np.ndarray | None = None) -> dict:
    """
    What an unmodelled part of an allocation would have to add to ``lin`` to reach a reference
    (e.g. the paper's 0.8591 mm / 1.8022 arcsec): the missing variance per output
    ``(ref / k)^2 - var`` (negative: the model is already above), and, for each DOF in ``dofs``
    taken alone, the 1-sigma [m or rad] that closes the *angle* gap and the length it would add.

    :return: ``{'missing_length_k_sigma_mm', 'missing_angle_k_sigma_arcsec', 'dofs': [...]}``, the
        missing parts as ``k * sqrt(missing variance)`` (NaN when negative); per DOF ``sigma_si``,
        ``length_k_sigma_mm`` (its length contribution) and ``angle_sensitivity``.
    """
    g = chain.sensitivities() if sens_si is None else sens_si
    k = lin.confidence
    ref = np.array([reference_k_sigma[0] * 1e-3, reference_k_sigma[1] * ARCSEC]) / k
    miss = ref * ref - np.diag(lin.cov)
    out = dict(missing_length_k_sigma_mm=k * math.sqrt(miss[0]) * 1e3 if miss[0] > 0 else float('nan'),
               missing_angle_k_sigma_arcsec=k * math.sqrt(miss[1]) / ARCSEC if miss[1] > 0 else float('nan'),
               missing_variance=miss.tolist(), dofs=[])
    for j in dofs:
        s = math.sqrt(max(miss[1], 0.0)) / abs(g[1, j]) if g[1, j] != 0 else float('inf')
        out['dofs'].append(dict(index=j, link=DOFS[j].link, parameter=DOFS[j].parameter, sigma_si=s,
                                length_k_sigma_mm=k * abs(g[0, j]) * s * 1e3, angle_sensitivity=float(g[1, j])))
    return out
