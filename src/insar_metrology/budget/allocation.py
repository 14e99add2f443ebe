"""
Error allocation files (paper B Table 5): per link, per source, the 3-sigma error of each DOF.

YAML layout (``config/budget_*.yaml``), units in the key names, values 3-sigma as the paper gives
them::

    description: paper B Table 5 on both B-T links
    links:
      b1_t1:
        calibration: {x_um: 50, y_um: 50, z_um: 50, ax_arcsec: 5, ay_arcsec: 5, az_arcsec: 5}
        measurement: {x_um: 300, ...}
        thermal: {...}
        drift: {...}
      a1p_a1:                     # translation-only links take x_um, y_um, z_um only
        thermal: {x_um: 100, y_um: 100, z_um: 100}

Link keys: ``s_b1, b1_t1, t1_a1p, a1p_a1, s_b2, b2_t2, t2_a2p, a2p_a2`` (the paper's links (1), (2),
(3), (3+), (4), (5), (6), (6+)).  Translations are in the link's parent axes, angles are rotations of
the link's child frame in its own axes (:mod:`.geometry`).  Every source is an independent,
zero-mean normal error: ``calibration`` (ground calibration residual, systematic) and
``measurement``, ``thermal`` (force/thermal deformation), ``drift`` (long-term drift), random.  A
missing link or source is zero.  How the values become Monte Carlo inputs is the *rule*
(:func:`error_inputs`): ``physical`` (sigma = value / 3, sources root-sum-square, calibration drawn
per sample) or ``paper`` (section 5 as written: the random terms summed and used as sigma,
calibration one offset per run).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from insar_metrology.core.configtools import ConfigError, dump_yaml, load_dataclass, spec, to_mapping
from insar_metrology.budget.geometry import DOFS, LINKS, N_DOF
from insar_metrology.budget.sensitivity import ARCSEC, UM

__all__ = ['SOURCES', 'LINK_KEYS', 'Sigma3', 'Sigma3Position', 'SourcesFull', 'SourcesPosition',
           'LinksAllocation', 'Allocation', 'load_allocation', 'sigma_by_source', 'sigma_total',
           'allocation_from_sigma', 'dump_allocation', 'paper_b_allocation', 'ConfigError',
           'RULES', 'DEFAULT_RULE', 'RANDOM_SOURCES', 'SYSTEMATIC_SOURCES', 'ErrorInputs', 'error_inputs',
           'scale_sources']

SOURCES = ('calibration', 'measurement', 'thermal', 'drift')
#: YAML key of each link, in geometry.LINKS order
LINK_KEYS = ('s_b1', 'b1_t1', 't1_a1p', 'a1p_a1', 's_b2', 'b2_t2', 't2_a2p', 'a2p_a2')
_LINK_OF_KEY = dict(zip(LINK_KEYS, LINKS))
_NONNEG = dict(range=(0.0, 1.0e7))


@dataclass(frozen=True)
class Sigma3:
    """3-sigma errors of a 6-DOF link: translations [um] (parent axes), rotations [arcsec] (child axes)."""

    x_um: float = spec(0.0, unit='um', doc='translation X, 3 sigma', **_NONNEG)
    y_um: float = spec(0.0, unit='um', doc='translation Y, 3 sigma', **_NONNEG)
    z_um: float = spec(0.0, unit='um', doc='translation Z, 3 sigma', **_NONNEG)
    ax_arcsec: float = spec(0.0, unit='arcsec', doc='rotation about x (Jx), 3 sigma', **_NONNEG)
    ay_arcsec: float = spec(0.0, unit='arcsec', doc='rotation about y (Jy), 3 sigma', **_NONNEG)
    az_arcsec: float = spec(0.0, unit='arcsec', doc='rotation about z (Jz), 3 sigma', **_NONNEG)

    def sigma_si(self) -> np.ndarray:
        """1-sigma values in SI, shape (6,): [m, m, m, rad, rad, rad]."""
        return np.array([self.x_um * UM, self.y_um * UM, self.z_um * UM, self.ax_arcsec * ARCSEC,
                         self.ay_arcsec * ARCSEC, self.az_arcsec * ARCSEC]) / 3.0


@dataclass(frozen=True)
class Sigma3Position:
    """3-sigma errors of a translation-only link (A' -> A) [um], A' axes."""

    x_um: float = spec(0.0, unit='um', doc='translation X, 3 sigma', **_NONNEG)
    y_um: float = spec(0.0, unit='um', doc='translation Y, 3 sigma', **_NONNEG)
    z_um: float = spec(0.0, unit='um', doc='translation Z, 3 sigma', **_NONNEG)

    def sigma_si(self) -> np.ndarray:
        """1-sigma values [m], shape (3,)."""
        return np.array([self.x_um, self.y_um, self.z_um]) * UM / 3.0


def _sources(kind: type) -> type:
    fields = [(s, kind, spec(kind(), doc=f'{s} error, 3 sigma')) for s in SOURCES]
    return dataclasses.make_dataclass(f'Sources{"Full" if kind is Sigma3 else "Position"}', fields,
                                      frozen=True)


SourcesFull = _sources(Sigma3)
SourcesFull.__doc__ = 'The four error sources of a 6-DOF link.'
SourcesPosition = _sources(Sigma3Position)
SourcesPosition.__doc__ = 'The four error sources of a translation-only link.'

LinksAllocation = dataclasses.make_dataclass(
    'LinksAllocation',
    [(k, SourcesPosition if k.endswith('a1') or k.endswith('a2') else SourcesFull,
      spec((SourcesPosition if k.endswith('a1') or k.endswith('a2') else SourcesFull)(),
           doc=f'link {_LINK_OF_KEY[k]}')) for k in LINK_KEYS],
    frozen=True)
LinksAllocation.__doc__ = 'Per-link allocations; a link left out has zero error.'


@dataclass(frozen=True)
class Allocation:
    """An error allocation: 3-sigma values per link, source and DOF (paper B Table 5 layout)."""

    description: str = spec('', doc='free text')
    links: LinksAllocation = spec(LinksAllocation(), doc='per-link allocations')


def load_allocation(path: str | Path) -> Allocation:
    """Load and validate an allocation YAML file (raises :class:`ConfigError` naming file and key)."""
    return load_dataclass(Allocation, path)


def sigma_by_source(alloc: Allocation) -> dict[str, np.ndarray]:
    """1-sigma of every DOF per source, SI (m, rad): ``{source: shape (42,)}`` in geometry.DOFS order."""
    out = {}
    for src in SOURCES:
        parts = [getattr(getattr(alloc.links, k), src).sigma_si() for k in LINK_KEYS]
        out[src] = np.concatenate(parts)
        assert out[src].shape == (N_DOF,)
    return out


def sigma_total(alloc: Allocation) -> np.ndarray:
    """
    1-sigma of every DOF, all sources combined, SI, shape (42,).  The sources of one DOF are
    independent zero-mean normals, so their sum is one normal with the summed variance.
    """
    by = sigma_by_source(alloc)
    return np.sqrt(sum(v * v for v in by.values()))


# -- how an allocation becomes Monte Carlo inputs: the one home of the rule ------------------------
#: ``physical``: every source an independent normal with sigma = (3-sigma value) / 3, drawn per sample
#: (today's behaviour).  ``paper``: paper B section 5 as written, "代入表5中分配的随机误差项之和作为对应
#: 坐标系间的误差输入" (the sum of the random error terms allocated in Table 5 is the error input
#: between the frames) and "利用 Matlab 提供的 random() 函数,产生服从标准正态分布的随机数序列以代表随机
#: 误差" (standard-normal numbers represent the random error): per DOF the per-sample sigma is the
#: *sum* measurement + thermal + drift of the Table-5 values, used as printed (a standard normal times
#: the input); the calibration residual, "系统误差主要考虑地面标定残差" (the systematic error is mainly
#: the ground-calibration residual), is one offset per run, the same for every sample (it shifts
#: the mean, not the std the paper reports).
RULES = ('physical', 'paper')
DEFAULT_RULE = 'physical'
RANDOM_SOURCES = ('measurement', 'thermal', 'drift')
SYSTEMATIC_SOURCES = ('calibration',)


@dataclass(frozen=True)
class ErrorInputs:
    """
    What the Monte Carlo draws, per DOF, SI (m, rad), geometry.DOFS order:

    - ``sigma_si`` (42,): 1-sigma of the per-sample draw (a standard normal times this);
    - ``systematic_si`` (42,): 1-sigma of the one offset drawn per run and added to every sample
      (zeros under ``physical``, where calibration is drawn per sample);
    - ``variance_parts``: per source (42,), an additive split of ``sigma_si**2`` (squares under
      ``physical``; ``a_s * sum_s a_s`` under ``paper``, whose sources add linearly);
    - ``systematic_parts``: per source (42,), the same for ``systematic_si**2``.
    """

    rule: str
    sigma_si: np.ndarray
    systematic_si: np.ndarray
    variance_parts: dict
    systematic_parts: dict


def error_inputs(alloc: Allocation, rule: str = DEFAULT_RULE) -> ErrorInputs:
    """The per-DOF inputs of ``alloc`` under ``rule`` (:data:`RULES`, module comment above)."""
    by = sigma_by_source(alloc)                       # (3-sigma value) / 3, SI
    zero = np.zeros(N_DOF)
    if rule == 'physical':
        parts = {s: by[s] * by[s] for s in SOURCES}
        return ErrorInputs(rule, np.sqrt(sum(parts.values())), zero.copy(), parts,
                           {s: zero.copy() for s in SOURCES})
    if rule == 'paper':
        face = {s: 3.0 * by[s] for s in SOURCES}      # the Table-5 figures as printed, SI
        total = sum(face[s] for s in RANDOM_SOURCES)
        parts = {s: (face[s] * total if s in RANDOM_SOURCES else zero.copy()) for s in SOURCES}
        sys_total = sum(face[s] for s in SYSTEMATIC_SOURCES)
        sys_parts = {s: (face[s] * sys_total if s in SYSTEMATIC_SOURCES else zero.copy()) for s in SOURCES}
        return ErrorInputs(rule, total, sys_total, parts, sys_parts)
    raise ValueError(f'unknown rule {rule!r} (--rule: one of {", ".join(RULES)})')


def scale_sources(alloc: Allocation, factor: float | np.ndarray, sources: tuple[str, ...] = ('measurement',),
                  links: tuple[str, ...] | None = None, description: str | None = None) -> Allocation:
    """
    ``alloc`` with the 3-sigma values of ``sources`` on ``links`` (geometry.LINKS names; default all)
    multiplied by ``factor`` (a scalar or a (42,) array); everything else unchanged.
    """
    unknown = set(sources) - set(SOURCES)
    if unknown:
        raise ValueError(f'unknown sources {sorted(unknown)} (allowed: {", ".join(SOURCES)})')
    if links is not None and set(links) - set(LINKS):
        raise ValueError(f'unknown links {sorted(set(links) - set(LINKS))} (allowed: {", ".join(LINKS)})')
    units = np.array([ARCSEC if d.kind == 'angle' else UM for d in DOFS])
    use = np.array([links is None or d.link in links for d in DOFS])
    f = np.where(use, np.broadcast_to(np.asarray(factor, dtype=float), (N_DOF,)), 1.0)
    sigma3 = {s: 3.0 * v / units * (f if s in sources else 1.0) for s, v in sigma_by_source(alloc).items()}
    return allocation_from_sigma(sigma3, alloc.description if description is None else description)


def allocation_from_sigma(sigma3_by_source: dict[str, np.ndarray], description: str = '') -> Allocation:
    """
    Build an :class:`Allocation` from 3-sigma values in display units per source
    (``{source: shape (42,)}``, um for positions and arcsec for angles, geometry.DOFS order).
    """
    links = {}
    for li, key in enumerate(LINK_KEYS):
        link = LINKS[li]
        idx = [d.index for d in DOFS if d.link == link]
        per_src = {}
        for src in SOURCES:
            v = np.asarray(sigma3_by_source.get(src, np.zeros(N_DOF)), dtype=float)[idx]
            names = ('x_um', 'y_um', 'z_um', 'ax_arcsec', 'ay_arcsec', 'az_arcsec')[:len(idx)]
            cls = Sigma3 if len(idx) == 6 else Sigma3Position
            per_src[src] = cls(**{n: float(x) for n, x in zip(names, v)})
        cls = SourcesFull if len(idx) == 6 else SourcesPosition
        links[key] = cls(**per_src)
    return Allocation(description=description, links=LinksAllocation(**links))


def dump_allocation(alloc: Allocation, path: str | Path, header: str = '') -> None:
    """Write ``alloc`` as YAML that :func:`load_allocation` reads back (zero links/sources omitted)."""
    data = to_mapping(alloc)
    links = {}
    for key, srcs in data['links'].items():
        kept = {s: {k: v for k, v in vals.items()} for s, vals in srcs.items() if any(vals.values())}
        if kept:
            links[key] = kept
    text = dump_yaml({'description': data['description'], 'links': links}, default_flow_style=None, width=120)
    if header:
        text = ''.join(f'# {line}\n' if line else '#\n' for line in header.splitlines()) + text
    Path(path).write_text(text, encoding='utf-8')


def paper_b_allocation() -> Allocation:
    """Paper B Table 5 (B1-T1, 3-sigma) applied to both B-T links, every other link zero."""
    from insar_metrology.budget.paper import TABLE5_B1_T1

    names = ('x_um', 'y_um', 'z_um', 'ax_arcsec', 'ay_arcsec', 'az_arcsec')
    bt = SourcesFull(**{s: Sigma3(**dict(zip(names, v))) for s, v in TABLE5_B1_T1.items()})
    return Allocation(description='paper B Table 5 on both B-T links (3-sigma), other links zero',
                      links=LinksAllocation(b1_t1=bt, b2_t2=bt))
