"""
The estimator's fusion loop without ROS: measurement parts in, estimates out.

:class:`FusionEngine` is what the ``estimator`` node runs between its subscriptions and its
publisher, and what ``replay`` runs on a recording, so the two fuse exactly the same sets in the
same order:

1. parts (markers, laser vectors) are grouped by stamp by the
   :class:`~insar_metrology.core.assembler.MeasurementAssembler`;
2. each released set is fused, camera first, laser second, at filter time
   ``t = (stamp - origin) * 1e-9`` with ``origin`` = first fused stamp - dt;
3. nothing is output before the first accepted update;
4. output integrity: an estimate that is not finite, or whose covariance is not symmetric
   positive definite, is never output, and neither is the result of an update that failed
   numerically (``LinAlgError``); the filter re-initialises from the next valid measurements
   (``safe`` events);
5. covariance ceilings (``filter.max_*_var``, see :func:`variance_ceilings`) bound P after every
   prediction, so a long outage cannot grow it without limit;
6. coasting: :meth:`FusionEngine.coast` gives the prediction to a later time without changing
   the filter (the node publishes it while no set has been fused for ``graph.coast_after_s``);
7. fault detection and isolation per sensor (``filter.fault_detection``, :mod:`.faults`): before
   a set is fused, each sensor's innovation against the prediction is whitened (``L^-1 nu``,
   ``S = L L^T``) and fed to its :class:`~insar_metrology.core.faults.SensorMonitor`.  A faulted
   sensor's parts are not fused (the filter predicts and fuses the other sensor, so its
   covariance grows honestly) until its recovery test passes; :attr:`FusionEvent.faults` and
   :meth:`FusionEngine.faults` name the sensor and the test.  The lock-out guard never sees a
   faulted sensor's data (it is never offered to the gate), and its rejection count of the
   sensor is cleared at the fault and at the re-admission, so a widened gate never carries
   over.  The rejection-run test fires at the ``lockout_count``-th consecutive rejection, before
   the guard would widen its gate or re-initialise P, whenever some component kept its sign.
   **Isolation**: an alarm excludes its sensor only if the other sensor is admitted (single-fault
   assumption: the last admitted sensor is never excluded) and was shown consistent before the
   alarm's onset (its NIS over its last ``fault_recovery_window`` gated samples before it within
   ``chi2.isf(fault_isolation_pfa, dof)``, and at least half that many samples).  Otherwise the
   alarm is *unisolated*: the sensor stays in, its tests restart, and the alarm is kept in
   :attr:`FusionEngine.unisolated` (sensor -> reason) until that sensor's recovery test passes
   (sub-gate errors of one sensor corrupt the shared state, and the other's innovations see it).
   The prediction (and the EKF linearisation) the screening uses is the set's own
   (:meth:`~insar_metrology.core.driver.FilterDriver.prior`): computed once.
   **Frozen sensor** (``filter.fault_frozen_camera``, ``_laser``): a part the same, bit for bit, as its
   sensor's part before it, that many times in a row, is a certain fault (a driver resending its
   last frame): the sensor is excluded without the isolation test, even the last admitted one.
   **Roll-back**: at a fault the filter is restored from before the fault's estimated onset
   (the alarming CUSUM's last zero, the rejection run, or further back where a ramp fits the
   alarming statistic better, :func:`~insar_metrology.core.faults.ramp_onset`; at most
   ``filter.fault_rollback_window`` sets back) and those sets are fused again without the sensor, so the part of the bias
   absorbed during the detection delay is removed from the estimate (estimates already
   published are not recalled).  The lock-out guard is restored with the filter.
   With no fault the monitors change nothing (the fused set uses the same prediction numbers).
8. out-of-sequence measurements (``filter.max_lag_s``): the engine keeps a bounded history of
   the sets fused over the last ``max_lag_s`` (each with the filter's state, covariance, time,
   lock-out guard and counters before it).  A part that arrives after its stamp was fused, but
   at most ``max_lag_s`` before the last fused stamp, is merged into its set (or makes a new set
   between two fused ones), the filter is restored from before that set, and every set from
   there is fused again in stamp order: the result is the in-order filter's, to rounding (the
   same operations on the same numbers).  The re-fused sets' events are marked ``refiltered``
   (:meth:`FusionEngine.release` returns them only with ``include_refiltered``: estimates already
   published are not recalled; the next set's estimate carries the correction).  Older parts,
   and parts older than the history (before a re-initialisation), are refused with
   :class:`~insar_metrology.core.assembler.TooLate` and counted.  The fault monitors see a part
   when its set is first fused: a late part is not screened, and a sensor excluded at its stamp
   stays excluded there.  Roll-backs (7) and re-filters restore the counters too, so nothing is
   counted twice.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg.lapack import dpotrf as _potrf, dtrtrs as _trtrs

from insar_metrology.core import faults
from insar_metrology.core.assembler import MeasurementAssembler, MeasurementSet, TooLate
from insar_metrology.core.config import ScenarioConfig, sensor_decimation
from insar_metrology.core.driver import SENSOR_ROWS, variance_ceilings   # (variance_ceilings: re-exported)
from insar_metrology.core.estimator import BaselineEstimator, BaselineOutput, FilterModel, output_with_covariance

__all__ = ['FusionEvent', 'FusionEngine', 'HistoryEntry', 'positive_definite', 'variance_ceilings']

_NUMERICAL_FAILURES = (np.linalg.LinAlgError, FloatingPointError)


def positive_definite(C: np.ndarray) -> bool:
    """Finite, symmetric (to 1e-9 relative) and Cholesky-factorable."""
    if not math.isfinite(float(C.sum())):               # a NaN or an infinity anywhere
        return False
    a = np.abs(C).max()
    if np.abs(C - C.T).max() > 1e-9 * a:
        return False
    return _potrf(C, lower=1, clean=0)[1] == 0


@dataclass
class FusionEvent:
    """
    The outcome of fusing one measurement set.

    :ivar t_ns: the set's stamp [ns].
    :ivar output: the estimate to publish, or None (before the first accepted update, or when
        the integrity check failed).
    :ivar nis: sensor -> NIS of its update (NaN if the sensor had no part).
    :ivar dof: sensor -> innovation dimension of its update (0 if none).
    :ivar accepted: whether any update of the set passed the gate.
    :ivar safe_reason: why the output was withheld and the filter re-initialised, or ''.
    :ivar faults: sensor -> why it is excluded (the faulted sensors after this set; a faulted
        sensor's part is not fused and its ``nis`` / ``dof`` are NaN / 0).
    :ivar refiltered: the set was fused again after a late part (item 8 of the module docstring).
    """

    t_ns: int
    output: BaselineOutput | None
    nis: dict
    dof: dict
    accepted: bool
    safe_reason: str = ''
    faults: dict = field(default_factory=dict)
    refiltered: bool = False

    @property
    def nis_total(self) -> tuple[float, int]:
        """``(NIS of the set, its dof)``: camera + laser (independent sequential innovations)."""
        return (sum(self.nis[s] for s in self.nis if self.dof[s]), sum(self.dof.values()))


@dataclass
class _ScreenRows:
    """
    The fault screening's constants of one pattern of present components (cached):
    ``S *= W; S += D`` keeps each present sensor's block of ``H P H^T``, adds its ``R`` and makes
    every absent component an independent unit row.
    """

    dims: dict              # sensor -> its number of present components
    present: dict           # sensor -> (dim,) bool, or None if all (or no part)
    absent: np.ndarray | None    # indices of the absent rows of the nine, or None
    W: np.ndarray           # (9, 9) 0 / 1
    D: np.ndarray           # (9, 9): R on the present blocks, 1 on the absent diagonal
    mask: np.ndarray | None  # (9,) bool, the present rows (None: all)

    @classmethod
    def build(cls, camera: tuple | None, laser: np.ndarray | None, R: np.ndarray) -> '_ScreenRows':
        present = np.zeros(9, dtype=bool)
        if camera is not None:
            present[:6] = np.repeat(np.asarray(camera[1], dtype=bool), 2)
        present[6:] = laser is not None
        same = np.zeros((9, 9), dtype=bool)
        for sensor, rows in SENSOR_ROWS.items():
            same[rows, rows] = True
        W = (same & present[:, None] & present[None, :]).astype(float)
        D = R * W + np.diag((~present).astype(float))
        masks = {s: present[r] for s, r in SENSOR_ROWS.items()}
        return cls({s: int(m.sum()) for s, m in masks.items()},
                   {s: None if m.all() else m for s, m in masks.items()},
                   None if present.all() else np.flatnonzero(~present), W, D,
                   None if present.all() else present)


@dataclass
class HistoryEntry:
    """
    One fused set in the engine's history (items 7-8 of the module docstring).

    :ivar snapshot: the filter before the set (:meth:`FusionEngine._snapshot`).
    :ivar t_ns: the set's stamp [ns].
    :ivar prev_ns: the stamp of the filter's state in ``snapshot`` [ns] (the previous set's).
    :ivar mset: its parts (late parts merged in).
    :ivar excluded: the sensors whose part is not fused (excluded by the fault tests).
    """

    snapshot: tuple
    t_ns: int
    prev_ns: int
    mset: MeasurementSet
    excluded: set = field(default_factory=set)

    def parts(self) -> tuple:
        """``(camera, laser)`` as :meth:`BaselineEstimator.update_set` takes them."""
        m = self.mset
        camera = m.camera_arrays() if m.markers and 'camera' not in self.excluded else None
        return camera, (None if 'laser' in self.excluded else m.laser)


class FusionEngine:
    """See the module docstring.  :param cfg: the scenario."""

    def __init__(self, cfg: ScenarioConfig, part_names: tuple[str, ...] | None = None) -> None:
        """
        :param part_names: the names of the four measurement parts (three markers, the laser) in
            rejection messages: the graph's topic names (default: the assembler's).
        """
        self.cfg = cfg
        self.model = FilterModel.from_config(cfg)
        self.var_ceiling = variance_ceilings(cfg, self.model.P0)
        self.est = BaselineEstimator(self.model, var_ceiling=self.var_ceiling)
        dt = cfg.simulation.dt_s
        self.dt_ns = int(round(dt * 1e9))
        every = sensor_decimation(cfg)
        g = cfg.graph
        skew_s = g.future_skew_realtime_s if g.clock == 'realtime' else g.future_skew_s
        self.assembler = MeasurementAssembler(self.dt_ns, every, int(g.max_wait_s * 1e9), int(skew_s * 1e9),
                                              min_spacing=g.min_sample_spacing,
                                              max_pending=g.max_pending_stamps,
                                              stale_ns=int(g.sensor_timeout_s * 1e9), part_names=part_names,
                                              max_lag_ns=int(round(cfg.filter.max_lag_s * 1e9)))
        self.max_lag_ns = self.assembler.max_lag_ns
        self.origin_ns: int | None = None
        self.initialised = False
        self.last_fused_ns = -1
        self.safe_entries = 0
        self.coasted = 0
        settings = faults.FaultSettings.from_config(cfg.filter)
        self._H0 = self.model.meas.H0
        self._H0T = np.ascontiguousarray(self._H0.T)
        #: sensor -> its fault monitor (empty with ``filter.fault_detection: false``)
        self.monitors = ({s: faults.SensorMonitor(s, settings) for s in ('camera', 'laser')}
                         if cfg.filter.fault_detection else {})
        #: the matched tests (faults.MatchedRows, on the rows where the filter absorbs a bias), or None
        self.matched = None
        self._matched_of: dict[str, list[int]] = {}    # sensor -> its indices among the matched rows
        if self.monitors:
            Phi, Q = self.model.discretise(dt)
            self.matched = faults.MatchedRows.build(Phi, Q, self._H0, self.model.R, settings,
                                                    SENSOR_ROWS, P0=self.model.P0,
                                                    fixed_h=self.model.kind == 'kf')
        #: the prior of the bias hypotheses in the published covariance (faults.bias_covariance; 0: none)
        self.fault_prior = cfg.filter.fault_prior if self.matched is not None else 0.0
        #: the prior of each onset hypothesis (faults.OnsetBank; 0: none) [1 per sample]
        self.onset_prior = cfg.filter.fault_onset_prior if self.fault_prior else 0.0
        if self.matched is not None:
            m = self.matched
            for sensor, monitor in self.monitors.items():
                idx = [i for i, s in enumerate(m.sensors) if s == sensor]
                if idx:
                    self._matched_of[sensor] = idx
                    monitor.add_matched(tuple(m.names[i] for i in idx), tuple(m.k[i] for i in idx),
                                        tuple(m.h[i] for i in idx),
                                        [faults.OnsetBank(m.onset_info[i], 2.0 * m.k[i] / m.a[i]) for i in idx]
                                        if self.onset_prior else None)
        #: the hypotheses in the last output's covariance, ``'<sensor>: <name>'`` -> posterior probability
        self.hypotheses: dict[str, float] = {}
        #: the outputs whose covariance carried one
        self.hypothesis_outputs = 0
        #: sensor -> its unisolated alarm (not acted on: item 7), until its recovery test passes
        self.unisolated: dict[str, str] = {}
        #: sensor -> marker (0 for the laser) -> the bytes of its last value (the frozen-sensor test)
        self._last_parts: dict[str, dict[int, bytes]] = {}
        self._screen_rows: dict[tuple, _ScreenRows] = {}       # per pattern of present components
        #: the last fused sets, oldest first (roll-back and re-filtering): those within the lag,
        #: and with fault detection at least the last ``fault_rollback_window``
        self.rollback_sets = cfg.filter.fault_rollback_window
        self._keep_sets = self.rollback_sets if self.monitors else 0
        self._history: list[HistoryEntry] = []
        self.rollbacks = 0
        self.refilters = 0                  # re-filters after late parts
        self.refiltered_sets = 0            # sets fused again by them
        self.too_late = {'camera': 0, 'laser': 0}   # late parts refused (older than the lag / history)
        # warm up what is computed lazily (Phi(dt), Q(dt), chi^2 quantiles), so that the first
        # measurements of a live run are not late
        self.model.discretise(dt)
        if self.model.gate is not None:
            for dim in range(1, 10):
                self.model.gate.threshold(dim)

    def add_marker(self, j: int, t_ns: int, xy: np.ndarray, now_ns: int) -> None:
        """Marker ``j``'s image ``(x, y)`` [m]; raises ``PartRejected``."""
        self._check_history(t_ns, self.assembler.part_names[j], 'camera')
        try:
            self.assembler.add_marker(j, t_ns, xy, now_ns)
        except TooLate:
            self.too_late['camera'] += 1
            raise

    def add_laser(self, t_ns: int, v: np.ndarray, now_ns: int) -> None:
        """The laser vector ``v`` [m]; raises ``PartRejected``."""
        self._check_history(t_ns, self.assembler.part_names[3], 'laser')
        try:
            self.assembler.add_laser(t_ns, v, now_ns)
        except TooLate:
            self.too_late['laser'] += 1
            raise

    def _check_history(self, t_ns: int, what: str, sensor: str) -> None:
        """A late part within the lag, but before the history (a re-initialisation): TooLate."""
        if not self.max_lag_ns or t_ns > self.assembler.last_released_ns:
            return
        first = self._history[0].prev_ns if self._history else None
        if (first is None or t_ns <= first) and self.assembler.last_released_ns - t_ns <= self.max_lag_ns:
            self.too_late[sensor] += 1
            raise TooLate(f'{what}: stamp {t_ns} ns is late and before the filter\'s history '
                          f'(it starts after {first} ns: re-initialised since): too late to be fused')

    def release(self, now_ns: int, flush: bool = False, include_refiltered: bool = False) -> list[FusionEvent]:
        """
        Fuse the late parts (re-filtering, item 8 of the module docstring), then every complete
        set (``flush``: every pending set); the events, oldest first.  ``include_refiltered``:
        the re-fused sets' events too (first, marked ``refiltered``).
        """
        late = self.assembler.take_late()
        events = self._refilter(late) if late else []
        if not include_refiltered:                   # a re-initialisation is always reported
            events = [e for e in events if e.safe_reason]
        events.extend(self._fuse(mset) for mset in self.assembler.release(now_ns, flush=flush))
        return events

    def _fuse(self, mset: MeasurementSet) -> FusionEvent:
        t_ns = mset.t_ns
        if self.origin_ns is None:
            self.origin_ns = t_ns - self.dt_ns
            self.est.reset(0.0)
        t = (t_ns - self.origin_ns) * 1e-9
        prev_ns = max(self.last_fused_ns, self.origin_ns)
        self.last_fused_ns = t_ns
        camera, laser = mset.camera_arrays() if mset.markers else None, mset.laser
        record = self.max_lag_ns or (self.monitors and self.rollback_sets)
        try:
            if self.monitors:
                self._repeats(camera, laser)
                if self.initialised:
                    camera, laser = self._screen(t, camera, laser)
                else:                                # (no screening yet: a frozen part never starts a filter)
                    camera, laser = (None if self.monitors['camera'].frozen_now() else camera,
                                     None if self.monitors['laser'].frozen_now() else laser)
            snapshot = self._snapshot() if record else None
            results = self.est.update_set(t, camera, laser)
        except _NUMERICAL_FAILURES as err:
            return self._failed(t_ns, f'update failed: {err}')
        if self.onset_prior:                      # the onset banks learn whether their sample was fused
            accepted = {s: bool(np.all(r.accepted)) for s, r in results.items()}
            for sensor in self._matched_of:
                monitor = self.monitors[sensor]
                if all(a for s, a in accepted.items() if s != sensor):
                    monitor.commit_onsets(accepted.get(sensor, False))
                else:                             # another part rejected: its innovation is no evidence
                    monitor.restart_onsets()
        if record:
            excluded = {s for s, p in (('camera', mset.markers or None), ('laser', mset.laser)) if p is not None}
            excluded -= {s for s, p in (('camera', camera), ('laser', laser)) if p is not None}
            self._history.append(HistoryEntry(snapshot, t_ns, prev_ns, mset, excluded))
            self._prune(t_ns)
        return self._outcome(t_ns, t, results)

    def _outcome(self, t_ns: int, t: float, results: dict, refiltered: bool = False) -> FusionEvent:
        """The event of a set just fused (``results``: sensor -> its update), integrity checked."""
        nis = {'camera': math.nan, 'laser': math.nan}
        dof = {'camera': 0, 'laser': 0}
        accepted = False
        for sensor, res in results.items():
            nis[sensor], dof[sensor] = res.nis, res.dim
            accepted |= res.accepted
        try:
            out = self.est.output() if results or not self.initialised else self.est.predicted_output(t)
        except _NUMERICAL_FAILURES as err:
            return self._failed(t_ns, f'update failed: {err}')
        if not self.initialised and not accepted:
            return FusionEvent(t_ns, None, nis, dof, accepted, refiltered=refiltered)   # nothing before the first update
        reason = self._integrity(out)
        if reason:
            self._safe_state()
            return FusionEvent(t_ns, None, nis, dof, accepted, reason, refiltered=refiltered)
        self.initialised = True
        return FusionEvent(t_ns, self._with_bias_hypotheses(out, published=not refiltered), nis, dof, accepted,
                           faults=self.faults(), refiltered=refiltered)

    def _with_bias_hypotheses(self, out: BaselineOutput, published: bool = True) -> BaselineOutput:
        """
        ``out`` with the admitted sensors' matched bias hypotheses in its covariance
        (:func:`faults.bias_covariance`).  ``published`` False (a re-fused set's output, which
        :meth:`release` does not return by default): the term is added from the monitors' evidence
        now, but neither ``hypotheses`` (those of the last published output) nor
        ``hypothesis_outputs`` (the published outputs that carried one) change.
        """
        if not self.fault_prior:
            return out
        extra, named = None, {}
        for sensor, idx in self._matched_of.items():
            monitor = self.monitors[sensor]
            if monitor.faulted:
                continue
            term, weights = faults.bias_covariance(self.matched, monitor.matched_evidence(), self.fault_prior,
                                                   self.model.mast.T, idx, monitor.onsets or None,
                                                   self.onset_prior)
            if term is not None and np.isfinite(term).all():
                extra = term if extra is None else extra + term
                named.update({f'{sensor}: {name}': w for name, w in weights.items()})
        if published:
            self.hypotheses = named
            self.hypothesis_outputs += extra is not None
        return out if extra is None else output_with_covariance(out, out.error_cov + extra)

    def _failed(self, t_ns: int, reason: str) -> FusionEvent:
        self._safe_state()
        return FusionEvent(t_ns, None, {'camera': math.nan, 'laser': math.nan}, {'camera': 0, 'laser': 0},
                           False, reason)

    def _prune(self, t_ns: int) -> None:
        """Forget the sets older than the lag (keeping the last ``_keep_sets``)."""
        h = self._history
        horizon = t_ns - self.max_lag_ns
        drop = 0
        while len(h) - drop > self._keep_sets and h[drop].t_ns < horizon:
            drop += 1
        if drop:
            del h[:drop]

    def _refilter(self, late: list[MeasurementSet]) -> list[FusionEvent]:
        """Merge the late sets into the history, restore the filter before the first, fuse again."""
        h = self._history
        first = len(h)
        for ls in late:
            if not h or ls.t_ns <= h[0].prev_ns:     # the history was lost (a re-initialisation)
                for sensor, part in (('camera', ls.markers), ('laser', ls.laser)):
                    self.too_late[sensor] += part is not None and len(part)
                continue
            i = self._position(ls.t_ns)
            if i < len(h) and h[i].t_ns == ls.t_ns:
                h[i].mset.markers.update(ls.markers)
                if ls.laser is not None:
                    h[i].mset.laser = ls.laser
            else:                                    # a stamp never fused: a new set before h[i]
                prev = h[i - 1].t_ns if i else h[0].prev_ns
                if i < len(h):
                    h.insert(i, HistoryEntry(h[i].snapshot, ls.t_ns, prev, ls))
                    h[i + 1].prev_ns = ls.t_ns
                else:
                    h.append(HistoryEntry(self._snapshot(), ls.t_ns, prev, ls))
            first = min(first, i)
        if first == len(h):
            return []
        self._restore(h[first].snapshot)
        self.refilters += 1
        events = []
        for entry in list(h[first:]):
            entry.snapshot = self._snapshot()
            t = (entry.t_ns - self.origin_ns) * 1e-9
            try:
                results = self.est.update_set(t, *entry.parts())
            except _NUMERICAL_FAILURES as err:
                events.append(self._failed(entry.t_ns, f'update failed: {err}'))
                break
            self.refiltered_sets += 1
            events.append(self._outcome(entry.t_ns, t, results, refiltered=True))
            if events[-1].safe_reason:
                break
        return events

    def _position(self, t_ns: int) -> int:
        """Index of the first history entry stamped at or after ``t_ns``."""
        lo, hi = 0, len(self._history)
        while lo < hi:
            mid = (lo + hi) // 2
            if self._history[mid].t_ns < t_ns:
                lo = mid + 1
            else:
                hi = mid
        return lo

    def faults(self) -> dict[str, str]:
        """sensor -> why it is excluded now, for the faulted sensors only."""
        return {s: m.reason for s, m in self.monitors.items() if m.faulted}

    def _repeats(self, camera: tuple | None, laser: np.ndarray | None) -> None:
        """
        Every set's parts into the frozen-sensor test, before and after the filter starts: each
        monitor's run of repeats (:meth:`_repeated`, :meth:`~insar_metrology.core.faults.SensorMonitor.count_repeat`).
        """
        for sensor, part in (('camera', camera), ('laser', laser)):
            if part is not None:
                self.monitors[sensor].count_repeat(self._repeated(sensor, part))

    def _screen(self, t: float, camera: tuple | None, laser: np.ndarray | None) -> tuple:
        """
        The fault monitors on one set (item 7 of the module docstring): each part's whitened
        innovation against the prediction to ``t`` (the prediction and, EKF, the linearisation
        the set's fusion then uses: :meth:`FilterDriver.prior`); the parts of the sensors
        faulted after it are dropped (the frozen-sensor test's runs counted before, :meth:`_repeats`).
        :return: ``(camera, laser)`` as :meth:`BaselineEstimator.update_set` takes them.
        """
        e, rows, ms = self._whitened_set(t, camera, laser)
        ms, ons = (None, None) if ms is None else ms
        gate = self.model.gate
        for sensor, part in (('camera', camera), ('laser', laser)):
            dims = rows.dims[sensor]
            if part is None or not dims:
                if self.onset_prior and part is None:   # the set is incomplete: the onsets restart
                    self.monitors[sensor].restart_onsets()
                continue
            es = e[:6] if sensor == 'camera' else e[6:]      # (lists of floats: cheaper here)
            gated = gate is None or sum([x * x for x in es]) <= gate.threshold(dims)
            monitor = self.monitors[sensor]
            mine = None if ms is None else self._matched_of.get(sensor)
            event = monitor.observe(es, rows.present[sensor], gated, t,
                                    None if mine is None else [ms[i] for i in mine],
                                    None if mine is None or ons is None else [ons[i] for i in mine])
            if event == 'fault' and not monitor.certain and not self._isolated(sensor):
                self.unisolated[sensor] = monitor.hold()       # reported, not excluded
            elif event == 'cleared':
                self.unisolated.pop(sensor, None)
            elif event:
                self.est.guard.record_runs(sensor, True)     # fault / re-admission: count cleared
                if event == 'fault' and self.rollback_sets:
                    self._roll_back(sensor, monitor.rollback_samples - 1)
                    e, rows, ms = self._whitened_set(t, camera, laser)
                    ms, ons = (None, None) if ms is None else ms
        monitors = self.monitors
        return (None if monitors['camera'].faulted else camera), (None if monitors['laser'].faulted else laser)

    def _repeated(self, sensor: str, part: tuple | np.ndarray) -> bool:
        """
        Whether ``part`` (a camera ``(xy, visible)`` or a laser vector) repeats, bit for bit, the
        sensor's last values: every marker present the same as its own last value (a marker's
        topic late or out of view in between does not break the run), the laser's vector the same.
        """
        last = self._last_parts.setdefault(sensor, {})
        if isinstance(part, tuple):
            xy, visible = part
            now = {j: xy[j].tobytes() for j in np.flatnonzero(visible).tolist()}
        else:
            now = {0: np.asarray(part).tobytes()}
        same = bool(now) and all(last.get(j) == b for j, b in now.items())
        last.update(now)
        return same

    def _isolated(self, sensor: str) -> bool:
        """
        Whether an alarm on ``sensor`` is isolated to it (item 7): the other sensor is admitted
        (single-fault assumption: the last admitted sensor is never excluded) and its own
        innovations were shown consistent before the alarm's onset
        (:meth:`~insar_metrology.core.faults.SensorMonitor.consistent_before`); else the evidence
        points at both (e.g. the other sensor's sub-gate errors corrupting the shared state), or
        there is too little of it (the first seconds of a filter).
        """
        monitor = self.monitors[sensor]
        for other, m in self.monitors.items():
            if other != sensor and (m.faulted or not m.consistent_before(monitor.onset_time(),
                                                                         monitor.settings.isolation_pfa)):
                return False
        return True

    def _whitened_set(self, t: float, camera: tuple | None, laser: np.ndarray | None) -> tuple:
        """
        ``(e, rows, matched)``: both sensors' whitened innovations (9 floats, a list) against the prediction to ``t``,
        in one go: ``S = H P H^T + R`` over the nine rows with the cross-sensor blocks and the
        absent components' rows zeroed (1 on the diagonal), one Cholesky factor and one
        triangular solve (``e`` = 0 at the absent components).  ``rows``: :class:`_ScreenRows`.
        ``matched``: ``(statistics, onsets)``, the matched statistics (:attr:`matched`'s rows, a
        list) and their onset statistics (:meth:`~insar_metrology.core.faults.MatchedRows.onset_statistics`;
        None without onset hypotheses or on an incomplete set), or None without matched tests.
        """
        kf = self.model.kind == 'kf'
        x, P, J, h = self.est.prior(t, linearise=not kf)
        key = (None if camera is None else camera[1].tobytes(), laser is not None)
        rows = self._screen_rows.get(key)
        if rows is None:
            rows = self._screen_rows[key] = _ScreenRows.build(camera, laser, self.model.R)
        if camera is not None and laser is not None:
            z = np.concatenate((camera[0].reshape(6), laser))
        else:
            z = np.zeros(9)
            if camera is not None:
                z[:6] = camera[0].reshape(6)
            if laser is not None:
                z[6:] = laser
        if kf:
            H, HT = self._H0, self._H0T
            nu = z - self.model.meas.z0
            nu -= H.dot(x)
        else:
            H, HT = J, J.T
            nu = z - h
        if rows.absent is not None:
            nu[rows.absent] = 0.0
        matched = None
        if self.matched is not None:                 # over the admitted sensors' present rows only
            mask = rows.mask
            for sensor, monitor in self.monitors.items():
                if monitor.faulted:
                    mask = np.ones(9, dtype=bool) if mask is None else mask.copy()
                    mask[SENSOR_ROWS[sensor]] = False
            if mask is None or mask.any():           # (every sensor excluded: no statistic, not 0 / 0)
                matched = (self.matched.statistics(nu, P, H, mask),
                           self.matched.onset_statistics(nu, mask) if self.onset_prior else None)
        S = H.dot(P).dot(HT)
        S *= rows.W
        S += rows.D
        L, info = _potrf(S, lower=1, clean=0)
        if info == 0:
            e, info = _trtrs(L, nu, lower=1)
        if info != 0:
            raise np.linalg.LinAlgError(f'innovation covariance of the fault screening not positive definite ({info})')
        return e.tolist(), rows, matched

    def _snapshot(self) -> tuple:
        """
        The filter before a set: state, covariance, time, lock-out guard (a copy, None if idle),
        whether it was initialised, and its counters.
        """
        e = self.est
        guard = e.guard
        return (e.X.copy(), e.Pg.copy(), e.t, None if guard.idle else copy.deepcopy(guard), self.initialised,
                (dict(e.updates), dict(e.rejections), e.reinits, e.ceiling_hits, dict(e.last_nis)))

    def _restore(self, snapshot: tuple) -> None:
        """The filter as :meth:`_snapshot` saw it."""
        e = self.est
        X, Pg, e.t, guard, self.initialised, counters = snapshot
        e.X, e.Pg = X.copy(), Pg.copy()
        if guard is None:
            e.guard.reset()
        else:
            e.guard = copy.deepcopy(guard)
        updates, rejections, e.reinits, e.ceiling_hits, last_nis = counters
        e.updates, e.rejections, e.last_nis = dict(updates), dict(rejections), dict(last_nis)

    def _roll_back(self, sensor: str, samples: int) -> None:
        """
        Undo the last ``samples`` fused parts of ``sensor`` (the ones since the fault's estimated
        onset, at most ``filter.fault_rollback_window`` sets back): restore the filter from
        before the first of them and fuse those sets again without ``sensor``.
        """
        h = self._history
        index = len(h)
        low = max(len(h) - self.rollback_sets, 0)
        while samples > 0 and index > low:
            index -= 1
            samples -= h[index].parts()[0 if sensor == 'camera' else 1] is not None
        if index == len(h):
            return
        initialised = self.initialised
        self._restore(h[index].snapshot)
        self.initialised = initialised
        for entry in h[index:]:
            entry.excluded.add(sensor)
            entry.snapshot = self._snapshot()
            self.est.update_set((entry.t_ns - self.origin_ns) * 1e-9, *entry.parts())
        self.rollbacks += 1

    def whitened_innovation(self, sensor: str, x: np.ndarray, P: np.ndarray, z: np.ndarray,
                            present: np.ndarray) -> tuple[np.ndarray, int]:
        """
        ``(e, dim)``: the whitened innovation ``L^-1 nu`` of ``sensor``'s raw measurement ``z``
        against the state ``x`` (16,) and covariance ``P``, over the ``present`` (bool, like
        ``z``) components, placed at their indices (0 elsewhere); ``dim`` of them.  The model's
        own measurement form (KF: fixed ``H``; EKF: linearised at ``x``).
        """
        model = self.model
        rows = SENSOR_ROWS[sensor]
        z_lin, H = model.linearise(sensor, x, np.where(present, z, 0.0))
        idx = np.flatnonzero(present)
        nu, H = (z_lin - H.dot(x))[idx], H[idx]
        S = H.dot(P).dot(H.T) + model.R[rows, rows][np.ix_(idx, idx)]
        e = np.zeros(z.shape[0])
        if idx.size:
            e[idx] = faults.whiten(nu, S)
        return e, int(idx.size)

    def _integrity(self, out: BaselineOutput) -> str:
        """Why ``out`` (and the filter behind it) must not be published, or ''."""
        # a sum is NaN or infinite if any term is (or if it overflows: then too large anyway)
        if not (math.isfinite(float(self.est.x.sum() + self.est.P.sum() + out.m.sum() + out.M.sum()))
                and positive_definite(out.error_cov)):
            return 'estimate or covariance not finite / not positive definite'
        return ''

    def coast(self, now_ns: int) -> FusionEvent | None:
        """
        The prediction to ``now_ns`` (stamped ``now_ns``) of the last fused estimate, with its
        grown covariance, the filter itself unchanged; None before the first accepted update or
        if ``now_ns`` is not after the last fused stamp.  A prediction that fails the integrity
        check is not output and re-initialises the filter (``safe_reason``), as for a fused set.
        """
        if not self.initialised or self.origin_ns is None or now_ns <= self.last_fused_ns:
            return None
        t = (now_ns - self.origin_ns) * 1e-9
        nis = {'camera': math.nan, 'laser': math.nan}
        dof = {'camera': 0, 'laser': 0}
        try:
            out = self.est.predicted_output(t)
        except _NUMERICAL_FAILURES as err:
            out, reason = None, f'prediction failed: {err}'
        else:
            reason = self._integrity(out)
        if reason:
            self._safe_state()
            return FusionEvent(now_ns, None, nis, dof, False, reason)
        self.coasted += 1
        return FusionEvent(now_ns, self._with_bias_hypotheses(out), nis, dof, False)

    def _safe_state(self) -> None:
        """Re-initialise from the next valid measurements (new filter, new time origin)."""
        self.safe_entries += 1
        old = self.est
        self.est = BaselineEstimator(self.model, var_ceiling=self.var_ceiling)
        self.est.updates, self.est.rejections, self.est.reinits = old.updates, old.rejections, old.reinits
        self.est.ceiling_hits = old.ceiling_hits
        self.origin_ns = None
        self.initialised = False
        for monitor in self.monitors.values():      # a new filter: every sensor admitted again
            monitor.clear()
        self.unisolated.clear()
        self._history = []
