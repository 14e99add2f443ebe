"""
Fault detection and isolation per sensor (issue #14): sequential tests on a sensor's whitened
innovations, pure numpy, driven by the caller (no clock of its own: one call per measurement).

**Whitened innovation.**  For an update of one sensor with innovation ``nu = z - h(x^-)`` against
the prediction and its covariance ``S = H P^- H^T + R = L L^T`` (Cholesky, lower), ``e = L^-1 nu``
is ``N(0, I)`` and white over time when the filter's model holds.  Component ``i`` of ``e`` is the
part of row ``i`` not explained by the rows before it (for the laser, rows x, y = range, z of the
ATT frame; for the camera, x1, y1, x2, y2, x3, y3 on the focal plane).  A sensor bias ``b`` adds
``L^-1 b`` to ``e``, a bias of ``delta`` innovation sigmas on one row ``delta`` to its component.

**Page's CUSUM**, two-sided, per component ``i``, drift ``k``, threshold ``h`` (in sigma units)::

    g+_n = max(0, g+_{n-1} + e_n - k),   g-_n = max(0, g-_{n-1} - e_n - k),   alarm: g > h

Siegmund's approximation of its average run length (ARL) for a mean shift ``delta`` of a unit
variance Gaussian sequence, one side, ``D = delta - k``, ``b = h + 1.166``::

    ARL(D) = (exp(-2 D b) + 2 D b - 1) / (2 D^2),   ARL(0) = b^2

so the in-control ARL is ``ARL0 = (exp(2 k b) - 2 k b - 1) / (2 k^2)`` and the detection delay of
a step ``delta >> k`` about ``(h + 1.166) / (delta - k)`` samples (:func:`siegmund_arl`).  With
``d`` components there are ``2 d`` one-sided statistics: the false-alarm rate of the sensor is
about ``2 d / ARL0`` per sample (:func:`cusum_threshold` inverts this for ``h``).

**Windowed NIS**: the sum of the NIS ``|e|^2`` over the last ``N`` samples against
``chi2.isf(pfa, sum of their dof)`` (a chi^2 variable with ``N dim`` dof under no fault): it sees
a variance increase or a bias spread over components that no single CUSUM collects.

**Outliers and the gate.**  A sample that the per-sample chi^2 gate rejects at its base threshold
enters the CUSUMs clipped to ``+-(k + 0.5)`` (it adds at most 0.5 to a statistic) and is left out
of the windowed NIS: isolated outliers are the gate's business (a 10-sigma outlier fed as it is
would alarm on its own; clipped, random-sign outliers at 10 sigma on half the samples need 17
same-signed ones in a row), while a bias at the gate's edge (4-6 sigma: some samples in, some
out) still accumulates.  A bias large enough to be rejected at every sample is caught by the
**rejection-run test**: a run of ``run_length`` consecutive gate rejections (the lock-out
guard's count: the guard would widen its gate or re-initialise P at that point) in which some
component kept one sign throughout is a persistent fault (random outliers of random sign give
such a run with probability ``dim 2^(1 - run_length)`` per run of rejections).

**Exclusion and recovery.**  On an alarm the sensor is *faulted* (the caller stops fusing it) and
its statistics restart from zero.  Its innovations against the prediction still feed the same
tests, and the **recovery test** counts the samples inside the base gate: ``recovery_window`` of
them with no CUSUM, windowed-NIS or rejection-run alarm in between (any alarm restarts the
statistics and the count; a gate-rejected sample is not counted, so a bias the gate rejects at
every sample is never re-admitted, while random outliers only slow the count).  Then the sensor
is re-admitted.  Biased samples just before the end of a fault that have not raised an alarm
yet count too (at most about ``(h + 1.166) / (delta - k)`` of them).  (A stricter count, only
while every statistic is below ``h / 2``, never re-admitted paper A's camera after a 10 s
exclusion: its innovations against a camera-less prediction are not quite white.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.optimize import brentq
from scipy.stats import chi2

if TYPE_CHECKING:
    from insar_metrology.core.config import FilterConfig

__all__ = ['FaultSettings', 'siegmund_arl', 'cusum_threshold', 'Cusum', 'WindowedNis', 'SensorMonitor',
           'whiten']

_SIEGMUND = 1.166            # Siegmund's correction of the threshold (2 * 0.583, Gaussian overshoot)
_REJECTED_CLIP = 0.5         # a gate-rejected sample adds at most this to a CUSUM statistic [sigma]


def siegmund_arl(k: float, h: float, delta: float = 0.0) -> float:
    """
    Siegmund's ARL [samples] of one side of Page's CUSUM (drift ``k``, threshold ``h``, sigma
    units) on a unit-variance Gaussian sequence whose mean is ``delta`` (0: the in-control ARL).
    """
    D, b = float(delta) - float(k), float(h) + _SIEGMUND
    if abs(D) < 1e-12:
        return b * b
    return (math.exp(-2.0 * D * b) + 2.0 * D * b - 1.0) / (2.0 * D * D)


def cusum_threshold(k: float, samples_per_alarm: float, statistics: int = 1) -> float:
    """
    The threshold ``h`` of ``statistics`` one-sided CUSUMs of drift ``k`` such that, together,
    they alarm once per ``samples_per_alarm`` in-control samples (each: ARL0 = statistics x that).
    """
    target = math.log(float(samples_per_alarm) * statistics)
    return float(brentq(lambda h: math.log(siegmund_arl(k, h)) - target, 1e-3, 200.0))


def whiten(nu: np.ndarray, S: np.ndarray) -> np.ndarray:
    """``L^-1 nu`` with ``S = L L^T`` (Cholesky, lower): ``nu`` (m,), ``S`` (m, m); raises LinAlgError."""
    L = np.linalg.cholesky(S)
    return np.linalg.solve(L, nu) if nu.size > 3 else _forward(L, nu)


def _forward(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Forward substitution for a small lower-triangular ``L`` (cheaper than a LAPACK call)."""
    out = np.empty_like(b, dtype=float)
    for i in range(b.shape[0]):
        out[i] = (b[i] - L[i, :i].dot(out[:i])) / L[i, i]
    return out


@dataclass(frozen=True)
class FaultSettings:
    """
    The detectors' settings (``filter.fault_*``, see :class:`insar_metrology.core.config.FilterConfig`).

    :ivar k: CUSUM drift [innovation sigma].  :ivar h: CUSUM threshold [innovation sigma].
    :ivar window: windowed-NIS window [samples].  :ivar window_pfa: its per-sample false-alarm
        probability [1].  :ivar recovery_window: samples of the recovery test [samples].
    :ivar run_length: gate rejections in a row for the rejection-run test [samples] (the
        lock-out guard's ``lockout_count``).
    """

    k: float = 1.0
    h: float = 8.6
    window: int = 20
    window_pfa: float = 1e-12
    recovery_window: int = 100
    run_length: int = 10

    @classmethod
    def from_config(cls, f: 'FilterConfig') -> 'FaultSettings':
        """From a :class:`~insar_metrology.core.config.FilterConfig`."""
        return cls(k=f.fault_cusum_k, h=f.fault_cusum_h, window=f.fault_window, window_pfa=f.fault_window_pfa,
                   recovery_window=f.fault_recovery_window, run_length=f.lockout_count)


class Cusum:
    """
    Two-sided Page CUSUMs on ``dim`` components, for ``streams`` independent sequences at once.

    :attr:`pos`, :attr:`neg` (streams, dim): the statistics ``g+``, ``g-`` (module docstring).
    """

    def __init__(self, dim: int, k: float, h: float, streams: int = 1) -> None:
        if not (k >= 0.0 and h > 0.0) or dim < 1 or streams < 1:
            raise ValueError(f'Cusum needs dim >= 1, streams >= 1, k >= 0, h > 0; got {dim}, {streams}, {k}, {h}')
        self.k, self.h = float(k), float(h)
        self.pos = np.zeros((streams, dim))
        self.neg = np.zeros((streams, dim))
        #: samples since each statistic was last zero (the CUSUM's estimate of a change's onset)
        self.age_pos = np.zeros((streams, dim), dtype=int)
        self.age_neg = np.zeros((streams, dim), dtype=int)

    def step(self, e: np.ndarray, present: np.ndarray | None = None) -> np.ndarray:
        """
        Feed ``e`` (streams, dim) (or (dim,) for one stream); ``present`` the same shape, bool:
        the components measured (the others hold).  :return: (streams, dim) bool, where an alarm
        is raised (``g+ > h`` or ``g- > h``).
        """
        e = np.asarray(e, dtype=float).reshape(self.pos.shape)
        pos = np.maximum(self.pos + e - self.k, 0.0)
        neg = np.maximum(self.neg - e - self.k, 0.0)
        step = 1
        if present is not None:
            present = np.asarray(present, dtype=bool).reshape(self.pos.shape)
            pos, neg = np.where(present, pos, self.pos), np.where(present, neg, self.neg)
            step = present.astype(int)
        self.age_pos = np.where(pos > 0.0, self.age_pos + step, 0)
        self.age_neg = np.where(neg > 0.0, self.age_neg + step, 0)
        self.pos, self.neg = pos, neg
        return (pos > self.h) | (neg > self.h)

    def reset(self, streams: np.ndarray | None = None) -> None:
        """Restart the statistics at zero (of the ``streams`` (streams,) bool, or all)."""
        if streams is None:
            streams = slice(None)
        for a in (self.pos, self.neg, self.age_pos, self.age_neg):
            a[streams] = 0


class WindowedNis:
    """
    The sum of the NIS over the last ``window`` samples of one stream against the chi^2 quantile
    of its summed dof at ``pfa`` (module docstring).
    """

    def __init__(self, window: int, pfa: float) -> None:
        if window < 1 or not 0.0 < pfa < 1.0:
            raise ValueError(f'WindowedNis needs window >= 1 and 0 < pfa < 1; got {window}, {pfa}')
        self.window, self.pfa = int(window), float(pfa)
        self._nis: list[float] = []
        self._dof: list[int] = []
        self._thresholds: dict[int, float] = {}
        self.total = 0.0

    def threshold(self, dof: int) -> float:
        """``chi2.isf(pfa, dof)`` (cached)."""
        thr = self._thresholds.get(dof)
        if thr is None:
            thr = self._thresholds[dof] = float(chi2.isf(self.pfa, dof))
        return thr

    def step(self, nis: float, dof: int) -> bool:
        """Add one sample's NIS and dof; True if the window's sum is above its quantile."""
        self._nis.append(float(nis))
        self._dof.append(int(dof))
        if len(self._nis) > self.window:
            del self._nis[0], self._dof[0]
        self.total = sum(self._nis)
        dof_sum = sum(self._dof)
        return dof_sum > 0 and self.total > self.threshold(dof_sum)

    def reset(self) -> None:
        """Empty the window."""
        self._nis.clear()
        self._dof.clear()
        self.total = 0.0


COMPONENTS = {'camera': ('x1', 'y1', 'x2', 'y2', 'x3', 'y3'), 'laser': ('x', 'y', 'z')}   # names in reasons


class SensorMonitor:
    """
    The fault state of one sensor: its CUSUMs, windowed NIS and rejection-run test while it is
    admitted, its recovery test while it is faulted (module docstring).  One call of
    :meth:`observe` per measurement of the sensor, before it is fused.

    :param sensor: 'camera' or 'laser' (the names of its components in :data:`COMPONENTS`).
    :param settings: :class:`FaultSettings`.

    :ivar faulted: whether the sensor is excluded now.  :ivar reason: why ('' when admitted):
        ``'<sensor>: <test> ...'``.  :ivar alarms: faults declared.  :ivar recoveries: re-admissions.
    :ivar last_delay: samples from the last (re)start of the statistics to the last alarm.
    """

    def __init__(self, sensor: str, settings: FaultSettings) -> None:
        if sensor not in COMPONENTS:
            raise ValueError(f'sensor must be one of {tuple(COMPONENTS)}, got {sensor!r}')
        self.sensor, self.settings = sensor, settings
        dim = len(COMPONENTS[sensor])
        self.cusum = Cusum(dim, settings.k, settings.h)
        self.window = WindowedNis(settings.window, settings.window_pfa)
        self.faulted = False
        self.reason = ''
        self.alarms = 0
        self.recoveries = 0
        self.samples = 0                  # samples observed since the statistics (re)started
        self.last_delay = 0
        self._run = 0                     # consecutive base-gate rejections
        self._signs = np.zeros(dim)       # their summed signs per component
        self._clean = 0                   # recovery: consecutive clean samples
        #: at a fault: how many samples back (this one included) the test places its onset (the
        #: alarming CUSUM's time since it was last zero, the rejection run, or the window)
        self.onset_samples = 0

    def observe(self, e: np.ndarray, present: np.ndarray | None, gated: bool) -> str:
        """
        One measurement of the sensor.

        :param e: its whitened innovation against the prediction, (dim,) over every component of
            the sensor (absent ones: any value, see ``present``).
        :param present: (dim,) bool, the components measured (None: all).
        :param gated: whether its NIS passes the per-sample gate at its base threshold.
        :return: ``'fault'`` (the sensor is faulted from this sample on, this one excluded),
            ``'recovered'`` (admitted again, this one fused), or ``''``.
        """
        dim = self.cusum.pos.shape[1]
        present = np.ones(dim, dtype=bool) if present is None else np.asarray(present, dtype=bool)
        e = np.where(present, np.asarray(e, dtype=float), 0.0)
        self.samples += 1
        alarm = self._test(e, present, gated)
        if not self.faulted:
            if alarm:
                self.faulted, self.reason = True, f'{self.sensor}: {alarm}'
                self.alarms += 1
                self.last_delay = self.samples
                self._restart()
                return 'fault'
            return ''
        if alarm:
            self._restart()
            return ''
        if not gated:                     # a rejected sample neither counts nor restarts the count
            return ''
        self._clean += 1
        if self._clean < self.settings.recovery_window:
            return ''
        self.faulted, self.reason = False, ''
        self.recoveries += 1
        self._restart()
        return 'recovered'

    def _test(self, e: np.ndarray, present: np.ndarray, gated: bool) -> str:
        """The tests on one sample: why it alarms, or ''."""
        names = COMPONENTS[self.sensor]
        if not gated:
            self._run += 1
            self._signs += np.sign(e)
            run = self.settings.run_length
            same = np.flatnonzero(np.abs(self._signs) >= run) if self._run >= run else ()
            if len(same):
                i = int(same[0])
                self.onset_samples = max(self._run, int(self.cusum.age_pos[0, i]), int(self.cusum.age_neg[0, i]))
                return (f'rejection run: {self._run} gate rejections in a row, '
                        f'{names[i]}{"+" if self._signs[i] > 0 else "-"} throughout')
            clip = self.cusum.k + _REJECTED_CLIP
            hit = self.cusum.step(np.clip(e, -clip, clip), present)[0]
        else:
            self._run = 0
            self._signs[:] = 0.0
            hit = self.cusum.step(e, present)[0]
        if hit.any():
            i = int(np.flatnonzero(hit)[0])
            c = self.cusum
            side, g, age = (('+', c.pos[0, i], c.age_pos[0, i]) if c.pos[0, i] > c.h
                            else ('-', c.neg[0, i], c.age_neg[0, i]))
            self.onset_samples = int(age)
            return f'cusum {names[i]}{side} (g = {g:.1f} > h = {self.cusum.h:g})'
        if gated and self.window.step(float(e.dot(e)), int(present.sum())):
            self.onset_samples = len(self.window._nis)
            return (f'windowed NIS {self.window.total:.1f} over {len(self.window._nis)} samples '
                    f'> chi2 quantile {self.window.threshold(sum(self.window._dof)):.1f}')
        return ''

    def clear(self) -> None:
        """Admit the sensor again with every statistic restarted (a new filter); counters kept."""
        self.faulted, self.reason = False, ''
        self._restart()

    def _restart(self) -> None:
        """Restart every statistic (after an alarm, a failed recovery sample, a re-admission)."""
        self.cusum.reset()
        self.window.reset()
        self._run = 0
        self._signs[:] = 0.0
        self._clean = 0
        self.samples = 0
