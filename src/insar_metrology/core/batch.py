"""
Cross-case batched simulation: ``C`` scenarios that differ only in their dispersed (float)
parameters, ``N`` runs each, as one numpy-batched closed loop of ``C x N`` runs.

It is the closed loop of :mod:`insar_metrology.core.simulation` (truth, linear measurements, the
fixed-``H`` Kalman filter with its gate, lock-out guard and covariance ceilings, the posterior
bound, the metrics) with every model matrix per case: the truth's ``Phi``, ``Q`` and noise factor,
the impulse, the sensor map ``G S^-1 T`` and ``h(0)``, the sensor sigmas, the structural errors,
and the filter's ``Phi(dt)``, ``Q(dt)``, ``H``, ``R``, ``P0``, ceilings and gate thresholds, as
``(C, n, n)`` stacks under batched matmul.  :func:`insar_metrology.core.simulation.simulate` of
a scenario that :func:`batchable` accepts is this function with ``C = 1``.

Covariance groups.  With the fixed ``H`` the covariance recursion does not depend on the data,
only on the case and the accept / reject history, so runs share covariance groups
(``Pg`` (G, 16, 16), the case of each group ``gcase``, the group of each run ``gid``): the
Riccati work is per group, the per-run work is vector-sized.  Per case one *main* group (its
largest) is applied to all the case's runs as one ``(N, p) @ (p, q)`` product per case (the
stacked matmul), and the few runs of its other groups (split off by a rejection or a lock-out
re-initialisation) are redone one run at a time.  The sensors fired at a step (a
:class:`_Pattern`) are one stacked update per group, as the single-run filter's
:func:`insar_metrology.core.kalman.update_blocks`: the inverse ``L^-1`` of the Cholesky factor
of the stacked ``S`` and the gain ``K`` are one matrix ``[L^-T | K]`` per group, so per run
one product gives the whitened innovation (its squares summed per sensor are the sequential
NIS of each sensor's gate) and the state's correction; a step where a gate rejects redoes only
the rejected runs sensor by sensor (the sequential filter, the lock-out guard between the
sensors).  The filters' states are predicted into the record and updated there in place.  The
NEES likewise: the inverse of the main group's Cholesky factor applied as one product (a block
of steps at its end), the other runs by forward substitution (all steps at the end); the small
factorisations are one LAPACK call per matrix (:func:`_inverse_factors`).

Records.  By default every run's series are recorded, (C, K+1, N, ...) (``x_true``, ``x_filt``,
``P_diag``, ``nees``, ``nis``, ``accepted``).  With ``records=False`` every run's states live
for one block of steps only: at the block's end (its NEES taken) they are reduced into the
metrics' sums (:class:`insar_metrology.core.simulation.MetricSums`, by the blocks of
:func:`metric_blocks`, the ones :func:`insar_metrology.core.simulation.compute_metrics` takes
from full records: the metrics are the same bit for bit) and the kept runs' states copied out;
the variances are recorded for the kept runs only; the NEES, NIS and acceptances (a number per
step and run) in full, cut to the kept runs at the end.  The step-by-step loop (few runs)
records in full and cuts.

Determinism.  A case's result does not depend on which other cases share its batch, bit for
bit: every random number comes from the case's own streams (:func:`insar_metrology.core.truth.stream`
of its seed, drawn in the same order as a case alone: the draws are only split into blocks of
steps), every product is a per-case (or per-group, or per-run) BLAS call of shapes that depend on
the case alone (a stacked matmul calls the BLAS once per case; the blocks of steps whose truth
noise, measurements and NEES are computed together have a length that depends on the runs and
steps only, :func:`_block_steps`), every factorisation is per matrix, every decision (main
group, split, re-initialisation) is taken per case or per run, and the reductions of the
metrics are per case.
Tested: a case in a batch equals the same case alone bit for bit (tests/core/test_batch.py).

Structure.  Cases batch together when :func:`structure_key` agrees: the measurement model
(``linear``), the filter kind (``kf``), the time grid and the sensor rates, the gate switch
and the lock-out settings, the impulse period and the prior switch (:func:`batchable`: no
``exact`` sensors, no EKF, no nonlinear roll mode).  Other scenarios go through
:func:`insar_metrology.core.simulation.simulate` one by one (:func:`batch_groups` sorts them).
"""

from __future__ import annotations

import time
from typing import Callable, Sequence

import numpy as np
import scipy.linalg.lapack

from insar_metrology.core import kalman
from insar_metrology.core.config import ScenarioConfig, sensor_decimation
from insar_metrology.core.driver import SENSOR_ROWS, SENSORS, FilterDriver, variance_ceilings
from insar_metrology.core.estimator import FilterModel
from insar_metrology.core.state import BIAS
from insar_metrology.core.truth import MastTruth, SensorTruth, draw_structural, stream

__all__ = ['batchable', 'structure_key', 'batch_groups', 'case_bytes', 'metric_blocks', 'simulate_cases']

_BLOCK_ROWS = 8192                # steps x runs of one case per block of the loop's vectorised parts (in the cache)
_BLOCK_DOUBLES_PER_ROW = 104      # what a block holds per step and run: noise, truth, its products, measurements, NEES
_NOISE_DOUBLES = 1 << 18          # normals drawn at a time (all cases) by the step-by-step loop: 2 MB, reused
_FEW_RUNS = 8                     # below this many runs per case, NEES by substitution
_POTRF, _TRTRI = scipy.linalg.lapack.dpotrf, scipy.linalg.lapack.dtrtri
_ONES: dict[int, np.ndarray] = {}
_EYE = np.eye(16)
_EYE.flags.writeable = False


def batchable(cfg: ScenarioConfig) -> bool:
    """Whether :func:`simulate_cases` runs this scenario: linear sensors, ``kf``, linear roll mode."""
    return (cfg.simulation.measurement_model == 'linear' and cfg.filter.kind == 'kf'
            and not cfg.mast.nonlinear_roll_mode)


def structure_key(cfg: ScenarioConfig, duration_s: float | None = None) -> tuple:
    """
    What must agree for scenarios to share one batched call: everything but the floats a
    dispersion changes (model parameters, sigmas, geometry, gate probability, ceilings).
    """
    sim, f = cfg.simulation, cfg.filter
    duration = sim.duration_s if duration_s is None else float(duration_s)
    every = sensor_decimation(cfg)
    p = cfg.mast.impulse_period_s
    impulse = int(round(p / sim.dt_s)) if p > 0 else 0
    return (batchable(cfg), sim.measurement_model, f.kind, sim.dt_s, int(round(duration / sim.dt_s)),
            tuple(every[s] for s in SENSORS), f.gate_enabled, f.lockout_count, f.lockout_action,
            f.lockout_widen, impulse, cfg.initial.truth_from_prior, cfg.mast.noise_spec,
            cfg.mast.nonlinear_roll_mode)


def case_bytes(runs: int, steps: int, keep_runs: int = 10, predictions: bool = True, records: bool = True) -> int:
    """
    The memory one case of :func:`simulate_cases` holds [bytes]: its per-step records (every
    run's states and variances, or with ``records=False`` the kept runs' and a block of steps of
    every run's states) and bound.
    """
    n_keep = min(keep_runs, runs)
    B = _block_steps(runs, max(1, steps))
    full = records or B == 1                          # (few runs: full records, cut at the end)
    per_step = ((runs if full else n_keep) * 3 * 16 * 8 + runs * (2 * 8 + 8 + 2)
                + n_keep * (16 * 16 + (16 * 16 + 16) * predictions) * 8 + 16 * 16 * 8)
    block = B * runs * _BLOCK_DOUBLES_PER_ROW * 8                                     # the loop's block arrays
    window = 0 if full else B * runs * 2 * 16 * 8                                    # the states' block
    return (steps + 1) * per_step + block + window


def batch_groups(cfgs: Sequence[ScenarioConfig], duration_s: float | None = None) -> list[list[int]]:
    """
    The indices of ``cfgs`` in groups that :func:`simulate_cases` can run together (first
    appearance order); a scenario that is not :func:`batchable` is a group of its own.
    """
    groups: dict[tuple, list[int]] = {}
    out: list[list[int]] = []
    for i, cfg in enumerate(cfgs):
        if not batchable(cfg):
            out.append([i])
            continue
        key = structure_key(cfg, duration_s)
        if key not in groups:
            groups[key] = []
            out.append(groups[key])
        groups[key].append(i)
    return out


class _Cases:
    """The per-case models of a batch, stacked over the case axis (the first)."""

    def __init__(self, cfgs: Sequence[ScenarioConfig], seeds: Sequence[int], runs: int) -> None:
        from insar_metrology.core.simulation import TruthModel
        self.cfgs, self.seeds, self.N = list(cfgs), [int(s) for s in seeds], int(runs)
        self.fm = [FilterModel.from_config(c) for c in self.cfgs]
        self.truth_model = [TruthModel.from_config(c, fm) for c, fm in zip(self.cfgs, self.fm)]
        self.structural = [draw_structural(c, fm.geom, stream(s, 'structural'), self.N)
                           for c, fm, s in zip(self.cfgs, self.fm, self.seeds)]
        mast = self.mast_truth = [MastTruth(c, tm.mast) for c, tm in zip(self.cfgs, self.truth_model)]
        sens = [SensorTruth(c, st) for c, st in zip(self.cfgs, self.structural)]
        stack = lambda seq: np.ascontiguousarray(np.stack(list(seq)))  # noqa: E731
        self.truth_PhiT, self.truth_GT = stack(m.PhiT for m in mast), stack(m.GT for m in mast)
        self.truth_Q = stack(m.Q for m in mast)
        # a diagonal noise factor (independent noises: the usual): its diagonal, elementwise (the
        # same values as the product, whose other terms are zeros)
        diagonal = all(np.count_nonzero(g - np.diag(np.diag(g))) == 0 for g in self.truth_GT)
        self.truth_g = (np.ascontiguousarray(np.diagonal(self.truth_GT, axis1=1, axis2=2)[:, None, :])
                        if diagonal else None)
        self.du = stack(np.broadcast_to(m.du, (16,)) for m in mast)[:, None, :]
        self.impulse_every = mast[0].impulse_every
        self.TT = stack(fm.mast.T.T for fm in self.fm)                       # (C, 16, 6)
        self.s6 = stack(st.s6 for st in self.structural)                     # (C, N, 6)
        self.offset = np.zeros((len(self.cfgs), self.N, 16))
        self.offset[:, :, BIAS] = self.s6
        self.P0 = stack(fm.P0 for fm in self.fm)
        self.ceiling = stack(variance_ceilings(c, fm.P0) for c, fm in zip(self.cfgs, self.fm))
        self.drivers = [FilterDriver(fm, runs=1) for fm in self.fm]
        sigma = {'camera': [c.camera.centroid_sigma_m for c in self.cfgs], 'laser': [c.laser.sigma_m for c in self.cfgs]}
        self.sensor = {}
        for s in SENSORS:
            rows = SENSOR_ROWS[s]
            self.sensor[s] = {
                'z0_truth': stack(st.model.z0[rows] for st in sens)[:, None, :],
                'GSiT': stack(st.GSi[rows].T for st in sens),                   # (C, 6, m)
                'sigma': np.array(sigma[s])[:, None, None],
                'z0': stack(fm.meas.z0[rows] for fm in self.fm)[:, None, :],
                'H': stack(fm.meas.H0[rows] for fm in self.fm),                  # (C, m, 16)
                'HT': stack(fm.meas.H0[rows].T for fm in self.fm),
                'R': stack(fm.R[rows, rows] for fm in self.fm),
                'threshold': np.array([np.inf if fm.gate is None else fm.gate.threshold(rows.stop - rows.start)
                                       for fm in self.fm])}
            self.sensor[s]['base'] = np.repeat(self.sensor[s]['threshold'], self.N)
            m = self.sensor[s]
            m['TG'] = np.ascontiguousarray(self.TT @ m['GSiT'])                  # (C, 16, m): the truth's z - h(0)
            m['zc'] = m['z0_truth'] - self.s6 @ m['GSiT']                        # (C, N, m): h(0) less the structural
        self._trans: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._patterns: dict[tuple, _Pattern] = {}
        self.dt0 = self.cfgs[0].simulation.dt_s

    def pattern(self, sensors: tuple[str, ...]) -> '_Pattern':
        """The stacked model of the sensors that fire together (cached)."""
        hit = self._patterns.get(sensors)
        if hit is None:
            hit = self._patterns[sensors] = _Pattern(self, sensors)
        return hit

    def transition(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        The filters' ``(Phi, Q, Phi^T)`` over ``dt``, stacked (each case's driver, cached).  A
        ``dt`` within 1e-9 steps of a whole number of steps is that number of steps (the grid's
        ``t_k - t_j`` differ from ``(k - j) dt`` in their last bits only).
        """
        n = round(dt / self.dt0)
        if n >= 1 and abs(dt - n * self.dt0) <= 1e-9 * self.dt0:
            dt = n * self.dt0
        hit = self._trans.get(dt)
        if hit is None:
            parts = [d._propagator(dt) for d in self.drivers]
            hit = tuple(np.ascontiguousarray(np.stack([p[j] for p in parts])) for j in range(3))
            self._trans[dt] = hit
        return hit


class _Pattern:
    """
    The sensors that fire at one step, their rows stacked (the sensors' order): per case ``H``
    (C, m, 16), ``H^T``, ``R`` (C, m, m, block diagonal), the truth's map ``TG`` (C, 16, m) and
    offsets ``zc`` (C, N, m) (``z = X TG + zc + sigma U``), the filter's ``z0``, each sensor's
    columns and the (m, sensors) 0/1 matrix that sums each sensor's squared whitened innovations.
    ``joint``: whether ``R`` has no cross-sensor terms (the stacked update is the sequential one).
    """

    def __init__(self, cases: '_Cases', sensors: tuple[str, ...]) -> None:
        m = [cases.sensor[s] for s in sensors]
        self.sensors = sensors
        self.widths = tuple(x['H'].shape[1] for x in m)
        ends = np.cumsum(self.widths)
        self.cols = [slice(int(e - w), int(e)) for e, w in zip(ends, self.widths)]
        self.m = int(ends[-1])
        cat = lambda key, axis: np.ascontiguousarray(np.concatenate([x[key] for x in m], axis=axis))  # noqa: E731
        self.H, self.HT, self.TG, self.zc, self.z0 = cat('H', 1), cat('HT', 2), cat('TG', 2), cat('zc', 2), cat('z0', 2)
        idx = np.concatenate([np.arange(16)[SENSOR_ROWS[s]] for s in sensors])
        self.R = np.stack([fm.R[np.ix_(idx, idx)] for fm in cases.fm])
        blocks = np.zeros(self.R.shape[1:], dtype=bool)
        for c in self.cols:
            blocks[c, c] = True
        self.joint = len(sensors) == 1 or not np.any(self.R[:, ~blocks])
        self.sums = np.ascontiguousarray(kalman._block_sums(self.widths).T)      # (m, sensors)
        self.threshold = np.stack([m_['threshold'] for m_ in m], axis=-1)[:, None, :]   # (C, 1, sensors): the gates
        self.single = [cases.pattern((s,)) for s in sensors] if len(sensors) > 1 else [self]


def _inverse_factors(S: np.ndarray) -> np.ndarray:
    """
    ``L^-T`` (upper triangular, C order) of the Cholesky factors ``L L^T = S`` of a stack
    (..., m, m) (``S``'s lower triangle read), one LAPACK ``potrf`` and ``trtri`` per matrix:
    for these small matrices a third of numpy's batched ``inv(cholesky(S))``.
    :raises np.linalg.LinAlgError: a matrix not positive definite.
    """
    m = S.shape[-1]
    flat = S.reshape(-1, m, m)
    out = np.empty(flat.shape)
    for i, a in enumerate(flat):
        U, info = _POTRF(a.T, lower=0, clean=1)         # U = L^T (a.T: the same memory, F order)
        if info == 0:
            U, info = _TRTRI(U, lower=0)
        if info != 0:
            raise np.linalg.LinAlgError('a covariance of the batch is not positive definite')
        out[i] = U
    return out.reshape(S.shape)


def _gain(P: np.ndarray, H: np.ndarray, HT: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    ``(A, HP, Kt)`` of a stack of covariances ``P`` (..., 16, 16) and rows ``H`` (..., m, 16):
    ``A = [L^-T | K]`` (..., m, m + 16) with ``L`` the Cholesky factor of ``S = H P H^T + R``
    and ``K^T = S^-1 H P`` (so ``nu A = [L^-1 nu; K nu]``: the whitened innovation, whose squares
    summed per sensor are the sequential NIS, and the state's correction), ``HP``, ``K^T``.
    """
    HP = H @ P
    S = HP @ HT
    S += R
    LiT = _inverse_factors(S)
    Kt = LiT @ (np.swapaxes(LiT, -1, -2) @ HP)
    return np.concatenate([LiT, Kt], axis=-1), HP, Kt


def _joseph(P: np.ndarray, Kt: np.ndarray, H: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The Joseph-form posterior ``(I - K H) P (I - K H)^T + K R K^T``, symmetrised, of a stack."""
    K = np.swapaxes(Kt, -1, -2)
    I_KH = _EYE - K @ H
    return _sym(I_KH @ P @ np.swapaxes(I_KH, -1, -2) + (K @ R) @ Kt)


class _Groups:
    """
    The filters of all runs: states ``X`` (C, N, 16), covariance groups ``Pg`` (G, 16, 16) with
    their cases ``gcase`` (G,), the group of each run ``gid`` (C*N,), and the lock-out guard.
    """

    def __init__(self, cases: _Cases) -> None:
        self.cases = cases
        C, N = len(cases.cfgs), cases.N
        self.C, self.N = C, N
        self.X = np.zeros((C, N, 16))
        self.Pg = cases.P0.copy()
        self.gcase = np.arange(C)
        self.gid = np.repeat(np.arange(C), N)
        self.run_case = self.gid.copy()
        fm = cases.fm[0]
        self.gated = fm.gate is not None
        self.guard = kalman.LockoutGuard(fm.lockout_count, fm.lockout_action, fm.lockout_widen, runs=C * N)
        self.t = 0.0
        self._models: dict = {}            # per-group gathers of the case models, per pattern / dt
        self._work: dict = {}              # per-run work arrays, per pattern (reused)
        self._regroup()

    def _regroup(self) -> None:
        """The main group of each case (its largest, the first of equals) and the other runs."""
        G = self.Pg.shape[0]
        counts = np.bincount(self.gid, minlength=G)
        order = np.lexsort((np.arange(G), -counts, self.gcase))
        first = np.ones(G, dtype=bool)
        first[1:] = self.gcase[order][1:] != self.gcase[order][:-1]
        self.main = order[first]                                   # (C,) in case order
        self.minority = np.flatnonzero(self.gid != self.main[self.run_case])
        self.minor_case, self.minor_run = np.divmod(self.minority, self.N)
        self.minor_gid = self.gid[self.minority]

    def apply(self, A: np.ndarray, V: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``V[c, i] @ A[group of run (c, i)]`` for every run: A (G, p, q), V (C, N, p) -> (C, N, q)."""
        out = np.matmul(V, A[self.main], out=out)
        if self.minority.size:
            rows = V[self.minor_case, self.minor_run]
            out[self.minor_case, self.minor_run] = np.matmul(rows[:, None, :], A[self.minor_gid])[:, 0, :]
        return out

    def predicted(self, t: float, out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(X, Pg)`` predicted to ``t`` (under the ceilings; X into ``out`` if given), the filters unchanged."""
        dt = float(t) - self.t
        if dt == 0.0:
            if out is None:
                return self.X, self.Pg
            out[...] = self.X
            return out, self.Pg
        Phi, Q, PhiT = self.cases.transition(dt)
        X = np.matmul(self.X, PhiT, out=out)
        hit = self._models.get(dt)
        if hit is None:
            g = self.gcase
            hit = self._models[dt] = (Phi[g], Q[g], PhiT[g], self.cases.ceiling[g])
        Phi, Q, PhiT, ceiling = hit
        Pg = _sym(Phi @ self.Pg @ PhiT + Q)
        Pg, _ = kalman.cap_variances(Pg, ceiling)
        return X, Pg

    def predict_to(self, t: float, out: np.ndarray | None = None) -> None:
        """Propagate every filter to ``t`` [s] (the states into ``out``, if given: they stay there)."""
        self.X, self.Pg = self.predicted(t, out)
        self.t = float(t)

    def _gathered(self, pat: _Pattern) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The pattern's ``H``, ``H^T`` and ``R`` of each group (cached until the groups change)."""
        hit = self._models.get(pat.sensors)
        if hit is None:
            g = self.gcase
            hit = self._models[pat.sensors] = (pat.H[g], pat.HT[g], pat.R[g])
        return hit

    def _buffers(self, pat: _Pattern) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The pattern's per-run work arrays (reused): innovations (C, N, m), ``nu A`` (C, N, m + 16), squares."""
        hit = self._work.get(pat.sensors)
        if hit is None:
            C, N, m = self.C, self.N, pat.m
            hit = self._work[pat.sensors] = (np.empty((C, N, m)), np.empty((C, N, m + 16)), np.empty((C, N, m)))
        return hit

    def _thresholds(self, sensor: str) -> np.ndarray:
        """The sensor's gate thresholds of every run (C, N) (the lock-out guard's widening in)."""
        return np.reshape(self.guard.thresholds(sensor, self.cases.sensor[sensor]['base']), (self.C, self.N))

    def update_set(self, pat: _Pattern, dz: np.ndarray, nis_out: np.ndarray) -> dict | None:
        """
        The gated updates of every run by the pattern's sensors, one after the other (the
        sequential filter), from ``dz = z - h(0)`` (C, N, m) (the raw measurements less the
        filter's ``z0``): the states in place, the groups replaced, the NIS summed over the
        sensors into ``nis_out`` (C, N).  :return: None if every update was accepted, else the
        accepted runs (C, N) of each sensor.

        One stacked update per group: ``S``'s Cholesky factor ``L`` holds the sequential NIS of
        each sensor (the squares of ``L^-1 nu`` summed over its rows, as
        :func:`kalman.update_blocks`), and when every sensor's gate passes the stacked update is
        the sequential one; the runs where a gate rejects are redone sensor by sensor
        (:meth:`_redo`), with the lock-out guard between the sensors.
        """
        if not pat.joint:                                 # (cross-sensor R: one sensor at a time)
            nis_out[...] = 0.0
            acc, tmp = {}, np.empty(nis_out.shape)
            for single, cols in zip(pat.single, pat.cols):
                a = self.update_set(single, np.ascontiguousarray(dz[..., cols]), tmp)
                nis_out += tmp
                acc[single.sensors[0]] = np.ones(nis_out.shape, dtype=bool) if a is None else a[single.sensors[0]]
            return None if all(a.all() for a in acc.values()) else acc
        m = pat.m
        H, HT, R = self._gathered(pat)
        A, _, Kt = _gain(self.Pg, H, HT, R)
        nu, Y, sq = self._buffers(pat)
        np.subtract(dz, np.matmul(self.X, pat.HT, out=nu), out=nu)    # nu = z - h(0) - H x
        Y = self.apply(A, nu, out=Y)                                   # [L^-1 nu; K nu] per run
        nis = np.matmul(np.square(Y[..., :m], out=sq), pat.sums)       # (C, N, sensors): the sequential NIS
        if len(pat.sensors) == 1:
            nis_out[...] = nis[..., 0]
        else:
            np.add(nis[..., 0], nis[..., 1], out=nis_out)
            for j in range(2, len(pat.sensors)):
                nis_out += nis[..., j]
        bad = None
        if self.gated:
            if self.guard.idle or self.guard.action != 'widen':      # (the base thresholds: one comparison)
                ok = nis <= pat.threshold
                if not ok.all():
                    bad = ~ok.all(axis=-1)
            else:
                for j, s in enumerate(pat.sensors):
                    over = ~(nis[..., j] <= self._thresholds(s))
                    if np.count_nonzero(over):
                        bad = over if bad is None else bad | over
        if bad is None:
            self.X += Y[..., m:]
            self.Pg = _joseph(self.Pg, Kt, H, R)
            if self.gated and not self.guard.idle:
                for s in pat.sensors:
                    self.guard.record_runs(s, True)
            return None
        return self._redo(pat, dz, nu, Y, nis, bad, _joseph(self.Pg, Kt, H, R), nis_out)

    def _redo(self, pat: _Pattern, dz: np.ndarray, nu: np.ndarray, Y: np.ndarray, nis: np.ndarray,
              bad: np.ndarray, P_all: np.ndarray, nis_out: np.ndarray) -> dict:
        """
        :meth:`update_set` when a gate rejects: the runs where every gate passed take the stacked
        update (``P_all`` of their group), the others (``bad`` (C, N)) go sensor by sensor, each
        on its own copy of its covariance (the first sensor's NIS is the stacked one's), the
        lock-out guard recording each sensor before the next (a re-initialisation to ``P0``
        between them); the runs redone form new groups by their group and outcomes.
        """
        m, C, N, n = pat.m, self.C, self.N, len(pat.sensors)
        bad0 = ~(nis[..., 0] <= self._thresholds(pat.sensors[0]))       # (the first sensor's gate)
        rc, rr = np.nonzero(bad)
        rep = rc * N + rr
        g_rep, case = self.gid[rep], self.run_case[rep]
        Xr = self.X[rc, rr]                                        # (the priors of the runs redone)
        self.X += Y[..., m:]
        Pr = self.Pg[g_rep]
        code = np.zeros(rep.size, dtype=np.int64)
        nis_r = np.zeros(rep.size)
        accepted = {}
        for j, (s, cols, single) in enumerate(zip(pat.sensors, pat.cols, pat.single)):
            Hj, HTj, Rj = single.H[case], single.HT[case], single.R[case]
            mj = Hj.shape[1]
            if j == 0:                                             # (the stacked update's innovation, NIS, gate)
                nu_j, n_j, ok = nu[rc, rr, cols], nis[rc, rr, 0], ~bad0[rc, rr]
                if ok.any():
                    _, _, Ktj = _gain(Pr[ok], Hj[ok], HTj[ok], Rj[ok])
                    Xr[ok] += np.matmul(nu_j[ok][:, None, :], Ktj)[:, 0, :]
                    Pr[ok] = _joseph(Pr[ok], Ktj, Hj[ok], Rj[ok])
            else:                                                  # (after the sensors before it)
                nu_j = dz[rc, rr, cols] - np.matmul(Xr[:, None, :], HTj)[:, 0, :]
                Aj, _, Ktj = _gain(Pr, Hj, HTj, Rj)
                w = np.matmul(nu_j[:, None, :], Aj)[:, 0, :]
                n_j = np.square(w[:, :mj]) @ single.sums[:, 0]
                ok = n_j <= self._thresholds(s)[rc, rr]
                if ok.any():
                    Xr[ok] += w[ok, mj:]
                    Pr[ok] = _joseph(Pr[ok], Ktj[ok], Hj[ok], Rj[ok])
            nis_r += n_j
            code += ok << j
            full = np.ones((C, N), dtype=bool)
            full[rc, rr] = ok
            accepted[s] = full
            due = self.guard.record_runs(s, full.reshape(-1))
            if due is not None:                                    # (only runs redone: rejected ones)
                d = due[rep]
                Pr[d] = self.cases.P0[case[d]]
                code += d << (n + j)
        self.X[rc, rr] = Xr
        nis_out[rc, rr] = nis_r
        G = self.Pg.shape[0]
        new: dict[tuple, int] = {}                                 # (group, outcomes) -> new group: the first run's
        for i, kv in enumerate(zip(g_rep.tolist(), code.tolist())):
            new.setdefault(kv, i)
        first = np.fromiter(new.values(), dtype=np.intp, count=len(new))
        index = {kv: G + n_ for n_, kv in enumerate(new)}
        key = self.gid.copy()
        key[rep] = [index[kv] for kv in zip(g_rep.tolist(), code.tolist())]
        self._new_groups(key, np.concatenate([P_all, Pr[first]]), np.concatenate([self.gcase, case[first]]))
        return accepted

    def _new_groups(self, key: np.ndarray, Pg: np.ndarray, gcase: np.ndarray) -> None:
        """The groups ``Pg[key]`` of the runs (``key`` (C*N,) into ``Pg``), the unused dropped (order kept)."""
        used = np.bincount(key, minlength=Pg.shape[0]) > 0
        rank = np.cumsum(used) - 1
        self.gid = rank[key]
        self.Pg, self.gcase = Pg[used], gcase[used]
        self._models.clear()
        self._regroup()


def _sym(P: np.ndarray) -> np.ndarray:
    """``0.5 (P + P^T)`` of a stack, as :func:`kalman.symmetrise` computes it (in place on the sum)."""
    out = P + np.swapaxes(P, -1, -2)
    out *= 0.5
    return out


def _ones(n: int) -> np.ndarray:
    """``n`` ones (cached)."""
    ones = _ONES.get(n)
    if ones is None:
        ones = _ONES[n] = np.ones(n)
    return ones


def _sum_last(A: np.ndarray) -> np.ndarray:
    """``A.sum(axis=-1)`` of a (C, N, m) array as one matrix-vector product per case (BLAS; fast)."""
    return A @ _ones(A.shape[-1])


def _forward(L: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``L^-1 b`` for lower-triangular ``L`` (..., n, n) and ``B`` (..., n), column by column, elementwise."""
    W = B.copy()
    n = B.shape[-1]
    for j in range(n):
        W[..., j] /= L[..., j, j]
        if j + 1 < n:
            W[..., j + 1:] -= W[..., j, None] * L[..., j + 1:, j]
    return W


class _Record:
    """
    What the batch records per step, per case first: (C, K+1, ...).  ``window`` (``records=False``,
    the blocks' loop): the states of all runs (``x_true``, ``x_filt``) for one block of steps
    only (step ``k`` at ``k - base``), reduced at each :meth:`flush` into each case's
    :class:`insar_metrology.core.simulation.MetricSums` and the kept runs' states (``keep``);
    ``P_diag`` of the kept runs only; the NEES, NIS and acceptances (a number per step and run) in full.
    """

    def __init__(self, C: int, K1: int, N: int, n_keep: int, every: dict, n_pred: int,
                 window: int = 0, sums: list | None = None) -> None:
        n = 16
        self.base = 0                                 # the step at index 0 of the per-run series
        W = window or K1
        R = n_keep if window else N                   # the runs of P_diag
        # (the big records are written in full by the loops: np.empty, no zeroing pass)
        self.x_true = np.empty((C, W, N, n))
        self.x_filt = np.empty((C, W, N, n))
        self.x_filt[:, 0] = 0.0                       # (X0 = 0; the later steps: the filters' states)
        self.P_diag = np.empty((C, K1, R, n))
        self.nees = np.empty((C, K1, N))
        self.nis = np.empty((C, K1, N))
        self.nis_dof = np.empty((C, K1, N), dtype=int)
        self.kept_P = np.zeros((C, K1, n_keep, n, n))
        self.kept_x_pred = np.zeros((C, K1, n_pred, n))
        self.kept_P_pred = np.zeros((C, K1, n_pred, n, n))
        self.accepted = {s: np.ones((C, K1, N), dtype=bool) for s in SENSORS}
        width = {s: SENSOR_ROWS[s].stop - SENSOR_ROWS[s].start for s in SENSORS}
        self.fired = {s: np.zeros(K1, dtype=bool) for s in SENSORS}
        for s in SENSORS:
            self.fired[s][1:] = np.arange(1, K1) % every[s] == 0
        # the degrees of freedom of each step's updates (every fired sensor's, accepted or not)
        dof = self.dof = sum(self.fired[s] * width[s] for s in SENSORS)
        self.nis_dof[...] = dof[None, :, None]
        self.nis[:, dof == 0] = 0.0                   # (the steps with updates: written by them)
        self.z_run0 = {s: np.full((C, K1, width[s]), np.nan) for s in SENSORS}
        self.n_keep, self.n_pred = n_keep, n_pred
        self.window, self.sums = window, sums
        if window:                                    # the kept runs' series, all steps
            self.keep = {'x_true': np.empty((C, K1, n_keep, n)), 'x_filt': np.empty((C, K1, n_keep, n))}
        # the runs outside the main groups, per step of the block: (k, c, r, P)
        self._minor: list = []
        self._main: list = []                 # the main groups of the steps not flushed yet
        self._first = 0
        self._e = self._w = None              # the NEES's work arrays (allocated once)

    def patterns(self, cases: _Cases) -> list:
        """The :class:`_Pattern` of the sensors fired at each step (None: none fired)."""
        on = {s: self.fired[s].tolist() for s in SENSORS}
        keys = [tuple(s for s in SENSORS if on[s][k]) for k in range(self.dof.size)]
        return [cases.pattern(key) if key else None for key in keys]

    def filter_state(self, k: int, grp: _Groups, Pg: np.ndarray) -> None:
        """
        Step ``k``'s variances and kept covariances (its estimate is in ``x_filt`` already);
        its NEES waits for :meth:`flush` (the main groups', by blocks of steps; the other runs',
        by substitution, :meth:`_minor_nees`).
        """
        C, N = grp.C, grp.N
        diag = np.diagonal(Pg, axis1=1, axis2=2)
        Pm = Pg[grp.main]
        kept = grp.gid.reshape(C, N)[:, :self.n_keep]
        if self.window:                                           # (the kept runs' variances only)
            self.P_diag[:, k] = diag[kept]
        else:
            self.P_diag[:, k] = diag[grp.main][:, None, :]        # the main groups, then the others
            if grp.minority.size:
                self.P_diag[grp.minor_case, k, grp.minor_run] = diag[grp.minor_gid]
        if grp.minority.size:
            self._minor.append((np.full(grp.minor_run.size, k), grp.minor_case, grp.minor_run, Pg[grp.minor_gid]))
        self.kept_P[:, k] = Pg[kept]
        if not self._main:
            self._first = k
        self._main.append(Pm)

    def flush(self, grp: _Groups) -> None:
        """
        The NEES of the steps recorded since the last flush (:meth:`filter_state`), all at once:
        the main groups' Cholesky factors inverted, each applied to all the runs of its case and
        step as one (N, 16) @ (16, 16) product (the other runs' are redone by :meth:`_minor_nees`).
        With ``window``: the block's states into the sums and the kept runs' states
        (:meth:`_reduce`), the block's arrays then free for the next block.
        """
        steps, self._main = self._main, []
        if not steps:
            return
        C, N, b, k0 = steps[0].shape[0], self.nees.shape[2], len(steps), self._first
        if self._e is None or self._e.shape[1] < b:
            self._e, self._w = np.empty((C, b, N, 16)), np.empty((C, b, N, 16))
        LiT = _inverse_factors(np.stack(steps, axis=1))                         # (C, b, 16, 16)
        blk = slice(k0 - self.base, k0 - self.base + b)
        e = np.subtract(self.x_true[:, blk], self.x_filt[:, blk], out=self._e[:, :b])   # (C, b, N, 16)
        w = np.matmul(e, LiT, out=self._w[:, :b])
        np.matmul(np.square(w, out=w), _ones(16), out=self.nees[:, k0:k0 + b])
        self._minor_nees()
        if self.window:
            self._reduce(k0, b)
            if np.may_share_memory(grp.X, self.x_filt):          # (the filters' states outlive the block)
                grp.X = grp.X.copy()
            self.base = k0 + b

    def _reduce(self, k0: int, b: int) -> None:
        """The block of steps ``k0 .. k0 + b - 1`` (at index 0 of the states) into the sums and the kept runs'."""
        for name, arr in self.keep.items():
            arr[:, k0:k0 + b] = getattr(self, name)[:, :b, :self.n_keep]
        j = max(0, 1 - k0)                                        # (the sums start at step 1)
        if j < b:
            for c, sums in enumerate(self.sums):
                sums.add(k0 + j, self.x_true[c, j:b], self.x_filt[c, j:b])

    def _minor_nees(self) -> None:
        """
        The NEES of the block's runs outside their case's main group (:meth:`filter_state`), by
        substitution (their steps' states still in the block's arrays).
        """
        if not self._minor:
            return
        k, c, r, P = (np.concatenate(a) for a in zip(*self._minor))
        self._minor = []
        e = self.x_true[c, k - self.base, r] - self.x_filt[c, k - self.base, r]
        w = _forward(np.linalg.cholesky(P), e)
        self.nees[c, k, r] = np.square(w, out=w).sum(axis=-1)

    def step_state(self, k: int, grp: _Groups, Pg: np.ndarray) -> None:
        """Step ``k``'s variances, kept covariances and NEES at once (:func:`_run_steps`; its estimate recorded)."""
        C, N = grp.C, grp.N
        diag = np.diagonal(Pg, axis1=1, axis2=2)
        self.P_diag[:, k] = diag[grp.main][:, None, :]            # the main groups, then the others
        if grp.minority.size:
            self.P_diag[grp.minor_case, k, grp.minor_run] = diag[grp.minor_gid]
        self.kept_P[:, k] = Pg[grp.gid.reshape(C, N)[:, :self.n_keep]]
        L = np.linalg.cholesky(Pg)
        e = self.x_true[:, k] - self.x_filt[:, k]
        if N >= _FEW_RUNS:                     # the main groups: one inverse each, products per run
            w = e @ np.swapaxes(np.linalg.inv(L[grp.main]), -1, -2)
            if grp.minority.size:              # the others: substitution, run by run (no inverses)
                w[grp.minor_case, grp.minor_run] = _forward(L[grp.minor_gid], e[grp.minor_case, grp.minor_run])
        else:                                  # elementwise substitution (inverses cost more)
            w = _forward(L[grp.gid].reshape(C, N, 16, 16), e)
        self.nees[:, k] = _sum_last(w * w)

class _Noise:
    """The cases' random streams, drawn block by block of steps in the order a case alone draws them."""

    def __init__(self, cases: _Cases, block: int, fired: dict) -> None:
        self.rng = {name: [stream(s, name) for s in cases.seeds] for name in ('truth', 'camera', 'laser')}
        C, N = len(cases.seeds), cases.N
        self.fired = fired
        self.sigma = {s: cases.sensor[s]['sigma'][:, None] for s in SENSORS}     # (C, 1, 1, 1)
        # the block's arrays, allocated once and refilled (fresh ones cost their page faults)
        self.truth = np.empty((C, block, N, 16))
        self.sensor_buf = {s: np.empty((C, int(np.count_nonzero(fired[s][1:1 + block])), N, w))
                           for s, w in (('camera', 6), ('laser', 3))}

    def initial(self, cases: _Cases) -> np.ndarray:
        """Initial truth states (C, N, 16) (:meth:`MastTruth.initial` of each case)."""
        out = []
        for c, mast in enumerate(cases.mast_truth):
            out.append(mast.initial(self.rng['truth'][c], cases.N, cases.P0[c]))
        return np.stack(out)

    def draw(self, k: int, stop: int) -> tuple[np.ndarray, dict]:
        """
        Steps ``k .. stop - 1``: the truth's normals (C, b, N, 16) and, per sensor, its steps
        there and its noise ``sigma U`` (C, steps, N, m) (views of the reused block arrays).
        """
        truth = self.truth[:, :stop - k]
        for c, g in enumerate(self.rng['truth']):
            g.standard_normal(out=truth[c])
        sensors = {}
        for s in SENSORS:
            steps = np.flatnonzero(self.fired[s][k:stop])
            buf = self.sensor_buf[s]
            if buf.shape[1] < steps.size:                         # (a decimation that is not periodic)
                buf = self.sensor_buf[s] = np.empty((buf.shape[0], steps.size) + buf.shape[2:])
            arr = buf[:, :steps.size]
            for c, g in enumerate(self.rng[s]):
                g.standard_normal(out=arr[c])
            np.multiply(arr, self.sigma[s], out=arr)              # sigma U, as the sensor adds it
            sensors[s] = (steps, arr)
        return truth, sensors


def _predict_only(rec: '_Record', grp: '_Groups', t: float, k: int, n_keep: int, C: int, N: int) -> np.ndarray:
    """
    A step with no measurement fired: the groups' prediction to ``t`` (not stored in the groups),
    its states into the record's step ``k``, the kept runs' prediction recorded at step ``k``;
    :return: the covariances ``Pg`` for the step's record (both loops: blocks and step by step).
    """
    X, Pg = grp.predicted(t, rec.x_filt[:, k - rec.base])
    if n_keep:
        rec.kept_x_pred[:, k] = X[:, :n_keep]
        rec.kept_P_pred[:, k] = Pg[grp.gid.reshape(C, N)[:, :n_keep]]
    return Pg


def _update_step(rec: '_Record', grp: '_Groups', pat: _Pattern, t: float, k: int, dz: np.ndarray,
                 n_keep: int, C: int, N: int) -> None:
    """
    A step with the pattern's sensors fired: the prediction into the record's step ``k`` (the
    kept runs' recorded), the gated updates there in place, the NIS and the rejections recorded.
    """
    j = k - rec.base
    grp.predict_to(t, rec.x_filt[:, j])
    if n_keep:
        rec.kept_x_pred[:, k] = grp.X[:, :n_keep]
        rec.kept_P_pred[:, k] = grp.Pg[grp.gid.reshape(C, N)[:, :n_keep]]
    acc = grp.update_set(pat, dz, rec.nis[:, k])
    if acc is not None:
        for s, ok in acc.items():
            rec.accepted[s][:, k] = ok


def _start(cases: _Cases, rec: '_Record', block: int) -> tuple:
    """
    What both loops start with: the noise drawn ``block`` steps at a time, the initial true state
    (recorded), the covariance groups at ``P0`` and the kept runs' first predicted covariance;
    ``(noise, Xt, groups, n_keep)``.
    """
    C, N = len(cases.cfgs), cases.N
    noise = _Noise(cases, block, rec.fired)
    Xt = noise.initial(cases)
    rec.x_true[:, 0] = Xt - cases.offset
    grp = _Groups(cases)
    n_keep = rec.n_pred                              # (the predictions kept: 0 without them)
    rec.kept_P_pred[:, 0] = grp.Pg[grp.gid.reshape(C, N)[:, :n_keep]]
    return noise, Xt, grp, n_keep


def _block_steps(N: int, K: int) -> int:
    """
    Steps per block of the loop's vectorised parts: at most ``_BLOCK_ROWS`` rows (steps x runs)
    and an eighth of the steps (the block's arrays stay a fraction of the records, and in the
    cache), a function of the runs and steps only, so a case's products have the same shapes
    alone and in any batch; 1 (the step-by-step loop) below ``_FEW_RUNS`` runs.
    """
    if N < _FEW_RUNS:                  # (few runs: step by step is faster, :func:`_run_steps`)
        return 1
    return max(1, min(-(-K // 8), _BLOCK_ROWS // N))


def metric_blocks(N: int, K: int) -> list[tuple[int, int]]:
    """
    The blocks of steps ``[k, k1)`` over steps 1 .. K whose metric sums
    (:class:`insar_metrology.core.simulation.MetricSums`) are taken together: the loop's blocks
    (:func:`_block_steps`), one block of all steps for the step-by-step loop; the runs and
    steps only, so the sums from the full records and from the loop's blocks are the same.
    """
    B = _block_steps(N, max(1, K))
    if B == 1:
        return [(1, K + 1)] if K >= 1 else []
    return [(k, min(K + 1, k + B)) for k in range(1, K + 1, B)]


def _measure(pat: _Pattern, X: np.ndarray, noise: dict, rec: '_Record', steps: np.ndarray) -> np.ndarray:
    """
    The pattern's measurements at ``steps`` from the true states ``X`` (C, n, N, 16), less the
    filter's ``h(0)`` (C, n, N, m): ``X TG + zc + sigma U`` (each sensor's noise ``noise[s]``
    (C, n, N, m_s)), run 0's raw ``z`` recorded.
    """
    C, n, N = X.shape[:3]
    z = np.matmul(X.reshape(C, n * N, 16), pat.TG).reshape(C, n, N, pat.m)
    z += pat.zc[:, None]
    for s, cols in zip(pat.sensors, pat.cols):
        z[..., cols] += noise[s]
        rec.z_run0[s][:, steps] = z[:, :, 0, cols]
    z -= pat.z0[:, None]                     # (the filter's innovation starts from z - h(0))
    return z


def _run_loop(cases: _Cases, rec: _Record, t: np.ndarray, progress: Callable[[int, int], None] | None) -> None:
    """
    Truth, measurements and filter for all runs of all cases, by blocks of steps: per block the
    truth's noise through its factor and the measurements from the truth are one product per
    case (and pattern of fired sensors), the truth's recursion and the filter go step by step
    (the filters' states predicted into the record and updated there, the variances and NEES
    recorded per step, :meth:`_Record.filter_state`; the NEES by blocks, :meth:`_Record.flush`).
    """
    K1 = t.size
    C, N = len(cases.cfgs), cases.N
    B = _block_steps(N, K1 - 1)
    if B == 1:
        return _run_steps(cases, rec, t, progress)
    noise, Xt, grp, n_keep = _start(cases, rec, B)
    rec.filter_state(0, grp, grp.Pg)
    rec.flush(grp)
    XT = np.empty((C, B + 1, N, 16))                 # the last block's last true state, then the block's (not apparent)
    XT[:, 0] = Xt
    WG = np.empty((C, B * N, 16))
    pat_at = rec.patterns(cases)
    for k0 in range(1, K1, B):
        k1 = min(K1, k0 + B)
        b = k1 - k0
        W, drawn = noise.draw(k0, k1)
        if cases.truth_g is None:                                                  # w_k = G u_k
            np.matmul(W.reshape(C, b * N, 16), cases.truth_GT, out=WG[:, :b * N])
        else:
            np.multiply(W.reshape(C, b * N, 16), cases.truth_g, out=WG[:, :b * N])
        wg = WG.reshape(C, B, N, 16)
        for j in range(1, b + 1):
            Xn = XT[:, j]
            np.matmul(XT[:, j - 1], cases.truth_PhiT, out=Xn)
            Xn += wg[:, j - 1]
            if cases.impulse_every and (k0 + j - 1) % cases.impulse_every == 0:
                Xn += cases.du
        np.subtract(XT[:, 1:b + 1], cases.offset[:, None], out=rec.x_true[:, k0 - rec.base:k1 - rec.base])
        dz: dict = {}
        index = {s: {int(i): n for n, i in enumerate(st)} for s, (st, _) in drawn.items()}
        for pat in {id(p): p for p in pat_at[k0:k1] if p is not None}.values():
            js = np.array([j for j in range(b) if pat_at[k0 + j] is pat])
            X = XT[:, 1:b + 1] if js.size == b else XT[:, 1 + js]
            U = {}
            for s in pat.sensors:
                at = np.array([index[s][j] for j in js])
                U[s] = drawn[s][1] if at.size == drawn[s][1].shape[1] else drawn[s][1][:, at]
            z = _measure(pat, X, U, rec, k0 + js)
            for n, j in enumerate(js.tolist()):
                dz[k0 + j] = z[:, n]
        for k in range(k0, k1):
            pat = pat_at[k]
            if pat is not None:
                _update_step(rec, grp, pat, t[k], k, dz[k], n_keep, C, N)
                rec.filter_state(k, grp, grp.Pg)
            else:
                rec.filter_state(k, grp, _predict_only(rec, grp, t[k], k, n_keep, C, N))
            if progress is not None and (k % 100 == 0 or k == K1 - 1):
                progress(k, K1 - 1)
        XT[:, 0] = XT[:, b]                          # (XT is refilled by the next block)
        rec.flush(grp)


def _run_steps(cases: _Cases, rec: _Record, t: np.ndarray, progress: Callable[[int, int], None] | None) -> None:
    """
    :func:`_run_loop` one step at a time (few runs per case: the blocks' products and gathers
    cost more than they save): truth, measurements, filter, variances and NEES at each step.
    """
    K1 = t.size
    C, N = len(cases.cfgs), cases.N
    block = max(1, min(K1 - 1, _NOISE_DOUBLES // (C * N * 25)))      # (the draws only: any blocking)
    noise, Xt, grp, n_keep = _start(cases, rec, block)
    rec.step_state(0, grp, grp.Pg)
    pat_at = rec.patterns(cases)
    start, stop, W, drawn, where = 1, 1, None, {}, {}
    for k in range(1, K1):
        if k >= stop:
            start, stop = k, min(K1, k + block)
            W, drawn = noise.draw(start, stop)
            where = {s: dict(zip((start + st).tolist(), range(st.size))) for s, (st, _) in drawn.items()}
        Xt = Xt @ cases.truth_PhiT + (W[:, k - start] @ cases.truth_GT if cases.truth_g is None
                                      else W[:, k - start] * cases.truth_g)
        if cases.impulse_every and k % cases.impulse_every == 0:
            Xt = Xt + cases.du
        rec.x_true[:, k] = Xt - cases.offset
        pat = pat_at[k]
        if pat is not None:
            U = {s: drawn[s][1][:, where[s][k]:where[s][k] + 1] for s in pat.sensors}
            dz = _measure(pat, Xt[:, None], U, rec, np.array([k]))[:, 0]
            _update_step(rec, grp, pat, t[k], k, dz, n_keep, C, N)
            rec.step_state(k, grp, grp.Pg)
        else:
            rec.step_state(k, grp, _predict_only(rec, grp, t[k], k, n_keep, C, N))
        if progress is not None and (k % 100 == 0 or k == K1 - 1):
            progress(k, K1 - 1)


def _posterior_bound(cases: _Cases, fired: dict, K1: int) -> np.ndarray:
    """
    The posterior CRLB (C, K+1, 16, 16) of the linear model, per case, by the recursion of
    :func:`insar_metrology.core.simulation.posterior_bound` with the truth's ``Phi``, ``Q``: for
    the linear model the information ``H' R^-1 H`` of each fired sensor is folded in as the
    update with that ``H`` and ``R`` (the same matrix; the fired sensors' rows in one update).
    """
    C = len(cases.cfgs)
    Phi = np.ascontiguousarray(np.swapaxes(cases.truth_PhiT, -1, -2))
    Q = cases.truth_Q
    crlb = np.zeros((C, K1, 16, 16))
    P = crlb[:, 0] = cases.P0
    rows: dict[tuple, tuple] = {}
    for k in range(1, K1):
        P = _sym(Phi @ P @ cases.truth_PhiT + Q)
        pattern = tuple(s for s in SENSORS if fired[s][k])
        if pattern:
            if pattern not in rows:                 # the fired sensors' rows together (one update)
                H = np.concatenate([cases.sensor[s]['H'] for s in pattern], axis=1)
                idx = np.concatenate([np.arange(16)[SENSOR_ROWS[s]] for s in pattern])
                R = np.stack([fm.R[np.ix_(idx, idx)] for fm in cases.fm])
                rows[pattern] = (H, np.ascontiguousarray(np.swapaxes(H, -1, -2)), R)
            H, HT, R = rows[pattern]
            HP = H @ P
            Kt = np.linalg.inv(_sym(HP @ HT + R)) @ HP
            P = _sym(P - np.swapaxes(HP, -1, -2) @ Kt)
        crlb[:, k] = P
    return crlb


def simulate_cases(cfgs: Sequence[ScenarioConfig], runs: int = 1, seeds: Sequence[int] | None = None,
                   duration_s: float | None = None, keep_runs: int = 10,
                   progress: Callable[[int, int], None] | None = None, predictions: bool = True,
                   records: bool = True) -> list:
    """
    ``runs`` Monte Carlo runs of each scenario of ``cfgs``, as one batched call (see the
    module docstring); one :class:`insar_metrology.core.simulation.SimResult` per scenario, with
    its metrics, each equal bit for bit to the scenario run alone.

    :param cfgs: C >= 1 scenarios, all :func:`batchable` with one :func:`structure_key`.
    :param runs: runs per scenario N >= 1.
    :param seeds: per scenario (default: each ``cfg.simulation.seed``).
    :param duration_s: overrides ``simulation.duration_s`` of all [s].
    :param keep_runs: full covariances kept for this many runs of each scenario.
    :param progress: called as ``progress(k, K)`` every 100 steps.
    :param predictions: keep the predictions of the kept runs (``kept_x_pred``, ``kept_P_pred``,
        for the smoother); False: none kept (those arrays have no runs; nothing else changes).
    :param records: False: the per-run series (``x_true``, ``x_filt``, ``P_diag``, ``nees``, ``nis``,
        ``nis_dof``, ``accepted``) of the kept runs only, every run's reduced block by block of
        steps into the metrics' sums (:class:`insar_metrology.core.simulation.MetricSums`), never
        recorded in full (the metrics the same, bit for bit; below ``_FEW_RUNS`` runs the records
        are taken in full and cut).
    :raises ValueError: no scenario, ``runs < 1``, or scenarios that do not batch together.
    """
    from insar_metrology.core.simulation import MetricSums, SimResult, compute_metrics, kept_runs_only
    wall0 = time.perf_counter()
    cfgs = list(cfgs)
    if not cfgs or runs < 1:
        raise ValueError(f'simulate_cases needs >= 1 scenario and runs >= 1, got {len(cfgs)}, {runs}')
    keys = {structure_key(c, duration_s) for c in cfgs}
    if len(keys) != 1 or not next(iter(keys))[0]:
        raise ValueError('simulate_cases: the scenarios differ in structure or are not batchable '
                         '(batch_groups sorts them)')
    seeds = [c.simulation.seed for c in cfgs] if seeds is None else [int(s) for s in seeds]
    sim = cfgs[0].simulation
    K = int(round((sim.duration_s if duration_s is None else float(duration_s)) / sim.dt_s))
    t = np.arange(K + 1) * sim.dt_s
    N = int(runs)
    cases = _Cases(cfgs, seeds, N)
    n_keep = min(keep_runs, N)
    B = _block_steps(N, K)
    window = 0 if records or B == 1 else B              # (the step-by-step loop: full records, cut)
    sums = [MetricSums(fm, t, c.simulation.settle_s) for fm, c in zip(cases.fm, cfgs)] if window else None
    rec = _Record(len(cfgs), K + 1, N, n_keep, sensor_decimation(cfgs[0]), n_keep if predictions else 0,
                  window, sums)
    _run_loop(cases, rec, t, progress)
    crlb = _posterior_bound(cases, rec.fired, K + 1)
    share = (time.perf_counter() - wall0) / len(cfgs)
    out = []
    for c, cfg in enumerate(cfgs):
        raw0 = {s: (rec.z_run0[s][c], np.repeat(rec.fired[s][:, None], rec.z_run0[s].shape[2], axis=1),
                    rec.fired[s]) for s in SENSORS}
        states = rec.keep if window else {'x_true': rec.x_true, 'x_filt': rec.x_filt}
        r = SimResult(cfg=cfg, runs=N, steps=K, seed=seeds[c], t=t, x_true=states['x_true'][c],
                      x_filt=states['x_filt'][c], nees=rec.nees[c], nis=rec.nis[c], nis_dof=rec.nis_dof[c],
                      crlb=crlb[c], P_diag=rec.P_diag[c], kept_P=rec.kept_P[c], kept_x_pred=rec.kept_x_pred[c],
                      kept_P_pred=rec.kept_P_pred[c], structural=cases.structural[c].s6,
                      accepted={s: rec.accepted[s][c] for s in SENSORS}, raw_run0=raw0, wall_s=share, fm=cases.fm[c])
        if window:                                   # (the states' sums taken by the loop)
            sums[c].add_steps(r.nees, r.nis, r.nis_dof, r.accepted)
        r.metrics = compute_metrics(r, sums[c] if window else None)
        out.append(r if records else kept_runs_only(r))
    return out
