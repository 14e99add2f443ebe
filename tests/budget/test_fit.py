"""The fit of geometry and conventions to paper B's Tables 3-4 (issue #12 item 4)."""

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from insar_metrology.budget import fit as F
from insar_metrology.budget.chain import Chain, exact_outputs_naive, output_errors_loop
from budget_cli import run
from insar_metrology.budget.geometry import (DOFS, DualSideConfig, ConfigError, dof_index, dump_dual_side,
                                             load_dual_side)
from insar_metrology.budget.paper import TABLE3_LENGTH, TABLE4_ANGLE
from insar_metrology.budget.sensitivity import ARCSEC, UM

CONFIG = Path(__file__).resolve().parents[2] / 'config' / 'dual_side.yaml'


def _entry(output, link, param):
    return next(n for n, e in enumerate(F.ENTRIES) if (e.output, e.link, e.parameter) == (output, link, param))


def test_scorer_on_made_up_values():
    # a model equal to the paper everywhere except three entries, set by hand
    s = np.zeros((2, 42))
    for (link, p), v in TABLE3_LENGTH.items():
        s[0, dof_index(link, p)] = v
    for (link, p), v in TABLE4_ANGLE.items():
        s[1, dof_index(link, p)] = -v                      # the sign is ignored (the paper prints |value|)
    s[0, dof_index('S-B1', 'Y')] = 0.99997 * math.e        # ln ratio 1
    s[1, dof_index('S-B2', 'Jx')] = 0.50261 / 4.0          # ln ratio -ln 4
    s[1, dof_index("T1-A1'", 'Jz')] = 1e-5                 # the zero entry: 2x its rounding bound 0.5e-5
    r = F.log_ratios(s)
    assert r[_entry('length', 'S-B1', 'Y')] == pytest.approx(1.0, rel=1e-12)
    assert r[_entry('angle', 'S-B2', 'Jx')] == pytest.approx(-math.log(4.0), rel=1e-12)
    assert r[_entry('angle', "T1-A1'", 'Jz')] == pytest.approx(math.log(2.0), rel=1e-12)
    assert np.count_nonzero(np.abs(r) > 1e-12) == 3
    # below the rounding bound the zero entry costs nothing
    s[1, dof_index("T1-A1'", 'Jz')] = 3e-6
    assert F.log_ratios(s)[_entry('angle', "T1-A1'", 'Jz')] == 0.0


def test_scorer_on_a_real_entry_by_textbook_differences():
    # d L / d y of S-B1 from eq. (1) rebuilt with perturbed translations (exact_outputs_naive), not
    # from the analytic sensitivities that the scorer uses
    cfg = F.HAND_DERIVED
    h = 1e-4
    for output, link, p, paper in (('length', 'S-B1', 'Y', 0.99997), ('angle', 'B1-T1', 'Z', 0.001653)):
        dx = np.zeros(42)
        dx[dof_index(link, p)] = h
        lp, jp = exact_outputs_naive(cfg, dx)
        lm, jm = exact_outputs_naive(cfg, -dx)
        d = (lp - lm) / (2 * h) if output == 'length' else (jp - jm) / (2 * h) * UM / ARCSEC
        r = F.score(cfg).log_ratios[_entry(output, link, p)]
        assert r == pytest.approx(math.log(abs(d) / paper), abs=1e-6)


def test_scorer_reproduces_todays_084():
    # issue #12: "lowers the RMS log-ratio over all 84 entries from 0.84"
    sc = F.score(F.HAND_DERIVED)
    assert round(sc.rms_83, 2) == 0.84
    assert round(sc.rms_84, 2) == 0.84


def test_fitted_geometry_meets_the_issue_target():
    sc = F.score(DualSideConfig())
    assert sc.rms_83 < 0.69 and sc.rms_84 < 0.69
    assert load_dual_side(CONFIG) == DualSideConfig()


def test_fitted_geometry_inside_bounds():
    cfg = DualSideConfig()
    x = F.vector_of(cfg)
    for p, v in zip(F.parameters(), x):
        assert p.lo <= v <= p.hi, p.path
    # held: the paper's 1 deg install angles of B in S, no reference yaw, S at the O origin
    for side in (cfg.side1, cfg.side2):
        assert side.s_b.angles_xyz_deg == (1.0, 1.0, 1.0)
        for link in (side.s_b, side.b_t, side.t_ap):
            assert link.reference_yaw_deg == 0.0
    assert cfg.s_in_o.translation_m == (0.0, 0.0, 0.0)
    assert cfg.side2.s_b.translation_m == (0.0, -0.485, 0.0)        # the gauge, held (fit.parameters)
    assert cfg.s_in_o.angles_xyz_deg[0] == 0.0 and cfg.s_in_o.angles_xyz_deg[2] == 0.0
    # both sides use the same conventions ("两侧的基线测量系统相同")
    for k in F.LINK_KEYS:
        a, b = getattr(cfg.side1, k), getattr(cfg.side2, k)
        assert (a.translation_error_axes, a.rotation_error_axes) == (b.translation_error_axes, b.rotation_error_axes)


@pytest.mark.parametrize('t_axes,r_axes', list(itertools.product(('parent', 'child'), ('child', 'parent', 'euler'))))
def test_conventions_honoured_by_all_implementations(t_axes, r_axes):
    conv = ((t_axes, r_axes),) * 3
    cfg = F.with_conventions(F.HAND_DERIVED, conv)
    # general install angles and a reference yaw on one link, so that the axes really differ
    import dataclasses
    cfg = dataclasses.replace(cfg, side1=dataclasses.replace(cfg.side1, b_t=dataclasses.replace(
        cfg.side1.b_t, angles_xyz_deg=(3.0, -4.0, 5.0), reference_yaw_deg=20.0)))
    chain = Chain(cfg)
    a = chain.sensitivities()
    n = chain.exact_sensitivities()
    scale = np.max(np.abs(n), axis=1, keepdims=True)
    assert np.max(np.abs(a - n) / np.maximum(np.abs(n), 1e-9 * scale)) < 1e-6
    rng = np.random.default_rng(5)
    dx = rng.standard_normal((42, 16)) * np.array([100e-6 if d.kind == 'position' else 20 * ARCSEC
                                                   for d in DOFS])[:, None]
    dl, dj = chain.output_errors(dx)
    l2, j2 = output_errors_loop(chain, dx)
    np.testing.assert_allclose(dl, l2, rtol=1e-12, atol=1e-12 * np.max(np.abs(dl)))
    np.testing.assert_allclose(dj, j2, rtol=1e-12, atol=1e-12 * np.max(np.abs(dj)))
    dx = rng.standard_normal((42, 3)) * 1e-3
    dl, dj = chain.output_errors(dx)
    for j in range(3):
        L, J = exact_outputs_naive(cfg, dx[:, j])
        assert L - chain.length_m == pytest.approx(dl[j], rel=1e-8, abs=1e-12)
        assert J - chain.angle_rad == pytest.approx(dj[j], rel=1e-8, abs=1e-14)


def test_conventions_by_hand():
    # translation error of T1-A1' in child (A1') axes: dL = u . dcm_o_from_a' e_x, with the 34.45 deg
    # tilt about x: e_x of A' is e_x of T, so X is unchanged but Y mixes with Z by the tilt
    base = Chain(F.HAND_DERIVED)
    child = Chain(F.with_conventions(F.HAND_DERIVED, (('parent', 'child'), ('parent', 'child'), ('child', 'child'))))
    u = base.baseline_o_m / base.length_m
    c_o_t = base.sides[1].dcm_o_from_parent[2]
    tilt = math.radians(F.HAND_DERIVED.side1.t_ap.angles_xyz_deg[0])
    ey_ap_in_t = np.array([0.0, math.cos(tilt), math.sin(tilt)])     # R_x(tilt) e_y
    i = dof_index("T1-A1'", 'Y')
    assert child.sensitivities()[0, i] == pytest.approx(u @ c_o_t @ ey_ap_in_t, rel=1e-12)
    assert base.sensitivities()[0, i] == pytest.approx(u @ c_o_t[:, 1], rel=1e-12)
    # rotation error of S-B1 about the parent (S) axes: dT = theta x (R_SB w_1) in S axes
    par = Chain(F.with_conventions(F.HAND_DERIVED, (('parent', 'parent'), ('parent', 'child'), ('parent', 'child'))))
    sd = par.sides[1]
    lever_s = sd.R[0] @ sd.w[1]
    jx = dof_index('S-B1', 'Jx')
    expect = u @ par.dcm_o_from_s @ np.cross([1.0, 0.0, 0.0], lever_s)
    assert par.sensitivities()[0, jx] == pytest.approx(expect, rel=1e-12)


def test_bad_convention_rejected(tmp_path):
    bad = tmp_path / 'g.yaml'
    bad.write_text('side1: {b_t: {rotation_error_axes: sideways}}\n')
    with pytest.raises(ConfigError, match='side1.b_t.rotation_error_axes'):
        load_dual_side(bad)


def test_dump_round_trip(tmp_path):
    path = tmp_path / 'g.yaml'
    dump_dual_side(DualSideConfig(), path, 'a header\nof two lines')
    assert path.read_text().startswith('# a header\n# of two lines\n')
    assert load_dual_side(path) == DualSideConfig()


def test_small_fit_lowers_the_cost_and_keeps_bounds():
    # one convention combination, a short budget: the search machinery, seeded and bounded
    conv = F.conventions_of(DualSideConfig())
    res = F.fit(conventions=[conv], starts=1, seed=3, n_refine=1, stage1_nfev=5, max_nfev=5)
    assert res.conventions == conv
    assert res.after.rms_83 < res.before.rms_83
    assert F.bounds_ok(res.config)
    assert res.config.side1.s_b.angles_xyz_deg == (1.0, 1.0, 1.0)


def test_cli_fit_json(capsys):
    rc, out = run(['budget', 'fit', '--json'], capsys)
    assert rc == 0
    d = json.loads(out.out)
    assert len(d['entries']) == 84
    assert round(d['rms_log_ratio_83_before'], 2) == 0.84
    assert d['rms_log_ratio_83'] < 0.69
