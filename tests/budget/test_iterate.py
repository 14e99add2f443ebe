"""budget allocate --iterate: the paper's Fig. 4 loop (pre-allocation, synthesis, check, adjustment)."""

import json

import numpy as np
import pytest

from insar_metrology.budget.allocate import InfeasibleError, iterate_allocation
from insar_metrology.budget.allocation import load_allocation, paper_b_allocation
from insar_metrology.budget.chain import Chain
from budget_cli import run as _run
from insar_metrology.budget.geometry import DualSideConfig
from insar_metrology.budget.montecarlo import linear_budget, run_rule_montecarlo


@pytest.fixture(scope='module')
def chain():
    return Chain(DualSideConfig())


@pytest.mark.parametrize('rule', ['paper', 'physical'])
def test_loop_converges_within_margin(chain, rule):
    it = iterate_allocation(chain, 1.0, 2.0, 1.6, base=paper_b_allocation(), rule=rule, margin=0.95, tol=0.005,
                            samples=50_000, seed=2)
    assert it.converged and it.rule == rule
    last = it.rows[-1]
    tgt = np.array(it.target_k_sigma)
    assert tgt == pytest.approx([0.95, 1.9])
    q = np.array(last.mc_k_sigma) / tgt
    assert np.max(q) <= 1.0 and np.max(q) >= 0.995
    # each pass: the MC figures are those of its allocation (same seed), and the next scale is this
    # scale over the binding ratio
    for a, b in zip(it.rows, it.rows[1:]):
        qa = np.array(a.mc_k_sigma) / tgt
        assert b.scale == pytest.approx(a.scale / np.max(qa), rel=1e-12)
    for r in (it.rows[0], last):
        mc = run_rule_montecarlo(chain, r.allocation, 50_000, rule=rule, seed=2)
        assert r.mc_k_sigma == pytest.approx((mc.length_k_sigma_mm, mc.angle_k_sigma_arcsec), rel=1e-12)
        lin = linear_budget(chain, r.allocation, rule=rule)
        assert r.linear_k_sigma == pytest.approx((lin.length_k_sigma_mm, lin.angle_k_sigma_arcsec), rel=1e-12)
    # pass 0 is the pre-allocation itself; only measurement on the B-T links moved
    assert it.rows[0].scale == 1.0
    assert last.allocation.links.b1_t1.measurement.y_um == pytest.approx(300.0 * last.scale, rel=1e-12)
    assert last.allocation.links.b1_t1.thermal.y_um == 30.0


def test_paper_rule_needs_little_adjustment(chain):
    # under the paper rule Table 5 already uses ~92 % of the length target: a small scale-up;
    # under the physical rule the same table uses ~28 %: measurement may grow ~3.5x
    p = iterate_allocation(chain, 1.0, 2.0, base=paper_b_allocation(), rule='paper', samples=50_000)
    f = iterate_allocation(chain, 1.0, 2.0, base=paper_b_allocation(), rule='physical', samples=50_000)
    assert 1.0 < p.rows[-1].scale < 1.2
    assert 3.0 < f.rows[-1].scale < 4.0
    assert p.rows[-1].binding == 'length' and f.rows[-1].binding == 'length'


def test_max_iter_stops(chain):
    it = iterate_allocation(chain, 1.0, 2.0, base=paper_b_allocation(), rule='physical', tol=1e-9, max_iter=2,
                            samples=20_000)
    assert not it.converged and len(it.rows) == 3 and it.rows[-1].action.startswith('stop')


def test_nothing_to_adjust_is_infeasible(chain):
    with pytest.raises(InfeasibleError, match='zero'):
        iterate_allocation(chain, 1.0, 2.0, base=paper_b_allocation(), links=('S-B1',), samples=1000)




def test_cli_iterate_writes_and_verifies(capsys, tmp_path):
    path = tmp_path / 'it.yaml'
    rc, out = _run(['budget', 'allocate', '--length-req-mm', '1', '--angle-req-arcsec', '2', '--iterate',
                    '--rule', 'paper', '--verify-samples', '30000', '--out', str(path), '--json'], capsys)
    d = json.loads(out.out)
    assert rc == 0 and d['converged'] and d['meets_requirement'] and d['rule'] == 'paper'
    last = d['iterations'][-1]
    # the file read back gives the last pass's figures (same seed and samples)
    assert d['verify']['length_k_sigma_mm'] == pytest.approx(last['mc_length_mm'], rel=1e-9)
    back = load_allocation(path)
    assert back.links.b2_t2.measurement.x_um == pytest.approx(last['adjusted_3sigma']['X'], rel=1e-9)
    rc, out = _run(['budget', 'allocate', '--length-req-mm', '1', '--angle-req-arcsec', '2', '--iterate',
                    '--verify-samples', '20000', '--out', str(tmp_path / 'b.yaml')], capsys)
    assert rc == 0 and 'accept' in out.out and ' it ' in out.out
    rc, out = _run(['budget', 'allocate', '--length-req-mm', '1', '--angle-req-arcsec', '2', '--rule', 'paper',
                    '--out', str(tmp_path / 'c.yaml')], capsys)
    assert rc == 2 and '--rule' in out.err
    rc, out = _run(['budget', 'allocate', '--length-req-mm', '1', '--angle-req-arcsec', '2', '--iterate',
                    '--adjust', 'noise', '--out', str(tmp_path / 'd.yaml')], capsys)
    assert rc == 2 and 'unknown sources' in out.err
