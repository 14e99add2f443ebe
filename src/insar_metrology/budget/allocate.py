"""
Allocation inversion (paper B section 5, "the allocation can be inverted from the sensitivities").

Principle: **equal contribution**.  Given the requirements ``L_req`` [m] and ``J_req`` [rad] at the
confidence ``k`` (so ``sigma_req = margin * req / k``), the sources that are *not* allocated (by
default every source but ``measurement``, taken from a base allocation, e.g. Table 5's calibration,
thermal and drift) use up the variance ``F_o = sum_j G_oj^2 sigma_fixed_j^2`` of each output ``o``.
The rest, ``R_o = sigma_req_o^2 - F_o``, is shared equally by the ``n`` allocated DOFs: DOF ``j`` gets
the measurement variance

    m_j = min over o with G_oj != 0 of  R_o / (n G_oj^2),    capped at ``cap_j``,

so that no output exceeds its requirement and the output that binds for a DOF is met with equality in
the linear model.  The result is one allocation file (3-sigma, paper units) that ``budget
montecarlo`` reads; :func:`invert_allocation` also returns the linear prediction.  The inversion is
not unique (the paper says so); this principle is the simplest one that is stated and checkable.

:func:`iterate_allocation` is the paper's own procedure instead (section 4, Fig. 4: "根据实际测量值或
经验值进行预分配,通过误差合成结果检验误差分配是否与预期结果相符,再通过多次迭代得到的误差分配结果", a
pre-allocation from measured or empirical values, checked by the error synthesis against the
expected result, and the allocation obtained through several iterations): pre-allocate, synthesise
(MC + linear), check against the requirement with a margin, scale the adjusted terms, repeat.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from insar_metrology.budget.allocation import DEFAULT_RULE, SOURCES, Allocation, allocation_from_sigma, sigma_by_source
from insar_metrology.budget.chain import Chain
from insar_metrology.budget.geometry import DOFS, LINKS, N_DOF
from insar_metrology.budget.sensitivity import ARCSEC, UM

__all__ = ['InversionResult', 'invert_allocation', 'InfeasibleError', 'IterationRow', 'IterationResult',
           'iterate_allocation']


class InfeasibleError(ValueError):
    """The fixed sources alone already exceed a requirement."""


@dataclass
class InversionResult:
    """The allocation and its linear check: ``predicted_k_sigma = (length [mm], angle [arcsec])``."""

    allocation: Allocation
    predicted_k_sigma: tuple[float, float]
    fixed_k_sigma: tuple[float, float]
    allocated: np.ndarray          # bool (42,)
    binding: list[str]             # per allocated DOF: 'length', 'angle' or 'cap'


def invert_allocation(chain: Chain, length_req_mm: float, angle_req_arcsec: float, confidence: float = 1.6,
                      *, base: Allocation | None = None, links: tuple[str, ...] | None = None,
                      source: str = 'measurement', margin: float = 0.95, cap_um: float = 1000.0,
                      cap_arcsec: float = 300.0) -> InversionResult:
    """
    Invert the requirements into a per-DOF budget for ``source`` (equal contribution, module doc).

    :param links: links whose DOFs are allocated (names from geometry.LINKS); default all 42 DOF.
    :param base: fixed sources (every source of ``base`` except ``source``); default none.
    :param margin: fraction of the requirement targeted, leaving room for the MC's statistical error.
    :param cap_um: cap of the 3-sigma allocation of a translation DOF [um]; ``cap_arcsec`` for angles.
    """
    if source not in SOURCES:
        raise ValueError(f'unknown source {source!r}')
    g = chain.sensitivities()
    k = confidence
    req = np.array([length_req_mm * 1e-3, angle_req_arcsec * ARCSEC]) * margin / k
    fixed = {s: np.zeros(N_DOF) for s in SOURCES}
    if base is not None:
        for s, v in sigma_by_source(base).items():
            if s != source:
                fixed[s] = v
    fixed_var = sum(v * v for v in fixed.values())
    f = (g * g) @ fixed_var
    rest = req * req - f
    if np.any(rest <= 0):
        bad = ['length', 'angle'][int(np.argmin(rest))]
        raise InfeasibleError(f'the fixed sources alone exceed the {bad} requirement')
    use = np.ones(N_DOF, dtype=bool) if links is None else np.array([d.link in links for d in DOFS])
    if links is not None:
        unknown = set(links) - set(LINKS)
        if unknown:
            raise ValueError(f'unknown links {sorted(unknown)} (allowed: {", ".join(LINKS)})')
    n = int(use.sum())
    cap = np.array([(cap_arcsec * ARCSEC if d.kind == 'angle' else cap_um * UM) / 3.0 for d in DOFS]) ** 2
    m = np.zeros(N_DOF)
    binding = []
    tiny = 1e-12 * np.max(np.abs(g), axis=1, keepdims=True)
    for j in np.flatnonzero(use):
        best, why = cap[j], 'cap'
        for o, name in enumerate(('length', 'angle')):
            if abs(g[o, j]) > tiny[o, 0]:
                v = rest[o] / (n * g[o, j] ** 2)
                if v < best:
                    best, why = v, name
        m[j] = best
        binding.append(why)
    sigma3 = {s: 3.0 * fixed[s] / np.array([ARCSEC if d.kind == 'angle' else UM for d in DOFS])
              for s in SOURCES}
    sigma3[source] = 3.0 * np.sqrt(m) / np.array([ARCSEC if d.kind == 'angle' else UM for d in DOFS])
    desc = (f'inverted: length {length_req_mm} mm, angle {angle_req_arcsec} arcsec at {k} sigma, '
            f'equal contribution, margin {margin}, source {source}')
    alloc = allocation_from_sigma(sigma3, desc)
    var = f + (g * g) @ m
    pred = (k * np.sqrt(var[0]) * 1e3, k * np.sqrt(var[1]) / ARCSEC)
    fixed_ks = (k * np.sqrt(f[0]) * 1e3, k * np.sqrt(f[1]) / ARCSEC)
    return InversionResult(alloc, (float(pred[0]), float(pred[1])), (float(fixed_ks[0]), float(fixed_ks[1])),
                           use, binding)


# -- the paper's Fig. 4 loop -----------------------------------------------------------------------
@dataclass
class IterationRow:
    """
    One pass of the loop: the allocation synthesised (``scale`` = cumulative factor on the adjusted
    terms relative to the pre-allocation), its MC and linear ``k``-sigma figures (length [mm], angle
    [arcsec]), the MC result over the target per output, the binding output and what was done.
    """

    iteration: int
    scale: float
    allocation: Allocation
    mc_k_sigma: tuple[float, float]
    linear_k_sigma: tuple[float, float]
    ratio: tuple[float, float]
    binding: str
    action: str

    def as_dict(self) -> dict:
        return dict(iteration=self.iteration, scale=self.scale, mc_length_mm=self.mc_k_sigma[0],
                    mc_angle_arcsec=self.mc_k_sigma[1], linear_length_mm=self.linear_k_sigma[0],
                    linear_angle_arcsec=self.linear_k_sigma[1], length_over_target=self.ratio[0],
                    angle_over_target=self.ratio[1], binding=self.binding, action=self.action)


@dataclass
class IterationResult:
    """The loop's rows, the final allocation and whether the requirement holds within the margin."""

    rows: list[IterationRow]
    allocation: Allocation
    converged: bool
    target_k_sigma: tuple[float, float]
    rule: str


def iterate_allocation(chain: Chain, length_req_mm: float, angle_req_arcsec: float, confidence: float = 1.6,
                       *, base: Allocation, rule: str = DEFAULT_RULE, sources: tuple[str, ...] = ('measurement',),
                       links: tuple[str, ...] | None = ('B1-T1', 'B2-T2'), margin: float = 0.95,
                       tol: float = 0.02, max_iter: int = 20, samples: int = 200_000,
                       seed: int = 0) -> IterationResult:
    """
    Paper B Fig. 4: pre-allocation, synthesis, check, adjustment, repeated.

    - **pre-allocation**: ``base`` (e.g. Table 5 on both B-T links);
    - **synthesis**: the exact-chain Monte Carlo of ``samples`` draws under ``rule`` with the same
      ``seed`` every pass (common random numbers: the check then moves smoothly with the
      allocation, not with sampling noise), and the linear ``J Sigma J^T`` twin;
    - **check**: target ``t_o = margin * req_o`` per output; ``q_o = MC_o / t_o``; the binding output
      is the one with the largest ``q_o``.  Accepted when ``1 - tol <= max q_o <= 1``: the
      requirement holds with the margin and the binding output uses at least ``1 - tol`` of it;
    - **adjustment**: the 3-sigma values of ``sources`` on ``links`` are multiplied by
      ``1 / q_binding`` (target over result of the binding output; the other output then stays
      below its target).  The fixed terms do not scale, so one pass under-corrects by their share
      and the loop converges geometrically.

    :raises InfeasibleError: when the adjusted terms contribute nothing (scaling cannot help).
    """
    from insar_metrology.budget.allocation import error_inputs, scale_sources
    from insar_metrology.budget.montecarlo import linear_budget, run_rule_montecarlo

    if not 0 < margin <= 1 or not 0 < tol < 1 or max_iter < 1:
        raise ValueError('need 0 < margin <= 1, 0 < tol < 1 and max_iter >= 1')
    req = np.array([length_req_mm, angle_req_arcsec], dtype=float)
    target = margin * req
    g = chain.sensitivities()
    moved = scale_sources(base, 2.0, sources, links)
    if np.allclose((g * g) @ error_inputs(moved, rule).sigma_si ** 2,
                   (g * g) @ error_inputs(base, rule).sigma_si ** 2, rtol=1e-12, atol=0.0):
        raise InfeasibleError(f'the adjusted terms ({", ".join(sources)} on '
                              f'{", ".join(links) if links else "all links"}) are zero in the pre-allocation')
    rows: list[IterationRow] = []
    scale = 1.0
    converged = False
    for it in range(max_iter + 1):
        alloc = scale_sources(base, scale, sources, links,
                              description=f'{base.description}; Fig. 4 loop pass {it}: {", ".join(sources)} '
                                          f'x{scale:.6g}, rule {rule}')
        mc = run_rule_montecarlo(chain, alloc, samples, rule=rule, confidence=confidence, seed=seed)
        lin = linear_budget(chain, alloc, confidence, rule=rule)
        res = np.array([mc.length_k_sigma_mm, mc.angle_k_sigma_arcsec])
        q = res / target
        b = int(np.argmax(q))
        name = ('length', 'angle')[b]
        if 1.0 - tol <= q[b] <= 1.0:
            action, converged = 'accept: holds with the margin', True
        elif it == max_iter:
            action = 'stop: max iterations'
        else:
            action = f'scale {", ".join(sources)} x{1.0 / q[b]:.4f} ({name} binds)'
        rows.append(IterationRow(it, scale, alloc, (float(res[0]), float(res[1])),
                                 (lin.length_k_sigma_mm, lin.angle_k_sigma_arcsec), (float(q[0]), float(q[1])),
                                 name, action))
        if converged or it == max_iter:
            break
        scale /= q[b]
    return IterationResult(rows, rows[-1].allocation, converged, (float(target[0]), float(target[1])), rule)
