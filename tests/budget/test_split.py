"""Eqs (11)-(14): the dynamic/static split against the exact chain, and where the closed forms stop holding."""

import dataclasses

import numpy as np
import pytest

from insar_metrology.budget.allocation import SOURCES, error_inputs, paper_b_allocation, scale_sources
from insar_metrology.budget.chain import Chain
from insar_metrology.budget.fit import HAND_DERIVED
from insar_metrology.budget.geometry import DOFS, N_DOF, DualSideConfig, dof_index
from insar_metrology.budget.montecarlo import make_rng
from insar_metrology.budget.split import (GROUPS, chain_groups, closed_form_sensitivities, eq12_dynamic,
                                          eq12_printed, group_of_dof, side_split, split_jacobian,
                                          split_sensitivities)


def _axes(config, rot=('child', 'child', 'child'), install=None):
    """``config`` with parent-axes translations and the given rotation-error axes per level (S-B,
    B-T, T-A'), and optionally the B-to-S install angles; independent of the shipped defaults."""
    sides = []
    for sd in (config.side1, config.side2):
        kw = {}
        for name, r in zip(('s_b', 'b_t', 't_ap'), rot):
            pose = getattr(sd, name)
            ch = dict(translation_error_axes='parent', rotation_error_axes=r) \
                if hasattr(pose, 'rotation_error_axes') else {}
            if name == 's_b' and install is not None:
                ch['angles_xyz_deg'] = (install,) * 3
            kw[name] = dataclasses.replace(pose, **ch)
        sides.append(dataclasses.replace(sd, **kw))
    return dataclasses.replace(config, side1=sides[0], side2=sides[1])


# The closed forms (12)-(14) assume T parallel to B and R_TA' ~ I in the lever; the hand-derived
# geometry (fit.HAND_DERIVED: T parallel to B, the antenna tilted about x only) is the geometry that
# satisfies them, so their accuracy is tested there.  What the fitted geometry (B-T tilted 2-4 deg)
# does to them is in test_closed_forms_degrade_on_the_fitted_geometry.
@pytest.fixture(scope='module')
def chain():
    return Chain(_axes(HAND_DERIVED))


@pytest.fixture(scope='module')
def paper_chain():
    """The same geometry with eq. (10)'s printed DOFs: lambda in B, delta in T (parent axes)."""
    cfg = _axes(HAND_DERIVED, ('child', 'parent', 'parent'))
    return Chain(cfg)


def _central_differences(chain, dirs, h=1e-6):
    """d(L, J)/d(direction) of the exact chain for DOF-space directions ``dirs`` (42, m)."""
    dx = np.hstack([dirs * h, -dirs * h])
    dl, dj = chain.output_errors(dx)
    m = dirs.shape[1]
    return np.vstack([(dl[:m] - dl[m:]) / (2 * h), (dj[:m] - dj[m:]) / (2 * h)])


def test_groups_partition_the_dofs(chain):
    sj = split_jacobian(chain)
    for g, jac in sj.items():
        cols = np.flatnonzero(np.any(jac != 0, axis=0))
        assert all(group_of_dof(i) == g for i in cols)
    assert {group_of_dof(i) for i in range(N_DOF)} == set(GROUPS)
    assert [DOFS[i].link for i in range(N_DOF) if group_of_dof(i) == 'dynamic'] == ['B1-T1'] * 6 + ['B2-T2'] * 6


def test_first_order_split_equals_analytic_and_exact(chain):
    # child convention (the default DOFs): D, E (+ the A'-A group eq. 10 leaves out) are the chain's Jacobian, grouped
    sj = split_jacobian(chain, 'child')
    np.testing.assert_allclose(sum(sj.values()), chain.baseline_jacobian(), rtol=0, atol=1e-12)
    for g, jac in chain_groups(chain).items():
        np.testing.assert_allclose(sj[g], jac, rtol=0, atol=1e-12)
    ss = split_sensitivities(chain, 'child')
    g = chain.sensitivities()
    np.testing.assert_allclose(sum(ss.values()), g, rtol=0, atol=1e-15)
    # and the exact chain (central differences), independent of the analytic code
    num = chain.exact_sensitivities()
    scale = np.max(np.abs(num), axis=1, keepdims=True)
    for o in (0, 1):
        np.testing.assert_allclose(sum(ss.values())[o], num[o], rtol=0, atol=1e-7 * scale[o, 0])


def test_paper_convention_rotations_in_parent_axes(paper_chain):
    # eq. (10) as printed: lambda in B axes, delta in T axes = a chain whose B-T and T-A' links take
    # their rotation errors in parent axes; checked against that chain's analytic Jacobian and the
    # central differences of its exact error propagation
    sj = split_jacobian(paper_chain, 'paper')
    np.testing.assert_allclose(sum(sj.values()), paper_chain.baseline_jacobian(), rtol=0, atol=1e-12)
    ss = sum(split_sensitivities(paper_chain, 'paper').values())
    num = paper_chain.exact_sensitivities()
    scale = np.max(np.abs(num), axis=1, keepdims=True)
    for o in (0, 1):
        np.testing.assert_allclose(ss[o], num[o], rtol=0, atol=1e-7 * scale[o, 0])


def test_delta_axes_differ_by_the_antenna_tilt(chain):
    # the two conventions differ for delta by R_TA' (the antenna tilt about x): Jx is the same,
    # Jy/Jz mix.  Only where the tilt is not small, which is the case in Table 3's geometry.
    proj = sum(split_sensitivities(chain, 'child').values())
    pap = sum(split_sensitivities(chain, 'paper').values())
    j = dof_index("T1-A1'", 'Jx')
    assert pap[0, j] == pytest.approx(proj[0, j], rel=1e-9)
    tilt = np.arccos(np.clip(chain.sides[1].R[2][1, 1], -1, 1))
    if tilt > np.radians(5):
        assert not np.allclose(pap[:, j + 1:j + 3], proj[:, j + 1:j + 3], rtol=0.05)


def test_side_split_shapes(chain):
    s = side_split(chain, 1, 'paper')
    assert s.D.shape == (3, 6) and s.E.shape == (3, 12) and s.A.shape == (3, 3)
    with pytest.raises(ValueError, match='convention'):
        side_split(chain, 1, 'mine')


def test_eq12_row2_is_the_product_rows_1_3_are_not(chain):
    prod = eq12_dynamic(chain, 1)[:, 3:]
    printed = eq12_printed(chain, 1)
    np.testing.assert_allclose(printed[1], prod[1], rtol=0, atol=1e-15)
    assert not np.allclose(printed[0], prod[0]) and not np.allclose(printed[2], prod[2])


def test_closed_forms_hold_for_the_dominant_entries(chain):
    g = sum(split_sensitivities(chain, 'paper').values())        # lambda in B axes, as eq. (13)
    cf = closed_form_sensitivities(chain)
    for side in (1, 2):
        for link in (f'S-B{side}', f'B{side}-T{side}', f"T{side}-A{side}'"):
            jy, jz = dof_index(link, 'Y'), dof_index(link, 'Z')
            assert cf[0, jy] == pytest.approx(g[0, jy], rel=1e-3)      # length: Y translations
            assert cf[1, jz] == pytest.approx(g[1, jz], rel=1e-2)      # angle: Z translations
        bt = f'B{side}-T{side}'
        for p in ('Jx', 'Jz'):                                          # length: B-T pitch/yaw levers
            assert cf[0, dof_index(bt, p)] == pytest.approx(g[0, dof_index(bt, p)], rel=0.08)


def test_closed_form_budget_table5_at_1deg(chain):
    g = sum(split_sensitivities(chain, 'paper').values())
    cf = closed_form_sensitivities(chain)
    for rule in ('paper', 'physical'):
        v = error_inputs(paper_b_allocation(), rule).sigma_si ** 2
        ex, ap = np.sqrt((g * g) @ v), np.sqrt((cf * cf) @ v)
        assert ap[0] == pytest.approx(ex[0], rel=0.01)
        assert ap[1] == pytest.approx(ex[1], rel=0.05)


def test_closed_forms_miss_the_s_b_rotations(chain):
    # eq. (13) has no mu term: the largest rotation entries of Table 3 (S-B Jx, Jz, > 5 um/arcsec)
    g = chain.sensitivities()
    cf = closed_form_sensitivities(chain)
    arcsec = np.pi / 180 / 3600
    for side in (1, 2):
        for p in ('Jx', 'Jz'):
            j = dof_index(f'S-B{side}', p)
            assert cf[0, j] == 0.0 and abs(g[0, j]) * arcsec > 5e-6
        assert np.all(cf[:, dof_index(f"A{side}'-A{side}", 'X'):dof_index(f"A{side}'-A{side}", 'Z') + 1] == 0)


def test_closed_form_length_error_grows_with_install_angle():
    # eq. (13) takes R_OS R_SB as I: the Table-5 length budget it gives drifts off with the B-to-S
    # install angles (all three axes at once)
    v = error_inputs(paper_b_allocation(), 'paper').sigma_si ** 2
    errs = []
    for a in (1.0, 5.0, 10.0, 20.0):
        ch = Chain(_axes(HAND_DERIVED, install=a))
        g = sum(split_sensitivities(ch, 'paper').values())
        cf = closed_form_sensitivities(ch)
        errs.append(abs(np.sqrt((cf[0] ** 2) @ v) / np.sqrt((g[0] ** 2) @ v) - 1))
    assert errs[0] < 0.01 and errs[2] > 0.02 and errs[3] > 0.10
    assert errs == sorted(errs)


def test_first_order_error_grows_with_error_size(chain):
    # per sample: |exact - first order| relative to the first-order spread, for Table 5 scaled by f
    g = chain.sensitivities()
    rng = make_rng(9)
    z = rng.standard_normal((N_DOF, 20_000))
    rel = []
    for f in (1.0, 10.0, 100.0):
        sig = error_inputs(scale_sources(paper_b_allocation(), f, SOURCES), 'paper').sigma_si
        dx = z * sig[:, None]
        dl, dj = chain.output_errors(dx)
        lin = g @ dx
        rel.append(np.std(dl - lin[0]) / np.std(lin[0]))
    assert rel[0] < 3e-4                                   # Table 5: first order good to ~1e-4
    assert rel[1] / rel[0] == pytest.approx(10, rel=0.3)   # the residual is second order: ~ f
    assert rel[2] / rel[1] == pytest.approx(10, rel=0.3)


def test_closed_forms_degrade_on_the_fitted_geometry(chain):
    """On the fitted geometry (frames tilted by a few degrees) the closed forms lose accuracy."""
    fitted = Chain(_axes(DualSideConfig()))
    v = error_inputs(paper_b_allocation(), 'paper').sigma_si ** 2
    errs = []
    for ch in (chain, fitted):
        g = sum(split_sensitivities(ch, 'paper').values())
        cf = closed_form_sensitivities(ch)
        errs.append(np.abs(np.sqrt((cf * cf) @ v) / np.sqrt((g * g) @ v) - 1))
    # the first-order split itself stays exact on any geometry
    np.testing.assert_allclose(sum(split_sensitivities(fitted, 'child').values()), fitted.sensitivities(),
                               rtol=1e-12, atol=1e-15)
    assert errs[0][0] < 0.01 and errs[1][0] > errs[0][0]
