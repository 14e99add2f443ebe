"""
``baseline_combiner``: paper B's dual-side baseline, live (issue #16), thin glue over the ROS-free
:class:`insar_metrology.budget.live.Combiner` (pairing, eqs 1-4, the covariance, the states).

Root namespace.  Subscribes ``<side>/baseline`` of both sides (``PoseWithCovarianceStamped``: each
side's estimator, ``m_hat`` in ICS, the orientation of OCS in ICS, the 6x6 covariance), their
``<side>/diagnostics`` (only the estimator's ``state``: while a side's estimator is ``COASTING`` its
``baseline`` messages are predictions stamped at their publication, not measurements, and are not
paired; ``SAFE`` likewise) and ``attitude/body`` (``sensor_msgs/Imu``, the star sensor's ``R_OS``).
Each side is placed on paper B's fitted B-T link by :func:`~insar_metrology.budget.live.placement`
(the side's nominal baseline length ``|m|`` and nominal ``M``, of the estimator's nominal geometry:
``geometry.m_ics_m`` along ICS +y, as ``offline.dual`` places them).  Publishes (``msgs_spec/topics.yaml``, ``body_topics``):

- ``dual/baseline`` (``PoseWithCovarianceStamped``, frame ``o``): position = ``T_A1A2`` in O axes
  [m], orientation identity, covariance 6x6 row-major with the position block the combined 3x3
  [m^2] and the rotation block zero (not estimated: the baseline is a vector); stamp = the side-1
  stamp of the triple;
- ``dual/diagnostics`` (``DiagnosticArray``, one status ``baseline_combiner``): level OK
  (INITIALISING, OK), WARN (DEGRADED, COASTING), ERROR (SAFE); message = the state; values: state,
  reason, L, J with their sigma and margins, the requirement, the three stamps of the last output,
  counts.  At every change of state and every ``combiner.diagnostics_period_s`` of the combiner's
  time (diagnostic_updater style: not with every output, whose sigma_L, sigma_J are those of its
  own 3 x 3), so a stale side shows (DEGRADED, naming it) while nothing is published.

The combiner's time (staleness, the period): the node's clock (``use_sim_time`` for a sim clock), or
with ``combiner.clock: stamps`` the newest stamp of its accepted inputs (the launcher's choice on the
accelerated clock: every input is stamped on the sim clock, and the node then has no ``/clock``
subscription, nor a timer; ``use_sim_time`` must be false).

A stale side (no estimate for ``combiner.stale_after_s``): DEGRADED naming it, **nothing is
published** (no propagated estimate); both sides or the attitude stale: COASTING, nothing published
(:mod:`insar_metrology.budget.live`, "Pairing and states").  Never paired further apart than
``combiner.pair_tolerance_s``.

A bad input message (wrong frame, NaN, a non-unit quaternion, a covariance not PSD, a zero stamp)
is counted (``rejected_*``) and logged, never raised; every callback runs under a guard
(``callback_errors``), like the estimator's.

Parameters: ``combiner.*`` of :class:`~insar_metrology.core.config.CombinerConfig` (the dual-side
file's ``combiner:`` block, the one home of those defaults) and of :class:`CombinerNodeConfig` (what
only the node needs: the geometry and allocation files, the rule, the sides' namespaces and mast
lengths, the diagnostics period, its time), and the scenario parameters (``graph.qos_depth``, graph
integrity; the nominal geometry of the sides: ``geometry.*``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from sensor_msgs.msg import Imu

from insar_metrology.budget.allocation import DEFAULT_RULE, RULES, load_allocation
from insar_metrology.budget.geometry import load_dual_side
from insar_metrology.budget.live import Combiner, CombinerSettings, placement
from insar_metrology.core.config import CombinerConfig
from insar_metrology.core.configtools import ConfigError, field_specs, from_mapping, spec
from insar_metrology.core.estimator import FilterModel
from insar_metrology.core.health import STATE_COASTING, STATE_DEGRADED, STATE_INIT, STATE_OK, STATE_SAFE
from insar_metrology.core.integrity import InputLock
from insar_metrology.core.resources import config_path
from insar_metrology.nodes import cdr
from insar_metrology.nodes.common import BODY_TOPICS, TOPICS, reliable_qos, run_node
from insar_metrology.nodes.convert import FRAME_ICS, cdr_to_diagnostics, cdr_to_imu, cdr_to_pose_with_covariance
from insar_metrology.nodes.integrity import NodeIntegrity
from insar_metrology.nodes.params import ParameterError, _descriptor, _nest, _ros_default, declare_scenario

__all__ = ['BaselineCombinerNode', 'CombinerNodeConfig', 'PREFIX', 'STATUS_NAME', 'FRAME_O', 'CLOCKS',
           'CLOCK_NODE', 'CLOCK_STAMPS',
           'declare_combiner', 'dual_baseline_values', 'main']

PREFIX = 'combiner'              # parameter prefix of CombinerConfig and CombinerNodeConfig
STATUS_NAME = 'baseline_combiner'
FRAME_O = 'o'                    # the orbit frame (as attitude/body's)
_LEVEL = {STATE_INIT: DiagnosticStatus.OK, STATE_OK: DiagnosticStatus.OK,
          STATE_DEGRADED: DiagnosticStatus.WARN, STATE_COASTING: DiagnosticStatus.WARN,
          STATE_SAFE: DiagnosticStatus.ERROR}
_NOT_PAIRED_STATES = (STATE_COASTING, STATE_SAFE)     # a side estimator's states whose output is no measurement
_ZERO3, _ZERO18 = (0.0,) * 3, (0.0,) * 18     # dual/baseline's covariance: the rotation rows and columns
_STAMPS_KEPT = 256               # stamp [s] -> [ns] entries kept per stream (exact stamps in the output)
CLOCK_NODE, CLOCK_STAMPS = 'node', 'stamps'    # combiner.clock: the node's clock, or its inputs' stamps
CLOCKS = (CLOCK_NODE, CLOCK_STAMPS)


@dataclass(frozen=True)
class CombinerNodeConfig:
    """What only the node needs (``combiner.*`` parameters beside :class:`CombinerConfig`'s)."""

    geometry_file: str = spec('dual_side.yaml',
                              doc="paper B's dual-side geometry (budget.geometry): a path, or a file of "
                                  "the package's config/ directory")
    allocation_file: str = spec('budget_paper_b.yaml',
                                doc='the static allocation (budget.allocation; its B-T measurement column '
                                    'is dropped: the estimators supply it): a path or a file of config/')
    rule: str = spec(DEFAULT_RULE, choices=RULES, doc='how the allocation becomes variances (budget.allocation)')
    side1_namespace: str = spec('side1', doc='namespace of side 1 (+Y arm): its baseline is <ns>/baseline')
    side2_namespace: str = spec('side2', doc='namespace of side 2 (-Y arm)')
    side1_mast_length_m: float = spec(0.0, unit='m', range=(0.0, 1000.0),
                                      doc="side 1's nominal baseline length |m| for its placement; 0: the "
                                          "scenario's (|geometry.m_ics_m|)")
    side2_mast_length_m: float = spec(0.0, unit='m', range=(0.0, 1000.0),
                                      doc="side 2's nominal baseline length; 0: the scenario's")
    diagnostics_period_s: float = spec(0.5, unit='s', range=(0.0, 1e6), lo_open=True,
                                       doc='dual/diagnostics at least this often (of the combiner\'s time, '
                                           'see clock)')
    clock: str = spec(CLOCK_NODE, choices=CLOCKS,
                      doc="the combiner's time (staleness, the diagnostics period): 'node', the node's "
                          "clock (use_sim_time for a sim clock); 'stamps', the newest stamp of its "
                          'accepted inputs (an accelerated graph, which then needs no /clock subscription)')


def declare_combiner(node: Node) -> tuple[CombinerConfig, CombinerNodeConfig]:
    """Declare the ``combiner.*`` parameters on ``node``; both blocks validated (errors name the key)."""
    out = []
    for cls in (CombinerConfig, CombinerNodeConfig):
        flat = {}
        for name, tp, default, meta in field_specs(cls):
            full = f'{PREFIX}.{name}'
            try:
                flat[name] = node.declare_parameter(full, _ros_default(tp, default), _descriptor(full, tp, meta)).value
            except InvalidParameterTypeException as err:
                raise ParameterError(f'parameter: {full}: wrong type: {err}') from None
            except InvalidParameterValueException as err:
                raise ParameterError(f'parameter: {full}: invalid value: {err}') from None
        try:
            out.append(from_mapping(cls, _nest(flat), source='parameter', prefix=PREFIX))
        except ConfigError as err:
            raise ParameterError(str(err)) from None
    return out[0], out[1]


def _data_file(name: str, key: str) -> Path:
    p = Path(name)
    if p.is_file():
        return p
    try:
        return config_path(name)
    except FileNotFoundError:
        raise ParameterError(f'parameter: {PREFIX}.{key}: {name}: no such file (a path, or a file of the '
                             "package's config/)") from None


def dual_baseline_values(out: Any) -> tuple[float, ...]:
    """The 43 values of ``dual/baseline`` (position, identity orientation, 6x6 covariance) of a
    :class:`~insar_metrology.budget.live.CombinedBaseline`."""
    r0, r1, r2 = out.covariance_o_m2.tolist()
    return (*out.baseline_o_m.tolist(), 0.0, 0.0, 0.0, 1.0, *r0, *_ZERO3, *r1, *_ZERO3, *r2, *_ZERO3, *_ZERO18)


class BaselineCombinerNode(Node):
    """The combiner; see the module docstring.  Keeps counters and the pairing buffers only."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('baseline_combiner', **kwargs)
        base, own = declare_combiner(self)                # before the scenario: its keys are known then
        self.cfg = declare_scenario(self)
        self.own = own
        try:
            self.settings = CombinerSettings.from_attributes(base, rule=own.rule)
        except ValueError as err:
            raise ParameterError(f'parameter: {PREFIX}: {err}') from None
        try:
            geometry = load_dual_side(_data_file(own.geometry_file, 'geometry_file'))
            static = load_allocation(_data_file(own.allocation_file, 'allocation_file'))
        except ParameterError:
            raise
        except (ConfigError, ValueError, OSError) as err:
            raise ParameterError(f'parameter: {PREFIX}: {err}') from None
        # the sides' nominal pose (the estimator's: geometry.m_ics_m along ICS +y, and M) lands on the link
        nominal = FilterModel.from_config(self.cfg).geom
        m_nom = np.asarray(nominal.m, dtype=float)
        length = float(np.linalg.norm(m_nom))
        if abs(m_nom[0]) > 1e-12 * length or abs(m_nom[2]) > 1e-12 * length or m_nom[1] <= 0:
            raise ParameterError(f'parameter: geometry.m_ics_m: {tuple(m_nom)}: a side must have its nominal '
                                 'baseline along ICS +y to sit on a B-T link (budget.live.placement)')
        lengths = [own.side1_mast_length_m or length, own.side2_mast_length_m or length]
        self.placements = {i: placement(geometry, i, lengths[i - 1], dcm_ocs_from_ics=np.asarray(nominal.M, dtype=float))
                           for i in (1, 2)}
        self.combiner = Combiner(geometry, self.placements, static, self.settings)
        self.namespaces = {1: own.side1_namespace.strip('/'), 2: own.side2_namespace.strip('/')}
        if not all(self.namespaces.values()) or self.namespaces[1] == self.namespaces[2]:
            raise ParameterError(f'parameter: {PREFIX}.side1_namespace, side2_namespace: two different '
                                 f'namespaces expected, got {self.namespaces[1]!r}, {self.namespaces[2]!r}')
        self.published = 0
        self.diagnostics_published = 0
        self.rejected = {'side1': 0, 'side2': 0, 'attitude': 0}
        self.not_paired = {'side1': 0, 'side2': 0}      # estimates of a COASTING / SAFE side estimator
        self.received = {'side1': 0, 'side2': 0, 'attitude': 0}
        self.side_state = {1: '', 2: ''}                # the side estimators' last reported state
        self.callback_errors = 0
        self._ns_of: dict[str, dict[float, int]] = {'side1': {}, 'side2': {}, 'attitude': {}}
        # combiner.clock 'stamps': the time is the newest accepted input stamp [ns] (0 before the
        # first), and the diagnostics period is kept on it instead of a timer
        self._stamp_clock = own.clock == CLOCK_STAMPS
        if self._stamp_clock and self.get_parameter('use_sim_time').value:
            raise ParameterError(f'parameter: {PREFIX}.clock: {CLOCK_STAMPS!r} takes the time from the inputs\' '
                                 'stamps: use_sim_time must be false')
        self._latest_ns = 0
        self._period_ns = int(round(own.diagnostics_period_s * 1e9))
        self._next_diagnostics_ns = self._period_ns
        qos = reliable_qos(self.cfg.graph.qos_depth)
        self.pub = self.create_publisher(PoseWithCovarianceStamped, BODY_TOPICS['dual_baseline'], qos)
        self.diag_pub = self.create_publisher(DiagnosticArray, BODY_TOPICS['dual_diagnostics'], qos)
        g = self.cfg.graph
        self.integrity = NodeIntegrity(self, relock_after_s=g.relock_after_s, hold_s=g.integrity_hold_s,
                                       poll_s=g.integrity_poll_s, outputs=(self.pub, self.diag_pub))
        self.topics = {}
        for i, ns in self.namespaces.items():
            # the diagnostics first: an executor that finds both ready takes the state before the estimate
            diag = f"{ns}/{TOPICS['diagnostics']}"
            self._subscribe(DiagnosticArray, diag, qos, lambda data, i=i: self._on_side_diagnostics(i, data), ns)
            topic = f"{ns}/{TOPICS['baseline']}"
            self._subscribe(PoseWithCovarianceStamped, topic, qos, lambda data, i=i: self._on_side(i, data), ns)
            self.topics[f'side{i}'] = topic
            self.topics[f'side{i}_diagnostics'] = diag
        self._subscribe(Imu, BODY_TOPICS['attitude_body'], qos, self._on_attitude, None)
        self.topics['attitude'] = BODY_TOPICS['attitude_body']
        self.timer = (None if self._stamp_clock
                      else self.create_timer(own.diagnostics_period_s, lambda: self._guard(self._on_timer)))
        self.get_logger().info(
            f"scenario {self.cfg.name}: combining /{self.namespaces[1]} and /{self.namespaces[2]} with "
            f"{BODY_TOPICS['attitude_body']}, tolerance {self.settings.pair_tolerance_s:g} s, "
            f'rule {self.settings.rule}, static {own.allocation_file}, time: '
            + ('the inputs\' stamps' if self._stamp_clock else 'the node clock'))

    def _subscribe(self, msg_type: Any, topic: str, qos: Any, callback: Any, namespace: str | None) -> None:
        self.integrity.subscribe(msg_type, topic, qos, callback, guard=self._guard)
        if namespace is not None:        # a side's topic: its contract publisher is the side's estimator
            name = self.resolve_topic_name(topic)
            old = self.integrity.monitor.inputs[name]
            self.integrity.monitor.inputs[name] = InputLock(name, 'estimator', old.relock_after_ns, old.hold_ns,
                                                            expected_namespace=f'/{namespace}',
                                                            expected_type=old.expected_type)

    def destroy_node(self) -> None:
        self.integrity.destroy()
        super().destroy_node()

    # ------------------------------------------------------------------ helpers
    def _guard(self, fn, *args) -> None:
        """Run a callback; an exception is counted and logged, never raised out of spin()."""
        try:
            fn(*args)
        except Exception as err:  # noqa: BLE001  (the node must survive any callback failure)
            self.callback_errors += 1
            self.get_logger().error(f'callback {getattr(fn, "__name__", fn)} failed: {type(err).__name__}: {err}')

    def _now_ns(self) -> int:
        """The combiner's time [ns]: the node's clock, or (combiner.clock 'stamps') the newest input stamp."""
        return self._latest_ns if self._stamp_clock else self.get_clock().now().nanoseconds

    def _now_s(self) -> float:
        return self._now_ns() * 1e-9

    def _advance(self, t_ns: int) -> None:
        """An accepted input stamped ``t_ns``: the time of combiner.clock 'stamps' moves to it."""
        if t_ns > self._latest_ns:
            self._latest_ns = t_ns

    def _reject(self, stream: str, err: Exception) -> None:
        self.rejected[stream] += 1
        n = self.rejected[stream]
        if n <= 10 or n % 1000 == 0:
            self.get_logger().warning(f'rejected {self.topics[stream]} message ({n} so far): {err}')

    def _keep_ns(self, stream: str, t_ns: int) -> float:
        t_s = t_ns * 1e-9
        kept = self._ns_of[stream]
        kept[t_s] = t_ns
        while len(kept) > _STAMPS_KEPT:           # the first kept (dicts keep their insertion order)
            del kept[next(iter(kept))]
        return t_s

    def _ns(self, stream: str, t_s: float) -> int:
        return self._ns_of[stream].get(t_s, int(round(t_s * 1e9)))

    # ------------------------------------------------------------------ inputs
    def _on_side(self, i: int, data: bytes) -> None:
        stream = f'side{i}'
        self.received[stream] += 1
        try:
            t_ns, v = _header_checked(*cdr_to_pose_with_covariance(data, stream), FRAME_ICS)
            if self.side_state[i] in _NOT_PAIRED_STATES:
                self.not_paired[stream] += 1
                self._advance(t_ns)            # a prediction, stamped at its publication: the time moves
                self._periodic()
                return
            self.combiner.add_side_values(i, self._keep_ns(stream, t_ns), v)
        except ValueError as err:
            self._reject(stream, err)
            return
        self._advance(t_ns)
        self._step()

    def _on_side_diagnostics(self, i: int, data: bytes) -> None:
        for _, _, _, _, values in cdr_to_diagnostics(data)[2]:
            for key, value in values:
                if key == 'state':
                    self.side_state[i] = value
                    return

    def _on_attitude(self, data: bytes) -> None:
        self.received['attitude'] += 1
        try:
            t_ns, v = _header_checked(*cdr_to_imu(data), FRAME_O)
            if v[4] == -1.0:
                raise ValueError('orientation not provided (orientation_covariance[0] = -1)')
            self.combiner.add_attitude(self._keep_ns('attitude', t_ns), v[:4], v[4:13])
        except ValueError as err:
            self._reject('attitude', err)
            return
        self._advance(t_ns)
        self._step()

    # ------------------------------------------------------------------ output
    def _step(self) -> None:
        before = self.combiner.state
        out = self.combiner.combine(self._now_s())
        if out is not None:
            t_ns = self._ns('side1', out.stamp_s)
            self.pub.publish(cdr.POSE_WITH_COVARIANCE_STAMPED.encode(t_ns, FRAME_O, dual_baseline_values(out)))
            self.published += 1
        if self.combiner.state != before:
            self._publish_diagnostics()
        else:
            self._periodic()

    def _periodic(self) -> None:
        """combiner.clock 'stamps': the diagnostics period on the inputs' time (the node clock's: a timer)."""
        if self._stamp_clock and self._latest_ns >= self._next_diagnostics_ns:
            self._on_timer()

    def _on_timer(self) -> None:
        self.combiner.status(self._now_s())
        self._publish_diagnostics()

    def diagnostics_values(self) -> dict:
        c, st = self.combiner, self.settings
        last = c.last
        nan = float('nan')
        stamps = last.stamps_s if last is not None else (nan, nan, nan)
        values = {
            'state': c.state, 'reason': c.reason,
            'length_m': last.length_m if last else nan, 'sigma_length_m': last.sigma_length_m if last else nan,
            'margin_length_m': last.margin_length_m if last else nan,
            'angle_rad': last.angle_rad if last else nan, 'sigma_angle_rad': last.sigma_angle_rad if last else nan,
            'margin_angle_rad': last.margin_angle_rad if last else nan,
            'k_sigma': st.k_sigma, 'requirement_length_m': st.requirement_length_m,
            'requirement_angle_rad': st.requirement_angle_rad, 'pair_tolerance_s': st.pair_tolerance_s,
        }
        for stream, t in zip(('side1', 'side2', 'attitude'), stamps):
            values[f'stamp_{stream}_ns'] = self._ns(stream, t) if math.isfinite(t) else -1
        values['published'] = self.published
        for stream in ('side1', 'side2', 'attitude'):
            values[f'received_{stream}'] = self.received[stream]
            values[f'rejected_{stream}'] = self.rejected[stream]
        for stream in ('side1', 'side2'):
            values[f'not_paired_{stream}'] = self.not_paired[stream]
        values['rejected'] = sum(self.rejected.values())
        values['callback_errors'] = self.callback_errors
        values.update(self.integrity.values({'side1': (self.topics['side1'],), 'side2': (self.topics['side2'],),
                                             'attitude': (self.topics['attitude'],)}))
        return values

    def flush_diagnostics(self) -> None:
        """Publish the diagnostics now, the state evaluated at the clock now (a runner ending a run)."""
        self.combiner.status(self._now_s())
        self._publish_diagnostics()

    def _publish_diagnostics(self) -> None:
        values = self.diagnostics_values()
        state = values['state']
        last = self.combiner.last
        t_ns = self._ns('side1', last.stamp_s) if last is not None else self._now_ns()
        pairs = [(k, repr(v) if isinstance(v, float) else str(v)) for k, v in values.items()]
        # the CDR bytes directly (nodes/cdr.py): a DiagnosticArray of ~50 values built as rclpy
        # objects and serialised costs ~7x as much
        self.diag_pub.publish(cdr.encode_diagnostic_array(
            max(t_ns, 0), '', [(_LEVEL.get(state, DiagnosticStatus.ERROR), STATUS_NAME, state, '', pairs)]))
        self.diagnostics_published += 1
        if self._stamp_clock:                  # the next periodic one: a period of the inputs' time from now
            self._next_diagnostics_ns = self._latest_ns + self._period_ns


def _header_checked(t_ns: int, frame: str, values: tuple, expected: str) -> tuple[int, tuple]:
    """``(t_ns, values)`` of a decoded input whose ``frame_id`` is ``expected`` and stamp nonzero; ValueError if not."""
    if frame != expected:
        raise ValueError(f"frame_id {frame!r}, expected '{expected}'")
    if t_ns <= 0:
        raise ValueError('zero stamp')
    return t_ns, values


def main(argv: list[str] | None = None) -> int:
    return run_node(BaselineCombinerNode, 'baseline_combiner', argv)


if __name__ == '__main__':
    raise SystemExit(main())
