"""The --rule paper|physical inputs (paper B section 5) and Table 5 by the paper's rule."""

import json
import math

import numpy as np
import pytest
from scipy import stats

from insar_metrology.budget.allocation import (Allocation, LinksAllocation, Sigma3, SourcesFull, error_inputs,
                                               paper_b_allocation, scale_sources, sigma_total)
from insar_metrology.budget.chain import Chain
from budget_cli import run as _run
from insar_metrology.budget.geometry import DualSideConfig, dof_index
from insar_metrology.budget.montecarlo import (linear_budget, repeat_montecarlo, residual_equivalents,
                                               run_montecarlo, run_rule_montecarlo)
from insar_metrology.budget.paper import (PAPER_MC_ANGLE_ARCSEC, PAPER_MC_LENGTH_MM, PAPER_SAMPLES, TABLE3_LENGTH,
                                          TABLE4_ANGLE)
from insar_metrology.budget.sensitivity import ARCSEC, UM

# Table 5 (B1-T1), typed in again from the paper for the hand values (not read from paper.py):
# per DOF the random terms measurement + thermal + drift, and the calibration residual.
HAND_RANDOM_SUM = {'X': 300 + 100 + 5, 'Y': 300 + 30 + 10, 'Z': 300 + 100 + 0,             # um
                   'Jx': 50 + 3 + 0, 'Jy': 50 + 10 + 0, 'Jz': 50 + 3 + 0}                   # arcsec
HAND_CAL = {'X': 50, 'Y': 50, 'Z': 50, 'Jx': 5, 'Jy': 5, 'Jz': 5}
HAND_RSS3 = {'X': math.sqrt(50**2 + 300**2 + 100**2 + 5**2), 'Y': math.sqrt(50**2 + 300**2 + 30**2 + 10**2),
             'Z': math.sqrt(50**2 + 300**2 + 100**2), 'Jx': math.sqrt(5**2 + 50**2 + 3**2),
             'Jy': math.sqrt(5**2 + 50**2 + 10**2), 'Jz': math.sqrt(5**2 + 50**2 + 3**2)}
SE_2000 = 1.0 / math.sqrt(2 * (PAPER_SAMPLES - 1))       # relative standard error of a std, 1.58 %


@pytest.fixture(scope='module')
def chain():
    return Chain(DualSideConfig())


def _unit(p):
    return ARCSEC if p.startswith('J') else UM


def test_paper_rule_sigma_by_hand():
    inp = error_inputs(paper_b_allocation(), 'paper')
    for link in ('B1-T1', 'B2-T2'):
        for p, v in HAND_RANDOM_SUM.items():
            j = dof_index(link, p)
            assert inp.sigma_si[j] == pytest.approx(v * _unit(p), rel=1e-12)
            assert inp.systematic_si[j] == pytest.approx(HAND_CAL[p] * _unit(p), rel=1e-12)
    assert inp.sigma_si[dof_index('S-B1', 'Jx')] == 0.0
    # the variance parts add up to sigma^2 (the sources of one DOF add linearly)
    total = sum(inp.variance_parts.values())
    np.testing.assert_allclose(total, inp.sigma_si ** 2, rtol=1e-12)
    assert np.all(inp.variance_parts['calibration'] == 0)


def test_physical_rule_is_todays_sigma():
    alloc = paper_b_allocation()
    inp = error_inputs(alloc, 'physical')
    np.testing.assert_array_equal(inp.sigma_si, sigma_total(alloc))
    assert not np.any(inp.systematic_si)
    for p, v in HAND_RSS3.items():
        assert inp.sigma_si[dof_index('B1-T1', p)] == pytest.approx(v / 3 * _unit(p), rel=1e-12)


def test_unknown_rule_names_option():
    with pytest.raises(ValueError, match='--rule'):
        error_inputs(paper_b_allocation(), 'both')


def test_linear_paper_rule_one_dof_by_hand(chain):
    # one DOF, two random sources and a calibration: sigma_L = |dL/dY| (300 + 30) um under the paper
    # rule (numerical sensitivity of the exact chain, not the analytic code); calibration not in it
    only = Allocation(links=LinksAllocation(b1_t1=SourcesFull(measurement=Sigma3(y_um=300.0),
                                                              thermal=Sigma3(y_um=30.0),
                                                              calibration=Sigma3(y_um=50.0))))
    num = chain.exact_sensitivities()
    j = dof_index('B1-T1', 'Y')
    lin = linear_budget(chain, only, 1.6, rule='paper')
    assert lin.std_length_m == pytest.approx(abs(num[0, j]) * 330e-6, rel=1e-6)
    assert math.sqrt(lin.systematic_cov[0, 0]) == pytest.approx(abs(num[0, j]) * 50e-6, rel=1e-6)
    s = lin.summary()
    assert s['rule'] == 'paper'
    assert s['by_source']['measurement']['length_variance_share'] == pytest.approx(300 / 330, rel=1e-9)
    assert s['by_source']['thermal']['length_variance_share'] == pytest.approx(30 / 330, rel=1e-9)
    # physical on the same allocation: sqrt(300^2 + 30^2 + 50^2) / 3
    phys = linear_budget(chain, only, 1.6, rule='physical')
    assert phys.std_length_m == pytest.approx(abs(num[0, j]) * math.sqrt(300**2 + 30**2 + 50**2) / 3 * 1e-6,
                                              rel=1e-6)


def test_mc_paper_rule_within_chi2_of_linear(chain):
    alloc = paper_b_allocation()
    n = 200_000
    res = run_rule_montecarlo(chain, alloc, n, rule='paper', seed=77)
    lin = linear_budget(chain, alloc, rule='paper')
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], n - 1)
    for s, sigma in ((res.std_length_m, lin.std_length_m), (res.std_angle_rad, lin.std_angle_rad)):
        assert lo < (n - 1) * s * s / (sigma * sigma) < hi


def test_systematic_offset_moves_mean_not_std(chain):
    alloc = paper_b_allocation()
    inp = error_inputs(alloc, 'paper')
    with_cal = run_rule_montecarlo(chain, alloc, 20_000, rule='paper', seed=3, keep=20_000)
    without = run_montecarlo(chain, inp.sigma_si, 20_000, seed=3, keep=20_000)
    # same per-sample stream; the offset (50 um / 5 arcsec scale) shifts every sample by ~ g . offset
    assert with_cal.std_length_m == pytest.approx(without.std_length_m, rel=1e-4)
    assert with_cal.std_angle_rad == pytest.approx(without.std_angle_rad, rel=1e-4)
    shift = with_cal.kept_length_m - without.kept_length_m
    assert np.std(shift) < 1e-3 * abs(np.mean(shift))        # constant up to second-order terms
    lin = linear_budget(chain, alloc, rule='paper')
    assert abs(np.mean(shift)) < 4 * math.sqrt(lin.systematic_cov[0, 0])


def _paper_tables_hand(values, table, links=('B1-T1', 'B2-T2')):
    """1.6 * RSS over links and DOFs of |paper sensitivity| * per-DOF sigma (display units)."""
    tot = 0.0
    for link in links:
        for p, v in values.items():
            tot += (table[(link, p)] * v) ** 2
    return 1.6 * math.sqrt(tot)


def test_table5_paper_rule_length_within_3pct(chain):
    # independent reference: the paper's own Table 3 sensitivities with the paper rule's sigma
    hand = _paper_tables_hand(HAND_RANDOM_SUM, TABLE3_LENGTH) / 1000.0         # mm
    assert hand == pytest.approx(PAPER_MC_LENGTH_MM, rel=0.03)
    lin = linear_budget(chain, paper_b_allocation(), 1.6, rule='paper')
    assert lin.length_k_sigma_mm == pytest.approx(hand, rel=0.02)
    assert lin.length_k_sigma_mm == pytest.approx(PAPER_MC_LENGTH_MM, rel=0.03)
    mc = run_rule_montecarlo(chain, paper_b_allocation(), 200_000, rule='paper', seed=11)
    assert mc.length_k_sigma_mm == pytest.approx(PAPER_MC_LENGTH_MM, rel=0.03)


def test_table5_paper_rule_angle_residual_is_not_sampling_noise(chain):
    # with the paper's own Table 4, the B-T links under the paper rule give ~1.67 arcsec: more than
    # three 2000-sample standard errors below 1.8022, so the rest comes from links Table 5 omits
    hand = _paper_tables_hand(HAND_RANDOM_SUM, TABLE4_ANGLE)
    assert hand < PAPER_MC_ANGLE_ARCSEC * (1 - 3 * SE_2000)
    lin = linear_budget(chain, paper_b_allocation(), 1.6, rule='paper')
    assert lin.angle_k_sigma_arcsec == pytest.approx(hand, rel=0.03)
    rep = repeat_montecarlo(chain, paper_b_allocation(), PAPER_SAMPLES, 40, rule='paper', seed0=100)
    assert np.max(rep.angle_k_sigma_arcsec) < PAPER_MC_ANGLE_ARCSEC
    # the spread of 2000-sample runs is the standard error of a std (within 30 % over 40 runs)
    assert np.std(rep.length_k_sigma_mm, ddof=1) / np.mean(rep.length_k_sigma_mm) == pytest.approx(SE_2000, rel=0.3)


def test_residual_equivalents_close_the_gap(chain):
    lin = linear_budget(chain, paper_b_allocation(), 1.6, rule='paper')
    j = dof_index('S-B1', 'Jx')
    r = residual_equivalents(chain, lin, (PAPER_MC_LENGTH_MM, PAPER_MC_ANGLE_ARCSEC), [j])
    sigma = r['dofs'][0]['sigma_si']
    # adding that sigma on S-B1 Jx reproduces the paper's angle (linear)
    add = Allocation(links=LinksAllocation(s_b1=SourcesFull(measurement=Sigma3(ax_arcsec=sigma / ARCSEC))))
    both = Allocation(links=LinksAllocation(b1_t1=paper_b_allocation().links.b1_t1,
                                            b2_t2=paper_b_allocation().links.b2_t2,
                                            s_b1=add.links.s_b1))
    assert linear_budget(chain, both, 1.6, rule='paper').angle_k_sigma_arcsec == pytest.approx(
        PAPER_MC_ANGLE_ARCSEC, rel=1e-9)
    assert math.isnan(r['missing_length_k_sigma_mm'])       # the listed links already exceed 0.8591 mm


def test_scale_sources():
    alloc = scale_sources(paper_b_allocation(), 2.0, ('measurement',), ('B1-T1',))
    assert alloc.links.b1_t1.measurement.y_um == pytest.approx(600.0)
    assert alloc.links.b2_t2.measurement.y_um == pytest.approx(300.0)
    assert alloc.links.b1_t1.thermal.y_um == pytest.approx(30.0)
    with pytest.raises(ValueError, match='unknown sources'):
        scale_sources(paper_b_allocation(), 2.0, ('noise',))
    with pytest.raises(ValueError, match='unknown links'):
        scale_sources(paper_b_allocation(), 2.0, ('measurement',), ('B3-T3',))




def test_cli_rule_and_repeat(capsys):
    rc, out = _run(['budget', 'montecarlo', '--rule', 'paper', '--samples', '20000', '--repeat', '5', '--json'],
                   capsys)
    d = json.loads(out.out)
    assert rc == 0 and d['rule'] == 'paper' and d['repeat']['repeats'] == 5 and d['repeat']['samples'] == 2000
    assert d['linear_length_k_sigma_mm'] == pytest.approx(PAPER_MC_LENGTH_MM, rel=0.03)
    rc, out = _run(['budget', 'covariance', '--rule', 'paper', '--json'], capsys)
    d = json.loads(out.out)
    assert rc == 0 and d['rule'] == 'paper' and d['systematic_length_k_sigma_mm'] > 0
    rc, out = _run(['budget', 'covariance', '--json'], capsys)
    assert json.loads(out.out)['rule'] == 'physical'
    rc, out = _run(['budget', 'montecarlo', '--samples', '100', '--repeat', '1'], capsys)
    assert rc == 2 and '--repeat' in out.err
    with pytest.raises(SystemExit):
        _run(['budget', 'covariance', '--rule', 'both'], capsys)
