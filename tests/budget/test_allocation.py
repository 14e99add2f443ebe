"""Allocation files: the paper-B file, rejection of bad files, and the inversion round trip."""

from pathlib import Path

import pytest

from insar_metrology.budget.allocate import InfeasibleError, invert_allocation
from insar_metrology.budget.allocation import (ConfigError, dump_allocation, load_allocation,
                                               paper_b_allocation, sigma_by_source, sigma_total)
from insar_metrology.budget.chain import Chain
from insar_metrology.budget.geometry import DualSideConfig, load_dual_side
from insar_metrology.budget.montecarlo import linear_budget, run_montecarlo

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope='module')
def chain():
    return Chain(DualSideConfig())


def test_paper_b_file_is_table5_on_both_bt_links():
    alloc = load_allocation(ROOT / 'config' / 'budget_paper_b.yaml')
    assert alloc == paper_b_allocation()
    assert alloc.links.b1_t1.measurement.y_um == 300.0       # Table 5 as printed
    assert alloc.links.b2_t2.thermal.ay_arcsec == 10.0
    assert alloc.links.s_b1.measurement.x_um == 0.0


@pytest.mark.parametrize('text, key', [
    ('links: {b1_t1: {measurement: {y_um: -3}}}', 'links.b1_t1.measurement.y_um'),
    ('links: {b1_t1: {measurement: {y_mm: 3}}}', 'links.b1_t1.measurement.y_mm'),
    ('links: {a1p_a1: {thermal: {ax_arcsec: 3}}}', 'links.a1p_a1.thermal.ax_arcsec'),
    ('links: {b1_t1: {noise: {y_um: 3}}}', 'links.b1_t1.noise'),
    ('links: {b3_t3: {}}', 'links.b3_t3'),
    ("links: {b1_t1: {drift: {z_um: 'ten'}}}", 'links.b1_t1.drift.z_um'),
    ('links: {b1_t1: {drift: {z_um: .nan}}}', 'links.b1_t1.drift.z_um'),
])
def test_bad_allocation_rejected_naming_key(tmp_path, text, key):
    path = tmp_path / 'bad.yaml'
    path.write_text(text + '\n')
    with pytest.raises(ConfigError, match=f'bad.yaml: {key.replace(".", "[.]")}'):
        load_allocation(path)


def test_bad_yaml_and_missing_file(tmp_path):
    path = tmp_path / 'broken.yaml'
    path.write_text('links: [\n')
    with pytest.raises(ConfigError, match='broken.yaml: malformed YAML'):
        load_allocation(path)
    with pytest.raises(ConfigError, match='cannot read'):
        load_allocation(tmp_path / 'missing.yaml')


def test_bad_geometry_rejected(tmp_path):
    path = tmp_path / 'geom.yaml'
    path.write_text('side1: {s_b: {angles_xyz_deg: [1, 1]}}\n')
    with pytest.raises(ConfigError, match='geom.yaml: side1.s_b.angles_xyz_deg: expected 3 elements'):
        load_dual_side(path)


def test_dump_load_round_trip(tmp_path):
    path = tmp_path / 'a.yaml'
    dump_allocation(paper_b_allocation(), path, 'header line')
    assert path.read_text().startswith('# header line')
    assert load_allocation(path) == paper_b_allocation()


def test_inversion_round_trip(tmp_path, chain):
    req_mm, req_as, k = 1.0, 2.0, 1.6
    inv = invert_allocation(chain, req_mm, req_as, k, base=paper_b_allocation(), links=('B1-T1', 'B2-T2'))
    path = tmp_path / 'inv.yaml'
    dump_allocation(inv.allocation, path)
    alloc = load_allocation(path)
    lin = linear_budget(chain, alloc, k)
    # the file reproduces the inversion's own prediction (YAML floats round-trip exactly)
    assert lin.length_k_sigma_mm == pytest.approx(inv.predicted_k_sigma[0], rel=1e-9)
    assert lin.angle_k_sigma_arcsec == pytest.approx(inv.predicted_k_sigma[1], rel=1e-9)
    # equal contribution: no output above margin * requirement, and the fixed sources are kept
    assert lin.length_k_sigma_mm <= 0.95 * req_mm * (1 + 1e-12)
    assert lin.angle_k_sigma_arcsec <= 0.95 * req_as * (1 + 1e-12)
    assert alloc.links.b1_t1.thermal == paper_b_allocation().links.b1_t1.thermal
    # each allocated DOF contributes equally to the output that binds it (in the linear model)
    g = chain.sensitivities()
    sig_meas = sigma_by_source(alloc)['measurement'] ** 2
    contrib = {o: [] for o in ('length', 'angle')}
    for j, why in zip(inv.allocated.nonzero()[0], inv.binding):
        if why in contrib:
            contrib[why].append(g[0 if why == 'length' else 1, j] ** 2 * sig_meas[j])
    for vals in contrib.values():
        if vals:
            assert max(vals) == pytest.approx(min(vals), rel=1e-9)
    # and the MC of the written file meets the requirement
    res = run_montecarlo(chain, sigma_total(alloc), 100_000, seed=3)
    assert res.length_k_sigma_mm <= req_mm and res.angle_k_sigma_arcsec <= req_as


def test_inversion_infeasible(chain):
    with pytest.raises(InfeasibleError, match='angle'):
        invert_allocation(chain, 100.0, 0.01, 1.6, base=paper_b_allocation(), links=('B1-T1',))
