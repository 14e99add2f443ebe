"""
YAML scalars as ROS 2 reads them (issue #17, item 4): ``1e-6`` is a float in a scenario file and
in ``--set``, as in YAML 1.2 and in ROS 2's parameter parser; quoted scalars stay strings; where
YAML 1.2 and ROS disagree the scalar stays a string, and the typed field refuses it by its key.

References: the table below by hand from the YAML 1.2 core schema (10.3.2) and rcl's
``get_value`` (rcl_yaml_param_parser/src/parse.c); a YAML 1.2 reader (ruamel.yaml, pure) for the
issue's forms; and ROS 2 itself (``--params-file`` read by rcl, in-process).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import yaml

from insar_metrology.cli import main
from insar_metrology.core.config import ScenarioConfig, load_scenario
from insar_metrology.core.configtools import (ConfigError, apply_overrides, dump_yaml, from_mapping, parse_yaml, replace_path,
                                              to_mapping)

REPO = Path(__file__).resolve().parents[2]
PAPER_A = REPO / 'config' / 'paper_a.yaml'

# the forms a user types (issue #17)
ISSUE_FORMS = {'1e-6': 1e-6, '1E6': 1e6, '.5': 0.5, '-3': -3, '[1e-6, 2]': [1e-6, 2]}

# (text, value): the type of the value is part of the reference
SCALARS = [
    ('1e-6', 1e-6), ('1E6', 1e6), ('.5', 0.5), ('-3', -3), ('+7', 7), ('0', 0), ('1.', 1.0),
    ('-2.5e+3', -2500.0), ('.5e3', 500.0), ('1.5E-3', 1.5e-3), ('01.5', 1.5), ('0x1A', 26),
    ('.inf', math.inf), ('-.Inf', -math.inf), ('+.INF', math.inf),
    ('true', True), ('False', False), ('yes', True), ('No', False), ('on', True), ('OFF', False),
    ('y', True), ('N', False),
    ('~', None), ('null', None), ('', None),
    ("'1e-6'", '1e-6'), ('"1E6"', '1E6'), ("'-3'", '-3'), ('"yes"', 'yes'), ("'true'", 'true'),
    ('kf', 'kf'), ('x', 'x'),
    # YAML 1.2 and rcl disagree: a string, so a typed field refuses it
    ('017', '017'), ('08', '08'), ('0o17', '0o17'), ('inf', 'inf'), ('nan', 'nan'),
    ('0x1p3', '0x1p3'),
    # YAML 1.1 only (PyYAML's own reading): strings in YAML 1.2 and in rcl
    ('1_000', '1_000'), ('1:30', '1:30'), ('2001-12-14', '2001-12-14'),
]


def _same(a: object, b: object) -> bool:
    """Equal and of the same type (True is not 1, 1.0 is not 1), elementwise for lists."""
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


@pytest.mark.parametrize('text, value', SCALARS, ids=[t or '<empty>' for t, _ in SCALARS])
def test_scalar_types(text, value):
    assert _same(parse_yaml(text), value), (text, parse_yaml(text))


def test_nan_and_lists():
    assert math.isnan(parse_yaml('.nan')) and math.isnan(parse_yaml('.NaN'))
    assert _same(parse_yaml('[1e-6, 2]'), [1e-6, 2])
    assert _same(parse_yaml('{a: 1E6, b: "1E6"}'), {'a': 1e6, 'b': '1E6'})


def test_issue_forms_match_a_yaml_12_reader():
    """A YAML 1.2 reader (ruamel.yaml, pure Python; a dependency of rosbags) agrees on the forms
    of the issue and on quoting."""
    ruamel = pytest.importorskip('ruamel.yaml')
    reader = ruamel.YAML(typ='safe', pure=True)
    for text, value in {**ISSUE_FORMS, "'1e-6'": '1e-6', '"-3"': '-3', 'true': True}.items():
        assert _same(reader.load(text), value), text
        assert _same(parse_yaml(text), value), text


def test_explicit_tags():
    assert _same(parse_yaml('!!float 3'), 3.0)
    assert _same(parse_yaml('!!int 0x10'), 16)
    assert _same(parse_yaml('!!str 1e-6'), '1e-6')
    for text, kind in (('!!int 017', 'an int'), ('!!float x', 'a float'), ('!!bool maybe', 'a bool')):
        with pytest.raises(yaml.YAMLError, match=f"'{text.split()[1]}' is not {kind}"):
            parse_yaml(text)
    with pytest.raises(yaml.constructor.ConstructorError):
        parse_yaml("!!python/object/apply:os.system ['true']")


# ------------------------------------------------------------------------ in a scenario file
FILE_FORMS = """\
/**:
  ros__parameters:
    laser:
      sigma_m: 1e-6
    filter:
      lockout_widen: 1E6
      gate_probability: .99
    geometry:
      a_ics_m: [-3, .5, 1e-6]
      q_att_m: [1e-6, 2, -3]
    mast:
      thermal_var: [1e-6, 1E-6, .5e-6, 1e-16, 2.5e-15, 0]
    initial:
      truth_from_prior: yes
    name: '1e-6'
"""
SET_FORMS = ['laser.sigma_m=1e-6', 'filter.lockout_widen=1E6', 'filter.gate_probability=.99',
             'geometry.a_ics_m=[-3, .5, 1e-6]', 'geometry.q_att_m=[1e-6, 2, -3]',
             'mast.thermal_var=[1e-6, 1E-6, .5e-6, 1e-16, 2.5e-15, 0]',
             'initial.truth_from_prior=yes', "name='1e-6'"]


def _check_forms(cfg: ScenarioConfig) -> None:
    assert cfg.laser.sigma_m == 1e-6
    assert cfg.filter.lockout_widen == 1e6
    assert cfg.filter.gate_probability == 0.99
    assert cfg.geometry.a_ics_m == (-3.0, 0.5, 1e-6)
    assert cfg.geometry.q_att_m == (1e-6, 2.0, -3.0)
    assert cfg.mast.thermal_var == (1e-6, 1e-6, 0.5e-6, 1e-16, 2.5e-15, 0.0)
    assert all(type(v) is float for v in cfg.geometry.q_att_m + cfg.mast.thermal_var)
    assert cfg.initial.truth_from_prior is True
    assert cfg.name == '1e-6'                       # quoted: stays a string


def test_forms_in_a_scenario_file(tmp_path):
    path = tmp_path / 'forms.yaml'
    path.write_text(FILE_FORMS)
    _check_forms(load_scenario(path))


def test_forms_in_set_equal_the_file(tmp_path):
    path = tmp_path / 'forms.yaml'
    path.write_text(FILE_FORMS)
    by_set = apply_overrides(ScenarioConfig(), SET_FORMS)
    _check_forms(by_set)
    assert by_set == load_scenario(path)


@pytest.mark.parametrize('text, match', [
    ('laser:\n  sigma_m: "1e-3"\n', r"bad\.yaml: laser\.sigma_m: expected float, got str '1e-3'"),
    ("laser:\n  sigma_m: '.5'\n", r"bad\.yaml: laser\.sigma_m: expected float, got str '\.5'"),
    ('simulation:\n  seed: 017\n', r"bad\.yaml: simulation\.seed: expected int, got str '017'"),
    ('simulation:\n  seed: 1E6\n', r'bad\.yaml: simulation\.seed: expected int, got float 1000000\.0'),
    ('simulation:\n  seed: 1_000\n', r"bad\.yaml: simulation\.seed: expected int, got str '1_000'"),
    ('laser:\n  sigma_m: inf\n', r"bad\.yaml: laser\.sigma_m: expected float, got str 'inf'"),
    ('name: 1e-6\n', r'bad\.yaml: name: expected str, got float 1e-06'),
    ('mast:\n  thermal_var: [1e-6, x, 1e-6, 1e-6, 1e-6, 1e-6]\n',
     r"bad\.yaml: mast\.thermal_var\[1\]: expected float, got str 'x'"),
    ('laser:\n  sigma_m: !!float x\n', r"bad\.yaml: malformed YAML at line 2, column 12: 'x' is not a float"),
])
def test_file_errors_name_the_key(tmp_path, text, match):
    path = tmp_path / 'bad.yaml'
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_scenario(path)


# ------------------------------------------------------------------------ --set, through the CLI
def _simulate(capsys, *extra: str) -> tuple[int, str, str]:
    # 10 steps (settle_s first: --duration would be checked against settle_s 20 s alone)
    rc = main(['simulate', '--config', str(PAPER_A), '--runs', '1', '--json',
               '--set', 'simulation.settle_s=0', '--set', 'simulation.duration_s=0.5', *extra])
    out, err = capsys.readouterr()
    return rc, out, err


def _results(out: str) -> dict:
    return {k: v for k, v in json.loads(out).items() if k != 'wall_s'}


def test_cli_set_accepts_1e_6(capsys):
    """The issue's command: ``--set mast.thermal_var=[1e-6,...]`` is accepted and means the same
    numbers as the file's ``1.0e-6`` spelling (identical results, same seed); another value is
    really applied (different results)."""
    rc, base, err = _simulate(capsys)
    assert rc == 0, err
    same = 'mast.thermal_var=[1e-6,1e-6,1e-6,2.35044305390979e-15,2.35044305390979e-15,2.35044305390979e-15]'
    rc, out, err = _simulate(capsys, '--set', same)
    assert rc == 0, err
    assert _results(out) == _results(base)
    rc, out, err = _simulate(capsys, '--set', 'mast.thermal_var=[1e-4,1e-4,1e-4,1e-12,1e-12,1e-12]')
    assert rc == 0, err
    assert _results(out)['length_rmse_mm'] != _results(base)['length_rmse_mm']


@pytest.mark.parametrize('item, message', [
    ('mast.thermal_var=[1e-6, x]', '--set: mast.thermal_var: expected 6 elements, got 2'),
    ('mast.thermal_var=[1e-6, x, 1e-6, 1e-6, 1e-6, 1e-6]',
     "--set: mast.thermal_var[1]: expected float, got str 'x'"),
    ("laser.sigma_m='1e-3'", "--set: laser.sigma_m: expected float, got str '1e-3'"),
    ('simulation.seed=017', "--set: simulation.seed: expected int, got str '017'"),
    ('mast.thermal_var=[1e-6', "--set 'mast.thermal_var=[1e-6': the value is not valid YAML"),
])
def test_cli_set_errors_name_the_key(capsys, item, message):
    rc, out, err = _simulate(capsys, '--set', item)
    assert rc == 2
    assert err.strip() == f'insar-metrology: error: {message}'


# ------------------------------------------------------------------------ nothing shipped changed
SHIPPED = sorted((REPO / 'config').glob('*.yaml')) + [REPO / 'msgs_spec' / 'topics.yaml']


@pytest.mark.parametrize('path', SHIPPED, ids=lambda p: p.name)
def test_shipped_files_read_as_before(path):
    """Every shipped YAML file reads the same as under PyYAML's YAML 1.1 loader (they were written
    for it), and a scenario survives the round trip through the bag's stored config."""
    text = path.read_text(encoding='utf-8')
    assert parse_yaml(text) == yaml.safe_load(text)
    if path.parent.name == 'config' and not path.name.startswith(('budget', 'dual_side', 'campaign')):
        cfg = load_scenario(path)
        stored = dump_yaml(to_mapping(cfg))                            # as the bag's custom_data stores it
        assert from_mapping(ScenarioConfig, parse_yaml(stored)) == cfg


# ------------------------------------------------------------------------ ROS 2 reads the same
_ROS_KIND = {bool: 'BOOL', int: 'INTEGER', float: 'DOUBLE', str: 'STRING'}
# forms on which YAML 1.2 (by hand, from the core schema) and rcl disagree: (text, YAML 1.2, rcl)
DISAGREE = [('017', 17, 15), ('08', 8, 8.0), ('0o17', 15, '0o17'), ('inf', 'inf', math.inf),
            ('nan', 'nan', math.nan), ('0x1p3', '0x1p3', 8.0), ('yes', 'yes', True), ('y', 'y', True)]


def _same_or_nan(a: object, b: object) -> bool:
    return _same(a, b) or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


@pytest.mark.ros
def test_ros_params_file_reads_the_same(tmp_path):
    """rcl (``--ros-args --params-file``, read by ROS 2 itself) types every scalar of the table
    as :func:`parse_yaml` does, except the strings kept for the forms where YAML 1.2 and rcl
    disagree; for those, rcl's reading is the one listed (so a silent pick would differ)."""
    rclpy = pytest.importorskip('rclpy')
    from rclpy.node import Node

    apart = {t for t, *_ in DISAGREE}
    table = [(t, v) for t, v in SCALARS + [('.nan', math.nan)] if v is not None and t not in apart]
    table += [('[1e-6, 2.5]', [1e-6, 2.5]), ('[y, off]', [True, False]), ("['1e-6', x]", ['1e-6', 'x'])]
    rows = [(f'p{i}', text) for i, (text, _) in enumerate(table)]
    rows += [(f'd{i}', text) for i, (text, *_) in enumerate(DISAGREE)]
    path = tmp_path / 'params.yaml'
    path.write_text('/**:\n  ros__parameters:\n' + ''.join(f'    {k}: {t}\n' for k, t in rows))
    ctx = rclpy.Context()
    rclpy.init(args=['--ros-args', '--params-file', str(path)], context=ctx,
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        node = Node('yaml12_probe', context=ctx, automatically_declare_parameters_from_overrides=True)
        got = dict(zip([k for k, _ in rows], node.get_parameters([k for k, _ in rows])))
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    for i, (text, value) in enumerate(table):
        param = got[f'p{i}']
        assert _same_or_nan(parse_yaml(f'k: {text}')['k'], value) or isinstance(value, list), text
        kind = _ROS_KIND[type(value[0] if isinstance(value, list) else value)]
        assert param.type_.name == (f'{kind}_ARRAY' if isinstance(value, list) else kind), text
        if isinstance(value, list):
            assert _same(parse_yaml(text), value) and _same(list(param.value), value), text
        else:
            assert _same_or_nan(param.value, value), (text, param.value)
    for i, (text, yaml12, ros) in enumerate(DISAGREE):
        assert _same_or_nan(got[f'd{i}'].value, ros), (text, got[f'd{i}'].value)
        assert not _same(yaml12, ros)
        if text in ('yes', 'y'):                      # booleans: rcl's words (module docstring)
            assert _same(parse_yaml(text), ros)
        else:                                         # numbers: a string, refused by a number field
            assert _same(parse_yaml(text), text)


@pytest.mark.parametrize('text', ['y', 'n', 'on', 'off', 'yes', 'No', 'TRUE', '1e-6', '1E6', '.5', '-3',
                                  '017', '0o17', '0x1A', '1_000', '2026-12-16', '1:30', 'inf', '.nan',
                                  '~', 'null', '', 'plain text', '[1, 2]'])
def test_dump_yaml_quotes_every_string_that_would_read_back_as_another_type(text):
    """The writer and the reader agree, and a YAML 1.1 reader (PyYAML's) reads the same string."""
    from insar_metrology.core.configtools import dump_yaml

    out = dump_yaml({'name': text, 'values': [text, 1e-6, 2, True]})
    assert parse_yaml(out) == {'name': text, 'values': [text, 1e-6, 2, True]}
    assert yaml.safe_load(out)['name'] == text


def test_a_scenario_named_like_a_number_survives_the_bag_round_trip():
    from insar_metrology.core.configtools import dump_yaml

    cfg = replace_path(load_scenario(REPO / 'config' / 'paper_a.yaml'), 'name', '1e-6')
    back = from_mapping(type(cfg), parse_yaml(dump_yaml(to_mapping(cfg))), source='<dump>')
    assert back == cfg and back.name == '1e-6'
