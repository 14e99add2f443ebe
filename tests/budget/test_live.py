"""
Paper B in the loop (budget/live.py): placement of a paper-A side on a B-T link, the dual-side
composition against independent oracles (scipy rotations, chain.exact_outputs_naive), its
Jacobians against finite differences, pairing, states, input checks, a seeded consistency check
and the live budget against the linear budget.
"""

import copy
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from insar_metrology.budget.allocation import error_inputs, paper_b_allocation, sigma_by_source
from insar_metrology.budget.chain import Chain, exact_outputs_naive
from insar_metrology.budget.geometry import load_dual_side
from insar_metrology.core.config import CombinerConfig
from insar_metrology.budget.live import (draw_static, truth_baseline, CombinerSettings, Combiner, Composer, attitude_jacobian, bt_dof_indices,
                                         bt_link_length_m, compose_offline, install_angles_xyz, live_budget,
                                         live_geometry, live_sensitivities, pair_index, placement,
                                         static_variances, SidePlacement)
from insar_metrology.budget.montecarlo import linear_budget
from insar_metrology.budget.sensitivity import ARCSEC
from insar_metrology.core.health import STATE_COASTING, STATE_DEGRADED, STATE_INIT, STATE_OK, STATE_SAFE
from insar_metrology.core.kalman import chi2_band

CONFIG = Path(__file__).resolve().parents[2] / 'config' / 'dual_side.yaml'
Q_ID = np.array([0.0, 0.0, 0.0, 1.0])
MAST_M = 60.0                      # paper A's mast (config/paper_a.yaml mast.length_m)


@pytest.fixture(scope='module')
def geom():
    return load_dual_side(CONFIG)


@pytest.fixture(scope='module')
def places(geom):
    return {i: placement(geom, i, MAST_M) for i in (1, 2)}


@pytest.fixture(scope='module')
def alloc():
    return paper_b_allocation()


def _spd(rng, sig):
    """A random SPD covariance with 1-sigma ``sig`` on its diagonal."""
    n = len(sig)
    a = rng.standard_normal((n, n + 2))
    c = a @ a.T
    d = np.sqrt(np.diag(c))
    return (c / np.outer(d, d)) * np.outer(sig, sig)


# paper A's 1-sigma at t = 100 s (config/paper_a.yaml header): dm 0.068, 0.78, 0.068 mm; mu 1.34, 0.73, 1.42"
SIDE_SIG = np.array([0.068e-3, 0.78e-3, 0.068e-3, 1.34 * ARCSEC, 0.73 * ARCSEC, 1.42 * ARCSEC])
ATT_SIG = np.array([2.0, 2.0, 2.0]) * ARCSEC


def _turn(q, theta):
    """``q`` turned by the small turn ``theta`` in its parent's axes (the baseline topic's convention)."""
    return (Rotation.from_rotvec(theta) * Rotation.from_quat(q)).as_quat()


def _r_parent_child(link):
    """``R_{parent child}`` of a LinkPose by scipy: Rz(yaw) Rx(ax) Ry(ay) Rz(az), active, intrinsic."""
    return (Rotation.from_euler('z', link.reference_yaw_deg, degrees=True)
            * Rotation.from_euler('XYZ', link.angles_xyz_deg, degrees=True)).as_matrix()


def _naive_baseline(geom, places, s1, s2, q_os):
    """Eq. (1)-(2) written out with scipy rotations, the side poses placed by hand."""
    r_os = Rotation.from_quat(q_os).as_matrix()

    def t_oa(cfg, pl, m, q):
        t_bt = pl.ics_origin_b_m + pl.dcm_b_from_ics @ m
        r_bt = pl.dcm_b_from_ics @ Rotation.from_quat(q).as_matrix() @ pl.dcm_t_from_ocs.T
        r_sb, r_ta = _r_parent_child(cfg.s_b), _r_parent_child(cfg.t_ap)
        return r_os @ (r_sb @ (r_bt @ (r_ta @ np.array(cfg.ap_a.translation_m) + np.array(cfg.t_ap.translation_m))
                               + t_bt) + np.array(cfg.s_b.translation_m)) + np.array(geom.s_in_o.translation_m)

    return t_oa(geom.side1, places[1], *s1) - t_oa(geom.side2, places[2], *s2)


def _nominal(places):
    return {i: (places[i].nominal_m_ics.copy(), Q_ID.copy()) for i in (1, 2)}


def _perturbed(rng, places, pos_m=2e-3, ang_rad=100 * ARCSEC):
    return {i: (places[i].nominal_m_ics + rng.normal(0, pos_m, 3), _turn(Q_ID, rng.normal(0, ang_rad, 3)))
            for i in (1, 2)}


# ---------------------------------------------------------------------------------------------- placement
@pytest.mark.parametrize('side', [1, 2])
@pytest.mark.parametrize('length', [MAST_M, None])
def test_placement_puts_the_mast_on_the_fitted_link(geom, side, length):
    link = (geom.side1 if side == 1 else geom.side2).b_t
    ell = bt_link_length_m(geom, side) if length is None else length
    p = placement(geom, side, ell)
    t_bt = np.array(link.translation_m)
    c = p.dcm_b_from_ics
    assert np.allclose(c.T @ c, np.eye(3), atol=1e-14) and np.linalg.det(c) == pytest.approx(1.0, abs=1e-14)
    assert np.allclose(c[:, 1], t_bt / np.linalg.norm(t_bt), atol=1e-14)      # ICS +y along T_BT
    assert c[2, 2] > 0.99                                                       # antenna normal up on both sides
    assert np.allclose(p.nominal_m_ics, [0.0, ell, 0.0])
    assert np.allclose(p.ics_origin_b_m + c @ p.nominal_m_ics, t_bt, atol=1e-12)
    if length is None:
        assert np.allclose(p.ics_origin_b_m, 0.0, atol=1e-12)
    # the nominal estimate is the fitted link: zero link error
    assert np.max(np.abs(p.bt_link_error(p.nominal_m_ics, Q_ID))) < 1e-13


def test_a_known_perturbation_maps_to_the_expected_link_dofs(geom, places):
    for side in (1, 2):
        p = places[side]
        link = p.link
        dm = np.array([1.0e-4, -2.0e-4, 3.0e-4])
        theta = np.array([2.0e-5, -1.0e-5, 3.0e-5])
        q = _turn(Q_ID, theta)
        # independently: the B-T pose by scipy, its install angles by scipy's intrinsic XYZ
        t_bt = p.ics_origin_b_m + p.dcm_b_from_ics @ (p.nominal_m_ics + dm)
        r_bt = p.dcm_b_from_ics @ Rotation.from_quat(q).as_matrix() @ p.dcm_t_from_ocs.T
        angles = Rotation.from_matrix(r_bt).as_euler('XYZ')
        expected = np.concatenate([t_bt - np.array(link.translation_m), angles - np.radians(link.angles_xyz_deg)])
        got = p.bt_link_error(p.nominal_m_ics + dm, q)
        assert np.allclose(got, expected, rtol=0, atol=1e-13)
        assert np.allclose(got[:3], p.dcm_b_from_ics @ dm, atol=1e-13)       # parent (B) axes translation
        # to first order, G [dm; theta]
        assert np.allclose(p.bt_link_jacobian() @ np.concatenate([dm, theta]), got, atol=1e-9)


def test_install_angles_invert_the_link_orientation(geom):
    for link in (geom.side1.b_t, geom.side2.t_ap, geom.side1.s_b):
        r = link.dcm_child_from_parent().T
        assert np.allclose(np.degrees(install_angles_xyz(r, link.reference_yaw_deg)), link.angles_xyz_deg,
                           rtol=0, atol=1e-12)


def test_link_covariance_is_g_cov_gt_with_g_the_derivative_at_the_nominal(places):
    rng = np.random.default_rng(3)
    for side in (1, 2):
        p = places[side]
        h = 1e-7
        G = np.empty((6, 6))
        for k in range(6):
            e = np.zeros(6)
            e[k] = h
            plus = p.bt_link_error(p.nominal_m_ics + e[:3], _turn(Q_ID, e[3:]))
            minus = p.bt_link_error(p.nominal_m_ics - e[:3], _turn(Q_ID, -e[3:]))
            G[:, k] = (plus - minus) / (2 * h)
        assert np.allclose(G, p.bt_link_jacobian(), rtol=0, atol=1e-7)
        cov = _spd(rng, SIDE_SIG)
        assert np.allclose(p.bt_link_covariance(cov), G @ cov @ G.T, rtol=1e-6, atol=1e-20)
        assert np.allclose(p.bt_link_covariance(cov.ravel()), p.bt_link_covariance(cov), rtol=0, atol=0)


def test_a_side_placement_that_misses_the_link_is_refused(places):
    p = places[1]
    with pytest.raises(ValueError, match='does not land on the B-T link'):
        SidePlacement(1, p.dcm_b_from_ics, p.dcm_t_from_ocs, p.nominal_m_ics + 1e-3, p.link, p.ics_origin_b_m)
    with pytest.raises(ValueError, match='dcm_b_from_ics'):
        SidePlacement(1, 2 * p.dcm_b_from_ics, p.dcm_t_from_ocs, p.nominal_m_ics, p.link, p.ics_origin_b_m)


# ---------------------------------------------------------------------------------------------- composition
@pytest.mark.parametrize('seed', [0, 1, 2])
def test_composition_equals_independent_naive_compositions(geom, places, alloc, seed):
    rng = np.random.default_rng(seed)
    poses = _perturbed(rng, places)
    comp = Composer(geom, places, alloc, CombinerSettings())
    q_os = _turn(comp.nominal_attitude(), rng.normal(0, 50 * ARCSEC, 3))
    out = comp.compose((*poses[1], np.eye(6) * 1e-12), (*poses[2], np.eye(6) * 1e-12), (q_os, np.eye(3) * 1e-14),
                       (0.0, 0.0, 0.0))
    b = _naive_baseline(geom, places, poses[1], poses[2], q_os)
    assert np.allclose(out.baseline_o_m, b, rtol=0, atol=1e-9)
    # chain.exact_outputs_naive: the link DOFs by scipy, R_OS as the s_in_o install angles
    dx = np.zeros(42)
    for i in (1, 2):
        p = places[i]
        t_bt = p.ics_origin_b_m + p.dcm_b_from_ics @ poses[i][0]
        r_bt = p.dcm_b_from_ics @ Rotation.from_quat(poses[i][1]).as_matrix() @ p.dcm_t_from_ocs.T
        dx[bt_dof_indices(i)] = np.concatenate([t_bt - np.array(p.link.translation_m),
                                                Rotation.from_matrix(r_bt).as_euler('XYZ')
                                                - np.radians(p.link.angles_xyz_deg)])
    import dataclasses
    cfg = dataclasses.replace(geom, s_in_o=dataclasses.replace(
        geom.s_in_o, angles_xyz_deg=tuple(Rotation.from_quat(q_os).as_euler('XYZ', degrees=True))))
    L, J = exact_outputs_naive(cfg, dx)
    assert out.length_m == pytest.approx(L, abs=1e-9)
    assert out.angle_rad == pytest.approx(J, abs=1e-9)
    assert out.length_m == pytest.approx(np.linalg.norm(b), abs=1e-9)


def _chain_reference(comp, side1, side2, attitude):
    """The composition's covariance term by term as the module docstring states it (the live Chain, its
    3 x 42 Jacobian, the link Jacobians G): what Composer.compose must equal."""
    p1, p2 = side1[:2], side2[:2]
    chain = comp.chain(p1, p2, attitude[0])
    jx = chain.baseline_jacobian()
    jac = comp.jacobian(chain, p1, p2, jx)
    cov_e = np.zeros((15, 15))
    cov_e[:6, :6], cov_e[6:12, 6:12], cov_e[12:, 12:] = side1[2], side2[2], attitude[1]
    P = jac @ cov_e @ jac.T + (jx * comp.static_var) @ jx.T
    return chain, 0.5 * (P + P.T)


def _with_conventions(geom, rotation, translation):
    def link(p):
        return dataclasses.replace(p, rotation_error_axes=rotation, translation_error_axes=translation)

    def side(s):
        return dataclasses.replace(s, s_b=link(s.s_b), b_t=link(s.b_t), t_ap=link(s.t_ap))

    return dataclasses.replace(geom, side1=side(geom.side1), side2=side(geom.side2))


@pytest.mark.parametrize('rotation', ['euler', 'child', 'parent'])
@pytest.mark.parametrize('translation', ['parent', 'child'])
def test_the_composition_is_the_chain_formula_at_live_poses_for_every_link_convention(geom, alloc, rotation,
                                                                                       translation):
    """compose (the static links' terms reused, module docstring "How compose evaluates it") equals
    the formula with the live Chain's 3 x 42 Jacobian and the link Jacobians, at poses well off the
    nominal (1 cm, 0.6 deg) and a turned attitude, for every link convention: b to 1e-12 m, the
    covariance and the sigmas to 1e-12 relative."""
    g = _with_conventions(geom, rotation, translation)
    places = {i: placement(g, i, MAST_M) for i in (1, 2)}
    comp = Composer(g, places, alloc, CombinerSettings())
    rng = np.random.default_rng(hash((rotation, translation)) % 2**32)
    for _ in range(4):
        poses = _perturbed(rng, places, 1e-2, 0.01)
        s1 = (*poses[1], _spd(rng, SIDE_SIG))
        s2 = (*poses[2], _spd(rng, SIDE_SIG))
        att = (_turn(comp.nominal_attitude(), rng.normal(0, 0.01, 3)), _spd(rng, ATT_SIG))
        out = comp.compose(s1, s2, att, (1.0, 1.0, 1.0))
        chain, P = _chain_reference(comp, s1, s2, att)
        assert np.abs(out.baseline_o_m - chain.baseline_o_m).max() <= 1e-12 * chain.length_m
        assert np.abs(out.covariance_o_m2 - P).max() <= 1e-12 * np.abs(P).max()
        c_l, c_j = chain.output_gradients()
        assert out.sigma_length_m == pytest.approx(math.sqrt(c_l @ P @ c_l), rel=1e-12)
        assert out.sigma_angle_rad == pytest.approx(math.sqrt(c_j @ P @ c_j), rel=1e-12)
        assert (out.length_m, out.angle_rad) == pytest.approx((chain.length_m, chain.angle_rad), rel=1e-14, abs=1e-15)


def test_message_values_give_the_same_sample_and_the_same_errors(setup):
    """add_side_values (the 43 floats of a baseline message, checked as floats) keeps what add_side keeps
    and refuses what it refuses, with its error; add_attitude of floats likewise."""
    comb, poses, q_os, cov6, cov3 = setup
    rng = np.random.default_rng(4)
    c = _spd(rng, SIDE_SIG)
    m, q = poses[1][0] + 1e-3, _turn(poses[1][1], [1e-4, 0.0, 0.0])
    a, b = copy.deepcopy(comb), copy.deepcopy(comb)
    a.add_side(1, 0.05, m, q, c)
    b.add_side_values(1, 0.05, (*m.tolist(), *q.tolist(), *c.ravel().tolist()))
    x, y = a._buf['side1'][-1], b._buf['side1'][-1]
    for f in ('m', 'q', 'cov'):
        assert np.array_equal(np.asarray(getattr(x, f), dtype=float).ravel(), np.asarray(getattr(y, f)).ravel()), f
    a.add_attitude(0.05, q_os, cov3)
    b.add_attitude(0.05, tuple(q_os.tolist()), tuple(cov3.ravel().tolist()))
    assert np.array_equal(np.ravel(a._buf['attitude'][-1].cov), np.ravel(b._buf['attitude'][-1].cov))
    assert np.array_equal(np.ravel(a._buf['attitude'][-1].q), np.ravel(b._buf['attitude'][-1].q))
    near = c.copy()
    near[0, 1] *= 1 + 1e-12                          # symmetric within the tolerance: symmetrised, accepted
    good = {'near-symmetric': near, 'semi-definite': np.diag([1e-8, 1e-8, 1e-8, 1e-10, 1e-10, 0.0])}
    for name, cv in good.items():
        ref, got = copy.deepcopy(comb), copy.deepcopy(comb)
        ref.add_side(1, 0.05, m, q, cv)
        got.add_side_values(1, 0.05, (*m, *q, *cv.ravel()))
        assert np.array_equal(ref._buf['side1'][-1].cov, got._buf['side1'][-1].cov), name
    bad_cov = c.copy()
    bad_cov[0, 0] = -1e-6
    for values, field in [((*m[:2], float('nan'), *q, *c.ravel()), 'position_m'),
                          ((*m, *(2 * q), *c.ravel()), 'orientation_xyzw'),
                          ((*m, *q, *(c + np.triu(np.ones((6, 6)), 1)).ravel()), 'covariance6'),
                          ((*m, *q, *bad_cov.ravel()), 'covariance6'),
                          ((*m, *q, *c.ravel()[:-1]), 'covariance6'),
                          ((*m, *q, float('inf'), *c.ravel()[1:]), 'covariance6')]:
        before = comb.rejected
        with pytest.raises(ValueError, match=field):
            comb.add_side_values(1, 0.05, values)
        assert comb.rejected == before + 1
    for bad in ((0.0, 0.0, 0.0, 0.5), (0.0, 0.0, float('nan'), 1.0)):
        with pytest.raises(ValueError, match='q_os_xyzw'):
            comb.add_attitude(0.05, bad, tuple(cov3.ravel().tolist()))
    with pytest.raises(ValueError, match='covariance3'):
        comb.add_attitude(0.05, tuple(q_os.tolist()), tuple(np.diag([1.0, -1.0, 1.0]).ravel().tolist()))


def test_a_triple_of_both_checks_forms_composes_as_either(setup):
    """
    A side estimate checked as floats keeps its covariance as 36 floats, one through add_side (or
    the floats' fallback: semi-definite, symmetric within the tolerance) as a 6 x 6 array: a
    triple that mixes the two composes, to the same output as both through add_side.
    """
    comb, poses, q_os, cov6, cov3 = setup
    singular = cov6.copy()
    singular[5, 5] = 0.0                                    # semi-definite: the floats' fallback keeps an array
    values = lambda i, c: (*np.asarray(poses[i][0]).tolist(), *np.asarray(poses[i][1]).tolist(),  # noqa: E731
                           *np.asarray(c).ravel().tolist())
    for c2, feed2 in ((cov6, 'add_side'), (singular, 'add_side_values')):
        mixed, ref = copy.deepcopy(comb), copy.deepcopy(comb)
        mixed.add_side_values(1, 0.0, values(1, cov6))
        if feed2 == 'add_side':
            mixed.add_side(2, 0.0, *poses[2], c2)
        else:
            mixed.add_side_values(2, 0.0, values(2, c2))
        assert type(mixed._buf['side1'][-1].cov) is tuple and isinstance(mixed._buf['side2'][-1].cov, np.ndarray)
        ref.add_side(1, 0.0, *poses[1], cov6)
        ref.add_side(2, 0.0, *poses[2], c2)
        for c in (mixed, ref):
            c.add_attitude(0.0, q_os, cov3)
        got, want = mixed.combine(0.0), ref.combine(0.0)
        assert got is not None and want is not None, feed2
        assert np.array_equal(got.covariance_o_m2, want.covariance_o_m2) and got.length_m == want.length_m


def _baseline_of(comp, poses, q_os, e):
    s1 = (poses[1][0] + e[:3], _turn(poses[1][1], e[3:6]))
    s2 = (poses[2][0] + e[6:9], _turn(poses[2][1], e[9:12]))
    return comp.chain(s1, s2, _turn(q_os, e[12:15])).baseline_o_m


@pytest.mark.parametrize('where', ['nominal', 'live'])
def test_jacobian_of_the_composition_equals_finite_differences(geom, places, where):
    rng = np.random.default_rng(11)
    comp = Composer(geom, places, None, CombinerSettings())
    poses = _nominal(places) if where == 'nominal' else _perturbed(rng, places, 5e-3, 300 * ARCSEC)
    q_os = comp.nominal_attitude() if where == 'nominal' else _turn(comp.nominal_attitude(), [1e-3, -2e-3, 5e-4])
    chain = comp.chain(poses[1], poses[2], q_os)
    jac = comp.jacobian(chain, poses[1], poses[2])
    num = np.empty((3, 15))
    for k in range(15):
        h = 1e-5 if (k % 6 < 3 and k < 12) else 1e-7
        e = np.zeros(15)
        e[k] = h
        num[:, k] = (_baseline_of(comp, poses, q_os, e) - _baseline_of(comp, poses, q_os, -e)) / (2 * h)
    assert np.allclose(jac, num, rtol=1e-6, atol=1e-6)
    # the attitude block: -[b x]; L does not depend on R_OS, J does
    c_l, c_j = chain.output_gradients()
    assert np.allclose(jac[:, 12:], attitude_jacobian(chain.baseline_o_m))
    assert np.max(np.abs(c_l @ jac[:, 12:])) < 1e-12
    assert np.max(np.abs(c_j @ jac[:, 12:])) > 0.1
    # ... and so do the exact outputs
    def lj(e):
        b = _baseline_of(comp, poses, q_os, e)
        return np.linalg.norm(b), math.atan2(b[2], math.hypot(b[0], b[1]))
    for k in range(12, 15):
        e = np.zeros(15)
        e[k] = 1e-6
        (lp, jp), (lm, jm) = lj(e), lj(-e)
        assert abs(lp - lm) < 1e-11
        assert (jp - jm) / 2e-6 == pytest.approx(c_j @ jac[:, k], rel=1e-6, abs=1e-9)


def test_sensitivities_at_the_live_geometry(geom, places):
    # the nominal poses substituted: the budget's own sensitivities, to 1e-9
    nom = _nominal(places)
    ref = Chain(geom).sensitivities()
    got = live_sensitivities(geom, places, nom[1], nom[2])
    assert np.max(np.abs(got - ref)) < 1e-9
    q_os = Composer(geom, places, None, CombinerSettings()).nominal_attitude()
    assert np.max(np.abs(live_sensitivities(geom, places, nom[1], nom[2], q_os) - ref)) < 1e-9
    # a live geometry: analytic = central differences of that chain; and it moved off the nominal
    live = _perturbed(np.random.default_rng(5), places, 0.05, 0.01)
    chain = Chain(live_geometry(geom, places, live[1], live[2], q_os))
    s = live_sensitivities(geom, places, live[1], live[2], q_os)
    assert np.allclose(s, chain.exact_sensitivities(), rtol=1e-6, atol=1e-9)
    assert np.max(np.abs(s - ref)) > 1e-5


# ---------------------------------------------------------------------------------------------- combiner
def _settings(**kw):
    kw.setdefault('stale_after_s', 0.5)       # these tests' timing (the default is CombinerConfig's)
    return CombinerSettings(**kw)


def _feed(comb, t, poses, q_os, cov6, cov3, which=('side1', 'side2', 'attitude')):
    if 'side1' in which:
        comb.add_side(1, t, poses[1][0], poses[1][1], cov6)
    if 'side2' in which:
        comb.add_side(2, t, poses[2][0], poses[2][1], cov6)
    if 'attitude' in which:
        comb.add_attitude(t, q_os, cov3)


@pytest.fixture()
def setup(geom, places, alloc):
    comb = Combiner(geom, places, alloc, _settings())
    poses = _nominal(places)
    q_os = comb.composer.nominal_attitude()
    cov6 = np.diag(SIDE_SIG ** 2)
    cov3 = np.diag(ATT_SIG ** 2)
    return comb, poses, q_os, cov6, cov3


def test_combine_publishes_each_triple_once_with_the_budget_covariance(setup, geom, places, alloc):
    comb, poses, q_os, cov6, cov3 = setup
    assert comb.status(0.0) == (STATE_INIT, 'waiting for side1, side2, attitude')
    _feed(comb, 0.0, poses, q_os, cov6, cov3, ('side1', 'side2'))
    assert comb.combine(0.0) is None and comb.reason == 'waiting for attitude'
    comb.add_attitude(0.0, q_os, cov3)
    out = comb.combine(0.01)
    assert out is not None and out.state == STATE_OK and out.reason == '' and comb.state == STATE_OK
    assert comb.combine(0.02) is None                    # nothing new to pair
    comb.add_side(1, 0.05, *poses[1], cov6.ravel())      # the message's 36 row-major values are accepted
    comb.add_side(2, 0.05, *poses[2], cov6)
    comb.add_attitude(0.05, q_os, cov3.ravel())
    again = comb.combine(0.05)
    assert again.stamp_s == 0.05 and np.array_equal(again.covariance_o_m2, out.covariance_o_m2)
    chain = Chain(geom)
    assert out.length_m == pytest.approx(chain.length_m, abs=1e-9)
    assert out.stamps_s == (0.0, 0.0, 0.0)
    # covariance: J diag(P1, P2, Pa) J^T + the static terms (no B-T measurement column)
    comp = comb.composer
    jac = comp.jacobian(chain, poses[1], poses[2])
    jx = chain.baseline_jacobian()
    cov_e = np.zeros((15, 15))
    cov_e[:6, :6] = cov_e[6:12, 6:12] = cov6
    cov_e[12:, 12:] = cov3
    var = static_variances(alloc)
    assert np.all(var[bt_dof_indices(1)] > 0)            # calibration, thermal, drift stay
    by = sigma_by_source(alloc)
    bt = bt_dof_indices(1) + bt_dof_indices(2)
    assert np.allclose(var[bt], (by['calibration'] ** 2 + by['thermal'] ** 2 + by['drift'] ** 2)[bt])
    P = jac @ cov_e @ jac.T + jx @ np.diag(var) @ jx.T
    assert np.allclose(out.covariance_o_m2, P, rtol=1e-12, atol=1e-22)
    c_l, c_j = chain.output_gradients()
    assert out.sigma_length_m == pytest.approx(math.sqrt(c_l @ P @ c_l), rel=1e-12)
    assert out.sigma_angle_rad == pytest.approx(math.sqrt(c_j @ P @ c_j), rel=1e-12)
    s = comb.settings
    assert out.margin_length_m == pytest.approx(s.requirement_length_m - 1.6 * out.sigma_length_m)
    assert out.margin_angle_rad == pytest.approx(2 * ARCSEC - 1.6 * out.sigma_angle_rad)


def test_settings_defaults_and_checks():
    s = CombinerSettings()
    assert (s.pair_tolerance_s, s.stale_after_s, s.requirement_length_m, s.k_sigma) == (0.025, 0.25, 1e-3, 1.6)
    base = CombinerConfig()                   # the one home of the defaults
    assert all(getattr(s, f.name) == getattr(base, f.name) for f in dataclasses.fields(base))
    assert s.requirement_angle_rad == pytest.approx(2 * math.pi / 180 / 3600)
    with pytest.raises(ValueError, match='pair_tolerance_s'):
        CombinerSettings(pair_tolerance_s=0.0)
    with pytest.raises(ValueError, match='k_sigma'):
        CombinerSettings(k_sigma=float('nan'))


def test_pairing_never_pairs_beyond_the_tolerance(setup):
    comb, poses, q_os, cov6, cov3 = setup
    tol = comb.settings.pair_tolerance_s
    comb.add_side(1, 1.0, *poses[1], cov6)
    comb.add_side(2, 1.0 + tol * 1.01, *poses[2], cov6)
    comb.add_attitude(1.0, q_os, cov3)
    assert comb.combine(1.05) is None
    comb.add_side(2, 1.0 + tol * 0.99, *poses[2], cov6)
    out = comb.combine(1.05)
    assert out is not None and out.stamps_s == (1.0, 1.0 + tol * 0.99, 1.0)
    # the spread of all three counts: side 2 early, attitude late, each within tol of side 1
    comb.add_side(1, 2.0, *poses[1], cov6)
    comb.add_side(2, 2.0 - 0.6 * tol, *poses[2], cov6)
    comb.add_attitude(2.0 + 0.6 * tol, q_os, cov3)
    assert comb.combine(2.05) is None
    # random jittered streams, live and offline: every output within the tolerance, and every
    # side-1 stamp with a qualifying triple (brute force) is paired offline
    rng = np.random.default_rng(9)
    t = np.arange(0.0, 5.0, 0.05)
    st = {n: np.sort(t + rng.uniform(-0.03, 0.03, t.size)) for n in ('side1', 'side2', 'attitude')}
    series = {n: (st[n], np.tile(poses[1 if n == 'side1' else 2][0], (t.size, 1)), np.tile(Q_ID, (t.size, 1)),
                  np.tile(cov6, (t.size, 1, 1))) for n in ('side1', 'side2')}
    att = (st['attitude'], np.tile(q_os, (t.size, 1)), np.tile(cov3, (t.size, 1, 1)))
    off = compose_offline(comb.composer.geometry, comb.composer.placements, None, comb.settings,
                          series['side1'], series['side2'], att)
    for o in off:
        assert max(o.stamps_s) - min(o.stamps_s) <= tol
    n_brute = sum(1 for t1 in st['side1']
                  if pair_index(t1, list(st['side2']), list(st['attitude']), tol) is not None)
    assert len(off) == n_brute and 0 < n_brute < t.size
    for t1 in st['side1']:          # brute force: the nearest partners are the only candidates
        k2 = int(np.argmin(np.abs(st['side2'] - t1)))
        ka = int(np.argmin(np.abs(st['attitude'] - t1)))
        triple = (t1, st['side2'][k2], st['attitude'][ka])
        assert (pair_index(t1, list(st['side2']), list(st['attitude']), tol) is not None) == (
            max(triple) - min(triple) <= tol)


def test_live_equals_offline(geom, places, alloc):
    rng = np.random.default_rng(21)
    n = 60
    t = np.arange(n) * 0.05
    side = {}
    for i in (1, 2):
        m = places[i].nominal_m_ics + rng.normal(0, 1e-3, (n, 3))
        q = np.array([_turn(Q_ID, rng.normal(0, 30 * ARCSEC, 3)) for _ in range(n)])
        cov = np.array([_spd(rng, SIDE_SIG) for _ in range(n)])
        side[i] = (t + (0.0 if i == 1 else rng.uniform(-0.01, 0.01, n)), m, q, cov)
    comp = Composer(geom, places, alloc, CombinerSettings())
    ta = t[::2] + 0.004                                  # a 10 Hz star sensor: every other tick pairs
    qa = np.array([_turn(comp.nominal_attitude(), rng.normal(0, 5 * ARCSEC, 3)) for _ in ta])
    ca = np.array([_spd(rng, ATT_SIG) for _ in ta])
    comb = Combiner(geom, places, alloc, CombinerSettings())
    live = []
    events = sorted([(side[i][0][k], i, k) for i in (1, 2) for k in range(n)] + [(ta[k], 0, k) for k in range(ta.size)])
    for stamp, who, k in events:
        if who == 0:
            comb.add_attitude(stamp, qa[k], ca[k])
        else:
            comb.add_side(who, stamp, side[who][1][k], side[who][2][k], side[who][3][k])
        out = comb.combine(stamp + 0.001)
        if out is not None:
            live.append(out)
    off = compose_offline(geom, places, alloc, CombinerSettings(), side[1], side[2], (ta, qa, ca))
    assert len(live) == len(off) == n // 2
    for a, b in zip(live, off):
        assert a.stamps_s == b.stamps_s
        assert np.max(np.abs(a.baseline_o_m - b.baseline_o_m)) <= 1e-9
        assert np.max(np.abs(a.covariance_o_m2 - b.covariance_o_m2)) <= 1e-9 * np.max(np.abs(b.covariance_o_m2))
        assert (a.length_m, a.angle_rad) == pytest.approx((b.length_m, b.angle_rad), abs=1e-9)
        assert (a.sigma_length_m, a.sigma_angle_rad) == pytest.approx((b.sigma_length_m, b.sigma_angle_rad),
                                                                      rel=1e-9)


def _running(setup):
    comb, poses, q_os, cov6, cov3 = setup
    for k in range(11):
        _feed(comb, 0.05 * k, poses, q_os, cov6, cov3)
        comb.combine(0.05 * k)
    assert comb.state == STATE_OK
    return comb


@pytest.mark.parametrize('stale, state, reason', [
    (('side1',), STATE_DEGRADED, 'side1 stale'),
    (('side2',), STATE_DEGRADED, 'side2 stale'),
    (('side1', 'side2'), STATE_COASTING, 'side1, side2 stale'),
    (('attitude',), STATE_COASTING, 'attitude stale'),
    (('side2', 'attitude'), STATE_COASTING, 'side2, attitude stale'),
    (('side1', 'side2', 'attitude'), STATE_COASTING, 'side1, side2, attitude stale'),
])
def test_staleness_states_and_reasons(setup, stale, state, reason):
    comb = _running(setup)
    _, poses, q_os, cov6, cov3 = setup
    fresh = [n for n in ('side1', 'side2', 'attitude') if n not in stale]
    t = 0.5
    for k in range(1, 12):              # the stale streams stop at 0.5 s, the others go on
        t = 0.5 + 0.05 * k
        _feed(comb, t, poses, q_os, cov6, cov3, fresh)
        out = comb.combine(t)
        if k <= 10:                     # not yet stale (age <= 0.5 s): nothing pairs, nothing wrong
            assert comb.state == STATE_OK and out is None
    assert t - 0.5 > comb.settings.stale_after_s
    assert comb.combine(t) is None      # publish nothing
    assert (comb.state, comb.reason) == (state, reason)
    assert comb.status(t) == (state, reason)
    # recovery: all fresh again, OK
    _feed(comb, t + 0.05, poses, q_os, cov6, cov3)
    assert comb.combine(t + 0.05) is not None and comb.status(t + 0.05) == (STATE_OK, '')


def test_unpaired_fresh_streams_are_degraded(geom, places, alloc, setup):
    _, poses, q_os, cov6, cov3 = setup
    comb = Combiner(geom, places, alloc, _settings(pair_tolerance_s=0.01))
    _running((comb, poses, q_os, cov6, cov3))
    for k in range(1, 13):              # side 2 runs 0.025 s behind: fresh, never within 0.01 s
        t = 0.5 + 0.05 * k
        comb.add_side(1, t, *poses[1], cov6)
        comb.add_side(2, t - 0.025, *poses[2], cov6)
        comb.add_attitude(t, q_os, cov3)
        assert comb.combine(t) is None
        assert comb.state == (STATE_OK if t - 0.5 <= 0.5 + 1e-9 else STATE_DEGRADED)
    assert (comb.state, comb.reason) == (STATE_DEGRADED, 'no side1/side2/attitude triple within 0.01 s')


def test_a_failed_output_integrity_check_is_safe_until_the_next_good_output(setup):
    comb = _running(setup)
    _, poses, q_os, cov6, cov3 = setup
    huge = np.eye(3) * 1e307            # finite and PSD, but its propagation (|b| = 125 m) overflows
    _feed(comb, 0.6, poses, q_os, cov6, cov3, ('side1', 'side2'))
    comb.add_attitude(0.6, q_os, huge)
    assert comb.combine(0.6) is None
    assert (comb.state, comb.reason) == (STATE_SAFE, 'output integrity: non-finite baseline or covariance')
    assert comb.status(0.62) == (STATE_SAFE, 'output integrity: non-finite baseline or covariance')
    _feed(comb, 0.65, poses, q_os, cov6, cov3)
    assert comb.combine(0.65) is not None and comb.state == STATE_OK


_BAD_SIDE = [
    (dict(side=3), 'side'),
    (dict(stamp_s=float('nan')), 'stamp_s'),
    (dict(position_m=[0.0, float('nan'), 0.0]), 'position_m'),
    (dict(position_m=[0.0, 60.0]), 'position_m'),
    (dict(orientation_xyzw=[0.0, 0.0, 0.0, 1.1]), 'orientation_xyzw'),
    (dict(orientation_xyzw=[0.0, 0.0, 1.0]), 'orientation_xyzw'),
    (dict(orientation_xyzw=[0.0, 0.0, float('inf'), 1.0]), 'orientation_xyzw'),
    (dict(covariance6=-np.eye(6)), 'covariance6'),
    (dict(covariance6=np.eye(5)), 'covariance6'),
    (dict(covariance6=np.eye(6) + np.triu(np.ones((6, 6)), 1)), 'covariance6'),      # not symmetric
    (dict(covariance6=np.full((6, 6), float('nan'))), 'covariance6'),
]


@pytest.mark.parametrize('bad, field', _BAD_SIDE)
def test_bad_side_inputs_raise_naming_the_field_and_change_nothing(setup, bad, field):
    comb = _running(setup)
    _, poses, q_os, cov6, cov3 = setup
    before = copy.deepcopy(comb)
    args = dict(side=1, stamp_s=0.55, position_m=poses[1][0], orientation_xyzw=poses[1][1], covariance6=cov6)
    args.update(bad)
    with pytest.raises(ValueError, match=field):
        comb.add_side(**args)
    assert comb.rejected == before.rejected + 1
    _assert_same(comb, before, setup)


@pytest.mark.parametrize('bad, field', [
    (dict(stamp_s=float('inf')), 'stamp_s'),
    (dict(q_os_xyzw=[0.0, 0.0, 0.0, 0.5]), 'q_os_xyzw'),
    (dict(q_os_xyzw=[0.0, 0.0, 0.0, 1.0, 0.0]), 'q_os_xyzw'),
    (dict(covariance3=np.diag([1.0, -1.0, 1.0])), 'covariance3'),
    (dict(covariance3=np.eye(4)), 'covariance3'),
])
def test_bad_attitude_inputs_raise_naming_the_field_and_change_nothing(setup, bad, field):
    comb = _running(setup)
    _, poses, q_os, cov6, cov3 = setup
    before = copy.deepcopy(comb)
    args = dict(stamp_s=0.55, q_os_xyzw=q_os, covariance3=cov3)
    args.update(bad)
    with pytest.raises(ValueError, match=field):
        comb.add_attitude(**args)
    _assert_same(comb, before, setup)


def _assert_same(comb, before, setup):
    _, poses, q_os, cov6, cov3 = setup
    assert comb.newest_stamps() == before.newest_stamps()
    assert comb.status(0.55) == before.status(0.55)
    for c in (comb, before):
        _feed(c, 0.55, poses, q_os, cov6, cov3)
    a, b = comb.combine(0.55), before.combine(0.55)
    assert a.stamps_s == b.stamps_s and np.array_equal(a.covariance_o_m2, b.covariance_o_m2)


def test_offline_series_are_checked_by_index(geom, places):
    t = np.array([0.0, 0.05])
    good = (t, np.tile(places[1].nominal_m_ics, (2, 1)), np.tile(Q_ID, (2, 1)), np.tile(np.eye(6) * 1e-8, (2, 1, 1)))
    bad = (t, good[1], np.array([Q_ID, [0.0, 0.0, 0.0, 2.0]]), good[3])
    att = (t, np.tile(Q_ID, (2, 1)), np.tile(np.eye(3) * 1e-10, (2, 1, 1)))
    with pytest.raises(ValueError, match=r'side2\[1\]\.orientation_xyzw'):
        compose_offline(geom, places, None, CombinerSettings(), good, bad, att)


# ---------------------------------------------------------------------------------------------- consistency
def test_seeded_consistency_nees_and_three_sigma(geom, places, alloc):
    """
    Truth: perturbed side poses and attitude, the static links drawn from the allocation (all but the
    B-T measurement column).  Estimate: the truth plus errors drawn from the estimators' and the
    star sensor's covariances.  The combiner's error against the truth is consistent.
    """
    rng = np.random.default_rng(2024)
    n = 2000
    comp = Composer(geom, places, alloc, CombinerSettings())
    q_os0 = comp.nominal_attitude()
    sd_static = np.sqrt(comp.static_var)
    cov = {1: _spd(rng, SIDE_SIG), 2: _spd(rng, SIDE_SIG * [1.2, 0.8, 1.1, 0.9, 1.3, 1.0])}
    cov_a = _spd(rng, ATT_SIG)
    chol = {i: np.linalg.cholesky(c) for i, c in cov.items()}
    chol_a = np.linalg.cholesky(cov_a)
    nees = np.empty(n)
    in_l = in_j = 0
    for k in range(n):
        true = _perturbed(rng, places, 2e-3, 20 * ARCSEC)
        q_os_true = _turn(q_os0, rng.normal(0, 10 * ARCSEC, 3))
        chain_true = comp.chain(true[1], true[2], q_os_true)
        dx = rng.standard_normal(42) * sd_static
        b_true = chain_true.baseline_o_m + chain_true.baseline_error(dx[:, None])[:, 0]
        est = {}
        for i in (1, 2):
            e = chol[i] @ rng.standard_normal(6)
            est[i] = (true[i][0] + e[:3], _turn(true[i][1], e[3:]), cov[i])
        q_os_hat = _turn(q_os_true, chol_a @ rng.standard_normal(3))
        out = comp.compose(est[1], est[2], (q_os_hat, cov_a), (0.0, 0.0, 0.0))
        err = out.baseline_o_m - b_true
        nees[k] = err @ np.linalg.solve(out.covariance_o_m2, err)
        l_true = np.linalg.norm(b_true)
        j_true = math.atan2(b_true[2], math.hypot(b_true[0], b_true[1]))
        in_l += abs(out.length_m - l_true) <= 3 * out.sigma_length_m
        in_j += abs(out.angle_rad - j_true) <= 3 * out.sigma_angle_rad
    lo, hi = chi2_band(3, n, 0.99)
    print(f'NEES mean {nees.mean():.4f} in [{lo:.4f}, {hi:.4f}]; L within 3 sigma {in_l / n:.4f}, J {in_j / n:.4f}')
    assert lo <= nees.mean() <= hi, (nees.mean(), lo, hi)
    assert in_l / n >= 0.99 and in_j / n >= 0.99, (in_l / n, in_j / n)


def test_truth_baseline_and_the_static_draw(geom, places, alloc):
    """
    truth_baseline = the exact chain at the true poses plus its exact static error (against a
    naive composition: exact_outputs_naive of the perturbed geometry, L to 1e-9 m), and the
    static draw has the combiner's static variance (seeded, 20 000 draws, each DOF within 5 %).
    """
    rng = np.random.default_rng(77)
    comp = Composer(geom, places, alloc, CombinerSettings())
    true = _perturbed(rng, places, 2e-3, 20 * ARCSEC)
    q_os = _turn(comp.nominal_attitude(), rng.normal(0, 10 * ARCSEC, 3))
    dx = draw_static(comp, rng)
    b = truth_baseline(comp, true[1], true[2], q_os, dx)
    live = live_geometry(geom, places, true[1], true[2], q_os)
    L, J = exact_outputs_naive(live, dx)
    assert np.linalg.norm(b) == pytest.approx(L, abs=1e-9)
    assert math.atan2(b[2], math.hypot(b[0], b[1])) == pytest.approx(J, abs=1e-12)
    assert np.array_equal(truth_baseline(comp, true[1], true[2], q_os, np.zeros(42)),
                          comp.chain(true[1], true[2], q_os).baseline_o_m)
    draws = np.array([draw_static(comp, rng) for _ in range(20000)])
    on = comp.static_var > 0
    assert np.all(draws[:, ~on] == 0.0)
    assert np.allclose(draws[:, on].var(axis=0) / comp.static_var[on], 1.0, atol=0.05)


# ---------------------------------------------------------------------------------------------- live budget
def test_live_budget_reference_is_the_linear_budget(geom, places, alloc):
    lb = linear_budget(Chain(geom), alloc)
    b = live_budget(geom, places, alloc, CombinerSettings(), np.zeros((6, 6)), np.zeros((6, 6)))
    assert b.allocation_sigma_length_m == pytest.approx(lb.std_length_m, rel=1e-9)
    assert b.allocation_sigma_angle_rad == pytest.approx(lb.std_angle_rad, rel=1e-9)
    s = b.summary()
    assert s['allocation_measurement_3sigma_um_arcsec']['side1'] == pytest.approx([300.0] * 3 + [50.0] * 3)
    assert s['allocation_length_k_sigma_mm'] == pytest.approx(lb.length_k_sigma_mm, rel=1e-9)


def test_estimator_covariances_equal_to_the_measurement_column_give_the_linear_budget(geom, places, alloc):
    # a posterior whose link covariance is exactly the allocation's measurement column: the same budget
    meas = error_inputs(alloc).variance_parts['measurement']
    covs = {}
    for i in (1, 2):
        g = places[i].bt_link_jacobian()
        gi = np.linalg.inv(g)
        covs[i] = gi @ np.diag(meas[bt_dof_indices(i)]) @ gi.T
        assert np.allclose(places[i].bt_link_covariance(covs[i]), np.diag(meas[bt_dof_indices(i)]), rtol=1e-9,
                           atol=1e-24)
    b = live_budget(geom, places, alloc, CombinerSettings(), covs[1], covs[2])
    lb = linear_budget(Chain(geom), alloc)
    assert b.sigma_length_m == pytest.approx(lb.std_length_m, rel=1e-9)
    assert b.sigma_angle_rad == pytest.approx(lb.std_angle_rad, rel=1e-9)
    assert b.holds and b.margin_length_m == pytest.approx(1e-3 - 1.6 * lb.std_length_m)


def test_live_budget_equals_the_combiner_at_the_nominal(setup, geom, places, alloc):
    comb, poses, q_os, cov6, cov3 = setup
    _feed(comb, 0.0, poses, q_os, cov6, cov3)
    out = comb.combine(0.0)
    b = live_budget(geom, places, alloc, CombinerSettings(), cov6, cov6, cov3)
    assert b.sigma_length_m == pytest.approx(out.sigma_length_m, rel=1e-12)
    assert b.sigma_angle_rad == pytest.approx(out.sigma_angle_rad, rel=1e-12)
    assert b.margin_length_m == pytest.approx(out.margin_length_m, rel=1e-12)
    # the contributions add up; the attitude moves J only
    tot = sum(b.contributions.values())
    assert tot == pytest.approx([b.sigma_length_m ** 2, b.sigma_angle_rad ** 2], rel=1e-12)
    assert b.contributions['attitude'][0] < 1e-24 * tot[0] and b.contributions['attitude'][1] > 0
    # paper A's posterior (0.78 mm along the mast, 1 sigma) does not meet 1 mm at 1.6 sigma
    assert not b.holds and b.margin_length_m < 0


def test_settings_from_attributes_of_a_config_block():
    class Block:
        pair_tolerance_s = 0.02
        stale_after_s = 0.25
        k_sigma = 2.0
        unrelated = 'x'

    s = CombinerSettings.from_attributes(Block(), requirement_length_m=2e-3)
    assert (s.pair_tolerance_s, s.stale_after_s, s.k_sigma, s.requirement_length_m) == (0.02, 0.25, 2.0, 2e-3)
    assert s.requirement_angle_rad == CombinerSettings().requirement_angle_rad
