"""
The run monitor: a subscriber in the launcher's process that records what the graph publishes,
like a recorder, so that ``run`` reports from the topics and the nodes keep no history.

It subscribes ``truth/outboard_pose`` and ``baseline`` as serialized bytes (``raw=True``: the
callback only keeps the bytes, and the receipt time in real time) and ``diagnostics`` as
messages (about one a second of the estimator's clock, each with the ``fused_sets`` since the
previous one: NIS, and in real time the latency and the estimator's own share, per fused set).
The bytes are decoded once the run is over, by the nodes' codec (:mod:`insar_metrology.nodes.cdr`,
:mod:`insar_metrology.nodes.convert`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from rclpy.node import Node

from insar_metrology.core.frames import dcm_from_quat
from insar_metrology.nodes import cdr
from insar_metrology.nodes.attributed import AttributedSubscription
from insar_metrology.nodes.common import TOPICS, reliable_qos
from insar_metrology.nodes.convert import cdr_to_diagnostics, cdr_to_pose, msg_to_baseline
from insar_metrology.nodes.estimator import parse_fused_sets

__all__ = ['Recorded', 'RunMonitor', 'DualMonitor', 'baseline_from_cdr']


def baseline_from_cdr(data: bytes) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """
    A serialized ``PoseWithCovarianceStamped`` -> ``(t_ns, m, M, cov6)``: the values of
    :func:`~insar_metrology.nodes.convert.msg_to_baseline` on the deserialised message.
    """
    out = cdr.POSE_WITH_COVARIANCE_STAMPED.decode(data)
    if out is None:                         # not plain CDR: rclpy's deserialiser
        from rclpy.serialization import deserialize_message
        return msg_to_baseline(deserialize_message(data, PoseWithCovarianceStamped))
    t_ns, _, v = out
    M = dcm_from_quat(np.array(v[3:7])).T
    return t_ns, np.array(v[:3]), M, np.array(v[7:], dtype=float).reshape(6, 6)


@dataclass
class Recorded:
    """What the monitor received, decoded (stamps [ns], wall-clock durations [ns])."""

    truth: dict = field(default_factory=dict)          # stamp -> (m, M)
    estimates: dict = field(default_factory=dict)      # stamp -> (m, M, cov6)
    nis: dict = field(default_factory=dict)            # stamp -> (NIS camera + laser, dof)
    latency_ns: dict = field(default_factory=dict)     # stamp -> publication (the estimator's clock)
    processing_ns: dict = field(default_factory=dict)  # the estimator's own share of it
    receipt_ns: dict = field(default_factory=dict)     # stamp -> receipt here (real time)
    diagnostics: dict = field(default_factory=dict)    # values of the last diagnostics message
    counts: dict = field(default_factory=dict)         # topic -> messages received


class RunMonitor(Node):
    """
    ``run_monitor``: the launcher's subscriber (module docstring).

    :param qos_depth: keep-last depth of its reliable subscriptions (``graph.qos_depth``).
    :param receipt_times: keep the wall-clock receipt time of every estimate (real time).
    :param streams: the topics to keep: ``'truth'``, ``'baseline'``, ``'diagnostics'``.
    :param pins: stream -> the GID of the graph's own publisher of it (graph integrity,
        :mod:`insar_metrology.core.integrity`): a message of any other publisher on that topic (a
        second graph on the domain) is not recorded, it is counted in :attr:`foreign` (by GID in
        :attr:`foreign_gids`).  None: every message is recorded.
    """

    def __init__(self, qos_depth: int, *, receipt_times: bool = False,
                 streams: tuple[str, ...] = ('truth', 'baseline', 'diagnostics'),
                 pins: dict[str, bytes] | None = None, **kwargs: Any) -> None:
        unknown = sorted(set(streams) - {'truth', 'baseline', 'diagnostics'})
        if unknown:
            raise ValueError(f'RunMonitor streams: {unknown[0]!r} is not one of truth, baseline, diagnostics')
        super().__init__('run_monitor', parameter_overrides=[], **kwargs)
        qos = reliable_qos(qos_depth)
        self._truth: list[bytes] = []
        self._baseline: list[bytes] = []
        self._receipt: list[int] = []
        self._fused: list[tuple] = []
        self.diagnostics: dict = {}
        self.diagnostics_received = 0
        self._receipt_times = receipt_times
        self.pins = dict(pins or {})
        self.foreign = {k: 0 for k in self.pins}                 # stream -> messages not recorded
        self.foreign_gids: dict[str, set] = {k: set() for k in self.pins}
        self._attributed: list = []
        for stream, msg_type, topic, cb in (
                ('truth', PoseStamped, TOPICS['truth_pose'], self._truth.append),
                ('baseline', PoseWithCovarianceStamped, TOPICS['baseline'], self._on_baseline),
                ('diagnostics', DiagnosticArray, TOPICS['diagnostics'], self._on_diagnostics_raw)):
            if stream not in streams:
                continue
            if stream in self.pins:
                self._attributed.append(AttributedSubscription(
                    self, msg_type, topic, qos, lambda data, gid, s=stream, cb=cb: self._pinned(s, cb, data, gid)))
            else:
                self.create_subscription(msg_type, topic, cb, qos, raw=True)

    def _pinned(self, stream: str, callback: Any, data: bytes, gid: bytes) -> None:
        if gid == self.pins[stream]:
            callback(data)
        else:
            self.foreign[stream] += 1
            self.foreign_gids[stream].add(gid)

    def destroy_node(self) -> None:
        for sub in self._attributed:
            sub.destroy()
        self._attributed = []
        super().destroy_node()

    def _on_diagnostics_raw(self, data: bytes) -> None:
        from rclpy.serialization import deserialize_message
        self._on_diagnostics(deserialize_message(data, DiagnosticArray))

    def _on_baseline(self, data: bytes) -> None:
        if self._receipt_times:
            self._receipt.append(time.time_ns())
        self._baseline.append(data)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        self.diagnostics_received += 1
        for st in msg.status:
            values = {kv.key: kv.value for kv in st.values}
            self._fused.extend(parse_fused_sets(values.pop('fused_sets', '')))
            self.diagnostics = values

    @property
    def truth_received(self) -> int:
        return len(self._truth)

    @property
    def estimates_received(self) -> int:
        return len(self._baseline)

    @property
    def fused_received(self) -> int:
        """Fused sets reported so far by the diagnostics' ``fused_sets``."""
        return len(self._fused)

    def recorded(self) -> Recorded:
        """Decode what was received (:class:`Recorded`)."""
        rec = Recorded(diagnostics=dict(self.diagnostics),
                       counts={TOPICS['truth_pose']: len(self._truth), TOPICS['baseline']: len(self._baseline),
                               TOPICS['diagnostics']: self.diagnostics_received})
        for data in self._truth:
            t, m, M = cdr_to_pose(data, TOPICS['truth_pose'])
            rec.truth[t] = (m, M)
        for i, data in enumerate(self._baseline):
            t, m, M, C = baseline_from_cdr(data)
            rec.estimates[t] = (m, M, C)
            if self._receipt_times:
                rec.receipt_ns[t] = self._receipt[i] - t
        for t, nis, dof, *timing in self._fused:
            rec.nis[t] = (nis, dof)
            if timing:
                rec.latency_ns[t], rec.processing_ns[t] = timing
        return rec


class DualMonitor(Node):
    """
    ``run_monitor`` of the root namespace of a dual-side graph: keeps the bytes of ``dual/baseline``
    and the values of every ``dual/diagnostics`` message (the combiner keeps no history).

    :param pins: ``{'baseline': gid, 'diagnostics': gid}``, the combiner's publishers (graph
        integrity: others are counted in :attr:`foreign`, not kept); None: every message is kept.
    """

    def __init__(self, qos_depth: int, *, pins: dict[str, bytes] | None = None, **kwargs: Any) -> None:
        from insar_metrology.nodes.common import BODY_TOPICS

        super().__init__('run_monitor', parameter_overrides=[], **kwargs)
        qos = reliable_qos(qos_depth)
        self._baseline: list[bytes] = []
        self.diagnostics: list[dict] = []
        self.pins = dict(pins or {})
        self.foreign = {'baseline': 0, 'diagnostics': 0}
        self.topics = {'baseline': BODY_TOPICS['dual_baseline'], 'diagnostics': BODY_TOPICS['dual_diagnostics']}
        self._attributed = [
            AttributedSubscription(self, PoseWithCovarianceStamped, self.topics['baseline'], qos,
                                   lambda data, gid: self._take('baseline', self._baseline.append, data, gid)),
            AttributedSubscription(self, DiagnosticArray, self.topics['diagnostics'], qos,
                                   lambda data, gid: self._take('diagnostics', self._on_diagnostics, data, gid))]

    def _take(self, stream: str, callback: Any, data: bytes, gid: bytes) -> None:
        pin = self.pins.get(stream)
        if pin is None or gid == pin:
            callback(data)
        else:
            self.foreign[stream] += 1

    def _on_diagnostics(self, data: bytes) -> None:
        for level, name, message, _, values in cdr_to_diagnostics(data)[2]:
            self.diagnostics.append({'level': level, 'name': name, 'message': message, **dict(values)})

    def destroy_node(self) -> None:
        for sub in self._attributed:
            sub.destroy()
        self._attributed = []
        super().destroy_node()

    @property
    def estimates_received(self) -> int:
        return len(self._baseline)

    @property
    def diagnostics_received(self) -> int:
        return len(self.diagnostics)

    def estimates(self) -> dict:
        """stamp [ns] -> (T_A1A2 in O [m] (3,), its 3x3 covariance [m^2], the 6x6 as published)."""
        out = {}
        for data in self._baseline:
            dec = cdr.POSE_WITH_COVARIANCE_STAMPED.decode(data)
            if dec is None:
                from rclpy.serialization import deserialize_message
                msg = deserialize_message(data, PoseWithCovarianceStamped)
                p = msg.pose.pose.position
                t_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                v = (p.x, p.y, p.z, 0.0, 0.0, 0.0, 1.0, *msg.pose.covariance)
            else:
                t_ns, _, v = dec
            C = np.array(v[7:], dtype=float).reshape(6, 6)
            out[t_ns] = (np.array(v[:3], dtype=float), C[:3, :3].copy(), C)
        return out
