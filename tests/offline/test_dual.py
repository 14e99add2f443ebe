"""
Paper B in the loop, offline (offline/dual.py, issue #16 phase 2): the seeded dual-side run without
ROS, its rules (seeds, the star sensor's draws, the static draw, the published side covariance),
its metrics by hand, and the evidence: over 50 seeded runs the combiner's 3-D baseline error is
consistent with its covariance (NEES in its chi^2 band) and L, J lie within their 3 sigma >= 99 %
of the settled outputs; the live budget of a bag written from an offline run.
"""

from __future__ import annotations

import ast
import json
import math
from pathlib import Path

import numpy as np
import pytest

from insar_metrology.budget.live import compose_offline, draw_static, live_budget, truth_baseline
from insar_metrology.core.config import STATIC_STREAM, static_rng
from insar_metrology.core.frames import ARCSEC, dcm_from_quat, dcm_from_rotvec, quat_from_dcm, rotvec_from_dcm
from insar_metrology.core.kalman import chi2_band
from insar_metrology.core.simulation import simulate
from insar_metrology.metrics import dual_figures
from insar_metrology.offline.dual import (ATTITUDE_TOPIC, STAR_SENSOR_STREAM, DualBagError, bag_live_budget,
                                          dual_evidence, dual_setup, measured_attitude, read_dual_bag, side_series,
                                          simulate_dual, true_attitude, write_dual_bag)

ROOT = Path(__file__).resolve().parents[2]
LIVE = ROOT / 'config' / 'dual_side_live.yaml'
SRC = ROOT / 'src' / 'insar_metrology'

#: the evidence: 50 runs of 12 s (the settled part t >= 5 s: 71 outputs at 10 Hz per run, 3550 in
#: all); about 25 s on this 2-core machine.  The file's 100 s would take ~4 min.
EVIDENCE_RUNS, EVIDENCE_S = 50, 12.0


@pytest.fixture(scope='module')
def setup():
    return dual_setup(LIVE)


@pytest.fixture(scope='module')
def run(setup):
    return simulate_dual(setup, duration_s=8.0)


# ---------------------------------------------------------------------------------------------- rules
def test_seeds_are_the_live_graphs(setup, run):
    assert run.seed == setup.scenario.config.seed == 2016
    assert run.side_seeds == (2017, 2018)
    assert [c.simulation.seed for _, c in setup.scenario.sides] == [2017, 2018]
    again = simulate_dual(setup, duration_s=8.0)
    assert np.array_equal(again.b_hat, run.b_hat) and np.array_equal(again.b_true, run.b_true)
    other = simulate_dual(setup, seed=7, duration_s=8.0)
    assert other.side_seeds == (8, 9) and not np.array_equal(other.b_hat, run.b_hat)


def test_static_errors_are_drawn_by_the_stated_rule(setup, run):
    ref = draw_static(setup.composer, np.random.default_rng(np.random.SeedSequence([2016, 16])))
    assert STATIC_STREAM == 16
    assert np.array_equal(run.static_errors, ref)
    assert np.array_equal(draw_static(setup.composer, static_rng(2016)), ref)
    assert not np.array_equal(draw_static(setup.composer, static_rng(2017)), ref)
    on = setup.composer.static_var > 0
    assert on.any() and np.all(run.static_errors[~on] == 0.0)


def _module_constant(path: Path, name: str):
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.Assign) and any(getattr(t, 'id', None) == name for t in node.targets):
            return ast.literal_eval(node.value)
    raise AssertionError(f'{name} not found in {path}')


def test_star_sensor_draws_are_the_nodes(setup):
    # the node's stream number, read from its source (importing it needs rclpy)
    assert STAR_SENSOR_STREAM == _module_constant(SRC / 'nodes' / 'star_sensor.py', 'STREAM')
    geom = setup.geometry
    sigma = 2.0 * ARCSEC
    t, q, cov = measured_attitude(geom, 10.0, sigma, 5, 3.0)
    assert np.allclose(t, 0.1 * np.arange(1, 31), rtol=0, atol=1e-15) and q.shape == (30, 4)
    s_from_o = geom.s_in_o.dcm_child_from_parent()
    assert np.allclose(true_attitude(geom), s_from_o, atol=1e-15)
    # theta_k = log(dcm_s_from_o_meas dcm_s_from_o^T), the k-th triple of default_rng([seed, 100])
    theta = np.array([rotvec_from_dcm(dcm_from_quat(qk).T @ s_from_o.T) for qk in q])
    ref = sigma * np.random.default_rng([5, 100]).standard_normal((30, 3))
    assert np.allclose(theta, ref, rtol=0, atol=1e-13)
    assert np.allclose(cov, sigma ** 2 * np.eye(3), rtol=0, atol=0)


def test_side_series_are_the_published_baseline(setup):
    cfg = setup.sides[0]
    res = simulate(cfg, runs=1, seed=2017, duration_s=8.0, keep_runs=1)
    (t, m, q, c), (m_t, q_t) = side_series(res)
    T, g = res.fm.mast.T, res.fm.geom
    assert np.allclose(t, 0.05 * np.arange(1, 161), rtol=0, atol=1e-14)
    k = 37
    e = T @ res.x_filt[k + 1, 0]
    M = dcm_from_rotvec(e[3:]) @ g.M
    J = np.eye(6)
    J[3:, 3:] = M.T                         # [dm; mu] -> [dm; M^T mu]: the small turn of OCS in ICS axes
    assert np.allclose(c[k], J @ T @ res.kept_P[k + 1, 0] @ T.T @ J.T, rtol=1e-12, atol=1e-24)
    assert np.allclose(m[k], g.m + e[:3], rtol=0, atol=1e-12)
    assert np.allclose(dcm_from_quat(q[k]).T, M, atol=1e-14)
    # the length RMSE of the series is the simulation's own (settled part, same steps)
    settled = t >= cfg.simulation.settle_s
    dl = np.linalg.norm(m, axis=1)[settled] - np.linalg.norm(m_t, axis=1)[settled]
    assert math.sqrt(np.mean(dl ** 2)) * 1e3 == pytest.approx(res.metrics['length_rmse_mm'], rel=1e-9)


def test_an_estimate_equal_to_the_truth_composes_the_true_baseline(setup, run):
    """The truth and the estimate go through the same placement: truth in, truth out (1e-9 m)."""
    s = run.series
    t1, t2 = s['side1'][0], s['side2'][0]
    zero6 = np.zeros((len(t1), 6, 6))
    q_true = quat_from_dcm(true_attitude(setup.geometry).T)
    att = (s['attitude'][0], np.tile(q_true, (len(s['attitude'][0]), 1)), np.zeros((len(s['attitude'][0]), 3, 3)))
    out = compose_offline(setup.geometry, setup.placements, None, setup.settings,
                          (t1, *s['truth1'], zero6), (t2, *s['truth2'], zero6), att)
    assert len(out) == len(run.outputs)
    ref = np.array([truth_baseline(setup.composer, (s['truth1'][0][k], s['truth1'][1][k]),
                                   (s['truth2'][0][k], s['truth2'][1][k]), q_true, np.zeros(42))
                    for k in range(1, len(t1), 2)])
    assert np.allclose(np.array([o.baseline_o_m for o in out]), ref, rtol=0, atol=1e-9)
    # the run's truth differs from that by its static errors only
    assert np.max(np.abs(run.b_true - ref)) > 1e-6


# ---------------------------------------------------------------------------------------------- metrics
def test_a_run_reports_the_figures_of_metrics_dual_figures(run):
    """DualRun.metrics is metrics.dual_figures of the run's arrays (the one definition; its hand test:
    tests/test_metrics_dual.py), with the run's seeds and the static draw's seed sequence."""
    st = run.settings
    ref = dual_figures(run.t, run.b_hat, run.cov, run.sigma_length_m, run.sigma_angle_rad, run.b_true, run.settle_s,
                       st.k_sigma, st.requirement_length_m, st.requirement_angle_rad)
    m = run.metrics()
    assert {k: m[k] for k in ref} == ref
    assert m['static_seed'] == [2016, 16] and m['side_seeds'] == [2017, 2018]
    # the requirement figures are the published sigma's, the empirical ones the errors'
    keep = run.t >= run.settle_s
    assert m['length_sigma_mm'] == pytest.approx(math.sqrt(np.mean(run.sigma_length_m[keep] ** 2)) * 1e3, rel=1e-12)
    assert m['margin_length_mm'] == pytest.approx(1.0 - 1.6 * m['length_sigma_mm'], rel=1e-12)
    assert m['length_k_sigma_empirical_mm'] == pytest.approx(1.6 * m['length_rmse_mm'], rel=1e-12)


def test_a_run_reports_the_judged_keys(run):
    m = run.metrics()
    for key in ('length_rmse_mm', 'angle_rmse_arcsec', 'length_sigma_mm', 'angle_sigma_arcsec', 'length_k_sigma_mm',
                'angle_k_sigma_arcsec', 'length_k_sigma_empirical_mm', 'angle_k_sigma_empirical_arcsec',
                'margin_length_mm', 'margin_angle_arcsec', 'requirement_holds', 'nees_mean',
                'nees_fraction_in_band', 'inside_3sigma_fraction_length', 'inside_3sigma_fraction_angle'):
        assert key in m
    assert m['settled_steps'] == 31 and m['steps'] == 80      # 10 Hz, t = 0.1 ... 8.0, settled from 5 s
    assert m['settle_s'] == 5.0
    json.dumps(m)


# ---------------------------------------------------------------------------------------------- evidence
def test_evidence_nees_in_its_band_and_l_j_within_three_sigma(setup):
    """
    50 seeded dual-side runs (file seeds 2016, 2018, ..., 2114), 12 s each, outputs t >= 5 s.

    - NEES of the 3-D baseline: the mean over runs x outputs lies in the two-sided 99 % band of
      chi^2(3 runs) / runs (each run counted as one chi^2(3): conservative, since a run's time
      average of correlated chi^2(3) values has at most the variance of one of them), and the
      run-averaged NEES of at least 85 % of the stamps lies in its 95 % band chi^2(3 runs) / runs
      (expected 95 %; the stamps are correlated in time);
    - L and J within their 3 sigma on >= 99 % of the 3550 settled outputs.
    """
    ev = dual_evidence(setup, runs=EVIDENCE_RUNS, duration_s=EVIDENCE_S)
    s = ev.summary()
    print(json.dumps(s, indent=1))
    assert s['runs'] == 50 and s['outputs_per_run'] == 71
    lo, hi = s['nees_mean_band']
    assert (lo, hi) == pytest.approx(chi2_band(3, 50, 0.99))
    assert lo <= s['nees_mean'] <= hi
    assert s['nees_step_fraction_in_band'] >= 0.85
    assert s['inside_3sigma_fraction_length'] >= 0.99 and s['inside_3sigma_fraction_angle'] >= 0.99


# ---------------------------------------------------------------------------------------------- the bag
@pytest.fixture(scope='module')
def bag(tmp_path_factory, run):
    return write_dual_bag(tmp_path_factory.mktemp('dual') / 'offline_bag', run)


def test_the_bag_carries_the_series(bag, run):
    rec = read_dual_bag(bag)
    for i in (1, 2):
        a, b = run.series[f'side{i}'], getattr(rec, f'side{i}')
        assert np.allclose(a[0], b[0], rtol=0, atol=1e-15)
        assert np.array_equal(a[1], b[1]) and np.array_equal(a[3], b[3])
        assert np.allclose(a[2], b[2], rtol=0, atol=1e-15)        # read back through M = dcm(q)^T
    assert np.array_equal(rec.attitude[1], run.series['attitude'][1])
    assert np.array_equal(rec.attitude[2], run.series['attitude'][2])


def test_live_budget_of_the_bag_is_the_last_triples(bag, run, setup):
    lb, info = bag_live_budget(bag, setup)
    last = run.outputs[-1]
    assert info['stamps_s'] == pytest.approx(list(last.stamps_s), abs=1e-12)
    k1 = len(run.series['side1'][0]) - 1
    ref = live_budget(setup.geometry, setup.placements, setup.static, setup.settings, run.series['side1'][3][k1],
                      run.series['side2'][3][k1], run.series['attitude'][2][-1])
    # the headline is evaluated at the triple's poses (what the combiner publishes), not the nominal
    assert lb.sigma_length_m == pytest.approx(last.sigma_length_m, rel=1e-9)
    assert lb.sigma_angle_rad == pytest.approx(last.sigma_angle_rad, rel=1e-9)
    assert 0 < abs(ref.sigma_length_m / lb.sigma_length_m - 1.0) < 1e-5
    a = info['at_triple']
    assert a['sigma_length_mm'] == pytest.approx(last.sigma_length_m * 1e3, rel=1e-12)
    assert a['sigma_angle_arcsec'] == pytest.approx(last.sigma_angle_rad / ARCSEC, rel=1e-12)
    assert abs(a['nominal_vs_triple_rel'][0]) < 1e-5 and abs(a['nominal_vs_triple_rel'][1]) < 2e-5


def test_a_bag_without_a_topic_is_refused_naming_it(tmp_path, run):
    from insar_metrology.bag import SegmentedBagWriter

    with SegmentedBagWriter(tmp_path / 'empty'):
        pass
    with pytest.raises(DualBagError) as err:
        read_dual_bag(tmp_path / 'empty')
    assert str(err.value) == (f'{tmp_path / "empty"}: no /side1/baseline messages in the bag (the live budget '
                              f'needs /side1/baseline, /side2/baseline, {ATTITUDE_TOPIC}; topics: none)')
    with pytest.raises(DualBagError, match='not a directory'):
        read_dual_bag(tmp_path / 'nothing')


# ---------------------------------------------------------------------------------------------- the live bag
LIVE_S = 8.0


@pytest.fixture(scope='module')
def live_bag(tmp_path_factory):
    """
    One live dual-side graph run (``insar-metrology run --config config/dual_side_live.yaml --duration 8
    --bag DIR``, accelerated clock, the file's seed), in a child process; the tests read its bag only.
    """
    pytest.importorskip('rclpy')
    import os
    import subprocess
    import sys

    import yaml

    bag = tmp_path_factory.mktemp('live') / 'bag'
    env = dict(os.environ, PYTHONPATH=str(ROOT / 'src'))
    proc = subprocess.run([sys.executable, '-m', 'insar_metrology.cli', 'run', '--config', str(LIVE), '--duration',
                           str(LIVE_S), '--bag', str(bag)], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    meta = bag / 'metadata.yaml'
    info = yaml.safe_load(meta.read_text())['rosbag2_bagfile_information']
    assert info['custom_data']['insar_metrology.state'] == 'closed', proc.stderr[-3000:]
    return bag



@pytest.mark.ros
def test_live_dual_baseline_equals_the_offline_composition_of_the_recorded_sides(live_bag, setup):
    from insar_metrology.offline.dual import compare_dual, read_dual_recording

    rec = read_dual_recording(live_bag)
    composed = compose_offline(setup.geometry, setup.placements, setup.static, setup.settings, rec.inputs.side1,
                               rec.inputs.side2, rec.inputs.attitude)
    cmp = compare_dual(rec.outputs, composed)
    print(cmp)
    assert cmp['common'] == len(rec.outputs) == int(LIVE_S * 10)
    assert cmp['only_recorded'] == 0 and cmp['only_composed'] == 0
    assert cmp['max_position_m'] <= 1e-9 and cmp['max_covariance_rel'] <= 1e-9


@pytest.mark.ros
def test_live_sigmas_equal_the_budget_of_the_same_bag(live_bag, capsys):
    """
    The combiner's last sigma_L, sigma_J (dual/diagnostics) against ``budget covariance
    --measurement-from`` on the same bag (the same posterior: the last triple): equal to 1e-9 at the
    triple's poses (``at_triple``, the combiner's composition) and for the headline ``live_budget``
    evaluated there (``at=``); at the nominal poses it would differ by ~1e-6 (L) and ~5e-6 (J).
    """
    from insar_metrology.cli import main
    from insar_metrology.offline.dual import read_dual_recording

    rec = read_dual_recording(live_bag)
    last = next(v for _, v in reversed(rec.diagnostics) if v.get('state') == 'OK')
    assert int(last['stamp_side1_ns']) == int(LIVE_S * 1e9)
    assert main(['budget', 'covariance', '--measurement-from', str(live_bag), '--json']) == 0
    d = json.loads(capsys.readouterr().out)
    assert d['dual_side_config'] == 'recorded in the bag' and d['stamps_s'] == pytest.approx([LIVE_S] * 3)
    s_l, s_j = float(last['sigma_length_m']), float(last['sigma_angle_rad'])
    a = d['at_triple']
    assert a['sigma_length_mm'] * 1e-3 == pytest.approx(s_l, rel=1e-9)
    assert a['sigma_angle_arcsec'] * ARCSEC == pytest.approx(s_j, rel=1e-9)
    rel = (d['length_sigma_mm'] * 1e-3 / s_l - 1.0, d['angle_sigma_arcsec'] * ARCSEC / s_j - 1.0)
    print(f'live_budget / live - 1: L {rel[0]:.3g}, J {rel[1]:.3g}')
    assert abs(rel[0]) < 1e-6 and abs(rel[1]) < 1e-6


@pytest.mark.ros
def test_replay_of_the_dual_bag_reproduces_the_live_dual_baseline(live_bag, capsys):
    from insar_metrology.cli import main

    assert main(['replay', str(live_bag), '--json']) == 0
    m = json.loads(capsys.readouterr().out)
    assert all(s['reproduces_live'] for s in m['sides'].values()) and set(m['sides']) == {'side1', 'side2'}
    c = m['dual']['vs_recorded']
    assert m['dual']['reproduces_live'] and c['common'] == int(LIVE_S * 10)
    assert c['max_position_m'] <= 1e-9 and c['max_covariance_rel'] <= 1e-9


@pytest.mark.ros
def test_analyze_of_the_dual_bag_equals_the_offline_run(live_bag, setup, tmp_path, capsys):
    """The live graph is the offline dual-side run: analyze's dual metrics = simulate_dual's (1e-9)."""
    from insar_metrology.cli import main

    assert main(['analyze', str(live_bag), '--out', str(tmp_path), '--json']) == 0
    m = json.loads(capsys.readouterr().out)
    assert set(m['sides']) == {'side1', 'side2'}
    assert m['sides']['side1']['seed'] == 2017 and m['sides']['side2']['seed'] == 2018
    assert (tmp_path / 'side1' / 'report.html').is_file() and (tmp_path / 'side2' / 'report.html').is_file()
    ref = simulate_dual(setup, duration_s=LIVE_S).metrics()
    d = m['dual']
    for key in ('length_rmse_mm', 'angle_rmse_arcsec', 'length_sigma_mm', 'angle_sigma_arcsec', 'length_k_sigma_mm',
                'angle_k_sigma_arcsec', 'margin_length_mm', 'margin_angle_arcsec', 'length_k_sigma_empirical_mm',
                'angle_k_sigma_empirical_arcsec', 'nees_mean', 'nees_fraction_in_band',
                'inside_3sigma_fraction_length', 'inside_3sigma_fraction_angle', 'settled_steps', 'steps'):
        assert d[key] == pytest.approx(ref[key], rel=1e-9, abs=1e-12), key
    assert d['requirement_holds'] == ref['requirement_holds'] and d['static_seed'] == ref['static_seed']
    assert d['final_state'] == 'OK' and d['vs_composition']['max_position_m'] <= 1e-9
