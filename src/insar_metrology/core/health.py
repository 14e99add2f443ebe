"""
The estimator's health state machine, driven by the caller's clock (no ROS: the node feeds it and
publishes what it says; the tests drive it with a fake clock).

States (the diagnostics ``state``):

- ``INITIALISING`` until the first published estimate (nothing is published before it);
- ``OK``;
- ``DEGRADED`` while a sensor is stale: its last accepted stamp is older than ``sensor_timeout_s``
  on the clock (``'timeout'``), or nothing has arrived on its topics for longer than its silence
  limit (``'silent'``: the QoS deadline of the topic contract, ``graph.deadline_periods`` sample
  periods on the wall clock; the camera only when every expected marker is silent).  Both are
  read from the clock by the caller's timer: detection does not depend on the middleware's
  deadline events (the deadline stays offered and requested, as a contract); or while a sensor
  is **faulted**: the fault tests of :mod:`insar_metrology.core.faults` flagged it and it is
  excluded from the fusion (:meth:`HealthMonitor.faulted`, with the reason naming the sensor
  and the test) until its recovery test passes;
- ``COASTING`` while, after the first estimate, no set has been fused and no sensor message has
  arrived for ``coast_after_s``;
- ``SAFE`` after a failed output integrity check, until the next published estimate.

Every time argument is the caller's clock [ns] (sim time or wall time, as the node's clock).
"""

from __future__ import annotations

from typing import Iterable

__all__ = ['STATE_INIT', 'STATE_OK', 'STATE_DEGRADED', 'STATE_COASTING', 'STATE_SAFE', 'STATES', 'SENSORS',
           'HealthMonitor']

STATE_INIT, STATE_OK, STATE_DEGRADED, STATE_COASTING, STATE_SAFE = (
    'INITIALISING', 'OK', 'DEGRADED', 'COASTING', 'SAFE')
STATES = (STATE_INIT, STATE_OK, STATE_DEGRADED, STATE_COASTING, STATE_SAFE)
SENSORS = ('camera', 'laser')


class HealthMonitor:
    """
    The state machine of the module docstring.

    :param sensor_timeout_s: stamp age after which a sensor is stale [s] (``graph.sensor_timeout_s``).
    :param coast_after_s: silence after which the estimator coasts [s] (``graph.coast_after_s``).
    :param silence_s: sensor -> the longest gap between two messages on each of its topics [s]
        (the QoS deadline, :func:`insar_metrology.nodes.common.sensor_deadline_s`); 0 or absent:
        no silence limit (sim time, where a wall-clock deadline means nothing).
    """

    def __init__(self, sensor_timeout_s: float, coast_after_s: float,
                 silence_s: dict[str, float] | None = None) -> None:
        if not sensor_timeout_s > 0 or not coast_after_s > 0:
            raise ValueError(f'sensor_timeout_s and coast_after_s must be > 0, got {sensor_timeout_s}, '
                             f'{coast_after_s}')
        silence_s = dict(silence_s or {})
        if set(silence_s) - set(SENSORS) or not all(v >= 0 for v in silence_s.values()):
            raise ValueError(f'silence_s: sensor -> limit >= 0 [s] for {SENSORS}, got {silence_s}')
        self.timeout_ns = sensor_timeout_s * 1e9
        self.coast_ns = coast_after_s * 1e9
        self.silence_ns = {s: silence_s.get(s, 0.0) * 1e9 for s in SENSORS}
        self.state = STATE_INIT
        self.last_seen_ns: dict[str, int | None] = dict.fromkeys(SENSORS)   # last accepted stamp
        self.last_arrival_ns: int | None = None                              # clock at the last message
        self.arrival_ns: dict[str, int] = {}   # topic ('led1'.., 'laser') -> clock at its last message
        self.stale_events = dict.fromkeys(SENSORS, 0)   # times a delivering sensor became stale (after the first estimate)
        self.fault_events = dict.fromkeys(SENSORS, 0)   # times a sensor became faulted
        self.faults: dict[str, str] = {}                # sensor -> why it is faulted (faulted ones only)
        self.integrity = ''                             # graph integrity findings ('' : clean; core.integrity)
        self.unisolated = ''                            # fault alarms not isolated to one sensor ('' : none)
        self._stale: set[str] = set()

    # ---------------------------------------------------------------- inputs
    def arrived(self, topic: str, now_ns: int) -> None:
        """A message of ``topic`` ('led1'..'led3', 'laser') arrived at ``now_ns`` (valid or not)."""
        self.last_arrival_ns = now_ns
        self.arrival_ns[topic] = now_ns

    def accepted(self, sensor: str, stamp_ns: int) -> None:
        """A part of ``sensor`` with stamp ``stamp_ns`` was accepted (a late part changes nothing)."""
        last = self.last_seen_ns.get(sensor)
        if last is None or stamp_ns > last:
            self.last_seen_ns[sensor] = stamp_ns

    def published(self) -> None:
        """An estimate was published: the first one, or the first after ``SAFE``, makes the state ``OK``."""
        if self.state in (STATE_INIT, STATE_SAFE):
            self.state = STATE_OK

    def faulted(self, sensor: str, reason: str) -> None:
        """
        ``sensor``'s fault state: ``reason`` (non-empty) while it is excluded by a fault test,
        '' once it is re-admitted.  A faulted sensor makes the state ``DEGRADED`` (at the next
        :meth:`update`); the reason is kept in :attr:`faults`.
        """
        if sensor not in SENSORS:
            raise ValueError(f'sensor must be one of {SENSORS}, got {sensor!r}')
        if reason:
            if sensor not in self.faults:
                self.fault_events[sensor] += 1
            self.faults[sensor] = str(reason)
        else:
            self.faults.pop(sensor, None)

    def integrity_flagged(self, reason: str) -> None:
        """
        The graph integrity findings (:mod:`insar_metrology.core.integrity`: a second publisher on
        an input, named): non-empty makes the state ``DEGRADED`` (at the next :meth:`update`).
        """
        self.integrity = str(reason)

    def unisolated_alarms(self, reason: str) -> None:
        """
        Fault alarms the engine could not isolate to one sensor (``FusionEngine.unisolated``:
        both sensors stay in): non-empty makes the state ``DEGRADED`` (at the next :meth:`update`).
        """
        self.unisolated = str(reason)

    def integrity_failed(self) -> None:
        """The output integrity check failed: ``SAFE`` until the next published estimate."""
        self.state = STATE_SAFE

    # ---------------------------------------------------------------- queries
    def sensor_ages_s(self, now_ns: int) -> dict[str, float]:
        """sensor -> age of its last accepted stamp at ``now_ns`` [s] (inf before the first)."""
        return {s: (now_ns - t) * 1e-9 if t is not None else float('inf') for s, t in self.last_seen_ns.items()}

    def silent_topics(self, now_ns: int) -> set[str]:
        """The topics heard from once whose last message is older than their sensor's silence limit."""
        return {topic for topic, t in self.arrival_ns.items()
                if (limit := self.silence_ns['laser' if topic == 'laser' else 'camera'])
                and now_ns - t > limit}

    def stale_sensors(self, now_ns: int, expected_markers: Iterable[int]) -> dict[str, str]:
        """sensor -> why it is stale ('timeout' by stamp age, 'silent' by arrival age), stale ones only."""
        out = {s: 'timeout' for s, t in self.last_seen_ns.items()
               if t is None or now_ns - t > self.timeout_ns}
        silent = self.silent_topics(now_ns)
        expected = {f'led{j + 1}' for j in expected_markers}
        if expected and expected <= silent:
            out.setdefault('camera', 'silent')
        if 'laser' in silent:
            out.setdefault('laser', 'silent')
        return out

    def coasting(self, now_ns: int, initialised: bool, last_fused_ns: int) -> bool:
        """No set fused and no sensor message for ``coast_after_s`` (after the first update)."""
        return (initialised and now_ns - last_fused_ns > self.coast_ns
                and (self.last_arrival_ns is None or now_ns - self.last_arrival_ns > self.coast_ns))

    def update(self, now_ns: int, initialised: bool, last_fused_ns: int,
               expected_markers: Iterable[int]) -> bool:
        """
        Re-evaluate OK / DEGRADED (a sensor stale or faulted) / COASTING at ``now_ns``
        (INITIALISING and SAFE hold); True if it changed.
        """
        if self.state in (STATE_INIT, STATE_SAFE):
            return False
        stale = set(self.stale_sensors(now_ns, expected_markers))
        for sensor in stale - self._stale:
            if self.last_seen_ns[sensor] is not None:     # one that had delivered: not the start
                self.stale_events[sensor] += 1
        self._stale = stale
        if self.coasting(now_ns, initialised, last_fused_ns):
            new = STATE_COASTING
        else:
            new = STATE_DEGRADED if stale or self.faults or self.integrity or self.unisolated else STATE_OK
        changed = new != self.state
        self.state = new
        return changed
