"""Configuration: typed defaults, YAML validation with messages that name the file and the key."""

import math
from pathlib import Path

import pytest

from insar_metrology.core.config import ScenarioConfig, load_scenario
from insar_metrology.core.configtools import ConfigError, replace_path, to_mapping, from_mapping

CONFIG_DIR = Path(__file__).resolve().parents[2] / 'config'


def _write(tmp_path, text):
    p = tmp_path / 'bad.yaml'
    p.write_text(text)
    return p


@pytest.mark.parametrize('name', ['paper_a', 'paper_a_decreasing', 'paper_a_literal', 'srtm'])
def test_shipped_configs_load(name):
    cfg = load_scenario(CONFIG_DIR / f'{name}.yaml')
    assert cfg.name == name


ARCSEC = math.pi / 180 / 3600


def test_paper_a_holds_the_paper_values():
    """The printed numbers of section 5.1 times the units of the reading (docs/reproduction.md), by hand."""
    cfg = load_scenario(CONFIG_DIR / 'paper_a.yaml')
    assert cfg.mast.frequencies_hz == (0.096, 0.127, 0.188, 0.845, 0.851)
    assert cfg.mast.damping == (0.146, 0.176, 0.105, 0.061, 0.010)
    assert cfg.mast.noise_spec == 'per_step'
    # Thr = diag(1e-6 I3, 1e-4 I3): m^2 and arcsec^2 per step
    assert cfg.mast.thermal_var == pytest.approx((1e-6,) * 3 + (1e-4 * ARCSEC ** 2,) * 3, rel=1e-12)
    # rho = diag(0, 1e-4, ...): micro (m/s)^2 (rad/s)^2 per step
    assert cfg.mast.modal_var == pytest.approx((0.0, 1e-4 * 1e-12) * 5, rel=1e-12)
    assert (cfg.simulation.duration_s, cfg.simulation.dt_s) == (100.0, 0.05)
    assert cfg.laser.sigma_m ** 2 == pytest.approx(1e-6)                  # 1e-6 m^2
    assert cfg.camera.centroid_sigma_m ** 2 == pytest.approx(1e-6 * 1e-6)  # 1e-6 mm^2
    # P0 = diag(1e-5 I3, 1e-4 I3, 1e-4 I10): mm^2, mrad^2, milli-modal^2
    assert (cfg.initial.bias_pos_var_m2, cfg.initial.bias_att_var_rad2, cfg.initial.modal_var) == \
        pytest.approx((1e-5 * 1e-6, 1e-4 * 1e-6, 1e-4 * 1e-6), rel=1e-12)
    literal = load_scenario(CONFIG_DIR / 'paper_a_literal.yaml')     # the same numbers read in SI
    assert literal.mast.thermal_var == (1e-6,) * 3 + (1e-4,) * 3
    assert literal.mast.modal_var == (0.0, 1e-4) * 5
    assert (literal.initial.bias_pos_var_m2, literal.initial.bias_att_var_rad2, literal.initial.modal_var) == \
        (1e-5, 1e-4, 1e-4)


def test_round_trip_through_mapping():
    cfg = load_scenario(CONFIG_DIR / 'srtm.yaml')
    assert from_mapping(ScenarioConfig, to_mapping(cfg)) == cfg


@pytest.mark.parametrize('text, match', [
    ('laser:\n  sigma_mm: 1.0\n', r'bad\.yaml: laser\.sigma_mm: unknown key'),
    ('laser:\n  sigma_m: "big"\n', r'bad\.yaml: laser\.sigma_m: expected float, got str'),
    ('laser:\n  sigma_m: .nan\n', r'bad\.yaml: laser\.sigma_m: value nan is not finite'),
    ('laser:\n  sigma_m: .inf\n', r'bad\.yaml: laser\.sigma_m: value inf is not finite'),
    ('laser:\n  sigma_m: -1.0e-3\n', r'bad\.yaml: laser\.sigma_m: value -0\.001 is out of range'),
    ('camera:\n  rate_hz: 0\n', r'bad\.yaml: camera\.rate_hz: value 0\.0 is out of range \(0\.0'),
    ('simulation:\n  seed: 1.5\n', r'bad\.yaml: simulation\.seed: expected int, got float'),
    ('simulation:\n  measurement_model: nonlinear\n',
     r"bad\.yaml: simulation\.measurement_model: 'nonlinear' is not one of \['linear', 'exact'\]"),
    ('mast:\n  frequencies_hz: [0.1, 0.2]\n', r'bad\.yaml: mast\.frequencies_hz: expected 5 elements'),
    ('mast:\n  damping: [0.1, 0.2, 0.3, 0.4, 1.5]\n', r'bad\.yaml: mast\.damping\[4\]: value 1\.5'),
    ('geometry:\n  markers_led_m: [0, 0, 0, 1, 0]\n',
     r'bad\.yaml: geometry\.markers_led_m: expected 9 elements, got 5'),
    ('/**:\n  ros__parameters:\n    laser: {sigma_m: 0.001}\nestimator:\n  ros__parameters:\n'
     '    laser: {sigma_m: 0.002}\n', r'bad\.yaml: laser\.sigma_m: estimator sets 0\.002'),
    ('/**:\n  ros__parameters:\n    lazer: {sigma_m: 0.001}\n', r'bad\.yaml: lazer: unknown key'),
    ('/**:\n  ros__parameters: {}\n  extra: 1\n', r'bad\.yaml: /\*\*\.extra: unknown key'),
    # 1e-3 is a float (YAML 1.2, ROS 2; tests/core/test_yaml12.py); quoted, it is a string
    ('laser:\n  sigma_m: "1e-3"\n', r"bad\.yaml: laser\.sigma_m: expected float, got str '1e-3'"),
    ('filter:\n  gate_enabled: 1\n', r'bad\.yaml: filter\.gate_enabled: expected bool, got int'),
    ('laser: 3\n', r'bad\.yaml: laser: expected a mapping'),
    ('- 1\n- 2\n', r'bad\.yaml: top level must be a mapping'),
    ('laser: {sigma_m: [1\n', r'bad\.yaml: malformed YAML at line'),
    ('simulation:\n  duration_s: 10\n  settle_s: 20\n',
     r'bad\.yaml: simulation\.settle_s: 20\.0 must be below simulation\.duration_s 10\.0'),
    ("laser: !!python/object/apply:os.system ['echo pwned']\n", r'bad\.yaml: refused YAML construct'),
    ('graph:\n  max_inflight_steps: 3\n',          # 3 x 0.05 s > max_wait_s 0.1 s
     r'bad\.yaml: graph\.max_inflight_steps: 3 steps of simulation\.dt_s 0\.05 s let /clock run '
     r'0\.15 s ahead of a waiting measurement set, more than graph\.max_wait_s 0\.1 s .*use at '
     r'most 2 steps'),
])
def test_bad_yaml_is_rejected_with_file_and_key(tmp_path, text, match):
    with pytest.raises(ConfigError, match=match):
        load_scenario(_write(tmp_path, text))


def test_missing_file_names_it(tmp_path):
    with pytest.raises(ConfigError, match=r'nope\.yaml: cannot read config file'):
        load_scenario(tmp_path / 'nope.yaml')


def test_override_is_validated_by_the_same_rules():
    cfg = ScenarioConfig()
    assert replace_path(cfg, 'simulation.seed', 42).simulation.seed == 42
    with pytest.raises(ConfigError, match=r'--seed: simulation\.seed: value -3 is out of range'):
        replace_path(cfg, 'simulation.seed', -3, source='--seed')
    with pytest.raises(ConfigError, match=r'simulation\.sed: unknown key'):
        replace_path(cfg, 'simulation.sed', 1)


def test_set_overrides_are_validated_and_name_the_key():
    from insar_metrology.core.configtools import apply_overrides
    cfg = apply_overrides(ScenarioConfig(), ['filter.kind=ekf', 'laser.sigma_m=2.0e-3'])
    assert (cfg.filter.kind, cfg.laser.sigma_m) == ('ekf', 2e-3)
    with pytest.raises(ConfigError, match=r"--set 'laser\.sigma_m': expected KEY=VALUE"):
        apply_overrides(cfg, ['laser.sigma_m'])
    with pytest.raises(ConfigError, match=r'--set: filter\.kind: .ukf. is not one of'):
        apply_overrides(cfg, ['filter.kind=ukf'])


def test_inflight_window_follows_the_set_wait():
    from insar_metrology.core.config import allowed_inflight_steps
    cfg = load_scenario(CONFIG_DIR / 'paper_a.yaml')
    assert allowed_inflight_steps(cfg) == 2                       # 0.1 s / 0.05 s
    assert replace_path(cfg, 'graph.max_inflight_steps', 2).graph.max_inflight_steps == 2
    slow = replace_path(cfg, 'graph.max_wait_s', 0.01)
    assert allowed_inflight_steps(slow) == 1                      # never below one step
    # the rule is about sim time running ahead: a real-time graph has no window
    rt = replace_path(replace_path(cfg, 'graph.clock', 'realtime'), 'graph.max_inflight_steps', 50)
    assert rt.graph.max_inflight_steps == 50
