"""The campaign spec: validation naming the file and the key, and the per-case seeds and draws."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from insar_metrology.campaign.spec import (CampaignSpec, case_draws, case_scenario, case_seeds, load_campaign,
                                           spec_from_identity)
from insar_metrology.core.configtools import ConfigError, dump_yaml, parse_yaml

ROOT = Path(__file__).resolve().parents[2]
SMALL = ROOT / 'config' / 'campaign_paper_a_small.yaml'
SRTM = ROOT / 'config' / 'campaign_srtm_dispersed.yaml'


def _spec(tmp_path: Path, **changes) -> Path:
    data = parse_yaml(SMALL.read_text())
    data['scenario'] = str(ROOT / 'config' / 'paper_a.yaml')
    data.update(changes)
    path = tmp_path / 'spec.yaml'
    path.write_text(dump_yaml(data))
    return path


def test_the_shipped_specs_load():
    for path in (SMALL, SRTM):
        cs = load_campaign(path)
        assert isinstance(cs, CampaignSpec) and cs.config.cases >= 40 and cs.dispersions
    cs = load_campaign(SMALL)
    assert cs.base.simulation.duration_s == 10.0 and cs.base.simulation.settle_s == 5.0
    assert [d.key for d in cs.dispersions][:2] == ['mast.frequencies_hz[0]', 'mast.damping[1]']


@pytest.mark.parametrize('changes, message', [
    ({'cazes': 3}, 'cazes: unknown key (allowed: name, scenario, cases,'),
    ({'cases': 0}, 'cases: value 0 is out of range [1, 1000000000]'),
    ({'dispersions': [{'key': 'mast.frequency_hz[0]', 'sigma': 1.0}]},
     "dispersions[0].key: 'mast.frequency_hz' is not a scenario key"),
    ({'dispersions': [{'key': 'mast.frequencies_hz', 'sigma': 1.0}]},
     'dispersions[0].key: mast.frequencies_hz is a list; name an element, e.g. mast.frequencies_hz[0]'),
    ({'dispersions': [{'key': 'mast.frequencies_hz[5]', 'sigma': 1.0}]},
     'dispersions[0].key: index 5 outside mast.frequencies_hz (5 elements)'),
    ({'dispersions': [{'key': 'filter.kind', 'sigma': 1.0}]},
     'dispersions[0].key: filter.kind is not a float (only floats are dispersed)'),
    ({'dispersions': [{'key': 'laser.sigma_m', 'dist': 'cauchy', 'sigma': 1.0}]},
     "dispersions[0].dist: 'cauchy' is not one of ['normal', 'uniform', 'truncnormal']"),
    ({'dispersions': [{'key': 'laser.sigma_m', 'dist': 'uniform', 'low': 1.0, 'high': 1.0}]},
     'dispersions[0].low: 1.0 must be below dispersions[0].high 1.0'),
    ({'dispersions': [{'key': 'laser.sigma_m', 'dist': 'normal'}]},
     'dispersions[0].sigma: must be > 0 for normal'),
    ({'dispersions': [{'key': 'laser.sigma_m', 'sigma': 1e-4, 'spread': 2}]},
     'dispersions[0].spread: unknown key'),
    ({'retain': {'indices': [40]}}, 'retain.indices: case 40 outside 0..39'),
    ({'retain': {'worst': {'metric': 'speed', 'k': 2}}}, "retain.worst.metric: 'speed' is not one of"),
    ({'set': {'simulation.durration_s': 3.0}}, "set.simulation.durration_s: unknown scenario key "
                                               "'simulation.durration_s'"),
    ({'set': {'simulation.duration_s': 'long'}}, 'set: simulation.duration_s: expected float, got str'),
])
def test_errors_name_the_file_and_the_key(tmp_path, changes, message):
    path = _spec(tmp_path, **changes)
    with pytest.raises(ConfigError, match='^' + re.escape(f'{path}: {message}')):
        load_campaign(path)


def test_a_missing_scenario_is_named(tmp_path):
    path = _spec(tmp_path, scenario=str(tmp_path / 'nope.yaml'))
    with pytest.raises(ConfigError, match=re.escape(f'{tmp_path / "nope.yaml"}: cannot read config file')):
        load_campaign(path)


def test_case_seeds_are_the_seed_sequence_spawn():
    """Case i's seeds are the children of SeedSequence(master).spawn(n)[i], whatever n."""
    master = 15
    kids = np.random.SeedSequence(master).spawn(12)
    for i in (0, 7, 11):
        disp, seed = case_seeds(master, i)
        grand = kids[i].spawn(2)
        assert (disp.generate_state(4) == grand[0].generate_state(4)).all()
        assert seed == int(grand[1].generate_state(1, np.uint64)[0] >> np.uint64(1))
        assert 0 <= seed < 2 ** 63
    assert len({case_seeds(master, i)[1] for i in range(1000)}) == 1000


def test_draws_follow_their_laws():
    cs = load_campaign(SMALL)
    f0 = cs.base.mast.frequencies_hz[0]
    z1 = cs.base.mast.damping[1]
    s0 = cs.base.laser.sigma_m
    draws = [case_draws(cs, i)[1] for i in range(2000)]
    f = np.array([d['mast.frequencies_hz[0]'] for d in draws])
    z = np.array([d['mast.damping[1]'] for d in draws])
    s = np.array([d['laser.sigma_m'] for d in draws])
    k = np.array([d['filter.frequency_scale'] for d in draws])
    assert abs(f.mean() / f0 - 1) < 4 * 0.05 / np.sqrt(2000) and abs(f.std() / f0 / 0.05 - 1) < 0.1
    assert z.min() >= 0.5 * z1 and z.max() <= 1.5 * z1 and abs(z.mean() / z1 - 1) < 0.03
    assert s.min() >= 0.5 * s0 and s.max() <= 1.5 * s0                      # truncated at +-2.5 sigma
    assert abs(k.mean() - 1.0) < 4 * 0.02 / np.sqrt(2000)
    cfg = case_scenario(cs, 3, *case_draws(cs, 3))
    assert cfg.mast.frequencies_hz[0] == draws[3]['mast.frequencies_hz[0]']
    assert cfg.mast.frequencies_hz[1:] == cs.base.mast.frequencies_hz[1:]
    assert cfg.filter.frequency_scale == draws[3]['filter.frequency_scale']
    assert cfg.simulation.seed == case_seeds(cs.config.seed, 3)[1]


def test_a_drawn_value_out_of_range_names_the_key(tmp_path):
    cs = load_campaign(_spec(tmp_path, dispersions=[{'key': 'laser.sigma_m', 'sigma': 1e-3}]))
    bad = next(i for i in range(100) if case_draws(cs, i)[1]['laser.sigma_m'] <= 0)
    with pytest.raises(ConfigError, match=re.escape(f'case {bad}: dispersions (laser.sigma_m): laser.sigma_m: value')):
        case_scenario(cs, bad, *case_draws(cs, bad))


def test_identity_round_trips_through_yaml():
    """campaign.yaml rebuilds the same spec (same digest); the chunk size is not part of it."""
    cs = load_campaign(SMALL)
    again = spec_from_identity(parse_yaml(dump_yaml(cs.identity())), 'x')
    assert again.digest() == cs.digest() and again.base == cs.base
    assert [d.law for d in again.dispersions] == [d.law for d in cs.dispersions]
    import dataclasses
    other = dataclasses.replace(cs, config=dataclasses.replace(cs.config, chunk_size=3))
    assert other.digest() == cs.digest()
    moved = dataclasses.replace(cs, config=dataclasses.replace(cs.config, seed=16))
    assert moved.digest() != cs.digest()


def test_an_unknown_top_level_key_lists_every_allowed_key(tmp_path):
    """The allowed list is every key a spec may hold, ``set`` and ``dispersions`` included (spec_keys)."""
    from insar_metrology.campaign.spec import spec_keys

    assert spec_keys() == ('name', 'scenario', 'cases', 'seed', 'runs_per_case', 'chunk_size',
                           'divergence_nees_mean', 'retain', 'set', 'dispersions')
    path = _spec(tmp_path, casez=4)
    with pytest.raises(ConfigError) as err:
        load_campaign(path)
    assert str(err.value) == (f'{path}: casez: unknown key (allowed: name, scenario, cases, seed, runs_per_case, '
                              'chunk_size, divergence_nees_mean, retain, set, dispersions)')
    assert load_campaign(_spec(tmp_path, **{k: parse_yaml(SMALL.read_text())[k] for k in ('set', 'dispersions')}))


@pytest.mark.parametrize('law, message', [
    ({'dist': 'uniform', 'low': -0.3, 'relative': True}, 'dispersions[0].high: required for uniform'),
    ({'dist': 'uniform', 'high': 0.3, 'relative': True}, 'dispersions[0].low: required for uniform'),
    ({'dist': 'uniform'}, 'dispersions[0].low: required for uniform'),
    ({'dist': 'uniform', 'low': 0.3, 'high': -0.3}, 'dispersions[0].low: 0.3 must be below dispersions[0].high -0.3'),
    ({'dist': 'uniform', 'low': 0.3, 'high': 0.3}, 'dispersions[0].low: 0.3 must be below dispersions[0].high 0.3'),
    ({'dist': 'truncnormal', 'sigma': 0.1, 'low': -0.3}, 'dispersions[0].high: required for truncnormal'),
    ({'dist': 'truncnormal', 'sigma': 0.1, 'high': 0.3}, 'dispersions[0].low: required for truncnormal'),
    ({'dist': 'truncnormal', 'sigma': 0.1, 'low': 0.2, 'high': 0.2},
     'dispersions[0].low: 0.2 must be below dispersions[0].high 0.2'),
    ({'dist': 'truncnormal', 'low': -0.3, 'high': 0.3}, 'dispersions[0].sigma: must be > 0 for truncnormal'),
])
def test_bounded_laws_need_both_bounds(tmp_path, law, message):
    """A missing bound is refused, not taken as 0.0 (a one-sided U(-0.3, 0) would run silently)."""
    path = _spec(tmp_path, dispersions=[{'key': 'mast.damping[0]', **law}])
    with pytest.raises(ConfigError) as err:
        load_campaign(path)
    assert str(err.value) == f'{path}: {message}'


def test_both_bounds_given_load_and_archived_identities_still_load(tmp_path):
    """Explicit bounds (even 0.0) are accepted; an identity (all keys written) rebuilds as before."""
    cs = load_campaign(_spec(tmp_path, dispersions=[
        {'key': 'mast.damping[0]', 'dist': 'uniform', 'low': -0.3, 'high': 0.0, 'relative': True},
        {'key': 'laser.sigma_m', 'dist': 'truncnormal', 'sigma': 0.2, 'low': 0.0, 'high': 0.5, 'relative': True}]))
    assert [(d.law.low, d.law.high) for d in cs.dispersions] == [(-0.3, 0.0), (0.0, 0.5)]
    assert spec_from_identity(cs.identity(), 'x').digest() == cs.digest()
