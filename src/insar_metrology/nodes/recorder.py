"""
``recorder``: record topics into a rosbag2 bag, the way ``ros2 bag record`` does, through rosbags.

It subscribes raw (serialized CDR, ``raw=True``) to the topics of the ``topics`` parameter, or to
every topic discovered when that list is empty, and hands each message with its receive time
(node clock, ns) to a :class:`~insar_metrology.bag.recording.BagRecorder`, which writes a
segmented rosbag2 bag (MCAP by default, sqlite3 on request; layout in
:mod:`insar_metrology.bag.layout`).

- QoS is adapted to the publishers: reliable only if all are, transient local only if all are;
  the publishers' offered profiles are stored in the metadata.
- The graph is polled every ``discovery_period_s``: topics and publishers appearing later are
  picked up.
- Drops (writer queue full) are counted per topic, logged, and printed on exit with the counts.
- Graph integrity (issue #14 item 2), report only: the publishers of every contract topic it
  records are listed at each discovery poll and at the close
  (:class:`~insar_metrology.nodes.integrity.PublisherWatch`: GIDs, node names); a second
  publisher, or one whose node is not the contract's, is logged once (topic, node, GID) and
  written into the closed bag's ``custom_data`` under ``insar_metrology.integrity``
  (:data:`~insar_metrology.bag.recording.INTEGRITY_KEY`, a JSON list; ``[]`` when clean) and the
  closing table.  Its samples are recorded all the same: this is the flight recorder, and
  foreign data is evidence.
- SIGINT and SIGTERM both stop the recorder cleanly: the middleware's backlog is drained
  (:meth:`RecorderNode.drain`, bounded: a live publisher cannot keep it going), subscriptions are
  destroyed, the queue is written, the bag is closed, and the process exits 0.  (rclpy's own SIGTERM handler makes
  ``spin`` raise ``RCLError`` from a shut-down context in Jazzy, so :func:`main` installs its
  handlers instead.)  SIGKILL loses at most the open segment's last ``flush_period_s`` of data
  once ``insar-metrology bag salvage DIR`` has run.

In-process use (another program's executor)::

    node = RecorderNode(RecorderConfig(topics=('/a', '/b'), output='out/run1'))
    executor.add_node(node)
    ...
    summary = node.close()        # or node.destroy_node(), which closes too
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import rclpy
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.topic_or_service_is_hidden import topic_or_service_is_hidden

from insar_metrology.bag import (
    BagError,
    BagRecorder,
    RecorderConfig,
    RecordingSummary,
    TopicSpec,
    TopicStats,
    TypeResolver,
    adapt_to_publishers,
    qos_from_rmw,
)
from insar_metrology.bag.recording import INTEGRITY_KEY
from insar_metrology.core.configtools import ConfigError, field_specs, from_mapping
from insar_metrology.nodes.integrity import PublisherFinding, PublisherWatch

__all__ = ['RecorderNode', 'DrainResult', 'main', 'default_output']

DRAIN_PERIODS = 3        # the drain spins at most this many quiet periods before its final sweep

_PARAM_TYPES = {
    bool: (ParameterType.PARAMETER_BOOL, Parameter.Type.BOOL),
    int: (ParameterType.PARAMETER_INTEGER, Parameter.Type.INTEGER),
    float: (ParameterType.PARAMETER_DOUBLE, Parameter.Type.DOUBLE),
    str: (ParameterType.PARAMETER_STRING, Parameter.Type.STRING),
    tuple[str, ...]: (ParameterType.PARAMETER_STRING_ARRAY, Parameter.Type.STRING_ARRAY),
}


def default_output(now_s: float | None = None) -> str:
    """``rosbag2_YYYY_MM_DD-HH_MM_SS`` in the working directory, as ``ros2 bag record`` names."""
    return time.strftime('rosbag2_%Y_%m_%d-%H_%M_%S', time.localtime(now_s))


def _bag_qos(profile: QoSProfile):
    """rclpy QoSProfile -> rosbags Qos (the offered profile stored in the metadata)."""
    return qos_from_rmw(history=int(profile.history), depth=int(profile.depth),
                        reliability=int(profile.reliability), durability=int(profile.durability),
                        deadline_ns=profile.deadline.nanoseconds,
                        lifespan_ns=profile.lifespan.nanoseconds,
                        liveliness=int(profile.liveliness),
                        liveliness_lease_duration_ns=profile.liveliness_lease_duration.nanoseconds,
                        avoid_ros_namespace_conventions=profile.avoid_ros_namespace_conventions)


def _message_class(msgtype: str) -> type:
    pkg, _, name = msgtype.partition('/msg/')
    module = importlib.import_module(f'{pkg}.msg')
    return getattr(module, name)


@dataclasses.dataclass
class _Recorded:
    handle: int
    msgtype: str
    reliable: bool
    subscription: Any
    publishers: set = dataclasses.field(default_factory=set)   # endpoint gids seen


@dataclasses.dataclass(frozen=True)
class DrainResult:
    """What :meth:`RecorderNode.drain` did."""

    taken: int          # messages taken in all
    swept: int          # of which by the final sweep (straight from the subscriptions' queues)
    periods: float      # drain periods (``quiet_s``) spun before the sweep (at most DRAIN_PERIODS, + one spin)
    quiet: bool         # the spin ended on a quiet period (else: on the period cap)
    cut: bool           # max_s ran out (what the middleware still held is not recorded)


class RecorderNode(Node):
    """
    The recorder node (module docstring).

    :param config: defaults of the ROS parameters (``--ros-args -p`` overrides still apply).
    :param node_name: node name.
    :param custom_data: extra ``custom_data`` for the bag's ``metadata.yaml`` (str -> str), e.g.
        the scenario of the run that is recorded.
    """

    def __init__(self, config: RecorderConfig = RecorderConfig(), *, node_name: str = 'recorder',
                 custom_data: dict[str, str] | None = None, **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        self.config = self._declare_parameters(config)
        cfg = self.config
        output = Path(cfg.output or default_output())
        self._resolver = TypeResolver()
        self._recorded: dict[str, _Recorded] = {}
        self._skipped: dict[str, str] = {}     # topic -> why it cannot be recorded (logged once)
        topics = cfg.topics
        if tuple(topics) == ('contract',):
            from insar_metrology.nodes.topics import load_contract       # the topic contract, relative names
            topics = tuple(t['name'] for t in load_contract())
        self._wanted = [self.resolve_topic_name(t) for t in topics]
        self._closed: RecordingSummary | None = None
        self._reported_drops = 0
        self.drain_result: DrainResult | None = None
        self._watch = PublisherWatch(self, note=' (recorded all the same: report only)')
        self._recorder = BagRecorder(
            output, cfg, log=self._log,
            custom_data={**(custom_data or {}),
                         'insar_metrology.recorder': self.get_fully_qualified_name()})
        self.get_logger().info(
            f'recording {"all topics" if not self._wanted else ", ".join(self._wanted)} '
            f'to {output} ({cfg.storage}; segments: '
            f'{cfg.max_segment_bytes or "unlimited"} B, {cfg.max_segment_s or "unlimited"} s)')
        self._discovery_timer = self.create_timer(cfg.discovery_period_s, self._discover)
        self._drops_timer = self.create_timer(2.0, self._report_drops)
        self._discover()

    # ---------------------------------------------------------------- parameters
    def _declare_parameters(self, defaults: RecorderConfig) -> RecorderConfig:
        values = {}
        for name, tp, _, meta in field_specs(RecorderConfig):
            ros_type, py_type = _PARAM_TYPES[tp]
            unit = f' [{meta["unit"]}]' if meta.get('unit') else ''
            choices = f' (one of {", ".join(meta["choices"])})' if meta.get('choices') else ''
            descriptor = ParameterDescriptor(type=ros_type, read_only=bool(meta.get('read_only')),
                                             description=f'{meta.get("doc", "")}{unit}{choices}')
            default = getattr(defaults, name)
            # An empty list cannot be a typed default in rclpy; declare the type only.
            value = py_type if tp == tuple[str, ...] and not default else (
                list(default) if isinstance(default, tuple) else default)
            param = self.declare_parameter(name, value, descriptor)
            values[name] = default if param.value is None else param.value
        return from_mapping(RecorderConfig, values, source=f'{self.get_name()} parameters')

    # ---------------------------------------------------------------- graph
    def _log(self, level: str, text: str) -> None:
        logger = self.get_logger()
        (logger.error if level == 'error' else logger.warning)(text)

    def _skip(self, topic: str, why: str) -> None:
        if self._skipped.get(topic) != why:
            self._skipped[topic] = why
            self.get_logger().warning(f'{topic}: not recorded: {why}')

    def _discover(self) -> None:
        if self._closed is not None:
            return
        for topic, types in self.get_topic_names_and_types():
            if self._wanted and topic not in self._wanted:
                continue
            if (not self._wanted and not self.config.include_hidden_topics
                    and topic_or_service_is_hidden(topic)):
                continue
            try:
                if topic in self._recorded:
                    self._check_new_publishers(topic)
                elif len(types) != 1:
                    self._skip(topic, f'more than one type on the graph: {", ".join(types)}')
                else:
                    self._subscribe(topic, types[0])
            except BagError as err:
                self._skip(topic, str(err))
        self._refresh_watch()

    def _refresh_watch(self) -> None:
        if not self.context.ok():
            return                             # shut down: no graph to ask
        try:
            self._watch.refresh()
        except Exception as err:  # noqa: BLE001  (a graph query failing must not stop the recording)
            self.get_logger().error(f'graph integrity check failed: {type(err).__name__}: {err}')

    def _subscribe(self, topic: str, msgtype: str) -> None:
        pubs = [p for p in self.get_publishers_info_by_topic(topic) if p.topic_type == msgtype]
        if not pubs:
            return                               # subscribers only: wait for a publisher
        try:
            msg_class = _message_class(msgtype)
        except (ImportError, AttributeError) as err:
            self._skip(topic, f'no Python type support for {msgtype}: {err}')
            return
        hashes = {str(p.topic_type_hash) for p in pubs} - {'', 'RIHS01_' + '0' * 64}
        expected = next(iter(hashes)) if len(hashes) == 1 else ''
        definition, matches = self._resolver.resolve(msgtype, expected)
        if not matches:
            self.get_logger().warning(
                f'{topic}: local definition of {msgtype} ({definition.source}) hashes to '
                f'{definition.rihs01}, the publishers announce {expected}')
        offered = tuple(_bag_qos(p.qos_profile) for p in pubs)
        adapted = adapt_to_publishers(offered, self.config.subscription_depth)
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_ALL if adapted.depth == 0 else HistoryPolicy.KEEP_LAST,
            depth=adapted.depth,
            reliability=(ReliabilityPolicy.RELIABLE if adapted.reliable
                         else ReliabilityPolicy.BEST_EFFORT),
            durability=(DurabilityPolicy.TRANSIENT_LOCAL if adapted.transient_local
                        else DurabilityPolicy.VOLATILE))
        handle = self._recorder.add_topic(TopicSpec(topic, msgtype, definition.msgdef,
                                                    definition.rihs01, offered))
        offer = self._recorder.offer
        clock = self.get_clock()

        def on_message(data: bytes, handle: int = handle) -> None:
            offer(handle, clock.now().nanoseconds, data)

        def on_lost(info: Any, handle: int = handle) -> None:
            self._recorder.count_lost(handle, info.total_count_change)

        sub = self.create_subscription(msg_class, topic, on_message, qos, raw=True,
                                       event_callbacks=SubscriptionEventCallbacks(
                                           message_lost=on_lost))
        self._recorded[topic] = _Recorded(handle, msgtype, adapted.reliable, sub,
                                          {bytes(p.endpoint_gid) for p in pubs})
        self._skipped.pop(topic, None)
        self._watch.watch(topic)               # a contract topic: its publishers are watched
        self.get_logger().info(
            f'{topic}: recording {msgtype} ({len(pubs)} publisher(s), '
            f'{"reliable" if adapted.reliable else "best effort"}, '
            f'{"transient local" if adapted.transient_local else "volatile"})')

    def _check_new_publishers(self, topic: str) -> None:
        rec = self._recorded[topic]
        for pub in self.get_publishers_info_by_topic(topic):
            gid = bytes(pub.endpoint_gid)
            if gid in rec.publishers:
                continue
            rec.publishers.add(gid)
            if pub.topic_type != rec.msgtype:
                self.get_logger().warning(f'{topic}: new publisher {pub.node_name} has type '
                                          f'{pub.topic_type}, recording {rec.msgtype}: ignored')
            elif rec.reliable and pub.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT:
                # rclpy's default incompatible-QoS callback warns as well
                self.get_logger().warning(
                    f'{topic}: new best-effort publisher {pub.node_name} does not match the '
                    f'reliable recording subscription; its messages are not recorded')

    def _report_drops(self) -> None:
        stats = self._recorder.stats()
        dropped = sum(s.dropped + s.failed + s.lost for s in stats)
        if dropped > self._reported_drops:
            worst = ', '.join(f'{s.name}: {s.dropped + s.failed + s.lost}' for s in stats
                              if s.dropped + s.failed + s.lost)
            self.get_logger().warning(f'{dropped} message(s) dropped so far ({worst})')
            self._reported_drops = dropped

    # ---------------------------------------------------------------- public API
    @property
    def bag_path(self) -> Path:
        return self._recorder.path

    def stats(self) -> list[TopicStats]:
        """Per-topic received / written / dropped counters (a snapshot)."""
        return self._recorder.stats()

    @property
    def dropped(self) -> int:
        return sum(s.dropped + s.failed + s.lost for s in self._recorder.stats())

    def received_count(self) -> int:
        """Messages received so far, all topics."""
        return sum(s.received for s in self._recorder.stats())

    def drain(self, executor: Any, max_s: float | None = None, quiet_s: float = 0.2) -> int:
        """
        Record what the middleware had received when a stop was asked: bounded, whatever the
        publishers still do.

        1. Spin ``executor`` until no message has arrived for one drain period ``quiet_s``, at most
           :data:`DRAIN_PERIODS` periods: messages in flight at the stop come in (a publisher
           still running keeps it from ever going quiet: hence the cap).
        2. Sweep: take every sample waiting in each recording subscription's queue, straight from
           it (no executor, no waiting), until each is empty.  What was queued at the stop is all
           taken; a live publisher adds at most what it publishes during the sweep.

        Both end by ``max_s`` (default the ``drain_timeout_s`` parameter) at the latest, with a
        warning that the rest is not recorded.  Returns the number of messages taken
        (:attr:`drain_result` has the details, also logged).
        """
        max_s = self.config.drain_timeout_s if max_s is None else max_s
        start = self.received_count()
        t0 = time.monotonic()
        deadline = t0 + max_s
        cap = t0 + DRAIN_PERIODS * quiet_s
        last, quiet_since = start, t0
        quiet = False
        while True:
            now_t = time.monotonic()
            if now_t - quiet_since >= quiet_s:
                quiet = True
                break
            if now_t >= cap or now_t >= deadline:
                break
            executor.spin_once(timeout_sec=min(0.01, quiet_s))
            now = self.received_count()
            if now != last:
                last, quiet_since = now, time.monotonic()
        periods = (time.monotonic() - t0) / quiet_s if quiet_s > 0 else 0.0
        before_sweep = self.received_count()
        cut = not self._sweep(deadline)
        taken = self.received_count() - start
        self.drain_result = DrainResult(taken, self.received_count() - before_sweep, periods, quiet, cut)
        if cut:
            self.get_logger().warning(
                f'drain stopped after {max_s} s with messages still arriving: what the '
                f'middleware still held is not recorded (raise drain_timeout_s)')
        if taken:
            self.get_logger().info(
                f'drained {taken} message(s) after the stop '
                f'({self.drain_result.swept} by the final sweep; {periods:.2f} drain period(s) of '
                f'{quiet_s:g} s, {"quiet" if quiet else "publishers still live"})')
        return taken

    def _sweep(self, deadline: float) -> bool:
        """Take every sample waiting in the recording subscriptions (drain step 2); False if cut by ``deadline``."""
        for rec in list(self._recorded.values()):
            sub = rec.subscription
            while True:
                if time.monotonic() >= deadline:
                    return False
                with sub.handle:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
                if taken is None:
                    break
                sub.callback(taken[0])
        return True

    def recorded_topics(self) -> list[str]:
        return list(self._recorded)

    @property
    def integrity_findings(self) -> list[PublisherFinding]:
        """The graph integrity findings so far (each also logged once; the bag gets them at close)."""
        return list(self._watch.findings.values())

    def close(self) -> RecordingSummary:
        """Stop subscribing, drain the queue, close the bag; returns the summary (idempotent)."""
        if self._closed is not None:
            return self._closed
        for timer in (self._discovery_timer, self._drops_timer):
            self.destroy_timer(timer)
        self._refresh_watch()                  # a last look: publishers alive at the stop
        for rec in self._recorded.values():
            self.destroy_subscription(rec.subscription)
        findings = self._watch.as_dicts()
        summary = self._recorder.close(custom_data={INTEGRITY_KEY: json.dumps(findings, sort_keys=True)},
                                       integrity=self._watch.texts())
        self._closed = summary
        if findings:
            self.get_logger().warning(f'{len(findings)} graph integrity finding(s), in the bag\'s '
                                      f'custom_data {INTEGRITY_KEY}')
        missing = [t for t in self._wanted if t not in self._recorded]
        if missing:
            self.get_logger().warning(f'never recorded (no publisher seen or unsupported): '
                                      f'{", ".join(missing)}')
        log = self.get_logger().error if summary.error or summary.dropped else \
            self.get_logger().info
        written = sum(t.written for t in summary.topics)
        log(f'bag {summary.path} closed: {written} message(s) in {len(summary.segments)} '
            f'segment(s), {summary.dropped} dropped or lost' +
            (f'; ERROR: {summary.error}' if summary.error else ''))
        return summary

    def destroy_node(self) -> None:
        """Close the bag (if not yet closed), then destroy the node."""
        try:
            self.close()
        finally:
            super().destroy_node()


def _install_stop_handlers(stop: threading.Event) -> dict:
    """SIGINT and SIGTERM set ``stop`` (the main loop then closes the bag); returns the old ones."""
    def handler(signum: int, frame: object) -> None:
        if stop.is_set():
            print('recorder: still closing the bag, please wait', file=sys.stderr, flush=True)
        stop.set()

    return {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}


def main(argv: list[str] | None = None) -> int:
    """Run the recorder until SIGINT or SIGTERM; exit status 0 unless the bag failed."""
    stop = threading.Event()
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    previous = _install_stop_handlers(stop)
    node = None
    status = 0
    try:
        node = RecorderNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while not stop.is_set():
            executor.spin_once(timeout_sec=0.1)
        node.drain(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ConfigError, BagError) as err:
        print(f'recorder: error: {err}', file=sys.stderr)
        status = 2
    finally:
        if node is not None:
            summary = node.close()   # also when spinning raised: the bag is closed on every path
            print(summary.table(), flush=True)
            if summary.error:
                status = 1
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, old in previous.items():
            signal.signal(sig, old)
    return status


if __name__ == '__main__':
    sys.exit(main())
