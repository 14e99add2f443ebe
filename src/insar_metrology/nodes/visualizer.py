"""
``visualizer``: the live Foxglove view of the graph (the ``view`` extra, ``foxglove-sdk``).

Subscribes to the contract's topics ``truth/outboard_pose``, ``camera/led1..3``,
``laser/reflector``, ``baseline`` (serialized CDR, ``raw=True``, like the estimator) and
``diagnostics``, publishes nothing on ROS, and serves the view of
:mod:`insar_metrology.view.scene` on Foxglove's WebSocket protocol (``view.host``, ``view.port``,
default ``127.0.0.1:8765``; ``view.mcap``: also to an MCAP file) through
:class:`~insar_metrology.view.server.FoxgloveView`.  Its parameters are the scenario's (the
geometry, the camera's field of view, the seed of the truth's structural errors: one parameters
file serves every node) and ``view.*`` (:class:`~insar_metrology.view.config.ViewConfig`).

Cost.  The accelerated graph fuses about a thousand sets per second of wall time, so the
callbacks keep bytes only: the last estimate, and the recent truth poses and sensor samples.  A
steady (wall-clock) timer at ``view.rate_hz`` decodes the newest estimate, finds the truth and
the sensor samples of its stamp, and publishes one update (frames, scene, errors); estimates in
between are not drawn.  Every ``diagnostics`` message is sent at once: its fused sets' NIS on
``/view/nis`` and its state on ``/view/diagnostics``.  Every callback runs under
:meth:`VisualizerNode._guard`: a failure is counted and logged, never raised out of ``spin()``.

Graph integrity (issue #14 item 2), report only: every ``graph.integrity_poll_s`` (steady clock)
the publishers of its contract topics are listed
(:class:`~insar_metrology.nodes.integrity.PublisherWatch`: GIDs, node names); a second
publisher, or one whose node is not the contract's, is logged once as a warning naming topic,
node and GID, and kept in :attr:`VisualizerNode.integrity_findings`.  What arrives is shown all
the same.
"""

from __future__ import annotations

import collections
import time
from typing import TYPE_CHECKING, Any, Callable

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped, PoseStamped, PoseWithCovarianceStamped
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node

from insar_metrology.core.configtools import ConfigError, field_specs, from_mapping
from insar_metrology.nodes.common import LED_TOPICS, TOPICS, reliable_qos, run_node
from insar_metrology.nodes.convert import FRAME_ATT, FRAME_EDM, cdr_to_baseline, cdr_to_point, cdr_to_pose, stamp_ns
from insar_metrology.nodes.estimator import parse_fused_sets
from insar_metrology.nodes.integrity import PublisherFinding, PublisherWatch
from insar_metrology.nodes.params import ParameterError, declare_scenario
from insar_metrology.view.config import ViewConfig
from insar_metrology.view.scene import ViewModel, diagnostics_message, nis_message

if TYPE_CHECKING:
    from insar_metrology.view.server import FoxgloveView

__all__ = ['VisualizerNode', 'main', 'VIEW_PREFIX']

VIEW_PREFIX = 'view'            # the view's parameters: view.host, view.port, ...
_KEPT = 64                      # recent truth poses / sensor samples kept (bytes) to match a stamp


class VisualizerNode(Node):
    """
    The live view (module docstring).

    :param view: defaults of the ``view.*`` parameters (``--ros-args -p view.port:=...`` overrides them).
    """

    def __init__(self, view: ViewConfig | None = None, **kwargs: Any) -> None:
        super().__init__('visualizer', **kwargs)
        self.view_cfg = self._declare_view(view or ViewConfig())
        self.cfg = declare_scenario(self)
        self.model = ViewModel(self.cfg, self.view_cfg)
        self.view: FoxgloveView | None = None
        self.callback_errors = 0
        self.unmatched = 0              # updates drawn without a truth of the estimate's stamp
        self.diagnostics_received = 0
        self.busy_s = 0.0               # wall time spent building and sending the view [s] (bench graph --view)
        self._truth: collections.deque = collections.deque(maxlen=_KEPT)
        self._leds = [collections.deque(maxlen=_KEPT) for _ in LED_TOPICS]
        self._laser: collections.deque = collections.deque(maxlen=_KEPT)
        self._baseline: bytes | None = None
        self._shown: bytes | None = None
        qos = reliable_qos(self.cfg.graph.qos_depth)
        # (a lambda: rclpy inspects the callback's signature, which deque.append, a builtin, has not)
        self.create_subscription(PoseStamped, TOPICS['truth_pose'], lambda data: self._truth.append(data), qos,
                                 raw=True)
        for j, topic in enumerate(LED_TOPICS):
            self.create_subscription(PointStamped, topic, lambda data, kept=self._leds[j]: kept.append(data), qos,
                                     raw=True)
        self.create_subscription(PointStamped, TOPICS['laser'], lambda data: self._laser.append(data), qos, raw=True)
        self.create_subscription(PoseWithCovarianceStamped, TOPICS['baseline'], self._on_baseline, qos, raw=True)
        self.create_subscription(DiagnosticArray, TOPICS['diagnostics'],
                                 lambda msg: self._timed(self._on_diagnostics, msg), qos)
        self.create_timer(1.0 / self.view_cfg.rate_hz, lambda: self._timed(self.flush),
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        # graph integrity, report only: the publishers of the topics above
        self.publisher_watch = PublisherWatch(self, note=' (shown all the same: report only)')
        for topic in (TOPICS['truth_pose'], *LED_TOPICS, TOPICS['laser'], TOPICS['baseline'], TOPICS['diagnostics']):
            self.publisher_watch.watch(topic)
        self.create_timer(self.cfg.graph.integrity_poll_s, lambda: self._guard(self.publisher_watch.refresh),
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        # imported here: without foxglove-sdk the node stops with exit code 2 and ViewError's message
        from insar_metrology.view.server import FoxgloveView
        self.view = FoxgloveView(self.view_cfg, name=f'insar_metrology {self.get_fully_qualified_name()}')
        self.get_logger().info(f'scenario {self.cfg.name}: Foxglove view at {self.view.url} '
                               f'(k = {self.model.k:g}, {self.view_cfg.rate_hz:g} updates/s'
                               + (f', MCAP {self.view_cfg.mcap}' if self.view_cfg.mcap else '') + ')')

    def _declare_view(self, defaults: ViewConfig) -> ViewConfig:
        values = {}
        for name, _, _, meta in field_specs(ViewConfig):
            unit = f' [{meta["unit"]}]' if meta.get('unit') else ''
            descriptor = ParameterDescriptor(description=f'{meta.get("doc", "")}{unit}', read_only=True)
            key = f'{VIEW_PREFIX}.{name}'
            try:
                values[name] = self.declare_parameter(key, getattr(defaults, name), descriptor).value
            except (InvalidParameterTypeException, InvalidParameterValueException) as err:
                raise ParameterError(f'parameter: {key}: {err}') from None
        try:
            return from_mapping(ViewConfig, values, source='parameter', prefix=VIEW_PREFIX)
        except ConfigError as err:
            raise ParameterError(str(err)) from None

    def _guard(self, fn: Callable[..., None], *args: Any) -> None:
        """Run a callback; an exception is counted and logged, never raised out of spin()."""
        try:
            fn(*args)
        except Exception as err:  # noqa: BLE001  (the view must never stop the node)
            self.callback_errors += 1
            if self.callback_errors <= 10 or self.callback_errors % 1000 == 0:
                self.get_logger().error(f'view: {getattr(fn, "__name__", fn)} failed ({self.callback_errors} '
                                        f'so far): {type(err).__name__}: {err}')

    def _timed(self, fn: Callable[..., None], *args: Any) -> None:
        """:meth:`_guard` ``fn``, adding its wall time to :attr:`busy_s`."""
        t0 = time.perf_counter()
        self._guard(fn, *args)
        self.busy_s += time.perf_counter() - t0

    @property
    def integrity_findings(self) -> list[PublisherFinding]:
        """The graph integrity findings so far (each logged once as a warning)."""
        return list(self.publisher_watch.findings.values())

    def _on_baseline(self, data: bytes) -> None:
        self._baseline = data

    @staticmethod
    def _find(kept: collections.deque, t_ns: int, decode: Callable[[bytes], tuple]) -> tuple | None:
        """The decoded sample of stamp ``t_ns`` among the ``kept`` bytes (newest first), or None."""
        for data in reversed(kept):
            out = decode(data)
            if out[0] == t_ns:
                return out
            if out[0] < t_ns:
                return None
        return None

    def flush(self) -> None:
        """Publish the newest estimate now, if it was not shown yet and something watches (the timer;
        a runner at the end)."""
        data = self._baseline
        if data is None or data is self._shown or self.view is None or not self.view.watched():
            return
        self._shown = data
        estimate = cdr_to_baseline(data)
        t = estimate[0]
        truth = self._find(self._truth, t, lambda d: cdr_to_pose(d, TOPICS['truth_pose']))
        markers = [self._find(kept, t, lambda d, w=w: cdr_to_point(d, FRAME_ATT, w))
                   for kept, w in zip(self._leds, LED_TOPICS)]
        laser = self._find(self._laser, t, lambda d: cdr_to_point(d, FRAME_EDM, TOPICS['laser']))
        self.unmatched += truth is None
        update = self.model.update(estimate, truth, [None if p is None else p[1] for p in markers],
                                   None if laser is None else laser[1])
        self.view.publish(update)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        self.diagnostics_received += 1
        watched = set() if self.view is None else self.view.watched()
        t = stamp_ns(msg.header.stamp)
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if 'nis' in watched:
                for t_set, nis, dof, *_ in parse_fused_sets(values.get('fused_sets', '')):
                    message = nis_message(t_set, nis, dof)
                    if message is not None:
                        self.view.log_json('nis', message, t_set)
            if 'diagnostics' in watched:
                self.view.log_json('diagnostics', diagnostics_message(t, values), t)

    def destroy_node(self) -> None:
        """Close the view (the server stops, the MCAP file is finished), then the node."""
        if getattr(self, 'view', None) is not None:
            self.view.close()
        super().destroy_node()


def main(argv: list[str] | None = None) -> int:
    return run_node(VisualizerNode, 'visualizer', argv)


if __name__ == '__main__':
    raise SystemExit(main())
