"""
``estimator``: paper A's baseline filter on the sensor topics, in real time.

Subscribes ``camera/led1..3`` and ``laser/reflector`` (never the truth).  Publishes, after every
fused measurement set (one stamp), ``baseline`` (``PoseWithCovarianceStamped``, frame ``ics``,
stamp = the measurements' acquisition time), and ``diagnostics`` (``DiagnosticArray``) every
second of its clock and at every change of state; each diagnostics message also carries, in
``fused_sets``, every set fused since the previous one (stamp, NIS and dof; in real time also the
stamp -> publication latency and this node's own share of it), so that a subscriber gets the NIS
of every update from the topic (:func:`format_fused_sets`, :func:`parse_fused_sets`).

Measurement sets.  The camera's three markers and the laser of one stamp arrive on four topics
in any order.  A stamp is fused, camera first and laser second (the order of the core
simulation), once every sensor expected at that stamp has delivered, or has delivered a later
stamp, or ``graph.max_wait_s`` (ROS clock) has passed since its first piece arrived.  Stamps are
fused in increasing order; a message older than the last fused stamp, a duplicate, a zero stamp,
a stamp more than ``graph.future_skew_s`` ahead of the clock (``graph.future_skew_realtime_s``
on the system clock), a wrong ``frame_id`` or a
non-finite field is rejected and counted, so a negative time step never reaches the filter.

Output integrity.  Before publishing, the estimate must be finite and its covariance positive
definite; otherwise nothing is published, the filter re-initialises from the next valid
measurements (state ``SAFE``) and diagnostics say so.

States (diagnostics ``message`` and ``state``; the state machine is :mod:`insar_metrology.core.health`,
which this node feeds with arrivals, accepted stamps, publications and integrity failures, and
asks on its housekeeping timer): ``INITIALISING`` until the first accepted update (nothing is
published before it); ``OK``; ``DEGRADED`` while a sensor is stale (its last accepted stamp older
than ``graph.sensor_timeout_s`` on the node's clock, or, on the wall clock, nothing on its topics
for longer than their QoS deadline, ``graph.deadline_periods`` sample periods: read from the
arrival times on the timer, not from the middleware's deadline events, which this node does not
subscribe to: the deadline stays offered and requested as a contract, and an EventsExecutor
cannot deadlock on a status event nobody takes); ``COASTING`` while no set has been fused and no sensor message
has arrived for ``graph.coast_after_s``: the node then publishes, at the nominal sample rate, the
prediction of the last estimate to now, stamped now, with its grown covariance (never the old
estimate as if it were fresh); ``SAFE`` after a failed integrity check, until the next published
estimate.

Load.  Parts faster than the configured rate (``graph.min_sample_spacing``) are dropped and
counted (``overruns_*``); at most ``graph.max_pending_stamps`` stamps wait for their set; DDS
queues are keep-last ``graph.qos_depth``; the node keeps no history: counters, and the fused sets
since the last diagnostics message (at most ``FUSED_SETS_MAX``; a full batch is published at
once).  Every callback runs under :meth:`EstimatorNode._guard`: an exception is counted
(``callback_errors``) and logged, never raised out of ``spin()``.
"""

from __future__ import annotations

import collections
import math
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped, PoseWithCovarianceStamped
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node

from insar_metrology.core import kalman
from insar_metrology.core.assembler import Overrun, PartRejected, TooLate
from insar_metrology.core.estimator import BaselineEstimator
from insar_metrology.core.fusion import FusionEngine
from insar_metrology.core.health import STATE_COASTING, STATE_DEGRADED, STATE_INIT, STATE_OK, STATE_SAFE, HealthMonitor
from insar_metrology.nodes.common import LED_TOPICS, TOPICS, reliable_qos, run_node, sensor_deadline_s, sensor_qos
from insar_metrology.nodes.convert import (FRAME_ATT, FRAME_EDM, MeasurementError, baseline_cdr, baseline_covariance,
                      cdr_to_point, image_point, time_msg)
from insar_metrology.nodes.integrity import NodeIntegrity
from insar_metrology.nodes.params import add_runtime_validation, declare_scenario

__all__ = ['EstimatorNode', 'FUSED_SETS_MAX', 'format_fused_sets', 'parse_fused_sets', 'incompatible_qos_text', 'main']

_HOUSEKEEPING_S = 0.02            # [s] release of waiting sets, state update
_LED_KEYS = tuple(f'led{j + 1}' for j in range(len(LED_TOPICS)))   # QoS event keys
_LEVEL = {STATE_INIT: DiagnosticStatus.OK, STATE_OK: DiagnosticStatus.OK,
          STATE_DEGRADED: DiagnosticStatus.WARN, STATE_COASTING: DiagnosticStatus.WARN,
          STATE_SAFE: DiagnosticStatus.ERROR}
FUSED_SETS_MAX = 256              # fused sets per diagnostics message (a full batch is sent at once)


def format_fused_sets(entries: list[tuple]) -> str:
    """
    The diagnostics value ``fused_sets``: one ``stamp_ns:nis:dof`` per fused set (real time:
    ``stamp_ns:nis:dof:latency_ns:processing_ns``), comma-separated; ``nis`` is the set's camera +
    laser NIS and ``dof`` their dof, ``latency_ns`` stamp -> publication and ``processing_ns`` the
    callback that took the set's last part -> publication [ns, wall clock].  Floats as ``repr``:
    :func:`parse_fused_sets` gives back the same values.
    """
    return ','.join(':'.join(repr(v) if isinstance(v, float) else str(v) for v in e) for e in entries)


def parse_fused_sets(text: str) -> list[tuple]:
    """
    The entries of a ``fused_sets`` value (:func:`format_fused_sets`): ``(stamp_ns, nis, dof)`` or
    ``(stamp_ns, nis, dof, latency_ns, processing_ns)``; raises ``ValueError`` naming the entry.
    """
    out = []
    for item in filter(None, text.split(',')):
        f = item.split(':')
        if len(f) not in (3, 5):
            raise ValueError(f'fused_sets entry {item!r}: expected stamp_ns:nis:dof[:latency_ns:processing_ns]')
        out.append((int(f[0]), float(f[1]), int(f[2]), *(int(v) for v in f[3:])))
    return out


def incompatible_qos_text(topic: str, policy: Any, cfg: Any, sensor: str) -> str:
    """The log line of an incompatible-QoS event on ``topic``: the policy by name, and what this node requests of it."""
    kind = str(getattr(policy, 'name', policy)).replace('RMW_QOS_POLICY_', '')
    need = {'RELIABILITY': 'this node requests reliable delivery: the sensors must offer RELIABLE',
            'DEADLINE': (f'with graph.deadline_periods = {cfg.graph.deadline_periods} the sensors must offer '
                         f'a deadline of at most {sensor_deadline_s(cfg, sensor)} s')}
    return (f'{topic}: a publisher offers an incompatible QoS ({kind}); no messages will arrive from it. '
            f'{need.get(kind, "The sensors must offer what this node requests")} (nodes.common.sensor_qos)')


class EstimatorNode(Node):
    """
    The onboard estimator; see the module docstring.

    It keeps no history (in process or not): what a runner reads, it reads from the topics.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('estimator', **kwargs)
        self.cfg = declare_scenario(self)
        self._build()
        add_runtime_validation(self, lambda: self.cfg, self._apply_runtime)
        qos = reliable_qos(self.cfg.graph.qos_depth)
        self.pub = self.create_publisher(PoseWithCovarianceStamped, TOPICS['baseline'], qos)
        self.diag_pub = self.create_publisher(DiagnosticArray, TOPICS['diagnostics'], qos)
        # graph integrity (nodes.integrity): only the samples of the publisher locked onto per topic
        # reach the callbacks; raw bytes, decoded by convert.cdr_to_point (see nodes.cdr)
        g = self.cfg.graph
        self.integrity = NodeIntegrity(self, relock_after_s=g.relock_after_s, hold_s=g.integrity_hold_s,
                                       poll_s=g.integrity_poll_s, outputs=(self.pub, self.diag_pub),
                                       on_change=lambda: self._guard(self._update_state))
        for j, topic in enumerate(LED_TOPICS):
            self.integrity.subscribe(PointStamped, topic, sensor_qos(self.cfg, 'camera'),
                                     lambda data, j=j: self._on_led(data, j),
                                     self._events('camera', f'led{j + 1}'), guard=self._guard)
        self.integrity.subscribe(PointStamped, TOPICS['laser'], sensor_qos(self.cfg, 'laser'), self._on_laser,
                                 self._events('laser', 'laser'), guard=self._guard)
        # One housekeeping timer (every timer on the ROS clock costs at each /clock update) whose
        # period divides the nominal sample period; by the node's clock it releases the sets
        # whose wait is over and updates the state every ~20 ms, coasts at the nominal sample
        # rate and publishes the diagnostics every second.  The decisions go by the clock, not
        # by counting ticks: a sim-time timer fires once when /clock jumps over several periods.
        sample = 1.0 / max(self.cfg.camera.rate_hz, self.cfg.laser.rate_hz)
        period = sample / math.ceil(sample / _HOUSEKEEPING_S - 1e-9)
        half = 0.5 * period
        self._every_ns = {'process': int((_HOUSEKEEPING_S - half) * 1e9), 'coast': int((sample - half) * 1e9),
                          'diagnostics': int((1.0 - half) * 1e9)}
        self._next_ns = dict.fromkeys(self._every_ns, -1)
        self.create_timer(period, self._on_housekeeping)
        self.get_logger().info(f'scenario {self.cfg.name}: {self.cfg.filter.kind} on the '
                               f'{self.cfg.simulation.measurement_model} measurement model')

    # ------------------------------------------------------------------ setup
    def _build(self) -> None:
        cfg = self.cfg
        self.engine = FusionEngine(cfg, part_names=LED_TOPICS + (TOPICS['laser'],))
        self.f = cfg.camera.focal_length_m
        # the state machine (core.health): this node feeds it and publishes what it says
        self.health = HealthMonitor(cfg.graph.sensor_timeout_s, cfg.graph.coast_after_s,
                                    silence_s={s: sensor_deadline_s(cfg, s) for s in ('camera', 'laser')})
        self.published = 0                                      # every baseline message
        self.coasted = 0                                        # of which predictions (COASTING)
        self.superseded = 0                                     # estimates not published: not newer than the last output
        self.last_output_ns = -1                                # the stamp of the last baseline message [ns]
        self.invalid = collections.Counter()
        self.overruns = collections.Counter()
        self.received = collections.Counter()
        self.incompatible_qos = 0
        self.callback_errors = 0
        # the sets fused since the last diagnostics message (format_fused_sets), at most FUSED_SETS_MAX
        self.fused_sets: list[tuple] = []
        self.diagnostics_published = 0
        self.last_event = None
        self._realtime = cfg.graph.clock == 'realtime'

    @property
    def est(self) -> BaselineEstimator:
        """The filter (:class:`BaselineEstimator`) inside the fusion engine."""
        return self.engine.est

    @property
    def last_fused_ns(self) -> int:
        return self.engine.last_fused_ns

    def _apply_runtime(self, cfg) -> None:
        """Apply validated run-time changes of the gate settings (the filter state is kept)."""
        self.cfg = cfg
        f = cfg.filter
        model = self.engine.model
        model.gate = kalman.ChiSquareGate(f.gate_probability) if f.gate_enabled else None
        model.lockout_count, model.lockout_action = f.lockout_count, f.lockout_action
        model.lockout_widen = f.lockout_widen
        self.est.guard = kalman.LockoutGuard(f.lockout_count, f.lockout_action, f.lockout_widen)

    def _events(self, sensor: str, topic: str) -> SubscriptionEventCallbacks:
        """
        The one QoS event this node takes on a sensor topic: an incompatible QoS (no message would
        ever arrive).  Missed deadlines and lost messages are not taken (module docstring).
        """
        def on_incompatible(info) -> None:
            self.incompatible_qos += 1
            self.get_logger().error(incompatible_qos_text(topic, info.last_policy_kind, self.cfg, sensor))

        return SubscriptionEventCallbacks(incompatible_qos=lambda info: self._guard(on_incompatible, info))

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
        if isinstance(err, TooLate):                 # counted by the engine (too_late_*)
            counter, kind = self.engine.too_late, 'too late'
        else:
            counter, kind = (self.overruns, 'overrun') if isinstance(err, Overrun) else (self.invalid, 'rejected')
            counter[sensor] += 1
        if counter[sensor] <= 10 or counter[sensor] % 1000 == 0:
            self.get_logger().warning(f'{kind} {sensor} message ({counter[sensor]} so far): {err}')

    def _arrived(self, topic: str, now: int) -> None:
        self.health.arrived(topic, now)

    def _on_led(self, data: bytes, j: int) -> None:
        what = LED_TOPICS[j]
        now = self._now_ns()                 # one clock reading per message
        self.received['camera'] += 1
        self._arrived(_LED_KEYS[j], now)
        try:
            t_ns, p = cdr_to_point(data, FRAME_ATT, what)
            self.engine.add_marker(j, t_ns, image_point(p, self.f, what), now)
        except (MeasurementError, PartRejected) as err:
            self._reject('camera', err)
            return
        self.health.accepted('camera', t_ns)
        self._process(now)

    def _on_laser(self, data: bytes) -> None:
        now = self._now_ns()
        self.received['laser'] += 1
        self._arrived('laser', now)
        try:
            t_ns, v = cdr_to_point(data, FRAME_EDM, TOPICS['laser'])
            self.engine.add_laser(t_ns, v, now)
        except (MeasurementError, PartRejected) as err:
            self._reject('laser', err)
            return
        self.health.accepted('laser', t_ns)
        self._process(now)

    def _on_housekeeping(self) -> None:
        now = self._now_ns()
        # due when its time has come, or when the clock went back (a sim restart, a bag loop)
        due = [k for k, t in self._next_ns.items() if now >= t or t - now > self._every_ns[k]]
        for k in due:
            self._next_ns[k] = now + self._every_ns[k]
        if 'process' in due:
            self._guard(self._on_timer)
        if 'coast' in due:
            self._guard(self._on_coast_timer)
        if 'diagnostics' in due:
            self._guard(self._publish_diagnostics, self.last_fused_ns)

    def _on_timer(self) -> None:
        now = self._now_ns()
        self._process(now)
        self._update_state(now)

    def destroy_node(self) -> None:
        self.integrity.destroy()
        super().destroy_node()

    @property
    def state(self) -> str:
        """The health state (:mod:`insar_metrology.core.health`)."""
        return self.health.state

    def _coasting(self, now_ns: int) -> bool:
        """No set fused and no sensor message for ``graph.coast_after_s`` (after the first update)."""
        return self.health.coasting(now_ns, self.engine.initialised, self.last_fused_ns)

    def _on_coast_timer(self) -> None:
        """While coasting: publish the prediction to now, stamped now, with its grown covariance."""
        now = self._now_ns()
        if self.state == STATE_SAFE or not self._coasting(now):
            return
        event = self.engine.coast(now)
        if event is None:
            return
        if event.safe_reason:
            self._enter_safe(event)
            return
        if now <= self.last_output_ns:                       # (a clock that went back: never an older stamp)
            return
        cov = baseline_covariance(event.output)
        self.pub.publish(baseline_cdr(event.output, now, cov))
        self.last_output_ns = now
        self.published += 1
        self.coasted += 1
        self._update_state(now)

    # ------------------------------------------------------------------ fusion
    def _process(self, now: int) -> None:
        """Fuse the complete sets; ``now``: the node's clock [ns] when the callback began."""
        for event in self.engine.release(now):
            self.last_event = event
            entry = (event.t_ns,) + event.nis_total
            for sensor in ('camera', 'laser'):       # the fault tests' verdicts (core.faults)
                self.health.faulted(sensor, event.faults.get(sensor, ''))
            unisolated = self.engine.unisolated
            self.health.unisolated_alarms('; '.join(unisolated[s] for s in sorted(unisolated)))
            if event.safe_reason:
                self._enter_safe(event)
            elif event.output is not None:
                entry += self._publish(event.t_ns, event.output, now)
            self.fused_sets.append(entry)
            if len(self.fused_sets) >= FUSED_SETS_MAX:
                self._publish_diagnostics(self.last_fused_ns)

    def _enter_safe(self, event) -> None:
        self.health.integrity_failed()
        self.get_logger().error(f'output integrity check failed ({event.safe_reason}): not '
                                'published; re-initialising from the next valid measurements')
        self._publish_diagnostics(event.t_ns)

    def _publish(self, t_ns: int, out, now: int) -> tuple[int, ...]:
        """
        Publish an estimate; real time: ``(stamp -> publication, now -> publication)`` [ns], else ().
        Not one stamped at or before the last output (sets fused after coasted predictions stamped
        later: the output's stamps only increase), counted as ``superseded``.
        """
        if t_ns <= self.last_output_ns:
            self.superseded += 1
            return ()
        cov = baseline_covariance(out)
        self.pub.publish(baseline_cdr(out, t_ns, cov))
        self.last_output_ns = t_ns
        timing = ()
        if self._realtime:
            published_ns = time.time_ns()
            timing = (published_ns - t_ns, published_ns - now)
        self.published += 1
        before = self.state
        self.health.published()
        self._update_state(now)
        if self.state != before:
            self._publish_diagnostics(t_ns)
        return timing

    # ------------------------------------------------------------------ health
    def sensor_ages_s(self, now: int | None = None) -> dict:
        """sensor -> age of its last accepted stamp at ``now`` (default: the clock now) [s]."""
        return self.health.sensor_ages_s(self._now_ns() if now is None else now)

    def stale_sensors(self, now: int | None = None) -> dict:
        """sensor -> why it is stale ('timeout' by stamp age, 'silent' by arrival age), stale ones only."""
        return self.health.stale_sensors(self._now_ns() if now is None else now,
                                         self.engine.assembler.expected_markers)

    def _update_state(self, now: int | None = None) -> None:
        now = self._now_ns() if now is None else now
        self.health.integrity_flagged('; '.join(self.integrity.monitor.input_reasons(now)))
        if self.health.update(now, self.engine.initialised, self.last_fused_ns,
                              self.engine.assembler.expected_markers):
            self._publish_diagnostics(self.last_fused_ns)

    def diagnostics_values(self) -> dict:
        e = self.est
        ev = self.last_event
        nis = ev.nis if ev is not None else {'camera': float('nan'), 'laser': float('nan')}
        dof = ev.dof if ev is not None else {'camera': 0, 'laser': 0}
        ages = self.sensor_ages_s()
        return {
            'state': self.state,
            'stamp_ns': self.last_fused_ns,
            'updates_camera': e.updates['camera'], 'updates_laser': e.updates['laser'],
            'gate_rejections_camera': e.rejections['camera'], 'gate_rejections_laser': e.rejections['laser'],
            'invalid_camera': self.invalid['camera'], 'invalid_laser': self.invalid['laser'],
            'nis_camera': nis['camera'], 'nis_laser': nis['laser'],
            'dof_camera': dof['camera'], 'dof_laser': dof['laser'],
            'age_camera_s': ages['camera'], 'age_laser_s': ages['laser'],
            'age_estimate_s': ((self._now_ns() - self.last_fused_ns) * 1e-9 if self.last_fused_ns >= 0
                               else float('inf')),
            'stale': ','.join(f'{s}:{why}' for s, why in sorted(self.stale_sensors().items())),
            'overruns_camera': self.overruns['camera'], 'overruns_laser': self.overruns['laser'],
            'stale_events_camera': self.health.stale_events['camera'],
            'stale_events_laser': self.health.stale_events['laser'],
            'faults': '; '.join(self.health.faults[s] for s in sorted(self.health.faults)),
            'fault_events_camera': self.health.fault_events['camera'],
            'fault_events_laser': self.health.fault_events['laser'],
            'unisolated': '; '.join(self.engine.unisolated[s] for s in sorted(self.engine.unisolated)),
            'bias_hypotheses': '; '.join(f'{name} p {w:.2f}' for name, w in sorted(self.engine.hypotheses.items())),
            'hypothesis_outputs': self.engine.hypothesis_outputs,
            'incompatible_qos': self.incompatible_qos,
            'reinits': e.reinits, 'safe_entries': self.engine.safe_entries,
            'ceiling_hits': e.ceiling_hits,
            'callback_errors': self.callback_errors, 'published': self.published,
            'coasted': self.coasted, 'superseded': self.superseded,
            'pending_stamps': len(self.engine.assembler.pending),
            'pending_overflows': self.engine.assembler.overflows,
            **self.integrity.values({'camera': LED_TOPICS, 'laser': (TOPICS['laser'],)}),
            'late_camera': self.engine.assembler.late_parts['camera'],
            'late_laser': self.engine.assembler.late_parts['laser'],
            'too_late_camera': self.engine.too_late['camera'], 'too_late_laser': self.engine.too_late['laser'],
            'refilters': self.engine.refilters, 'refiltered_sets': self.engine.refiltered_sets,
        }

    def flush_diagnostics(self) -> None:
        """Publish the diagnostics now (a runner ending a run: the last sets' ``fused_sets``)."""
        self._publish_diagnostics(self.last_fused_ns)

    def _publish_diagnostics(self, t_ns: int) -> None:
        status = DiagnosticStatus(level=_LEVEL[self.state], name=f'{self.get_name()}: baseline estimator',
                                  message=self.state, hardware_id='insar_metrology')
        status.values = [KeyValue(key=k, value=str(v)) for k, v in self.diagnostics_values().items()]
        status.values.append(KeyValue(key='fused_sets', value=format_fused_sets(self.fused_sets)))
        self.fused_sets.clear()
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = time_msg(max(t_ns, 0))
        self.diag_pub.publish(msg)
        self.diagnostics_published += 1


def main(argv: list[str] | None = None) -> int:
    return run_node(EstimatorNode, 'estimator', argv)


if __name__ == '__main__':
    raise SystemExit(main())
