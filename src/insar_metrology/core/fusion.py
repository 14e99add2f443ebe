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
   positive definite, is never output; the filter re-initialises from the next valid
   measurements (``safe`` events).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .assembler import MeasurementAssembler
from .config import ScenarioConfig
from .estimator import BaselineEstimator, BaselineOutput, FilterModel

__all__ = ['FusionEvent', 'FusionEngine', 'positive_definite']


def positive_definite(C: np.ndarray) -> bool:
    """Symmetric (to 1e-9 relative) and Cholesky-factorable."""
    if not np.all(np.isfinite(C)) or np.abs(C - C.T).max() > 1e-9 * np.abs(C).max():
        return False
    try:
        np.linalg.cholesky(C)
    except np.linalg.LinAlgError:
        return False
    return True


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

    def __init__(self, cfg: ScenarioConfig) -> None:
        self.cfg = cfg
        self.model = FilterModel.from_config(cfg)
        self.est = BaselineEstimator(self.model)
        dt = cfg.simulation.dt_s
        self.dt_ns = int(round(dt * 1e9))
        every = {'camera': max(1, int(round(1.0 / (cfg.camera.rate_hz * dt)))),
                 'laser': max(1, int(round(1.0 / (cfg.laser.rate_hz * dt))))}
        self.assembler = MeasurementAssembler(self.dt_ns, every, int(cfg.graph.max_wait_s * 1e9),
                                              int(cfg.graph.future_skew_s * 1e9))
        self.origin_ns: int | None = None
        self.initialised = False
        self.last_fused_ns = -1
        self.safe_entries = 0
        # warm up what is computed lazily (Phi(dt), Q(dt), chi^2 quantiles), so that the first
        # measurements of a live run are not late
        self.model.discretise(dt)
        if self.model.gate is not None:
            for dim in range(1, 10):
                self.model.gate.threshold(dim)

    def add_marker(self, j: int, t_ns: int, xy, now_ns: int) -> None:
        """Marker ``j``'s image ``(x, y)`` [m]; raises ``PartRejected``."""
        self.assembler.add_marker(j, t_ns, xy, now_ns)

    def add_laser(self, t_ns: int, v, now_ns: int) -> None:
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
        if mset.markers:
            xy, visible = mset.camera_arrays()
            res = self.est.update_camera(t, xy, visible)
            nis['camera'], dof['camera'] = res.nis, res.dim
            accepted |= res.accepted
        if mset.laser is not None:
            res = self.est.update_laser(t, mset.laser)
            nis['laser'], dof['laser'] = res.nis, res.dim
            accepted |= res.accepted
        if not self.initialised and not accepted:
            return FusionEvent(t_ns, None, nis, dof, accepted)   # nothing before the first update
        out = self.est.output()
        if not (np.all(np.isfinite(self.est.x)) and np.all(np.isfinite(self.est.P))
                and positive_definite(out.error_cov)):
            self._safe_state()
            return FusionEvent(t_ns, None, nis, dof, accepted,
                               'estimate or covariance not finite / not positive definite')
        self.initialised = True
        return FusionEvent(t_ns, out, nis, dof, accepted)

    def _safe_state(self) -> None:
        """Re-initialise from the next valid measurements (new filter, new time origin)."""
        self.safe_entries += 1
        counters = (self.est.updates, self.est.rejections, self.est.reinits)
        self.est = BaselineEstimator(self.model)
        self.est.updates, self.est.rejections, self.est.reinits = counters
        self.origin_ns = None
        self.initialised = False
