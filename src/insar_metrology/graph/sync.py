"""
``sim_clock``: the one clock and the joint flow control of a multi-side graph on the accelerated
clock (``insar-metrology run --config config/dual_side_live.yaml``; issue #16).

Each side's ``mast_dynamics`` runs unchanged, but the launcher remaps two of its names:

- ``-r /clock:=clock``: its clock goes to ``<side>/clock``, so that ``/clock`` has one publisher,
  this node, which publishes the **latest** of the sides' clocks: no side's data are stamped
  ahead of the clock published (the lagging side's estimator sees its data a little late, never
  early).  With the flow control below, the clock leads every side's oldest waiting measurement
  set by at most ``graph.max_inflight_steps`` + 1 steps.  The launcher takes a window one step
  below what ``graph.max_wait_s`` allows (:func:`~insar_metrology.graph.launch.run_dual_config`):
  ``/clock`` comes through this node, two hops from the mast like the side's data (through the
  sensors), where a single side's mast publishes ``/clock`` itself, one hop ahead of its data; so
  an estimator's clock at the arrival of a set's first part can be a step behind the set's stamp.
  That step is the relay's (measured, three test processes at once on 2 cores, SingleThreadedExecutor:
  with the full window side 1 fused sets incomplete, != simulate, in 2 of 3 processes; with it, in
  none of 6: ``tests/nodes/test_dual_side.py``);
- ``-r baseline:=flow``: its flow-control input is ``<side>/flow``, on which this node forwards
  the side's own ``baseline`` messages, unchanged, once **every** side's estimator has published
  up to their stamp.  So each mast waits for both sides' estimators and the sides stay within the
  window of the slowest.  A side whose estimator has published nothing for ``graph.flow_stall_s``
  of wall time is not waited for (a dead side does not stop the other; its own mast steps by its
  own stall rule), and is waited for again from its next estimate.

Its inputs are pinned onto the graph's own publishers (graph integrity): a sample of any other
publisher is counted in :attr:`SideSync.foreign` and never used.
"""

from __future__ import annotations

import collections
import struct
import time
from typing import Any

from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg

from insar_metrology.nodes.attributed import AttributedSubscription, publisher_gid
from insar_metrology.nodes.cdr import encode_clock
from insar_metrology.nodes.common import DUAL_SIDE_TOPICS, TOPICS, reliable_qos

__all__ = ['SideSync', 'stamp_of']

_POLL_S = 0.01                  # [s, wall] the stall rule's look


def stamp_of(data: bytes) -> int:
    """``header.stamp`` (or a ``Clock``'s ``clock``) of a serialized message [ns]: the first field."""
    order = '<' if data[1] == 1 else '>'            # CDR_LE / CDR_BE encapsulation
    sec, nanosec = struct.unpack_from(order + 'iI', data, 4)
    return sec * 1_000_000_000 + nanosec


class SideSync(Node):
    """
    ``sim_clock`` (module docstring).

    :param namespaces: the sides' namespaces (``'/side1'``, ...).
    :param qos_depth: keep-last depth of the flow topics (``graph.qos_depth``).
    :param flow_stall_s: a side silent this long (wall time) is not waited for.
    """

    def __init__(self, namespaces: list[str], qos_depth: int, flow_stall_s: float, **kwargs: Any) -> None:
        super().__init__('sim_clock', parameter_overrides=[], **kwargs)
        self.namespaces = [ns.rstrip('/') for ns in namespaces]
        self.flow_stall_s = float(flow_stall_s)
        self.clock_pub = self.create_publisher(ClockMsg, DUAL_SIDE_TOPICS['clock'], 10)
        self.clock_pub.publish(encode_clock(0))
        self.clock_ns = 0
        self.clocks_published = 1
        qos = reliable_qos(qos_depth)
        self.flow_pubs = {ns: self.create_publisher(PoseWithCovarianceStamped, f"{ns}/{DUAL_SIDE_TOPICS['flow']}", qos)
                          for ns in self.namespaces}
        self.side_clock_ns = dict.fromkeys(self.namespaces, -1)
        self.estimate_ns = dict.fromkeys(self.namespaces, -1)
        self.held: dict[str, collections.deque] = {ns: collections.deque() for ns in self.namespaces}
        self.forwarded = dict.fromkeys(self.namespaces, 0)
        self.stall_releases = 0          # estimates forwarded while some side was not waited for
        now = time.monotonic()
        self._last_estimate_s = dict.fromkeys(self.namespaces, now)
        self.pins: dict[str, bytes] = {}
        self.foreign: dict[str, int] = {}
        self.foreign_gids: dict[str, set] = {}
        self._subs: list[AttributedSubscription] = []
        for ns in self.namespaces:
            self._subscribe(ClockMsg, f"{ns}/{DUAL_SIDE_TOPICS['side_clock']}", reliable_qos(10),
                            lambda data, ns=ns: self._on_side_clock(ns, data))
            self._subscribe(PoseWithCovarianceStamped, f"{ns}/{TOPICS['baseline']}", qos,
                            lambda data, ns=ns: self._on_estimate(ns, data))
        self.timer = self.create_timer(_POLL_S, self._release, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _subscribe(self, msg_type: Any, topic: str, qos: Any, callback: Any) -> None:
        self.foreign[topic], self.foreign_gids[topic] = 0, set()

        def on_sample(data: bytes, gid: bytes) -> None:
            pin = self.pins.get(topic)
            if pin is None or gid == pin:
                callback(data)
            else:
                self.foreign[topic] += 1
                self.foreign_gids[topic].add(gid)

        self._subs.append(AttributedSubscription(self, msg_type, topic, qos, on_sample))

    def pin(self, topic: str, publisher: Any) -> None:
        """Use only ``publisher``'s samples on input ``topic`` (absolute name)."""
        self.pins[topic] = publisher_gid(publisher)

    def destroy_node(self) -> None:
        for sub in self._subs:
            sub.destroy()
        self._subs = []
        super().destroy_node()

    def _on_side_clock(self, ns: str, data: bytes) -> None:
        t_ns = stamp_of(data)
        self.side_clock_ns[ns] = max(self.side_clock_ns[ns], t_ns)
        if t_ns > self.clock_ns:                       # the latest of the sides' clocks
            self.clock_ns = t_ns
            self.clock_pub.publish(encode_clock(t_ns))  # the CDR bytes (nodes.cdr): no message object per step
            self.clocks_published += 1

    def _on_estimate(self, ns: str, data: bytes) -> None:
        t_ns = stamp_of(data)
        self.estimate_ns[ns] = max(self.estimate_ns[ns], t_ns)
        self._last_estimate_s[ns] = time.monotonic()
        self.held[ns].append((t_ns, data))
        self._release()

    def waited_for(self, now_s: float | None = None) -> list[str]:
        """The sides waited for now: those that published an estimate within ``flow_stall_s``."""
        now_s = time.monotonic() if now_s is None else now_s
        return [ns for ns in self.namespaces if now_s - self._last_estimate_s[ns] <= self.flow_stall_s]

    def _release(self) -> None:
        """Forward every held estimate whose stamp every waited-for side's estimator has reached."""
        waited = self.waited_for()
        frontier = min((self.estimate_ns[ns] for ns in waited), default=None)
        stalled = len(waited) < len(self.namespaces)
        for ns, held in self.held.items():
            while held and (frontier is None or held[0][0] <= frontier):
                _, data = held.popleft()
                self.flow_pubs[ns].publish(data)
                self.forwarded[ns] += 1
                self.stall_releases += stalled
