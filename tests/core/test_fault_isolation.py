"""
Fault detection and isolation in the estimator's fusion loop (FusionEngine: what the node and
replay run), on seeded simulated runs with a bias injected on one sensor component from 10 s to
20 s (offline/faults.py ``fault_run``): flagged, the sensor excluded (none of its data fused while
flagged, so the lock-out guard never sees it), the estimate inside its 3 sigma before, during and
after, re-admitted after the recovery window; no flag on clean data.  And paper A's range axis,
where a bias is absorbed as the position random walk in 2-3 samples: the matched test.
"""

from pathlib import Path

import numpy as np
import pytest

from insar_metrology.core.config import load_scenario
from insar_metrology.core import faults
from insar_metrology.core.configtools import replace_path
from insar_metrology.core.fusion import FusionEngine
from insar_metrology.core.health import STATE_DEGRADED, STATE_OK, HealthMonitor
from insar_metrology.core.kalman import riccati_step, steady_state_covariance
from insar_metrology.offline.faults import fault_run

CONFIG = Path(__file__).resolve().parents[2] / 'config'
RECOVERY = 100                                     # filter.fault_recovery_window (default) [samples]


def _cfg(name: str):
    """The scenario as shipped: the fault tests are on by default."""
    cfg = load_scenario(CONFIG / f'{name}.yaml')
    assert cfg.filter.fault_detection
    return cfg


def _check_isolated(r, max_delay: int) -> None:
    assert r.false_flags == 0
    assert r.delay is not None and 0 <= r.delay <= max_delay, (r.delay, r.reasons)
    assert r.reasons and all(x.startswith(f'{r.sensor}: ') for x in r.reasons), r.reasons
    assert r.fused_while_flagged == 0
    # re-admitted after the recovery window of clean samples (the last biased samples that had
    # not raised an alarm yet count too: up to (h + 1.166) / (delta - k) ~ 5 of them at 3 sigma)
    assert r.readmit_k is not None and RECOVERY - 10 <= r.readmit_k - r.end_k + 1 <= RECOVERY + 10, r.readmit_k
    before = r.inside_fraction(0, r.onset_k)
    during, after = r.inside_fraction(r.onset_k, r.end_k), r.inside_fraction(r.end_k, 10**9)
    # every component inside 3 sigma at every step but a few (the clean run's own rate: 1 - 0.997^6)
    assert during >= min(0.97, before - 0.02) and after >= min(0.97, before - 0.02), (before, during, after)


@pytest.mark.parametrize('sensor, axis, size', [(s, a, size) for s, a in (('laser', 0), ('laser', 1), ('laser', 2))
                                                for size in (3.0, 5.0, 10.0)]
                         + [('camera', a, size) for a in (0, 3) for size in (3.0, 10.0)])
def test_srtm_a_bias_on_any_axis_is_flagged_excluded_and_readmitted(sensor, axis, size):
    r = fault_run(_cfg('srtm'), sensor, axis, size, onset_s=10.0, end_s=20.0, duration_s=30.0, seed=2)
    _check_isolated(r, max_delay=15)
    if size == 10.0:                                  # rejected at every sample: the rejection run
        assert r.reasons[0].startswith(f'{sensor}: rejection run: 10 gate rejections in a row')
    if size == 3.0:                                   # inside the gate: the CUSUM
        assert r.reasons[0].startswith(f'{sensor}: cusum ')


@pytest.mark.parametrize('sensor, axis', [('laser', 0), ('laser', 2), ('camera', 0), ('camera', 3)])
@pytest.mark.parametrize('size', [3.0, 10.0])
def test_paper_a_a_bias_on_a_lateral_axis_or_the_camera_is_flagged(sensor, axis, size):
    r = fault_run(_cfg('paper_a'), sensor, axis, size, onset_s=10.0, end_s=20.0, duration_s=30.0, seed=2)
    _check_isolated(r, max_delay=15)


def test_srtm_a_lateral_ramp_is_flagged_and_the_estimate_stays_inside():
    """1 sigma per second on the laser's x: flagged at ~2 sigma, error inside its 3 sigma."""
    r = fault_run(_cfg('srtm'), 'laser', 0, 0.0, ramp=1.0, onset_s=10.0, end_s=20.0, duration_s=30.0, seed=2)
    _check_isolated(r, max_delay=80)


@pytest.mark.parametrize('seed', [0, 2, 3])
def test_paper_a_range_bias_of_3_sigma_is_flagged_by_the_matched_test(seed):
    """
    Paper A's range: the 1 mm-per-step position walk absorbs a laser range bias in 2-3 samples,
    and the component CUSUMs never see it; the matched test does (a persistent 3-sigma bias:
    Siegmund's delay for k_r 0.245, h_r 33.0 at a steady shift of 0.49 per sample is ~140
    samples, here within 200), the laser is excluded, the roll-back takes the absorbed part out,
    and the estimate is inside its 3 sigma after it.  At 10 sigma the gate and the rejection
    run flag it at once, as before.
    """
    r = fault_run(_cfg('paper_a'), 'laser', 1, 3.0, onset_s=10.0, duration_s=30.0, seed=seed)
    assert r.false_flags == 0 and r.fused_while_flagged == 0
    assert r.delay is not None and 20 <= r.delay <= 200, (r.delay, r.reasons)
    assert r.reasons[0].startswith('laser: matched cusum y bias+ (g = '), r.reasons
    assert r.inside_fraction(r.detect_k + 20, r.detect_k + 120) >= 0.95
    r = fault_run(_cfg('paper_a'), 'laser', 1, 10.0, onset_s=10.0, end_s=20.0, duration_s=30.0, seed=2)
    _check_isolated(r, max_delay=10)


def test_paper_a_range_bias_the_gate_rejects_then_absorbs_is_not_blamed_on_the_camera():
    """
    Seed 5, 10 sigma: five gate rejections, then a sample inside the gate is fused and the bias
    absorbed; the camera's CUSUM sees the corrupted range first.  The laser's rejections make it
    not consistent before the camera's onset (the binomial rule), so the camera's alarm is
    unisolated and the laser is flagged (matched test), not the camera excluded.
    """
    r = fault_run(_cfg('paper_a'), 'laser', 1, 10.0, onset_s=10.0, end_s=20.0, duration_s=30.0, seed=5)
    assert r.false_flags == 0 and r.delay is not None and r.delay <= 60, (r.delay, r.reasons)
    assert r.reasons[0].startswith('laser: ') and r.unisolated >= 1
    assert r.inside_fraction(r.end_k, 10**9) >= 0.95


def test_matched_signature_equals_an_augmented_filter_and_the_statistic_is_unit_normal():
    """
    The steady signature of a range bias (faults.matched_signatures, closed form) against two
    independent computations.  (1) The information on a constant bias that appears at sample 0 is
    the sum of ``mu_j^T S^-1 mu_j`` over the filter's mean innovation response ``mu_j`` (the plain
    filter's steady gain, iterated); a filter with the bias as a 17th state (constant, diffuse
    prior) gains the same information, ``1/P_b(N) - 1/P_b(0)``.  (2) The response's increment
    tends to the closed form's ``a_r^2``.  And under no fault the matched statistic (normalised
    by each set's own S) has mean 0 and variance 1, whatever the prior.
    """
    cfg = _cfg('paper_a')
    eng = FusionEngine(cfg)
    m = eng.matched
    assert m is not None and m.names == ('y bias',) and m.sensors == ('laser',)
    Phi, Q = eng.model.discretise(cfg.simulation.dt_s)
    H, R = eng.model.meas.H0, eng.model.R
    G, shift, sigma = faults.matched_signatures(Phi, Q, H, R, eng.model.P0)
    P = steady_state_covariance(Phi, Q, H, R, P0=eng.model.P0).P_prior     # the plain filter's steady prior
    assert np.max(np.abs(riccati_step(P, Phi, Q, H, R) - P)) <= 1e-9 * np.max(np.abs(P))
    S = H @ P @ H.T + R
    Si, K = np.linalg.inv(S), P @ H.T @ np.linalg.inv(S)
    x, unit, info = np.zeros(16), np.eye(9)[7], []
    for _ in range(40000):                                  # (1) the mean response of the plain filter
        mu = unit - H @ Phi @ x
        info.append(mu @ Si @ mu)
        x = Phi @ x + K @ mu
    Pa = np.zeros((17, 17))
    Pa[:16, :16], Pa[16, 16] = P - K @ H @ P, 1e4          # the steady posterior; a diffuse bias
    Fa, Qa, Ha = np.eye(17), np.zeros((17, 17)), np.zeros((9, 17))
    Fa[:16, :16], Qa[:16, :16], Ha[:, :16], Ha[7, 16] = Phi, Q, H, 1.0
    for _ in range(2000):
        Pa = Fa @ Pa @ Fa.T + Qa
        Ka = Pa @ Ha.T @ np.linalg.inv(Ha @ Pa @ Ha.T + R)
        Pa = (np.eye(17) - Ka @ Ha) @ Pa
    assert 1.0 / Pa[16, 16] - 1e-4 == pytest.approx(sum(info[:2000]), rel=1e-6)
    assert info[-1] == pytest.approx((shift[7] / sigma[7]) ** 2, rel=1e-4)     # (2)
    assert m.shift[0] == pytest.approx(shift[7], rel=1e-12)
    rng = np.random.default_rng(11)
    s = []
    for k in range(4000):                                  # clean data, the filter's own model
        Pk = P if k % 2 else 4.0 * P                       # any prior: S_k normalises
        nu = rng.multivariate_normal(np.zeros(9), H @ Pk @ H.T + R)
        s.extend(m.statistics(nu, Pk, H, None))
    s = np.asarray(s)
    assert abs(s.mean()) < 4.0 / np.sqrt(s.size) and abs(s.var() - 1.0) < 4.0 * np.sqrt(2.0 / s.size)


def test_matched_tests_only_where_the_components_miss_the_bias():
    """paper_a: the laser range only; srtm (0.1 mm/sqrt(s) walk): none; fault_matched_sigma 0: none."""
    assert FusionEngine(_cfg('srtm')).matched is None
    assert FusionEngine(replace_path(_cfg('paper_a'), 'filter.fault_matched_sigma', 0.0)).matched is None
    m = FusionEngine(_cfg('paper_a')).matched
    assert m.k[0] == pytest.approx(0.5 * 3.0 * m.shift[0])
    assert faults.siegmund_arl(m.k[0], m.h[0]) == pytest.approx(faults.siegmund_arl(1.0, 8.6), rel=1e-6)


@pytest.mark.parametrize('name', ['paper_a', 'srtm'])
def test_no_flag_on_clean_data_and_detection_off_changes_nothing(name):
    """
    A clean 60 s run: never flagged; and with filter.fault_detection off the same estimates as
    with it on and no bias hypotheses in the covariance (filter.fault_prior 0: the filter's own).
    """
    r = fault_run(_cfg(name), 'laser', 1, 0.0, onset_s=60.0, duration_s=60.0, seed=5)
    assert r.false_flags == 0 and r.detect_k is None and not r.reasons
    own = fault_run(replace_path(_cfg(name), 'filter.fault_prior', 0.0), 'laser', 1, 0.0,
                    onset_s=60.0, duration_s=60.0, seed=5)
    off = fault_run(replace_path(_cfg(name), 'filter.fault_detection', False), 'laser', 1, 0.0,
                    onset_s=60.0, duration_s=60.0, seed=5)
    assert off.nees6 == own.nees6 and off.inside == own.inside
    # the bias hypothesis (paper_a's range test only) in a few clean steps' covariance: a lower NEES there
    changed = [k for k in r.nees6 if r.nees6[k] != own.nees6[k]]
    assert len(changed) <= (0 if name == 'srtm' else 0.05 * len(r.nees6))
    assert all(r.nees6[k] < own.nees6[k] for k in changed)


def test_the_engine_reports_the_fault_and_health_goes_degraded_with_the_reason():
    """The node's path: FusionEvent.faults -> HealthMonitor.faulted -> DEGRADED, then OK again."""
    cfg = _cfg('srtm')
    eng = FusionEngine(cfg)
    health = HealthMonitor(cfg.graph.sensor_timeout_s, cfg.graph.coast_after_s)
    rng = np.random.default_rng(1)
    z0, sig = eng.model.meas.z0, np.sqrt(np.diag(eng.model.R))
    states, reasons = [], []
    for k in range(1, 800):
        t_ns = 10**9 + k * 50_000_000
        z = z0 + sig * rng.standard_normal(9)
        if 200 <= k < 300:
            z[7] += 4.0 * sig[7]                          # the laser's range, 4 noise sigma
        for j in range(3):
            eng.add_marker(j, t_ns, z[2 * j:2 * j + 2], t_ns)
        eng.add_laser(t_ns, z[6:], t_ns)
        for ev in eng.release(t_ns):
            for s in ('camera', 'laser'):
                health.faulted(s, ev.faults.get(s, ''))
            health.accepted('camera', ev.t_ns)
            health.accepted('laser', ev.t_ns)
            if ev.output is not None:
                health.published()
            health.update(t_ns, eng.initialised, ev.t_ns, (0, 1, 2))
            states.append((round((ev.t_ns - 10**9) / 50_000_000), health.state))
            reasons.append(ev.faults.get('laser', ''))
    degraded = [i for i, (_, s) in enumerate(states) if s == STATE_DEGRADED]
    first, last = states[degraded[0]][0], states[degraded[-1]][0]
    assert 200 <= first <= 215 and 300 + RECOVERY - 5 <= last <= 300 + RECOVERY + 10, (first, last)
    assert len(degraded) == last - first + 1                      # one stretch
    assert all(reasons[i].startswith('laser: ') for i in degraded)
    assert states[-1][1] == STATE_OK and health.fault_events == {'camera': 0, 'laser': 1}
    assert eng.monitors['laser'].alarms == 1 and eng.monitors['laser'].recoveries == 1
    assert eng.monitors["camera"].alarms == 0 and eng.rollbacks == 1


def test_health_faulted_input_degrades_with_the_reason_and_clears():
    h = HealthMonitor(0.25, 0.5)
    now = 10**9
    for s in ('camera', 'laser'):
        h.accepted(s, now)
    h.published()
    assert h.update(now, True, now, (0, 1, 2)) is False and h.state == STATE_OK
    h.faulted('laser', 'laser: cusum y+ (g = 9.0 > h = 8.6)')
    h.faulted('laser', 'laser: cusum y+ (g = 9.0 > h = 8.6)')      # still the same fault: one event
    assert h.update(now, True, now, (0, 1, 2)) is True and h.state == STATE_DEGRADED
    assert h.faults == {'laser': 'laser: cusum y+ (g = 9.0 > h = 8.6)'} and h.fault_events == {'camera': 0, 'laser': 1}
    h.faulted('laser', '')
    assert h.update(now, True, now, (0, 1, 2)) is True and h.state == STATE_OK and h.faults == {}
    with pytest.raises(ValueError, match="sensor must be one of \\('camera', 'laser'\\), got 'radar'"):
        h.faulted('radar', 'x')


def test_the_roll_back_takes_out_what_was_absorbed_during_the_detection_delay():
    """
    srtm, 3 sigma on the laser's range, the worst of seeds 0-2: the camera barely sees range, so
    without the roll-back the bias fused during the 4-6 samples of delay stays in the estimate
    (outside its 3 sigma at a fifth of the steps); rolled back to the CUSUM's onset, it is gone.
    """
    cfg = _cfg('srtm')
    no_rollback = replace_path(cfg, 'filter.fault_rollback_window', 0)
    with_rb = [fault_run(cfg, 'laser', 1, 3.0, onset_s=10.0, end_s=20.0, duration_s=25.0, seed=s) for s in (0, 1)]
    without = [fault_run(no_rollback, 'laser', 1, 3.0, onset_s=10.0, end_s=20.0, duration_s=25.0, seed=s)
               for s in (0, 1)]
    for a, b in zip(with_rb, without):
        assert a.delay == b.delay and a.delay is not None          # the same detection
        assert a.inside_fraction(a.onset_k, a.end_k) >= 0.97
    assert min(b.inside_fraction(b.onset_k, b.end_k) for b in without) < 0.9


@pytest.mark.parametrize('name', ['paper_a', 'srtm'])
def test_the_screening_whitens_both_sensors_in_one_go_as_each_alone(name):
    """
    The engine's one-go whitening (nine rows, cross-sensor blocks zeroed, one Cholesky factor)
    against each sensor's own ``L^-1 nu`` (:meth:`FusionEngine.whitened_innovation`) at the same
    prediction, with every marker and with one out of view; KF (paper A) and EKF (srtm).
    """
    eng = FusionEngine(_cfg(name))
    rng = np.random.default_rng(3)
    eng.est.reset(0.0)
    eng.est.X = 1e-4 * rng.standard_normal((1, 16))          # a state off nominal (EKF: H differs)
    z = eng.model.meas.h(eng.est.X[0]) + np.sqrt(np.diag(eng.model.R)) * rng.standard_normal(9)
    for visible in ([True, True, True], [True, False, True]):
        vis = np.array(visible)
        xy = np.where(np.repeat(vis, 2), z[:6], np.nan).reshape(3, 2)
        e, rows, _ = eng._whitened_set(0.05, (xy, vis), z[6:])
        e = np.array(e)
        x, P = eng.est.predicted(0.05)
        for sensor, zs, present in (('camera', np.nan_to_num(xy.reshape(6)), np.repeat(vis, 2)),
                                    ('laser', z[6:], np.ones(3, dtype=bool))):
            ref, dim = eng.whitened_innovation(sensor, x[0], P[0], zs, present)
            got = e[:6] if sensor == 'camera' else e[6:]
            assert dim == rows.dims[sensor] and np.all(got[~present] == 0.0)
            np.testing.assert_allclose(got, ref, rtol=1e-7, atol=1e-9)


def _srtm_set_loop(eng, rng, k: int, camera_scale: float, laser_bias: float) -> list:
    """One stamp of nominal srtm measurements (camera noise scaled, laser range biased) through ``eng``."""
    z0, sig = eng.model.meas.z0, np.sqrt(np.diag(eng.model.R))
    t_ns = 10**9 + k * 50_000_000
    z = z0 + sig * rng.standard_normal(9)
    z[:6] = z0[:6] + camera_scale * (z[:6] - z0[:6])
    z[7] += laser_bias * sig[7]
    for j in range(3):
        eng.add_marker(j, t_ns, z[2 * j:2 * j + 2], t_ns)
    eng.add_laser(t_ns, z[6:], t_ns)
    return eng.release(t_ns)


def test_an_alarm_while_the_other_sensor_is_inconsistent_is_unisolated_not_excluded():
    """
    srtm, a 4-sigma laser range bias from step 200 to 300 (the case the engine test above
    excludes), but the camera's noise 1.25x its R all along (variance 1.56x: below its own
    tests, but its NIS over 100 samples is far above chi^2): the laser's alarm cannot be put on
    the laser alone, so it is unisolated (the laser stays in, the reason kept in
    ``FusionEngine.unisolated`` until its recovery test passes), never excluded.
    """
    eng = FusionEngine(_cfg('srtm'))
    rng = np.random.default_rng(1)
    seen = []
    for k in range(1, 700):
        for ev in _srtm_set_loop(eng, rng, k, 1.25, 4.0 if 200 <= k < 300 else 0.0):
            assert ev.faults == {}, ev.faults                     # nothing excluded
            seen.append((k, dict(eng.unisolated)))
    flagged = [k for k, u in seen if 'laser' in u]
    assert flagged and 200 <= flagged[0] <= 215, flagged[:3]
    assert all(u['laser'].startswith('laser: ') for k, u in seen if 'laser' in u)
    laser = eng.monitors['laser']
    assert laser.alarms == 0 and laser.unisolated_alarms >= 1 and not laser.faulted
    # cleared once the laser passes its recovery test (the bias it was let fuse is undone by the
    # filter after the end, which the laser's own tests see first: a few alarms more)
    assert flagged[-1] < 650 and 'laser' not in eng.unisolated, (flagged[-1], laser.unisolated_alarms)
    assert eng.monitors['camera'].alarms == 0 and eng.rollbacks == 0
