"""The dual-side chain: exact error form vs the textbook eq. (1), analytic vs numerical sensitivities."""

import math
from pathlib import Path

import numpy as np
import pytest

from insar_metrology.budget.chain import Chain, exact_outputs_naive, output_errors_loop
from insar_metrology.budget.geometry import DOFS, DualSideConfig, dof_index, load_dual_side
from insar_metrology.budget.sensitivity import ARCSEC, UM, to_display
from insar_metrology.core.frames import dcm_from_rotvec

CONFIG = Path(__file__).resolve().parents[2] / 'config' / 'dual_side.yaml'


@pytest.fixture(scope='module')
def chain():
    return Chain(load_dual_side(CONFIG))


def test_yaml_is_the_default_geometry():
    assert load_dual_side(CONFIG) == DualSideConfig()


def test_exact_error_form_matches_textbook_chain(chain):
    # eq. (1) rebuilt from perturbed DCMs and differenced, against the cancellation-free delta form;
    # errors of 1e-3 (m, rad) so that the naive difference keeps ~1e-10 relative precision
    rng = np.random.default_rng(7)
    dx = rng.standard_normal((42, 5)) * 1e-3
    dl, dj = chain.output_errors(dx)
    for j in range(5):
        L, J = exact_outputs_naive(chain.config, dx[:, j])
        assert L - chain.length_m == pytest.approx(dl[j], rel=1e-8, abs=1e-12)
        assert J - chain.angle_rad == pytest.approx(dj[j], rel=1e-8, abs=1e-14)


def test_analytic_equals_central_differences(chain):
    a = chain.sensitivities()
    n = chain.exact_sensitivities()
    scale = np.max(np.abs(n), axis=1, keepdims=True)
    rel = np.abs(a - n) / np.maximum(np.abs(n), 1e-9 * scale)
    assert rel.max() < 1e-6


def test_first_order_by_hand(chain):
    # A translation error of S-B1 along the Y axis of its frame moves A1 by R_OS e_y (S axes, 'parent')
    # or R_OS R_SB e_y (B1 axes, 'child'): dL = u . that (eq. 6).  R_SB = R_x R_y R_z of the install
    # angles, built here with scipy (intrinsic 'XYZ'), independently of geometry.py
    from scipy.spatial.transform import Rotation

    u = chain.baseline_o_m / chain.length_m
    s = chain.sensitivities()
    s_b = chain.config.side1.s_b
    r_sb = Rotation.from_euler('XYZ', s_b.angles_xyz_deg, degrees=True).as_matrix()
    r_os = Rotation.from_euler('XYZ', chain.config.s_in_o.angles_xyz_deg, degrees=True).as_matrix()
    np.testing.assert_allclose(chain.dcm_o_from_s, r_os, atol=1e-15)
    ey_o = r_os @ (r_sb[:, 1] if s_b.translation_error_axes == 'child' else np.array([0.0, 1.0, 0.0]))
    assert chain.config.side2.s_b.translation_error_axes == s_b.translation_error_axes
    assert s[0, dof_index('S-B1', 'Y')] == pytest.approx(u @ ey_o, rel=1e-12)
    # side 2 enters with the opposite sign (b = T_OA1 - T_OA2)
    assert s[0, dof_index('S-B2', 'Y')] == pytest.approx(-(u @ ey_o), rel=1e-12)
    # rotation of B1 about its x axis by theta turns everything beyond B1 about B1's origin:
    # an independent evaluation with frames.dcm_from_rotvec of the exact perturbation
    th = 1e-6
    dx = np.zeros(42)
    dx[dof_index('S-B1', 'Jx')] = th
    L, J = exact_outputs_naive(chain.config, dx)
    assert (J - chain.angle_rad) / th == pytest.approx(s[1, dof_index('S-B1', 'Jx')], rel=1e-5)


def test_rotation_convention_is_frames(chain):
    # the child frame turned by theta: dcm_child_from_parent -> dcm_from_rotvec(theta) @ dcm (frames.py);
    # with the S-B1 angle error only, A1 in S axes is T_SB + R_SB E^T w_1 (E = dcm_from_rotvec(theta)).
    # This is the `child` rotation-error convention, set here whatever the shipped geometry uses.
    import dataclasses
    cfg = chain.config
    side1 = dataclasses.replace(cfg.side1, s_b=dataclasses.replace(cfg.side1.s_b, rotation_error_axes='child'))
    chain = Chain(dataclasses.replace(cfg, side1=side1))
    th = np.array([2e-4, -1e-4, 3e-4])
    sd = chain.sides[1]
    w1 = sd.w[1]
    t_sb = np.asarray(chain.config.side1.s_b.translation_m)
    a1_s = t_sb + sd.R[0] @ dcm_from_rotvec(th).T @ w1
    dx = np.zeros((42, 1))
    dx[3:6, 0] = th
    db = chain.baseline_error(dx)[:, 0]
    expect = chain.dcm_o_from_s @ (a1_s - (t_sb + sd.R[0] @ w1))
    np.testing.assert_allclose(db, expect, rtol=1e-9, atol=1e-15)


def test_structural_sensitivities_reproduce_paper(chain):
    """The issue's targets, against the paper's Tables 3-4 (tolerances stated per line)."""
    s = to_display(chain.sensitivities())
    lval = lambda link, p: abs(s[0, dof_index(link, p)])  # noqa: E731
    aval = lambda link, p: abs(s[1, dof_index(link, p)])  # noqa: E731
    # Y-position length sensitivities 0.9995 .. 1.0 (paper: 0.99907 .. 0.99997)
    for link in ('S-B1', 'B1-T1', "T1-A1'", 'S-B2', 'B2-T2', "T2-A2'"):
        assert 0.9990 <= lval(link, 'Y') <= 1.0
    # Z-position angle sensitivities 0.001652-0.001653 arcsec/um, within 0.5 %
    for link in ('S-B1', 'B1-T1', "T1-A1'", 'S-B2', 'B2-T2', "T2-A2'"):
        assert aval(link, 'Z') == pytest.approx(0.001652, rel=5e-3)
    # which means L = 1/(0.001652 arcsec/um) = 124.9 m
    assert chain.length_m == pytest.approx(1.0 / (0.001652 * ARCSEC / UM), rel=5e-3)
    # B-frame pitch to angle 0.48961 / 0.50261 arcsec/arcsec, within 1 %
    assert aval('S-B1', 'Jx') == pytest.approx(0.48961, rel=1e-2)
    assert aval('S-B2', 'Jx') == pytest.approx(0.50261, rel=1e-2)
    # and to length 13.96452 / 14.05334 um/arcsec, within 1 %
    assert lval('S-B1', 'Jx') == pytest.approx(13.96452, rel=1e-2)
    assert lval('S-B2', 'Jx') == pytest.approx(14.05334, rel=1e-2)
    # install angles 1 deg
    for side in (chain.config.side1, chain.config.side2):
        assert side.s_b.angles_xyz_deg == (1.0, 1.0, 1.0)


def test_vectorised_equals_loop_on_same_draws(chain):
    rng = np.random.default_rng(11)
    dx = rng.standard_normal((42, 64)) * np.array([100e-6 if d.kind == 'position' else 20 * ARCSEC
                                                   for d in DOFS])[:, None]
    dl, dj = chain.output_errors(dx)
    l2, j2 = output_errors_loop(chain, dx)
    np.testing.assert_allclose(dl, l2, rtol=1e-12, atol=1e-12 * np.max(np.abs(dl)))
    np.testing.assert_allclose(dj, j2, rtol=1e-12, atol=1e-12 * np.max(np.abs(dj)))


def test_large_rotation_branch(chain):
    # angles above 1e-2 rad use sin/cos: still equal to the textbook chain
    dx = np.zeros((42, 1))
    dx[dof_index('B1-T1', 'Jz'), 0] = 0.05
    dl, dj = chain.output_errors(dx)
    L, J = exact_outputs_naive(chain.config, dx[:, 0])
    assert dl[0] == pytest.approx(L - chain.length_m, rel=1e-9)
    assert math.isfinite(dj[0])
