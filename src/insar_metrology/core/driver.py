"""
The one filter driver: paper A's 16-state filter for ``B`` independent runs at one common time.

:class:`FilterDriver` is the only implementation of what happens around the Kalman equations of
:mod:`insar_metrology.core.kalman`:

* the **prediction** to any later time, over several nominal steps when ``noise_spec: per_step``
  (:meth:`FilterDriver.transition`), followed by the **covariance ceilings**
  (:func:`variance_ceilings`, :func:`kalman.cap_variances`);
* the **gate** (the chi^2 quantile of each innovation's dimension) and the **lock-out guard**
  (:class:`kalman.LockoutGuard`: widen the gate, or re-initialise P to P0, after
  ``lockout_count`` consecutive rejections of a sensor);
* the measurement form of the filter kind (KF: the fixed ``H``; EKF: relinearised at the
  current state, so the laser of a set at the camera-updated one) and masks (markers out of view).

The single-run estimator (:class:`insar_metrology.core.estimator.BaselineEstimator`) is this
driver with ``B = 1``; the batched Monte Carlo (:func:`insar_metrology.core.simulation.simulate`)
is this driver with ``B = runs``.  Only the linear algebra under the driver differs with ``B``:

* ``B = 1``: :func:`kalman.update_blocks`.  With the fixed ``H`` the sensors of one stamp are one
  joint update when all pass their gates (equal to the sequential updates, see there), else
  sequential;
* ``B > 1``: sequential :func:`kalman.update_batch` per run, or :func:`kalman.update_grouped`
  where runs share covariances (fixed ``H`` and no masks: the covariance then depends only on
  the accept / reject history).

Sensors are fused in the order given (camera, then laser); each sensor is gated on its own.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple, Sequence

import numpy as np

from insar_metrology.core import kalman
from insar_metrology.core.measurement import CAMERA_ROWS, LASER_ROWS

if TYPE_CHECKING:                                   # the model is built in core.estimator
    from insar_metrology.core.config import ScenarioConfig
    from insar_metrology.core.estimator import FilterModel

__all__ = ['SENSORS', 'SENSOR_ROWS', 'SensorUpdate', 'FilterDriver', 'variance_ceilings']

SENSORS = ('camera', 'laser')
SENSOR_ROWS = {'camera': CAMERA_ROWS, 'laser': LASER_ROWS}     # each sensor's rows of z, H, R

_TRANSITION_CACHE = 256       # distinct dt kept (a live run's dt varies in its last bits)
_MULTI_STEP_CACHE = 64        # distinct gap lengths kept


def variance_ceilings(cfg: 'ScenarioConfig', P0: np.ndarray) -> np.ndarray:
    """
    Per-state covariance ceilings (16,): ``filter.max_position_var_m2`` [m^2] on x_p, y_p, z_p,
    ``filter.max_attitude_var_rad2`` [rad^2] on x_a, y_a, z_a, ``filter.max_modal_var`` on the ten
    modal states; each raised to the state's ``P0`` if that is larger (the prior is never cut).
    """
    f = cfg.filter
    c = np.empty(kalman.N_STATE)
    c[kalman.BIAS_POS] = f.max_position_var_m2
    c[kalman.BIAS_ATT] = f.max_attitude_var_rad2
    c[kalman.MODES] = f.max_modal_var
    return np.maximum(c, np.diag(P0))


class SensorUpdate(NamedTuple):
    """
    Outcome of one sensor's update: numbers for one run (``B = 1``), else (B,) arrays.

    :ivar nis: normalised innovation squared [1] (0 where nothing was measured).
    :ivar accepted: whether the gate let it in (True where nothing was measured).
    :ivar dim: innovation dimension (present components).
    """

    nis: float | np.ndarray
    accepted: bool | np.ndarray
    dim: int | np.ndarray


# SensorUpdate(nis, accepted, dim) without the NamedTuple's Python-level __new__ (the hot path)
_new_tuple = tuple.__new__


class _Rows(NamedTuple):
    """The fixed-H rows of the parts of one update, stacked (cached per mask pattern)."""

    take: tuple            # per part: indices of its present components, or None (all)
    full: bool             # every take is None
    dims: tuple            # per part: its number of present components
    z0: np.ndarray         # (m,) h(0) of the stacked rows
    H: np.ndarray          # (m, n)
    Ht: np.ndarray         # (n, m), contiguous
    R: np.ndarray          # (m, m)


class FilterDriver:
    """
    ``B`` runs of the filter, all at time :attr:`t`, initial estimate ``x = 0``, ``P = P0``.

    State: :attr:`X` (B, 16); covariance groups :attr:`Pg` (G, 16, 16) with run ``i``'s
    covariance ``Pg[gid[i]]`` (:attr:`gid`, (B,) int).  Runs share a group only with
    ``shared_covariance`` (else ``G = B`` and ``gid = arange(B)``).

    :param model: the :class:`~insar_metrology.core.estimator.FilterModel`.  Its ``gate`` and
        ``lockout_*`` are read at every update (a node may change them at run time; it replaces
        :attr:`guard` then).
    :param runs: ``B >= 1``.
    :param t0: time of the initial estimate [s].
    :param var_ceiling: covariance ceilings (16,) applied after every prediction
        (:func:`kalman.cap_variances`), or None.
    :param shared_covariance: keep runs with the same accept / reject history in one covariance
        group (exact for the fixed ``H`` of ``filter.kind: kf``; a mask with missing components
        splits the groups into runs for good).
    """

    def __init__(self, model: 'FilterModel', runs: int = 1, t0: float = 0.0,
                 var_ceiling: np.ndarray | None = None, shared_covariance: bool = False) -> None:
        if int(runs) != runs or runs < 1:
            raise ValueError(f'runs must be an integer >= 1, got {runs!r}')
        if shared_covariance and model.kind != 'kf':
            raise ValueError(f"shared_covariance needs the fixed H of filter.kind 'kf', got '{model.kind}'")
        n = model.P0.shape[0]
        if var_ceiling is not None:
            var_ceiling = np.asarray(var_ceiling, dtype=float)
            if var_ceiling.shape != (n,) or not np.all(var_ceiling > 0.0):
                raise ValueError(f'var_ceiling must be {n} positive variances, got shape {var_ceiling.shape}')
        self.model = model
        self.runs = int(runs)
        self.shared = bool(shared_covariance)
        self.var_ceiling = var_ceiling
        self.guard = kalman.LockoutGuard(model.lockout_count, model.lockout_action, model.lockout_widen,
                                         runs=self.runs)
        # counters of the whole life of the filter, summed over runs (a reset keeps them)
        self.ceiling_hits = 0            # predictions whose covariance was capped
        self.updates = {s: 0 for s in SENSORS}
        self.rejections = {s: 0 for s in SENSORS}
        self.reinits = 0
        self.last_nis = {s: math.nan for s in SENSORS}
        self._transitions: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._multi_step: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._rows: dict[tuple, _Rows] = {}
        self._bases: dict[tuple, tuple] = {}
        # False only while fuse predicts for one run: its update symmetrises the posterior (and
        # a prior that no update replaced is symmetrised after it)
        self._symmetric_prediction = True
        self._prior = None               # prior(): the next fuse's prediction (and linearisation)
        self.reset(t0)

    def reset(self, t0: float) -> None:
        """Re-initialise every run: ``x = 0``, ``P = P0`` at ``t0`` [s]; counters kept."""
        P0 = self.model.P0
        n = P0.shape[0]
        groups = 1 if (self.shared or self.runs == 1) else self.runs
        self.X = np.zeros((self.runs, n))
        self.gid = np.zeros(self.runs, dtype=int) if groups == 1 else np.arange(self.runs)
        self.Pg = np.broadcast_to(P0, (groups, n, n)).copy()
        self.t = float(t0)
        self.guard.reset()

    # ----------------------------------------------------------------------------- prediction
    def transition(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """
        The filter's ``(Phi, Q)`` over ``dt >= 0`` [s].  With ``per_step`` noise, ``Q`` is the
        covariance the truth adds in one nominal step ``dt0``; over ``n >= 2`` whole steps the
        filter composes them (:func:`kalman.compose_steps`), then the remainder ``dt - n dt0`` by
        ``discretise``.  A single ``discretise(dt)`` would add ``Q dt / dt0`` at the end of the
        gap only: right for the bias random walk, but it leaves the modal amplitudes without the
        noise their rates carried during the gap (an over-confident P after an outage).  Below
        two steps, and for ``continuous`` noise (exact for any dt), ``discretise(dt)`` as it is.
        """
        Phi, Q, _ = self._propagator(float(dt))
        return Phi, Q

    def _propagator(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(Phi, Q, Phi^T contiguous)`` over ``dt``, cached."""
        hit = self._transitions.get(dt)
        if hit is not None:
            return hit
        mast = self.model.mast
        n = int(dt / mast.dt0 + 1e-9)
        if mast.noise_spec != 'per_step' or n < 2:
            Phi, Q = self.model.discretise(dt)
        else:
            steps = self._multi_step.get(n)
            if steps is None:
                steps = kalman.compose_steps(*self.model.discretise(mast.dt0), n)
                if len(self._multi_step) < _MULTI_STEP_CACHE:
                    self._multi_step[n] = steps
            Phi, Q = steps
            rest = dt - n * mast.dt0
            if rest > 1e-9 * mast.dt0:
                Phi_r, Q_r = self.model.discretise(rest)
                Phi, Q = Phi_r @ Phi, kalman.symmetrise(Phi_r @ Q @ Phi_r.T + Q_r)
        hit = (Phi, Q, np.ascontiguousarray(Phi.T))
        if len(self._transitions) < _TRANSITION_CACHE:
            self._transitions[dt] = hit
        return hit

    def _prediction(self, dt: float, symmetric: bool = True) -> tuple[np.ndarray, np.ndarray, bool]:
        """
        ``(X, Pg, capped)`` predicted over ``dt > 0``, under the ceilings; the driver unchanged.
        ``symmetric=False`` (one run, an update follows that symmetrises its own result): P is
        left as ``Phi P Phi^T + Q`` computes it, symmetric to rounding.
        """
        hit = self._transitions.get(dt)
        Phi, Q, PhiT = self._propagator(dt) if hit is None else hit
        capped = False
        if self.runs == 1:               # eqs (19)-(20) on one run (ndarray.dot: no dispatch cost)
            P = Phi.dot(self.Pg[0]).dot(PhiT)
            P += Q
            if symmetric:
                P = P + P.T
                P *= 0.5
            ceiling = self.var_ceiling               # (cap_variances only if one binds: hot path)
            if ceiling is not None and np.count_nonzero(np.greater(P.diagonal(), ceiling)):
                P, capped = kalman.cap_variances(P, ceiling)
            return self.X.dot(PhiT), P[None], capped
        X, Pg = kalman.predict_batch(self.X, self.Pg, Phi, Q)
        if self.var_ceiling is not None:
            Pg, capped = kalman.cap_variances(Pg, self.var_ceiling)
        return X, Pg, capped

    def predict_to(self, t: float) -> None:
        """Propagate to time ``t`` [s] (``t >= self.t``; a negative step raises ValueError)."""
        dt = float(t) - self.t
        if not dt >= 0.0:
            raise ValueError(f'cannot predict backwards: t = {t!r} < current time {self.t!r}')
        if dt > 0.0:
            hit = self._prior
            if (hit is not None and hit[0] == dt and hit[1] is self.X and hit[2] is self.Pg
                    and not self._symmetric_prediction):
                self.X, self.Pg, capped = hit[3], hit[4], hit[5]     # prior(): the same numbers
            else:
                self.X, self.Pg, capped = self._prediction(dt, self._symmetric_prediction)
            self.ceiling_hits += capped
            self.t = float(t)

    def prior(self, t: float, linearise: bool = False) -> tuple:
        """
        One run: ``(x (16,), P (16, 16), J, h)``, the prediction to ``t`` exactly as the next
        :meth:`fuse` at ``t`` computes it (``P`` not symmetrised yet, under the ceilings), and
        with ``linearise`` the measurement Jacobian ``J`` (9, 16) and ``h(x)`` (9,) there (else
        None).  The driver is unchanged; that fuse takes these numbers instead of computing them
        again (EKF: the linearisation too, for every part fused at this state) if the filter has
        not changed in between (a hook: the fault screening predicts and linearises the set once).
        """
        dt = float(t) - self.t
        if not dt >= 0.0:
            raise ValueError(f'cannot predict backwards: t = {t!r} < current time {self.t!r}')
        X, Pg, capped = (self.X, self.Pg, False) if dt == 0.0 else self._prediction(dt, symmetric=False)
        J = h = None
        if linearise:
            J, h = self.model.meas.jacobian(X[0]), self.model.meas.h(X[0])
        self._prior = (dt, self.X, self.Pg, X, Pg, capped, J, h)
        return X[0], Pg[0], J, h

    def predicted(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(X, Pg)`` predicted to ``t >= self.t`` [s] without changing the driver (coasting)."""
        dt = float(t) - self.t
        if not dt >= 0.0:
            raise ValueError(f'cannot predict backwards: t = {t!r} < current time {self.t!r}')
        if dt == 0.0:
            return self.X, self.Pg
        X, Pg, _ = self._prediction(dt)
        return X, Pg

    # ----------------------------------------------------------------------------- updates
    def fuse(self, t: float, parts: Sequence[tuple[str, np.ndarray, np.ndarray | None]]
             ) -> list[SensorUpdate]:
        """
        Predict to ``t`` [s] and fuse the measurements of one stamp, in the order given.

        :param parts: ``(sensor, z, mask)`` per sensor: ``z`` the raw measurement, (B, m) (or
            (m,) for one run): camera focal-plane coordinates [m] (m = 6), laser vector [m]
            (m = 3); ``mask`` the same shape, bool, the components present (None: all).
        :return: one :class:`SensorUpdate` per part.
        """
        if self.runs > 1 or not parts:
            self.predict_to(t)
            return [self._update_runs(s, z, mask) for s, z, mask in parts]
        if parts[0][1].ndim == 2:                    # (1, m): a batch of one run
            parts = [(s, z[0], None if mask is None else mask[0]) for s, z, mask in parts]
        before = self.Pg
        self._symmetric_prediction = False           # the update symmetrises its posterior
        try:
            self.predict_to(t)
        finally:
            self._symmetric_prediction = True
        prior = self.Pg if self.Pg is not before else None
        try:
            out = None
            if len(parts) > 1 and self.model.kind == 'kf':
                out = self._update_one(parts, final=False)
            if out is None:
                out = [self._update_one([part], final=True)[0] for part in parts]
        finally:
            self._prior = None
            if self.Pg is prior:                     # no update replaced it: the prior stands
                self.Pg = kalman.symmetrise(prior)
        return out

    def _after_gate(self, sensor: str, nis: np.ndarray, accepted: np.ndarray, dim: np.ndarray) -> SensorUpdate:
        """B > 1: counters, the lock-out guard and its re-initialisations after one sensor's gate."""
        n_ok = int(np.count_nonzero(accepted))
        self.updates[sensor] += n_ok
        self.rejections[sensor] += self.runs - n_ok
        self.last_nis[sensor] = nis
        if self.model.gate is not None:
            due = self.guard.record_runs(sensor, accepted)
            if due is not None:
                self._reinit(due)
        return SensorUpdate(nis, accepted, dim)

    def _reinit(self, due: np.ndarray) -> None:
        """Reset the covariance of the runs ``due`` (B,) bool to P0 (a new group if shared)."""
        P0 = self.model.P0
        if self.runs == 1:
            self.Pg = P0[None].copy()
        elif self.shared:
            Pg = np.concatenate([self.Pg, P0[None]])
            used, gid = np.unique(np.where(due, Pg.shape[0] - 1, self.gid), return_inverse=True)
            self.Pg, self.gid = Pg[used], gid.reshape(self.runs)
        else:
            self.Pg = np.where(due[:, None, None], P0, self.Pg)
        self.reinits += int(np.count_nonzero(due))

    def _update_one(self, parts, final: bool) -> list[SensorUpdate] | None:
        """
        One run: the parts in one :func:`kalman.update_blocks`.  If a gate rejects and not
        ``final`` (several parts: the sequential result differs), nothing changes and None is
        returned.  (The per-sensor steps of :meth:`_after_gate`, inline: the path of every live
        estimate.)
        """
        x = self.X[0]
        rows = self._fixed_rows(parts) if self.model.kind == 'kf' else None
        if rows is not None:                         # (inline: the path of every live estimate)
            if rows.full and len(parts) == 2:
                nu = np.concatenate((parts[0][1], parts[1][1]))
            elif rows.full:
                nu = parts[0][1].copy()
            else:
                nu = np.concatenate([p[1] if take is None else p[1][take] for p, take in zip(parts, rows.take)])
            nu -= rows.z0
            nu -= rows.H.dot(x)
            H, Ht, R, dims = rows.H, rows.Ht, rows.R, rows.dims
        else:
            nu, H, R, dims = self._linearised_rows(parts, x)
            Ht = None
        gate, guard = self.model.gate, self.guard
        if gate is None:
            thresholds = (math.inf,) * len(parts)
        else:
            cached = self._bases.get(dims)           # gate thresholds of these dims, cached per gate
            if cached is None or cached[0] is not gate:
                cached = self._bases[dims] = (gate, [gate.threshold(d) for d in dims])
            thresholds = cached[1]
            if not guard.idle:
                thresholds = [guard.thresholds(p[0], b) for p, b in zip(parts, thresholds)]
        x_new, P_new, nis, accepted = kalman.update_blocks(x, self.Pg[0], nu, H, R, dims, thresholds, Ht)
        if not accepted and not final:
            return None
        if accepted:
            self.X, self.Pg = x_new[None], P_new[None]
        count = self.updates if accepted else self.rejections
        out = []
        for (s, _, _), v, d in zip(parts, nis, dims):
            count[s] += 1
            self.last_nis[s] = v
            out.append(_new_tuple(SensorUpdate, (v, accepted, d)))
        if gate is not None and not (accepted and guard.idle):   # (idle and accepted: no count)
            for s, _, _ in parts:
                due = guard.record_runs(s, accepted)
                if due is not None:
                    self._reinit(due)
        return out

    def _fixed_rows(self, parts) -> _Rows:
        """One run, fixed H (KF): the stacked rows of the parts' present components (cached)."""
        if len(parts) == 2 and parts[0][2] is None and parts[1][2] is None:
            key = (parts[0][0], parts[1][0])         # (the usual set; no comprehension: hot)
        else:
            key = tuple([s if mask is None else (s, mask.tobytes()) for s, _, mask in parts])
        rows = self._rows.get(key)
        if rows is None:
            rows = self._rows[key] = self._stack_rows(parts)
        return rows

    def _linearised_rows(self, parts, x: np.ndarray):
        """One run, EKF, one part: ``(nu, H, R, dims)`` of its present components at ``x``."""
        [(sensor, z, mask)] = parts
        rows = SENSOR_ROWS[sensor]
        R = self.model.R[rows, rows]
        z = z if mask is None else np.where(mask, z, 0.0)
        hint = self._prior
        if hint is not None and hint[6] is not None and hint[3] is self.X:   # prior(): linearised at x
            H = hint[6][rows]                        # (model.linearise's operations, its numbers)
            z_lin = z - hint[7][rows] + H @ x
        else:
            z_lin, H = self.model.linearise(sensor, x, z)
        if mask is not None and not mask.all():
            z_lin, H, R = z_lin[mask], H[mask], R[np.ix_(mask, mask)]
        return z_lin - H.dot(x), H, R, (z_lin.shape[0],)

    def _stack_rows(self, parts) -> _Rows:
        """The fixed-H rows of the parts (see :class:`_Rows`)."""
        meas, R_all = self.model.meas, self.model.R
        all_rows = np.arange(R_all.shape[0])
        take, dims, index = [], [], []
        for sensor, _, mask in parts:
            rows = all_rows[SENSOR_ROWS[sensor]]
            present = None if mask is None or mask.all() else np.flatnonzero(mask)
            take.append(present)
            index.append(rows if present is None else rows[present])
            dims.append(index[-1].size)
        index = np.concatenate(index)
        H = meas.H0[index]
        return _Rows(tuple(take), all(t is None for t in take), tuple(dims), meas.z0[index], H,
                     np.ascontiguousarray(H.T), R_all[np.ix_(index, index)])

    def _update_runs(self, sensor: str, Z: np.ndarray, mask: np.ndarray | None) -> SensorUpdate:
        """B > 1: one sensor's update of every run (:func:`kalman.update_batch` / ``update_grouped``)."""
        model = self.model
        full = mask is None or bool(mask.all())
        if self.shared and not full:                 # masks differ per run: no more shared groups
            self.Pg, self.gid, self.shared = self.Pg[self.gid], np.arange(self.runs), False
        z_lin, H = model.linearise(sensor, self.X, Z if full else np.where(mask, Z, 0.0))
        R = model.R[SENSOR_ROWS[sensor], SENSOR_ROWS[sensor]]
        dim = np.full(self.runs, Z.shape[1]) if full else mask.sum(axis=1)
        gate = self.model.gate
        threshold = (math.inf if gate is None else
                     self.guard.thresholds(sensor, gate.threshold(Z.shape[1]) if full else gate.thresholds(dim)))
        if self.shared:
            res = kalman.update_grouped(self.X, self.gid, self.Pg, z_lin, H, R, gate_threshold=threshold)
            self.X, self.gid, self.Pg = res.X, res.gid, res.Pg
        else:
            res = kalman.update_batch(self.X, self.Pg, z_lin, H, R, mask=None if full else mask,
                                      gate_threshold=threshold)
            self.X, self.Pg = res.X, res.P
        return self._after_gate(sensor, res.nis, res.accepted, dim)
