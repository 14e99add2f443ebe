"""The single-run estimator, its outputs, and its equality with the batched simulation."""

from pathlib import Path

import numpy as np
import pytest

from insar_metrology.core.config import load_scenario
from insar_metrology.core.configtools import replace_path
from insar_metrology.core.estimator import (BaselineEstimator, FilterModel, length_angle,
                                            length_angle_gradients)
from insar_metrology.core.simulation import simulate

CONFIG = Path(__file__).resolve().parents[2] / 'config'


def test_length_angle_gradients_against_finite_differences():
    m = np.array([0.7, 59.3, -0.4])
    C_L, C_J = length_angle_gradients(m)
    h = 1e-6
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        (Lp, Jp), (Lm, Jm) = length_angle(m + e), length_angle(m - e)
        assert (Lp - Lm) / (2 * h) == pytest.approx(C_L[i], rel=1e-6, abs=1e-12)
        assert (Jp - Jm) / (2 * h) == pytest.approx(C_J[i], rel=1e-6, abs=1e-12)


def test_length_angle_by_hand():
    L, J = length_angle(np.array([3.0, 4.0, 12.0]))
    assert L == pytest.approx(13.0)
    assert J == pytest.approx(np.arctan2(12.0, 5.0))


def _replay_run0(res, cfg):
    """Feed run 0's raw measurements to the single-run estimator."""
    est = BaselineEstimator(FilterModel.from_config(cfg))
    zc, mc, fc = res.raw_run0['camera']
    zl, ml, fl = res.raw_run0['laser']
    out = [est.x.copy()]
    for k in range(1, res.steps + 1):
        t = res.t[k]
        if fc[k]:
            est.update_camera(t, np.where(mc[k], zc[k], np.nan).reshape(3, 2), mc[k, ::2])
        if fl[k]:
            est.update_laser(t, zl[k])
        out.append(est.x.copy())
    return np.array(out), est


@pytest.mark.parametrize('name, overrides', [
    ('paper_a', {}),                                         # grouped covariances (fixed H)
    ('paper_a', {'filter.lockout_count': 1, 'filter.gate_probability': 0.9,
                 'filter.lockout_action': 'reinit'}),      # many rejections and re-inits
    ('srtm', {}),                                            # EKF, exact model, per-run P
    ('srtm', {'filter.kind': 'kf'}),                         # fixed H on the exact model
])
def test_batched_simulation_equals_single_filter(name, overrides):
    cfg = load_scenario(CONFIG / f'{name}.yaml')
    cfg = replace_path(cfg, 'simulation.settle_s', 1.0)
    for key, value in overrides.items():
        cfg = replace_path(cfg, key, value)
    res = simulate(cfg, runs=7, seed=11, duration_s=10.0, keep_runs=1)
    x_single, est = _replay_run0(res, cfg)
    scale = np.abs(res.x_filt[:, 0]).max()
    assert np.abs(x_single - res.x_filt[:, 0]).max() <= 1e-12 * scale
    np.testing.assert_allclose(est.P, res.kept_P[-1, 0], rtol=0, atol=1e-12 * np.abs(est.P).max())
    if 'filter.lockout_count' in overrides:
        assert est.reinits > 0 and sum(est.rejections.values()) > 0


def test_output_is_eq8_and_its_covariance():
    cfg = load_scenario(CONFIG / 'paper_a.yaml')
    fm = FilterModel.from_config(cfg)
    est = BaselineEstimator(fm)
    est.x = np.random.default_rng(2).normal(0, 1e-3, 16)
    out = est.output()
    T = fm.mast.T
    np.testing.assert_allclose(out.error, T @ est.x, atol=1e-18)
    np.testing.assert_allclose(out.error_cov, T @ fm.P0 @ T.T, rtol=1e-12)
    np.testing.assert_allclose(out.m, fm.geom.m + (T @ est.x)[:3], atol=1e-15)
    C_L, _ = length_angle_gradients(out.m)
    assert out.sigma_length_m == pytest.approx(np.sqrt(C_L @ out.error_cov[:3, :3] @ C_L), rel=1e-12)


def test_predicting_backwards_is_refused():
    est = BaselineEstimator(FilterModel.from_config(load_scenario(CONFIG / 'paper_a.yaml')), t0=5.0)
    with pytest.raises(ValueError, match='cannot predict backwards'):
        est.predict_to(4.0)
