"""
Issue #7, faults and timing (cases 10-14), on a real ``EstimatorNode`` over real DDS: the test
rig (``robust_harness.Rig``, estimator on sim time driven by the rig) for silences, restarts and
injected exceptions, and the real graph with the camera as a separate process for the kill.
"""

from __future__ import annotations

import faulthandler
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from insar_metrology.core.fusion import positive_definite
from insar_metrology.core.geometry import Geometry
from robust_harness import PAPER_A, REPO, pose_error, trajectory, within_3_sigma

pytestmark = pytest.mark.ros


def _att_var(C: np.ndarray) -> float:
    """Trace of the rotation block of a published covariance [rad^2]."""
    return float(np.trace(C[3:, 3:]))


def _estimates(r) -> list:
    """Every estimate the rig's subscriber received, once it has all the node published."""
    assert r.spin_until(lambda: len(r.baseline) >= r.est.published, 5.0), (len(r.baseline), r.est.published)
    return r.baseline


def _errors_inside(traj, entries) -> np.ndarray:
    """Per published estimate (rows) and component (columns): |estimate - truth| <= 3 sigma."""
    M0 = Geometry.from_config(traj.cfg.geometry).M
    out = []
    for t_ns, m, M, C in entries:
        mt, Mt = traj.pose(traj.step_of(t_ns))
        out.append(within_3_sigma(pose_error(m, M, mt, Mt, M0), C))
    return np.array(out)


# ------------------------------------------------------------------------------ case 10
def test_camera_silences_degrade_predict_and_reconverge(rig):
    """
    Case 10: camera silent for 0.5 s, 5 s and 60 s (sim time): the estimator keeps fusing the
    laser (every set is still published), reports DEGRADED, its attitude covariance grows, the
    error stays inside its 3 sigma, and it re-converges on the first camera frame.
    """
    r = rig(params={'graph.deadline_periods': 2.5})
    gaps_s = (0.5, 5.0, 60.0)
    steps = 200 + sum(int(g / 0.05) + 100 for g in gaps_s)
    traj = trajectory(r.cfg, steps, seed=1010)
    r.run(traj, range(1, 201))
    k = 201
    report = []
    for gap in gaps_s:
        n = int(round(gap / r.cfg.simulation.dt_s))
        before = _estimates(r)[-1]
        r.run(traj, range(k, k + n), camera=False)
        k += n
        during = [e for e in _estimates(r) if before[0] < e[0] <= int(traj.t_ns[k - 1])]
        r.spin_until(lambda: r.last_state() == 'DEGRADED', 2.0)
        degraded = [d for d in r.diagnostics if d['state'] == 'DEGRADED']
        assert degraded and 'camera:' in degraded[-1]['stale'], r.diagnostics[-1]
        # predicting and fusing the laser: one estimate per step, the last one at the gap's end
        # (a set waits up to graph.max_wait_s = 2 steps for the missing camera)
        assert len(during) >= n - 3 and during[-1][0] >= int(traj.t_ns[k - 4])
        grown = _att_var(during[-1][3]) / _att_var(before[3])
        inside = _errors_inside(traj, during).mean(axis=0)
        assert grown > min(2.0, 1.0 + gap), grown          # the covariance grew
        # and covered the error: each component inside its 3 sigma at >= 90 % of the estimates.
        # One 60 s path of a random walk has long excursions: 99.7 % holds on average over
        # runs (test_camera_silence_is_consistent_over_runs), not on every run; this seed's
        # worst component is at 94 %, the same as the core engine alone gives on it
        assert np.all(inside >= 0.90), inside
        # the first frame re-converges it
        r.run(traj, range(k, k + 100))
        k += 100
        after = [e for e in _estimates(r) if e[0] > int(traj.t_ns[k - 100]) - 1]
        assert _att_var(after[0][3]) < 0.5 * _att_var(during[-1][3])
        assert _att_var(after[-1][3]) < 2.0 * _att_var(before[3])
        assert np.all(_errors_inside(traj, after).mean(axis=0) >= 0.95)
        assert r.spin_until(lambda: r.last_state() == 'OK', 2.0), r.states_seen()
        report.append((gap, round(grown, 1), round(float(inside.min()), 3)))
    v = r.values()
    # sim time (graph.clock: accelerated): each silence was found by the stamp-age timeout in sim
    # time, once; a wall-clock QoS deadline means nothing there, so none is requested even with
    # graph.deadline_periods set (the wall-clock case: test_a_silent_camera_is_seen_by_its_arrival_age)
    assert v['stale_events_camera'] == len(report) and v['stale_events_laser'] == 0, v
    from insar_metrology.nodes.common import sensor_deadline_s
    assert sensor_deadline_s(r.cfg, 'camera') == 0.0 and r.cfg.graph.deadline_periods == 2.5
    assert v['callback_errors'] == 0 and v['safe_entries'] == 0 and r.all_finite()
    print(f'\n[case 10] (gap s, attitude variance growth, worst component fraction inside 3 sigma): '
          f'{report}')


def test_camera_silence_is_consistent_over_runs():
    """
    Case 10, the statistics behind "the error stays inside its 3 sigma": the node's loop
    (FusionEngine) over 16 seeded runs with a 60 s camera silence.  One run's error is a random
    walk with long excursions, so the check is across runs: the NEES (6 dof) of the published
    error at 5 s, 20 s and 60 s into the silence, averaged over the runs, lies in the 99 %
    chi^2 band of a consistent filter.
    """
    from insar_metrology.core import kalman
    from insar_metrology.core.fusion import FusionEngine
    from robust_harness import scenario

    cfg = scenario()
    warm, checks = 100, (100, 400, 1200)             # steps into the silence
    nees = {c: [] for c in checks}
    runs = 16
    for seed in range(runs):
        traj = trajectory(cfg, warm + checks[-1], seed=2000 + seed)
        eng = FusionEngine(cfg)
        for k in range(1, warm + checks[-1] + 1):
            t = int(traj.t_ns[k])
            if k <= warm:
                for j in range(3):
                    eng.add_marker(j, t, traj.zc[k, 2 * j:2 * j + 2], t)
            eng.add_laser(t, traj.zl[k], t)
            for ev in eng.release(t):
                ke = traj.step_of(ev.t_ns)
                if ke - warm in nees:
                    nees[ke - warm].append(kalman.nees(ev.output.error - traj.e[ke], ev.output.error_cov))
    lo, hi = kalman.chi2_band(6, runs, 0.99)
    means = {c * cfg.simulation.dt_s: float(np.mean(v)) for c, v in nees.items()}
    assert all(len(v) == runs for v in nees.values())
    assert all(lo <= m <= hi for m in means.values()), (means, lo, hi)
    print(f'\n[case 10] 60 s camera silence, {runs} runs: mean NEES (6 dof) {means}, 99 % band '
          f'[{lo:.2f}, {hi:.2f}]')


def _feed_realtime(r, traj, steps, next_t: float, camera: bool = True, watch=None) -> float:
    """Send ``steps`` at the camera rate, stamped with the estimator's wall clock; ``watch()`` each spin."""
    period = 1.0 / r.cfg.camera.rate_hz
    for k in steps:
        t = r.est.get_clock().now().nanoseconds
        if camera:
            r.send_camera(t, traj.zc[k])
        r.send_laser(t, traj.zl[k])
        next_t += period
        while time.monotonic() < next_t:
            r.executor.spin_once(timeout_sec=0.002)
            if watch is not None:
                watch()
    return next_t


_MAX_STEPS = 60                # 3 s at 20 Hz: the margin for an event on a loaded machine


def _feed_until(r, traj, k: int, camera: bool, done, max_steps: int = _MAX_STEPS) -> tuple[int, bool]:
    """
    Feed steps ``k, k+1, ...`` in real time (``camera``: with the markers) until ``done()`` holds
    after at least 4 steps (0.2 s), at most ``max_steps``; the next step and whether it held.
    """
    next_t = time.monotonic()
    for j in range(max_steps):
        next_t = _feed_realtime(r, traj, [k + j], max(next_t, time.monotonic()), camera=camera)
        r.executor.spin_once(timeout_sec=0.002)
        if j >= 3 and done():
            return k + j + 1, True
    return k + max_steps, False


def test_a_laser_whose_clock_runs_ahead_is_refused_on_the_system_clock(rig):
    """
    Wall clock: a laser driver stamping 0.5 s ahead of the estimator's clock (its clock off) is
    refused part by part (more than ``graph.future_skew_realtime_s`` in the future), its sensor
    stale, the camera fused; 20 ms ahead (a clock synchronised to milliseconds) is fused.
    Regression: within the 1 s of ``graph.future_skew_s`` the laser's sets were fused ahead of
    the camera's, every camera part then late, the state OK with the published sigma 0.79 mm
    against errors of 3-11 mm.
    """
    r = rig(params={'graph.clock': 'realtime'}, sim_time=False)
    assert r.cfg.graph.future_skew_realtime_s == 0.05
    traj = trajectory(r.cfg, 200, seed=1013)
    period = 1.0 / r.cfg.camera.rate_hz

    def feed(steps, lead_ns: int) -> None:
        next_t = time.monotonic()
        for k in steps:
            t = r.est.get_clock().now().nanoseconds
            r.send_camera(t, traj.zc[k])
            r.send_laser(t + lead_ns, traj.zl[k])
            next_t += period
            while time.monotonic() < next_t:
                r.executor.spin_once(timeout_sec=0.002)

    feed(range(1, 41), 500_000_000)
    r.settle()
    v = r.values()
    assert v['invalid_laser'] == 40 and v['updates_laser'] == 0, v
    assert v['updates_camera'] >= 35, v
    assert r.spin_until(lambda: r.est.state == 'DEGRADED' and 'laser' in r.values()['stale'], 5.0), r.values()
    feed(range(41, 81), 20_000_000)
    r.settle()
    v = r.values()
    assert v['invalid_laser'] == 40 and v['updates_laser'] >= 35, v


def test_a_silent_camera_is_seen_by_its_arrival_age(rig):
    """
    Case 10, wall clock: with ``graph.deadline_periods = 2.5`` (0.125 s at 20 Hz) the estimator
    reports the camera DEGRADED ('silent') from the arrival times on its timer: it takes no
    middleware deadline event.  The stamp-age timeout is set to 5 s, beyond the 1.45 s silence,
    so only the arrival age can report it (an event, not a timing, is asserted).
    """
    r = rig(params={'graph.deadline_periods': 2.5, 'graph.clock': 'realtime', 'graph.sensor_timeout_s': 5.0},
            sim_time=False)
    traj = trajectory(r.cfg, 200, seed=1011)
    next_t = _feed_realtime(r, traj, range(1, 31), time.monotonic())      # 1.5 s of 20 Hz data
    assert r.est.state == 'OK', r.values()
    t_silent, detected = time.monotonic(), []

    def watch() -> None:
        if not detected and r.est.state == 'DEGRADED':
            detected.append((time.monotonic() - t_silent, r.est.stale_sensors()))

    _feed_realtime(r, traj, range(31, 60), next_t, camera=False, watch=watch)   # camera silent
    v = r.values()
    # (the laser can be reported silent too if this loaded machine stalls the feed itself)
    assert detected and detected[0][1].get('camera') == 'silent', (detected, v)
    assert 'camera:silent' in v['stale'].split(','), v['stale']
    assert v['stale_events_camera'] >= 1, v
    print(f'\n[case 10] camera silence detected after {detected[0][0] * 1e3:.0f} ms (deadline 125 ms)')


@pytest.mark.parametrize('executor', ['events', 'single'])
def test_a_camera_silenced_and_restarted_20_times_is_seen_every_time(rig, executor):
    """
    Case 10, wall clock, both executors: the camera goes away (its publishers destroyed) and comes
    back 20 times in a row; every silence is reported (DEGRADED, camera silent) and every return
    ends it (OK), the estimator keeps fusing the laser, and the executor never wedges (a watchdog
    aborts with every thread's traceback instead of hanging).
    """
    faulthandler.dump_traceback_later(300, exit=True)
    try:
        r = rig(params={'graph.deadline_periods': 2.5, 'graph.clock': 'realtime'}, sim_time=False,
                executor=executor)
        traj = trajectory(r.cfg, 20 * 2 * _MAX_STEPS + 20, seed=1012)
        k, _ = _feed_until(r, traj, 1, True, lambda: r.est.state == 'OK')
        assert r.est.state == 'OK', r.values()
        seen, laser_steps = [], 0
        for cycle in range(20):
            r.stop_camera()                                # silent: the laser goes on
            k1, degraded = _feed_until(r, traj, k, False, lambda: r.est.state == 'DEGRADED')
            seen.append(r.est.state if degraded else f'not DEGRADED after {k1 - k} steps')
            r.start_camera()
            assert r.spin_until(lambda: all(p.get_subscription_count() >= 1 for p in r.led_pubs), 10.0)
            k2, ok = _feed_until(r, traj, k1, True, lambda: r.est.state == 'OK')
            seen.append(r.est.state if ok else f'not OK after {k2 - k1} steps')
            laser_steps += k2 - k
            k = k2
        v = r.values()
    finally:
        faulthandler.cancel_dump_traceback_later()
    assert seen == ['DEGRADED', 'OK'] * 20, seen
    # at least one stale event per silence (more if this loaded machine itself stalls the feed
    # for longer than the 125 ms deadline: then the camera was silent, as the estimator says)
    assert v['stale_events_camera'] >= 20 and v['callback_errors'] == 0 and v['safe_entries'] == 0, v
    assert v['updates_laser'] >= laser_steps - 5, (laser_steps, v)     # the laser was fused throughout
    assert r.spin_until(lambda: len(r.baseline) >= r.est.published, 5.0) and r.all_finite()
    print(f'\n[case 10] {executor} executor: 20 silences and restarts, all seen; '
          f'{v["stale_events_camera"]} stale events, {v["published"]} estimates')


# ------------------------------------------------------------------------------ case 11
def test_both_sensors_silent_coasts_honestly(rig):
    """
    Case 11: no set for 10 s (sim): after ``graph.coast_after_s`` the node publishes at 20 Hz the
    prediction to now, stamped now, with a growing covariance (state COASTING); never an old
    estimate as if fresh; finite, positive definite, the error inside its 3 sigma; it resumes.
    """
    r = rig()
    traj = trajectory(r.cfg, 500, seed=1111)
    r.run(traj, range(1, 201))
    last_fused = r.est.last_fused_ns
    r.run(traj, range(201, 401), camera=False, laser=False)      # the clock goes on
    coast = [b for b in _estimates(r) if b[0] > last_fused]      # what subscribers got
    expected = (200 - r.cfg.graph.coast_after_s / r.cfg.simulation.dt_s)
    assert abs(len(coast) - expected) <= 3, (len(coast), expected)
    stamps = [c[0] for c in coast]
    assert stamps[0] > last_fused + r.cfg.graph.coast_after_s * 1e9
    assert all(b > a for a, b in zip(stamps, stamps[1:]))          # stamped now, every time new
    assert set(stamps) <= set(int(t) for t in traj.t_ns[201:401])   # = the clock at publication
    var = [_att_var(c[3]) for c in coast]
    assert all(b > a for a, b in zip(var, var[1:]))                # covariance grows
    assert all(positive_definite(c[3]) and np.all(np.isfinite(c[1])) for c in coast)
    assert np.all(_errors_inside(traj, coast).mean(axis=0) >= 0.95)
    r.spin_until(lambda: 'COASTING' in r.states_seen(), 5.0)
    assert r.est.engine.last_fused_ns == last_fused                 # coasting fused nothing
    coasting = [d for d in r.diagnostics if d['state'] == 'COASTING']
    assert coasting and float(coasting[-1]['age_estimate_s']) >= r.cfg.graph.coast_after_s
    # measurements again: fused, OK, re-converged
    r.run(traj, range(401, 500))
    assert r.spin_until(lambda: r.last_state() == 'OK', 2.0), r.states_seen()
    assert _att_var(_estimates(r)[-1][3]) < 0.01 * var[-1]
    assert r.values()['coasted'] == len(coast) and r.values()['callback_errors'] == 0
    print(f'\n[case 11] {len(coast)} coasted estimates over 10 s; attitude variance '
          f'{var[0]:.2e} -> {var[-1]:.2e} rad^2')


def test_sets_fused_after_coasted_predictions_stamped_later_are_not_published(rig):
    """
    Case 11b: coasting, then a burst of the sets the node coasted over (stamped before the
    predictions already published): fused, not published (``superseded``), so the output's
    stamps only increase; the next sets are published again (regression: 20 stamps went back by
    up to 0.78 s after a burst, which a tf consumer drops or misorders).
    """
    r = rig()
    traj = trajectory(r.cfg, 320, seed=1112)
    r.run(traj, range(1, 201))
    r.run(traj, range(201, 241), camera=False, laser=False)      # coasting from ~0.5 s on
    coast_last = _estimates(r)[-1][0]
    assert r.est.coasted > 0 and coast_last == int(traj.t_ns[240])
    for k in range(221, 241):                                    # the burst, the clock at step 240
        r.send_camera(int(traj.t_ns[k]), traj.zc[k])
        r.send_laser(int(traj.t_ns[k]), traj.zl[k])
    r.settle()
    assert r.spin_until(lambda: r.values()['superseded'] == 20, 5.0), r.values()['superseded']
    assert r.est.engine.last_fused_ns == int(traj.t_ns[240])     # every set of the burst fused
    assert _estimates(r)[-1][0] == coast_last                    # none of them published
    r.run(traj, range(241, 320))
    stamps = [e[0] for e in _estimates(r)]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    assert stamps[-1] == int(traj.t_ns[319]) and r.values()['superseded'] == 20
    assert r.spin_until(lambda: r.last_state() == 'OK', 2.0), r.states_seen()


# ------------------------------------------------------------------------------ case 12
def _camera_process(tmp_path, tag):
    env = {**os.environ, 'PYTHONPATH': str(REPO / 'src'), 'PYTHONUNBUFFERED': '1'}
    err = open(tmp_path / f'{tag}.stderr', 'wb')
    return subprocess.Popen([sys.executable, '-m', 'insar_metrology.nodes.camera', '--ros-args',
                             '--params-file', str(PAPER_A), '-p', 'graph.clock:=accelerated'],
                            env=env, stdout=subprocess.DEVNULL, stderr=err, cwd=tmp_path)


def test_a_killed_sensor_process_restarts_without_restarting_the_estimator(tmp_path):
    """
    Case 12: the camera runs as its own process; SIGKILL it mid-run, the graph (mast_dynamics,
    laser_rangefinder, estimator in this process) goes on on the laser (DEGRADED); a new camera
    process is fused again, by the same estimator (never restarted, never re-initialised).
    """
    import rclpy
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from insar_metrology.nodes.common import TOPICS, reliable_qos
    from insar_metrology.nodes.convert import msg_to_baseline, msg_to_pose
    from insar_metrology.nodes.estimator import EstimatorNode
    from insar_metrology.nodes.laser_rangefinder import LaserRangefinderNode
    from insar_metrology.nodes.mast_dynamics import MastDynamicsNode

    ctx = rclpy.Context()
    rclpy.init(args=['--ros-args', '--params-file', str(PAPER_A), '-p', 'simulation.duration_s:=100000.0',
                     '-p', 'graph.max_inflight_steps:=2', '-p', 'graph.accel_max_factor:=20.0'],
               context=ctx, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    ex = SingleThreadedExecutor(context=ctx)
    nodes = []
    procs = [_camera_process(tmp_path, 'camera1')]
    try:
        est = EstimatorNode(context=ctx, parameter_overrides=[Parameter('use_sim_time', Parameter.Type.BOOL, True)])
        las = LaserRangefinderNode(context=ctx)
        probe = Node('probe', context=ctx, parameter_overrides=[])
        nodes += [est, las, probe]
        for n in nodes:
            ex.add_node(n)
        probe_pub = probe.create_publisher(PoseStamped, TOPICS['truth_pose'], reliable_qos(1000))

        def spin_until(cond, timeout):
            end = time.monotonic() + timeout
            while time.monotonic() < end and not cond():
                ex.spin_once(timeout_sec=0.01)
            return cond()

        # the camera process is up and subscribed before the truth starts
        assert spin_until(lambda: probe_pub.get_subscription_count() >= 2, 30.0), 'camera process not up'
        estimates, truth = [], {}                # what the graph publishes (the nodes keep no history)

        def keep_truth(msg) -> None:
            t, m, M = msg_to_pose(msg)
            truth[t] = (m, M)

        probe.create_subscription(PoseWithCovarianceStamped, TOPICS['baseline'],
                                  lambda msg: estimates.append(msg_to_baseline(msg)), reliable_qos(1000))
        probe.create_subscription(PoseStamped, TOPICS['truth_pose'], keep_truth, reliable_qos(1000))
        mast = MastDynamicsNode(context=ctx)
        nodes.append(mast)
        ex.add_node(mast)
        dt = est.cfg.simulation.dt_s
        assert spin_until(lambda: est.est.updates['camera'] >= 100 and est.state == 'OK', 30.0), est.diagnostics_values()
        procs[0].send_signal(signal.SIGKILL)
        procs[0].wait(timeout=10)
        killed_at = mast.k
        cam_updates = est.est.updates['camera']
        assert spin_until(lambda: est.state == 'DEGRADED' and mast.k > killed_at + 40, 20.0), \
            (mast.k, killed_at, est.diagnostics_values())
        # the flow-control window (2 steps) is within graph.max_wait_s: only the stall escape
        # moves the clock on far enough for the estimator to stop waiting for the dead camera
        assert mast.stalled_steps > 0
        published_dead = est.published
        assert spin_until(lambda: est.published > published_dead + 40, 20.0)   # goes on, on the laser
        dead_cam = est.est.updates['camera'] - cam_updates
        procs.append(_camera_process(tmp_path, 'camera2'))
        restarted_at = mast.k
        assert spin_until(lambda: est.est.updates['camera'] > cam_updates + dead_cam + 100 and est.state == 'OK',
                          40.0), est.diagnostics_values()
        v = est.diagnostics_values()
        assert v['safe_entries'] == 0 and v['callback_errors'] == 0
        assert est.engine.origin_ns is not None and est.last_fused_ns >= mast.last_stamp_ns - 10 * int(dt * 1e9)
        assert spin_until(lambda: len(estimates) >= est.published and len(truth) >= mast.published, 10.0)
        # one estimate per step throughout, and consistent at the end
        stamps = [o[0] for o in estimates]
        assert len(stamps) == len(set(stamps)) and stamps == sorted(stamps)
        assert len(stamps) >= 0.98 * (mast.k - 5)
        tail = [o for o in estimates[-100:] if o[0] in truth]
        M0 = Geometry.from_config(est.cfg.geometry).M
        inside = np.mean([within_3_sigma(pose_error(m, M, *truth[t], M0), C) for t, m, M, C in tail], axis=0)
        assert np.all(inside >= 0.95), inside
        print(f'\n[case 12] camera killed at step {killed_at} ({dead_cam} camera updates while dead), '
              f'restarted at step {restarted_at}; estimator fused {len(stamps)} sets over {mast.k} steps')
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
        for n in nodes:
            n.destroy_node()
        ex.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown(context=ctx)


# ------------------------------------------------------------------------------ case 13
def test_a_restarted_estimator_publishes_nothing_before_its_first_valid_update(rig):
    """Case 13: a new estimator (same graph) publishes nothing, not even a coasted estimate, until its first accepted update."""
    r = rig()
    traj = trajectory(r.cfg, 200, seed=1313)
    r.run(traj, range(1, 61))
    r.stop_estimator()
    for k in range(61, 71):                         # the sensors go on, nobody listens
        r.clock(int(traj.t_ns[k]))
        r.send_camera(int(traj.t_ns[k]), traj.zc[k])
        r.send_laser(int(traj.t_ns[k]), traj.zl[k])
        r.spin_for(0.002)
    r.spin_for(0.3)
    n_before = len(r.baseline)
    est = r.start_estimator()
    r.wait_matched()
    events = []                                     # every fused set of the new estimator
    fuse = est.engine._fuse
    est.engine._fuse = lambda mset: events.append(fuse(mset)) or events[-1]
    # invalid input and a clock running for 2 s: nothing is published
    for k in range(71, 111):
        t = int(traj.t_ns[k])
        r.clock(t)
        for j in range(3):
            r.send_point('camera', j, t, (np.nan, -r.f, 0.0))
        r.send_point('laser', 0, t, traj.zl[k], frame_id='att')
        r.settle()
    r.spin_for(0.2)
    assert len(r.baseline) == n_before and r.est.published == 0 and r.est.coasted == 0
    assert r.est.state == 'INITIALISING' and r.values()['invalid_camera'] == 120
    # the first accepted update is the first publication (paper A's truth has walked beyond P0
    # by step 111, so the gate may refuse the first few sets: they are not published either)
    r.run(traj, range(111, 151))
    first_ok = next(e for e in events if e.accepted)
    assert all(e.output is None for e in events[:events.index(first_ok)])
    assert r.spin_until(lambda: len(r.baseline) >= n_before + 20, 5.0)
    first = r.baseline[n_before]
    assert first[0] == first_ok.t_ns
    # from scratch: its own time origin (the first set it fused), its own counters
    assert r.est.engine.origin_ns == events[0].t_ns - int(round(r.cfg.simulation.dt_s * 1e9))
    assert r.est.est.updates['camera'] <= 40 and r.est.published <= 40
    assert r.spin_until(lambda: r.last_state() == 'OK', 2.0)


# ------------------------------------------------------------------------------ case 14
def test_an_exception_in_a_callback_is_counted_and_survived(rig):
    """Case 14: exceptions injected in a subscription, the fusion timer and the coasting timer."""
    r = rig()
    traj = trajectory(r.cfg, 200, seed=1414)
    r.run(traj, range(1, 21))
    est = r.est
    original_add_laser = est.engine.add_laser
    calls = {'n': 0}

    def failing_add_laser(*args):
        calls['n'] += 1
        if calls['n'] <= 5:
            raise RuntimeError('injected failure in the laser callback')
        return original_add_laser(*args)

    est.engine.add_laser = failing_add_laser
    r.run(traj, range(21, 31))
    assert est.callback_errors == 5
    est._on_coast_timer = lambda: 1 / 0                  # the 20 Hz coasting timer
    r.run(traj, range(31, 41))
    assert est.callback_errors >= 5 + 5
    n = est.callback_errors
    del est._on_coast_timer
    original_release = est.engine.release
    est.engine.release = lambda now, flush=False: (_ for _ in ()).throw(KeyError('injected in release'))
    r.run(traj, range(41, 43))
    assert est.callback_errors > n
    est.engine.release = original_release
    published = est.published
    r.run(traj, range(43, 80))
    assert est.published > published + 30 and r.est.state == 'OK'
    r.spin_until(lambda: len(r.baseline) >= est.published, 5.0)
    assert r.all_finite()
    r.spin_until(lambda: int(r.diagnostics[-1]['callback_errors']) == est.callback_errors, 2.0)
    assert int(r.diagnostics[-1]['callback_errors']) == est.callback_errors


def test_housekeeping_goes_on_after_the_clock_jumps_back(rig):
    """
    A sim clock that jumps back (a simulator restart, a bag played in a loop): the estimator's
    housekeeping (diagnostics every second, the release of waiting sets) is due at once again,
    not only when the clock has caught up with where it was.
    """
    r = rig()
    traj = trajectory(r.cfg, 300, seed=1515)
    r.run(traj, range(1, 201))                      # 10 s of sim time
    r.spin_until(lambda: len(r.diagnostics) > 0, 2.0)
    t_back = int(traj.t_ns[20])                     # back to 1 s
    n_diag = len(r.diagnostics)
    for k in range(4):                              # the clock runs on from there for 0.15 s
        r.clock(t_back + k * int(r.cfg.simulation.dt_s * 1e9))
        r.spin_for(0.05)
    assert r.spin_until(lambda: len(r.diagnostics) > n_diag, 2.0), \
        'no diagnostics after the clock went back 9 s'
    assert r.values()['callback_errors'] == 0
