"""Monte Carlo: vectorised vs per-sample oracle, and against the linear covariance."""

import math

import numpy as np
import pytest
from scipy import stats

from insar_metrology.budget.allocation import (LinksAllocation, Allocation, Sigma3, SourcesFull,
                                               paper_b_allocation, sigma_by_source, sigma_total)
from insar_metrology.budget.chain import Chain
from insar_metrology.budget.geometry import DualSideConfig, dof_index
from insar_metrology.budget.montecarlo import linear_budget, run_montecarlo, run_montecarlo_loop
from insar_metrology.budget.sensitivity import ARCSEC, UM


@pytest.fixture(scope='module')
def chain():
    return Chain(DualSideConfig())


def test_vectorised_equals_loop_same_draws(chain):
    sig = sigma_total(paper_b_allocation())
    a = run_montecarlo(chain, sig, 1500, seed=5, chunk=400, keep=1500)
    b = run_montecarlo_loop(chain, sig, 1500, seed=5, chunk=400)
    np.testing.assert_allclose(a.kept_length_m, b.kept_length_m, rtol=1e-12,
                               atol=1e-12 * np.max(np.abs(b.kept_length_m)))
    np.testing.assert_allclose(a.kept_angle_rad, b.kept_angle_rad, rtol=1e-12,
                               atol=1e-12 * np.max(np.abs(b.kept_angle_rad)))
    assert a.std_length_m == pytest.approx(b.std_length_m, rel=1e-12)
    assert a.std_angle_rad == pytest.approx(b.std_angle_rad, rel=1e-12)
    assert a.mean_length_m == pytest.approx(b.mean_length_m, rel=1e-9, abs=1e-15)


def test_mc_within_chi2_bounds_of_linear(chain):
    alloc = paper_b_allocation()
    n = 400_000
    res = run_montecarlo(chain, sigma_total(alloc), n, seed=2024)
    lin = linear_budget(chain, alloc)
    # (n - 1) s^2 / sigma^2 ~ chi2(n - 1): two-sided 99.9 % interval for each output
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], n - 1)
    for s, sigma in ((res.std_length_m, lin.std_length_m), (res.std_angle_rad, lin.std_angle_rad)):
        q = (n - 1) * s * s / (sigma * sigma)
        assert lo < q < hi, (s, sigma)
    # means are zero to first order; the mean's 99.9 % bound
    z = stats.norm.ppf(0.9995)
    assert abs(res.mean_length_m) < z * lin.std_length_m / math.sqrt(n) + 1e-9
    assert abs(res.mean_angle_rad) < z * lin.std_angle_rad / math.sqrt(n) + 1e-12


def test_linear_budget_by_hand(chain):
    # one DOF only: std_L = |dL/dY| sigma, with dL/dY from central differences (not the analytic code)
    only = Allocation(links=LinksAllocation(b1_t1=SourcesFull(measurement=Sigma3(y_um=300.0))))
    num = chain.exact_sensitivities()
    j = dof_index('B1-T1', 'Y')
    lin = linear_budget(chain, only, 1.6)
    assert lin.std_length_m == pytest.approx(abs(num[0, j]) * 100e-6, rel=1e-6)
    assert lin.length_k_sigma_mm == pytest.approx(1.6 * abs(num[0, j]) * 0.1, rel=1e-6)
    # sources of one DOF combine by variance: sigma^2 = sum of (3 sigma_k / 3)^2
    two = Allocation(links=LinksAllocation(b1_t1=SourcesFull(measurement=Sigma3(y_um=300.0),
                                                             thermal=Sigma3(y_um=400.0))))
    assert sigma_total(two)[j] == pytest.approx(500e-6 / 3, rel=1e-12)
    lin2 = linear_budget(chain, two, 1.6)
    shares = [lin2.summary()['by_source'][s]['length_variance_share'] for s in ('measurement', 'thermal')]
    assert shares == pytest.approx([9 / 25, 16 / 25], rel=1e-9)


def test_paper_b_table5_against_hand_rss(chain):
    # Table 5 on both B-T links; the hand RSS uses the dominant terms only (Y for length, Z for
    # angle) with the sensitivities of the paper's tables, so agreement is to ~10 %
    lin = linear_budget(chain, paper_b_allocation(), 1.6)
    y3 = math.sqrt(50 ** 2 + 300 ** 2 + 30 ** 2 + 10 ** 2)                 # um, 3 sigma
    z3 = math.sqrt(50 ** 2 + 300 ** 2 + 100 ** 2)
    a3 = math.sqrt(5 ** 2 + 50 ** 2 + 3 ** 2)                              # arcsec (Ax, Az)
    l_hand = 1.6 * math.sqrt((0.99952 ** 2 + 0.99981 ** 2) * (y3 / 3) ** 2
                             + (1.54868 ** 2 + 2.3323 ** 2 + 3.24361 ** 2 + 2.43246 ** 2) * (a3 / 3) ** 2)
    assert lin.length_k_sigma_mm == pytest.approx(l_hand / 1000, rel=0.1)
    ay3 = math.sqrt(5 ** 2 + 50 ** 2 + 10 ** 2)
    j_hand = 1.6 * math.sqrt(2 * (0.001653 * z3 / 3) ** 2 + (0.00464 ** 2 + 0.00339 ** 2) * (a3 / 3) ** 2
                             + (0.00406 ** 2 + 0.00411 ** 2) * (ay3 / 3) ** 2)
    assert lin.angle_k_sigma_arcsec == pytest.approx(j_hand, rel=0.1)


def test_chunks_bound_memory(chain):
    res = run_montecarlo(chain, sigma_total(paper_b_allocation()), 50_000, seed=1, chunk=1000)
    assert res.kept_length_m is None and res.samples == 50_000


def test_sigma_by_source_units():
    by = sigma_by_source(paper_b_allocation())
    j = dof_index('B2-T2', 'Jy')
    assert by['thermal'][j] == pytest.approx(10 * ARCSEC / 3)
    assert by['measurement'][dof_index('B1-T1', 'X')] == pytest.approx(300 * UM / 3)
    assert by['calibration'][dof_index('S-B1', 'X')] == 0.0
