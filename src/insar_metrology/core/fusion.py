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
   Single-fault assumption: the last admitted sensor is never excluded; an alarm on it while
   the other is excluded is kept in :attr:`FusionEngine.unisolated` and its tests restart.
   **Roll-back**: at a fault the filter is restored from before the fault's estimated onset
   (the alarming CUSUM's last zero, the rejection run; at most ``filter.fault_rollback_window``
   sets back) and those sets are fused again without the sensor, so the part of the bias
   absorbed during the detection delay is removed from the estimate (estimates already
   published are not recalled).  The lock-out guard is restored with the filter.
   With no fault the monitors change nothing (the prediction is computed aside).
"""

from __future__ import annotations

import copy
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg.lapack import dpotrf as _potrf

from insar_metrology.core import faults
from insar_metrology.core.assembler import MeasurementAssembler
from insar_metrology.core.config import ScenarioConfig, sensor_decimation
from insar_metrology.core.driver import SENSOR_ROWS, variance_ceilings   # (variance_ceilings: re-exported)
from insar_metrology.core.estimator import BaselineEstimator, BaselineOutput, FilterModel

__all__ = ['FusionEvent', 'FusionEngine', 'positive_definite', 'variance_ceilings']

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
    """

    t_ns: int
    output: BaselineOutput | None
    nis: dict
    dof: dict
    accepted: bool
    safe_reason: str = ''
    faults: dict = field(default_factory=dict)

    @property
    def nis_total(self) -> tuple[float, int]:
        """``(NIS of the set, its dof)``: camera + laser (independent sequential innovations)."""
        return (sum(self.nis[s] for s in self.nis if self.dof[s]), sum(self.dof.values()))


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
        self.assembler = MeasurementAssembler(self.dt_ns, every, int(g.max_wait_s * 1e9),
                                              int(g.future_skew_s * 1e9),
                                              min_spacing=g.min_sample_spacing,
                                              max_pending=g.max_pending_stamps,
                                              stale_ns=int(g.sensor_timeout_s * 1e9), part_names=part_names)
        self.origin_ns: int | None = None
        self.initialised = False
        self.last_fused_ns = -1
        self.safe_entries = 0
        self.coasted = 0
        settings = faults.FaultSettings.from_config(cfg.filter)
        #: sensor -> its fault monitor (empty with ``filter.fault_detection: false``)
        self.monitors = ({s: faults.SensorMonitor(s, settings) for s in ('camera', 'laser')}
                         if cfg.filter.fault_detection else {})
        #: sensor -> the last alarm raised on it while the other sensor was excluded: not acted on
        #: (single-fault assumption: the last admitted sensor is never excluded)
        self.unisolated: dict[str, str] = {}
        #: the last fused sets: [filter snapshot before it, t, camera part, laser part] (roll-back)
        self.rollback_sets = cfg.filter.fault_rollback_window
        self._history: deque = deque(maxlen=max(self.rollback_sets, 1))
        self.rollbacks = 0
        # warm up what is computed lazily (Phi(dt), Q(dt), chi^2 quantiles), so that the first
        # measurements of a live run are not late
        self.model.discretise(dt)
        if self.model.gate is not None:
            for dim in range(1, 10):
                self.model.gate.threshold(dim)

    def add_marker(self, j: int, t_ns: int, xy: np.ndarray, now_ns: int) -> None:
        """Marker ``j``'s image ``(x, y)`` [m]; raises ``PartRejected``."""
        self.assembler.add_marker(j, t_ns, xy, now_ns)

    def add_laser(self, t_ns: int, v: np.ndarray, now_ns: int) -> None:
        """The laser vector ``v`` [m]; raises ``PartRejected``."""
        self.assembler.add_laser(t_ns, v, now_ns)

    def release(self, now_ns: int, flush: bool = False) -> list[FusionEvent]:
        """Fuse every complete set (``flush``: every pending set); the events, oldest first."""
        return [self._fuse(mset) for mset in self.assembler.release(now_ns, flush=flush)]

    def _fuse(self, mset) -> FusionEvent:
        t_ns = mset.t_ns
        if self.origin_ns is None:
            self.origin_ns = t_ns - self.dt_ns
            self.est.reset(0.0)
        t = (t_ns - self.origin_ns) * 1e-9
        self.last_fused_ns = t_ns
        nis = {'camera': math.nan, 'laser': math.nan}
        dof = {'camera': 0, 'laser': 0}
        accepted = False
        camera, laser = mset.camera_arrays() if mset.markers else None, mset.laser
        try:
            screened = self.monitors and self.initialised
            if screened:
                camera, laser = self._screen(t, camera, laser)
                snapshot = self._snapshot()
            results = self.est.update_set(t, camera, laser)
            if screened and self.rollback_sets:
                self._history.append([snapshot, t, camera, laser])
            for sensor, res in results.items():
                nis[sensor], dof[sensor] = res.nis, res.dim
                accepted |= res.accepted
            out = self.est.output() if results or not self.initialised else self.est.predicted_output(t)
        except _NUMERICAL_FAILURES as err:
            self._safe_state()
            return FusionEvent(t_ns, None, nis, dof, accepted, f'update failed: {err}')
        if not self.initialised and not accepted:
            return FusionEvent(t_ns, None, nis, dof, accepted)   # nothing before the first update
        reason = self._integrity(out)
        if reason:
            self._safe_state()
            return FusionEvent(t_ns, None, nis, dof, accepted, reason)
        self.initialised = True
        return FusionEvent(t_ns, out, nis, dof, accepted, faults=self.faults())

    def faults(self) -> dict[str, str]:
        """sensor -> why it is excluded now, for the faulted sensors only."""
        return {s: m.reason for s, m in self.monitors.items() if m.faulted}

    def _screen(self, t: float, camera: tuple | None, laser: np.ndarray | None) -> tuple:
        """
        The fault monitors on one set (item 7 of the module docstring): each part's whitened
        innovation against the prediction to ``t``; the parts of the sensors faulted after it
        are dropped.  :return: ``(camera, laser)`` as :meth:`BaselineEstimator.update_set` takes them.
        """
        X, Pg = self.est.predicted(t)
        gate = self.model.gate
        kept = {}
        for sensor, part in (('camera', camera), ('laser', laser)):
            if part is None:
                kept[sensor] = None
                continue
            if sensor == 'camera':
                z, present = np.asarray(part[0], dtype=float).reshape(6), np.repeat(np.asarray(part[1], dtype=bool), 2)
            else:
                z, present = np.asarray(part, dtype=float).reshape(3), np.ones(3, dtype=bool)
            e, dim = self.whitened_innovation(sensor, X[0], Pg[0], z, present)
            monitor = self.monitors[sensor]
            if dim:
                gated = gate is None or float(e.dot(e)) <= gate.threshold(dim)
                event = monitor.observe(e, present, gated)
                if event == 'fault' and any(m.faulted for s, m in self.monitors.items() if s != sensor):
                    self.unisolated[sensor] = monitor.reason     # single-fault: the last sensor stays in
                    monitor.clear()
                elif event:
                    self.est.guard.record_runs(sensor, True)     # fault / re-admission: count cleared
                    if event == 'fault' and self.rollback_sets:
                        self._roll_back(sensor, monitor.onset_samples - 1)
                        X, Pg = self.est.predicted(t)
            kept[sensor] = None if monitor.faulted else part
        return kept['camera'], kept['laser']

    def _snapshot(self) -> tuple:
        """The filter's state, covariance, time and lock-out guard (a copy, None if idle)."""
        guard = self.est.guard
        return self.est.X.copy(), self.est.Pg.copy(), self.est.t, None if guard.idle else copy.deepcopy(guard)

    def _roll_back(self, sensor: str, samples: int) -> None:
        """
        Undo the last ``samples`` fused parts of ``sensor`` (the ones since the fault's estimated
        onset, at most ``filter.fault_rollback_window`` sets back): restore the filter from
        before the first of them and fuse those sets again without ``sensor``.
        """
        index = len(self._history)
        while samples > 0 and index > 0:
            index -= 1
            entry = self._history[index]
            samples -= (entry[2] if sensor == 'camera' else entry[3]) is not None
        if index == len(self._history):
            return
        est = self.est
        X, Pg, t0, guard = self._history[index][0]
        est.X, est.Pg, est.t = X.copy(), Pg.copy(), t0
        if guard is None:
            est.guard.reset()
        else:
            est.guard = copy.deepcopy(guard)
        for entry in list(self._history)[index:]:
            entry[2 if sensor == 'camera' else 3] = None
            entry[0] = self._snapshot()
            est.update_set(entry[1], entry[2], entry[3])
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
        return FusionEvent(now_ns, out, nis, dof, False)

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
        self._history.clear()
