"""
``replay``: the estimator core re-run offline on a real recording of the node graph
(``run_graph(..., bag=...)`` in-process, paper A, 25 s) must reproduce the live estimates; other
filter settings must change them and stay finite.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.ros

pytest.importorskip('rclpy')

from insar_metrology.core.config import ScenarioConfig  # noqa: E402
from insar_metrology.offline.replay import (  # noqa: E402
    RecordingError,
    add_replay_command,
    compare_estimates,
    load_recording,
    recorded_config,
    replay,
    replay_config,
    run_replay,
)

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / 'config' / 'paper_a.yaml'
TOL = 1e-9


@pytest.fixture(scope='module')
def recorded(recorded_paper_a):
    """The session's live recorded run (tests/conftest.py): ``(GraphRun, bag path)``."""
    return recorded_paper_a


def _parser():
    parser = argparse.ArgumentParser(prog='insar-metrology')
    add_replay_command(parser.add_subparsers(dest='command', required=True))
    return parser


def _max_rel_cov(a: dict, b: dict) -> float:
    return max(float(np.abs(a[t][2] - b[t][2]).max() / np.abs(a[t][2]).max()) for t in a)


def test_bag_stores_the_scenario(recorded):
    run, bag = recorded
    rec = load_recording(bag)
    cfg = recorded_config(rec)
    assert isinstance(cfg, ScenarioConfig)
    assert cfg.name == 'paper_a' and rec.custom_data['insar_metrology.scenario'] == 'paper_a'
    assert rec.seed == run.cfg.simulation.seed == cfg.simulation.seed == 2010
    assert cfg.simulation.duration_s == 25.0                  # the run's override, not the file's
    assert cfg.geometry == run.cfg.geometry and cfg.mast == run.cfg.mast


def test_replay_equals_live(recorded):
    run, bag = recorded
    rec = load_recording(bag)
    result = replay(rec, recorded_config(rec))
    # the same stamps as the live estimator published, and as the monitor received
    assert set(result.estimates) == set(run.estimates) == set(rec.estimates)
    assert len(result.estimates) == run.counts['baseline'] == 500
    for reference in (run.estimates, rec.estimates):
        cmp = compare_estimates(reference, result.estimates)
        assert cmp['max_position_m'] <= TOL
        assert cmp['max_attitude_rad'] <= TOL
        assert cmp['max_covariance'] <= TOL and _max_rel_cov(reference, result.estimates) <= TOL
    # and the per-stamp NIS of every fused stamp
    assert set(result.nis) == set(run.nis)
    for t, (v, d) in run.nis.items():
        assert result.nis[t][1] == d
        assert result.nis[t][0] == pytest.approx(v, rel=TOL, abs=TOL)
    assert result.rejected == {'camera': 0, 'laser': 0} and result.safe_entries == 0


def test_replay_is_deterministic_and_clock_independent(recorded):
    _, bag = recorded
    rec = load_recording(bag)
    cfg = recorded_config(rec)
    a, b, c = replay(rec, cfg), replay(rec, cfg), replay(rec, cfg, now='receive')
    for other in (b, c):
        assert set(other.estimates) == set(a.estimates)
        for t in a.estimates:
            assert np.array_equal(a.estimates[t][0], other.estimates[t][0])
            assert np.array_equal(a.estimates[t][2], other.estimates[t][2])


def test_replay_with_other_filter_settings(recorded, tmp_path):
    _, bag = recorded
    text = CONFIG.read_text(encoding='utf-8').replace(
        '    filter:\n      kind: kf', '    filter:\n      kind: kf\n      process_noise_scale: 4.0')
    assert 'process_noise_scale: 4.0' in text
    tuned_file = tmp_path / 'tuned.yaml'
    tuned_file.write_text(text, encoding='utf-8')
    rec = load_recording(bag)
    cfg = replay_config(rec, tuned_file)
    assert cfg.filter.process_noise_scale == 4.0
    assert cfg.simulation == recorded_config(rec).simulation   # the recorded dt, seed, settle
    result = replay(rec, cfg)
    assert set(result.estimates) == set(rec.estimates)
    for m, M, C in result.estimates.values():
        assert np.all(np.isfinite(m)) and np.all(np.isfinite(M)) and np.all(np.isfinite(C))
        np.linalg.cholesky(C)
    cmp = compare_estimates(rec.estimates, result.estimates)
    assert cmp['max_position_m'] > 1e-5                         # really different estimates
    assert cmp['max_covariance_rel'] > 1e-2                     # Q x 4: a larger covariance
    m = run_replay(bag, config=tuned_file)
    assert m['tuned'] and not m['reproduces_live']
    for key in ('length_rmse_mm', 'pointing_rmse_arcsec', 'nees_fraction_in_band',
                'nis_fraction_in_band'):
        assert np.isfinite(m[key])
    assert m['length_rmse_mm'] != pytest.approx(m['recorded_length_rmse_mm'], rel=1e-6)
    # the same through --set
    m_set = run_replay(bag, overrides=['filter.process_noise_scale=4'])
    assert m_set['length_rmse_mm'] == pytest.approx(m['length_rmse_mm'], rel=1e-12)


def test_replay_cli_json(recorded, capsys):
    _, bag = recorded
    args = _parser().parse_args(['replay', str(bag), '--json'])
    assert args.func(args) == 0
    m = json.loads(capsys.readouterr().out)
    assert m['reproduces_live'] is True and not m['tuned']
    assert m['vs_recorded']['common'] == 500 and m['vs_recorded']['max_position_m'] <= TOL
    assert m['length_rmse_mm'] == pytest.approx(m['recorded_length_rmse_mm'], rel=TOL)
    args = _parser().parse_args(['replay', str(bag)])
    assert args.func(args) == 0
    assert 'reproduces the live estimates to 1e-9: yes' in capsys.readouterr().out


def test_replay_bad_input(recorded, tmp_path, capsys):
    _, bag = recorded
    args = _parser().parse_args(['replay', str(tmp_path)])
    assert args.func(args) == 2
    err = capsys.readouterr().err
    assert str(tmp_path) in err and 'not a rosbag2 bag' in err and 'Traceback' not in err
    args = _parser().parse_args(['replay', str(bag), '--set', 'filter.process_noise_scale=-1'])
    assert args.func(args) == 2
    assert 'filter.process_noise_scale' in capsys.readouterr().err
    with pytest.raises(RecordingError, match='/left/baseline'):
        load_recording(bag, namespace='left')
