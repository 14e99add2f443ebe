"""Paper A's unit reading by search (insar_metrology.offline.reading, issue #12 item 1)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from insar_metrology.offline import reading as rd
from insar_metrology.core import kalman
from insar_metrology.core.config import load_scenario
from insar_metrology.core.configtools import ConfigError
from insar_metrology.core.estimator import FilterModel
from insar_metrology.core.frames import ARCSEC

ROOT = Path(__file__).resolve().parents[2]
BASE = load_scenario(ROOT / 'config' / 'paper_a.yaml')


@pytest.fixture(scope='module')
def table():
    """The whole family's table (about 10 s)."""
    return rd.score_family(BASE, top=15)


def _reading(**kw) -> rd.Reading:
    return dataclasses.replace(rd.TODAY, **kw)


# ---------------------------------------------------------------------------------------------
# the family and its unit conversions
# ---------------------------------------------------------------------------------------------
def test_family_size_is_the_declared_product():
    fam = rd.family()
    assert rd.FAMILY_SIZE == 3 ** 7 * 2 * 5 * 5 == 109350
    assert len(fam) == len(set(fam)) == rd.FAMILY_SIZE
    assert rd.TODAY in set(fam)


def test_unit_conversions_by_hand():
    v = _reading(thr_pos='mm', thr_att='arcsec', rho_modal='milli', p0_pos='um', p0_att='mrad',
                 p0_modal='micro', laser='um', image='mm', focal_m=0.2).si_values()
    assert v['mast.thermal_var'][:3] == pytest.approx((1e-12,) * 3, rel=1e-12)     # 1e-6 mm^2
    assert v['mast.thermal_var'][3:] == pytest.approx((1e-4 * (math.pi / 648000) ** 2,) * 3, rel=1e-12)
    assert v['mast.modal_var'] == pytest.approx((0.0, 1e-10) * 5, rel=1e-12)     # 1e-4 (mm/s)^2
    assert v['initial.bias_pos_var_m2'] == pytest.approx(1e-17, rel=1e-12)       # 1e-5 um^2
    assert v['initial.bias_att_var_rad2'] == pytest.approx(1e-10, rel=1e-12)     # 1e-4 mrad^2
    assert v['initial.modal_var'] == pytest.approx(1e-16, rel=1e-12)
    assert v['laser.sigma_m'] == pytest.approx(1e-9, rel=1e-12)                  # sqrt(1e-6) um
    assert v['camera.centroid_sigma_m'] == pytest.approx(1e-6, rel=1e-12)        # sqrt(1e-6) mm
    assert v['camera.focal_length_m'] == 0.2
    assert _reading(image='px').centroid_sigma_m() == pytest.approx(1e-3 * 10e-6, rel=1e-12)
    # focal-length units: sigma_c = 1e-3 f, so sigma_c / f does not depend on f
    for f in rd.FOCAL_LENGTHS_M:
        assert _reading(image='f', focal_m=f).centroid_sigma_m() / f == pytest.approx(1e-3, rel=1e-12)


def test_per_second_is_a_spectral_density():
    """Per second: Q of one 0.05 s step is the printed value * dt for the bias random walk."""
    step = FilterModel.from_config(_reading(q_basis='step').to_config(BASE)).discretise(0.05)[1]
    sec = FilterModel.from_config(_reading(q_basis='second').to_config(BASE)).discretise(0.05)[1]
    assert np.diag(step)[:6] == pytest.approx([1e-6] * 3 + [1e-4] * 3, rel=1e-12)
    assert np.diag(sec)[:6] == pytest.approx([1e-6 * 0.05] * 3 + [1e-4 * 0.05] * 3, rel=1e-12)
    # modal rate: the exact discretisation of white noise, ~ value * dt to first order
    assert sec[7, 7] == pytest.approx(1e-4 * 0.05, rel=0.1)
    assert sec[6, 6] > 0.0 == step[6, 6]


def test_today_is_the_hand_chosen_reading_of_the_readme():
    """README's reading: SI per step, camera 1e-6 mm^2 with f = 0.5 m, laser 1e-6 m^2."""
    v = rd.TODAY.si_values()
    assert v['mast.noise_spec'] == 'per_step'
    assert v['camera.centroid_sigma_m'] == pytest.approx(1e-6) and v['camera.focal_length_m'] == 0.5
    assert v['laser.sigma_m'] == pytest.approx(1e-3)
    assert v['mast.thermal_var'] == pytest.approx((1e-6,) * 3 + (1e-4,) * 3)


def test_bad_option_names_the_group():
    with pytest.raises(ConfigError, match=r'reading\.image: .inch. is not one of'):
        _reading(image='inch')
    with pytest.raises(ConfigError, match=r'reading\.focal_m'):
        _reading(focal_m=0.3)
    with pytest.raises(ConfigError, match='target reading'):
        rd.figures(np.ones(6), 'median')


# ---------------------------------------------------------------------------------------------
# covariance recursion
# ---------------------------------------------------------------------------------------------
def _system(r: rd.Reading):
    cfg = r.to_config(BASE)
    fm = FilterModel.from_config(cfg)
    Phi, Q = fm.discretise(cfg.simulation.dt_s)
    return Phi, Q, fm.meas.H0, fm.R, fm.P0, fm.mast.T


def test_riccati_history_is_the_filter_recursion_and_reaches_the_dare():
    r = rd.TODAY
    Phi, Q, H, R, P0, T = _system(r)
    sig, P_end = rd.riccati_history(Phi[None], Q[None], H[None], R[None], P0[None], 2000, T)
    # the same steps by hand: prior = Phi P Phi^T + Q, then the Joseph update (kalman.riccati_step)
    P = P0
    for _ in range(2000):
        P_prior = Phi @ P @ Phi.T + Q
        P = kalman._posterior_cov(P_prior, H, R)
    np.testing.assert_allclose(P_end[0], P, rtol=1e-9, atol=1e-9 * np.abs(P).max())
    # steady state: scipy's DARE (kalman.steady_state_covariance)
    ss = kalman.steady_state_covariance(Phi, Q, H, R)
    assert ss.method == 'dare'
    np.testing.assert_allclose(sig[-1, 0], np.sqrt(np.diag(T @ ss.P_post @ T.T)), rtol=1e-6)


@pytest.mark.parametrize('kw', [dict(), dict(thr_att='arcsec', rho_modal='micro'),
                                dict(thr_pos='mm', q_basis='second', image='f', focal_m=0.1),
                                dict(p0_att='rad', thr_att='arcsec', laser='mm', image='um')])
def test_doubling_screen_equals_the_recursion(kw):
    r = _reading(**kw)
    Phi, Q, H, R, P0, T = _system(r)
    steps = 300
    sig, P_end = rd.riccati_history(Phi[None], Q[None], H[None], R[None], P0[None], steps, T)
    power = rd.riccati_power(Phi[None], Q[None], H[None], R[None], steps - 1)
    P1 = Phi @ P0 @ Phi.T + Q
    Pk = rd._apply(power, P1[None])[0]
    post = kalman._posterior_cov(Pk, H, R)
    np.testing.assert_allclose(np.sqrt(np.diag(T @ post @ T.T)), sig[-1, 0], rtol=1e-6)


def test_decrease_rule():
    dt = 0.05
    t = np.arange(1, 2001) * dt
    assert not rd.decrease_visible(np.full(2000, 0.2), dt)['visible']                  # flat
    drop = np.where(t < 0.2, 1.0, 0.2)                                                 # 3-step drop
    d = rd.decrease_visible(drop, dt)
    assert d['ratio'] == pytest.approx(5.0) and d['settle_s'] < 1.0 and not d['visible']
    slow = 0.2 * (1 + 4 * np.exp(-t / 5.0))                                            # tau = 5 s
    d = rd.decrease_visible(slow, dt)
    assert d['visible'] and 5.0 <= d['settle_s'] <= 80.0
    never = 0.2 * (1 + 4 * np.exp(-t / 60.0))                                          # not settled
    assert not rd.decrease_visible(never, dt)['visible']


# ---------------------------------------------------------------------------------------------
# the table
# ---------------------------------------------------------------------------------------------
def test_table_is_exhaustive_and_ranked(table):
    assert table['family_size'] == table['declared_size'] == rd.FAMILY_SIZE
    assert table['screen_check'] < 1e-6
    rows = table['rows']
    keys = [rd._rank_key(r, rd.PRIMARY) for r in rows]
    assert keys == sorted(keys)
    today = [r for r in rows if r['today']]
    assert len(today) == 1
    # today's reading: the README's figures at 1 sigma (0.24 mm x, ~80 arcsec attitude)
    assert today[0]['1sigma-max']['x_mm'] == pytest.approx(0.237, rel=0.02)
    assert today[0]['1sigma-max']['mu_arcsec'] > 50


def test_the_verdict_no_reading_meets_all_four_results(table):
    """The measured verdict (docs/reproduction.md): the figures fit, Fig. 4's decrease does not."""
    rows = table['rows']
    best = rows[0]
    f = best[rd.PRIMARY]
    assert max(abs(math.log(f[k] / table['paper'][k])) for k in table['paper']) <= math.log(1.5)
    assert not best['decrease']['visible'] and not best['match']
    # no recomputed reading matches under any target reading; the recomputed set holds every
    # reading that can (screen within the factor and the decrease ratio possible)
    for t in rd.TARGET_READINGS:
        assert table['alternatives'][t]['matches'] == 0
        assert not any(r[t]['match'] for r in rows)
    # the count of readings whose figures are within the factor is over the whole family
    assert table['alternatives'][rd.PRIMARY]['figures_within'] >= sum(
        r[rd.PRIMARY]['score'] <= math.log(1.5) for r in rows)
    assert best['score'] == pytest.approx(min(r['score'] for r in rows), abs=1e-6)   # ties: 6 digits


def test_a_reading_that_hits_the_targets_matches(table, monkeypatch):
    """Negative control of the verdict: with the paper's targets moved onto a reading whose Fig. 4
    decreases, the same scoring finds that reading and calls it a match."""
    alt = table['alternatives'][rd.PRIMARY]['best_with_decrease']
    monkeypatch.setattr(rd, 'PAPER_TARGETS', {k: alt[k] for k in ('x_mm', 'length_mm', 'mu_arcsec')})
    res = rd.score_family(BASE, readings=[rd.Reading(**alt['units']), rd.TODAY], top=2, extra=())
    top = res['rows'][0]
    assert top['units'] == alt['units'] and top['match'] and top['score'] < 1e-9
    assert res['alternatives'][rd.PRIMARY]['matches'] == 1


def _assert_file_is(path, reading: rd.Reading, row: dict) -> None:
    cfg = load_scenario(path)
    want = reading.to_config(BASE)
    for key in reading.si_values():
        section, field = key.split('.')
        got, exp = getattr(getattr(cfg, section), field), getattr(getattr(want, section), field)
        if isinstance(exp, str):
            assert got == exp, key
        else:
            np.testing.assert_allclose(got, exp, rtol=1e-12, err_msg=key)
    text = path.read_text()
    assert f"x {row[rd.PRIMARY]['x_mm']:.3g} mm" in text
    assert f"Rank {row['family_rank']} of {rd.FAMILY_SIZE}" in text


def test_scenario_file_is_the_rank_1_reading(table):
    """config/paper_a.yaml is the reading the search ranks first (issue #12: "becomes the best reading")."""
    row = table['rows'][0]
    _assert_file_is(ROOT / 'config' / 'paper_a.yaml', rd.Reading(**row['units']), row)
    assert load_scenario(ROOT / 'config' / 'paper_a.yaml').name == 'paper_a'


def test_decreasing_file_is_the_best_reading_with_the_decrease(table):
    """config/paper_a_decreasing.yaml: the best-scoring reading whose Fig. 4 x error visibly decreases."""
    alt = table['alternatives'][rd.PRIMARY]['best_with_decrease']
    row = next(r for r in table['rows'] if r['units'] == alt['units'])
    assert row['decrease']['visible'] and not table['rows'][0]['decrease']['visible']
    assert all(r['score'] >= row['score'] - 1e-9 for r in table['rows'] if r['decrease']['visible'])
    _assert_file_is(ROOT / 'config' / 'paper_a_decreasing.yaml', rd.Reading(**alt['units']), row)


def test_monte_carlo_agrees_with_the_recursion(table):
    """MC RMS / filter sigma of the best reading inside a chi^2 band of the independent runs."""
    best = rd.Reading(**table['rows'][0]['units'])
    runs = 20
    mc = rd.monte_carlo(best, BASE, runs=runs, seed=7)
    # time-averaging within a run only narrows the spread: runs are the independent samples
    lo, hi = (stats.chi2.ppf(p, runs) / runs for p in (0.0005, 0.9995))
    for ratio in mc['ratio']:
        assert lo <= ratio ** 2 <= hi
    # and the filter sigma over the settled steps is the table's 1 sigma at t = 100 s
    sig6 = np.r_[table['rows'][0]['sigma_dm_mm'], table['rows'][0]['sigma_mu_arcsec']]
    np.testing.assert_allclose(mc['sigma_mm_arcsec'], sig6, rtol=0.05)


def test_cli_prints_the_table_and_writes_the_file(table, monkeypatch, tmp_path, capsys):
    from insar_metrology import cli

    monkeypatch.setattr(rd, 'score_family', lambda *a, **k: table)
    out = tmp_path / 'best.yaml'
    assert cli.main(['study', 'reading', '--top', '3', '--runs', '0', '--write', str(out)]) == 0
    text = capsys.readouterr().out
    assert 'rank' in text and 'hand-chosen (config/paper_a.yaml' in text and str(out) in text
    assert load_scenario(out).name == 'paper_a'
    assert cli.main(['study', 'reading', '--top', '0']) == 2
    assert '--top' in capsys.readouterr().err
