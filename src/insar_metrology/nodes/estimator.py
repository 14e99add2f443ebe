"""
``estimator``: paper A's baseline filter on the sensor topics, in real time.

Subscribes ``camera/led1..3`` and ``laser/reflector`` (never the truth).  Publishes, after every
fused measurement set (one stamp), ``baseline`` (``PoseWithCovarianceStamped``, frame ``ics``,
stamp = the measurements' acquisition time), and ``diagnostics`` (``DiagnosticArray``) every
second of its clock and at every change of state.

Measurement sets.  The camera's three markers and the laser of one stamp arrive on four topics
in any order.  A stamp is fused, camera first and laser second (the order of the core
simulation), once every sensor expected at that stamp has delivered, or has delivered a later
stamp, or ``graph.max_wait_s`` (ROS clock) has passed since its first piece arrived.  Stamps are
fused in increasing order; a message older than the last fused stamp, a duplicate, a zero stamp,
a stamp more than ``graph.future_skew_s`` ahead of the clock, a wrong ``frame_id`` or a
non-finite field is rejected and counted, so a negative time step never reaches the filter.

Output integrity.  Before publishing, the estimate must be finite and its covariance positive
definite; otherwise nothing is published, the filter re-initialises from the next valid
measurements (state ``SAFE``) and diagnostics say so.
"""

from __future__ import annotations

import collections
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped, PoseWithCovarianceStamped
from rclpy.node import Node

from ..core import kalman
from ..core.assembler import MeasurementAssembler, PartRejected
from ..core.estimator import BaselineEstimator, FilterModel
from .common import LED_TOPICS, TOPICS, reliable_qos, run_node
from .convert import FRAME_ATT, FRAME_EDM, MeasurementError, baseline_to_msg, point_to_array, time_msg
from .params import add_runtime_validation, declare_scenario

__all__ = ['EstimatorNode', 'main']

STATE_INIT, STATE_OK, STATE_DEGRADED, STATE_SAFE = 'INITIALISING', 'OK', 'DEGRADED', 'SAFE'
_LEVEL = {STATE_INIT: DiagnosticStatus.OK, STATE_OK: DiagnosticStatus.OK,
          STATE_DEGRADED: DiagnosticStatus.WARN, STATE_SAFE: DiagnosticStatus.ERROR}


class EstimatorNode(Node):
    """The onboard estimator; see the module docstring."""

    def __init__(self, **kwargs) -> None:
        super().__init__('estimator', **kwargs)
        self.cfg = declare_scenario(self)
        self._build()
        add_runtime_validation(self, lambda: self.cfg, self._apply_runtime)
        qos = reliable_qos(self.cfg.graph.qos_depth)
        for j, topic in enumerate(LED_TOPICS):
            self.create_subscription(PointStamped, topic, lambda msg, j=j: self._guard(self._on_led, msg, j), qos)
        self.create_subscription(PointStamped, TOPICS['laser'], lambda msg: self._guard(self._on_laser, msg), qos)
        self.pub = self.create_publisher(PoseWithCovarianceStamped, TOPICS['baseline'], qos)
        self.diag_pub = self.create_publisher(DiagnosticArray, TOPICS['diagnostics'], qos)
        self.create_timer(0.02, lambda: self._guard(self._on_timer))
        self.create_timer(1.0, lambda: self._guard(self._publish_diagnostics, self.last_fused_ns))
        self.get_logger().info(f'scenario {self.cfg.name}: {self.cfg.filter.kind} on the '
                               f'{self.cfg.simulation.measurement_model} measurement model')

    # ------------------------------------------------------------------ setup
    def _build(self) -> None:
        cfg = self.cfg
        self.model = FilterModel.from_config(cfg)
        self.est = BaselineEstimator(self.model)
        # warm up what is computed lazily (Phi(dt), Q(dt), chi^2 quantiles), so that the first
        # measurements are not late
        self.model.discretise(cfg.simulation.dt_s)
        if self.model.gate is not None:
            for dim in range(1, 10):
                self.model.gate.threshold(dim)
        self.dt_ns = int(round(cfg.simulation.dt_s * 1e9))
        self.every = {'camera': max(1, int(round(1.0 / (cfg.camera.rate_hz * cfg.simulation.dt_s)))),
                      'laser': max(1, int(round(1.0 / (cfg.laser.rate_hz * cfg.simulation.dt_s))))}
        self.f = cfg.camera.focal_length_m
        self.origin_ns = None           # filter time 0 = first fused stamp - dt
        self.assembler = MeasurementAssembler(
            self.dt_ns, self.every, int(cfg.graph.max_wait_s * 1e9), int(cfg.graph.future_skew_s * 1e9))
        self.last_fused_ns = -1
        self.last_seen_ns = {'camera': None, 'laser': None}      # stamp of the last accepted message
        self.state = STATE_INIT
        self.published = 0
        self.invalid = collections.Counter()
        self.late = 0
        self.callback_errors = 0
        self.safe_entries = 0
        self.latencies_ns = collections.deque(maxlen=100_000)
        # per fused stamp: (stamp_ns, NIS camera + laser, their dof), for in-process monitors
        self.nis_history = collections.deque(maxlen=1_000_000)
        # (stamp_ns, m, M, covariance as published) of every estimate, for in-process runners
        self.output_history = collections.deque(maxlen=1_000_000)
        self.received = collections.Counter()
        self._out_msg = PoseWithCovarianceStamped()
        self.last_nis = {'camera': float('nan'), 'laser': float('nan')}
        self.last_dof = {'camera': 0, 'laser': 0}

    def _apply_runtime(self, cfg) -> None:
        """Apply validated run-time changes of the gate settings (the filter state is kept)."""
        self.cfg = cfg
        f = cfg.filter
        self.model.gate = kalman.ChiSquareGate(f.gate_probability) if f.gate_enabled else None
        self.model.lockout_count, self.model.lockout_action = f.lockout_count, f.lockout_action
        self.model.lockout_widen = f.lockout_widen
        self.est.guard = kalman.LockoutGuard(f.lockout_count, f.lockout_action, f.lockout_widen)

    def _guard(self, fn, *args) -> None:
        """Run a callback; an exception is counted and logged, never raised out of spin()."""
        try:
            fn(*args)
        except Exception as err:  # noqa: BLE001  (the node must survive any callback failure)
            self.callback_errors += 1
            self.get_logger().error(f'callback {getattr(fn, "__name__", fn)} failed: '
                                    f'{type(err).__name__}: {err}')

    # ------------------------------------------------------------------ input
    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def _reject(self, sensor: str, err: Exception) -> None:
        self.invalid[sensor] += 1
        if self.invalid[sensor] <= 10 or self.invalid[sensor] % 1000 == 0:
            self.get_logger().warning(f'rejected {sensor} message ({self.invalid[sensor]} so far): {err}')

    def _on_led(self, msg: PointStamped, j: int) -> None:
        what = f'camera/led{j + 1}'
        self.received['camera'] += 1
        try:
            t_ns, p = point_to_array(msg, FRAME_ATT, what)
            if abs(p[1] + self.f) > 1e-9 * max(1.0, self.f):
                raise MeasurementError(f'{what}: point.y is {p[1]!r}, expected -f = {-self.f!r} '
                                       '(an image point on the focal plane)')
            self.assembler.add_marker(j, t_ns, (p[0], p[2]), self._now_ns())
        except (MeasurementError, PartRejected) as err:
            self._reject('camera', err)
            return
        self.last_seen_ns['camera'] = t_ns
        self._process()

    def _on_laser(self, msg: PointStamped) -> None:
        self.received['laser'] += 1
        try:
            t_ns, v = point_to_array(msg, FRAME_EDM, 'laser/reflector')
            self.assembler.add_laser(t_ns, v, self._now_ns())
        except (MeasurementError, PartRejected) as err:
            self._reject('laser', err)
            return
        self.last_seen_ns['laser'] = t_ns
        self._process()

    def _on_timer(self) -> None:
        self._process()
        self._update_state()

    # ------------------------------------------------------------------ fusion
    def _process(self) -> None:
        for mset in self.assembler.release(self._now_ns()):
            self._fuse(mset)

    def _fuse(self, mset) -> None:
        t_ns = mset.t_ns
        if self.origin_ns is None:
            self.origin_ns = t_ns - self.dt_ns
            self.est.reset(0.0)
        t = (t_ns - self.origin_ns) * 1e-9
        self.last_fused_ns = t_ns
        self.last_dof = {'camera': 0, 'laser': 0}
        accepted = False
        if mset.markers:
            xy, visible = mset.camera_arrays()
            res = self.est.update_camera(t, xy, visible)
            self.last_nis['camera'], self.last_dof['camera'] = res.nis, res.dim
            accepted |= res.accepted
        if mset.laser is not None:
            res = self.est.update_laser(t, mset.laser)
            self.last_nis['laser'], self.last_dof['laser'] = res.nis, res.dim
            accepted |= res.accepted
        self.nis_history.append((t_ns, sum(self.last_nis[s] for s in self.last_nis if self.last_dof[s]),
                                 sum(self.last_dof.values())))
        if self.state == STATE_INIT and not accepted:
            return                      # publish nothing until the first valid update
        self._publish(t_ns)

    def _publish(self, t_ns: int) -> None:
        out = self.est.output()
        ok = bool(np.all(np.isfinite(self.est.x)) and np.all(np.isfinite(self.est.P))
                  and _positive_definite(out.error_cov))
        if not ok:
            self._enter_safe_state('estimate or covariance not finite / not positive definite')
            return
        msg = baseline_to_msg(out, t_ns, self._out_msg)
        self.pub.publish(msg)
        self.published += 1
        self.output_history.append((t_ns, out.m, out.M, np.asarray(msg.pose.covariance).reshape(6, 6)))
        if self.cfg.graph.clock == 'realtime':
            self.latencies_ns.append(time.time_ns() - t_ns)
        before = self.state
        if self.state in (STATE_INIT, STATE_SAFE):
            self.state = STATE_OK
        self._update_state()
        if self.state != before:
            self._publish_diagnostics(t_ns)

    def _enter_safe_state(self, reason: str) -> None:
        self.safe_entries += 1
        self.state = STATE_SAFE
        self.get_logger().error(f'output integrity check failed ({reason}): not published; '
                                're-initialising from the next valid measurements')
        self.origin_ns = None
        self.est = BaselineEstimator(self.model)
        self._publish_diagnostics(self.last_fused_ns)

    # ------------------------------------------------------------------ health
    def sensor_ages_s(self) -> dict:
        now = self._now_ns()
        return {s: (now - t) * 1e-9 if t is not None else float('inf') for s, t in self.last_seen_ns.items()}

    def _update_state(self) -> None:
        if self.state in (STATE_INIT, STATE_SAFE):
            return
        stale = any(age > self.cfg.graph.sensor_timeout_s for age in self.sensor_ages_s().values())
        new = STATE_DEGRADED if stale else STATE_OK
        if new != self.state:
            self.state = new
            self._publish_diagnostics(self.last_fused_ns)

    def diagnostics_values(self) -> dict:
        e = self.est
        ages = self.sensor_ages_s()
        return {
            'state': self.state,
            'stamp_ns': self.last_fused_ns,
            'updates_camera': e.updates['camera'], 'updates_laser': e.updates['laser'],
            'gate_rejections_camera': e.rejections['camera'], 'gate_rejections_laser': e.rejections['laser'],
            'invalid_camera': self.invalid['camera'], 'invalid_laser': self.invalid['laser'],
            'nis_camera': self.last_nis['camera'], 'nis_laser': self.last_nis['laser'],
            'dof_camera': self.last_dof['camera'], 'dof_laser': self.last_dof['laser'],
            'age_camera_s': ages['camera'], 'age_laser_s': ages['laser'],
            'reinits': e.reinits, 'safe_entries': self.safe_entries,
            'callback_errors': self.callback_errors, 'published': self.published,
            'pending_stamps': len(self.assembler.pending),
        }

    def _publish_diagnostics(self, t_ns: int) -> None:
        status = DiagnosticStatus(level=_LEVEL[self.state], name=f'{self.get_name()}: baseline estimator',
                                  message=self.state, hardware_id='insar_metrology')
        status.values = [KeyValue(key=k, value=str(v)) for k, v in self.diagnostics_values().items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = time_msg(max(t_ns, 0))
        self.diag_pub.publish(msg)


def _positive_definite(C: np.ndarray) -> bool:
    """Symmetric (to 1e-9 relative) and Cholesky-factorable."""
    if np.abs(C - C.T).max() > 1e-9 * np.abs(C).max():
        return False
    try:
        np.linalg.cholesky(C)
    except np.linalg.LinAlgError:
        return False
    return True


def main(argv: list[str] | None = None) -> int:
    return run_node(EstimatorNode, 'estimator', argv)


if __name__ == '__main__':
    raise SystemExit(main())
