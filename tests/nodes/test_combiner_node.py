"""
The ``baseline_combiner`` node (issue #16 phase 2) alone, driven by a test publisher on a sim clock
that the test sets (no wall-clock timing in any assertion):

- a valid triple gives one ``dual/baseline`` equal to :class:`budget.live.Composer` on the same
  inputs (frame ``o``, identity orientation, the 3x3 position block, zero elsewhere, the side-1
  stamp) and a ``dual/diagnostics`` status with the contract's values;
- bad input messages (wrong frame, NaN, non-unit quaternion, covariance not PSD, zero stamp, an
  Imu without orientation) are counted per input and never stop the node;
- a stale side: DEGRADED naming it, nothing published, on the timer; the attitude stale: COASTING;
- a side whose estimator reports COASTING: its (predicted) estimates are not paired;
- a bad parameter stops it with the parameter's name (ParameterError).
"""

from __future__ import annotations

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from geometry_msgs.msg import PoseWithCovarianceStamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import Imu  # noqa: E402

ARCSEC = np.pi / 180 / 3600
NS = 1_000_000_000
# paper A's 1-sigma (config/paper_a.yaml header): dm 0.068, 0.78, 0.068 mm; mu 1.34, 0.73, 1.42 arcsec
SIDE_SIG = np.array([0.068e-3, 0.78e-3, 0.068e-3, 1.34 * ARCSEC, 0.73 * ARCSEC, 1.42 * ARCSEC])


def _cov6(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((6, 8))
    c = a @ a.T
    d = np.sqrt(np.diag(c))
    return c / np.outer(d, d) * np.outer(SIDE_SIG, SIDE_SIG)


class Harness:
    """The combiner node and a driver node (clock, both sides' baseline and diagnostics, attitude) in
    one context and executor; every input of the combiner pinned onto the driver's publishers."""

    def __init__(self, ros, overrides=(), stamp_clock=False):
        from insar_metrology.nodes.attributed import publisher_gid
        from insar_metrology.nodes.baseline_combiner import BaselineCombinerNode

        self.ctx = ros.init_context()
        self.ros = ros
        time_params = ([Parameter('combiner.clock', Parameter.Type.STRING, 'stamps')] if stamp_clock
                       else [Parameter('use_sim_time', Parameter.Type.BOOL, True)])
        self.node = BaselineCombinerNode(context=self.ctx, parameter_overrides=[*time_params, *overrides])
        d = self.driver = Node('driver', context=self.ctx, parameter_overrides=[])
        qos = 1000
        self.clock = d.create_publisher(Clock, '/clock', 10)
        self.side = {i: d.create_publisher(PoseWithCovarianceStamped, f'/side{i}/baseline', qos) for i in (1, 2)}
        self.side_diag = {i: d.create_publisher(DiagnosticArray, f'/side{i}/diagnostics', qos) for i in (1, 2)}
        self.att = d.create_publisher(Imu, '/attitude/body', qos)
        self.outputs, self.diags = [], []
        d.create_subscription(PoseWithCovarianceStamped, '/dual/baseline', self.outputs.append, qos)
        d.create_subscription(DiagnosticArray, '/dual/diagnostics', self.diags.append, qos)
        c = self.node
        if not stamp_clock:
            c.integrity.pin('/clock', publisher_gid(self.clock))
        for i in (1, 2):
            c.integrity.pin(c.topics[f'side{i}'], publisher_gid(self.side[i]))
            c.integrity.pin(c.topics[f'side{i}_diagnostics'], publisher_gid(self.side_diag[i]))
        c.integrity.pin(c.topics['attitude'], publisher_gid(self.att))
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.ex.add_node(d)
        # wait for discovery: the combiner's subscriptions and the driver's see each other
        clock = () if stamp_clock else (self.clock,)
        assert ros.spin_until(self.ex, lambda: all(p.get_subscription_count() >= 1 for p in
                                                   (*clock, self.att, *self.side.values(), *self.side_diag.values()))
                              and self.node.pub.get_subscription_count() >= 1, 20.0)

    def close(self):
        self.ex.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.driver.destroy_node()
        rclpy.try_shutdown(context=self.ctx)

    def set_clock(self, t_ns: int) -> None:
        from insar_metrology.nodes.convert import time_msg
        self.clock.publish(Clock(clock=time_msg(t_ns)))
        assert self.ros.spin_until(self.ex, lambda: self.node.get_clock().now().nanoseconds == t_ns, 10.0)

    def nominal(self, i: int):
        p = self.node.placements[i]
        from insar_metrology.core.frames import quat_from_dcm
        return p.nominal_m_ics.copy(), quat_from_dcm(p.nominal_dcm_ocs_from_ics.T)

    def send_side(self, i, t_ns, m, q, cov, frame='ics'):
        from insar_metrology.nodes.convert import time_msg
        msg = PoseWithCovarianceStamped()
        msg.header.stamp, msg.header.frame_id = time_msg(t_ns), frame
        p, o = msg.pose.pose.position, msg.pose.pose.orientation
        p.x, p.y, p.z = (float(v) for v in m)
        o.x, o.y, o.z, o.w = (float(v) for v in q)
        msg.pose.covariance = [float(v) for v in np.ravel(cov)]
        self.side[i].publish(msg)

    def send_att(self, t_ns, q, sigma=ARCSEC, frame='o', provided=True):
        from insar_metrology.nodes.convert import time_msg
        msg = Imu()
        msg.header.stamp, msg.header.frame_id = time_msg(t_ns), frame
        o = msg.orientation
        o.x, o.y, o.z, o.w = (float(v) for v in q)
        msg.orientation_covariance = [float(v) for v in (sigma ** 2 * np.eye(3)).ravel()]
        if not provided:
            msg.orientation_covariance[0] = -1.0
        msg.angular_velocity_covariance[0] = -1.0
        msg.linear_acceleration_covariance[0] = -1.0
        self.att.publish(msg)

    def send_side_state(self, i, state):
        msg = DiagnosticArray()
        msg.status = [DiagnosticStatus(name='estimator: baseline estimator', message=state,
                                       values=[KeyValue(key='state', value=state)])]
        self.side_diag[i].publish(msg)

    def received(self, stream, n):
        return self.ros.spin_until(self.ex, lambda: self.node.received[stream] >= n, 10.0)

    def last_values(self):
        return {kv.key: kv.value for kv in self.diags[-1].status[0].values}


@pytest.fixture
def harness(ros):
    h = Harness(ros)
    yield h
    h.close()


def test_a_triple_gives_the_composers_baseline_and_the_diagnostics(harness):
    from insar_metrology.budget.live import Composer

    h = harness
    rng = np.random.default_rng(5)
    t = 3 * NS
    h.set_clock(t)
    sides = {}
    for i in (1, 2):
        m, q = h.nominal(i)
        m = m + rng.normal(0.0, 1e-3, 3)
        cov = _cov6(i)
        sides[i] = (m, q, cov)
        h.send_side(i, t, m, q, cov)
    q_os = h.node.combiner.composer.nominal_attitude()
    h.send_att(t, q_os)
    assert h.ros.spin_until(h.ex, lambda: len(h.outputs) == 1 and len(h.diags) >= 1, 10.0)
    out = h.outputs[0]
    ref = Composer(h.node.combiner.composer.geometry, h.node.placements, h.node.combiner.composer.static,
                   h.node.settings).compose(sides[1], sides[2], (q_os, ARCSEC ** 2 * np.eye(3)), (3.0, 3.0, 3.0))
    assert out.header.frame_id == 'o' and (out.header.stamp.sec, out.header.stamp.nanosec) == (3, 0)
    p, o = out.pose.pose.position, out.pose.pose.orientation
    np.testing.assert_allclose([p.x, p.y, p.z], ref.baseline_o_m, rtol=0, atol=1e-12)
    assert (o.x, o.y, o.z, o.w) == (0.0, 0.0, 0.0, 1.0)
    C = np.reshape(out.pose.covariance, (6, 6))
    np.testing.assert_allclose(C[:3, :3], ref.covariance_o_m2, rtol=1e-12, atol=0)
    assert np.all(C[3:, :] == 0) and np.all(C[:, 3:] == 0)
    st = h.diags[-1].status[0]
    assert st.name == 'baseline_combiner' and st.message == 'OK' and st.level == DiagnosticStatus.OK
    v = h.last_values()
    assert v['state'] == 'OK' and v['reason'] == '' and v['published'] == '1'
    assert float(v['length_m']) == pytest.approx(ref.length_m, abs=1e-12)
    assert float(v['sigma_length_m']) == pytest.approx(ref.sigma_length_m, rel=1e-12)
    assert float(v['sigma_angle_rad']) == pytest.approx(ref.sigma_angle_rad, rel=1e-12)
    assert float(v['margin_length_m']) == pytest.approx(1e-3 - 1.6 * ref.sigma_length_m, rel=1e-12)
    assert float(v['margin_angle_rad']) == pytest.approx(2 * ARCSEC - 1.6 * ref.sigma_angle_rad, rel=1e-9)
    assert (v['stamp_side1_ns'], v['stamp_side2_ns'], v['stamp_attitude_ns']) == (str(t),) * 3
    assert (v['k_sigma'], v['requirement_length_m']) == ('1.6', '0.001')
    for key in ('angle_rad', 'sigma_angle_rad', 'margin_angle_rad', 'requirement_angle_rad', 'rejected',
                'received_side1', 'rejected_attitude', 'integrity'):
        assert key in v, key


def test_bad_inputs_are_counted_and_never_stop_the_node(harness):
    h = harness
    t = 2 * NS
    h.set_clock(t)
    m, q = h.nominal(1)
    cov = _cov6(1)
    bad_cov = cov.copy()
    bad_cov[0, 0] = -1e-6                                  # not PSD
    h.send_side(1, t, m, q, cov, frame='ics_wrong')        # wrong frame
    h.send_side(1, t, [np.nan, 0.0, 0.0], q, cov)          # NaN
    h.send_side(1, t, m, 2 * np.asarray(q), cov)           # not a unit quaternion
    h.send_side(1, t, m, q, bad_cov)                       # covariance not PSD
    h.send_side(1, 0, m, q, cov)                           # zero stamp
    h.send_att(t, [0.0, 0.0, 0.0, 1.0], frame='s')         # wrong frame
    h.send_att(t, [0.0, 0.0, 0.0, 1.0], provided=False)    # orientation not provided
    assert h.received('side1', 5) and h.received('attitude', 2)
    assert h.node.rejected == {'side1': 5, 'side2': 0, 'attitude': 2}
    assert h.node.callback_errors == 0 and h.outputs == []
    # and it still combines
    for i in (1, 2):
        mi, qi = h.nominal(i)
        h.send_side(i, t, mi, qi, _cov6(i))
    h.send_att(t, h.node.combiner.composer.nominal_attitude())
    assert h.ros.spin_until(h.ex, lambda: len(h.outputs) == 1, 10.0)
    assert h.last_values()['rejected'] == '7' or h.ros.spin_until(h.ex, lambda: h.last_values()['rejected'] == '7', 5)


def _triple(h, t_ns, sides=(1, 2), attitude=True):
    for i in sides:
        m, q = h.nominal(i)
        h.send_side(i, t_ns, m, q, _cov6(i))
    if attitude:
        h.send_att(t_ns, h.node.combiner.composer.nominal_attitude())


def test_a_stale_side_is_degraded_by_name_and_nothing_is_published(harness):
    h = harness
    for k in range(1, 5):                                   # 0.1 s apart: four triples
        t = k * NS // 10
        h.set_clock(t)
        _triple(h, t)
        assert h.ros.spin_until(h.ex, lambda k=k: len(h.outputs) == k, 10.0)
    # side 2 goes silent: side 1 and the attitude go on
    for k in range(5, 12):
        t = k * NS // 10
        h.set_clock(t)
        _triple(h, t, sides=(1,))
        assert h.received('side1', k) and h.received('attitude', k)
    assert h.ros.spin_until(h.ex, lambda: h.diags and h.last_values()['state'] == 'DEGRADED', 10.0)
    # no change of state, nothing published: the timer (combiner.diagnostics_period_s of the clock) says so
    n = len(h.diags)
    for k in range(12, 21):
        t = k * NS // 10
        h.set_clock(t)
        _triple(h, t, sides=(1,))
    assert h.ros.spin_until(h.ex, lambda: len(h.diags) > n, 10.0)
    v = h.last_values()
    assert v['reason'] == 'side2 stale' and h.diags[-1].status[0].level == DiagnosticStatus.WARN
    assert len(h.outputs) == 4 and v['published'] == '4'
    # the attitude stops too: both side 2 and the attitude stale -> COASTING
    for k in range(21, 28):
        t = k * NS // 10
        h.set_clock(t)
        _triple(h, t, sides=(1,), attitude=False)
    assert h.ros.spin_until(h.ex, lambda: h.last_values()['state'] == 'COASTING', 10.0)
    assert h.last_values()['reason'] == 'side2, attitude stale' and len(h.outputs) == 4


def test_a_coasting_side_estimator_is_not_paired(harness):
    h = harness
    t = NS
    h.set_clock(t)
    _triple(h, t)
    assert h.ros.spin_until(h.ex, lambda: len(h.outputs) == 1, 10.0)
    h.send_side_state(1, 'COASTING')
    assert h.ros.spin_until(h.ex, lambda: h.node.side_state[1] == 'COASTING', 10.0)
    for k in range(11, 16):
        t = k * NS // 10
        h.set_clock(t)
        _triple(h, t)                          # side 1's messages are predictions now
    assert h.ros.spin_until(h.ex, lambda: h.node.not_paired['side1'] == 5, 10.0)
    h.set_clock(16 * NS // 10)
    assert h.ros.spin_until(h.ex, lambda: h.last_values()['state'] == 'DEGRADED', 10.0)
    assert h.last_values()['reason'] == 'side1 stale' and len(h.outputs) == 1
    h.send_side_state(1, 'OK')                 # fused estimates again: paired again
    assert h.ros.spin_until(h.ex, lambda: h.node.side_state[1] == 'OK', 10.0)
    t = 17 * NS // 10
    h.set_clock(t)
    _triple(h, t)
    assert h.ros.spin_until(h.ex, lambda: len(h.outputs) == 2, 10.0)


def test_on_the_stamp_clock_the_inputs_time_drives_the_states_and_the_period(ros):
    """combiner.clock 'stamps' (the accelerated graph's combiner): no /clock subscription; the newest
    accepted input stamp is the time: a triple gives its output and the OK diagnostics, side 2
    silent while side 1 and the attitude go on gives DEGRADED 'side2 stale' once their stamps are
    stale_after_s past side 2's last, nothing published; the diagnostics every diagnostics_period_s
    of those stamps (no output: none in between); use_sim_time with it is refused."""
    from insar_metrology.nodes.baseline_combiner import BaselineCombinerNode
    from insar_metrology.nodes.params import ParameterError

    h = Harness(ros, stamp_clock=True)
    try:
        c = h.node
        assert '/clock' not in c.integrity.monitor.inputs and c.timer is None
        assert all(t != '/clock' for t, _ in c.get_subscriber_names_and_types_by_node('baseline_combiner', '/'))
        for k in range(1, 5):
            _triple(h, k * NS // 10)
            assert h.ros.spin_until(h.ex, lambda k=k: len(h.outputs) == k, 10.0)
        assert h.ros.spin_until(h.ex, lambda: h.diags and h.last_values()['state'] == 'OK', 10.0)
        n_ok = len(h.diags)                      # INITIALISING -> OK: one; nothing per output
        assert n_ok == 1 and h.last_values()['published'] == '1'
        for k in range(5, 8):                    # 0.7 - 0.4 = 0.3 s > stale_after_s (0.25 s): stale at 0.7 s
            _triple(h, k * NS // 10, sides=(1,))
            assert h.received('side1', k) and h.received('attitude', k)
        assert h.ros.spin_until(h.ex, lambda: h.last_values()['state'] == 'DEGRADED', 10.0)
        v = h.last_values()
        assert v['reason'] == 'side2 stale' and len(h.outputs) == 4 and v['published'] == '4'
        n = len(h.diags)
        for k in range(8, 20):                   # 1.2 s more of side 1 and attitude stamps, no change of state
            _triple(h, k * NS // 10, sides=(1,))
            assert h.received('side1', k)
        assert h.ros.spin_until(h.ex, lambda: len(h.diags) >= n + 2, 10.0)       # every 0.5 s of stamps
        assert len(h.diags) <= n + 3 and h.last_values()['state'] == 'DEGRADED' and len(h.outputs) == 4
        stamps = [d.header.stamp.sec * NS + d.header.stamp.nanosec for d in h.diags]
        assert stamps[-1] == 4 * NS // 10        # the last output's stamp
    finally:
        h.close()
    ctx = ros.init_context()
    try:
        with pytest.raises(ParameterError, match=r"combiner\.clock: 'stamps'.*use_sim_time"):
            BaselineCombinerNode(context=ctx, parameter_overrides=[
                Parameter('combiner.clock', Parameter.Type.STRING, 'stamps'),
                Parameter('use_sim_time', Parameter.Type.BOOL, True)])
    finally:
        rclpy.try_shutdown(context=ctx)


def test_a_bad_parameter_names_it(ros):
    from insar_metrology.nodes.baseline_combiner import BaselineCombinerNode
    from insar_metrology.nodes.params import ParameterError

    ctx = ros.init_context()
    try:
        with pytest.raises(ParameterError, match=r'parameter: combiner\.pair_tolerance_s: invalid value'):
            BaselineCombinerNode(context=ctx, parameter_overrides=[
                Parameter('combiner.pair_tolerance_s', Parameter.Type.DOUBLE, -1.0)])
        with pytest.raises(ParameterError, match=r"combiner\.rule: .*'nonsense'"):
            BaselineCombinerNode(context=ctx, parameter_overrides=[
                Parameter('combiner.rule', Parameter.Type.STRING, 'nonsense')])
        with pytest.raises(ParameterError, match=r'combiner\.geometry_file: nope\.yaml: no such file'):
            BaselineCombinerNode(context=ctx, parameter_overrides=[
                Parameter('combiner.geometry_file', Parameter.Type.STRING, 'nope.yaml')])
    finally:
        rclpy.try_shutdown(context=ctx)
