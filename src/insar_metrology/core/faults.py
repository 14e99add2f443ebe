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

**Matched tests** (a bias that the filter absorbs).  Where the filter can explain a bias on
row ``r`` by moving its state (paper A's range: a 1 mm-per-step position walk, and a camera that
sees range only through the LEDs' image scale), the innovations show the bias for 2-3 samples and
then only a small steady pattern, which the component CUSUMs (drift ``k``) never collect.  With
the steady gain ``K`` of the time-invariant filter (``P^-`` the steady prior, ``S = H P^- H^T + R``,
``A = (I - K H) Phi``) a constant bias ``b e_r`` on the measurement makes the state follow
``U b`` with ``U = (I - A)^-1 K e_r`` and the innovation's mean converge to ``rho_r b``,
``rho_r = e_r - H Phi U`` (the *steady signature*; nonzero whenever the data carry information on
the bias: an augmented filter with a constant bias state shows that information growing linearly in
time, e.g. paper A's range bias known to 0.75 mm after 100 samples and 0.27 mm after 1000).  The
matched statistic ``s = g^T nu / sqrt(g^T S_k g)``, ``g = S^-1 rho_r``, is the generalised
likelihood ratio's projection for that signature: ``N(0, 1)`` at every sample under no fault
(normalised by the set's own ``S_k = H P^-_k H^T + R`` over the components present: any ``g``
gives a unit variance, the steady one gives the most power), mean ``a_r b`` under the bias,
``a_r = sqrt(rho_r^T S^-1 rho_r)``.  A two-sided CUSUM runs on ``s`` for every row whose bias
of the design size (``filter.fault_matched_sigma`` innovation sigmas) the component CUSUMs miss
when fed its *expected* whitened innovations (:func:`component_sees`: the transient is absorbed
before they reach ``h``), with drift ``k_r`` = half its steady shift ``a_r b`` and the component
CUSUMs' in-control ARL (``h_r`` solves ``ARL0(k_r, h_r) = ARL0(k, h)``): on paper A the laser's
range only (``k_r`` 0.245, ``h_r`` 33.0), on srtm none (its walk is 0.1 mm/sqrt(s): the transient
lasts, the components catch every row).  Only rows that need it: a test of small drift also
collects any small persistent model error (the srtm camera's y2 test, tried, alarmed on clean data
of the exact sensors).  Its alarm is the row's sensor's,
with the same exclusion, onset (its last zero) and roll-back.  (:func:`matched_signatures`,
:class:`MatchedRows`.)

**The bias hypothesis in the covariance.**  Until a matched test alarms, the filter carries the
bias it absorbs (paper A's range: a 3-sigma bias takes 83-215 samples to flag, near the
information bound above), and its covariance does not know: the estimate is outside its 3 sigma
while the test collects evidence.  So the published covariance is that of the two-hypothesis
mixture (no bias; a bias ``b`` on row ``r`` since the test's window began), to second order:
the filter's own ``T P T^T`` plus, per matched test, the posterior probability of its bias
``w_r`` times the bias's posterior second moment along the output's response to a bias that began
with the window, ``T U_n e_r``, ``U_n = (I - A^n) U`` after its ``n`` samples (:func:`bias_covariance`,
:meth:`MatchedRows.response`: the steady ``U`` instead, which paper A's slow attitude states reach
only after ~1000 s, put 20-80 times the attitude variance the bias causes in a window of 100-200
samples, with the wrong sign on z; the published 6-dof NEES on the steps with a term then had a
median of 24, and has 5.4 now).  Both come from the test's statistics over its CUSUM window (the onset
a step's GLR favours, :meth:`SensorMonitor.matched_evidence`) by the conjugate Gaussian model
of :func:`bias_evidence` (the step in the statistic's mean ``N(0, (2 k_r)^2)`` a priori: a
bias of the design size) and Bayes' rule with the prior ``filter.fault_prior``
(:func:`bias_weight`), from a posterior probability of 0.1 on.

**Onset hypotheses** (``filter.fault_onset_prior``).  The window's evidence is the steady
statistic's (~0.5 sigma per sample at the design bias), but a bias shows most at its onset: its
first innovation carries it whole, then a transient of 2-3 samples, then the steady pattern (paper
A's range, per unit bias: information 9.1, 1.6, 0.5, then 0.32 per sample, in units of the design
bias's inverse square).  So the hypotheses also include a bias that began ``j`` fused samples ago,
for every ``j`` of the last ``_ONSET_WINDOW`` (256): with the time-varying signature ``rho_j =
e_r - H Phi U_j`` (``U_j`` :meth:`MatchedRows.response`), whitened ``w_j = S^-1 rho_j``, the matched
sum over the onset's samples ``z = sum_j w_j^T nu_j`` is N(0, I) under no bias and N(b I, I) under a
bias ``b``, ``I = sum_j rho_j^T S^-1 rho_j``, so the conjugate model (a bias ``N(0, tau^2)``, ``tau``
the design bias) gives each onset's Bayes factor and the bias's posterior (:func:`onset_evidence`;
:func:`bias_evidence` is its case ``I = n``), kept per onset by an :class:`OnsetBank` (a sample the
filter rejected moves no state: its onsets' lags do not advance, and it adds at most 3 of its
sigma).  Each onset has the prior ``fault_onset_prior`` (1e-5: measured, with the window and the
0.1 threshold, in ``docs/failure_behaviour.md``), the window keeps ``fault_prior``, and Bayes'
rule runs over no bias, the window and every onset; the term is each hypothesis's probability
times its ``E[b^2]`` along its own response (``T U_j e_r`` for an onset ``j`` samples back).  The
total probability never falls below the window's alone (the onsets only add odds); on clean
paper A data it enters at 0.20 % of the steps (0.15 % for the window alone), and during a 3-sigma
range bias the worst run's cover goes from 53.5 % to 65 % of the steps (measured in
``docs/failure_behaviour.md``).

The filter itself is unchanged (its state, ``P``, gate, tests): only the output's covariance
grows, and only while the evidence grows; at an alarm the statistics restart and the sensor is
excluded (the term is gone), and with no matched test (srtm) nothing changes.  The priors trade
the clean-data consistency for the cover during a fault (measured in
``docs/failure_behaviour.md``).

**Onset of a ramp.**  An alarm places the fault's onset where its CUSUM was last zero (or at the
start of the rejection run, or of the window): right for a step, late for a slow ramp, whose
mean crosses the drift ``k`` only some time after it began (srtm's laser range at 0.5 sigma/s:
the roll-back from there left the absorbed start of the ramp in, and the estimate outside its
3 sigma at every step after the fault).  So at an alarm the alarming statistic's own recent
values (signed by the alarm, a gate-rejected sample clipped as the CUSUM takes it) are also fitted
by the two one-parameter change models of Willsky and Jones' generalised likelihood ratio, over
every onset ``j`` samples back: a step (``GLR = (sum x)^2 / j``) and a ramp from zero
(``(sum_m (m + 1) x_m)^2 / sum (m + 1)^2``, ``m`` counted from the onset).  If the ramp explains
the data better than any step, the onset moves back to the ramp's (never forward):
:func:`ramp_onset`.  A roll-back that reaches too far only re-fuses clean sets without the
sensor (an honest, slightly larger covariance).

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

**Isolation** (the caller's: :class:`~insar_metrology.core.fusion.FusionEngine`).  An alarm on
one sensor is acted on only if the other sensor's innovations were consistent before the
alarm's onset (:meth:`SensorMonitor.consistent_before`: its NIS over its last
``recovery_window`` gated samples before the onset within ``chi2.isf(isolation_pfa, dof)``);
else :meth:`SensorMonitor.hold` keeps the sensor in as *suspect* (an unisolated alarm) until
its recovery test passes.  The CUSUMs of one monitor run on plain floats (3-6 components: a
tenth of the numpy calls' cost); :class:`Cusum` is the same test on arrays, for many streams.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Sequence

import numpy as np
from scipy.optimize import brentq
from scipy.stats import binom, chi2

if TYPE_CHECKING:
    from insar_metrology.core.config import FilterConfig

__all__ = ['FaultSettings', 'siegmund_arl', 'cusum_threshold', 'Cusum', 'WindowedNis', 'SensorMonitor',
           'whiten', 'matched_signatures', 'component_sees', 'MatchedRows', 'COMPONENTS', 'ramp_onset',
           'bias_weight', 'bias_evidence', 'bias_covariance', 'onset_evidence', 'OnsetBank']

_SIEGMUND = 1.166            # Siegmund's correction of the threshold (2 * 0.583, Gaussian overshoot)
_REJECTED_CLIP = 0.5         # a gate-rejected sample adds at most this to a CUSUM statistic [sigma]
_RECENT = 512                # samples kept per sensor (times, NIS) besides the isolation test's
_ONSET_SPAN = 512            # samples of each statistic kept for the ramp onset (ramp_onset)
_MATCHED_MIN_SHIFT = 1e-3    # a matched test's steady shift at the design bias below this: no test [1]
_MATCHED_CLIP = 2.0          # a matched statistic grows by at most this per sample [sigma]
_RESPONSE_TABLE = 1 << 14    # samples of a bias's response tabulated per matched row (MatchedRows.response)
_MIN_WEIGHT = 0.1            # a bias hypothesis enters the covariance from this posterior probability [1]
_MATCHED_HORIZON = 400       # samples of the expected response the component CUSUMs are checked on
_ONSET_WINDOW = 256          # onset hypotheses per matched test: the last this many fused samples (OnsetBank)
_ONSET_CLIP = 3.0            # a sample the filter rejected adds at most this to an onset's sum [its sigma]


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
        lock-out guard's ``lockout_count``).  :ivar isolation_pfa: the isolation test's chi^2 tail
        probability [1] (:meth:`SensorMonitor.inconsistent_before`).
    :ivar matched_sigma: the design bias of the matched tests [innovation sigma] (0: none).
    :ivar gate_pfa: the per-sample gate's rejection probability of a clean sample [1] (0: no gate).
    :ivar frozen_camera: identical raw measurements in a row for the camera's frozen-sensor test
        [samples] (0: no test).  :ivar frozen_laser: the laser's.
    """

    k: float = 1.0
    h: float = 8.6
    window: int = 20
    window_pfa: float = 1e-12
    recovery_window: int = 100
    run_length: int = 10
    isolation_pfa: float = 1e-3
    matched_sigma: float = 3.0
    gate_pfa: float = 1e-4
    frozen_camera: int = 0
    frozen_laser: int = 0

    @classmethod
    def from_config(cls, f: 'FilterConfig') -> 'FaultSettings':
        """From a :class:`~insar_metrology.core.config.FilterConfig`."""
        return cls(k=f.fault_cusum_k, h=f.fault_cusum_h, window=f.fault_window, window_pfa=f.fault_window_pfa,
                   recovery_window=f.fault_recovery_window, run_length=f.lockout_count,
                   isolation_pfa=f.fault_isolation_pfa, matched_sigma=f.fault_matched_sigma,
                   gate_pfa=(1.0 - f.gate_probability) if f.gate_enabled else 0.0,
                   frozen_camera=f.fault_frozen_camera, frozen_laser=f.fault_frozen_laser)


def ramp_onset(x: Sequence[float | None]) -> tuple[int, int]:
    """
    The change models of the module docstring (*Onset of a ramp*) on ``x``, a statistic's recent
    values signed by the alarm (oldest first, ``N(0, 1)`` before a change; None: a sample the
    statistic did not see, skipped).

    :return: ``(j_step, j_ramp)``: the number of samples back (the newest is 1; skipped ones
        counted) where the best step and the best ramp from zero began; ``j_ramp`` is 0 unless the
        ramp's GLR exceeds the step's (the data look like a ramp).
    """
    best_step = best_ramp = 0.0
    j_step = j_ramp = 0
    # over the present samples of the last j: their number, sum x, sum w x, sum w, sum w^2, with
    # w = the ramp's weight (m + 1, m the samples since the onset, skipped ones counted)
    n, s, a, w1, w2 = 0, 0.0, 0.0, 0, 0
    j = 0
    for v in reversed(x):      # one sample further back: every weight grows by one
        j += 1
        a += s
        w2 += 2 * w1 + n
        w1 += n
        if v is not None:
            n, s, a, w1, w2 = n + 1, s + v, a + v, w1 + 1, w2 + 1   # the new oldest: weight 1
        if n == 0:
            continue
        if s > 0.0 and s * s / n > best_step:
            best_step, j_step = s * s / n, j
        if a > 0.0 and a * a / w2 > best_ramp:
            best_ramp, j_ramp = a * a / w2, j
    return j_step, (j_ramp if best_ramp > best_step else 0)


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
        self.dof = 0                      # the window's summed dof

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
        self.dof += dof
        if len(self._nis) > self.window:
            self.dof -= self._dof[0]
            del self._nis[0], self._dof[0]
        self.total = sum(self._nis)
        if self.dof <= 0:
            return False
        thr = self._thresholds.get(self.dof)
        return self.total > (self.threshold(self.dof) if thr is None else thr)

    def reset(self) -> None:
        """Empty the window."""
        self._nis.clear()
        self._dof.clear()
        self.total = 0.0
        self.dof = 0


COMPONENTS = {'camera': ('x1', 'y1', 'x2', 'y2', 'x3', 'y3'), 'laser': ('x', 'y', 'z')}   # names in reasons


class SensorMonitor:
    """
    The fault state of one sensor: its CUSUMs, windowed NIS and rejection-run test while it is
    admitted, its recovery test while it is faulted or suspect (module docstring).  One call of
    :meth:`observe` per measurement of the sensor, before it is fused.

    :param sensor: 'camera' or 'laser' (the names of its components in :data:`COMPONENTS`).
    :param settings: :class:`FaultSettings`.

    :ivar faulted: whether the sensor is excluded now.  :ivar reason: why ('' when admitted):
        ``'<sensor>: <test> ...'``.  :ivar alarms: faults declared.  :ivar recoveries: re-admissions.
    :ivar suspect: an alarm that was not isolated to this sensor (:meth:`hold`), kept until the
        recovery test passes ('' when none).  :ivar unisolated_alarms: how many.
    :ivar last_delay: samples from the last (re)start of the statistics to the last alarm.
    """

    def __init__(self, sensor: str, settings: FaultSettings) -> None:
        if sensor not in COMPONENTS:
            raise ValueError(f'sensor must be one of {tuple(COMPONENTS)}, got {sensor!r}')
        self.sensor, self.settings = sensor, settings
        dim = len(COMPONENTS[sensor])
        # the two-sided CUSUMs of :class:`Cusum` on one stream, in plain floats (faster than
        # numpy for 3-6 components): g+, g-, and the samples since each was last zero
        self.pos, self.neg = [0.0] * dim, [0.0] * dim
        self.age_pos, self.age_neg = [0] * dim, [0] * dim
        self.window = WindowedNis(settings.window, settings.window_pfa)
        for n in range(1, settings.window + 1):       # warm up the quantiles of the unmasked windows
            self.window.threshold(n * dim)
        self.faulted = False
        self.reason = ''
        self.suspect = ''
        self.alarms = 0
        self.unisolated_alarms = 0
        self.recoveries = 0
        self.samples = 0                  # samples observed since the statistics (re)started
        self.seen = 0                     # samples observed in all
        self.last_delay = 0
        self._run = 0                     # consecutive base-gate rejections
        self._signs = [0] * dim           # their summed signs per component
        self._clean = 0                   # recovery: consecutive clean samples
        self._repeats = 0                 # raw measurements in a row equal to the one before (count_repeat)
        #: the frozen-sensor test's identical measurements in a row (< 2: no test)
        self.frozen_n = settings.frozen_camera if sensor == 'camera' else settings.frozen_laser
        #: the fault declared is certain (the frozen-sensor test): no isolation test
        self.certain = False
        #: the last samples, ``(t, NIS, dof, gated)``, oldest first (the isolation test)
        self.recent: deque = deque(maxlen=_RECENT + settings.recovery_window)
        #: at a fault: how many samples back (this one included) the test places its onset (the
        #: alarming CUSUM's time since it was last zero, the rejection run, or the window)
        self.onset_samples = 0
        #: at a fault: how many samples back the roll-back starts: :attr:`onset_samples`, or further
        #: back where a ramp explains the alarming statistic better (:func:`ramp_onset`)
        self.rollback_samples = 0
        self._allowed: dict = {}          # (pfa, gate_pfa) -> the isolation test's rejections allowed
        #: the matched tests of this sensor's rows (:meth:`add_matched`): names, drifts, thresholds
        self.matched: tuple[tuple[str, ...], tuple[float, ...], tuple[float, ...]] = ((), (), ())
        self.mpos: list[float] = []
        self.mneg: list[float] = []
        self.mage_pos: list[int] = []
        self.mage_neg: list[int] = []
        #: since the statistics (re)started: the values the CUSUMs took, per sample (absent
        #: components None), and the matched statistics' (clipped) values, for :func:`ramp_onset`
        self._hist: deque = deque(maxlen=_ONSET_SPAN)
        self._mhist: deque = deque(maxlen=_ONSET_SPAN)
        #: the onset hypotheses of each matched test (:class:`OnsetBank`; empty: none)
        self.onsets: list[OnsetBank] = []
        self._onset_pending: list[np.ndarray] | None = None

    def add_matched(self, names: tuple[str, ...], k: tuple[float, ...], h: tuple[float, ...],
                    onsets: Sequence[OnsetBank] | None = None) -> None:
        """
        Run matched CUSUMs (module docstring) on this sensor's statistics passed to :meth:`observe`;
        with ``onsets`` (one :class:`OnsetBank` per test), the onset hypotheses too, fed the
        ``onset`` statistics of :meth:`observe` once :meth:`commit_onsets` says whether the filter
        fused the sample.
        """
        self.matched = (tuple(names), tuple(float(x) for x in k), tuple(float(x) for x in h))
        self.onsets = [] if onsets is None else list(onsets)
        self._restart()

    def commit_onsets(self, fused: bool) -> None:
        """
        Step the onset banks with the statistics of the last :meth:`observe` (if any);
        ``fused``: whether the filter fused that sample.
        """
        pending, self._onset_pending = self._onset_pending, None
        if pending is not None:
            for bank, d in zip(self.onsets, pending):
                bank.step(d, fused)

    def restart_onsets(self) -> None:
        """
        The onset hypotheses restart, as on an incomplete set: a set without this sensor's part,
        or one whose other sensor's part the filter rejected (its innovation is an outlier).
        """
        for bank in self.onsets:
            bank.reset()
        self._onset_pending = None

    def observe(self, e: np.ndarray, present: np.ndarray | None, gated: bool, t: float | None = None,
                matched: list[float] | None = None, onset: list[np.ndarray] | None = None,
                repeat: bool | None = None) -> str:
        """
        One measurement of the sensor.

        :param e: its whitened innovation against the prediction, (dim,) over every component of
            the sensor (absent ones: any value, see ``present``); an array or a list of floats.
        :param present: (dim,) bool, the components measured (None: all).
        :param gated: whether its NIS passes the per-sample gate at its base threshold.
        :param t: its time [s] (None: the count of samples), kept in :attr:`recent`.
        :param matched: the matched statistics of the sample (:class:`MatchedRows`), one per
            test of :meth:`add_matched`, while the sensor is admitted (None: not this sample).
        :param onset: the onset statistics of the sample (:meth:`MatchedRows.onset_statistics`),
            one (J,) array per test, held for :meth:`commit_onsets`; None while the sensor is
            admitted and has onset banks: the set is incomplete, and the banks restart.
        :param repeat: the sample's raw measurement is the same, bit for bit, as the sensor's one
            before (the frozen-sensor test: ``frozen_<sensor>`` in a row, the first included, are a
            certain fault, :attr:`certain`; while faulted, such a run restarts the recovery test, a
            shorter one is no clean sample); None: counted already (:meth:`count_repeat`).
        :return: ``'fault'`` (the sensor is faulted from this sample on, this one excluded),
            ``'recovered'`` (admitted again, this one fused), ``'cleared'`` (a suspect passed
            the recovery test), or ``''``.
        """
        v = e.tolist() if isinstance(e, np.ndarray) else [float(x) for x in e]
        if present is not None:
            present = np.asarray(present, dtype=bool).tolist()
            if all(present):
                present = None
            else:
                v = [x if q else 0.0 for x, q in zip(v, present)]
        self.samples += 1
        self.seen += 1
        nis = sum([x * x for x in v])
        self.recent.append((self.seen if t is None else t, nis, len(v) if present is None else sum(present),
                            gated))
        if repeat is not None:
            self.count_repeat(repeat)
        alarm = self._test(v, present, gated, nis)
        frozen = self._frozen()
        if frozen and not self.faulted:
            alarm = frozen
        if not alarm and matched is not None and not self.faulted:
            alarm = self._matched_step(matched, gated)
        if self.onsets and not self.faulted and not alarm:
            self._onset_pending = onset
            if onset is None:
                for bank in self.onsets:
                    bank.reset()
        if not self.faulted:
            if alarm:
                self.faulted, self.reason = True, f'{self.sensor}: {alarm}'
                self.certain = bool(frozen)
                self.alarms += 1
                self.last_delay = self.samples
                self._restart()
                return 'fault'
            if not (self.suspect and gated):
                return ''
        elif alarm:
            self._restart()
            return ''
        if not gated:                     # a rejected sample neither counts nor restarts the count
            return ''
        if self.frozen_now():             # (frozen: the recovery starts again once it moves)
            self._clean = 0
            return ''
        if self._repeats:                 # (a chance repeat of a quantised sensor: no clean sample)
            return ''
        self._clean += 1
        if self._clean < self.settings.recovery_window:
            return ''
        self._restart()
        if not self.faulted:
            self.suspect = ''
            return 'cleared'
        self.faulted, self.reason = False, ''
        self.recoveries += 1
        return 'recovered'

    def count_repeat(self, repeat: bool) -> None:
        """One raw measurement into the frozen-sensor test's run: whether it repeats the one before."""
        self._repeats = self._repeats + 1 if repeat else 0

    def frozen_now(self) -> bool:
        """The last ``frozen_n`` raw measurements were identical (``frozen_n`` >= 2; else no test)."""
        return self.frozen_n >= 2 and self._repeats + 1 >= self.frozen_n

    def _frozen(self) -> str:
        """
        The frozen-sensor test: why it alarms ('' if not); the onset at the first repeat (the
        first of the identical samples is the sensor's last real one, at its own stamp).
        """
        if not self.frozen_now():
            return ''
        self.onset_samples = self.rollback_samples = self._repeats
        return f'frozen: {self._repeats + 1} identical measurements in a row'

    def hold(self) -> str:
        """
        Turn the fault just declared into an unisolated alarm: the sensor stays admitted and
        :attr:`suspect` (until its recovery test passes); :return: the reason.
        """
        reason = self.reason
        self.faulted, self.reason, self.suspect = False, '', reason
        self.alarms -= 1
        self.unisolated_alarms += 1
        self._restart()
        return reason

    def onset_time(self) -> float:
        """The time of the sample where the last alarm placed its onset (:attr:`onset_samples` back)."""
        n = min(max(self.onset_samples, 1), len(self.recent))
        return self.recent[-n][0] if n else math.inf

    def consistent_before(self, t: float, pfa: float) -> bool:
        """
        The isolation test: whether this sensor's last ``recovery_window`` samples inside the
        gate before ``t`` (the onset of the other sensor's alarm) are at least half that many
        and sum to a NIS at most ``chi2.isf(pfa, their dof)``, with no more gate rejections
        among them than clean data gives at ``pfa`` (:meth:`_rejections_allowed`): its
        innovations were shown consistent before the other sensor changed (the evidence that
        would re-admit a sensor).
        """
        samples = self.settings.recovery_window
        nis = dof = n = rejected = 0
        for ti, v, d, gated in reversed(self.recent):
            if ti >= t:
                continue
            if not gated:
                rejected += 1
                continue
            nis, dof, n = nis + v, dof + d, n + 1
            if n == samples:
                break
        return (2 * n >= samples and nis <= float(chi2.isf(pfa, dof))
                and rejected <= self._rejections_allowed(pfa))

    def _rejections_allowed(self, pfa: float) -> int:
        """
        The most gate rejections among ``recovery_window`` clean samples at tail probability
        ``pfa`` (binomial, the gate's ``gate_pfa`` per sample; 1 for the 0.9999 gate): more, just
        before another sensor's alarm, is this sensor's own fault (a bias the gate rejects, then
        absorbed: the other sensor's innovations see it first).
        """
        key = (pfa, self.settings.gate_pfa)
        got = self._allowed.get(key)
        if got is None:
            p, n, r = self.settings.gate_pfa, self.settings.recovery_window, 0
            if p > 0.0:
                while binom.sf(r, n, p) > pfa:
                    r += 1
            got = self._allowed[key] = r
        return got

    def _test(self, v: list, present: list | None, gated: bool, nis: float) -> str:
        """The tests on one sample (``v`` its components, absent ones 0): why it alarms, or ''."""
        if not gated:
            self._run += 1
            signs = self._signs
            for i, x in enumerate(v):
                signs[i] += (x > 0.0) - (x < 0.0)
            run = self.settings.run_length
            if self._run >= run:
                same = [i for i, n in enumerate(signs) if abs(n) >= run]
                if same:
                    i = same[0]
                    self._onset(self._hist, i, signs[i] > 0, max(self._run, self.age_pos[i], self.age_neg[i]))
                    return (f'rejection run: {self._run} gate rejections in a row, '
                            f'{COMPONENTS[self.sensor][i]}{"+" if signs[i] > 0 else "-"} throughout')
            clip = self.settings.k + _REJECTED_CLIP
            hit = self._step([max(-clip, min(clip, x)) for x in v], present)
        else:
            if self._run:
                self._run = 0
                self._signs = [0] * len(v)
            hit = self._step(v, present)
        if hit >= 0:
            return self._cusum_reason(hit)
        if gated and self.window.step(nis, len(v) if present is None else sum(present)):
            self.onset_samples = self.rollback_samples = len(self.window._nis)
            return (f'windowed NIS {self.window.total:.1f} over {len(self.window._nis)} samples '
                    f'> chi2 quantile {self.window.threshold(self.window.dof):.1f}')
        return ''

    def _step(self, v: list, present: list | None) -> int:
        """One step of the CUSUMs (:class:`Cusum`'s; absent components hold): the first alarming component, or -1."""
        k, h = self.settings.k, self.settings.h
        pos, neg, age_pos, age_neg = self.pos, self.neg, self.age_pos, self.age_neg
        self._hist.append(v if present is None else [x if q else None for x, q in zip(v, present)])
        hit = -1
        for i, x in enumerate(v):
            if present is not None and not present[i]:
                continue
            g = pos[i] + x - k
            if g > 0.0:
                pos[i], age_pos[i] = g, age_pos[i] + 1
            else:
                pos[i], age_pos[i] = 0.0, 0
            g = neg[i] - x - k
            if g > 0.0:
                neg[i], age_neg[i] = g, age_neg[i] + 1
            else:
                neg[i], age_neg[i] = 0.0, 0
            if hit < 0 and (pos[i] > h or neg[i] > h):
                hit = i
        return hit

    def _matched_step(self, s: list[float], gated: bool) -> str:
        """
        One step of the matched CUSUMs: why it alarms, or ''.  Each sample adds at most
        ``_MATCHED_CLIP`` to a statistic (a gate-rejected one ``_REJECTED_CLIP``, as for the
        components): a large fault on another row (a camera bias of a few of its innovation
        sigmas is tens of its noise sigmas, and the range signature weighs the camera by its
        noise) moves the matched statistic at once, and must not outrun that row's own tests.
        """
        names, ks, hs = self.matched
        pos, neg, age_pos, age_neg = self.mpos, self.mneg, self.mage_pos, self.mage_neg
        clip = _MATCHED_CLIP if gated else _REJECTED_CLIP
        s = [max(-(k + clip), min(k + clip, x)) for k, x in zip(ks, s)]
        self._mhist.append(s)
        for i, x in enumerate(s):
            k, h = ks[i], hs[i]
            g = pos[i] + x - k
            pos[i], age_pos[i] = (g, age_pos[i] + 1) if g > 0.0 else (0.0, 0)
            g = neg[i] - x - k
            neg[i], age_neg[i] = (g, age_neg[i] + 1) if g > 0.0 else (0.0, 0)
            if pos[i] > h or neg[i] > h:
                side, g, age = ('+', pos[i], age_pos[i]) if pos[i] > h else ('-', neg[i], age_neg[i])
                self._onset(self._mhist, i, side == '+', int(age))
                return f'matched cusum {names[i]}{side} (g = {g:.1f} > h = {h:.1f})'
        return ''

    def matched_evidence(self) -> list[tuple[float, int]]:
        """
        Per matched test (:meth:`add_matched`), the evidence of a bias so far: ``(total, n)``, the
        sum of the statistics over the window of its CUSUM side with the larger generalised
        log-likelihood ratio ``total^2 / (2 n)`` (the ``n`` samples since that side was last zero,
        whose statistics sum to ``+-(g + k n)``; the onset the GLR of a step favours), signed;
        ``(0.0, 0)`` while both sides are at zero.
        """
        out = []
        for k, gp, ap, gn, an in zip(self.matched[1], self.mpos, self.mage_pos, self.mneg, self.mage_neg):
            best, glr = (0.0, 0), 0.0
            for g, n, sign in ((gp, ap, 1.0), (gn, an, -1.0)):
                if n > 0:
                    total = g + k * n
                    if total * total / n > glr:
                        best, glr = (sign * total, int(n)), total * total / n
            out.append(best)
        return out

    def _onset(self, hist: deque, i: int, positive: bool, age: int) -> None:
        """
        Set the onset of an alarm on statistic ``i`` of ``hist``: :attr:`onset_samples` = its
        CUSUM's ``age`` (the isolation test's), :attr:`rollback_samples` = further back where a
        ramp explains the statistic's values better (:func:`ramp_onset`).  The isolation test
        keeps the CUSUM's onset: a ramp's start can lie far back, in the other sensor's transient
        after the filter's start, and the other sensor's consistency is asked of the samples
        just before the change became visible.
        """
        sign = 1.0 if positive else -1.0
        _, j_ramp = ramp_onset([None if v[i] is None else sign * v[i] for v in hist])
        self.onset_samples, self.rollback_samples = age, max(age, j_ramp)

    def _cusum_reason(self, i: int) -> str:
        """Component ``i``'s alarming CUSUM statistic, named; sets :attr:`onset_samples` (:meth:`_onset`)."""
        h = self.settings.h
        side, g, age = ('+', self.pos[i], self.age_pos[i]) if self.pos[i] > h else ('-', self.neg[i], self.age_neg[i])
        self._onset(self._hist, i, side == '+', int(age))
        return f'cusum {COMPONENTS[self.sensor][i]}{side} (g = {g:.1f} > h = {h:g})'

    def clear(self) -> None:
        """Admit the sensor again with every statistic restarted (a new filter); counters kept."""
        self.faulted, self.reason, self.suspect = False, '', ''
        self._restart()

    def _restart(self) -> None:
        """Restart every statistic (after an alarm, a failed recovery sample, a re-admission)."""
        dim = len(self.pos)
        self.pos, self.neg = [0.0] * dim, [0.0] * dim
        self.age_pos, self.age_neg = [0] * dim, [0] * dim
        self.window.reset()
        self._run = 0
        self._signs = [0] * dim
        self._clean = 0
        self.samples = 0
        self._hist.clear()
        self._mhist.clear()
        m = len(self.matched[0])
        self.mpos, self.mneg, self.mage_pos, self.mage_neg = [0.0] * m, [0.0] * m, [0] * m, [0] * m
        for bank in self.onsets:
            bank.reset()
        self._onset_pending = None


def bias_weight(log_bf: float, prior: float) -> float:
    """
    The posterior probability of a bias hypothesis, ``p B / (p B + 1 - p)``, from its prior
    probability ``prior`` and the log of its Bayes factor ``log_bf`` (:func:`bias_evidence`) [1];
    0 when ``prior`` is 0.
    """
    if prior <= 0.0:
        return 0.0
    return 1.0 / (1.0 + (1.0 - prior) / prior * math.exp(-min(log_bf, 700.0)))


def bias_evidence(total: float, n: int, tau: float) -> tuple[float, float, float]:
    """
    The conjugate evidence of a step ``mu`` in the mean of a N(0, 1) statistic over its last ``n``
    samples, which sum to ``total``, under the prior ``mu ~ N(0, tau^2)``: ``(log_bf, mean,
    var)``, the log Bayes factor against no step ``total^2 tau^2 / (2 d) - log(d) / 2`` and the
    posterior mean ``total tau^2 / d`` and variance ``tau^2 / d`` of ``mu``, ``d = 1 + n tau^2``
    (``total`` is N(0, n) without the step and N(0, n + n^2 tau^2) with it).
    """
    t2 = tau * tau
    d = 1.0 + n * t2
    return total * total * t2 / (2.0 * d) - 0.5 * math.log(d), total * t2 / d, t2 / d


def onset_evidence(z: np.ndarray | float, info: np.ndarray | float,
                   tau: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    The conjugate evidence of a bias ``b ~ N(0, tau^2)`` [the row's unit] from its matched sums
    ``z = sum_j w_j^T e_j`` and information ``I = sum_j |w_j|^2`` (``z`` is N(0, I) without the bias,
    N(b I, I) with it; :class:`OnsetBank`), elementwise: ``(log_bf, mean, var)``, the log Bayes
    factor against no bias ``z^2 tau^2 / (2 d) - log(d) / 2`` and the posterior mean ``z tau^2 / d``
    and variance ``tau^2 / d`` of ``b``, ``d = 1 + I tau^2``.  :func:`bias_evidence` is the case of
    ``n`` unit-variance samples of a constant signature (``I = n``).
    """
    t2 = tau * tau
    d = 1.0 + np.asarray(info, dtype=float) * t2
    z = np.asarray(z, dtype=float)
    return z * z * t2 / (2.0 * d) - 0.5 * np.log(d), z * t2 / d, t2 / d


class OnsetBank:
    """
    The onset hypotheses of one matched test (module docstring, *The bias hypothesis in the
    covariance*): a bias on the test's row that began ``j`` fused samples ago, for ``j`` up to its
    window ``J`` (``_ONSET_WINDOW``).  Slot ``j`` holds that onset's matched sum ``z_j`` [1 / the
    row's unit] and information ``I_j`` [1 / the row's unit^2]; :meth:`step` adds one sample's
    statistics ``d_j = (S^-1 rho_j)^T nu`` (:meth:`MatchedRows.onset_statistics`), each slot with the
    signature of its own lag.  A sample the filter rejected moved no state, so its lags do not
    advance (its onsets' next sample has the same signature) and it adds at most ``clip`` of its
    sigma ``sqrt(info_j)`` per slot (an outlier the gate took out is not a bias); the onsets in a
    run of rejected samples are merged into the run's first.  While every slot has seen only fused
    samples, ``I_j = sum_{i < j} info_i`` and the evidence's constants are tabulated
    (:meth:`log_bf`: three array operations a sample).

    :param info: (J,) the information of each lag's signature (:attr:`MatchedRows.onset_info`).
    :param tau: the prior sigma of the bias (the design bias) [the row's unit].
    """

    def __init__(self, info: np.ndarray, tau: float, clip: float = _ONSET_CLIP) -> None:
        self.info = np.asarray(info, dtype=float)
        self.tau = float(tau)
        J = self.info.size
        self._lim = clip * np.sqrt(self.info)
        self._I0 = np.concatenate(([0.0], np.cumsum(self.info)[:-1]))    # slot j's information, fused samples only
        t2 = self.tau * self.tau
        d = 1.0 + self._I0 * t2
        self._c, self._l, self._f = t2 / (2.0 * d), 0.5 * np.log(d), t2 / d
        self.z = np.zeros(J)
        self.I = np.zeros(J)              # (kept only while some slot has seen a rejected sample)
        self.n = 0                        # slots in use (slot 0: the newest onset)
        self.first = 0                    # 1 after a fused sample: slot 0 is empty
        self._irregular = 0               # fused samples until no slot has seen a rejected one
        # the steady case (every slot in use, slot 0 empty, no rejected sample), preallocated views
        self._head, self._tail, self._buf = self.z[:-1], self.z[1:], np.empty(J - 1)
        self._c1, self._l1 = self._c[1:], self._l[1:]

    def step(self, d: np.ndarray, fused: bool) -> None:
        """One sample's statistics ``d`` (J,); ``fused``: whether the filter fused it (a non-finite ``d``: restart)."""
        if not np.isfinite(d).all():
            self.reset()
            return
        n = self.n or 1
        J = self.z.size
        if fused and n == J and not self._irregular:   # the common case: add, shift, in one call
            np.add(self._head, d[:-1], out=self._tail)
            self.z[0] = 0.0
            self.first = 1
            return
        if not fused:
            d = np.minimum(np.maximum(d, -self._lim), self._lim)
            if not self._irregular:
                self.I[:n] = self._I0[:n]
            self._irregular = self.info.size
        if n == self.z.size:
            self.z += d
        else:
            self.z[:n] += d[:n]
        if self._irregular:
            self.I[:n] += self.info[:n]
        if fused:                          # every onset is one fused sample older; a new one at slot 0
            self.z[1:] = self.z[:-1]
            self.z[0] = 0.0
            if self._irregular:
                self.I[1:] = self.I[:-1]
                self.I[0] = 0.0
                self._irregular -= 1
            self.n, self.first = min(n + 1, self.info.size), 1
        else:
            self.n, self.first = n, 0

    def evidence(self) -> tuple[np.ndarray, np.ndarray, int] | None:
        """
        ``(z, I, j0)``: the sums and informations of the onsets in use, slot ``j0`` first (slot
        ``j``: ``j`` fused samples since its onset); None if there are none.
        """
        if self.n <= self.first:
            return None
        sl = slice(self.first, self.n)
        return self.z[sl], (self.I if self._irregular else self._I0)[sl], self.first

    def log_bf(self) -> tuple[np.ndarray, int] | None:
        """
        ``(log_bf, j0)``: :func:`onset_evidence`'s log Bayes factors of the onsets in use (as
        :meth:`evidence`); None if none.  (The array may be the bank's own buffer: valid until
        the next call.)
        """
        if self.n <= self.first:
            return None
        if self.first and self.n == self.z.size and not self._irregular:     # (no new arrays)
            buf = self._buf
            np.multiply(self._tail, self._tail, out=buf)
            buf *= self._c1
            buf -= self._l1
            return buf, 1
        sl = slice(self.first, self.n)
        z = self.z[sl]
        if self._irregular:
            return onset_evidence(z, self.I[sl], self.tau)[0], self.first
        return z * z * self._c[sl] - self._l[sl], self.first

    def posterior(self) -> tuple[np.ndarray, np.ndarray]:
        """``(mean, var)`` of the bias under each onset in use (as :meth:`evidence`) [the row's unit, its square]."""
        sl = slice(self.first, self.n)
        if self._irregular:
            return onset_evidence(self.z[sl], self.I[sl], self.tau)[1:]
        return self.z[sl] * self._f[sl], self._f[sl]

    def reset(self) -> None:
        """Forget every onset."""
        self.z[:] = 0.0
        self.I[:] = 0.0
        self.n = self.first = self._irregular = 0


def bias_covariance(rows: MatchedRows, evidence: Sequence[tuple[float, int]], prior: float,
                    T: np.ndarray, index: Sequence[int] | None = None,
                    onsets: Sequence[OnsetBank | None] | None = None,
                    onset_prior: float = 0.0) -> tuple[np.ndarray | None, dict]:
    """
    The bias hypotheses' share of the estimate's covariance (module docstring, *The bias
    hypothesis in the covariance*): per test ``r``, the hypotheses' posterior probabilities times
    their bias's posterior second moment along the output's response, summed.  The *window*
    hypothesis: a bias that began with the test's CUSUM window of ``n`` samples, along
    ``u_r = T U_n e_r`` (:meth:`MatchedRows.response`), ``b_r = mu_r / a_r`` with its statistic's
    step ``mu_r`` of :func:`bias_evidence` over the window (``tau`` its design shift ``2 k_r``: the
    prior's sigma is the design bias), prior ``prior``.  The *onset* hypotheses (``onsets``, with
    ``onset_prior`` > 0): a bias that began ``j`` fused samples ago, for each slot of the test's
    :class:`OnsetBank`, by :func:`onset_evidence` (its ``tau``: the design bias ``2 k_r / a_r``), along
    ``T U_j e_r`` (:meth:`MatchedRows.onset_outputs`), prior ``onset_prior`` each.  The posterior
    probabilities share Bayes' rule's normaliser ``(1 - prior - N onset_prior) + prior B + onset_prior
    sum_j B_j``; without onset hypotheses the window's is :func:`bias_weight`.  A test whose
    hypotheses' total probability is below 0.1 adds nothing (``_MIN_WEIGHT``: those terms add no
    cover during a fault and cost the clean data's consistency, measured in
    ``docs/failure_behaviour.md``).

    :param rows: the matched tests; :param evidence: ``(total, n)`` of the tests ``index``
        (default: all of ``rows``, in order), as :meth:`SensorMonitor.matched_evidence` gives;
    :param T: (p, n) the output's map of the state (paper A's eq. 8 ``T``: p = 6).
    :param onsets: per test of ``index``, its :class:`OnsetBank` (None: no onset hypotheses).
    :param onset_prior: the prior probability of each onset hypothesis [1 per sample].
    :return: ``(term, weights)``: the (p, p) term in the output's squared units (None when no
        hypothesis enters) and the tests that entered, ``{name: total posterior probability}``.
    """
    idx = range(len(rows.rows)) if index is None else index
    out, weights = None, {}
    for j, (i, (total, n)) in enumerate(zip(idx, evidence)):
        ons = None if onsets is None or onset_prior <= 0.0 else onsets[j]
        if ons is None:
            if n <= 0:
                continue
            log_bf, mean, var = bias_evidence(total, n, 2.0 * rows.k[i])
            w = bias_weight(log_bf, prior)
            if w < _MIN_WEIGHT:                 # (below it the term buys no cover: only clean-data cost)
                continue
            u = T.dot(rows.response(i, n))
            a = rows.a[i]
            term = (w * (mean * mean + var) / (a * a)) * np.outer(u, u)
        else:
            term, w = _mixture_term(rows, i, (total, n), prior, T, ons, onset_prior)
            if term is None:
                continue
        out = term if out is None else out + term
        weights[rows.names[i]] = w
    return out, weights


def _mixture_term(rows: MatchedRows, i: int, window: tuple[float, int], prior: float, T: np.ndarray,
                  bank: OnsetBank, onset_prior: float) -> tuple[np.ndarray | None, float]:
    """
    :func:`bias_covariance`'s term of test ``i`` with the onset hypotheses of its ``bank`` and the
    window hypothesis ``window`` = ``(total, n)``: ``(term, total posterior probability)``,
    ``term`` None below ``_MIN_WEIGHT`` (then the probability is only bounded: at most it).
    """
    total, n = window
    got = bank.log_bf()
    if got is None:
        lbf, j0, top, slots = None, 0, 0.0, 0
    else:
        lbf, j0 = got
        top, slots = max(float(lbf.max()), 0.0), lbf.size
    lw = -math.inf
    if n > 0:
        lw, mw, vw = bias_evidence(total, n, 2.0 * rows.k[i])
    top = max(top, lw)
    rest = (1.0 - prior - onset_prior * slots) * math.exp(-top)
    w_win = prior * math.exp(lw - top) if n > 0 else 0.0
    # an upper bound first (every onset at the best one's Bayes factor): the common case, no term
    if w_win + onset_prior * slots > _MIN_WEIGHT * (rest + w_win):
        w_on = onset_prior * np.exp(lbf - top) if slots else np.zeros(0)
        den = rest + w_win + float(w_on.sum())
        w_win, w_on = w_win / den, w_on / den
        w = w_win + float(w_on.sum())
    else:
        w = 0.0
    if w < _MIN_WEIGHT:
        return None, w
    term = np.zeros((T.shape[0], T.shape[0]))
    if slots:
        mean, var = bank.posterior()
        U = rows.onset_outputs(i, T)[j0:j0 + slots]                     # (slots, p)
        term += (U.T * (w_on * (mean * mean + var))).dot(U)
    if n > 0 and w_win > 0.0:
        u = T.dot(rows.response(i, n))
        a = rows.a[i]
        term += (w_win * (mw * mw + vw) / (a * a)) * np.outer(u, u)
    return term, w


def matched_signatures(Phi: np.ndarray, Q: np.ndarray, H: np.ndarray, R: np.ndarray,
                       P0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    The steady signatures of a constant bias on each measurement row (module docstring,
    *Matched tests*) of the time-invariant filter ``Phi``, ``Q`` (n, n), ``H`` (m, n), ``R`` (m, m).

    :return: ``(G, shift, sigma)``: ``G`` (m, m), column ``r`` the matched direction
        ``S^-1 rho_r / a_r`` (``g_r^T S g_r = 1``); ``shift`` (m,), ``a_r sqrt(S_rr)``: the steady
        mean of the matched statistic per innovation sigma of bias on row ``r`` [1];
        ``sigma`` (m,): the steady innovation sigma ``sqrt(S_rr)`` of each row [its unit].
    """
    return _signatures(Phi, Q, H, R, P0)[:3]


def _signatures(Phi: np.ndarray, Q: np.ndarray, H: np.ndarray, R: np.ndarray,
                P0: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """
    :func:`matched_signatures`, ``U`` (n, m): column ``r`` the state's steady response per unit bias
    on row ``r``, the steady filter's transition ``A = (I - K H) Phi`` (n, n) and its innovation
    covariance ``S = H P^- H^T + R`` (m, m).
    """
    # imported here: kalman is the filter's module, faults only needs its steady state
    from insar_metrology.core.kalman import steady_state_covariance
    Phi, Q, H, R = (np.asarray(a, dtype=float) for a in (Phi, Q, H, R))
    n, m = Phi.shape[0], H.shape[0]
    P = steady_state_covariance(Phi, Q, H, R, P0=P0).P_prior
    S = H @ P @ H.T + R
    K = np.linalg.solve(S, H @ P).T                        # P H^T S^-1 (S symmetric)
    A = (np.eye(n) - K @ H) @ Phi
    U = np.linalg.solve(np.eye(n) - A, K)                  # (n, m): the state's steady response per unit bias
    rho = np.eye(m) - H @ Phi @ U                          # (m, m): column r, the innovation's steady mean
    Sinv_rho = np.linalg.solve(S, rho)
    a = np.sqrt(np.einsum('ir,ir->r', rho, Sinv_rho))
    sigma = np.sqrt(np.diag(S))
    return Sinv_rho / a, a * sigma, sigma, U, A, S


def _onset_signatures(Phi: np.ndarray, H: np.ndarray, S: np.ndarray, U: np.ndarray, A: np.ndarray,
                      rows: Sequence[int], J: int = _ONSET_WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """
    ``(W, info)`` of :class:`MatchedRows` (``onset_W``, ``onset_info``) for the ``rows``: the steady
    filter's state after ``j`` fused biased samples ``U_j = A U_{j-1} + K e_r`` (``U_0 = 0``,
    ``K e_r = (I - A) U e_r``), the innovation's mean ``rho_j = e_r - H Phi U_j`` per unit bias.
    """
    m = H.shape[0]
    HPhi = H.dot(Phi)
    W, info = np.zeros((len(rows), J, m)), np.zeros((len(rows), J))
    for i, r in enumerate(rows):
        ke = U[:, r] - A.dot(U[:, r])
        x = np.zeros(Phi.shape[0])
        for j in range(J):
            rho = -HPhi.dot(x)
            rho[r] += 1.0
            W[i, j] = np.linalg.solve(S, rho)
            info[i, j] = float(rho.dot(W[i, j]))
            x = A.dot(x) + ke
    return W, info


def component_sees(Phi: np.ndarray, Q: np.ndarray, H: np.ndarray, R: np.ndarray, settings: FaultSettings,
                   sensor_rows: dict[str, range | slice], P0: np.ndarray | None = None,
                   samples: int = _MATCHED_HORIZON) -> np.ndarray:
    """
    Per measurement row ``r``, whether the component CUSUMs (``settings.k``, ``settings.h``) of its
    sensor catch a bias of ``settings.matched_sigma`` innovation sigmas on it, fed the *expected*
    innovations: the steady filter's mean response to that step (``x_j = Phi x_{j-1} + K mu_j``,
    ``mu_j = b e_r - H Phi x_{j-1}``), whitened per sensor block as the monitors see it, over
    ``samples`` samples.  A row they miss is absorbed (paper A's range: 2-3 samples, then a small
    steady pattern) and gets a matched test.  :return: (m,) bool.
    """
    from insar_metrology.core.kalman import steady_state_covariance
    Phi, Q, H, R = (np.asarray(a, dtype=float) for a in (Phi, Q, H, R))
    n, m = Phi.shape[0], H.shape[0]
    P = steady_state_covariance(Phi, Q, H, R, P0=P0).P_prior
    S = H @ P @ H.T + R
    K = np.linalg.solve(S, H @ P).T
    HPhi = H @ Phi
    out = np.zeros(m, dtype=bool)
    for sl in sensor_rows.values():
        idx = np.arange(m)[sl]
        L = np.linalg.cholesky(S[np.ix_(idx, idx)])
        for r in idx:
            b = settings.matched_sigma * math.sqrt(S[r, r])
            x = np.zeros(n)
            pos = np.zeros(idx.size)
            neg = np.zeros(idx.size)
            for _ in range(samples):
                mu = -HPhi @ x
                mu[r] += b
                e = np.linalg.solve(L, mu[idx])
                pos = np.maximum(pos + e - settings.k, 0.0)
                neg = np.maximum(neg - e - settings.k, 0.0)
                if pos.max() > settings.h or neg.max() > settings.h:
                    out[r] = True
                    break
                x = Phi @ x + K @ mu
    return out


@dataclass(frozen=True)
class MatchedRows:
    """
    The matched tests of one filter model (module docstring): the rows they run on and their
    constants.  Built by :meth:`build`; :meth:`statistics` gives one sample's statistics.

    :ivar rows: indices of the rows tested, of the ``m`` measurement rows (paper A: camera x1,
        y1, x2, y2, x3, y3, laser x, y, z).  :ivar sensors: the sensor of each.
    :ivar names: ``'<component> bias'`` per row (in reasons).  :ivar G: (m, len(rows)) the matched
        directions.  :ivar r_diag: (m,) the diagonal of ``R``.  :ivar k, h: per row, the CUSUM's
        drift and threshold [statistic sigma].  :ivar shift: per row, the steady mean per innovation
        sigma of bias [1].  :ivar a: per row, the steady mean of the statistic per unit bias
        ``a_r`` [1 / the row's unit].  :ivar U: (n, len(rows)) the state's steady response per unit
        bias on each row ``(I - A)^-1 K e_r`` [state units / the row's unit].  :ivar A: (n, n) the
        steady filter's transition ``(I - K H) Phi``: :meth:`response` after ``n`` samples (the
        bias hypothesis's covariance, :func:`bias_covariance`).
    :ivar onset_W: (len(rows), J, m) the whitened time-varying signatures ``S^-1 rho_j`` of a unit
        bias on each row ``j`` fused samples after its onset (``rho_j = e_r - H Phi U_j``, ``U_j``
        :meth:`response`; ``J = _ONSET_WINDOW``) [1 / the row's unit]; :ivar onset_info: (len(rows),
        J) their information ``rho_j^T S^-1 rho_j`` [1 / the row's unit^2] (:class:`OnsetBank`).
    """

    rows: tuple[int, ...]
    sensors: tuple[str, ...]
    names: tuple[str, ...]
    G: np.ndarray
    r_diag: np.ndarray
    k: tuple[float, ...]
    h: tuple[float, ...]
    shift: tuple[float, ...]
    h_fixed: np.ndarray | None = None          # the filter's fixed H (KF), to cache H^T G
    a: tuple[float, ...] = ()
    U: np.ndarray | None = None
    A: np.ndarray | None = None
    onset_W: np.ndarray | None = None
    onset_info: np.ndarray | None = None
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def response(self, i: int, n: int) -> np.ndarray:
        """
        The state's response ``U_n = sum_{j < n} A^j K e_r = (I - A^n) U e_r`` to a unit bias on
        row ``rows[i]`` that began ``n`` samples ago (the steady filter, from no bias; ``U e_r`` as
        ``n`` grows) [state units / the row's unit].  Paper A's range settles in a few samples, its
        slow attitude states over ~1000 s: a test's window of 100-200 samples sees 1-3 % of their
        steady response.  Tabulated by the recursion ``U_n = A U_{n-1} + K e_r`` as far as asked,
        up to ``_RESPONSE_TABLE`` samples; beyond, by ``A^n``.
        """
        n = max(0, int(n))
        if n >= _RESPONSE_TABLE:
            u = self.U[:, i]
            return u - np.linalg.matrix_power(self.A, n).dot(u)
        tab = self._cache.get(('response', i))
        if tab is None:
            k_r = self.U[:, i] - self.A.dot(self.U[:, i])            # K e_r = (I - A) U e_r
            tab = self._cache[('response', i)] = [np.zeros((64, self.A.shape[0])), 1, k_r]
        arr, filled, k_r = tab
        if n >= filled:
            if n >= arr.shape[0]:
                grown = np.zeros((min(_RESPONSE_TABLE, max(2 * arr.shape[0], n + 1)), arr.shape[1]))
                grown[:filled] = arr[:filled]
                arr = tab[0] = grown
            for j in range(filled, n + 1):
                arr[j] = self.A.dot(arr[j - 1]) + k_r
            tab[1] = n + 1
        return arr[n]

    @classmethod
    def build(cls, Phi: np.ndarray, Q: np.ndarray, H: np.ndarray, R: np.ndarray, settings: FaultSettings,
              sensor_rows: dict[str, range | slice], P0: np.ndarray | None = None,
              fixed_h: bool = False) -> 'MatchedRows | None':
        """
        The rows whose steady shift at ``settings.matched_sigma`` is below the component CUSUM's
        drift ``settings.k`` (None if there are none, or ``matched_sigma`` is 0).
        ``sensor_rows``: sensor -> its rows of ``H``; ``fixed_h``: the filter always uses this ``H``
        (linear KF: ``H^T g`` is computed once per pattern of present rows).
        """
        if settings.matched_sigma <= 0.0:
            return None
        G, shift, sigma, U, A, S = _signatures(Phi, Q, H, R, P0)
        seen = component_sees(Phi, Q, H, R, settings, sensor_rows, P0)
        arl0 = siegmund_arl(settings.k, settings.h)
        rows, sensors, names, ks, hs, shifts = [], [], [], [], [], []
        for sensor, sl in sensor_rows.items():
            for j, r in enumerate(range(H.shape[0])[sl]):
                d = float(shift[r]) * settings.matched_sigma
                if seen[r] or d < _MATCHED_MIN_SHIFT:   # the components catch it; or it leaves no trace
                    continue
                k = 0.5 * d
                top = 4.0 * math.log(max(2.0 * k * k * arl0, math.e)) / (2.0 * k) + 10.0   # ARL0 ~ exp(2 k h) / (2 k^2)
                rows.append(r)
                sensors.append(sensor)
                names.append(f'{COMPONENTS[sensor][j]} bias')
                ks.append(k)
                hs.append(float(brentq(lambda h: math.log(siegmund_arl(k, h)) - math.log(arl0), 1e-3, top)))
                shifts.append(float(shift[r]))
        if not rows:
            return None
        W, info = _onset_signatures(np.asarray(Phi, dtype=float), np.asarray(H, dtype=float), S, U, A, rows)
        return cls(tuple(rows), tuple(sensors), tuple(names), np.ascontiguousarray(G[:, rows]),
                   np.diag(np.asarray(R, dtype=float)).copy(), tuple(ks), tuple(hs), tuple(shifts),
                   H if fixed_h else None, tuple(float(shift[r] / sigma[r]) for r in rows),
                   np.ascontiguousarray(U[:, rows]), np.ascontiguousarray(A), W, info)

    def onset_statistics(self, nu: np.ndarray, mask: np.ndarray | None) -> list[np.ndarray] | None:
        """
        The onset hypotheses' statistics of one sample (:class:`OnsetBank`): per row, the (J,)
        products ``(S^-1 rho_j)^T nu`` of its innovation ``nu`` (m,) [the rows' units] with each
        lag's signature [1 / the row's unit]; None when a row is absent or excluded (``mask`` not
        None: the signatures are those of the complete set).
        """
        if mask is not None or self.onset_W is None:
            return None
        return [W.dot(nu) for W in self.onset_W]

    def onset_outputs(self, i: int, T: np.ndarray) -> np.ndarray:
        """
        (J, p): row ``j`` the output's response ``T U_j e_r`` to a unit bias on row ``rows[i]`` after
        ``j`` fused samples (:meth:`response`; ``T`` (p, n) the output's map of the state; cached).
        """
        key = ('onset_out', i)
        got = self._cache.get(key)
        if got is None or got[0] is not T:
            J = self.onset_info.shape[1]
            got = self._cache[key] = (T, np.array([T.dot(self.response(i, j)) for j in range(J)]))
        return got[1]

    def statistics(self, nu: np.ndarray, P: np.ndarray, H: np.ndarray, mask: np.ndarray | None) -> list[float]:
        """
        The matched statistics of one sample: ``g^T nu / sqrt(g^T (H P H^T + R) g)`` per row, with
        ``g`` restricted to the ``mask`` (bool (m,), None: all) components present (``nu`` 0 at
        the others).  :param nu: (m,) innovation; :param P: (n, n) prior; :param H: (m, n).
        """
        if mask is None and H is self.h_fixed:                       # the common case: precomputed
            out = []
            for g, v, c in self._full:                               # (1-D dots: cheaper than einsum here)
                out.append(float(nu.dot(g)) / math.sqrt(float(v.dot(P.dot(v))) + c))
            return out
        G, V, c = self._masked(mask, H)
        if V is None:
            V = H.T.dot(G)                                           # (n, rows)
        var = np.einsum('ir,ir->r', V, P.dot(V))
        var += c
        return (nu.dot(G) / np.sqrt(var)).tolist()

    def __post_init__(self) -> None:
        if self.h_fixed is not None:
            V, c = self.h_fixed.T.dot(self.G), (self.G * self.G).T.dot(self.r_diag)
            object.__setattr__(self, '_full', tuple((np.ascontiguousarray(self.G[:, i]), np.ascontiguousarray(V[:, i]),
                                                     float(c[i])) for i in range(self.G.shape[1])))

    def _masked(self, mask: np.ndarray | None, H: np.ndarray) -> tuple:
        """``(G, H^T G or None, diag(G^T R G))`` for one pattern of present rows (cached; ``H^T G`` only for the fixed ``H``)."""
        key = None if mask is None else mask.tobytes()
        got = self._cache.get(key)
        if got is None:
            G = self.G if mask is None else np.ascontiguousarray(self.G * mask[:, None])
            got = self._cache[key] = [G, None, (G * G).T.dot(self.r_diag), None]
        if got[3] is not H:              # a new H (EKF: every sample): H^T G computed by the caller
            got[1], got[3] = (None, None) if self.h_fixed is None or H is not self.h_fixed else (H.T.dot(got[0]), H)
        return got[0], got[1], got[2]
