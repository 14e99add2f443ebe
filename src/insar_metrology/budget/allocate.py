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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .allocation import SOURCES, Allocation, allocation_from_sigma, sigma_by_source
from .chain import Chain
from .geometry import DOFS, LINKS, N_DOF
from .sensitivity import ARCSEC, UM

__all__ = ['InversionResult', 'invert_allocation', 'InfeasibleError']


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
