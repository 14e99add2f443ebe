"""
Graph integrity (issue #14 item 2): who publishes on a node's topics, which publisher's data it
uses, and what it reports.  No ROS: the nodes feed it the publishers the ROS graph lists and the
publisher GID of every sample (:mod:`insar_metrology.nodes.integrity`); the tests drive it with
made-up GIDs and a fake clock.

**Inputs** (:class:`InputLock`, one per subscribed topic).  A node fuses the samples of *one*
publisher per input, the one it is locked onto; a sample of any other publisher is counted
(``foreign``) and dropped before it reaches anything else (the measurement assembler's rate
guard never sees it, so it cannot cost the locked publisher's samples).  Rules:

- *pinned*: a launcher that created the publisher itself (``insar-metrology run``) pins the lock
  onto its GID: only that publisher is ever fused;
- *lock-on*: unlocked, the first sample locks onto its publisher, unless the graph lists another
  publisher whose node has the contract's name for that topic (``camera`` for ``camera/led1``),
  in the subscriber's namespace for a relative topic (``/side1/camera`` for ``/side1/estimator``:
  two sides of one graph share node names in different namespaces), and this one's does not
  (names are not authenticated: a preference, not a proof);
- *re-lock*: a sample of another publisher re-locks onto it when the locked one is gone from the
  graph (a restarted sensor: the old publisher destroyed, a new one in its place), or has
  delivered nothing for ``relock_after_ns`` on the node's clock (a killed process, whose
  publisher the graph keeps listing until its DDS lease expires; the old GID is then *retired*:
  not reported as a second publisher, and foreign if it speaks again);
- the input is **flagged** (the node's ``DEGRADED`` reason, naming the publishers) while the graph
  lists a publisher other than the locked one (and not retired), or a foreign sample arrived within
  ``hold_ns``.

**Outputs** (:class:`OutputWatch`).  A publisher on one of the node's output topics that is not
the node's own is reported (another ``estimator`` on ``baseline``, a second graph on the domain).

**Domain clashes** (:func:`node_clashes`): another node of the same fully qualified name
(``/side1/estimator`` and ``/side2/estimator`` do not clash; two ``/side1/estimator`` do).

**Counters** never go negative: :class:`Tally` refuses a negative step, :func:`shortfall` is a
published-minus-received count clamped at 0 (what the other side received beyond what this side
published is somebody else's data, counted apart).

GIDs are ``bytes`` (16 with rmw_fastrtps); times are integer nanoseconds of the caller's clock.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

__all__ = ['Endpoint', 'Tally', 'shortfall', 'InputLock', 'OutputWatch', 'IntegrityMonitor', 'node_clashes',
           'full_name']


def full_name(node: str, namespace: str = '/') -> str:
    """``'/ns/node'`` of a node name and namespace."""
    ns = namespace.rstrip('/')
    return f'{ns}/{node}'


@dataclass(frozen=True)
class Endpoint:
    """A publisher the graph lists: its GID, node name and namespace, and its type ('' unknown)."""

    gid: bytes
    node: str = ''
    namespace: str = '/'
    type: str = ''                    # as the graph lists it: 'geometry_msgs/msg/PointStamped'

    @property
    def name(self) -> str:
        return full_name(self.node, self.namespace) if self.node else '?'

    def label(self) -> str:
        """``/camera [gid 010f...0403]``: the node and the GID that tells two of one name apart."""
        return f'{self.name} [gid {self.gid.hex()}]'


class Tally:
    """Named counters that only go up: a negative step is a bug, refused with ``ValueError``."""

    def __init__(self, *names: str) -> None:
        self._n: dict[str, int] = dict.fromkeys(names, 0)

    def add(self, name: str, n: int = 1) -> None:
        if n < 0:
            raise ValueError(f'counter {name!r}: step {n} < 0 (counters only go up)')
        self._n[name] = self._n.get(name, 0) + int(n)

    def __getitem__(self, name: str) -> int:
        return self._n.get(name, 0)

    def as_dict(self) -> dict[str, int]:
        return dict(self._n)


def shortfall(published: int, received: int) -> int:
    """Messages published but not received: ``max(0, published - received)``."""
    return max(0, int(published) - int(received))


def node_clashes(own: str, nodes: Iterable[str]) -> int:
    """How many *other* nodes of the graph share ``own`` (fully qualified); ``nodes`` includes this one."""
    return max(0, sum(1 for n in nodes if n == own) - 1)


class InputLock:
    """
    The lock of one input topic (module docstring).

    :param topic: the topic (for the reasons).
    :param expected_node: the node name the contract gives its publisher ('' : no preference).
    :param relock_after_ns: silence of the locked publisher after which another may take over [ns].
    :param hold_ns: how long a foreign sample keeps the input flagged [ns].
    :param expected_namespace: the namespace the preferred publisher must be in ('': any; a relative
        topic: the subscriber's own, so that ``/side2/camera`` is not preferred on ``/side1/...``).
    :param expected_type: the type the subscriber takes ('': any): a publisher of another type is
        never a candidate (DDS delivers none of its samples) and is flagged by its type.
    """

    def __init__(self, topic: str, expected_node: str = '', relock_after_ns: int = 1_000_000_000,
                 hold_ns: int = 2_000_000_000, expected_namespace: str = '', expected_type: str = '') -> None:
        if relock_after_ns <= 0 or hold_ns < 0:
            raise ValueError(f'{topic}: relock_after_ns must be > 0 and hold_ns >= 0, got '
                             f'{relock_after_ns}, {hold_ns}')
        self.topic, self.expected_node = topic, expected_node
        self.expected_namespace = expected_namespace.rstrip('/') or ('/' if expected_namespace else '')
        self.relock_after_ns, self.hold_ns = int(relock_after_ns), int(hold_ns)
        self.expected_type = expected_type
        self.mistyped: list[Endpoint] = []                # listed publishers of another type
        self.pinned: bytes | None = None
        self.locked: bytes | None = None
        self.publishers: dict[bytes, Endpoint] = {}      # the graph's last listing
        self.retired: set[bytes] = set()
        self.counts = Tally('admitted', 'foreign', 'locks', 'relocks')
        self.foreign_by_gid: dict[bytes, int] = {}
        self.last_admitted_ns: int | None = None
        self.last_foreign_ns: int | None = None

    # ---------------------------------------------------------------- inputs
    def pin(self, gid: bytes) -> None:
        """Fuse only ``gid``'s samples (a launcher that created the publisher)."""
        self.pinned = self.locked = bytes(gid)

    def observe(self, publishers: Iterable[Endpoint]) -> None:
        """The publishers the graph lists on the topic now (those of another type apart: :attr:`mistyped`)."""
        publishers = list(publishers)
        typed = [e for e in publishers if not (self.expected_type and e.type and e.type != self.expected_type)]
        self.mistyped = [e for e in publishers if e not in typed]
        self.publishers = {bytes(e.gid): e for e in typed}
        self.retired &= set(self.publishers)             # a retired GID gone from the graph: forgotten

    def _expected(self, e: Endpoint) -> bool:
        """``e`` has the contract's node name (and, if one is expected, namespace)."""
        if e.node != self.expected_node:
            return False
        return not self.expected_namespace or (e.namespace.rstrip('/') or '/') == self.expected_namespace

    def _preferred_elsewhere(self, gid: bytes) -> bool:
        """Another listed publisher has the contract's node name (and namespace) and ``gid``'s has not."""
        if not self.expected_node:
            return False
        mine = self.publishers.get(gid)
        if mine is not None and self._expected(mine):
            return False
        return any(g != gid and g not in self.retired and self._expected(e)
                   for g, e in self.publishers.items())

    def _may_take_over(self, gid: bytes, now_ns: int) -> bool:
        if gid in self.retired or self._preferred_elsewhere(gid):
            return False
        gone = self.locked not in self.publishers and bool(self.publishers)
        silent = self.last_admitted_ns is not None and now_ns - self.last_admitted_ns > self.relock_after_ns
        if silent and not gone:
            self.retired.add(self.locked)
        return gone or silent

    def admit(self, gid: bytes, now_ns: int) -> bool:
        """Whether the sample of publisher ``gid`` arriving at ``now_ns`` is used (and count it)."""
        gid = bytes(gid)
        if self.pinned is not None:
            ok = gid == self.pinned
        elif self.locked is None:
            ok = not self._preferred_elsewhere(gid)
            if ok:
                self.locked = gid
                self.counts.add('locks')
        elif gid == self.locked:
            ok = True
        else:
            ok = self._may_take_over(gid, now_ns)
            if ok:
                self.locked = gid
                self.counts.add('relocks')
        if ok:
            self.counts.add('admitted')
            self.last_admitted_ns = now_ns
        else:
            self.counts.add('foreign')
            self.foreign_by_gid[gid] = self.foreign_by_gid.get(gid, 0) + 1
            self.last_foreign_ns = now_ns
        return ok

    # ---------------------------------------------------------------- queries
    def _endpoint(self, gid: bytes) -> Endpoint:
        return self.publishers.get(gid, Endpoint(gid))

    def others(self, now_ns: int) -> list[Endpoint]:
        """
        The publishers flagged now: listed and not locked (nor retired), or recently foreign.
        Before the first sample, or once the locked publisher has left the graph (a restarted
        sensor), the one publisher the next sample would lock is no other (a topic that has not
        published since, such as a marker out of the field of view, is not flagged).
        """
        gids = {g for g in self.publishers if g != self.locked and g not in self.retired}
        if self.pinned is None and (self.locked is None or self.locked not in self.publishers):
            eligible = [g for g in gids if not self._preferred_elsewhere(g)]
            if len(eligible) == 1:
                gids.discard(eligible[0])
        if self.last_foreign_ns is not None and now_ns - self.last_foreign_ns <= self.hold_ns:
            gids |= set(self.foreign_by_gid)
        gids.discard(self.locked)
        return [self._endpoint(g) for g in sorted(gids)]

    def reason(self, now_ns: int) -> str:
        """'' when clean, else why the input is flagged, naming the publishers."""
        out = []
        if self.mistyped:
            types = ', '.join(sorted({e.type for e in self.mistyped}))
            out.append(f'{self.topic}: {len(self.mistyped)} publisher(s) of type {types}, not '
                       f'{self.expected_type} (no sample of it arrives): '
                       f'{", ".join(e.label() for e in self.mistyped)}')
        others = self.others(now_ns)
        if others:
            fused = self._endpoint(self.locked).label() if self.locked is not None else 'none yet'
            out.append(f'{self.topic}: {len(others)} publisher(s) other than the one fused ({fused}): '
                       f'{", ".join(e.label() for e in others)} ({self.counts["foreign"]} samples not fused)')
        return '; '.join(out)


class OutputWatch:
    """The publishers of one of the node's output topics that are not the node's own."""

    def __init__(self, topic: str) -> None:
        self.topic = topic
        self.own: set[bytes] = set()
        self.publishers: dict[bytes, Endpoint] = {}

    def observe(self, publishers: Iterable[Endpoint]) -> None:
        self.publishers = {bytes(e.gid): e for e in publishers}

    def others(self) -> list[Endpoint]:
        return [e for g, e in sorted(self.publishers.items()) if g not in self.own]

    def reason(self) -> str:
        others = self.others()
        if not others:
            return ''
        return f'{self.topic}: {len(others)} other publisher(s): {", ".join(e.label() for e in others)}'


class IntegrityMonitor:
    """
    A node's inputs, outputs and name clashes together.

    :param name: the node's fully qualified name (:func:`full_name`).
    :param inputs: input topic -> the contract's publisher node name.
    :param outputs: the output topics.
    """

    def __init__(self, name: str, inputs: dict[str, str], outputs: Iterable[str], *,
                 relock_after_ns: int = 1_000_000_000, hold_ns: int = 2_000_000_000) -> None:
        self.name = name
        self.inputs = {t: InputLock(t, node, relock_after_ns, hold_ns) for t, node in inputs.items()}
        self.outputs = {t: OutputWatch(t) for t in outputs}
        self.clashes = 0
        self.clash_events = 0          # times a clash appeared
        self.history: dict[str, str] = {}   # every finding seen, the latest per topic (or clash)

    def observe(self, listings: dict[str, list[Endpoint]], nodes: Iterable[str]) -> None:
        """The graph now: topic -> its publishers; every node's fully qualified name."""
        for topic, lock in self.inputs.items():
            lock.observe(listings.get(topic, ()))
        for topic, watch in self.outputs.items():
            watch.observe(listings.get(topic, ()))
        clashes = node_clashes(self.name, nodes)
        if clashes and not self.clashes:
            self.clash_events += 1
        self.clashes = clashes

    def admit(self, topic: str, gid: bytes, now_ns: int) -> bool:
        return self.inputs[topic].admit(gid, now_ns)

    def input_reasons(self, now_ns: int) -> list[str]:
        return [r for lock in self.inputs.values() if (r := lock.reason(now_ns))]

    def output_reasons(self) -> list[str]:
        out = [r for w in self.outputs.values() if (r := w.reason())]
        if self.clashes:
            out.append(f'{self.clashes} other node(s) named {self.name} on the domain')
        return out

    def reasons(self, now_ns: int) -> list[str]:
        """Every finding now (empty when the graph is clean); each is kept in :attr:`history`."""
        out = self.input_reasons(now_ns) + self.output_reasons()
        for r in out:
            self.history[r.split(':', 1)[0] if ':' in r else 'domain'] = r
        return out

    def foreign(self, topics: Iterable[str] | None = None) -> int:
        """Samples not fused (of ``topics``, default all inputs)."""
        return sum(self.inputs[t].counts['foreign'] for t in (self.inputs if topics is None else topics))
