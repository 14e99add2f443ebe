"""
Measurement sets: the camera's three markers and the laser of one stamp arrive as separate
messages, in any order.  :class:`MeasurementAssembler` groups them by stamp and releases each
stamp, in increasing order, when it is complete.  The ROS ``estimator`` node and ``replay`` both
use it, so a replay of a recording fuses exactly what the live estimator fused.

A stamp is complete once every sensor expected at that stamp (from the configured rates) has
delivered its part (the camera: the markers it delivered in its previous frame), or has
delivered a later stamp on that part's own topic (messages of one topic arrive in order; the
three marker topics may interleave, so another marker's later frame does not count until the
camera is two frames ahead), or ``max_wait_ns`` has passed since the stamp's first part arrived.  A sensor whose latest part is more than ``stale_ns``
older than the stamp (a silent sensor) is not waited for, so a degraded set is fused at once;
when it speaks again, its first part may come after its stamp was fused without it (a late
part, below), and from then on it is waited for again.  A duplicate, or a stamp more than
``future_skew_ns`` ahead of the clock, is refused with a :class:`PartRejected` that says why.

Late parts (out-of-sequence measurements).  A part stamped at or before the last released stamp
but at most ``max_lag_ns`` before it is accepted as *late*: :meth:`take_late` hands it over, with
the other late parts of its stamp, and the fusion engine re-filters from before that stamp
(:class:`~insar_metrology.core.fusion.FusionEngine`).  Within the lag a topic's own parts may
come in any order (the rate guard compares a part with its neighbours in stamp order).  A part
older than the lag (with ``max_lag_ns = 0``: any part not after the last released stamp) is
refused with :class:`TooLate`, so a negative time step never reaches the filter.

Load bounds.  A part stamped less than ``min_spacing`` sample periods of its sensor after the
previous accepted part of the same topic (a sensor babbling faster than its configured rate) is
refused with an :class:`Overrun`, so the fused rate of a topic is at most ``1 / min_spacing``
times its nominal rate.  At most ``max_pending`` stamps wait for the rest of their set; beyond
that the oldest is released as it is (counted in ``overflows``), so memory stays bounded whatever
arrives.

Times are integer nanoseconds.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np

__all__ = ['PartRejected', 'Overrun', 'TooLate', 'MeasurementSet', 'MeasurementAssembler', 'DEFAULT_PART_NAMES']

#: names of the four parts in rejection messages when the caller gives none
DEFAULT_PART_NAMES = ('marker 1', 'marker 2', 'marker 3', 'laser')


class PartRejected(ValueError):
    """A measurement part was refused; the message says which and why."""


class Overrun(PartRejected):
    """A part came sooner after the previous one of its topic than the rate guard allows."""


class TooLate(PartRejected):
    """A part came after its stamp was fused, and more than the lag before the last fused stamp."""


@dataclass
class MeasurementSet:
    """
    Everything measured at one stamp.

    :ivar t_ns: acquisition time [ns].
    :ivar markers: marker index (0..2) -> focal-plane coordinates ``(x, y)`` [m].
    :ivar laser: laser vector ``v`` (3,) [m] in ATT axes, or None.
    """

    t_ns: int
    markers: dict = field(default_factory=dict)
    laser: np.ndarray | None = None
    arrival_ns: int = 0

    def camera_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """``(xy (3, 2), visible (3,))`` with NaN for the markers not measured."""
        xy = np.full((3, 2), np.nan)
        visible = np.zeros(3, dtype=bool)
        for j, p in self.markers.items():
            xy[j] = p
            visible[j] = True
        return xy, visible


class MeasurementAssembler:
    """
    :param dt_ns: the sample period [ns].
    :param every: sensor -> decimation of its rate (``{'camera': 1, 'laser': 1}`` at 20 Hz each).
    :param max_wait_ns: longest wait for the rest of a set [ns].
    :param future_skew_ns: largest accepted lead of a stamp over the clock [ns].
    :param min_spacing: rate guard: least spacing of two accepted parts of one topic, in sample
        periods of its sensor (``every * dt_ns``) [1]; 0 turns the guard off.
    :param max_pending: most stamps held waiting for their set (None: unbounded).
    :param stale_ns: a sensor whose latest part is older than the stamp by more than this (and
        than two of its sample periods) is not waited for [ns] (None: always wait).
    :param max_lag_ns: the oldest late part accepted, before the last released stamp [ns]
        (0: none).
    """

    def __init__(self, dt_ns: int, every: dict, max_wait_ns: int, future_skew_ns: int,
                 min_spacing: float = 0.0, max_pending: int | None = None,
                 stale_ns: int | None = None, part_names: tuple[str, ...] | None = None,
                 max_lag_ns: int = 0) -> None:
        self.dt_ns = int(dt_ns)
        # names of the parts (markers 1..3, laser) in rejection messages: the caller's topic names
        self.part_names = tuple(part_names) if part_names is not None else DEFAULT_PART_NAMES
        if len(self.part_names) != 4:
            raise ValueError(f'part_names: 4 names (3 markers, the laser), got {self.part_names!r}')
        self.every = dict(every)
        self.max_wait_ns = int(max_wait_ns)
        self.future_skew_ns = int(future_skew_ns)
        self.min_spacing_ns = {s: int(round(min_spacing * self.every[s] * self.dt_ns)) for s in self.every}
        self.max_pending = max_pending
        self.stale_ns = (None if stale_ns is None else
                         {s: max(int(stale_ns), 2 * self.every[s] * self.dt_ns) for s in self.every})
        self.max_lag_ns = int(max_lag_ns)
        # topic ('led1'.., 'laser') -> its accepted stamps, increasing: the last one, and those
        # within the lag (the rate guard's neighbours of a late part)
        self.topic_stamps: dict[str, list[int]] = {}
        #: stamp -> the late parts of that stamp not yet taken (:meth:`take_late`)
        self.late: dict[int, MeasurementSet] = {}
        self.late_parts = {'camera': 0, 'laser': 0}    # late parts accepted
        self.overflows = 0                             # sets released early by max_pending
        self.pending: dict[int, MeasurementSet] = {}
        self.last_released_ns = -1
        self.first_ns = {'camera': None, 'laser': None}
        self.watermark = {'camera': -1, 'laser': -1}
        self.expected_markers = {0, 1, 2}

    def _check(self, t_ns: int, now_ns: int, what: str, sensor: str) -> bool:
        """Refuse a part that cannot be fused (:class:`PartRejected`); True if it is late."""
        late = t_ns <= self.last_released_ns
        if late and (not self.max_lag_ns or self.last_released_ns - t_ns > self.max_lag_ns):
            # too late to be fused, but the sensor is alive: its stream is waited for again
            if t_ns > self.watermark[sensor]:
                self._seen(sensor, t_ns)
            if self.max_lag_ns:
                raise TooLate(f'{what}: stamp {t_ns} ns is {(self.last_released_ns - t_ns) * 1e-9:.6f} s '
                              f'before the last fused stamp {self.last_released_ns} ns (more than the '
                              f'lag filter.max_lag_s {self.max_lag_ns * 1e-9} s: too late to be fused)')
            raise TooLate(f'{what}: stamp {t_ns} ns is not after the last fused stamp '
                          f'{self.last_released_ns} ns (out of order or duplicate)')
        if now_ns > 0 and t_ns - now_ns > self.future_skew_ns:
            raise PartRejected(f'{what}: stamp {t_ns} ns is {(t_ns - now_ns) * 1e-9:.3f} s in the '
                               f'future (more than {self.future_skew_ns * 1e-9} s)')
        return late

    def _rate_guard(self, sensor: str, topic: str, t_ns: int, what: str) -> None:
        stamps = self.topic_stamps.get(topic)
        if not stamps:
            return
        last = stamps[-1]
        if t_ns == last:
            raise PartRejected(f'{what}: duplicate stamp {t_ns} ns')
        if t_ns < last and not self.max_lag_ns:
            raise PartRejected(f'{what}: stamp {t_ns} ns is before the previous part of its topic '
                               f'{last} ns (out of order)')
        i = bisect.bisect_left(stamps, t_ns)
        if i < len(stamps) and stamps[i] == t_ns:
            raise PartRejected(f'{what}: duplicate stamp {t_ns} ns')
        spacing = self.min_spacing_ns[sensor]
        for other in stamps[max(i - 1, 0):i + 1]:
            if abs(t_ns - other) < spacing:
                raise Overrun(f'{what}: stamp {t_ns} ns only {abs(t_ns - other) * 1e-9:.6f} s from the '
                              f'part {other} ns of its topic (less than {spacing * 1e-9} s: faster than '
                              'the configured rate allows)')

    def _accepted(self, topic: str, t_ns: int) -> None:
        """Record an accepted stamp of ``topic``; forget those older than the lag (all but the last)."""
        stamps = self.topic_stamps.setdefault(topic, [])
        if not stamps or t_ns > stamps[-1]:
            stamps.append(t_ns)
        else:
            bisect.insort(stamps, t_ns)
        horizon = self.last_released_ns - self.max_lag_ns - self.min_spacing_ns.get('camera', 0) \
            - self.min_spacing_ns.get('laser', 0)
        if len(stamps) > 1 and stamps[0] < horizon:
            del stamps[:min(bisect.bisect_left(stamps, horizon), len(stamps) - 1)]

    def _slot(self, t_ns: int, now_ns: int, late: bool) -> MeasurementSet:
        sets = self.late if late else self.pending
        s = sets.get(t_ns)
        if s is None:
            s = sets[t_ns] = MeasurementSet(t_ns=t_ns, arrival_ns=now_ns)
        return s

    def _seen(self, sensor: str, t_ns: int) -> None:
        if self.first_ns[sensor] is None:
            self.first_ns[sensor] = t_ns
        self.watermark[sensor] = max(self.watermark[sensor], t_ns)

    def add_marker(self, j: int, t_ns: int, xy: np.ndarray, now_ns: int) -> None:
        """Add marker ``j``'s image ``(x, y)`` [m] at ``t_ns``; raises :class:`PartRejected`."""
        what = self.part_names[j]
        late = self._check(t_ns, now_ns, what, 'camera')
        topic = f'led{j + 1}'
        self._rate_guard('camera', topic, t_ns, what)
        slot = self._slot(t_ns, now_ns, late)
        if j in slot.markers:
            raise PartRejected(f'{what}: duplicate stamp {t_ns} ns')
        slot.markers[j] = (float(xy[0]), float(xy[1]))
        self._accepted(topic, t_ns)
        self.late_parts['camera'] += late
        self._seen('camera', t_ns)

    def add_laser(self, t_ns: int, v: np.ndarray, now_ns: int) -> None:
        """Add the laser vector ``v`` [m] at ``t_ns``; raises :class:`PartRejected`."""
        what = self.part_names[3]
        late = self._check(t_ns, now_ns, what, 'laser')
        self._rate_guard('laser', 'laser', t_ns, what)
        slot = self._slot(t_ns, now_ns, late)
        if slot.laser is not None:
            raise PartRejected(f'{what}: duplicate stamp {t_ns} ns')
        slot.laser = np.asarray(v, dtype=float)
        self._accepted('laser', t_ns)
        self.late_parts['laser'] += late
        self._seen('laser', t_ns)

    def take_late(self) -> list[MeasurementSet]:
        """The late parts accepted since the last call, one set per stamp, oldest first."""
        if not self.late:
            return []
        out = [self.late[t] for t in sorted(self.late)]
        self.late = {}
        return out

    def _expected(self, sensor: str, t_ns: int) -> bool:
        first = self.first_ns[sensor]
        if first is None:
            return True
        if self.stale_ns is not None and t_ns - self.watermark[sensor] > self.stale_ns[sensor]:
            return False                                   # silent: do not wait for it
        return ((t_ns - first) // self.dt_ns) % self.every[sensor] == 0

    def _complete(self, s: MeasurementSet, now_ns: int) -> bool:
        if now_ns - s.arrival_ns > self.max_wait_ns:
            return True
        t = s.t_ns
        # the camera is done with t when each expected marker is in, or its own topic has moved on
        # (one topic arrives in order; the three marker topics may interleave), or the camera is
        # two frames ahead (a marker gone out of view delivers nothing more)
        stamps = self.topic_stamps
        cam = (not self._expected('camera', t)
               or self.watermark['camera'] >= t + 2 * self.every['camera'] * self.dt_ns
               or all(j in s.markers or (stamps.get(f'led{j + 1}') or (-1,))[-1] > t for j in self.expected_markers))
        las = not self._expected('laser', t) or self.watermark['laser'] > t or s.laser is not None
        return cam and las

    def release(self, now_ns: int, flush: bool = False) -> list[MeasurementSet]:
        """
        The complete sets, oldest first (``flush``: every pending set; beyond ``max_pending``
        waiting stamps, the oldest too).
        """
        out = []
        while self.pending:
            t = min(self.pending)
            s = self.pending[t]
            if not (flush or self._complete(s, now_ns)):
                if self.max_pending is None or len(self.pending) <= self.max_pending:
                    break
                self.overflows += 1
            del self.pending[t]
            self.last_released_ns = t
            if s.markers:
                self.expected_markers = set(s.markers)
            out.append(s)
        return out
