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
re-initialisation) are redone one run at a time.  The NEES likewise: the inverse of the main
group's Cholesky factor applied as one product, the other runs by forward substitution (no
inverse per group); the variances and NEES of a block of steps are computed at its end.

Determinism.  A case's result does not depend on which other cases share its batch, bit for
bit: every random number comes from the case's own streams (:func:`insar_metrology.core.truth.stream`
of its seed, drawn in the same order as a case alone: the draws are only split into blocks of
steps), every product is a per-case (or per-group, or per-run) BLAS call of shapes that depend on
the case alone (a stacked matmul calls the BLAS once per case; the blocks of steps whose truth
noise, measurements, variances and NEES are computed together have a length that depends on the
runs and steps only, :func:`_block_steps`), every decision (main group, split,
re-initialisation) is taken per case, and the reductions of the metrics are per case.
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

from insar_metrology.core import kalman
from insar_metrology.core.config import ScenarioConfig, sensor_decimation
from insar_metrology.core.driver import SENSOR_ROWS, SENSORS, FilterDriver, variance_ceilings
from insar_metrology.core.estimator import FilterModel
from insar_metrology.core.state import BIAS
from insar_metrology.core.truth import MastTruth, SensorTruth, draw_structural, stream

__all__ = ['batchable', 'structure_key', 'batch_groups', 'case_bytes', 'simulate_cases']

_BLOCK_ROWS = 16384               # steps x runs of one case per block of the loop's vectorised parts
_BLOCK_DOUBLES_PER_ROW = 104      # what a block holds per step and run: noise, truth, its products, NEES
_NOISE_DOUBLES = 1 << 18          # normals drawn at a time (all cases) by the step-by-step loop: 2 MB, reused
_FEW_RUNS = 8                     # below this many runs per case, NEES by substitution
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


def case_bytes(runs: int, steps: int, keep_runs: int = 10, predictions: bool = True) -> int:
    """The memory one case of :func:`simulate_cases` holds [bytes]: its per-step records and bound."""
    n_keep = min(keep_runs, runs)
    per_step = (runs * (3 * 16 * 8 + 2 * 8 + 8 + 2) + n_keep * (16 * 16 + (16 * 16 + 16) * predictions) * 8
                + 16 * 16 * 8)
    block = _block_steps(runs, max(1, steps)) * runs * _BLOCK_DOUBLES_PER_ROW * 8       # the loop's block arrays
    return (steps + 1) * per_step + block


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
        self._trans: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.dt0 = self.cfgs[0].simulation.dt_s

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
        self._models: dict = {}            # per-group gathers of the case models, per sensor / dt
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

    def apply(self, A: np.ndarray, V: np.ndarray) -> np.ndarray:
        """``V[c, i] @ A[group of run (c, i)]`` for every run: A (G, p, q), V (C, N, p) -> (C, N, q)."""
        out = V @ A[self.main]
        if self.minority.size:
            rows = V[self.minor_case, self.minor_run]
            out[self.minor_case, self.minor_run] = np.matmul(rows[:, None, :], A[self.minor_gid])[:, 0, :]
        return out

    def predicted(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(X, Pg)`` predicted to ``t`` (under the ceilings), the filters unchanged."""
        dt = float(t) - self.t
        if dt == 0.0:
            return self.X, self.Pg
        Phi, Q, PhiT = self.cases.transition(dt)
        X = self.X @ PhiT
        hit = self._models.get(dt)
        if hit is None:
            g = self.gcase
            hit = self._models[dt] = (Phi[g], Q[g], PhiT[g], self.cases.ceiling[g])
        Phi, Q, PhiT, ceiling = hit
        Pg = _sym(Phi @ self.Pg @ PhiT + Q)
        Pg, _ = kalman.cap_variances(Pg, ceiling)
        return X, Pg

    def predict_to(self, t: float) -> None:
        """Propagate every filter to ``t`` [s]."""
        self.X, self.Pg = self.predicted(t)
        self.t = float(t)

    def _gathered(self, sensor: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The sensor's ``H``, ``H^T`` and ``R`` of each group (cached until the groups change)."""
        hit = self._models.get(sensor)
        if hit is None:
            m, g = self.cases.sensor[sensor], self.gcase
            hit = self._models[sensor] = (m['H'][g], m['HT'][g], m['R'][g])
        return hit

    def update(self, sensor: str, dz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        One sensor's gated update of every run, from ``dz = z - h(0)`` (C, N, m) (the raw
        measurement less the filter's ``z0``): ``(nis, accepted)`` (C, N).
        """
        m = self.cases.sensor[sensor]
        H, HT, R = self._gathered(sensor)
        HP = H @ self.Pg
        Sinv = np.linalg.inv(_sym(HP @ HT + R))
        Kt = Sinv @ HP                                             # K^T = S^-1 H P, (G, m, 16)
        K = np.swapaxes(Kt, -1, -2)
        nu = dz - self.X @ m['HT']
        nis = _sum_last(self.apply(Sinv, nu) * nu)
        X_new = self.X + self.apply(Kt, nu)
        I_KH = _EYE - K @ H
        P_post = _sym(I_KH @ self.Pg @ np.swapaxes(I_KH, -1, -2) + (K @ R) @ Kt)
        if not self.gated:
            self.X, self.Pg = X_new, P_post
            return nis, np.ones(nis.shape, dtype=bool)
        thr = self.guard.thresholds(sensor, m['base'])
        accepted = nis.reshape(-1) <= thr
        every = bool(accepted.all())
        if every:
            self.X, self.Pg = X_new, P_post
        else:
            self.X = np.where(accepted.reshape(self.C, self.N, 1), X_new, self.X)
            G, g = self.Pg.shape[0], self.gcase
            self._new_groups(np.where(accepted, self.gid, self.gid + G), np.concatenate([P_post, self.Pg]),
                             np.concatenate([g, g]))
        due = self.guard.record_runs(sensor, True if every else accepted)
        if due is not None:
            G = self.Pg.shape[0]
            self._new_groups(np.where(due, G + self.run_case, self.gid), np.concatenate([self.Pg, self.cases.P0]),
                             np.concatenate([self.gcase, np.arange(self.C)]))
        return nis, accepted.reshape(self.C, self.N)

    def _new_groups(self, key: np.ndarray, Pg: np.ndarray, gcase: np.ndarray) -> None:
        used, gid = np.unique(key, return_inverse=True)
        self.Pg, self.gcase, self.gid = Pg[used], gcase[used], gid.reshape(-1)
        self._models.clear()
        self._regroup()


def _sym(P: np.ndarray) -> np.ndarray:
    """``0.5 (P + P^T)`` of a stack, as :func:`kalman.symmetrise` computes it (in place on the sum)."""
    out = P + np.swapaxes(P, -1, -2)
    out *= 0.5
    return out


def _sum_last(A: np.ndarray) -> np.ndarray:
    """``A.sum(axis=-1)`` of a (C, N, m) array as one matrix-vector product per case (BLAS; fast)."""
    ones = _ONES.get(A.shape[-1])
    if ones is None:
        ones = _ONES[A.shape[-1]] = np.ones(A.shape[-1])
    return A @ ones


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
    """What the batch records per step, per case first: (C, K+1, ...)."""

    def __init__(self, C: int, K1: int, N: int, n_keep: int, every: dict, n_pred: int) -> None:
        n = 16
        self.x_true = np.zeros((C, K1, N, n))
        self.x_filt = np.zeros((C, K1, N, n))
        self.P_diag = np.zeros((C, K1, N, n))
        self.nees = np.zeros((C, K1, N))
        self.nis = np.zeros((C, K1, N))
        self.nis_dof = np.zeros((C, K1, N), dtype=int)
        self.kept_P = np.zeros((C, K1, n_keep, n, n))
        self.kept_x_pred = np.zeros((C, K1, n_pred, n))
        self.kept_P_pred = np.zeros((C, K1, n_pred, n, n))
        self.accepted = {s: np.ones((C, K1, N), dtype=bool) for s in SENSORS}
        width = {s: SENSOR_ROWS[s].stop - SENSOR_ROWS[s].start for s in SENSORS}
        self.fired = {s: np.zeros(K1, dtype=bool) for s in SENSORS}
        for s in SENSORS:
            self.fired[s][1:] = np.arange(1, K1) % every[s] == 0
        self.z_run0 = {s: np.full((C, K1, width[s]), np.nan) for s in SENSORS}
        self.n_keep, self.n_pred = n_keep, n_pred
        self._steps: list = []                # the covariance groups of the steps not flushed yet
        self._first = 0

    def filter_state(self, k: int, grp: _Groups, X: np.ndarray, Pg: np.ndarray) -> None:
        """Step ``k``'s estimate and kept covariances; its variances and NEES wait for :meth:`flush`."""
        if not self._steps:
            self._first = k
        self.x_filt[:, k] = X
        self.kept_P[:, k] = Pg[grp.gid.reshape(grp.C, grp.N)[:, :self.n_keep]]
        self._steps.append((Pg, grp.main, grp.minor_case, grp.minor_run, grp.minor_gid, grp.gid))

    def step_state(self, k: int, grp: _Groups, X: np.ndarray, Pg: np.ndarray) -> None:
        """Step ``k``'s estimate, variances, kept covariances and NEES at once (:func:`_run_steps`)."""
        C, N = grp.C, grp.N
        self.x_filt[:, k] = X
        diag = np.diagonal(Pg, axis1=1, axis2=2)
        self.P_diag[:, k] = diag[grp.main][:, None, :]            # the main groups, then the others
        if grp.minority.size:
            self.P_diag[grp.minor_case, k, grp.minor_run] = diag[grp.minor_gid]
        self.kept_P[:, k] = Pg[grp.gid.reshape(C, N)[:, :self.n_keep]]
        L = np.linalg.cholesky(Pg)
        e = self.x_true[:, k] - X
        if N >= _FEW_RUNS:                     # the main groups: one inverse each, products per run
            w = e @ np.swapaxes(np.linalg.inv(L[grp.main]), -1, -2)
            if grp.minority.size:              # the others: substitution, run by run (no inverses)
                w[grp.minor_case, grp.minor_run] = _forward(L[grp.minor_gid], e[grp.minor_case, grp.minor_run])
        else:                                  # elementwise substitution (inverses cost more)
            w = _forward(L[grp.gid].reshape(C, N, 16, 16), e)
        self.nees[:, k] = _sum_last(w * w)

    def flush(self, grp: _Groups) -> None:
        """
        Variances and NEES of the steps recorded since the last flush, all at once (the same
        products as step by step: one Cholesky per group and step, the main group's inverse
        applied to all its runs as one (N, 16) @ (16, 16) product per case and step, the other
        runs by substitution).
        """
        steps, self._steps = self._steps, []
        if not steps:
            return
        C, N, b, k0 = grp.C, grp.N, len(steps), self._first
        sizes = np.array([st[0].shape[0] for st in steps])
        offs = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        Pall = np.concatenate([st[0] for st in steps]) if b > 1 else steps[0][0]
        mains = np.stack([st[1] for st in steps], axis=1) + offs[None, :]          # (C, b)
        diag = np.diagonal(Pall, axis1=1, axis2=2)
        blk = slice(k0, k0 + b)
        self.P_diag[:, blk] = diag[mains][:, :, None, :]              # the main groups, then the others
        counts = [st[2].size for st in steps]
        mc = np.concatenate([st[2] for st in steps])
        if mc.size:
            mj = np.repeat(np.arange(b), counts)
            mr = np.concatenate([st[3] for st in steps])
            mg = np.concatenate([st[4] for st in steps]) + np.repeat(offs, counts)
            self.P_diag[mc, k0 + mj, mr] = diag[mg]
        L = np.linalg.cholesky(Pall)
        e = self.x_true[:, blk] - self.x_filt[:, blk]                 # (C, b, N, 16)
        if N >= _FEW_RUNS:                     # the main groups: one inverse each, products per run
            w = e @ np.swapaxes(np.linalg.inv(L[mains]), -1, -2)
            if mc.size:                        # the others: substitution, run by run (no inverses)
                w[mc, mj, mr] = _forward(L[mg], e[mc, mj, mr])
        else:                                  # elementwise substitution (inverses cost more)
            gid = np.stack([st[5] for st in steps]).reshape(b, C, N) + offs[:, None, None]
            w = _forward(L[np.swapaxes(gid, 0, 1)], e)
        self.nees[:, blk] = _sum_last(w * w)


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


def _predict_only(rec: '_Record', grp: '_Groups', t: float, k: int, n_keep: int, C: int, N: int) -> tuple:
    """
    A step with no measurement fired: the groups' prediction to ``t`` (not stored in the groups),
    the kept runs' prediction recorded at step ``k``; :return: ``(X, Pg)`` for the step's record
    (both loops: blocks and step by step).
    """
    X, Pg = grp.predicted(t)
    if n_keep:
        rec.kept_x_pred[:, k] = X[:, :n_keep]
        rec.kept_P_pred[:, k] = Pg[grp.gid.reshape(C, N)[:, :n_keep]]
    return X, Pg


def _block_steps(N: int, K: int) -> int:
    """
    Steps per block of the loop's vectorised parts: at most ``_BLOCK_ROWS`` rows (steps x runs)
    and an eighth of the steps (the block's arrays stay a fraction of the records), a function
    of the runs and steps only, so a case's products have the same shapes alone and in any batch;
    1 (the step-by-step loop) below ``_FEW_RUNS`` runs.
    """
    if N < _FEW_RUNS:                  # (few runs: step by step is faster, :func:`_run_steps`)
        return 1
    return max(1, min(-(-K // 8), _BLOCK_ROWS // N))


def _run_loop(cases: _Cases, rec: _Record, t: np.ndarray, progress: Callable[[int, int], None] | None) -> None:
    """
    Truth, measurements and filter for all runs of all cases, by blocks of steps: per block the
    truth's noise through its factor and the measurements from the truth are one product per
    case, the truth's recursion and the filter go step by step, and the variances and NEES of
    the block's steps are computed at its end (:meth:`_Record.flush`).
    """
    K1 = t.size
    C, N = len(cases.cfgs), cases.N
    B = _block_steps(N, K1 - 1)
    if B == 1:
        return _run_steps(cases, rec, t, progress)
    noise = _Noise(cases, B, rec.fired)
    Xt = noise.initial(cases)
    rec.x_true[:, 0] = Xt - cases.offset
    grp = _Groups(cases)
    n_keep = rec.n_pred                              # (the predictions kept: 0 without them)
    rec.kept_P_pred[:, 0] = grp.Pg[grp.gid.reshape(C, N)[:, :n_keep]]
    rec.filter_state(0, grp, grp.X, grp.Pg)
    rec.flush(grp)
    XT = np.empty((C, B, N, 16))                     # the block's true states (not the apparent ones)
    width = {s: cases.sensor[s]['H'].shape[1] for s in SENSORS}
    on = {s: rec.fired[s].tolist() for s in SENSORS}
    fired_at = [tuple(s for s in SENSORS if on[s][k]) for k in range(K1)]
    for k0 in range(1, K1, B):
        k1 = min(K1, k0 + B)
        b = k1 - k0
        W, drawn = noise.draw(k0, k1)
        WG = np.matmul(W.reshape(C, b * N, 16), cases.truth_GT).reshape(C, b, N, 16)     # w_k = G u_k
        for j in range(b):
            Xn = XT[:, j]
            np.matmul(Xt, cases.truth_PhiT, out=Xn)
            Xn += WG[:, j]
            if cases.impulse_every and (k0 + j) % cases.impulse_every == 0:
                Xn += cases.du
            Xt = Xn
        Xb = XT[:, :b]
        np.subtract(Xb, cases.offset[:, None], out=rec.x_true[:, k0:k1])
        dev = (Xb.reshape(C, b * N, 16) @ cases.TT).reshape(C, b, N, 6) - cases.s6[:, None]   # [dm; mu] - s6
        dz, where = {}, {}
        for s, (steps, U) in drawn.items():
            if not steps.size:
                continue
            m = cases.sensor[s]
            ds = dev if steps.size == b else dev[:, steps]
            n = steps.size
            z = (ds.reshape(C, n * N, 6) @ m['GSiT']).reshape(C, n, N, width[s])
            z += m['z0_truth'][:, None]
            z += U
            rec.z_run0[s][:, k0 + steps] = z[:, :, 0]
            z -= m['z0'][:, None]                    # (the filter's innovation starts from z - h(0))
            dz[s], where[s] = z, dict(zip((k0 + steps).tolist(), range(n)))
        for k in range(k0, k1):
            fired = fired_at[k]
            if fired:
                grp.predict_to(t[k])
                if n_keep:
                    rec.kept_x_pred[:, k] = grp.X[:, :n_keep]
                    rec.kept_P_pred[:, k] = grp.Pg[grp.gid.reshape(C, N)[:, :n_keep]]
                for s in fired:
                    nis, ok = grp.update(s, dz[s][:, where[s][k]])
                    rec.nis[:, k] += nis
                    rec.nis_dof[:, k] += width[s]
                    rec.accepted[s][:, k] = ok
                rec.filter_state(k, grp, grp.X, grp.Pg)
            else:
                rec.filter_state(k, grp, *_predict_only(rec, grp, t[k], k, n_keep, C, N))
            if progress is not None and (k % 100 == 0 or k == K1 - 1):
                progress(k, K1 - 1)
        Xt = Xt.copy()                               # (XT is refilled by the next block)
        rec.flush(grp)


def _run_steps(cases: _Cases, rec: _Record, t: np.ndarray, progress: Callable[[int, int], None] | None) -> None:
    """
    :func:`_run_loop` one step at a time (few runs per case: the blocks' products and gathers
    cost more than they save): truth, measurements, filter, variances and NEES at each step.
    """
    K1 = t.size
    C, N = len(cases.cfgs), cases.N
    block = max(1, min(K1 - 1, _NOISE_DOUBLES // (C * N * 25)))      # (the draws only: any blocking)
    noise = _Noise(cases, block, rec.fired)
    Xt = noise.initial(cases)
    rec.x_true[:, 0] = Xt - cases.offset
    grp = _Groups(cases)
    n_keep = rec.n_pred                              # (the predictions kept: 0 without them)
    rec.kept_P_pred[:, 0] = grp.Pg[grp.gid.reshape(C, N)[:, :n_keep]]
    rec.step_state(0, grp, grp.X, grp.Pg)
    on = {s: rec.fired[s].tolist() for s in SENSORS}
    fired_at = [tuple(s for s in SENSORS if on[s][k]) for k in range(K1)]
    start, stop, W, drawn, where = 1, 1, None, {}, {}
    for k in range(1, K1):
        if k >= stop:
            start, stop = k, min(K1, k + block)
            W, drawn = noise.draw(start, stop)
            where = {s: dict(zip((start + st).tolist(), range(st.size))) for s, (st, _) in drawn.items()}
        Xt = Xt @ cases.truth_PhiT + W[:, k - start] @ cases.truth_GT
        if cases.impulse_every and k % cases.impulse_every == 0:
            Xt = Xt + cases.du
        x_app = rec.x_true[:, k] = Xt - cases.offset
        fired = fired_at[k]
        if fired:
            grp.predict_to(t[k])
            if n_keep:
                rec.kept_x_pred[:, k] = grp.X[:, :n_keep]
                rec.kept_P_pred[:, k] = grp.Pg[grp.gid.reshape(C, N)[:, :n_keep]]
            dev = (Xt @ cases.TT) - cases.s6
            for s in fired:
                m = cases.sensor[s]
                z = m['z0_truth'] + dev @ m['GSiT'] + drawn[s][1][:, where[s][k]]
                rec.z_run0[s][:, k] = z[:, 0]
                nis, ok = grp.update(s, z - m['z0'])
                rec.nis[:, k] += nis
                rec.nis_dof[:, k] += z.shape[2]
                rec.accepted[s][:, k] = ok
            rec.step_state(k, grp, grp.X, grp.Pg)
        else:
            rec.step_state(k, grp, *_predict_only(rec, grp, t[k], k, n_keep, C, N))
        del x_app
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
                   progress: Callable[[int, int], None] | None = None, predictions: bool = True) -> list:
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
    :raises ValueError: no scenario, ``runs < 1``, or scenarios that do not batch together.
    """
    from insar_metrology.core.simulation import SimResult, compute_metrics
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
    rec = _Record(len(cfgs), K + 1, N, n_keep, sensor_decimation(cfgs[0]), n_keep if predictions else 0)
    _run_loop(cases, rec, t, progress)
    crlb = _posterior_bound(cases, rec.fired, K + 1)
    share = (time.perf_counter() - wall0) / len(cfgs)
    out = []
    for c, cfg in enumerate(cfgs):
        raw0 = {s: (rec.z_run0[s][c], np.repeat(rec.fired[s][:, None], rec.z_run0[s].shape[2], axis=1),
                    rec.fired[s]) for s in SENSORS}
        r = SimResult(cfg=cfg, runs=N, steps=K, seed=seeds[c], t=t, x_true=rec.x_true[c], x_filt=rec.x_filt[c],
                      nees=rec.nees[c], nis=rec.nis[c], nis_dof=rec.nis_dof[c], crlb=crlb[c], P_diag=rec.P_diag[c],
                      kept_P=rec.kept_P[c], kept_x_pred=rec.kept_x_pred[c], kept_P_pred=rec.kept_P_pred[c],
                      structural=cases.structural[c].s6, accepted={s: rec.accepted[s][c] for s in SENSORS},
                      raw_run0=raw0, wall_s=share, fm=cases.fm[c])
        r.metrics = compute_metrics(r)
        out.append(r)
    return out
