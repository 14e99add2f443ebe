"""Closed-loop Monte Carlo: statistical consistency with chi^2 bounds, CRLB, smoother, dump."""

import json
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from insar_metrology.core.config import load_scenario
from insar_metrology.core.configtools import replace_path
from insar_metrology.core.simulation import dump_run0, simulate, smooth_kept_runs, smoother_metrics

CONFIG = Path(__file__).resolve().parents[2] / 'config'


@pytest.fixture(scope='module')
def paper_a_run():
    cfg = replace_path(load_scenario(CONFIG / 'paper_a.yaml'), 'simulation.settle_s', 10.0)
    return simulate(cfg, runs=60, seed=5, duration_s=40.0, keep_runs=10)


def _band(dof_total, runs, p):
    return stats.chi2.ppf((1 - p) / 2, dof_total) / runs, stats.chi2.ppf((1 + p) / 2, dof_total) / runs


def test_nees_and_nis_inside_chi2_bounds(paper_a_run):
    r = paper_a_run
    N = r.runs
    assert r.metrics['nees_fraction_in_band'] >= 0.90
    assert r.metrics['nis_fraction_in_band'] >= 0.90
    # At 10 steps 4 s apart the run average of NEES is chi^2(16 N)/N if the filter is consistent;
    # each must lie in its two-sided 99.9 % band (all ten pass with probability 0.99).
    lo, hi = _band(16 * N, N, 0.999)
    for k in range(80, 801, 80):
        assert lo <= r.nees[k].mean() <= hi, k
        lo_s, hi_s = _band(r.nis_dof[k].sum(), N, 0.999)
        assert lo_s <= r.nis[k].sum() / N <= hi_s, k


def test_filter_with_wrong_noise_model_fails_the_same_check():
    """Negative control: a filter whose Q is 4x too small is flagged by the same metrics."""
    # the SI-literal reading: its process noise dominates the error, so a 4x error in Q shows
    cfg = replace_path(load_scenario(CONFIG / 'paper_a_literal.yaml'), 'simulation.settle_s', 10.0)
    wrong = simulate(replace_path(cfg, 'filter.process_noise_scale', 0.25), runs=60, seed=5,
                     duration_s=20.0)
    assert wrong.metrics['nees_fraction_in_band'] < 0.1
    assert wrong.metrics['nees_mean'] > 16 * 1.5
    assert wrong.metrics['nis_fraction_in_band'] < 0.5


def test_crlb_ratio_is_one_for_the_linear_model(paper_a_run):
    m = paper_a_run.metrics
    # RMSE over 60 runs x 750 steps (correlated): a few percent of sampling error
    assert 0.93 <= m['crlb_ratio_length'] <= 1.07
    assert 0.93 <= m['crlb_ratio_baseline_angle'] <= 1.07
    assert 0.93 <= m['crlb_ratio_pointing'] <= 1.07
    # for the linear model the PCRLB equals the filter's own (Riccati) covariance
    Tp = paper_a_run.fm.mast.T[:3]
    k = paper_a_run.steps
    np.testing.assert_allclose(Tp @ paper_a_run.crlb[k] @ Tp.T, Tp @ paper_a_run.kept_P[k, 0] @ Tp.T,
                               rtol=1e-6)


def test_gate_rejection_rate_is_one_minus_alpha(paper_a_run):
    r = paper_a_run
    p = r.cfg.filter.gate_probability
    for sensor in ('camera', 'laser'):
        n = r.runs * r.steps
        rejected = int((~r.accepted[sensor][1:]).sum())
        assert stats.binomtest(rejected, n, 1 - p).pvalue > 1e-3


def test_smoother_rmse_below_filter(paper_a_run):
    sm = smoother_metrics(paper_a_run, smooth_kept_runs(paper_a_run))
    assert sm['smoother_length_rmse_mm'] < 0.95 * sm['filter_length_rmse_mm_kept']
    assert sm['smoother_baseline_angle_rmse_arcsec'] < sm['filter_baseline_angle_rmse_arcsec_kept']


def test_dump_replays_with_an_independent_textbook_filter(paper_a_run, tmp_path):
    path = tmp_path / 'run0.npz'
    dump_run0(paper_a_run, path)
    d = np.load(path)
    assert {'Phi', 'Q', 'H', 'R', 'P0', 'x0', 'dt', 'Z', 'x_filt', 'P_filt', 'x_true', 'order'} <= set(d)
    x, P = d['x0'], d['P0']
    H, R, Phi, Q = d['H'], d['R'], d['Phi'], d['Q']
    rejected = ~np.stack([paper_a_run.accepted['camera'][1:, 0], paper_a_run.accepted['laser'][1:, 0]], 1)
    for k in range(d['Z'].shape[0]):
        x, P = Phi @ x, Phi @ P @ Phi.T + Q
        for j, rows in enumerate((slice(0, 6), slice(6, 9))):
            if rejected[k, j]:
                continue
            Hs, Rs = H[rows], R[rows, rows]
            K = P @ Hs.T @ np.linalg.inv(Hs @ P @ Hs.T + Rs)      # textbook, with an inverse
            x = x + K @ (d['Z'][k, rows] - Hs @ x)
            A = np.eye(16) - K @ Hs
            P = A @ P @ A.T + K @ Rs @ K.T
    np.testing.assert_allclose(x, d['x_filt'][-1], atol=1e-9 * np.abs(d['x_filt'][-1]).max())
    np.testing.assert_allclose(P, d['P_filt'][-1], rtol=1e-6, atol=1e-15)


def test_dump_refuses_the_exact_model(tmp_path):
    from insar_metrology.core.configtools import ConfigError
    r = simulate(load_scenario(CONFIG / 'srtm.yaml'), runs=2, duration_s=25.0)
    with pytest.raises(ConfigError, match="--dump: only the linear measurement model"):
        dump_run0(r, tmp_path / 'x.npz')


def test_simulate_cli_json_keys(capsys):
    from insar_metrology.cli import main
    rc = main(['simulate', '--config', str(CONFIG / 'paper_a.yaml'), '--runs', '3', '--duration', '25',
               '--seed', '9', '--json'])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert {'length_rmse_mm', 'baseline_angle_rmse_arcsec', 'pointing_rmse_arcsec', 'pointing_rmse_arcsec_xyz',
            'position_rmse_mm_xyz', 'nees_fraction_in_band', 'nis_fraction_in_band', 'crlb_ratio_length',
            'crlb_ratio_baseline_angle', 'crlb_ratio_pointing', 'runs', 'steps', 'wall_s', 'seed'} <= set(out)
    assert 'attitude_rmse_arcsec_xyz' not in out           # renamed: mu is the pointing
    # the pooled pointing RMSE is the RMS of the three per-axis RMSEs (one of Fig. 6's curves)
    assert out['pointing_rmse_arcsec'] == pytest.approx(np.sqrt(np.mean(np.square(out['pointing_rmse_arcsec_xyz']))))
    assert (out['runs'], out['steps'], out['seed']) == (3, 500, 9)


def test_simulate_cli_bad_override_names_the_key(capsys):
    from insar_metrology.cli import main
    rc = main(['simulate', '--config', str(CONFIG / 'paper_a.yaml'), '--set', 'laser.sigma_m=-1'])
    assert rc == 2
    assert '--set: laser.sigma_m: value -1.0 is out of range' in capsys.readouterr().err


def test_thruster_impulses_kick_the_modal_rates():
    cfg = load_scenario(CONFIG / 'paper_a.yaml')
    rate = (1e-3, 0.0, 0.0, 0.0, 2e-3)
    for key, value in (('mast.impulse_period_s', 1.0), ('mast.impulse_rate', rate),
                       ('mast.thermal_var', (0.0,) * 6), ('mast.modal_var', (0.0,) * 10),
                       ('initial.truth_from_prior', False), ('simulation.settle_s', 1.0)):
        cfg = replace_path(cfg, key, value)
    r = simulate(cfg, runs=1, duration_s=2.0)
    x = r.x_true[:, 0]
    # without noise the truth is zero until the first impulse at t = 1 s (step 20), then the
    # impulse's rate jump propagates by the exact free decay
    assert np.all(x[:20] == 0.0)
    np.testing.assert_allclose(x[20, 7::2], rate, atol=0)
    Phi, _ = r.fm.mast.discretise(0.05)
    np.testing.assert_allclose(x[21], Phi @ x[20], atol=1e-18)
    assert abs(x[40, 7] - (Phi @ x[39])[7] - rate[0]) < 1e-15           # second impulse at t = 2 s


def test_structural_errors_offset_the_apparent_truth():
    # the SI-literal reading: its prior and random walks are broad enough to absorb the apparent
    # offset within the run (paper_a's 0.01 arcsec attitude walk would keep its 2 arcsec prior)
    cfg = load_scenario(CONFIG / 'paper_a_literal.yaml')
    for key, value in (('structural.sigma_a_m', 1e-3), ('structural.sigma_alpha_rad', 1e-4),
                       ('structural.sigma_d_m', 1e-3), ('structural.sigma_delta_rad', 1e-4),
                       ('simulation.settle_s', 1.0)):
        cfg = replace_path(cfg, key, value)
    r = simulate(cfg, runs=400, duration_s=30.0, keep_runs=1)
    s6 = r.structural
    # drawn once per run: 400 runs with the configured sigmas -> the position offset RMS is
    # sqrt(sigma_a^2 + sigma_d^2 + levers * sigma_angles^2) > 1.4 mm per axis
    assert s6.shape == (400, 6) and np.all(np.std(s6[:, :3], axis=0) > 1.3e-3)
    assert r.metrics['structural_length_rms_mm'] > 1.0
    # the estimator can only reach the apparent state X - [s6; 0] (the camera view sees no s6)
    from insar_metrology.core.truth import draw_structural, stream
    again = draw_structural(cfg, r.fm.geom, stream(cfg.simulation.seed, 'structural'), 400)
    np.testing.assert_array_equal(again.s6, s6)
    # ... and is consistent about it once the prior (which knows nothing of s6) is forgotten (the
    # weakly observable combinations decay with the modes, ~10 s): the run-averaged NEES against
    # X_app over the last 10 steps lies in its 99.9 % chi^2 band
    lo, hi = _band(16 * 400, 400, 0.999)      # one step's band (the 10 steps are correlated)
    assert lo <= r.nees[-10:].mean() <= hi


def test_a_run_that_never_settles_has_nan_settled_metrics_and_no_warning():
    """srtm, 5 s simulated with settling at 50 s: the settled figures NaN, the others finite, no numpy warning."""
    import math
    import warnings
    cfg = replace_path(load_scenario(Path(__file__).parents[2] / 'config' / 'srtm.yaml'), 'simulation.settle_s', 50.0)
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        m = simulate(cfg, runs=3, duration_s=5.0).metrics
    for key in ('length_rmse_mm', 'baseline_angle_rmse_arcsec', 'length_sigma_filter_mm', 'crlb_ratio_length',
                'pointing_rmse_arcsec'):
        assert math.isnan(m[key]), key
    assert math.isfinite(m['nees_mean']) and math.isfinite(m['nis_mean_per_dof']) and m['steps'] == 100
