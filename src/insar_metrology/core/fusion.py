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
   the filter (the node publishes it while no set has been fused for ``graph.coast_after_s``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dpotrf as _potrf

from insar_metrology.core.assembler import MeasurementAssembler
from insar_metrology.core.config import ScenarioConfig, sensor_decimation
from insar_metrology.core.driver import variance_ceilings   # its home; re-exported here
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
    """

    t_ns: int
    output: BaselineOutput | None
    nis: dict
    dof: dict
    accepted: bool
    safe_reason: str = ''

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
        try:
            results = self.est.update_set(t, mset.camera_arrays() if mset.markers else None, mset.laser)
            for sensor, res in results.items():
                nis[sensor], dof[sensor] = res.nis, res.dim
                accepted |= res.accepted
        except _NUMERICAL_FAILURES as err:
            self._safe_state()
            return FusionEvent(t_ns, None, nis, dof, accepted, f'update failed: {err}')
        if not self.initialised and not accepted:
            return FusionEvent(t_ns, None, nis, dof, accepted)   # nothing before the first update
        out = self.est.output()
        reason = self._integrity(out)
        if reason:
            self._safe_state()
            return FusionEvent(t_ns, None, nis, dof, accepted, reason)
        self.initialised = True
        return FusionEvent(t_ns, out, nis, dof, accepted)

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
