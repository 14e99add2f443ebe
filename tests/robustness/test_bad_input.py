"""
Issue #7, bad input (cases 1-5).  "Rejected" means: not fused, counted in the diagnostics, no
exception escapes ``spin()`` (``callback_errors`` stays 0: the guard would have caught it), the
node stays up (it fuses and publishes the good data that follows) and every published estimate
stays finite.  The node cases run a real ``EstimatorNode`` over real DDS (``robust_harness.Rig``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from insar_metrology.core.configtools import ConfigError
from insar_metrology.core.fusion import FusionEngine
from robust_harness import pose_error, scenario, trajectory, within_3_sigma

pytestmark = pytest.mark.ros

BAD_VALUES = (math.nan, math.inf, -math.inf)
FIELDS = ('x', 'y', 'z')


def _assert_rejected_and_alive(rig, traj, k_next: int, invalid: int) -> None:
    """The common pass criterion, then good data is still fused and published."""
    v = rig.values()
    assert v['invalid_camera'] + v['invalid_laser'] == invalid, v
    assert v['callback_errors'] == 0 and v['safe_entries'] == 0, v
    published = rig.est.published
    rig.run(traj, range(k_next, k_next + 5))
    rig.spin_until(lambda: len(rig.baseline) >= rig.est.published)
    assert rig.est.published >= published + 4, 'the node stopped fusing after the bad input'
    assert rig.baseline and rig.all_finite()
    assert rig.est.state == 'OK'


# ------------------------------------------------------------------------------ case 1
def test_non_finite_point_fields_are_rejected(rig):
    """Case 1 (PointStamped): NaN, +Inf, -Inf in x, y, z of every sensor topic."""
    r = rig()
    traj = trajectory(r.cfg, 80, seed=101)
    r.run(traj, range(1, 11))
    k = 11
    bad = 0
    for sensor, j in (('camera', 0), ('camera', 1), ('camera', 2), ('laser', 0)):
        for field in FIELDS:
            for value in BAD_VALUES:
                t = int(traj.t_ns[k])
                r.clock(t)
                # the rest of the set is good; the bad part is one marker or the laser
                for jj in range(3):
                    xyz = [traj.zc[k, 2 * jj], -r.f, traj.zc[k, 2 * jj + 1]]
                    if sensor == 'camera' and jj == j:
                        xyz['xyz'.index(field)] = value
                    r.send_point('camera', jj, t, xyz)
                v = list(traj.zl[k])
                if sensor == 'laser':
                    v['xyz'.index(field)] = value
                r.send_point('laser', 0, t, v)
                r.settle()
                bad += 1
                k += 1
    assert k == 47
    assert r.values()['invalid_camera'] == 27 and r.values()['invalid_laser'] == 9
    _assert_rejected_and_alive(r, traj, k, bad)


def test_non_finite_pose_fields_are_rejected_by_the_sensor_node(rig):
    """Case 1 (PoseStamped): the sensors' input ``truth/outboard_pose``, NaN/±Inf in any of 7 fields."""
    from geometry_msgs.msg import PoseStamped

    from insar_metrology.nodes.camera import CameraNode
    from insar_metrology.nodes.common import TOPICS, reliable_qos
    from insar_metrology.nodes.convert import pose_to_msg

    r = rig()
    cam = CameraNode(context=r.context)
    r.nodes.append(cam)
    r.executor.add_node(cam)
    pub = r.feed.create_publisher(PoseStamped, TOPICS['truth_pose'], reliable_qos(r.cfg.graph.qos_depth))
    assert r.spin_until(lambda: pub.get_subscription_count() >= 1, 10.0)
    traj = trajectory(r.cfg, 40, seed=102)
    sent_good = sent_bad = 0
    fields = [('position', a) for a in 'xyz'] + [('orientation', a) for a in 'xyzw']
    k = 1
    for section, attr in fields + [(None, None)] * 3:
        m, M = traj.pose(k)
        msg = pose_to_msg(m, M, int(traj.t_ns[k]))
        if section is None:                 # good poses too
            pub.publish(msg)
            sent_good += 1
        else:
            for value in BAD_VALUES:
                setattr(getattr(msg.pose, section), attr, value)
                pub.publish(msg)
                sent_bad += 1
        k += 1
    # and a wrong frame, an empty frame, a zero stamp, a non-unit quaternion
    for mutate in (lambda g: setattr(g.header, 'frame_id', 'att'), lambda g: setattr(g.header, 'frame_id', ''),
                   lambda g: (setattr(g.header.stamp, 'sec', 0), setattr(g.header.stamp, 'nanosec', 0)),
                   lambda g: setattr(g.pose.orientation, 'w', 2.0)):
        m, M = traj.pose(k)
        msg = pose_to_msg(m, M, int(traj.t_ns[k]))
        mutate(msg)
        pub.publish(msg)
        sent_bad += 1
        k += 1
    assert r.spin_until(lambda: cam.received + cam.rejected >= sent_good + sent_bad, 10.0)
    assert cam.rejected == sent_bad == 25 and cam.received == sent_good == 3
    assert cam.published == 3 * sent_good                       # only good poses measured
    assert r.spin_until(lambda: r.est.received['camera'] >= cam.published, 5.0)


# ------------------------------------------------------------------------------ case 2
@pytest.mark.parametrize('sensor, frame_id', [('camera', ''), ('camera', 'ics'), ('camera', 'edm'),
                                              ('camera', 'ATT'), ('laser', ''), ('laser', 'att'),
                                              ('laser', 'ics')])
def test_wrong_or_empty_frame_id_is_rejected(rig, sensor, frame_id):
    r = rig()
    traj = trajectory(r.cfg, 30, seed=103)
    r.run(traj, range(1, 6))
    bad = 0
    for k in range(6, 12):                      # every part of the sensor in the wrong frame
        t = int(traj.t_ns[k])
        r.clock(t)
        if sensor == 'camera':
            for j in range(3):
                r.send_point('camera', j, t, (traj.zc[k, 2 * j], -r.f, traj.zc[k, 2 * j + 1]), frame_id=frame_id)
                bad += 1
            r.send_laser(t, traj.zl[k])
        else:
            r.send_camera(t, traj.zc[k])
            r.send_point('laser', 0, t, traj.zl[k], frame_id=frame_id)
            bad += 1
        r.settle()
    assert r.values()[f'invalid_{sensor}'] == bad
    _assert_rejected_and_alive(r, traj, 12, bad)


# ------------------------------------------------------------------------------ case 3
def test_bad_timestamps_are_rejected_and_no_negative_dt_reaches_the_filter(rig):
    """Zero, future beyond ``graph.future_skew_s``, duplicate, out of order (after release and within a topic)."""
    r = rig()
    est = r.est.est
    steps_seen = []
    original = est.predict_to

    def recording_predict_to(t):            # every dt the filter is asked to predict over
        steps_seen.append(float(t) - est.t)
        return original(t)

    est.predict_to = recording_predict_to
    traj = trajectory(r.cfg, 60, seed=104)
    r.run(traj, range(1, 21))
    skew_ns = int(r.cfg.graph.future_skew_s * 1e9)
    t20 = int(traj.t_ns[20])
    cases = [
        ('zero stamp', dict(t_ns=0, sec_nanosec=(0, 0))),
        ('future beyond skew', dict(t_ns=t20 + skew_ns + 500_000_000)),
        ('duplicate of the last fused stamp', dict(t_ns=t20)),
        ('out of order (5 steps back)', dict(t_ns=int(traj.t_ns[15]))),
    ]
    for _, kw in cases:
        for j in range(3):
            r.send_point('camera', j, kw['t_ns'], (0.0, -r.f, 0.0), sec_nanosec=kw.get('sec_nanosec'))
        r.send_point('laser', 0, kw['t_ns'], traj.zl[20], sec_nanosec=kw.get('sec_nanosec'))
        r.settle()
    assert r.values()['invalid_camera'] == 12 and r.values()['invalid_laser'] == 4
    # within a topic, while the stamps are still pending: a duplicate and an older stamp
    t21, t22 = int(traj.t_ns[21]), int(traj.t_ns[22])
    r.clock(t21)
    r.send_laser(t22, traj.zl[22])
    r.send_laser(t22, traj.zl[22])            # duplicate of a pending stamp
    r.send_laser(t21, traj.zl[21])            # older than the previous laser part, still pending
    r.settle()
    # the duplicate is refused; the older one is within filter.max_lag_s, so it is fused
    assert r.values()['invalid_laser'] == 5 and r.values()['late_laser'] == 0
    # the laser silent for 0.4 s: stale, its sets are fused without waiting for it; its first
    # part after the silence comes after its stamp was fused (camera first): fused late, by a
    # re-filter (#14 item 3), not refused
    r.run(traj, range(22, 30), laser=False)
    r.run(traj, range(30, 40))
    v = r.values()
    assert v['invalid_laser'] == 5 and v['late_laser'] == 1 and v['refilters'] == 1, v
    assert v['too_late_laser'] == 0 and v['too_late_camera'] == 0
    assert min(steps_seen) >= 0.0, 'a negative time step reached the filter'
    assert r.values()['callback_errors'] == 0 and r.values()['safe_entries'] == 0
    _assert_rejected_and_alive(r, traj, 40, 17)


# ------------------------------------------------------------------------------ case 4
def _run_with_outliers(fraction: float, seed: int, sigma: str = 'innovation', drop: bool = False,
                       steps: int = 2000):
    """
    FusionEngine (the node's loop) on paper A, ``fraction`` of the samples of each sensor offset
    by 10 sigma in every component (random signs).  ``sigma='innovation'``: the 1-sigma of the
    innovation the gate sees (``sqrt(diag(H P H^T + R))`` at that step); ``'noise'``: the
    sensor's own noise sigma (R).  ``drop``: the outlier samples are not sent at all (what a
    perfect outlier rejection would give: the reference for "no divergence").
    """
    from insar_metrology.core.driver import SENSOR_ROWS

    cfg = scenario()
    traj = trajectory(cfg, steps, seed=seed)
    rng = np.random.default_rng(seed)
    eng = FusionEngine(cfg)
    model = eng.model
    out = {s: rng.random(steps + 1) < fraction for s in ('camera', 'laser')}
    out['camera'][:2] = out['laser'][:2] = False
    rejected = {'camera': [], 'laser': []}
    errors, inside = {}, []                # settled step -> estimate minus truth
    for k in range(1, steps + 1):
        t = int(traj.t_ns[k])
        z = {'camera': traj.zc[k].copy(), 'laser': traj.zl[k].copy()}
        for s in z:
            if not out[s][k]:
                continue
            rows = SENSOR_ROWS[s]
            if sigma == 'noise':
                sd = np.sqrt(np.diag(model.R[rows, rows]))
            else:
                est = eng.est
                Phi, Q = model.discretise((t - eng.origin_ns) * 1e-9 - est.t)
                P = Phi @ est.P @ Phi.T + Q
                H = model.meas.H0[rows]
                sd = np.sqrt(np.diag(H @ P @ H.T + model.R[rows, rows]))
            z[s] = z[s] + 10.0 * sd * rng.choice([-1.0, 1.0], sd.size)
        if not (drop and out['camera'][k]):
            for j in range(3):
                eng.add_marker(j, t, z['camera'][2 * j:2 * j + 2], t)
        if not (drop and out['laser'][k]):
            eng.add_laser(t, z['laser'], t)
        before = dict(eng.est.rejections)
        events = eng.release(t)             # one complete set per step (drop: sets may wait)
        for s in rejected:
            rejected[s].append(eng.est.rejections[s] > before[s])
        for ev in events:
            ke = traj.step_of(ev.t_ns)
            if ev.output is not None and ke * cfg.simulation.dt_s >= cfg.simulation.settle_s:
                e = ev.output.error - traj.e[ke]
                errors[ke] = e
                inside.append(np.all(np.abs(e) <= 3 * np.sqrt(np.diag(ev.output.error_cov))))
    rej = {s: np.array(v) for s, v in rejected.items()}
    o = {s: out[s][1:len(rej[s]) + 1] for s in out}
    ks = sorted(errors)
    n = len(ks)
    return {
        'outlier_reject': {s: float(rej[s][o[s]].mean()) if o[s].any() else 1.0 for s in rej},
        'good_reject': {s: float(rej[s][~o[s]].mean()) for s in rej},
        'reject_rate': {s: float(rej[s].mean()) for s in rej},
        'outlier_rate': {s: float(o[s].mean()) for s in rej},
        'errors': errors,
        'rms': _rms(errors, ks),
        'rms_first_half': _rms(errors, ks[:n // 2]),
        'rms_second_half': _rms(errors, ks[n // 2:]),
        'inside_3sigma': float(np.mean(inside)),
        'safe': eng.safe_entries,
    }


def _rms(errors: dict, ks) -> np.ndarray:
    return np.sqrt(np.mean(np.array([errors[k] for k in ks]) ** 2, axis=0))


@pytest.mark.parametrize('fraction', [0.10, 0.50])
def test_outlier_bursts_are_rejected_without_divergence(fraction):
    """
    Case 4: 10 % and 50 % of the samples of each sensor at 10 sigma of their innovation, every
    component: rejected at the outlier rate (the gate's own false-alarm rate is 1e-4), and the
    settled error stays inside its 3 sigma and as small as with the outliers removed (a perfect
    rejection; paper A's 0.01 rad-per-step attitude walk makes every lost sample costly, so the
    clean run with all samples is not the reference).
    """
    res = _run_with_outliers(fraction, seed=404)
    oracle = _run_with_outliers(fraction, seed=404, drop=True)
    for s in ('camera', 'laser'):
        assert res['outlier_reject'][s] >= 0.99, res
        assert res['good_reject'][s] <= 0.01, res
        assert abs(res['reject_rate'][s] - res['outlier_rate'][s]) <= 0.01, res
    assert res['safe'] == 0
    assert res['inside_3sigma'] >= 0.97, res
    common = sorted(set(res['errors']) & set(oracle['errors']))   # steps both estimated
    assert len(common) >= 0.7 * len(res['errors'])
    ratio = _rms(res['errors'], common) / _rms(oracle['errors'], common)
    assert np.all(ratio <= 1.02), ratio


@pytest.mark.parametrize('fraction', [0.10, 0.50])
def test_outliers_at_10_noise_sigma_stay_bounded(fraction):
    """
    Case 4, read as 10 sigma of the sensor noise R.  The laser's innovation is close to its
    noise, so its outliers are rejected; paper A's camera noise (1 um on the focal plane) is far
    below its innovation spread (the predicted attitude, ~mm on the focal plane), so a 10 um
    offset is inside the innovation's own scatter and no gate can tell it apart: it is fused as
    if it were good (a known limit of innovation gating, see docs/failure_behaviour.md).  What
    holds: the laser's outliers are rejected, the estimate stays finite, the filter never enters
    the safe state and the error does not grow over the run (bounded, not divergent); the
    covariance is then optimistic (the camera's 3-sigma coverage drops, measured in the docs).
    """
    res = _run_with_outliers(fraction, seed=404, sigma='noise')
    assert res['outlier_reject']['laser'] >= 0.85, res
    assert res['safe'] == 0 and np.all(np.isfinite(res['rms']))
    assert np.all(res['rms_second_half'] <= 2.0 * res['rms_first_half']), res


# ------------------------------------------------------------------------------ case 5
# Files: unknown keys, wrong types, NaN/Inf, out of range, malformed YAML, the
# `!!python/object/apply` tag, cross-field checks: tests/core/test_config.py
# (test_bad_yaml_is_rejected_with_file_and_key).  Node parameters (overrides, wrong types,
# params file -> exit code 2, run-time changes through the parameter services):
# tests/nodes/test_params.py.  Here: the keys this issue added, and NaN at run time.
@pytest.mark.parametrize('text, match', [
    ('filter:\n  max_attitude_var_rad2: .nan\n', r'bad\.yaml: filter\.max_attitude_var_rad2: value nan is not finite'),
    ('filter:\n  max_position_var_m2: -1.0\n', r'bad\.yaml: filter\.max_position_var_m2: value -1\.0 is out of range'),
    ('filter:\n  max_modal_var: 0.0\n', r'bad\.yaml: filter\.max_modal_var: value 0\.0 is out of range \(0\.0'),
    ('graph:\n  coast_after_s: "soon"\n', r'bad\.yaml: graph\.coast_after_s: expected float, got str'),
    ('graph:\n  deadline_periods: -2.5\n', r'bad\.yaml: graph\.deadline_periods: value -2\.5 is out of range'),
    ('graph:\n  min_sample_spacing: 1.5\n', r'bad\.yaml: graph\.min_sample_spacing: value 1\.5 is out of range'),
    ('graph:\n  max_pending_stamps: 2.5\n', r'bad\.yaml: graph\.max_pending_stamps: expected int, got float'),
    ('graph:\n  history_lenght: 10\n', r'bad\.yaml: graph\.history_lenght: unknown key'),
    ('graph: !!python/object/apply:os.system ["true"]\n', r'bad\.yaml: refused YAML construct'),
])
def test_new_config_keys_are_validated_in_files(tmp_path, text, match):
    from insar_metrology.core.config import load_scenario
    path = tmp_path / 'bad.yaml'
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_scenario(path)


def test_parameters_are_validated_at_start_and_at_run_time():
    import rclpy
    from rclpy.parameter import Parameter

    from insar_metrology.nodes.estimator import EstimatorNode
    from insar_metrology.nodes.params import ParameterError

    ctx = rclpy.Context()
    rclpy.init(context=ctx, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        with pytest.raises(ParameterError, match=r'graph\.coast_after_s: .*(out of range|invalid value)'):
            EstimatorNode(context=ctx, parameter_overrides=[Parameter('graph.coast_after_s', value=-1.0)])
        with pytest.raises(ParameterError, match=r"filter\.max_modal_var: .*(not finite|invalid value)"):
            EstimatorNode(context=ctx, parameter_overrides=[Parameter('filter.max_modal_var', value=math.nan)])
        node = EstimatorNode(context=ctx)
        try:
            before = node.cfg
            for name, value in [('filter.gate_probability', math.nan), ('filter.lockout_widen', -3.0),
                                ('filter.max_attitude_var_rad2', 0.5), ('graph.coast_after_s', 1.0)]:
                [res] = node.set_parameters([Parameter(name, value=value)])
                assert not res.successful and name in res.reason, (name, res.reason)
            # a wrong type is refused by the same validation as files (the tunable parameters are
            # dynamically typed, so rclpy passes the value on), naming the parameter
            [res] = node.set_parameters([Parameter('filter.lockout_count', value=2.5)])
            assert not res.successful, res.reason
            assert 'filter.lockout_count: expected int, got float 2.5' in res.reason, res.reason
            assert node.cfg == before
            [res] = node.set_parameters([Parameter('filter.gate_probability', value=0.999)])
            assert res.successful and node.est.model.gate.probability == 0.999
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_error_inside_3_sigma_helper_uses_the_absolute_error():
    """The rig's 3-sigma check is on |e| (a signed check would pass any large negative error)."""
    assert not within_3_sigma(np.array([-4.0]), np.array([[1.0]]))[0]
    e = pose_error(np.zeros(3), np.eye(3), np.zeros(3), np.eye(3))
    assert np.all(e == 0.0)


def test_a_driver_publishing_another_type_is_named_by_its_type(rig):
    """
    A driver on ``laser/reflector`` with ``Vector3Stamped`` (the contract: ``PointStamped``): DDS
    delivers nothing of it; the estimator's integrity finding names the publisher and both types
    (it read '1 publisher(s) other than the one fused (none yet)', the type never named), and
    the contract's publisher is still fused.
    """
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.node import Node

    from insar_metrology.nodes.common import TOPICS, sensor_qos

    r = rig()
    ctx = rclpy.Context()                 # (a participant of its own: DDS refuses two types in one)
    rclpy.init(context=ctx, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    driver = Node('vector_driver', context=ctx)
    try:
        driver.create_publisher(Vector3Stamped, TOPICS['laser'], sensor_qos(r.cfg, 'laser'))

        def named() -> bool:
            return 'of type geometry_msgs/msg/Vector3Stamped, not geometry_msgs/msg/PointStamped' in \
                r.values()['integrity']

        assert r.spin_until(named, 10.0), r.values()['integrity']
        assert '/vector_driver' in r.values()['integrity']
        traj = trajectory(r.cfg, 30, seed=105)
        r.run(traj, range(1, 21))
        v = r.values()
        assert v['updates_laser'] == 20 and v['foreign_laser'] == 0, v
    finally:
        driver.destroy_node()
        rclpy.try_shutdown(context=ctx)
