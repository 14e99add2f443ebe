"""`simulate --plots`: paper A's figures 3-6, L/J and NEES/NIS; files are PNGs and the data is right."""

from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from insar_metrology.core.config import load_scenario
from insar_metrology.core.configtools import replace_path
from insar_metrology.core.simulation import simulate

pytest.importorskip('matplotlib')

from insar_metrology.plots.simulation import plot_simulation, simulation_plot_data  # noqa: E402

CONFIG = Path(__file__).resolve().parents[2] / 'config' / 'paper_a.yaml'
ARCSEC = np.pi / 180 / 3600
PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'


@pytest.fixture(scope='module')
def result():
    cfg = replace_path(load_scenario(CONFIG), 'simulation.settle_s', 5.0)
    # 20 runs: paper A's attitude biases barely move (0.01 arcsec per step), so their NEES terms
    # are constant in time and the run average of a few runs is far from its mean for whole runs
    return simulate(cfg, runs=20, seed=7, duration_s=20.0, keep_runs=2)


def test_plot_files_are_pngs(result, tmp_path):
    paths = plot_simulation(result, tmp_path / 'figs')
    names = [p.name for p in paths]
    assert names == ['fig3_x_error_before.png', 'fig4_x_error_after.png', 'fig5_length_error.png',
                     'fig6_pointing_error.png', 'length_angle_error.png', 'nees_nis.png']
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == PNG_SIGNATURE, p
        assert len(data) > 10_000, (p, len(data))
        # IHDR: width and height, big-endian, right after the signature and chunk header
        w, h = int.from_bytes(data[16:20], 'big'), int.from_bytes(data[20:24], 'big')
        assert w >= 400 and h >= 250


def test_plotted_errors_and_sigmas_match_an_independent_computation(result):
    d = simulation_plot_data(result, run=1)
    T = result.fm.mast.T
    m0 = result.fm.geom.m
    for k in (0, 1, 57, result.steps):
        xt, xf, P = result.x_true[k, 1], result.x_filt[k, 1], result.kept_P[k, 1]
        # fig. 3: the true baseline error before estimation, x component, mm
        assert d['before_mm'][k, 0] == pytest.approx(1e3 * sum(T[0, j] * xt[j] for j in range(16)))
        # figs 4-6: error after estimation and 3 sigma from T P T^T, one row at a time
        for i in range(6):
            e = sum(T[i, j] * (xf[j] - xt[j]) for j in range(16))
            var = sum(T[i, a] * P[a, b] * T[i, b] for a in range(16) for b in range(16))
            if i < 3:
                assert d['after_mm'][k, i] == pytest.approx(1e3 * e, abs=1e-12)
                assert d['after_3sigma_mm'][k, i] == pytest.approx(3e3 * np.sqrt(var), rel=1e-9)
            else:
                assert d['pointing_arcsec'][k, i - 3] == pytest.approx(e / ARCSEC, abs=1e-9)
                assert d['pointing_3sigma_arcsec'][k, i - 3] == pytest.approx(3 * np.sqrt(var) / ARCSEC,
                                                                             rel=1e-9)
        # length error: |m_hat| - |m| directly
        m_hat = m0 + T[:3] @ xf
        m_true = m0 + T[:3] @ xt
        assert d['length_mm'][k] == pytest.approx(1e3 * (np.linalg.norm(m_hat) - np.linalg.norm(m_true)),
                                                  abs=1e-9)
        J = lambda m: np.arctan(m[2] / np.hypot(m[0], m[1]))  # noqa: E731
        assert d['angle_arcsec'][k] == pytest.approx((J(m_hat) - J(m_true)) / ARCSEC, abs=1e-6)
    # the baseline along +y: the length error is the y error, its sigma the y sigma
    np.testing.assert_allclose(d['length_3sigma_mm'][1:], d['after_3sigma_mm'][1:, 1], rtol=1e-6)


def test_nees_nis_bands(result):
    d = simulation_plot_data(result)
    N = result.runs
    np.testing.assert_allclose(d['nees']['avg'], result.nees[1:].mean(axis=1))
    np.testing.assert_allclose(d['nees']['lo'], stats.chi2.ppf(0.025, 16 * N) / N)
    np.testing.assert_allclose(d['nees']['hi'], stats.chi2.ppf(0.975, 16 * N) / N)
    k = 10
    dof = result.nis_dof[k + 1].sum()
    assert dof == 9 * N                  # paper A's linear model: 6 camera + 3 laser rows per step
    assert d['nis']['avg'][k] == pytest.approx(result.nis[k + 1].sum() / N)
    assert d['nis']['hi'][k] == pytest.approx(stats.chi2.ppf(0.975, dof) / N)
    # a consistent filter: most steps in band
    inside = (d['nees']['avg'] >= d['nees']['lo']) & (d['nees']['avg'] <= d['nees']['hi'])
    assert inside.mean() > 0.7


def test_run_without_kept_covariance_is_refused(result):
    with pytest.raises(ValueError, match='kept covariance'):
        simulation_plot_data(result, run=3)
