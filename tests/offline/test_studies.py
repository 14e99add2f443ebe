"""Model studies: the inflation search, the nonlinear roll truth, KF vs EKF under bending, the CLI."""

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from insar_metrology.core.config import load_scenario
from insar_metrology.core.configtools import ConfigError, replace_path
from insar_metrology.offline.studies import (NONLINEAR_ROLL, MismatchCase, add_study_commands, along_mast_sigma,
                                     bending_study, decay_peaks, find_inflation, mismatch_study,
                                     nees_band, roll_free_decay, zero_crossing_period)

CONFIG = Path(__file__).resolve().parents[2] / 'config'


@pytest.fixture(scope='module')
def small_srtm():
    """srtm, shortened: 12 runs x 30 s, settled from 15 s; the fixed-H KF (the same as the EKF at
    srtm's mm-level bending, and faster)."""
    cfg = load_scenario(CONFIG / 'srtm.yaml')
    cfg = replace_path(cfg, 'simulation.settle_s', 15.0)
    cfg = replace_path(cfg, 'simulation.duration_s', 30.0)
    return replace_path(cfg, 'filter.kind', 'kf')


def test_nees_band_is_the_two_sided_chi2_band():
    from scipy import stats
    lo, hi = nees_band(30)
    assert lo == pytest.approx(stats.chi2.ppf(0.025, 480) / 30)
    assert hi == pytest.approx(stats.chi2.ppf(0.975, 480) / 30)
    assert lo < 16 < hi


def test_damping_mismatch_needs_inflation_that_restores_consistency(small_srtm):
    bad = replace_path(small_srtm, 'filter.damping_scale', 1.5)
    found = find_inflation(bad, runs=12, seed=3, factor=4.0, refine=2)
    at_one, inflated = found['at_one'], found['summary']
    lo, hi = at_one['band']
    assert not at_one['consistent'] and at_one['nees_mean'] > 3 * hi     # lightly damped torsion
    assert found['scale'] > 1.0
    assert inflated['consistent'] and lo <= inflated['nees_mean'] <= hi
    # smallest: the last failing scale of the trace (below the found one) is out of band
    below = [v for s, v in found['trace'] if s < found['scale']]
    assert below and max(v for v in below[-1:]) > hi
    # the RMSE cost of a uniform inflation: the baseline length gets worse, not better
    assert inflated['length_rmse_mm'] > at_one['length_rmse_mm']


def test_matched_filter_needs_no_inflation(small_srtm):
    found = find_inflation(small_srtm, runs=12, seed=3)
    assert found['scale'] == 1.0 and found['summary']['consistent']
    assert found['summary']['blocks_consistent']
    assert len(found['trace']) == 1


def test_mismatch_study_rows(small_srtm):
    case = MismatchCase('freq', 'frequency +5 %', (), (('filter.frequency_scale', 1.05),))
    rows = mismatch_study(small_srtm, runs=8, seed=1, duration_s=None, cases=[case], refine=0,
                          max_scale=16.0)
    (row,) = rows
    assert row['reference']['consistent']
    assert row['mismatched']['nees_mean'] > 10 * row['reference']['nees_mean']
    # the torsion mode (xi = 1 %, 100x less process noise than the bending modes) carries it
    blocks = row['mismatched']['nees_blocks']
    assert max(blocks, key=lambda b: blocks[b]['mean'] / blocks[b]['dof']) == 'mode5'
    # x16 is not enough for a 5 % frequency error: reported as no inflation found
    assert row['inflation'] is None and row['inflated'] is None


def test_unknown_criterion_is_refused(small_srtm):
    with pytest.raises(ValueError, match='criterion'):
        find_inflation(small_srtm, runs=2, seed=0, criterion='median')


def test_nonlinear_roll_frequency_depends_on_amplitude():
    t, small = roll_free_decay(1e-3, duration_s=40.0)
    _, large = roll_free_decay(3e-3, duration_s=40.0)
    p_small = zero_crossing_period(t, small, crossings=2)
    p_large = zero_crossing_period(t, large, crossings=4)
    p_linear = 1.0 / 0.096
    # cubic stiffening: the large oscillation is > 10 % faster; the small one within 3 % of linear
    assert p_small == pytest.approx(p_linear, rel=0.03)
    assert p_linear / p_large > 1.10
    assert p_small / p_large > 1.10
    # and the same integrator without the nonlinear terms is the linear oscillator
    _, lin = roll_free_decay(3e-3, duration_s=40.0, stiffening=0.0, friction=0.0)
    assert zero_crossing_period(t, lin, crossings=4) == pytest.approx(
        p_linear / np.sqrt(1 - NONLINEAR_ROLL['damping_roll1'] ** 2), rel=2e-3)


def test_nonlinear_roll_decay_envelope_is_near_linear():
    t, a = roll_free_decay(4e-3, duration_s=80.0)
    tp, ap = decay_peaks(t, a, floor=0.5e-3)
    assert len(ap) >= 5
    dec = -np.diff(ap)
    # Coulomb friction: a near-constant decrement per cycle, close to 4 c / w^2
    w = 2 * np.pi * 0.096
    assert np.all(dec > 0)
    assert dec.std() / dec.mean() < 0.1
    assert dec.mean() == pytest.approx(4 * NONLINEAR_ROLL['friction_mps2'] / w ** 2, rel=0.25)
    # a straight line fits the peaks far better than an exponential
    lin_res = ap - np.polyval(np.polyfit(tp, ap, 1), tp)
    exp_res = ap - np.exp(np.polyval(np.polyfit(tp, np.log(ap), 1), tp))
    assert np.sqrt(np.mean(lin_res ** 2)) < 0.3 * np.sqrt(np.mean(exp_res ** 2))
    # the linear model decays exponentially: the ratio of successive peaks is constant instead
    _, lin = roll_free_decay(4e-3, duration_s=80.0, stiffening=0.0, friction=0.0)
    _, lp = decay_peaks(t, lin, floor=0.5e-3)
    ratios = lp[1:] / lp[:-1]
    assert ratios.std() / ratios.mean() < 1e-3


def test_along_mast_sigma():
    assert along_mast_sigma(1.0, 60.0) == pytest.approx(2 / 180)       # 11 mm at 1 m
    assert along_mast_sigma(0.05, 60.0, 'same') == 0.05
    with pytest.raises(ConfigError, match='along_mast'):
        along_mast_sigma(1.0, 60.0, 'sideways')


def test_kf_degrades_under_large_bending_and_ekf_does_not():
    base = load_scenario(CONFIG / 'srtm_bending.yaml')
    base = replace_path(base, 'simulation.settle_s', 10.0)
    rows = bending_study(base, (0.01, 0.5), runs=6, seed=5, duration_s=20.0)
    small, large = rows
    # 1 cm: KF and EKF the same (the geometry is linear at cm level)
    assert small['kf']['length_rmse_mm'] == pytest.approx(small['ekf']['length_rmse_mm'], rel=0.02)
    assert small['kf']['consistent'] and small['ekf']['consistent']
    # 0.5 m: the fixed-H KF is inconsistent and its baseline angle worse; the EKF stays consistent
    assert large['kf']['nees_mean'] > 3 * large['kf']['band'][1]
    assert large['length_rmse_ratio_kf_ekf'] > 1.5 and large['baseline_angle_rmse_ratio_kf_ekf'] > 1.5
    assert large['ekf']['nees_mean'] < 2 * large['ekf']['band'][1]
    # the per-axis prior was restored after the study
    from insar_metrology.core.estimator import initial_covariance
    assert initial_covariance.__name__ == 'initial_covariance'


def _parse(argv):
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest='command', required=True)
    add_study_commands(sub)
    return parser.parse_args(argv)


def test_cli_nonlinear_json_and_plots(tmp_path, capsys):
    args = _parse(['study', 'nonlinear', '--config', str(CONFIG / 'srtm_bending.yaml'), '--runs', '3',
                   '--duration', '25', '--amplitudes', '0.01,0.2', '--json', '--quiet',
                   '--plots', str(tmp_path)])
    assert args.func(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert [r['amplitude_m'] for r in out['rows']] == [0.01, 0.2]
    (png,) = out['plots']
    data = Path(png).read_bytes()
    assert data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) > 10_000


def test_cli_rejects_bad_amplitudes():
    args = _parse(['study', 'nonlinear', '--config', str(CONFIG / 'srtm_bending.yaml'),
                   '--amplitudes', '0.1,-1', '--quiet'])
    with pytest.raises(ConfigError, match='--amplitudes'):
        args.func(args)
    assert _parse(['study', 'mismatch', '--config', 'x.yaml']).criterion == 'mean'
