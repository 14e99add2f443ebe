"""
The one filter driver (core/driver.py): the batched simulation and the single-run estimator the
node runs are the same filter where it matters, each regime made to happen (and checked to have
happened): covariance ceilings that bind, the lock-out guard firing (widen and re-init), masks
(markers out of view, whole frames lost), the EKF, sensor gaps (multi-step predictions); and the
single-run joint update of a measurement set equals the two sequential updates.
"""

from pathlib import Path

import numpy as np
import pytest

from insar_metrology.core.config import load_scenario
from insar_metrology.core.configtools import replace_path
from insar_metrology.core.driver import FilterDriver, variance_ceilings
from insar_metrology.core.estimator import BaselineEstimator, FilterModel
from insar_metrology.core.simulation import simulate

CONFIG = Path(__file__).resolve().parents[2] / 'config'
TOL = 1e-12                                  # relative: batched = single to rounding

_TIGHT_GATE = {'filter.gate_probability': 0.5, 'filter.lockout_count': 2}
_NARROW_FOV = {'camera.fov_half_angle_rad': 0.00846}     # markers 1, 2 swap in and out of view
_SRTM_CEILING = {'initial.bias_pos_var_m2': 1e-10, 'filter.max_position_var_m2': 1e-10}

CASES = {
    'kf-ceilings': ('paper_a', {'filter.max_position_var_m2': 1e-6}),
    'kf-widen': ('paper_a', {'filter.max_position_var_m2': 1e-6, **_TIGHT_GATE}),
    'kf-reinit': ('paper_a', {'filter.max_position_var_m2': 1e-6, **_TIGHT_GATE,
                              'filter.lockout_action': 'reinit'}),
    'kf-gaps': ('paper_a', {'filter.max_position_var_m2': 1e-6, 'camera.rate_hz': 10.0,
                            'laser.rate_hz': 20.0 / 3.0, **_TIGHT_GATE}),
    'ekf-masks': ('srtm', {**_NARROW_FOV, **_SRTM_CEILING, **_TIGHT_GATE}),
    'ekf-masks-reinit': ('srtm', {**_NARROW_FOV, **_SRTM_CEILING, **_TIGHT_GATE,
                                  'filter.lockout_action': 'reinit'}),
    'kf-exact-masks': ('srtm', {'filter.kind': 'kf', **_NARROW_FOV, **_SRTM_CEILING, **_TIGHT_GATE}),
}


def _scenario(name: str, overrides: dict):
    cfg = replace_path(load_scenario(CONFIG / f'{name}.yaml'), 'simulation.settle_s', 1.0)
    for key, value in overrides.items():
        cfg = replace_path(cfg, key, value)
    return cfg


def _replay_run0(res, cfg):
    """
    Run 0's raw measurements through the estimator as the node builds it (FusionEngine: the
    scenario's ceilings), one measurement set per stamp; at a stamp without measurements the
    prediction (the node's coasting).  Per step: x, P, accepted and NIS per sensor, and whether
    the sensor's gate was widened by the lock-out guard.
    """
    fm = FilterModel.from_config(cfg)
    est = BaselineEstimator(fm, var_ceiling=variance_ceilings(cfg, fm.P0))
    zc, mc, fc = res.raw_run0['camera']
    zl, _, fl = res.raw_run0['laser']
    K1 = res.steps + 1
    out = {'x': np.zeros((K1, 16)), 'P': np.zeros((K1, 16, 16)), 'widened': {'camera': 0, 'laser': 0},
           'accepted': {s: np.ones(K1, dtype=bool) for s in ('camera', 'laser')},
           'nis': np.zeros(K1), 'accepted_widened': 0, 'accepted_beyond_gate': 0}
    out['P'][0] = est.P
    for k in range(1, K1):
        t = res.t[k]
        camera = (np.where(mc[k], zc[k], np.nan).reshape(3, 2), mc[k, ::2]) if fc[k] else None
        widened = {s: est.guard.locked_out(s) and cfg.filter.lockout_action == 'widen' for s in ('camera', 'laser')}
        results = est.update_set(t, camera, zl[k] if fl[k] else None)
        for s, r in results.items():
            out['accepted'][s][k] = r.accepted
            out['nis'][k] += r.nis
            out['widened'][s] += widened[s]
            out['accepted_widened'] += widened[s] and r.accepted
            # let in by the widened gate only: beyond the normal gate of its dimension
            out['accepted_beyond_gate'] += bool(widened[s] and r.accepted and fm.gate is not None
                                                and r.nis > fm.gate.threshold(r.dim))
        if results:
            out['x'][k], out['P'][k] = est.x, est.P
        else:
            X, Pg = est.predicted(t)
            out['x'][k], out['P'][k] = X[0], Pg[0]
    return out, est


@pytest.mark.parametrize('case', sorted(CASES))
def test_simulation_equals_the_node_estimator_where_the_guards_act(case):
    name, overrides = CASES[case]
    cfg = _scenario(name, overrides)
    res = simulate(cfg, runs=6, seed=11, duration_s=10.0, keep_runs=1)
    single, est = _replay_run0(res, cfg)
    # the same filter: estimates, covariances, gate decisions and NIS at every step
    for k in range(res.steps + 1):
        x, P = res.x_filt[k, 0], res.kept_P[k, 0]
        assert np.abs(single['x'][k] - x).max() <= TOL * np.abs(res.x_filt[:, 0]).max(), k
        assert np.abs(single['P'][k] - P).max() <= TOL * np.abs(P).max(), k
    for s in ('camera', 'laser'):
        np.testing.assert_array_equal(single['accepted'][s], res.accepted[s][:, 0])
    np.testing.assert_allclose(single['nis'], res.nis[:, 0], rtol=1e-9, atol=1e-12)
    # ... and the regime of the case did happen, on both sides
    ceiling = variance_ceilings(cfg, res.fm.P0)
    capped = np.isclose(np.diagonal(res.kept_P_pred[1:, 0], axis1=1, axis2=2), ceiling, rtol=1e-12, atol=0)
    assert est.ceiling_hits > 0 and capped.any()
    assert np.all(np.diagonal(res.kept_P_pred[:, 0], axis1=1, axis2=2) <= ceiling * (1 + 1e-12))
    if 'filter.gate_probability' in overrides:           # the lock-out guard acted
        assert sum(est.rejections.values()) > 0
        if cfg.filter.lockout_action == 'reinit':
            assert est.reinits > 0
        else:
            assert single['accepted_beyond_gate'] > 0     # the widened gate let in what the normal one refuses
    mc, fc = res.raw_run0['camera'][1], res.raw_run0['camera'][2]
    if 'masks' in case:                                   # markers out of view in some frames
        assert cfg.simulation.measurement_model == 'exact'
        assert ((~mc[fc]).any(axis=1) & mc[fc].any(axis=1)).any()
    if case == 'kf-gaps':
        fl = res.raw_run0['laser'][2]
        assert (~(fc | fl))[1:].any() and (fc ^ fl).any()      # steps with nothing and with one sensor
    assert (cfg.filter.kind == 'ekf') == case.startswith('ekf')


def _streams(fm: FilterModel, runs: int, steps: int, seed: int):
    """
    Measurement sets around the nominal geometry for ``runs`` runs: R's noise, markers dropped at
    random (a whole frame now and then), the laser every other step, and in each run a burst of
    camera outliers (100 sigma) long enough for the lock-out guard to act.
    """
    rng = np.random.default_rng(seed)
    sig = np.sqrt(np.diag(fm.R))
    z = fm.meas.z0 + sig * rng.standard_normal((steps + 1, runs, 9))
    for i in range(runs):
        z[30 + 3 * i:38 + 3 * i, i, :6] += 100.0 * sig[:6]
    visible = rng.random((steps + 1, runs, 3)) > 0.15
    visible[rng.random((steps + 1, runs)) < 0.05] = False
    return z, visible


@pytest.mark.parametrize('action', ['widen', 'reinit'])
@pytest.mark.parametrize('name, kind, shared', [('paper_a', 'kf', True), ('paper_a', 'kf', False),
                                                ('srtm', 'ekf', False)])
def test_driver_over_runs_equals_one_estimator_per_run(name, kind, shared, action):
    """Outliers, masks and gaps: B runs in one driver = B single-run estimators, at every step."""
    cfg = _scenario(name, {'filter.kind': kind, 'filter.lockout_action': action, 'filter.lockout_count': 3,
                           'filter.max_position_var_m2': 1e-6 if name == 'paper_a' else 1e-10,
                           'initial.bias_pos_var_m2': 1e-11 if name == 'paper_a' else 1e-10})
    fm = FilterModel.from_config(cfg)
    ceiling = variance_ceilings(cfg, fm.P0)
    B, K, dt = 5, 80, cfg.simulation.dt_s
    drv = FilterDriver(fm, runs=B, var_ceiling=ceiling, shared_covariance=shared)
    singles = [BaselineEstimator(fm, var_ceiling=ceiling) for _ in range(B)]
    z, visible = _streams(fm, B, K, seed=7)
    for k in range(1, K + 1):
        mask = np.repeat(visible[k], 2, axis=1)
        parts = [('camera', np.where(mask, z[k, :, :6], np.nan), mask)]
        if k % 2 == 0:
            parts.append(('laser', z[k, :, 6:], None))
        res = drv.fuse(k * dt, parts)
        for i, est in enumerate(singles):
            one = est.update_set(k * dt, (z[k, i, :6].reshape(3, 2), visible[k, i]), z[k, i, 6:] if k % 2 == 0 else None)
            for (s, _, _), r in zip(parts, res):
                assert one[s].accepted == r.accepted[i] and one[s].dim == r.dim[i], (k, i, s)
                assert one[s].nis == pytest.approx(r.nis[i], rel=1e-9, abs=1e-12)
            assert np.abs(est.x - drv.X[i]).max() <= TOL * max(np.abs(drv.X).max(), 1e-30), (k, i)
            P = drv.Pg[drv.gid[i]]
            assert np.abs(est.P - P).max() <= TOL * np.abs(P).max(), (k, i)
    assert drv.rejections == {s: sum(e.rejections[s] for e in singles) for s in ('camera', 'laser')}
    assert drv.reinits == sum(e.reinits for e in singles) and (drv.reinits > 0) == (action == 'reinit')
    assert drv.ceiling_hits > 0 and all(e.ceiling_hits > 0 for e in singles)
    assert sum(e.rejections['camera'] for e in singles) >= 3 * B      # every burst locked its run out
    if shared:
        assert not drv.shared                                            # the masks split the groups


def _set_and_calls(cfg, z, visible, steps):
    fm = FilterModel.from_config(cfg)
    one, two = (BaselineEstimator(fm, var_ceiling=variance_ceilings(cfg, fm.P0)) for _ in range(2))
    dt = cfg.simulation.dt_s
    for k in range(1, steps + 1):
        xy, v = z[k, :6].reshape(3, 2), z[k, 6:]
        joint = one.update_set(k * dt, (xy, visible[k]), v)
        seq = {'camera': two.update_camera(k * dt, xy, visible[k]), 'laser': two.update_laser(k * dt, v)}
        for s in ('camera', 'laser'):
            assert joint[s].accepted == seq[s].accepted and joint[s].dim == seq[s].dim, (k, s)
            assert joint[s].nis == pytest.approx(seq[s].nis, rel=1e-9, abs=1e-12), (k, s)
        assert np.abs(one.x - two.x).max() <= TOL * max(np.abs(two.x).max(), 1e-30), k
        assert np.abs(one.P - two.P).max() <= TOL * np.abs(two.P).max(), k
    assert (one.updates, one.rejections, one.reinits) == (two.updates, two.rejections, two.reinits)
    return two


@pytest.mark.parametrize('action', ['widen', 'reinit'])
def test_one_measurement_set_equals_camera_then_laser(action):
    """The joint update (fixed H) and its fall-backs when one sensor is gated out."""
    cfg = _scenario('paper_a', {'filter.lockout_action': action, 'filter.lockout_count': 3})
    fm = FilterModel.from_config(cfg)
    z, visible = _streams(fm, 1, 120, seed=5)
    z, visible = z[:, 0], visible[:, 0]
    sig = np.sqrt(np.diag(fm.R))
    z[60:64, 6:] += 100.0 * sig[6:]                   # laser alone rejected (camera accepted)
    z[80, :6] += 100.0 * sig[:6]                      # camera alone rejected (laser from the prior)
    est = _set_and_calls(cfg, z, visible, 120)
    assert est.rejections['laser'] >= 4 and est.rejections['camera'] >= 5
    assert (est.reinits > 0) == (action == 'reinit')
