"""
Issue #7, numerics (cases 6-9): the filter core (``core/kalman.py``, ``BaselineEstimator``,
``FusionEngine``) on paper A's matrices, and the node's output integrity check with a corrupted
state injected into a running ``EstimatorNode``.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

from insar_metrology.core import kalman
from insar_metrology.core.estimator import BaselineEstimator, FilterModel
from insar_metrology.core.fusion import FusionEngine, positive_definite, variance_ceilings
from robust_harness import scenario, trajectory

KF_CYCLES = int(float(os.environ.get('ROBUSTNESS_KF_CYCLES', '1e6')))


def _spd(P: np.ndarray) -> tuple[float, float]:
    """``(relative asymmetry, smallest eigenvalue)`` of P."""
    asym = float(np.abs(P - P.T).max() / np.abs(P).max())
    return asym, float(np.linalg.eigvalsh(kalman.symmetrise(P))[0])


def _feed(est: BaselineEstimator, traj, ks, dt: float) -> None:
    for k in ks:
        est.update_camera(k * dt, traj.zc[k].reshape(3, 2), np.ones(3, bool))
        est.update_laser(k * dt, traj.zl[k])


# ------------------------------------------------------------------------------ case 6
def test_large_prior_then_very_precise_measurement_keeps_P_spd():
    """Case 6: P0 = 1e2 m^2 (position) with a laser of 1 um and a camera of 1 nm: P stays SPD."""
    cfg = scenario({'initial.bias_pos_var_m2': 1e2, 'initial.bias_att_var_rad2': 1.0,
                    'initial.modal_var': 1e2, 'laser.sigma_m': 1e-6, 'camera.centroid_sigma_m': 1e-9})
    fm = FilterModel.from_config(cfg)
    traj = trajectory(cfg, 50, seed=606)
    est = BaselineEstimator(fm)
    est.update_laser(0.0, traj.zl[1])                 # 1e2 m^2 -> ~1e-12 m^2 in one update
    asym, lam = _spd(est.P)
    assert np.all(np.isfinite(est.P)) and asym <= 1e-12 and lam > 0.0, (asym, lam)
    H = fm.meas.H0[6:]
    assert np.all(np.diag(H @ est.P @ H.T) < 10 * fm.R[6, 6])   # the laser's directions absorbed it
    _feed(est, traj, range(1, 50), cfg.simulation.dt_s)
    asym, lam = _spd(est.P)
    assert np.all(np.isfinite(est.P)) and asym <= 1e-12 and lam > 0.0, (asym, lam)


# ------------------------------------------------------------------------------ case 7
@pytest.mark.slow
def test_a_million_cycles_keep_P_symmetric_and_definite():
    """
    Case 7: ``KF_CYCLES`` (1e6) predict/update cycles of ``kalman.predict`` / ``kalman.update`` on
    paper A's Phi, Q, H, R, every cycle a camera + laser update with a seeded random set of
    missing rows (markers out of view, laser dropouts: P never settles to one fixed point).
    Symmetry (relative 1e-12) and the smallest eigenvalue are checked every 1000 cycles.
    """
    cfg = scenario()
    fm = FilterModel.from_config(cfg)
    Phi, Q = fm.discretise(cfg.simulation.dt_s)
    H = np.vstack([fm.meas.H0])
    R = fm.R
    rng = np.random.default_rng(707)
    n_pat = 4096
    masks = np.ones((n_pat, 9), bool)
    drop_marker = rng.random((n_pat, 3)) < 0.1
    masks[:, :6] = ~np.repeat(drop_marker, 2, axis=1)
    masks[:, 6:] = (rng.random(n_pat) >= 0.1)[:, None]
    Z = rng.normal(0.0, 1.0, (n_pat, 9)) * np.sqrt(np.diag(R))
    x, P = np.zeros(16), fm.P0.copy()
    worst_asym, min_eig, max_var = 0.0, math.inf, 0.0
    t0 = time.perf_counter()
    for k in range(KF_CYCLES):
        x, P = kalman.predict(x, P, Phi, Q)
        i = k % n_pat
        res = kalman.update(x, P, Z[i], H, R, mask=masks[i])
        x, P = res.x, res.P
        if k % 1000 == 999:
            asym, lam = _spd(P)
            worst_asym, min_eig = max(worst_asym, asym), min(min_eig, lam)
            max_var = max(max_var, float(np.diag(P).max()))
            assert asym <= 1e-12 and lam > 0.0 and np.all(np.isfinite(P)), (k, asym, lam)
    wall = time.perf_counter() - t0
    print(f'\n[case 7] {KF_CYCLES} cycles in {wall:.1f} s ({wall / KF_CYCLES * 1e6:.1f} us/cycle): '
          f'max asymmetry {worst_asym:.2e}, min eigenvalue {min_eig:.3e}, max variance {max_var:.3e}')
    assert np.all(np.isfinite(x))


# ------------------------------------------------------------------------------ case 8
def test_dt_zero_tiny_and_huge_stay_finite_and_under_the_ceilings():
    """Case 8: dt = 0, 1e-9 s and 1e4 s (a restart after a long outage), BaselineEstimator as FusionEngine builds it."""
    cfg = scenario()
    fm = FilterModel.from_config(cfg)
    ceiling = variance_ceilings(cfg, fm.P0)
    assert ceiling[3] == cfg.filter.max_attitude_var_rad2 == 1.0
    traj = trajectory(cfg, 300, seed=808)
    dt = cfg.simulation.dt_s
    est = BaselineEstimator(fm, var_ceiling=ceiling)
    _feed(est, traj, range(1, 200), dt)
    t = est.t
    for step in (0.0, 1e-9, 1e4):
        t += step
        res = est.update_laser(t, traj.zl[200])
        assert np.all(np.isfinite(est.x)) and np.all(np.isfinite(est.P)), step
        asym, lam = _spd(est.P)
        assert asym <= 1e-12 and lam > 0.0, (step, asym, lam)
        assert positive_definite(est.output().error_cov), step
        assert np.all(np.diag(est.P) <= ceiling * (1 + 1e-12)), step
        assert math.isfinite(res.nis)
    # the 1e4 s outage hit the attitude ceiling (paper A: 1e-4 rad^2 per step would give 20 rad^2)
    assert est.ceiling_hits >= 1
    Phi, Q = est.transition(1e4)              # 2e5 nominal steps, composed
    assert Q[3, 3] == pytest.approx(20.0)
    assert np.linalg.eigvalsh(Q)[0] > 0.0       # the modal amplitudes got their rates' noise
    out = est.output()
    assert np.all(np.isfinite(out.error_cov)) and math.isfinite(out.sigma_angle_rad)
    # and it re-converges on the next measurements
    _feed_after = [est.update_camera(t + i * dt, traj.zc[201 + i].reshape(3, 2), np.ones(3, bool))
                   for i in range(1, 40)]
    assert all(r.accepted for r in _feed_after[5:])
    assert est.P[3, 3] < 1e-3


def test_the_ceiling_keeps_P_spd_and_its_correlations():
    cfg = scenario({'filter.max_attitude_var_rad2': 1e-3, 'filter.max_position_var_m2': 1e-5})
    fm = FilterModel.from_config(cfg)
    est = BaselineEstimator(fm, var_ceiling=variance_ceilings(cfg, fm.P0))
    rng = np.random.default_rng(8)
    A = rng.normal(size=(16, 16))
    P = A @ A.T * 1e-2 + np.eye(16) * 1e-6            # SPD, strongly correlated, over the ceilings
    capped = est.cap(P)
    d0, d1 = np.sqrt(np.diag(P)), np.sqrt(np.diag(capped))
    np.testing.assert_allclose(capped / np.outer(d1, d1), P / np.outer(d0, d0), rtol=1e-12, atol=1e-15)
    assert np.all(np.diag(capped) <= est.var_ceiling * (1 + 1e-12))
    assert _spd(capped)[1] > 0.0 and _spd(capped)[0] <= 1e-12
    untouched = ~(np.diag(P) > est.var_ceiling)
    np.testing.assert_array_equal(np.diag(capped)[untouched], np.diag(P)[untouched])


def test_the_fusion_engine_refuses_a_1ns_step_and_survives_a_1e4_s_gap():
    """Case 8 through the node's loop: 1 ns after a part is an overrun (policy), 1e4 s is fused under the ceilings."""
    from insar_metrology.core.assembler import Overrun

    cfg = scenario()
    eng = FusionEngine(cfg)
    traj = trajectory(cfg, 120, seed=809)
    for k in range(1, 101):
        t = int(traj.t_ns[k])
        for j in range(3):
            eng.add_marker(j, t, traj.zc[k, 2 * j:2 * j + 2], t)
        eng.add_laser(t, traj.zl[k], t)
        eng.release(t)
    t = int(traj.t_ns[101])
    eng.add_laser(t, traj.zl[101], t)
    with pytest.raises(Overrun, match='faster than the configured rate'):
        eng.add_laser(t + 1, traj.zl[101], t)                                   # dt = 1 ns
    t_far = t + 10**13                                                          # 1e4 s later
    coast = eng.coast(t_far)
    assert coast.output is not None and not coast.safe_reason
    assert positive_definite(coast.output.error_cov)
    assert np.all(np.diag(coast.output.error_cov) <= 10.0)      # T P T^T of ceilings of 1 each
    for j in range(3):
        eng.add_marker(j, t_far, traj.zc[102, 2 * j:2 * j + 2], t_far)
    eng.add_laser(t_far, traj.zl[102], t_far)
    events = eng.release(t_far, flush=True)
    assert all(e.output is not None and np.all(np.isfinite(e.output.error_cov)) for e in events)
    assert np.all(np.diag(eng.est.P) <= eng.var_ceiling * (1 + 1e-12))
    assert eng.safe_entries == 0 and eng.est.ceiling_hits >= 1


# ------------------------------------------------------------------------------ case 9
def _converged_engine(seed: int):
    cfg = scenario()
    eng = FusionEngine(cfg)
    traj = trajectory(cfg, 200, seed=seed)
    for k in range(1, 41):
        t = int(traj.t_ns[k])
        for j in range(3):
            eng.add_marker(j, t, traj.zc[k, 2 * j:2 * j + 2], t)
        eng.add_laser(t, traj.zl[k], t)
        eng.release(t)
    return eng, traj


def _fuse(eng, traj, k):
    t = int(traj.t_ns[k])
    for j in range(3):
        eng.add_marker(j, t, traj.zc[k, 2 * j:2 * j + 2], t)
    eng.add_laser(t, traj.zl[k], t)
    return eng.release(t)


@pytest.mark.parametrize('corrupt', ['x_nan', 'P_nan', 'P_indefinite', 'x_inf'])
def test_a_corrupt_state_is_never_output_and_the_filter_reinitialises(corrupt):
    """Case 9 in the core: the output integrity check of FusionEngine (the node's and replay's loop)."""
    eng, traj = _converged_engine(seed=909)
    if corrupt == 'x_nan':
        eng.est.x[3] = math.nan
    elif corrupt == 'x_inf':
        eng.est.x[0] = math.inf
    elif corrupt == 'P_nan':
        eng.est.P[5, 7] = eng.est.P[7, 5] = math.nan
    else:
        eng.est.P[:6, :6] -= 10.0 * np.eye(6)
    [ev] = _fuse(eng, traj, 41)
    assert ev.output is None and ev.safe_reason, ev
    assert eng.safe_entries == 1 and not eng.initialised
    assert eng.coast(int(traj.t_ns[41]) + 10**9) is None         # nothing coasts from a corrupt state
    # re-initialised from the next valid measurements: a new origin, P0, then converging again
    [ev] = _fuse(eng, traj, 42)
    assert ev.output is not None and not ev.safe_reason and eng.initialised
    assert np.all(np.isfinite(ev.output.error_cov)) and eng.origin_ns == int(traj.t_ns[41])
    for k in range(43, 80):
        [ev] = _fuse(eng, traj, k)
        assert ev.output is not None
    assert eng.safe_entries == 1


@pytest.mark.ros
def test_the_node_never_publishes_a_corrupt_output_and_reports_safe(rig):
    """Case 9 on a running EstimatorNode: corrupt P, nothing bad published, SAFE in diagnostics, back to OK."""
    r = rig()
    traj = trajectory(r.cfg, 120, seed=910)
    r.run(traj, range(1, 30))
    published = r.est.published
    r.est.est.P[2, 2] = math.nan
    r.run(traj, range(30, 31))
    r.spin_until(lambda: any(d['state'] == 'SAFE' for d in r.diagnostics), 5.0)
    assert r.est.published == published                          # the corrupt output was withheld
    # re-initialised at the next set from P0; paper A's truth has walked beyond P0 by then, so
    # the gate refuses the first ~9 sets until the lock-out guard widens it (~0.5 s)
    r.run(traj, range(31, 60))
    r.spin_until(lambda: len(r.baseline) >= r.est.published and r.last_state() == 'OK', 5.0)
    assert r.est.published >= published + 15
    assert r.all_finite() and len(r.baseline) == r.est.published
    states = r.states_seen()
    assert 'SAFE' in states and states[-1] == 'OK', states
    safe = next(d for d in r.diagnostics if d['state'] == 'SAFE')
    assert safe['safe_entries'] == '1'
    assert r.values()['callback_errors'] == 0 and r.est.state == 'OK'
