"""
The campaign spec: a YAML file naming a base scenario, the number of cases, the dispersions, the
master seed and the retention policy, validated like the scenario files (every error names the
file and the key).

Layout (see ``config/campaign_srtm_dispersed.yaml`` and ``docs/campaign.md``)::

    name: srtm_dispersed
    scenario: srtm.yaml            # relative to the spec file
    cases: 1000
    seed: 15                       # master seed
    runs_per_case: 1               # noise runs of each case (one batched core call)
    chunk_size: 25                 # cases per Dask task (not part of the spec's identity)
    set:                           # overrides of the base scenario, dotted keys
      simulation.duration_s: 30.0
    dispersions:                   # each: normal / uniform / truncnormal about the nominal value
      - {key: mast.frequencies_hz[0], dist: normal, sigma: 0.05, relative: true}
      - {key: laser.sigma_m, dist: uniform, low: -2.0e-4, high: 2.0e-4}
    retain:                        # full time series for these cases (summaries for all)
      indices: [0]
      worst: {metric: length_rmse_mm, k: 5}
      percentile: {metric: length_rmse_mm, q: [50.0, 95.0]}

A dispersion's target is any float of :class:`ScenarioConfig` (``laser.sigma_m``) or an element
of a float list (``mast.frequencies_hz[0]``): modal frequencies and damping, structural errors,
sensor sigma, mast length, install angles and the filter's own model (``filter.frequency_scale``,
``filter.damping_scale``, ``filter.process_noise_scale``).  A drawn value outside the key's
range fails that case (recorded with its reason), not the campaign.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from insar_metrology.core.config import ScenarioConfig, load_scenario
from insar_metrology.core.configtools import (ConfigError, field_specs, from_mapping, load_yaml_mapping,
                                              replace_path, spec, to_mapping)

__all__ = ['DispersionConfig', 'WorstConfig', 'PercentileConfig', 'RetainConfig', 'CampaignConfig',
           'Dispersion', 'CampaignSpec', 'load_campaign', 'spec_from_mapping', 'case_seeds',
           'case_draws', 'case_scenario', 'spec_from_identity', 'identity_digest', 'schema_changes', 'spec_keys',
           'METRICS']

#: The per-case summary metrics (columns of ``cases.parquet``), from the core simulation's metrics.
METRICS = ('length_rmse_mm', 'baseline_angle_rmse_arcsec', 'pointing_rmse_arcsec',
           'position_rmse_mm_x', 'position_rmse_mm_y', 'position_rmse_mm_z',
           'pointing_rmse_arcsec_x', 'pointing_rmse_arcsec_y', 'pointing_rmse_arcsec_z',
           'length_sigma_filter_mm', 'baseline_angle_sigma_filter_arcsec', 'pointing_sigma_filter_arcsec',
           'nees_fraction_in_band', 'nis_fraction_in_band', 'nees_mean', 'nis_mean_per_dof',
           'crlb_ratio_length', 'crlb_ratio_baseline_angle', 'crlb_ratio_pointing',
           'structural_length_rms_mm', 'rejected_camera', 'rejected_laser')

_KEY_RE = re.compile(r'([A-Za-z_][A-Za-z0-9_.]*?)(?:\[(\d+)\])?\Z')


@dataclass(frozen=True)
class DispersionConfig:
    """One dispersion: ``value = nominal + d`` (``relative``: ``nominal * (1 + d)``), ``d`` drawn."""

    key: str = spec('', doc='dotted scenario key, an element by index: mast.frequencies_hz[0]')
    dist: str = spec('normal', choices=('normal', 'uniform', 'truncnormal'), doc='distribution of d')
    sigma: float = spec(0.0, range=(0.0, 1e9), doc='normal, truncnormal: 1 sigma of d')
    low: float = spec(0.0, doc='uniform, truncnormal: lower bound of d')
    high: float = spec(0.0, doc='uniform, truncnormal: upper bound of d')
    relative: bool = spec(False, doc='d is a fraction of the nominal value')


@dataclass(frozen=True)
class WorstConfig:
    """Retain the ``k`` cases of the largest ``metric``."""

    metric: str = spec('length_rmse_mm', choices=METRICS)
    k: int = spec(0, range=(0, 10**6))


@dataclass(frozen=True)
class PercentileConfig:
    """Retain the case nearest each percentile ``q`` of ``metric``."""

    metric: str = spec('length_rmse_mm', choices=METRICS)
    q: tuple[float, ...] = spec((), range=(0.0, 100.0))


@dataclass(frozen=True)
class RetainConfig:
    """Which cases keep their full time series (every case keeps its summary metrics)."""

    indices: tuple[int, ...] = spec((), range=(0, 10**9))
    worst: WorstConfig = spec(WorstConfig())
    percentile: PercentileConfig = spec(PercentileConfig())


@dataclass(frozen=True)
class CampaignConfig:
    """The scalar part of a campaign spec (``dispersions`` and ``set`` are read beside it)."""

    name: str = spec('campaign', doc='campaign name')
    scenario: str = spec('', doc='base scenario file, relative to the spec file')
    cases: int = spec(1, range=(1, 10**9), doc='number of cases')
    seed: int = spec(0, range=(0, 2**63 - 1), doc='master seed (SeedSequence entropy)')
    runs_per_case: int = spec(1, range=(1, 10**6), doc='noise runs of each case')
    chunk_size: int = spec(25, range=(1, 10**6), doc='cases per task')
    divergence_nees_mean: float = spec(0.0, range=(0.0, 1e30),
                                       doc='a case whose mean NEES exceeds this has diverged (0: off)')
    retain: RetainConfig = spec(RetainConfig())


@dataclass(frozen=True)
class Dispersion:
    """A validated dispersion: the scenario ``path``, the element ``index`` (or None) and its law."""

    key: str
    path: str
    index: int | None
    law: DispersionConfig


@dataclass(frozen=True)
class CampaignSpec:
    """A validated campaign: its settings, the base scenario (overrides applied) and the dispersions."""

    config: CampaignConfig
    base: ScenarioConfig
    dispersions: tuple[Dispersion, ...]
    overrides: tuple[tuple[str, Any], ...]
    source: str

    def identity(self) -> dict:
        """What makes two campaigns the same (the chunk size does not): a plain mapping."""
        cfg = to_mapping(self.config)
        cfg.pop('chunk_size')
        return {'campaign': cfg, 'base': to_mapping(self.base),
                'dispersions': [to_mapping(d.law) for d in self.dispersions],
                'overrides': [[k, v] for k, v in self.overrides]}

    def digest(self) -> str:
        """sha256 of :meth:`identity` (:func:`identity_digest`)."""
        return identity_digest(self.identity())


def identity_digest(identity: Mapping) -> str:
    """sha256 of a spec identity mapping, as canonical JSON."""
    text = json.dumps(identity, sort_keys=True, separators=(',', ':'))
    return hashlib.sha256(text.encode()).hexdigest()


def schema_changes(stored: Any, current: Any, prefix: str = '') -> list[str]:
    """The dotted keys present in one mapping and not the other (``+key``: new here, ``-key``: gone)."""
    if not isinstance(stored, Mapping) or not isinstance(current, Mapping):
        return []
    out = [f'+{prefix}{k}' for k in current if k not in stored] + [f'-{prefix}{k}' for k in stored if k not in current]
    for k in stored:
        if k in current:
            out += schema_changes(stored[k], current[k], f'{prefix}{k}.')
    return sorted(out)


def _field_table() -> dict[str, tuple[Any, Any]]:
    return {name: (tp, default) for name, tp, default, _ in field_specs(ScenarioConfig)}


def _dispersion(item: Any, i: int, base: ScenarioConfig, source: str) -> Dispersion:
    where = f'dispersions[{i}]'
    law = from_mapping(DispersionConfig, item, source=source, prefix=where)
    m = _KEY_RE.match(law.key)
    if not law.key or m is None:
        raise ConfigError(f'{source}: {where}.key: {law.key!r} is not a dotted scenario key '
                          '(e.g. mast.frequencies_hz[0])')
    path, index = m.group(1), None if m.group(2) is None else int(m.group(2))
    table = _field_table()
    if path not in table:
        raise ConfigError(f'{source}: {where}.key: {path!r} is not a scenario key')
    tp = table[path][0]
    value = base
    for part in path.split('.'):
        value = getattr(value, part)
    if typing.get_origin(tp) is tuple and typing.get_args(tp)[0] is float:
        if index is None:
            raise ConfigError(f'{source}: {where}.key: {path} is a list; name an element, e.g. {path}[0]')
        if index >= len(value):
            raise ConfigError(f'{source}: {where}.key: index {index} outside {path} '
                              f'({len(value)} elements)')
    elif tp is not float:
        raise ConfigError(f'{source}: {where}.key: {path} is not a float (only floats are dispersed)')
    elif index is not None:
        raise ConfigError(f'{source}: {where}.key: {path} is not a list; drop the index')
    if law.dist in ('uniform', 'truncnormal'):
        for bound in ('low', 'high'):
            if bound not in item:                   # (the dataclass default 0.0 would silently be a bound)
                raise ConfigError(f'{source}: {where}.{bound}: required for {law.dist}')
    if law.dist in ('uniform', 'truncnormal') and not law.low < law.high:
        raise ConfigError(f'{source}: {where}.low: {law.low} must be below {where}.high {law.high}')
    if law.dist in ('normal', 'truncnormal') and law.sigma <= 0.0:
        raise ConfigError(f'{source}: {where}.sigma: must be > 0 for {law.dist}')
    return Dispersion(law.key, path, index, law)


def _with_overrides(base: ScenarioConfig, overrides: Mapping, source: str) -> ScenarioConfig:
    """The base scenario with the dotted-key ``overrides`` applied together (cross-field checks see them all)."""
    data = to_mapping(base)
    for key, value in overrides.items():
        node, parts = data, str(key).split('.')
        for j, part in enumerate(parts):
            if not isinstance(node, dict) or part not in node:
                raise ConfigError(f'{source}: set.{key}: unknown scenario key {".".join(parts[:j + 1])!r}')
            if j < len(parts) - 1:
                node = node[part]
        if isinstance(node[parts[-1]], dict):
            raise ConfigError(f'{source}: set.{key}: a section, not a value')
        node[parts[-1]] = value
    return from_mapping(ScenarioConfig, data, source=f'{source}: set')


#: The top-level keys of a spec read beside :class:`CampaignConfig` (not its fields), each with the factory
#: of its default; with the fields, they are every allowed top-level key (:func:`spec_keys`).
_SIDE_KEYS: dict[str, type] = {'set': dict, 'dispersions': list}


def spec_keys() -> tuple[str, ...]:
    """Every allowed top-level key of a spec: the fields of :class:`CampaignConfig`, then :data:`_SIDE_KEYS`."""
    return tuple(f.name for f in dataclasses.fields(CampaignConfig)) + tuple(_SIDE_KEYS)


def spec_from_mapping(data: Mapping, source: str, base_dir: Path) -> CampaignSpec:
    """Validate a campaign mapping (as read from ``source``); the scenario path is relative to ``base_dir``."""
    if not isinstance(data, Mapping):
        raise ConfigError(f'{source}: expected a mapping, got {type(data).__name__}')
    allowed = spec_keys()
    for name in data:
        if name not in allowed:
            raise ConfigError(f'{source}: {name}: unknown key (allowed: {", ".join(allowed)})')
    data = dict(data)
    side = {k: data.pop(k) if k in data else factory() for k, factory in _SIDE_KEYS.items()}
    overrides, dispersions = side['set'], side['dispersions']
    config = from_mapping(CampaignConfig, data, source=source)
    if not config.scenario:
        raise ConfigError(f'{source}: scenario: required (the base scenario file)')
    if not isinstance(overrides, Mapping):
        raise ConfigError(f'{source}: set: expected a mapping of dotted keys to values')
    if not isinstance(dispersions, list):
        raise ConfigError(f'{source}: dispersions: expected a list')
    base = _with_overrides(load_scenario(base_dir / config.scenario), overrides, source)
    out = tuple(_dispersion(item, i, base, source) for i, item in enumerate(dispersions))
    keys = [d.key for d in out]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise ConfigError(f'{source}: dispersions: {dup[0]} is dispersed twice')
    bad = [i for i in config.retain.indices if i >= config.cases]
    if bad:
        raise ConfigError(f'{source}: retain.indices: case {bad[0]} outside 0..{config.cases - 1}')
    return CampaignSpec(config, base, out, tuple((str(k), v) for k, v in overrides.items()), source)


def load_campaign(path: str | Path) -> CampaignSpec:
    """Load and validate a campaign spec file; errors name the file and the key."""
    path = Path(path)
    return spec_from_mapping(load_yaml_mapping(path), str(path), path.parent)


def case_seeds(master: int, index: int) -> tuple[np.random.SeedSequence, int]:
    """
    The case's two seeds, from ``SeedSequence(master).spawn(...)[index]`` (spawn key ``(index,)``):
    its child ``(index, 0)`` draws the dispersions, and the scenario seed (< 2**63, the core's
    streams) is generated from its child ``(index, 1)``.
    """
    disp = np.random.SeedSequence(int(master), spawn_key=(int(index), 0))
    sim = np.random.SeedSequence(int(master), spawn_key=(int(index), 1))
    return disp, int(sim.generate_state(1, np.uint64)[0] >> np.uint64(1))


def _draw(law: DispersionConfig, rng: np.random.Generator) -> float:
    if law.dist == 'normal':
        return float(law.sigma * rng.standard_normal())
    if law.dist == 'uniform':
        return float(rng.uniform(law.low, law.high))
    from scipy.stats import truncnorm
    u = rng.random()
    return float(law.sigma * truncnorm.ppf(u, law.low / law.sigma, law.high / law.sigma))


def _nominal(cfg: ScenarioConfig, path: str) -> Any:
    value = cfg
    for part in path.split('.'):
        value = getattr(value, part)
    return value


def case_draws(cs: CampaignSpec, index: int) -> tuple[int, dict[str, float]]:
    """
    Case ``index``'s scenario seed and dispersed values (each dispersion in spec order draws one
    number from the case's own generator; ``relative`` ones scale the nominal).
    """
    disp_seq, seed = case_seeds(cs.config.seed, index)
    rng = np.random.default_rng(disp_seq)
    values: dict[str, float] = {}
    for d in cs.dispersions:
        delta = _draw(d.law, rng)
        nominal = _nominal(cs.base, d.path)
        old = nominal if d.index is None else nominal[d.index]
        values[d.key] = float(old * (1.0 + delta) if d.law.relative else old + delta)
    return seed, values


def case_scenario(cs: CampaignSpec, index: int, seed: int, values: Mapping[str, float]) -> ScenarioConfig:
    """
    The scenario of case ``index``: the base with the drawn ``values`` and the case's ``seed``.

    :raises ConfigError: a drawn value outside its key's range (the message names the key).
    """
    cfg = cs.base
    for d in cs.dispersions:
        nominal = _nominal(cfg, d.path)
        new = values[d.key]
        value = new if d.index is None else tuple(new if j == d.index else v for j, v in enumerate(nominal))
        cfg = replace_path(cfg, d.path, value, source=f'case {index}: dispersions ({d.key})')
    return dataclasses.replace(cfg, simulation=dataclasses.replace(cfg.simulation, seed=seed))


def spec_from_identity(identity: Mapping, source: str) -> CampaignSpec:
    """Rebuild a spec from its :meth:`CampaignSpec.identity` (as an archive's ``campaign.yaml`` holds it)."""
    if not isinstance(identity, Mapping) or not {'campaign', 'base', 'dispersions', 'overrides'} <= set(identity):
        raise ConfigError(f'{source}: spec: expected campaign, base, dispersions and overrides')
    config = from_mapping(CampaignConfig, identity['campaign'], source=source, prefix='spec.campaign')
    base = from_mapping(ScenarioConfig, identity['base'], source=source, prefix='spec.base')
    disp = tuple(_dispersion(item, i, base, source) for i, item in enumerate(identity['dispersions']))
    overrides = tuple((str(k), v) for k, v in identity['overrides'])
    return CampaignSpec(config, base, disp, overrides, source)
