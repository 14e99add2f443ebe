"""
The dual-side figures' one definition (:func:`insar_metrology.metrics.dual_figures`, issue #16)
against values computed by hand on a three-output series: the requirement figures from the RMS
published sigma, the RMSE beside them, the 3-dof NEES and its chi^2(3) band, the 3-sigma fractions,
the settled part, a missing sigma, and the empty series.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from insar_metrology.core.frames import ARCSEC
from insar_metrology.core.kalman import chi2_band
from insar_metrology.metrics import dual_errors, dual_figures

K, REQ_L, REQ_J = 1.6, 1e-3, 2.0 * ARCSEC


def _series():
    """t = 4, 5, 6 s (settled from 5 s); the first output is far off and must not count."""
    t = np.array([4.0, 5.0, 6.0])
    b_true = np.tile([0.0, 125.0, 0.0], (3, 1))
    b_hat = b_true + np.array([[9.0, 9.0, 9.0], [0.0, 1e-3, 2e-3], [0.0, -3e-3, -2e-3]])
    cov = np.array([np.eye(3) * 1e-6, np.diag([1e-6, 1e-6, 4e-6]), np.diag([1e-6, 1e-6, 4e-6])])
    s_l = np.array([1.0, 0.7e-3, 0.1e-3])                     # RMS of the settled two: sqrt((0.49 + 0.01) / 2) = 0.5 mm
    s_j = np.array([1.0, 1.0 * ARCSEC, 7.0 * ARCSEC])         # RMS: sqrt((1 + 49) / 2) = 5 arcsec
    return t, b_hat, cov, s_l, s_j, b_true


def test_dual_figures_by_hand():
    t, b_hat, cov, s_l, s_j, b_true = _series()
    m = dual_figures(t, b_hat, cov, s_l, s_j, b_true, 5.0, K, REQ_L, REQ_J)
    dl = np.array([math.hypot(125.001, 0.002) - 125.0, math.hypot(124.997, 0.002) - 125.0])   # ~ +1 mm, -3 mm
    dj = np.array([math.atan2(2e-3, 125.001), math.atan2(-2e-3, 124.997)])                     # ~ +-3.30 arcsec
    assert (m['steps'], m['settled_steps'], m['settle_s']) == (3, 2, 5.0)
    assert (m['k_sigma'], m['requirement_length_mm']) == (1.6, 1.0)
    assert m['requirement_angle_arcsec'] == pytest.approx(2.0, rel=1e-12)
    # the budget the combiner claims: RMS of the published sigma, k x that, requirement - k x that
    assert m['length_sigma_mm'] == pytest.approx(0.5, rel=1e-12)
    assert m['angle_sigma_arcsec'] == pytest.approx(5.0, rel=1e-12)
    assert m['length_k_sigma_mm'] == pytest.approx(0.8, rel=1e-12)
    assert m['angle_k_sigma_arcsec'] == pytest.approx(8.0, rel=1e-12)
    assert m['margin_length_mm'] == pytest.approx(0.2, rel=1e-9)
    assert m['margin_angle_arcsec'] == pytest.approx(-6.0, rel=1e-12)
    assert m['requirement_holds'] is False                    # the angle fails
    # the errors seen, beside it
    assert m['length_rmse_mm'] == pytest.approx(math.sqrt(np.mean(dl ** 2)) * 1e3, rel=1e-9)
    assert m['length_rmse_mm'] == pytest.approx(math.sqrt(5.0), rel=1e-4)
    assert m['angle_rmse_arcsec'] == pytest.approx(math.sqrt(np.mean(dj ** 2)) / ARCSEC, rel=1e-9)
    assert m['length_k_sigma_empirical_mm'] == pytest.approx(1.6 * math.sqrt(np.mean(dl ** 2)) * 1e3, rel=1e-9)
    assert m['angle_k_sigma_empirical_arcsec'] == pytest.approx(1.6 * math.sqrt(np.mean(dj ** 2)) / ARCSEC, rel=1e-9)
    # NEES: 1e-6/1e-6 + 4e-6/4e-6 = 2 (inside [0.216, 9.35]) and 9e-6/1e-6 + 4e-6/4e-6 = 10 (above)
    lo, hi = chi2_band(3, 1, 0.95)
    assert (lo, hi) == pytest.approx((0.2158, 9.3484), abs=1e-4)          # chi^2(3) 2.5 / 97.5 %, tabulated
    assert m['nees_band'] == [lo, hi] and m['nees_dof'] == 3
    assert m['nees_mean'] == pytest.approx(6.0, rel=1e-9)
    assert m['nees_fraction_in_band'] == 0.5
    # 3 sigma: L 1.0 mm <= 2.1 mm yes, 3.0 mm <= 0.3 mm no; J 3.30" <= 3" no, 3.30" <= 21" yes
    assert m['inside_3sigma_fraction_length'] == 0.5 and m['inside_3sigma_fraction_angle'] == 0.5
    e = dual_errors(t, b_hat, cov, s_l, s_j, b_true, 5.0)
    assert list(e.settled) == [False, True, True]
    assert np.allclose(e.nees[1:], [2.0, 10.0], rtol=1e-9, atol=0)
    assert list(e.inside_length[1:]) == [True, False] and list(e.inside_angle[1:]) == [False, True]


def test_the_requirement_holds_on_the_published_sigma_not_the_errors():
    t, b_hat, cov, s_l, s_j, b_true = _series()
    m = dual_figures(t, b_hat, cov, s_l, s_j, b_true, 5.0, K, REQ_L, 10.0 * ARCSEC)
    assert m['margin_angle_arcsec'] == pytest.approx(2.0, rel=1e-9) and m['margin_length_mm'] > 0
    assert m['requirement_holds'] is True
    assert m['length_k_sigma_empirical_mm'] > 1.0             # the errors exceed 1 mm at 1.6 x RMSE: not the budget


def test_a_missing_sigma_is_left_out_and_nothing_settled_means_all():
    t, b_hat, cov, s_l, s_j, b_true = _series()
    s_l = s_l.copy()
    s_l[2] = np.nan                                            # its diagnostics never arrived
    m = dual_figures(t, b_hat, cov, s_l, s_j, b_true, 5.0, K, REQ_L, REQ_J)
    assert m['length_sigma_mm'] == pytest.approx(0.7, rel=1e-12)
    assert m['inside_3sigma_fraction_length'] == 1.0           # over the one output with a sigma
    assert m['settled_steps'] == 2 and m['length_rmse_mm'] == pytest.approx(math.sqrt(5.0), rel=1e-4)
    late = dual_figures(t, b_hat, cov, s_l, s_j, b_true, 100.0, K, REQ_L, REQ_J)
    assert late['settled_steps'] == 3 and late['length_rmse_mm'] > 1000.0


def test_an_empty_series_has_only_its_settings():
    z3, z33 = np.zeros((0, 3)), np.zeros((0, 3, 3))
    m = dual_figures(np.zeros(0), z3, z33, np.zeros(0), np.zeros(0), z3, 5.0, K, REQ_L, REQ_J)
    assert set(m) == {'steps', 'settle_s', 'k_sigma', 'requirement_length_mm', 'requirement_angle_arcsec'}
    assert m['steps'] == 0
    with pytest.raises(ValueError, match='different lengths'):
        dual_errors(np.zeros(2), z3, z33, np.zeros(0), np.zeros(0), z3, 5.0)
