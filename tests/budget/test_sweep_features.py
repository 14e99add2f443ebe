"""
Figures 5-6: feature extraction on curves with known extrema, the install-angle derivative against
central differences of the nominal chain, the comparison with the paper's named features, and the
install-angle synthesis.  Nothing here depends on the exact default geometry.
"""

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from insar_metrology.budget.allocation import paper_b_allocation
from insar_metrology.budget.chain import Chain
from budget_cli import run as _run
from insar_metrology.budget.geometry import DualSideConfig, dof_index
from insar_metrology.budget.paper import PAPER_FIG5_6
from insar_metrology.budget.sweep import (Reading, angle_budget_at, compare_with_paper, curve_features,
                                          local_extrema, parse_bounds, score_rows, sweep_install_angle,
                                          synthesise_install_angles)

X = np.round(np.arange(-900, 901) * 0.1, 10)          # -90..90 deg, step 0.1


# -- feature extraction on synthetic curves --------------------------------------------------------
def test_parabola_minimum_is_located_between_grid_points():
    f = curve_features(X, (X - 2.63) ** 2 + 1.0)
    assert f.min_at_deg == pytest.approx(2.63, abs=1e-9)      # a parabola's vertex is exact
    assert f.min_value == pytest.approx(1.0, abs=1e-9)
    assert f.rises_to_both_ends and f.peak_near_zero is None
    assert f.max_at_deg == -90.0 and f.max_value == pytest.approx(92.63 ** 2 + 1.0)


def test_peak_and_sign_change_valleys():
    peak = curve_features(X, 10.0 - 1e-3 * (X - 1.9) ** 2)
    assert peak.peak_near_zero.at_deg == pytest.approx(1.9, abs=1e-9)
    assert not peak.rises_to_both_ends
    # |sin| valleys at 10.7 + 40 n: the one nearest 0 deg is 10.7, a sign change, value 0
    v = np.sin(math.pi * (X - 10.7) / 40.0)
    f = curve_features(X, v)
    assert f.valley_near_zero.at_deg == pytest.approx(10.7, abs=1e-3) and f.valley_near_zero.value == 0.0
    mins = sorted(e.at_deg for e in local_extrema(X, v) if e.kind == 'min')
    assert mins == pytest.approx([-69.3, -29.3, 10.7, 50.7], abs=1e-3)
    maxs = sorted(e.at_deg for e in local_extrema(X, v) if e.kind == 'max')
    assert maxs == pytest.approx([-89.3, -49.3, -9.3, 30.7, 70.7], abs=0.02)


def test_constant_curve_has_no_extrema():
    f = curve_features(X, np.full_like(X, 3.0))
    assert f.peak_near_zero is None and f.valley_near_zero is None and not f.rises_to_both_ends


def test_mirrored_curve_gives_mirrored_features():
    v = np.sin(math.pi * (X - 10.7) / 40.0) * (1.0 + 0.003 * X)
    f, g = curve_features(X, v), curve_features(-X[::-1], v[::-1])
    assert g.valley_near_zero.at_deg == pytest.approx(-f.valley_near_zero.at_deg, abs=1e-9)
    assert g.max_at_deg == pytest.approx(-f.max_at_deg, abs=1e-9)
    assert g.min_at_deg == pytest.approx(-f.min_at_deg, abs=1e-9)


# -- comparison with the paper ---------------------------------------------------------------------
def _paper_like_features(x_min=2.6):
    """Curves built by hand to have exactly the features the paper names (figure units)."""
    curves = {
        ('length', 'x'): (X - x_min) ** 2 + 100.0,
        ('length', 'y'): 0.044 * np.exp(-(X / 5.0) ** 2),
        ('length', 'z'): (X - 1.6) ** 2 + 100.0,
        ('angle', 'x'): 10.0 - 1e-3 * (X - 1.9) ** 2,
        ('angle', 'y'): 0.01 * (X - 10.7),
        ('angle', 'z'): 0.01 * (X - 25.2),
    }
    return {k: curve_features(X, v) for k, v in curves.items()}


def test_paper_like_curves_match_every_named_feature():
    rows = compare_with_paper(_paper_like_features())
    sc = score_rows(rows)
    assert sc['matched'] == sc['total'] == 10, [r for r in rows if not r.match]
    assert sc['mean_location_error_deg'] == pytest.approx(0.0, abs=1e-6)
    assert sc['y_max_log10_ratio'] == pytest.approx(0.0, abs=1e-9)
    assert all(r.quote for r in rows)


SEED = Path(__file__).resolve().parents[3] / 'shared' / 'seeds' / '001_52a46cd74ee62378.txt'


@pytest.mark.skipif(not SEED.exists(), reason='paper seed text not in this checkout')
def test_quotes_are_verbatim_from_the_paper():
    text = SEED.read_text(encoding='utf-8')
    for key, q in PAPER_FIG5_6['quotes'].items():
        assert q in text, key
    for key in ('length_y_max_um_per_deg', 'length_x_min_at_deg', 'length_z_min_at_deg', 'angle_x_peak_at_deg',
                'angle_y_valley_at_deg', 'angle_z_valley_at_deg'):
        assert f'{PAPER_FIG5_6[key]:g}' in ''.join(PAPER_FIG5_6['quotes'].values()), key


def test_a_moved_minimum_costs_one_match_and_its_distance():
    sc0 = score_rows(compare_with_paper(_paper_like_features()))
    sc1 = score_rows(compare_with_paper(_paper_like_features(x_min=6.0)))
    assert sc1['matched'] == sc0['matched'] - 1
    assert sc1['mean_location_error_deg'] == pytest.approx((6.0 - 2.6) / 5, abs=1e-6)


def test_missing_feature_counts_full_range():
    f = _paper_like_features()
    f[('angle', 'x')] = curve_features(X, X ** 2 + 1.0)       # no interior peak
    rows = compare_with_paper(f)
    peak = next(r for r in rows if 'peak' in r.name)
    assert peak.ours is None and not peak.match
    assert score_rows(rows)['mean_location_error_deg'] == pytest.approx(180.0 / 5, abs=1e-6)


# -- the readings on the chain ---------------------------------------------------------------------
def _central_difference(cfg, axis, a_deg, sides, h_deg=1e-3):
    def nominal(a):
        new = cfg
        for i in sides:
            side = getattr(new, f'side{i}')
            ang = list(side.s_b.angles_xyz_deg)
            ang['xyz'.index(axis)] = a
            new = dataclasses.replace(new, **{f'side{i}': dataclasses.replace(
                side, s_b=dataclasses.replace(side.s_b, angles_xyz_deg=tuple(ang)))})
        c = Chain(new)
        return c.length_m, c.angle_rad

    (lp, jp), (lm, jm) = nominal(a_deg + h_deg), nominal(a_deg - h_deg)
    h = math.radians(h_deg)
    return (lp - lm) / (2 * h), (jp - jm) / (2 * h)


@pytest.mark.parametrize('axis', ['x', 'y', 'z'])
@pytest.mark.parametrize('sides', [(1, 2), (1,), (2,)])
def test_install_derivative_is_the_derivative_of_the_nominal_baseline(axis, sides):
    cfg = DualSideConfig()
    res = sweep_install_angle(cfg, axis, -40.0, 35.0, 25.0, 'chain', sides)     # -40, -15, 10, 35
    for j, a in enumerate(res.angles_deg):
        dl, dj = _central_difference(cfg, axis, float(a), sides)
        scale_l, scale_j = max(abs(dl), 1e-3), max(abs(dj), 1e-6)
        assert res.quantity_si[('install', 'length')][j] == pytest.approx(dl, abs=2e-6 * scale_l + 1e-9)
        assert res.quantity_si[('install', 'angle')][j] == pytest.approx(dj, abs=2e-6 * scale_j + 1e-12)


def test_hold_target_keeps_the_nominal_baseline():
    cfg = DualSideConfig()
    res = sweep_install_angle(cfg, 'z', -60.0, 60.0, 30.0, 'target')
    c = Chain(cfg)
    assert np.allclose(res.length_m, c.length_m, atol=1e-9)
    assert np.allclose(np.radians(res.angle_deg), c.angle_rad, atol=1e-12)
    assert np.all(res.quantity_si[('install', 'length')] == 0.0)


def test_error_readings_are_the_s_b_sensitivities():
    cfg = DualSideConfig()
    res = sweep_install_angle(cfg, 'x', -30.0, 30.0, 10.0, 'chain', (1, 2))
    for j, a in enumerate(res.angles_deg):
        new = cfg
        for i in (1, 2):
            side = getattr(new, f'side{i}')
            ang = (float(a),) + tuple(side.s_b.angles_xyz_deg[1:])
            new = dataclasses.replace(new, **{f'side{i}': dataclasses.replace(
                side, s_b=dataclasses.replace(side.s_b, angles_xyz_deg=ang))})
        s = Chain(new).sensitivities()
        for o, out in enumerate(('length', 'angle')):
            s1, s2 = s[o, dof_index('S-B1', 'Jx')], s[o, dof_index('S-B2', 'Jx')]
            assert res.quantity_si[('error-B1', out)][j] == pytest.approx(s1, rel=1e-12)
            assert res.quantity_si[('error', out)][j] == pytest.approx(math.hypot(s1, s2), rel=1e-12)
            allx = [s[o, dof_index(f'S-B{i}', 'J' + k)] for i in (1, 2) for k in 'xyz']
            assert res.quantity_si[('error-xyz', out)][j] == pytest.approx(math.sqrt(sum(v * v for v in allx)),
                                                                          rel=1e-12)
    # per degree at the edge: 1 um/arcsec = 3600 um/deg
    assert res.quantity_per_deg('error', 'length')[0] == pytest.approx(
        abs(res.quantity_si[('error', 'length')][0]) * 1e6 * math.pi / 180, rel=1e-12)


def test_reading_validation_names_the_option():
    with pytest.raises(ValueError, match='--quantity'):
        Reading('slope', 'chain', 'both')
    with pytest.raises(ValueError, match='--sides'):
        Reading('error-B2', 'chain', '1')


# -- the synthesis ---------------------------------------------------------------------------------
def test_parse_bounds():
    assert parse_bounds('-10,10') == ((-10.0, 10.0),) * 3
    assert parse_bounds('-5,5;-10,10;0,20') == ((-5.0, 5.0), (-10.0, 10.0), (0.0, 20.0))
    for bad in ('10,-10', '1,2,3', 'a,b', '-5,5;1,2', '-100,0'):
        with pytest.raises(ValueError, match='--bounds-deg'):
            parse_bounds(bad)


def test_synthesis_optimum_is_a_bounded_minimum():
    cfg, alloc = DualSideConfig(), paper_b_allocation()
    bounds = ((-4.0, 6.0), (-5.0, 5.0), (-3.0, 5.0))
    res = synthesise_install_angles(cfg, alloc, bounds, axis_step_deg=0.5, grid_step_deg=2.0)
    opt = np.array(res.joint_deg)
    lo, hi = np.array(bounds).T
    assert np.all(opt >= lo - 1e-12) and np.all(opt <= hi + 1e-12)
    f_opt = angle_budget_at(cfg, alloc, opt)[0]
    assert f_opt == pytest.approx(res.joint_angle_rad, rel=1e-12)
    # no point of an independent grid (different step) is better
    for ax in np.linspace(*bounds[0], 6):
        for ay in np.linspace(*bounds[1], 6):
            for az in np.linspace(*bounds[2], 5):
                assert f_opt <= angle_budget_at(cfg, alloc, (ax, ay, az))[0] * (1 + 1e-9)
    # and no feasible small step from it is better (a true local minimum, bounds respected)
    for k in range(3):
        for d in (-0.05, 0.05):
            p = opt.copy()
            p[k] = min(max(p[k] + d, lo[k]), hi[k])
            assert f_opt <= angle_budget_at(cfg, alloc, p)[0] * (1 + 1e-9)
    assert res.joint_angle_rad <= res.nominal_angle_rad
    for k, a in enumerate('xyz'):
        d = res.per_axis[a]
        assert bounds[k][0] <= d['best_deg'] <= bounds[k][1]
        assert d['angle_rad'] <= np.min(d['grid_angle_rad']) * (1 + 1e-12)


# -- the command ---------------------------------------------------------------------------------


def test_cli_features_and_synthesis_json(capsys, tmp_path):
    rc, out = _run(['budget', 'sweep', '--step', '2', '--synthesise', '--bounds-deg=-2,3', '--grid-step', '1',
                    '--plot', str(tmp_path / 'f.png'), '--json'], capsys)
    assert rc == 0, out.err
    d = json.loads(out.out)
    assert len(d['features']) == 10 and d['score']['total'] == 10
    assert all(-2.0 <= a <= 3.0 for a in d['synthesis']['joint_deg'])
    assert d['synthesis']['joint_angle_k_sigma_arcsec'] <= d['synthesis']['nominal_angle_k_sigma_arcsec']
    assert (tmp_path / 'f.png').stat().st_size > 1000


def test_cli_bad_options_name_the_option(capsys, tmp_path):
    rc, out = _run(['budget', 'sweep', '--synthesise', '--bounds-deg', '5,-5', '--plot', str(tmp_path / 'f.png')],
                   capsys)
    assert rc == 2 and '--bounds-deg' in out.err
    rc, out = _run(['budget', 'sweep', '--quantity', 'slope', '--plot', str(tmp_path / 'f.png')], capsys)
    assert rc == 2 and '--quantity' in out.err


def test_one_device_reading_with_both_sides_is_valid():
    assert Reading('error-B1', 'chain', 'both').label.startswith('error-B1')
    assert Reading('error-B2', 'target', '2').sides == '2'


def test_install_derivative_equals_child_axis_error_sensitivity_along_the_install_axis():
    from insar_metrology.budget.sweep import install_rotation_axes

    cfg = DualSideConfig()
    # the identity holds for S-B rotation errors in child axes: set them so, whatever the default
    for i in (1, 2):
        side = getattr(cfg, f'side{i}')
        cfg = dataclasses.replace(cfg, **{f'side{i}': dataclasses.replace(
            side, s_b=dataclasses.replace(side.s_b, rotation_error_axes='child'))})
    for k, axis in enumerate('xyz'):
        res = sweep_install_angle(cfg, axis, -20.0, 40.0, 30.0, 'chain', (1, 2))
        for j, a in enumerate(res.angles_deg):
            ang = list(cfg.side1.s_b.angles_xyz_deg)
            ang[k] = float(a)
            new = cfg
            for i in (1, 2):
                side = getattr(new, f'side{i}')
                new = dataclasses.replace(new, **{f'side{i}': dataclasses.replace(
                    side, s_b=dataclasses.replace(side.s_b, angles_xyz_deg=tuple(
                        float(a) if m == k else side.s_b.angles_xyz_deg[m] for m in range(3))))})
            s = Chain(new).sensitivities()
            for o, out in enumerate(('length', 'angle')):
                want = sum(s[o, [dof_index(f'S-B{i}', 'J' + c) for c in 'xyz']]
                           @ install_rotation_axes(getattr(new, f'side{i}').s_b.angles_xyz_deg)[k] for i in (1, 2))
                assert res.quantity_si[('install', out)][j] == pytest.approx(want, rel=1e-9, abs=1e-15)


def test_cli_readings_table_ranks_every_reading(capsys):
    rc, out = _run(['budget', 'sweep', '--readings', '--step', '10', '--json'], capsys)
    assert rc == 0, out.err
    table = json.loads(out.out)
    assert len(table) == 19                       # 5 quantities x 2 holds x 3 sides, less the 11 left out
    keys = [(-t['score']['matched'], t['score']['mean_location_error_deg']) for t in table]
    assert keys == sorted(keys)
    assert all(len(t['features']) == 10 for t in table)


def test_cli_one_axis_keeps_per_side_curves(capsys, tmp_path):
    rc, out = _run(['budget', 'sweep', '--axis', 'y', '--step', '10', '--quantity', 'install', '--hold', 'chain', '--plot', str(tmp_path / 'y.png')], capsys)
    assert rc == 0 and 'length S-B1 Jy' in out.out and 'length S-B2 Jy' in out.out and 'install length' in out.out


def test_hold_target_with_three_angles_keeps_the_antennas():
    from insar_metrology.budget.sweep import with_install_angles

    cfg = DualSideConfig()
    c0, c1 = Chain(cfg), Chain(with_install_angles(cfg, (12.0, -7.0, 25.0), 'target'))
    for i in (1, 2):
        assert np.allclose(c1.t_oa_o_m[i], c0.t_oa_o_m[i], atol=1e-9)
    c2 = Chain(with_install_angles(cfg, (None, 5.0, None), 'chain', (2,)))
    assert c2.config.side2.s_b.angles_xyz_deg == (cfg.side2.s_b.angles_xyz_deg[0], 5.0,
                                                 cfg.side2.s_b.angles_xyz_deg[2])
    assert c2.config.side1 == cfg.side1
