"""
What every node shares: QoS, topic names, the security check and ``main()``.

``main()`` follows the Jazzy demos (try spin / except (KeyboardInterrupt,
ExternalShutdownException) / finally destroy_node(); rclpy.try_shutdown()), with one change:
SIGINT and SIGTERM both set a stop flag that the spin loop checks every 0.1 s, so either signal
ends the node cleanly with exit code 0 (rclpy's own SIGTERM handling makes ``spin`` raise
``RCLError`` in Jazzy).
"""

from __future__ import annotations

import gc
import os
import signal
import sys
import threading
from typing import TYPE_CHECKING, Callable, Mapping

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from insar_metrology.core.configtools import ConfigError
from insar_metrology.nodes.topics import body_topic_names, dual_side_topic_names, topic_names

if TYPE_CHECKING:
    from insar_metrology.core.config import ScenarioConfig

__all__ = ['TOPICS', 'LED_TOPICS', 'BODY_TOPICS', 'DUAL_SIDE_TOPICS', 'reliable_qos', 'sensor_deadline_s',
           'sensor_qos', 'check_security',
           'SecurityError', 'run_node', 'GridTimer', 'on_grid']

# Relative topic names from the contract (a second mast runs under another namespace: /side1, /side2).
TOPICS = topic_names()
LED_TOPICS = tuple(TOPICS[f'led{j}'] for j in (1, 2, 3))
# the body's topics (root namespace: the star sensor) and the dual-side launcher's (graph.launch)
BODY_TOPICS = body_topic_names()
DUAL_SIDE_TOPICS = dual_side_topic_names()


GRID_TOLERANCE_NS = 2_000_000      # GridTimer: a one-shot this far past its grid instant waits for the next [ns]
GRID_RETRIES = 5                   # GridTimer: at most this many times


def on_grid(t_ns: int, period_ns: int) -> int:
    """The instant of the grid of ``period_ns`` (the multiples of the period since the clock's epoch) nearest to ``t_ns``."""
    return (int(t_ns) + period_ns // 2) // period_ns * period_ns


class GridTimer:
    """
    A timer of the node's clock whose calls fall on the grid of its period (:func:`on_grid`): a
    one-shot timer waits for the next grid instant, then the periodic timer starts there (rcl
    timers keep their schedule) and the callback runs at once.  The calls lag the grid by the
    one-shot's own latency (sub-millisecond; a caller that stamps by the grid rounds it away).
    A one-shot that fires off the grid (:data:`GRID_TOLERANCE_NS`, a tenth of the period at
    most: the executor began spinning after the instant, so rcl runs the overdue timer at
    once) waits for the next instant instead, at most :data:`GRID_RETRIES` times: a periodic
    timer started there would keep that lag in every call (and the stamps, rounded to the
    grid, a constant latency of up to the period).

    Why: every wall-clock sampler of a real-time graph (each side's ``mast_dynamics``, the
    ``star_sensor``) samples at the same instants, as sensors triggered by the onboard time's
    pulse do, so the dual-side combiner finds both sides' and the attitude's stamps equal.
    Before, each schedule started at its own first timer call, and whether the three stamps fell
    within the pairing tolerance depended on the phases.

    :ivar timer: the periodic timer (None until the first grid instant).
    """

    def __init__(self, node: Node, period_ns: int, callback: Callable[[], None]) -> None:
        self.node, self.period_ns, self.callback = node, int(period_ns), callback
        self.timer = None
        self.retries = 0                  # one-shots that fired off the grid
        self._align = None
        self._arm(node.get_clock().now().nanoseconds)

    def _arm(self, now: int) -> None:
        delay_ns = (-now) % self.period_ns or self.period_ns
        self._align = self.node.create_timer(delay_ns * 1e-9, self._start)

    def _start(self) -> None:
        self.node.destroy_timer(self._align)
        self._align = None
        now = self.node.get_clock().now().nanoseconds
        if now % self.period_ns > min(GRID_TOLERANCE_NS, self.period_ns // 10) and self.retries < GRID_RETRIES:
            self.retries += 1
            self._arm(now)
            return
        self.timer = self.node.create_timer(self.period_ns * 1e-9, self.callback)
        self.callback()

    def time_until_next_call(self) -> int | None:
        """[ns] to the periodic timer's next call (None before it starts)."""
        return None if self.timer is None else self.timer.time_until_next_call()

    def cancel(self) -> None:
        """Cancel both timers (no further call)."""
        for t in (self._align, self.timer):
            if t is not None:
                t.cancel()


def reliable_qos(depth: int) -> QoSProfile:
    """Reliable, volatile, keep-last ``depth``: every stream of the graph."""
    return QoSProfile(reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
                      history=HistoryPolicy.KEEP_LAST, depth=depth)


def sensor_deadline_s(cfg: ScenarioConfig, sensor: str) -> float:
    """
    QoS deadline of ``sensor``'s topics ('camera' or 'laser'): ``graph.deadline_periods`` sample
    periods of the sensor [s, wall time]; 0 means none.

    DDS deadlines run on the wall clock, so they only mean "the sensor keeps its rate" on the
    wall clock: with ``graph.clock: accelerated`` (sim time runs many sample periods per wall
    period) there is none, and silences are caught in sim time by ``graph.sensor_timeout_s``.
    (A deadline there would only fire when the whole graph stalls, and costs every publish a
    DDS timer reset: 10 % of the accelerated graph's speed, measured.)
    """
    if cfg.graph.clock == 'accelerated':
        return 0.0
    rate = cfg.camera.rate_hz if sensor == 'camera' else cfg.laser.rate_hz
    return cfg.graph.deadline_periods / rate


def sensor_qos(cfg: ScenarioConfig, sensor: str) -> QoSProfile:
    """
    The QoS of ``sensor``'s measurement topics: :func:`reliable_qos` with the deadline of
    :func:`sensor_deadline_s` when it is > 0.  The estimator requests it and the sensor nodes must
    offer it (DDS matches a reader only to writers whose offered deadline is <= the requested
    one; a writer with no deadline offers an infinite one and does not match), so both sides
    call this function with the same configuration.
    """
    qos = reliable_qos(cfg.graph.qos_depth)
    deadline = sensor_deadline_s(cfg, sensor)
    if deadline > 0.0:
        qos.deadline = Duration(nanoseconds=int(round(deadline * 1e9)))
    return qos


class SecurityError(RuntimeError):
    """Security was requested but cannot be enforced here."""


def check_security(environ: Mapping[str, str] = os.environ) -> None:
    """
    Refuse to run unsecured when security is asked for: the pip Fast DDS here is built without
    DDS-Security, so ``ROS_SECURITY_ENABLE=true`` cannot be honoured.
    """
    if environ.get('ROS_SECURITY_ENABLE', '').strip().lower() == 'true':
        raise SecurityError(
            'ROS_SECURITY_ENABLE=true, but this ROS 2 installation (Fast DDS from the PyPI wheels) '
            'is built without DDS-Security: SROS2 cannot be enforced. Refusing to start '
            'unsecured. Use a ROS 2 build with DDS-Security (see README, "Security"), or unset '
            'ROS_SECURITY_ENABLE to run without security.')


def run_node(make_node: Callable[[], Node], name: str, argv: list[str] | None = None) -> int:
    """
    Run one node until SIGINT/SIGTERM; exit 0, or 2 if its parameters are invalid (the message
    names the parameter), or 3 if security is requested.
    """
    try:
        check_security()
    except SecurityError as err:
        print(f'{name}: error: {err}', file=sys.stderr)
        return 3
    args = sys.argv if argv is None else argv
    rclpy.init(args=args, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    stop = threading.Event()

    def on_signal(signum, frame):  # noqa: ARG001
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    node = None
    try:
        try:
            node = make_node()
        except ConfigError as err:
            print(f'{name}: error: {err}', file=sys.stderr)
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        gc.collect()
        gc.freeze()               # the node lives as long as the process: out of the GC's scans
        try:
            while not stop.is_set() and rclpy.ok():
                executor.spin_once(timeout_sec=0.1)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        for s, h in old.items():
            signal.signal(s, h)
