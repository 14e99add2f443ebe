"""
The ROS side of graph integrity (:mod:`insar_metrology.core.integrity`): a node's publisher
watch and its attributed input subscriptions.

:class:`NodeIntegrity` lists the publishers of the node's inputs and outputs
(``get_publishers_info_by_topic``: count, GIDs, node names) and every node name of the domain, on
a steady timer every ``graph.integrity_poll_s`` and at once (at most every 50 ms) when a sample
comes from a publisher the node is not locked onto; its input subscriptions are
:class:`~insar_metrology.nodes.attributed.AttributedSubscription` s whose samples reach the node's
callback only when :meth:`IntegrityMonitor.admit` says so.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable

from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from insar_metrology.core.integrity import Endpoint, InputLock, IntegrityMonitor, OutputWatch, full_name
from insar_metrology.nodes.attributed import AttributedSubscription, publisher_gid
from insar_metrology.nodes.topics import load_contract

__all__ = ['NodeIntegrity', 'contract_publisher', 'type_name']

_REFRESH_MIN_S = 0.05            # [s, wall] least interval of the on-demand graph refreshes


def contract_publisher(topic: str) -> str:
    """The node name the contract gives the publisher of ``topic`` (relative name), '' if none
    (one side's topics first, then the body's)."""
    for t in (*load_contract(), *load_contract('body_topics')):
        if t['name'] == topic:
            return str(t.get('publisher', ''))
    return ''


def type_name(msg_type: Any) -> str:
    """A message class's type as the graph lists it (``PointStamped`` -> ``'geometry_msgs/msg/PointStamped'``)."""
    package, kind = msg_type.__module__.split('.')[:2]
    return f'{package}/{kind}/{msg_type.__name__}'


class NodeIntegrity:
    """
    One node's graph integrity (module docstring).

    :param node: the node.
    :param outputs: the node's own publishers on its output topics (their GIDs are its own).
    :param on_change: called after a graph refresh that changed the findings.
    """

    def __init__(self, node: Node, *, relock_after_s: float, hold_s: float, poll_s: float,
                 outputs: tuple = (), on_change: Callable[[], None] | None = None) -> None:
        self.node = node
        self.monitor = IntegrityMonitor(full_name(node.get_name(), node.get_namespace()), {}, (),
                                        relock_after_ns=int(relock_after_s * 1e9), hold_ns=int(hold_s * 1e9))
        self._relock_ns, self._hold_ns = int(relock_after_s * 1e9), int(hold_s * 1e9)
        self.subscriptions: list[AttributedSubscription] = []
        self.on_change = on_change
        self._last_refresh = -1.0
        self._last_reasons: list[str] = []
        self.own_outputs(*outputs)
        self._attribute_clock()
        self.timer = node.create_timer(poll_s, self._on_poll, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def subscribe(self, msg_type: Any, topic: str, qos: Any, callback: Callable[[bytes], None],
                  event_callbacks: Any = None, guard: Callable[..., None] | None = None) -> AttributedSubscription:
        """An input: ``callback(data)`` for the samples of the publisher the node is locked onto."""
        name = self._resolve(topic)
        # a relative topic: its contract publisher is expected in this node's namespace (two sides
        # of one graph share node names, /side1/camera and /side2/camera); an absolute one: anywhere
        namespace = '' if topic.startswith('/') else self.node.get_namespace()
        self.monitor.inputs[name] = InputLock(name, contract_publisher(topic), self._relock_ns, self._hold_ns,
                                              expected_namespace=namespace, expected_type=type_name(msg_type))

        def on_sample(data: bytes, gid: bytes) -> None:
            lock = self.monitor.inputs[name]
            if gid != lock.locked and lock.pinned is None:     # who is it? (a pinned lock need not ask)
                self.refresh(force=False)
            if lock.admit(gid, self.node.get_clock().now().nanoseconds):
                callback(data)

        cb = on_sample if guard is None else (lambda data, gid: guard(on_sample, data, gid))
        sub = AttributedSubscription(self.node, msg_type, topic, qos, cb, event_callbacks)
        self.subscriptions.append(sub)
        return sub

    def _attribute_clock(self) -> None:
        """
        On sim time, ``/clock`` is an input too: rclpy's TimeSource subscription (which takes the
        clock of every publisher, e.g. of a second graph's mast on the domain) is replaced by an
        attributed one that sets the node's clock from the publisher locked onto only.  (This
        uses rclpy's ``Node._time_source``; switching ``use_sim_time`` at run time afterwards is
        not supported.)
        """
        from rclpy.serialization import deserialize_message
        from rclpy.time_source import CLOCK_TOPIC
        from rosgraph_msgs.msg import Clock as ClockMsg

        source = getattr(self.node, '_time_source', None)
        sub = getattr(source, '_clock_sub', None)
        if sub is None:
            return
        self.node.destroy_subscription(sub)
        source._clock_sub = None
        self.subscribe(ClockMsg, CLOCK_TOPIC, sub.qos_profile,
                       lambda data: source.clock_callback(deserialize_message(data, ClockMsg)))

    def _resolve(self, topic: str) -> str:
        return self.node.resolve_topic_name(topic)

    def _relative(self, topic: str) -> str:
        """``topic`` without this node's namespace (``/side1/baseline`` -> ``baseline``): the
        diagnostics keys are those of the contract in every namespace."""
        ns = self.node.get_namespace().rstrip('/')
        return topic[len(ns) + 1:] if ns and topic.startswith(ns + '/') else topic

    def pin(self, topic: str, gid: bytes) -> None:
        """Fuse only ``gid``'s samples on input ``topic`` (a launcher that created the publisher)."""
        self.monitor.inputs[self._resolve(topic)].pin(gid)

    def own_outputs(self, *publishers: Any) -> None:
        """Watch the topics of these publishers of the node as its outputs (their GIDs its own)."""
        for pub in publishers:
            watch = self.monitor.outputs.setdefault(pub.topic_name, OutputWatch(pub.topic_name))
            watch.own.add(publisher_gid(pub))

    def watch_output(self, topic: str, own: tuple[bytes, ...] = ()) -> None:
        """Also watch ``topic`` as an output, ``own`` being this graph's publishers on it."""
        name = self._resolve(topic)
        watch = self.monitor.outputs.setdefault(name, OutputWatch(name))
        watch.own.update(own)

    def refresh(self, force: bool = True) -> None:
        """List the publishers and node names now (``force=False``: unless done within 50 ms)."""
        now = time.monotonic()
        if not force and now - self._last_refresh < _REFRESH_MIN_S:
            return
        self._last_refresh = now
        node = self.node
        listings = {}
        for topic in (*self.monitor.inputs, *self.monitor.outputs):
            listings[topic] = [Endpoint(bytes(i.endpoint_gid), i.node_name, i.node_namespace, i.topic_type)
                               for i in node.get_publishers_info_by_topic(topic)]
        names = [full_name(n, ns) for n, ns in node.get_node_names_and_namespaces()]
        self.monitor.observe(listings, names)

    def _on_poll(self) -> None:
        try:
            self.refresh()
            reasons = self.reasons()
        except Exception as err:  # noqa: BLE001  (a graph query failing must not stop the node)
            self.node.get_logger().error(f'graph integrity check failed: {type(err).__name__}: {err}')
            return
        if reasons != self._last_reasons:
            for r in sorted(set(reasons) - set(self._last_reasons)):
                self.node.get_logger().warning(f'graph integrity: {r}')
            self._last_reasons = reasons
            if self.on_change is not None:
                self.on_change()

    def reasons(self) -> list[str]:
        """Every finding now (:meth:`IntegrityMonitor.reasons`)."""
        return self.monitor.reasons(self.node.get_clock().now().nanoseconds)

    def values(self, groups: dict[str, tuple[str, ...]]) -> dict[str, Any]:
        """
        Diagnostics values: ``integrity`` (every finding, '; '-joined, '' when clean); per group of
        input topics (``{'camera': LED_TOPICS}``) ``publishers_<group>`` (the most any of its topics
        has), ``foreign_<group>`` (samples not fused) and ``relocks_<group>``; per output
        ``other_publishers_<topic>``; ``domain_clashes`` (other nodes of this node's name).
        """
        mon = self.monitor
        out: dict[str, Any] = {'integrity': '; '.join(self.reasons())}
        for key, topics in groups.items():
            locks = [mon.inputs[self._resolve(t)] for t in topics]
            out[f'publishers_{key}'] = max((len(lock.publishers) for lock in locks), default=0)
            out[f'foreign_{key}'] = sum(lock.counts['foreign'] for lock in locks)
            out[f'relocks_{key}'] = sum(lock.counts['relocks'] for lock in locks)
        for topic, watch in mon.outputs.items():
            out[f'other_publishers_{self._relative(topic).strip("/").replace("/", "_")}'] = len(watch.others())
        out['domain_clashes'] = mon.clashes
        return out

    def destroy(self) -> None:
        """Destroy the subscriptions and the timer (before ``node.destroy_node()``)."""
        for sub in self.subscriptions:
            sub.destroy()
        self.subscriptions = []
        if self.timer is not None:
            self.node.destroy_timer(self.timer)
            self.timer = None


# --------------------------------------------------------------------------- report-only watch
# (issue #14 item 2 for the nodes that must not filter: the recorder records every sample, foreign
# data being evidence, and the visualizer shows what arrives; added after NodeIntegrity, which is
# the watch of the nodes that fuse or forward)

__all__ += ['contract_publishers', 'PublisherFinding', 'PublisherWatch']

_UNKNOWN_NODE = '_NODE_NAME_UNKNOWN_'     # rmw_dds_common: a participant whose node names are not discovered yet


def contract_publishers(topic: str) -> tuple[frozenset[str], str] | None:
    """
    Who the contract lets publish on the absolute topic ``topic``: ``(node names, namespace)``.
    A global name of the contract (``/clock``) matches exactly, its publisher in any namespace
    (namespace ``''``); a relative one (``camera/led1``) matches the end of ``topic``, its
    publisher expected in the namespace ``topic`` is in (``/side1`` for ``/side1/camera/led1``,
    ``/`` for ``/camera/led1``).  Every list of the contract counts (one side's, the body's, the
    dual-side launcher's: ``/clock`` is ``mast_dynamics``' or ``sim_clock``'s); the dual-side
    launcher's relative topics are per side but published from anywhere (``sim_clock`` publishes
    ``/side1/flow``): their publisher's namespace is not checked.  None: not a contract topic.
    """
    from insar_metrology.nodes.topics import SECTIONS

    entries = [(section, t) for section in SECTIONS for t in load_contract(section)]
    exact = {str(t.get('publisher', '')) for _, t in entries if t['name'] == topic} - {''}
    if exact:
        return frozenset(exact), ''
    best = max((t['name'] for _, t in entries if not t['name'].startswith('/') and topic.endswith('/' + t['name'])),
               key=len, default=None)
    if best is None:
        return None
    matched = [(section, t) for section, t in entries if t['name'] == best]
    names = {str(t.get('publisher', '')) for _, t in matched} - {''}
    anywhere = all(section == 'dual_side_topics' for section, _ in matched)
    return (frozenset(names), '' if anywhere else topic[:-len(best) - 1] or '/') if names else None


@dataclass
class PublisherFinding:
    """One publisher flagged on one topic (kept after the publisher has gone: evidence)."""

    topic: str
    publisher: Endpoint
    why: str
    first_seen_ns: int              # [ns] the watching node's clock (a bag's receive-time axis)

    def text(self) -> str:
        """``/camera/led1: not the contract's publisher (camera in /): node /injector, gid 01..``"""
        return f'{self.topic}: {self.why}: node {self.publisher.name}, gid {self.publisher.gid.hex()}'

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: topic, node (fully qualified), gid (hex), why, first_seen_ns."""
        return {'topic': self.topic, 'node': self.publisher.name, 'gid': self.publisher.gid.hex(),
                'why': self.why, 'first_seen_ns': self.first_seen_ns}


class PublisherWatch:
    """
    A report-only publisher watch: the publishers the graph lists on the node's contract topics
    (``get_publishers_info_by_topic``: count, GIDs, node names) at every :meth:`refresh`, and a
    :class:`PublisherFinding` for each publisher that is not the contract's (its node name, in
    the topic's namespace, :func:`contract_publishers`) or is a second one (the first listed
    publisher of the contract's node is the topic's publisher; any other, whatever its name, is
    flagged).  Each finding is logged once (a warning naming topic, node and GID) and kept in
    :attr:`findings`.  Nothing is filtered: this only reports (the recorder, the visualizer;
    the nodes that fuse use :class:`NodeIntegrity`).

    A publisher whose node the graph does not know yet (``_NODE_NAME_UNKNOWN_``) is decided at
    a later look, unless a contract publisher is listed beside it (then it is a second one).

    :param node: the node (its graph queries, its clock, its logger).
    :param note: appended to each warning (what the node does with the data, e.g. "recorded").
    """

    def __init__(self, node: Node, *, note: str = '') -> None:
        self.node = node
        self.note = note
        self.topics: dict[str, tuple[frozenset[str], str]] = {}    # topic -> contract (names, namespace)
        self.publishers: dict[str, list[Endpoint]] = {}            # topic -> the last listing
        self.findings: dict[tuple[str, bytes], PublisherFinding] = {}
        self._order: dict[str, dict[bytes, int]] = {}              # topic -> gid -> order of first sight

    def watch(self, topic: str) -> bool:
        """Watch ``topic`` (resolved in the node's namespace) if it is a contract topic."""
        name = self.node.resolve_topic_name(topic)
        expected = contract_publishers(name)
        if expected is None:
            return False
        self.topics.setdefault(name, expected)
        return True

    def refresh(self) -> list[PublisherFinding]:
        """List the watched topics' publishers now; the new findings (each logged once)."""
        new: list[PublisherFinding] = []
        now_ns = self.node.get_clock().now().nanoseconds
        for topic in list(self.topics):
            listing = [Endpoint(bytes(i.endpoint_gid), i.node_name, i.node_namespace)
                       for i in self.node.get_publishers_info_by_topic(topic)]
            new += self.observe(topic, listing, now_ns)
        for f in new:
            self.node.get_logger().warning(f'graph integrity: {f.text()}{self.note}')
        return new

    def observe(self, topic: str, listing: list[Endpoint], now_ns: int) -> list[PublisherFinding]:
        """The graph lists ``listing`` on watched ``topic`` at ``now_ns``: the new findings (not logged)."""
        names, namespace = self.topics[topic]
        order = self._order.setdefault(topic, {})
        for e in listing:
            order.setdefault(e.gid, len(order))
        self.publishers[topic] = list(listing)

        def contracts(e: Endpoint) -> bool:
            return e.node in names and (not namespace or (e.namespace.rstrip('/') or '/') == namespace)

        main = min((e for e in listing if contracts(e)), key=lambda e: order[e.gid], default=None)
        expected = f'{" or ".join(sorted(names))}' + (f' in {namespace}' if namespace else '')

        def why(e: Endpoint) -> str:
            if not e.node:
                return f'a second publisher (its node not known yet; the contract\'s is {main.label()})'
            if contracts(e):
                return f'a second publisher of the contract\'s node name (besides {main.label()})'
            return f'not the contract\'s publisher ({expected})' + (f', besides {main.label()}' if main else '')

        new = []
        for e in listing:
            if e.node.startswith(_UNKNOWN_NODE):
                e = Endpoint(e.gid)                         # named '?' until the graph knows its node
            old = self.findings.get((topic, e.gid))
            if old is not None:
                if e.node and not old.publisher.node:       # its node name, learnt since
                    old.publisher, old.why = e, old.why if main is not None and main.gid == e.gid else why(e)
                continue
            if main is None and not e.node:
                continue                                    # decided at a later look
            if main is not None and e.gid == main.gid:
                continue
            finding = PublisherFinding(topic, e, why(e), int(now_ns))
            self.findings[(topic, e.gid)] = finding
            new.append(finding)
        return new

    def texts(self) -> list[str]:
        """Every finding so far, as text (in the order found)."""
        return [f.text() for f in self.findings.values()]

    def as_dicts(self) -> list[dict[str, Any]]:
        """Every finding so far (:meth:`PublisherFinding.as_dict`), in the order found."""
        return [f.as_dict() for f in self.findings.values()]
