"""
Linear Kalman filter core (paper A, eqs 19-23): predict, Joseph-form update, chi^2 gating,
a batched filter over independent Monte Carlo runs, an RTS smoother, NEES/NIS consistency
helpers and the steady-state Riccati solution.

Physics-agnostic: every function works on given ``Phi``, ``Q``, ``H``, ``R`` of any state
dimension ``n`` and measurement dimension ``m``.  The named slices below describe paper A's
16-state vector (eq. 7) for the callers that build those matrices.

Conventions
-----------
* ``x`` state, shape (n,); ``P`` its covariance, shape (n, n); units are those of the state
  (SI: m, rad, m/s, rad/s for paper A) and their squares.
* ``Phi`` state transition k-1 -> k, shape (n, n) [1]; ``Q`` process noise covariance added in
  that step (``Gamma = I`` as in paper A eq. 9), shape (n, n).
* ``z`` measurement, shape (m,); ``H`` measurement matrix, shape (m, n); ``R`` measurement noise
  covariance, shape (m, m).
* Batched functions carry a leading run axis ``N``: ``X`` (N, n), ``P`` (N, n, n), ``Z`` (N, m).
* Covariances leaving any function here are symmetrised, ``0.5 (P + P^T)``.
* Linear systems are solved (Cholesky or LU); no explicit matrix inverse is formed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np
import scipy.linalg
import scipy.linalg.blas
import scipy.linalg.lapack
import scipy.stats

# paper A's state layout (eq. 7), re-exported: its one home is core.state
from insar_metrology.core.state import (BIAS, BIAS_ATT, BIAS_POS, MODE_AMPLITUDES, MODE_RATES, MODES, N_BIAS, N_MODES, N_STATE,
                    mode_amplitude, mode_rate)

__all__ = [
    'N_BIAS', 'N_MODES', 'N_STATE', 'BIAS_POS', 'BIAS_ATT', 'BIAS', 'MODES', 'MODE_AMPLITUDES',
    'MODE_RATES', 'mode_amplitude', 'mode_rate',
    'symmetrise', 'is_spd', 'nees', 'nis', 'chi2_band', 'chi2_band_total',
    'predict', 'update', 'update_blocks', 'update_standard', 'UpdateResult', 'cap_variances',
    'compose_steps',
    'ChiSquareGate', 'LockoutGuard', 'LOCKOUT_ACTIONS',
    'predict_batch', 'update_batch', 'BatchUpdateResult',
    'rts_smooth', 'rts_smooth_batch', 'SmootherResult',
    'riccati_step', 'steady_state_covariance', 'SteadyState',
]

_potrf, _potrs = scipy.linalg.lapack.dpotrf, scipy.linalg.lapack.dpotrs
_posv, _trsv = scipy.linalg.lapack.dposv, scipy.linalg.blas.dtrsv

# ---------------------------------------------------------------------------------------------
# Small helpers
# ---------------------------------------------------------------------------------------------
_SPD_SYMMETRY_RTOL = 1e-9        # is_spd: allowed |P - P^T| relative to max |P|


def _t(A: np.ndarray) -> np.ndarray:
    """
    Transpose of the last two axes (works on stacks of matrices), made contiguous: numpy's
    stacked matmul is several times slower on a transposed (strided) view.
    """
    return np.ascontiguousarray(np.swapaxes(A, -1, -2))


def forward_substitution(L: np.ndarray, B: np.ndarray) -> np.ndarray:
    """
    Solve ``L W = B`` for lower-triangular ``L``, vectorised over the leading (batch) axes.

    A row-by-row substitution (a loop over the ``k`` rows, none over the batch): for the small
    systems of this filter (k <= 16) and a batch of runs it is several times faster than
    ``np.linalg.solve``, which factorises every matrix again.

    :param L: shape (..., k, k), lower triangular, nonzero diagonal.
    :param B: shape (..., k) or (..., k, r).
    :return: W, the shape of B.
    """
    vec = B.ndim == L.ndim - 1
    W = np.array(B[..., None] if vec else B, dtype=float, copy=True)
    k = L.shape[-1]
    for i in range(k):
        if i:
            W[..., i, :] -= np.einsum('...j,...jr->...r', L[..., i, :i], W[..., :i, :])
        W[..., i, :] /= L[..., i, i][..., None]
    return W[..., 0] if vec else W


def back_substitution(L: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Solve ``L^T W = B`` for lower-triangular ``L`` (the second half of a Cholesky solve)."""
    vec = B.ndim == L.ndim - 1
    W = np.array(B[..., None] if vec else B, dtype=float, copy=True)
    k = L.shape[-1]
    for i in range(k - 1, -1, -1):
        if i < k - 1:
            W[..., i, :] -= np.einsum('...j,...jr->...r', L[..., i + 1:, i], W[..., i + 1:, :])
        W[..., i, :] /= L[..., i, i][..., None]
    return W[..., 0] if vec else W


def symmetrise(P: np.ndarray) -> np.ndarray:
    """``0.5 (P + P^T)`` over the last two axes; P shape (..., n, n)."""
    P = np.asarray(P, dtype=float)
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def is_spd(P: np.ndarray, *, rtol: float = _SPD_SYMMETRY_RTOL) -> bool | np.ndarray:
    """
    Whether ``P`` is symmetric (``|P - P^T| <= rtol max|P|``) and positive definite (smallest
    eigenvalue of its symmetric part > 0).

    :param P: matrix, shape (n, n), or a stack, shape (..., n, n).
    :return: bool, or a bool array of shape (...) for a stack.
    """
    P = np.asarray(P, dtype=float)
    if not np.all(np.isfinite(P)):
        finite = np.all(np.isfinite(P), axis=(-1, -2))
        P = np.where(finite[..., None, None], P, 0.0)
    else:
        finite = np.ones(P.shape[:-2], dtype=bool)
    scale = np.max(np.abs(P), axis=(-1, -2))
    asym = np.max(np.abs(P - _t(P)), axis=(-1, -2))
    min_eig = np.linalg.eigvalsh(symmetrise(P))[..., 0]
    ok = finite & (asym <= rtol * scale) & (min_eig > 0.0)
    return bool(ok) if ok.ndim == 0 else ok


def cholesky_batch(A: np.ndarray) -> np.ndarray:
    """
    Lower Cholesky factors of a stack of SPD matrices, vectorised over the stack.

    The column-by-column algorithm with the batch as the inner dimension: for the small matrices
    of this filter (n <= 16) and hundreds of runs it is several times faster than
    ``np.linalg.cholesky``, which calls LAPACK once per matrix.  Same numbers to rounding.

    :param A: shape (N, n, n), symmetric positive definite (only the lower triangle is read).
    :return: L, shape (N, n, n), with ``L L^T = A``.
    :raises np.linalg.LinAlgError: if a matrix is not positive definite.
    """
    A = np.asarray(A, dtype=float)
    N, n, _ = A.shape
    L = np.zeros_like(A)
    for j in range(n):
        row = L[:, j, :j]
        d = A[:, j, j] - np.einsum('ni,ni->n', row, row)
        if not np.all(d > 0.0):
            raise np.linalg.LinAlgError('Matrix is not positive definite')
        ljj = np.sqrt(d)
        L[:, j, j] = ljj
        if j + 1 < n:
            L[:, j + 1:, j] = (A[:, j + 1:, j] - np.einsum('nki,ni->nk', L[:, j + 1:, :j], row)) \
                / ljj[:, None]
    return L


def _cholesky(S: np.ndarray, what: str) -> np.ndarray:
    """Lower Cholesky factor of a (stack of) SPD matrix; a clear error if it is not SPD."""
    try:
        if S.ndim == 3 and S.shape[0] >= 32:
            return cholesky_batch(S)
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        if S.ndim > 2:
            bad = np.flatnonzero(~np.atleast_1d(is_spd(symmetrise(S))))
            raise np.linalg.LinAlgError(f'{what} is not positive definite for runs {bad.tolist()}') from None
        raise np.linalg.LinAlgError(f'{what} is not positive definite') from None


def _mahalanobis_sq(e: np.ndarray, C: np.ndarray, what: str) -> np.ndarray:
    """``e^T C^-1 e`` via the Cholesky factor ``C = L L^T``: ``|L^-1 e|^2``; e (..., k), C (..., k, k)."""
    L = _cholesky(C, what)
    w = forward_substitution(L, e)
    return np.sum(w * w, axis=-1)


def nees(err: np.ndarray, P: np.ndarray) -> float | np.ndarray:
    """
    Normalised estimation error squared ``e^T P^-1 e`` (chi^2 with n dof if the filter is
    consistent), via the Cholesky factor of ``P``.

    :param err: estimation error x_hat - x_true, shape (n,) or (..., n) [state units].
    :param P: the filter's covariance of that estimate, shape (n, n) or (..., n, n).
    :return: NEES, a float or shape (...) [1].
    """
    err, P = np.asarray(err, dtype=float), np.asarray(P, dtype=float)
    out = _mahalanobis_sq(err, P, 'P (NEES)')
    return float(out) if out.ndim == 0 else out


def nis(nu: np.ndarray, S: np.ndarray) -> float | np.ndarray:
    """
    Normalised innovation squared ``nu^T S^-1 nu`` (chi^2 with m dof), via the Cholesky factor of S.

    :param nu: innovation z - H x_prior, shape (m,) or (..., m) [measurement units].
    :param S: innovation covariance H P H^T + R, shape (m, m) or (..., m, m).
    :return: NIS, a float or shape (...) [1].
    """
    nu, S = np.asarray(nu, dtype=float), np.asarray(S, dtype=float)
    out = _mahalanobis_sq(nu, S, 'S (NIS)')
    return float(out) if out.ndim == 0 else out


def chi2_band(dof: int, n_runs: int, probability: float = 0.95) -> tuple[float, float]:
    """
    Two-sided ``probability`` band of the run-averaged NEES or NIS: the average of ``n_runs``
    independent chi^2(dof) variables is chi^2(n_runs dof) / n_runs.

    :param dof: degrees of freedom of one run's statistic (n for NEES, m for NIS).
    :param n_runs: number of Monte Carlo runs averaged.
    :param probability: coverage of the band, in (0, 1).
    :return: (lower, upper) bounds of the averaged statistic [1].
    """
    if dof < 1 or n_runs < 1:
        raise ValueError(f'dof and n_runs must be >= 1, got dof={dof}, n_runs={n_runs}')
    lo, hi = chi2_band_total(n_runs * dof, n_runs, probability)
    return float(lo), float(hi)


def chi2_band_total(total_dof: int | np.ndarray, n_runs: int, probability: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """
    The band of :func:`chi2_band` from the total degrees of freedom of the averaged sum, for
    statistics whose dof vary (per step, per stamp): ``chi2.ppf((1 -/+ p)/2, total_dof) / n_runs``.

    :param total_dof: summed dof of the ``n_runs`` statistics averaged, scalar or array; NaN bounds
        where it is 0 (nothing was measured).
    :return: (lower, upper), arrays of the shape of ``total_dof`` [1].
    """
    if not 0.0 < probability < 1.0:
        raise ValueError(f'probability must lie in (0, 1), got {probability}')
    if n_runs < 1:
        raise ValueError(f'n_runs must be >= 1, got {n_runs}')
    total = np.asarray(total_dof, dtype=float)
    ok = total > 0
    lo = np.full(total.shape, np.nan)
    hi = np.full(total.shape, np.nan)
    dofs, back = np.unique(total[ok], return_inverse=True)      # (few distinct dof: ppf once each)
    q_lo, q_hi = _chi2_quantiles(float(probability), dofs)
    lo[ok] = (q_lo / n_runs)[back.reshape(-1)]
    hi[ok] = (q_hi / n_runs)[back.reshape(-1)]
    return lo, hi


_CHI2_QUANTILES: dict[tuple[float, float], tuple[float, float]] = {}


def _chi2_quantiles(probability: float, dofs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``chi2.ppf((1 -/+ p)/2, dof)`` of each of ``dofs``, cached per (p, dof) (scipy's call costs ~0.3 ms)."""
    missing = [d for d in dofs.tolist() if (probability, d) not in _CHI2_QUANTILES]
    if missing:
        m = np.array(missing)
        q_lo = scipy.stats.chi2.ppf(0.5 * (1.0 - probability), m)
        q_hi = scipy.stats.chi2.ppf(0.5 * (1.0 + probability), m)
        if len(_CHI2_QUANTILES) > 65536:
            _CHI2_QUANTILES.clear()
        for d, a, b in zip(missing, q_lo.tolist(), q_hi.tolist()):
            _CHI2_QUANTILES[(probability, d)] = (a, b)
    pairs = [_CHI2_QUANTILES[(probability, d)] for d in dofs.tolist()]
    return np.array([a for a, _ in pairs]), np.array([b for _, b in pairs])


# ---------------------------------------------------------------------------------------------
# Gating
# ---------------------------------------------------------------------------------------------
_GATE_THRESHOLDS: dict[tuple[float, int], float] = {}


class ChiSquareGate:
    """
    Innovation gate at the chi^2 quantile of its dimension: accept when NIS <= chi2.ppf(p, m).

    A consistent filter's nominal innovations are rejected with probability ``1 - p`` whatever
    their dimension (a fixed "3-sigma" threshold of 9 on a 9-D innovation would reject ~44 %).
    Thresholds are cached per dimension.

    :param probability: ``p``, the probability that a nominal innovation is accepted, in (0, 1).
    """

    def __init__(self, probability: float) -> None:
        if not 0.0 < probability < 1.0:
            raise ValueError(f'gate probability must lie in (0, 1), got {probability}')
        self.probability = float(probability)
        self._cache: dict[int, float] = {}

    def threshold(self, dim: int) -> float:
        """NIS threshold for a ``dim``-dimensional innovation; ``inf`` for dim 0 (nothing to gate)."""
        hit = self._cache.get(dim)                  # (the per-update path: one lookup)
        if hit is not None:
            return hit
        dim = int(dim)
        if dim < 0:
            raise ValueError(f'innovation dimension must be >= 0, got {dim}')
        key = (self.probability, dim)
        value = _GATE_THRESHOLDS.get(key)          # (shared by every gate of this probability)
        if value is None:
            value = np.inf if dim == 0 else float(scipy.stats.chi2.ppf(self.probability, dim))
            if len(_GATE_THRESHOLDS) < 4096:
                _GATE_THRESHOLDS[key] = value
        self._cache[dim] = value
        return value

    def thresholds(self, dims: np.ndarray) -> np.ndarray:
        """Thresholds for an integer array of dimensions, same shape."""
        dims = np.asarray(dims, dtype=int)
        table = np.array([self.threshold(d) for d in range(int(dims.max(initial=0)) + 1)])
        return table[dims]

    def accepts(self, nis_value: float, dim: int) -> bool:
        """Whether a NIS of a ``dim``-dimensional innovation passes the gate."""
        return bool(nis_value <= self.threshold(dim))

    def __repr__(self) -> str:
        return f'ChiSquareGate(probability={self.probability})'


LOCKOUT_ACTIONS = ('widen', 'reinit')


class LockoutGuard:
    """
    Guard against a filter that has locked itself out of its measurements, for one run or for
    ``runs`` independent runs at once (the batched Monte Carlo).

    A filter whose covariance has become too small (model error, a missed manoeuvre) rejects every
    innovation, so the gate would never let it recover.  The guard counts *consecutive* gate
    rejections per sensor name and per run; any acceptance resets that run's count to zero.
    Once a run has ``count`` consecutive rejections of a sensor:

    * ``action='widen'``: the threshold of that sensor's following updates is ``base * widen``
      instead of ``base`` in that run, until one is accepted (the widening does not compound; a
      rejection under the widened gate keeps it widened).
    * ``action='reinit'``: on the ``count``-th consecutive rejection the run is due for a reset
      of its covariance to ``P0`` (the caller does it: the guard does not own P).  The count then
      restarts from zero, so a filter that keeps failing is re-initialised every ``count``
      rejections.  The threshold is always ``base``.

    Widening helps when P is still of the order of the truth's error (a step the gate is too
    tight for); a collapsed P (NIS far above ``widen`` times the gate, or a gain too small to
    move the state) needs ``'reinit'``.

    Two forms of the same counting: :meth:`thresholds` / :meth:`record_runs` take and return
    arrays over the runs (any ``runs``); :meth:`threshold` / :meth:`record` are the one-run form
    (``runs == 1``), with :meth:`record` naming the action due.  Usage, one run::

        thr = guard.threshold('camera', gate.threshold(z.size))
        res = update(x, P, z, H, R, gate=thr)
        if guard.record('camera', res.accepted) == 'reinit':
            P = P0.copy()

    :param count: consecutive rejections that trigger the action, >= 1.
    :param action: ``'widen'`` or ``'reinit'``.
    :param widen: gate widening factor for ``'widen'``, >= 1 [1].
    :param runs: number of independent runs counted, >= 1.
    """

    def __init__(self, count: int, action: str = 'widen', widen: float = 10.0, runs: int = 1) -> None:
        if int(count) != count or count < 1:
            raise ValueError(f'lockout count must be an integer >= 1, got {count}')
        if action not in LOCKOUT_ACTIONS:
            raise ValueError(f"lockout action must be one of {LOCKOUT_ACTIONS}, got '{action}'")
        if not widen >= 1.0:
            raise ValueError(f'lockout widen factor must be >= 1, got {widen}')
        if int(runs) != runs or runs < 1:
            raise ValueError(f'lockout guard runs must be an integer >= 1, got {runs}')
        self.count = int(count)
        self.action = action
        self.widen = float(widen)
        self.runs = int(runs)
        self._rejections: dict[str, np.ndarray] = {}    # sensor -> (runs,) consecutive rejections
        self._peak: dict[str, int] = {}                 # sensor -> their maximum (> 0; else absent)
        #: True while no run has a rejection to count (then every threshold is its base)
        self.idle = True

    def counts(self, sensor: str) -> np.ndarray:
        """Consecutive rejections of ``sensor`` in each run, (runs,) int (a copy)."""
        n = self._rejections.get(sensor)
        return np.zeros(self.runs, dtype=int) if n is None else n.copy()

    def rejections(self, sensor: str) -> int:
        """Current number of consecutive rejections of ``sensor`` (one run; see :meth:`counts`)."""
        self._one_run('rejections')
        return int(self.counts(sensor)[0])

    def locked_out(self, sensor: str) -> bool:
        """Whether ``sensor`` has reached ``count`` consecutive rejections in any run."""
        return self._peak.get(sensor, 0) >= self.count

    def thresholds(self, sensor: str, base: float | np.ndarray) -> float | np.ndarray:
        """
        Gate thresholds for ``sensor``'s next update: ``base`` (a number or (runs,)), widened by
        ``widen`` in the runs that are locked out.  ``base`` itself is returned when no run is
        (so a number stays a number); else a (runs,) array.
        """
        if self.action != 'widen' or self._peak.get(sensor, 0) < self.count:
            return base
        return np.where(self._rejections[sensor] >= self.count, np.multiply(base, self.widen), base)

    def record_runs(self, sensor: str, accepted: bool | np.ndarray) -> np.ndarray | None:
        """
        Record the gate outcome of one update of ``sensor`` in every run.

        :param accepted: bool, or (runs,) bool.
        :return: (runs,) bool, the runs whose covariance is due for a reset to P0 now (action
            ``'reinit'``); None if there are none.
        """
        if self._peak.get(sensor, 0) == 0 and (accepted is True or np.all(accepted)):
            return None                                  # nothing counted, nothing to count
        before = self._rejections.get(sensor)
        if before is None:
            before = np.zeros(self.runs, dtype=int)
        n = np.where(accepted, 0, before + 1)
        due = None
        if self.action == 'reinit':
            hit = n >= self.count
            if hit.any():
                due = hit
                n = np.where(hit, 0, n)
        peak = int(n.max())
        if peak:
            self._rejections[sensor], self._peak[sensor] = n, peak
        else:
            self._rejections.pop(sensor, None)
            self._peak.pop(sensor, None)
        self.idle = not self._peak
        return due

    def threshold(self, sensor: str, base: float) -> float:
        """One run: the threshold for ``sensor``'s next update, ``base`` or ``base * widen``."""
        self._one_run('threshold')
        thr = self.thresholds(sensor, base)
        return thr if thr is base else float(thr[0])

    def record(self, sensor: str, accepted: bool) -> str | None:
        """
        One run: record the gate outcome of one update of ``sensor``.

        :return: ``'widen'`` (the next threshold is widened), ``'reinit'`` (reset P to P0 now) or
            ``None``.
        """
        self._one_run('record')
        accepted = bool(accepted)
        if self.record_runs(sensor, accepted) is not None:
            return 'reinit'
        if not accepted and self.action == 'widen' and self.locked_out(sensor):
            return 'widen'
        return None

    def reset(self, sensor: str | None = None) -> None:
        """Forget the counts of ``sensor`` (or of every sensor), in every run."""
        if sensor is None:
            self._rejections.clear()
            self._peak.clear()
        else:
            self._rejections.pop(sensor, None)
            self._peak.pop(sensor, None)
        self.idle = not self._peak

    def _one_run(self, what: str) -> None:
        if self.runs != 1:
            raise ValueError(f'LockoutGuard.{what}: the one-run form, but the guard counts {self.runs} runs '
                             f'(use counts / thresholds / record_runs)')


def _gate_value(gate: float | ChiSquareGate | None, dim: int) -> float:
    """Threshold of a gate given as a number, a :class:`ChiSquareGate` or ``None`` (no gate)."""
    if gate is None:
        return np.inf
    if isinstance(gate, ChiSquareGate):
        return gate.threshold(dim)
    return float(gate)


# ---------------------------------------------------------------------------------------------
# Single-run filter
# ---------------------------------------------------------------------------------------------
def predict(x: np.ndarray, P: np.ndarray, Phi: np.ndarray, Q: np.ndarray,
            u: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """
    Time update, paper A eqs (19)-(20), with the control term of eq. (9).

    :param x: posterior state at k-1, shape (n,).
    :param P: its covariance, shape (n, n).
    :param Phi: transition k-1 -> k, shape (n, n).
    :param Q: process noise covariance of the step (Gamma = I), shape (n, n).
    :param u: optional additive state increment ``Psi u_k`` (already multiplied), shape (n,).
    :return: (x_prior, P_prior) at k; P symmetrised.
    """
    x, P, Phi, Q = (np.asarray(a, dtype=float) for a in (x, P, Phi, Q))
    # (19) x_{k,k-1} = Phi x_{k-1} (+ Psi u_k, eq. 9)
    x_new = Phi @ x
    if u is not None:
        x_new = x_new + np.asarray(u, dtype=float)
    # (20) P_{k,k-1} = Phi P_{k-1} Phi^T + Q
    P_new = symmetrise(Phi @ P @ Phi.T + Q)
    return x_new, P_new


@dataclass(frozen=True)
class UpdateResult:
    """
    Outcome of one measurement update.

    :ivar x: posterior state, shape (n,) (the prior if rejected).
    :ivar P: posterior covariance, shape (n, n) (the prior if rejected).
    :ivar innovation: nu = z - H x_prior, shape (m,) [measurement units].
    :ivar S: innovation covariance H P H^T + R, shape (m, m).
    :ivar nis: nu^T S^-1 nu [1].
    :ivar accepted: False if the gate rejected the measurement.
    :ivar dim: innovation dimension m (after dropping masked rows).
    :ivar gain: Kalman gain K, shape (n, m) (computed even when rejected).
    """

    x: np.ndarray
    P: np.ndarray
    innovation: np.ndarray
    S: np.ndarray
    nis: float
    accepted: bool
    dim: int
    gain: np.ndarray


def _select_rows(z, H, R, mask):
    """Drop the measurement components where ``mask`` is False (exact: the rows are removed)."""
    z, H, R = (np.asarray(a, dtype=float) for a in (z, H, R))
    if mask is None:
        return z, H, R
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != z.shape:
        raise ValueError(f'mask shape {mask.shape} does not match z shape {z.shape}')
    return z[mask], H[mask], R[np.ix_(mask, mask)]


def _gain_and_nis(P, nu, H, R):
    """
    (21): S = H P H^T + R; K = P H^T S^-1 and the NIS nu^T S^-1 nu from one Cholesky
    factorisation of S and one solve S [W, w] = [H P, nu] (never an explicit inverse).  The
    factorisation also checks that S is positive definite.  LAPACK is called directly (dpotrf,
    dpotrs): for these small matrices the wrappers of numpy.linalg cost more than the arithmetic.
    """
    HP = H @ P
    S = HP @ H.T + R
    S = 0.5 * (S + S.T)
    c, info = _potrf(S, lower=1, clean=0, overwrite_a=0)
    if info != 0:
        raise np.linalg.LinAlgError('innovation covariance S = H P H^T + R is not positive '
                                    'definite')
    rhs = np.empty((HP.shape[0], HP.shape[1] + 1), order='F')
    rhs[:, :-1] = HP
    rhs[:, -1] = nu
    W, info = _potrs(c, rhs, lower=1, overwrite_b=1)
    if info != 0:                                        # pragma: no cover  (argument error)
        raise np.linalg.LinAlgError(f'LAPACK dpotrs failed (info {info})')
    K = W[:, :-1].T                                      # K^T = S^-1 H P (P, S symmetric)
    return S, K, float(nu @ W[:, -1])


def update(x: np.ndarray, P: np.ndarray, z: np.ndarray, H: np.ndarray, R: np.ndarray, *,
           gate: float | ChiSquareGate | None = None,
           mask: np.ndarray | None = None) -> UpdateResult:
    """
    Measurement update, paper A eqs (21)-(22), with the Joseph form in place of eq. (23).

    The Joseph form ``(I - K H) P (I - K H)^T + K R K^T`` is a sum of symmetric positive
    semi-definite terms, so rounding cannot make P indefinite the way ``(I - K H) P`` can when a
    precise measurement removes almost all of the prior variance; it is also correct to first
    order for a sub-optimal K.

    :param x: prior state, shape (n,).
    :param P: prior covariance, shape (n, n).
    :param z: measurement, shape (m,); entries where ``mask`` is False may be NaN.
    :param H: measurement matrix, shape (m, n).
    :param R: measurement noise covariance, shape (m, m).
    :param gate: NIS threshold (a number) or a :class:`ChiSquareGate` (threshold of the innovation
        dimension); ``None`` accepts everything.  If NIS > threshold the prior is returned
        unchanged with ``accepted=False``.
    :param mask: optional bool, shape (m,): components present; the others are removed exactly.
    :return: :class:`UpdateResult`.
    """
    x, P = np.asarray(x, dtype=float), np.asarray(P, dtype=float)
    if mask is not None and np.all(mask):
        mask = None
    z, H, R = _select_rows(z, H, R, mask)
    n, m = x.size, z.size
    if m == 0:                               # nothing measured: the prior stands
        return UpdateResult(x.copy(), symmetrise(P), np.zeros(0), np.zeros((0, 0)), 0.0, True, 0,
                            np.zeros((n, 0)))
    nu = z - H @ x                           # innovation of (22)
    S, K, nis_value = _gain_and_nis(P, nu, H, R)
    if nis_value > _gate_value(gate, m):
        return UpdateResult(x.copy(), P.copy(), nu, S, nis_value, False, m, K)
    # (22) x_k = x_{k,k-1} + K nu
    x_new = x + K @ nu
    # (23), Joseph form: P = (I - K H) P (I - K H)^T + K R K^T
    I_KH = np.eye(n) - K @ H
    P_new = symmetrise(I_KH @ P @ I_KH.T + K @ R @ K.T)
    return UpdateResult(x_new, P_new, nu, S, nis_value, True, m, K)


def update_blocks(x: np.ndarray, P: np.ndarray, nu: np.ndarray, H: np.ndarray, R: np.ndarray,
                  dims: tuple[int, ...], thresholds: Sequence[float], Ht: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, list[float], bool]:
    """
    One run, one Joseph-form update with the stacked innovations of independent measurement
    blocks (``R`` block diagonal across blocks), each block gated on its own NIS: the fast path
    of the single-run filter.

    Updating with independent blocks one after the other is, in exact arithmetic, one update with
    the blocks stacked.  And the Cholesky factor ``L`` of the stacked ``S = H P H^T + R`` holds
    the sequential NIS: with ``w = L^-1 nu``, the NIS of block b's update after the blocks before
    it is ``|w_b|^2`` (the Schur complements of ``S`` are the innovation covariances of the later
    blocks).  So when every block passes its gate this is the sequential update; when one does
    not, nothing is changed and the caller updates block by block (with one block the result is
    final either way).

    Numerics as in :func:`update`: ``K^T = S^-1 H P`` by one Cholesky factorisation and solve
    (LAPACK ``dposv``), the NIS by a triangular solve, Joseph form, symmetrised.  No input array
    is modified.

    :param x: prior state, (n,).  :param P: prior covariance, (n, n).
    :param nu: innovation ``z - H x``, (m,), the blocks one after the other.
    :param H: (m, n).  :param R: (m, m).  :param dims: the blocks' sizes (summing to m; 0 allowed).
    :param thresholds: one NIS threshold per block (``inf``: not gated); a block is rejected when
        its NIS exceeds it.
    :param Ht: ``H^T`` as a contiguous array, if the caller has it.
    :return: ``(x, P, nis, accepted)``: the posterior if every block passed, else the prior
        itself; ``nis`` a list, one float per block.
    :raises np.linalg.LinAlgError: if ``S`` is not positive definite.
    """
    if nu.shape[0] == 0:
        return x, symmetrise(P), [0.0] * len(dims), True    # (the caller defers symmetrising to here)
    # (ndarray.dot throughout: for these small matrices np.dot's dispatch costs more than the product)
    PHt = P.dot(H.T if Ht is None else Ht)           # (n, m): its transpose is H P, F-ordered
    S = H.dot(PHt)
    S += R
    # S^T and (P H^T)^T are F-ordered views: LAPACK factors and solves in place, no copies
    L, Kt, info = _posv(S.T, PHt.T, 1, 1, 1)        # lower, overwrite_a, overwrite_b
    if info != 0:
        if info > 0:
            raise np.linalg.LinAlgError('innovation covariance S = H P H^T + R is not positive definite')
        raise np.linalg.LinAlgError(f'LAPACK dposv failed (info {info})')   # pragma: no cover
    w = _trsv(L, nu, 1, 0, 1)                        # L^-1 nu (incx, offx, lower)
    sums = _BLOCK_SUMS.get(dims)                     # (the caches read inline: this is hot)
    if sums is None:
        sums = _block_sums(dims)
    w *= w                                           # (w is ours: squared in place)
    nis = sums.dot(w).tolist()                       # |w_b|^2 per block
    accepted = True
    for value, thr in zip(nis, thresholds):
        if value > thr:
            accepted = False
    if not accepted:
        return x, P, nis, False
    K = Kt.T                                         # (n, m)
    x_new = K.dot(nu)
    x_new += x
    # Joseph form: (I - K H) P (I - K H)^T + K R K^T, then symmetrised
    eye = _IDENTITY.get(x.shape[0])
    if eye is None:
        eye = _identity(x.shape[0])
    A = eye - K.dot(H)
    P_new = A.dot(P).dot(A.T)
    P_new += K.dot(R).dot(Kt)
    P_new = P_new + P_new.T
    P_new *= 0.5
    return x_new, P_new, nis, True


_BLOCK_SUMS: dict[tuple[int, ...], np.ndarray] = {}


def _block_sums(dims: tuple[int, ...]) -> np.ndarray:
    """(blocks, m) 0/1 matrix summing the components of each block (cached per ``dims``)."""
    out = _BLOCK_SUMS.get(dims)
    if out is None:
        ends = np.cumsum(dims)
        idx = np.arange(int(ends[-1]))
        out = ((idx >= (ends - np.asarray(dims))[:, None]) & (idx < ends[:, None])).astype(float)
        out.flags.writeable = False
        if len(_BLOCK_SUMS) < 256:
            _BLOCK_SUMS[dims] = out
    return out


_IDENTITY: dict[int, np.ndarray] = {}


def _identity(n: int) -> np.ndarray:
    """``I_n``, read-only and shared (np.eye allocates and fills on every call)."""
    eye = _IDENTITY.get(n)
    if eye is None:
        eye = np.eye(n)
        eye.flags.writeable = False
        _IDENTITY[n] = eye
    return eye


def cap_variances(P: np.ndarray, ceiling: np.ndarray) -> tuple[np.ndarray, bool]:
    """
    Covariance ceilings: a state whose variance exceeds its ceiling has its row and column of P
    scaled by ``sqrt(ceiling / variance)`` (a congruence ``S P S`` with a positive diagonal
    ``S``: P stays symmetric positive definite, the variance lands on the ceiling and the
    correlation coefficients are kept).

    :param P: (n, n) or a stack (..., n, n).  :param ceiling: (n,), in the squared units of each state.
    :return: ``(P, capped)``: P itself if no variance is over its ceiling (``capped`` False), else
        the scaled, symmetrised copy.
    """
    var = P.diagonal(0, -2, -1)
    over = np.greater(var, ceiling)
    if not np.count_nonzero(over):                  # (count_nonzero: no reduction machinery)
        return P, False
    s = np.ones(var.shape)
    s[over] = np.sqrt(np.broadcast_to(ceiling, var.shape)[over] / var[over])
    return symmetrise(s[..., :, None] * P * s[..., None, :]), True


def compose_steps(Phi: np.ndarray, Q: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """
    ``(Phi_n, Q_n)`` of ``n >= 1`` identical steps ``(Phi, Q)``: ``Phi_n = Phi^n``,
    ``Q_n = sum_{i<n} Phi^i Q Phi^iT`` (what ``n`` predictions add), by repeated squaring
    (``O(log n)`` products); ``Q_n`` symmetrised.
    """
    if int(n) != n or n < 1:
        raise ValueError(f'number of steps must be an integer >= 1, got {n}')
    base = (np.asarray(Phi, dtype=float), np.asarray(Q, dtype=float))
    out = None
    k = int(n)
    while k:
        if k & 1:
            out = base if out is None else (base[0] @ out[0],
                                             symmetrise(base[0] @ out[1] @ base[0].T + base[1]))
        k >>= 1
        if k:
            base = (base[0] @ base[0], symmetrise(base[0] @ base[1] @ base[0].T + base[1]))
    return out


def update_standard(x: np.ndarray, P: np.ndarray, z: np.ndarray, H: np.ndarray,
                    R: np.ndarray) -> UpdateResult:
    """
    Textbook update with paper A's eq. (23) as printed, ``P = (I - K H) P``, not symmetrised.

    For comparison in tests only: it loses symmetry and positive definiteness on precise
    measurements.  Use :func:`update`.  Shapes as in :func:`update`.
    """
    x, P = np.asarray(x, dtype=float), np.asarray(P, dtype=float)
    z, H, R = _select_rows(z, H, R, None)
    nu = z - H @ x
    S, K, nis_value = _gain_and_nis(P, nu, H, R)
    # (23) as printed
    P_new = (np.eye(x.size) - K @ H) @ P
    return UpdateResult(x + K @ nu, P_new, nu, S, nis_value, True, z.size, K)


# ---------------------------------------------------------------------------------------------
# Batched filter over N independent runs
# ---------------------------------------------------------------------------------------------
def _per_run(A: np.ndarray, N: int, shape: tuple[int, ...], name: str) -> np.ndarray:
    """Broadcast a shared matrix ``shape`` or per-run ``(N, *shape)`` to ``(N, *shape)``."""
    A = np.asarray(A, dtype=float)
    if A.shape == shape:
        return np.broadcast_to(A, (N, *shape))
    if A.shape == (N, *shape):
        return A
    raise ValueError(f'{name} has shape {A.shape}; expected {shape} (shared) or {(N, *shape)} (per run)')


def predict_batch(X: np.ndarray, P: np.ndarray, Phi: np.ndarray, Q: np.ndarray,
                  u: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """
    :func:`predict` for N independent runs at once (eqs 19-20).

    :param X: posterior states, shape (N, n).
    :param P: covariances, shape (N, n, n).
    :param Phi: transition, shape (n, n) shared or (N, n, n) per run.
    :param Q: process noise, shape (n, n) shared or (N, n, n) per run.
    :param u: optional increment ``Psi u_k``, shape (n,) shared or (N, n).
    :return: (X_prior (N, n), P_prior (N, n, n)), P symmetrised.
    """
    X, P = np.asarray(X, dtype=float), np.asarray(P, dtype=float)
    N, n = X.shape
    Phi = np.asarray(Phi, dtype=float)
    Q = np.asarray(Q, dtype=float)
    if Phi.shape == (n, n):                      # shared: plain 2-D products (BLAS), no broadcast
        X_new = X @ Phi.T
        P_new = Phi @ P @ np.ascontiguousarray(Phi.T)
    else:
        Phi = _per_run(Phi, N, (n, n), 'Phi')
        X_new = np.einsum('kij,kj->ki', Phi, X)
        P_new = Phi @ P @ _t(Phi)
    if u is not None:
        X_new = X_new + np.asarray(u, dtype=float)
    if Q.shape != (n, n):
        Q = _per_run(Q, N, (n, n), 'Q')
    P_new = symmetrise(P_new + Q)
    return X_new, P_new


class BatchUpdateResult(NamedTuple):
    """Outcome of :func:`update_batch`; unpacks as ``X, P, nis, accepted, dof``."""

    X: np.ndarray           # posterior states, (N, n) (the prior for rejected runs)
    P: np.ndarray           # posterior covariances, (N, n, n)
    nis: np.ndarray         # NIS of each run, (N,); 0 where no component is present
    accepted: np.ndarray    # bool (N,); True where dof = 0 (nothing to reject)
    dof: np.ndarray         # int (N,): present measurement components of each run


def update_batch(X: np.ndarray, P: np.ndarray, Z: np.ndarray, H: np.ndarray, R: np.ndarray, *,
                 mask: np.ndarray | None = None,
                 gate_threshold: float | np.ndarray | ChiSquareGate | None = None,
                 ) -> BatchUpdateResult:
    """
    :func:`update` for N independent runs at once, vectorised (no Python loop over runs).

    Missing components are removed *exactly*: for a run with mask ``b``, the masked rows of H,
    the masked innovation entries and the masked rows/columns of R are set to zero, and a unit
    diagonal is placed on R's masked diagonal.  Then, after a permutation, S = H P H^T + R is
    ``blockdiag(S_present, I)``, the masked columns of K = P H^T S^-1 are exactly zero, K R K^T and
    K H involve only the present block, and the NIS only the present innovation: the result is
    the filter with those rows deleted (up to rounding), for every mask pattern in one pass.

    :param X: prior states, shape (N, n).
    :param P: prior covariances, shape (N, n, n).
    :param Z: measurements, shape (N, m); masked entries are ignored (may be NaN).
    :param H: measurement matrix, shape (m, n) shared or (N, m, n) per run.
    :param R: measurement noise covariance, shape (m, m) shared or (N, m, m) per run.
    :param mask: bool, shape (N, m): True where the component is present; ``None``: all present.
    :param gate_threshold: NIS threshold: a number, an array (N,) or a :class:`ChiSquareGate`
        (threshold of each run's dof); ``None`` accepts everything.  Rejected runs keep the prior.
    :return: :class:`BatchUpdateResult` (X, P, nis, accepted, dof).
    """
    X, P, Z = (np.asarray(a, dtype=float) for a in (X, P, Z))
    N, n = X.shape
    m = Z.shape[1]
    H = np.asarray(H, dtype=float)
    R = np.asarray(R, dtype=float)
    shared_H = H.shape == (m, n)
    shared_R = R.shape == (m, m)
    if mask is None or np.all(mask):
        dof = np.full(N, m, dtype=int)
        if not shared_H:
            H = _per_run(H, N, (m, n), 'H')
        if not shared_R:
            R = _per_run(R, N, (m, m), 'R')
        nu = Z - (X @ H.T if shared_H else np.einsum('kij,kj->ki', H, X))
    else:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (N, m):
            raise ValueError(f'mask has shape {mask.shape}; expected {(N, m)}')
        H = _per_run(H, N, (m, n), 'H')
        R = _per_run(R, N, (m, m), 'R')
        shared_H = shared_R = False
        dof = mask.sum(axis=1)
        nu = np.where(mask, Z - np.einsum('kij,kj->ki', H, X), 0.0)
        H = H * mask[:, :, None]
        pair = mask[:, :, None] & mask[:, None, :]
        R = np.where(pair, R, 0.0) + np.eye(m) * (~mask)[:, :, None]   # unit diagonal on missing
    Ht = np.ascontiguousarray(np.swapaxes(H, -1, -2))
    # (21) S = H P H^T + R, K^T = S^-1 H P by Cholesky solves (P symmetric: H P = (P H^T)^T)
    HP = H @ P
    S = symmetrise(HP @ Ht + R)
    L = _cholesky(S, 'innovation covariance S = H P H^T + R')
    W = forward_substitution(L, np.concatenate([HP, nu[:, :, None]], axis=2))   # L^-1 [H P, nu]
    Kt = back_substitution(L, W[:, :, :-1])              # K^T = S^-1 H P = L^-T L^-1 H P
    K = _t(Kt)
    w = W[:, :, -1]
    nis_value = np.sum(w * w, axis=1)
    # (22) and the Joseph form of (23), every product on contiguous operands
    X_new = X + np.einsum('kij,kj->ki', K, nu)
    I_KH = np.eye(n) - K @ H
    I_KHt = np.eye(n) - Ht @ Kt
    P_new = symmetrise(I_KH @ P @ I_KHt + (K @ R) @ Kt)
    # gate per run
    if gate_threshold is None:
        threshold = np.full(N, np.inf)
    elif isinstance(gate_threshold, ChiSquareGate):
        threshold = gate_threshold.thresholds(dof)
    else:
        threshold = np.broadcast_to(np.asarray(gate_threshold, dtype=float), (N,))
    accepted = (nis_value <= threshold) | (dof == 0)
    if not accepted.all():
        X_new = np.where(accepted[:, None], X_new, X)
        P_new = np.where(accepted[:, None, None], P_new, P)
    return BatchUpdateResult(X_new, P_new, nis_value, accepted, dof)


# ---------------------------------------------------------------------------------------------
# Rauch-Tung-Striebel smoother
# ---------------------------------------------------------------------------------------------
class SmootherResult(NamedTuple):
    """Outcome of :func:`rts_smooth`; unpacks as ``x, P, gain``."""

    x: np.ndarray       # smoothed states x_{k|K-1}, same shape as x_filt
    P: np.ndarray       # smoothed covariances P_{k|K-1}, same shape as P_filt
    gain: np.ndarray    # smoother gains C_k, same shape as P_filt (C_{K-1} = 0)


def rts_smooth(x_filt: np.ndarray, P_filt: np.ndarray, x_pred: np.ndarray, P_pred: np.ndarray,
               Phis: np.ndarray) -> SmootherResult:
    """
    Rauch-Tung-Striebel fixed-interval smoother over steps k = 0..K-1.

    Indexing (axis 0 is the step k):

    * ``x_filt[k], P_filt[k]``: filtered (posterior) x_{k|k}, P_{k|k}, after step k's update.
    * ``x_pred[k], P_pred[k]``: prediction x_{k|k-1}, P_{k|k-1} for step k from step k-1
      (``x_pred[0], P_pred[0]`` are the initial prior; they are not used).
    * ``Phis[k]``: transition from step k-1 to step k, so ``x_pred[k] = Phis[k] x_filt[k-1]``
      (``Phis[0]`` is not used); or one (n, n) matrix shared by all steps.

    Backward pass, k = K-2 .. 0, with the gain by a solve (P_pred symmetric):

    * ``C_k = P_filt[k] Phis[k+1]^T P_pred[k+1]^-1``,
    * ``x_s[k] = x_filt[k] + C_k (x_s[k+1] - x_pred[k+1])``,
    * ``P_s[k] = P_filt[k] + C_k (P_s[k+1] - P_pred[k+1]) C_k^T``.

    Any axes between the step axis and the state axes are run axes (see :func:`rts_smooth_batch`).

    :param x_filt: shape (K, n) or (K, N, n).
    :param P_filt: shape (K, n, n) or (K, N, n, n).
    :param x_pred: shape like x_filt.
    :param P_pred: shape like P_filt.
    :param Phis: shape (n, n) shared, (K, n, n), or (K, N, n, n) per run.
    :return: :class:`SmootherResult` (x, P, gain).
    """
    x_filt, P_filt, x_pred, P_pred, Phis = (np.asarray(a, dtype=float)
                                           for a in (x_filt, P_filt, x_pred, P_pred, Phis))
    K_steps, n = x_filt.shape[0], x_filt.shape[-1]
    shared = Phis.shape == (n, n)
    if not shared and Phis.shape[0] != K_steps:
        raise ValueError(f'Phis has shape {Phis.shape}; expected {(n, n)} or a leading axis of '
                         f'{K_steps} steps')
    x_s = x_filt.copy()
    P_s = P_filt.copy()
    C = np.zeros_like(P_filt)
    for k in range(K_steps - 2, -1, -1):
        Phi = Phis if shared else Phis[k + 1]
        C_k = _t(np.linalg.solve(P_pred[k + 1], Phi @ P_filt[k]))     # C_k^T = P_pred^-1 Phi P
        x_s[k] = x_filt[k] + (C_k @ (x_s[k + 1] - x_pred[k + 1])[..., None])[..., 0]
        P_s[k] = symmetrise(P_filt[k] + C_k @ (P_s[k + 1] - P_pred[k + 1]) @ _t(C_k))
        C[k] = C_k
    return SmootherResult(x_s, P_s, C)


def rts_smooth_batch(x_filt: np.ndarray, P_filt: np.ndarray, x_pred: np.ndarray,
                     P_pred: np.ndarray, Phis: np.ndarray) -> SmootherResult:
    """
    :func:`rts_smooth` over N runs at once, vectorised over runs (a loop over steps only).

    :param x_filt: shape (K, N, n): step axis first, then runs (the order a batched filter
        stacks its outputs in).
    :param P_filt: shape (K, N, n, n).
    :param x_pred: shape (K, N, n).
    :param P_pred: shape (K, N, n, n).
    :param Phis: shape (n, n), (K, n, n) shared by runs, or (K, N, n, n).
    :return: :class:`SmootherResult` with the same shapes.
    """
    if np.ndim(x_filt) != 3:
        raise ValueError(f'x_filt must have shape (K, N, n), got {np.shape(x_filt)}')
    return rts_smooth(x_filt, P_filt, x_pred, P_pred, Phis)


# ---------------------------------------------------------------------------------------------
# Riccati recursion and its steady state
# ---------------------------------------------------------------------------------------------
_RICCATI_RTOL = 1e-12           # convergence: max |P_{k+1} - P_k| <= rtol max |P_k|
_RICCATI_MAX_ITER = 200_000
_DARE_RESIDUAL_RTOL = 1e-8      # accept the DARE solution if it is a fixed point to this level


def _posterior_cov(P: np.ndarray, H: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Joseph-form posterior covariance with the optimal gain (eqs 21, 23)."""
    S = symmetrise(H @ P @ H.T + R)
    K = scipy.linalg.cho_solve(scipy.linalg.cho_factor(S, lower=True), H @ P).T
    I_KH = np.eye(P.shape[0]) - K @ H
    return symmetrise(I_KH @ P @ I_KH.T + K @ R @ K.T)


def riccati_step(P: np.ndarray, Phi: np.ndarray, Q: np.ndarray, H: np.ndarray,
                 R: np.ndarray) -> np.ndarray:
    """
    One step of the discrete Riccati recursion on the prior covariance:
    ``P_{k+1|k} = Phi P_{k|k} Phi^T + Q`` with ``P_{k|k}`` the Joseph-form update of ``P_{k|k-1}``.

    :param P: prior covariance P_{k|k-1}, shape (n, n).
    :param Phi: (n, n); :param Q: (n, n); :param H: (m, n); :param R: (m, m).
    :return: the next prior covariance P_{k+1|k}, shape (n, n).
    """
    P, Phi, Q, H, R = (np.asarray(a, dtype=float) for a in (P, Phi, Q, H, R))
    return symmetrise(Phi @ _posterior_cov(P, H, R) @ Phi.T + Q)


class SteadyState(NamedTuple):
    """Steady-state covariances; unpacks as ``P_prior, P_post, method``."""

    P_prior: np.ndarray     # P_{k|k-1} in steady state, (n, n)
    P_post: np.ndarray      # P_{k|k} in steady state, (n, n)
    method: str             # 'dare' or 'iteration'


def steady_state_covariance(Phi: np.ndarray, Q: np.ndarray, H: np.ndarray, R: np.ndarray, *,
                            P0: np.ndarray | None = None, rtol: float = _RICCATI_RTOL,
                            max_iter: int = _RICCATI_MAX_ITER) -> SteadyState:
    """
    Steady-state prior and posterior covariances of the time-invariant filter.

    First the filtering DARE ``P = Phi P Phi^T - Phi P H^T (H P H^T + R)^-1 H P Phi^T + Q`` is
    solved as the dual of the control DARE (``scipy.linalg.solve_discrete_are(Phi^T, H^T, Q, R)``).
    If that fails (e.g. no stabilising solution is found: unobservable or undamped modes with
    singular Q) or its solution is not an SPD fixed point of :func:`riccati_step` to
    ``1e-8`` relative, the recursion is iterated from ``P0`` until the relative change is below
    ``rtol``.

    :param Phi: (n, n); :param Q: (n, n); :param H: (m, n); :param R: (m, m), SPD.
    :param P0: start of the iteration, (n, n); default ``Q + I`` scaled to Q's size.
    :param rtol: convergence tolerance of the iteration [1].
    :param max_iter: iteration limit; exceeding it raises ``RuntimeError``.
    :return: :class:`SteadyState` (P_prior, P_post, method).
    """
    Phi, Q, H, R = (np.asarray(a, dtype=float) for a in (Phi, Q, H, R))
    n = Phi.shape[0]
    try:
        P = symmetrise(scipy.linalg.solve_discrete_are(Phi.T, H.T, Q, R))
        residual = np.max(np.abs(riccati_step(P, Phi, Q, H, R) - P))
        if np.all(np.isfinite(P)) and is_spd(P) and residual <= _DARE_RESIDUAL_RTOL * np.max(np.abs(P)):
            return SteadyState(P, _posterior_cov(P, H, R), 'dare')
    except (np.linalg.LinAlgError, ValueError):
        pass
    if P0 is None:
        scale = max(float(np.max(np.abs(Q))), 1.0)
        P = Q + scale * np.eye(n)
    else:
        P = symmetrise(P0)
    for _ in range(max_iter):
        P_next = riccati_step(P, Phi, Q, H, R)
        if np.max(np.abs(P_next - P)) <= rtol * np.max(np.abs(P_next)):
            return SteadyState(P_next, _posterior_cov(P_next, H, R), 'iteration')
        P = P_next
    raise RuntimeError(f'Riccati iteration did not converge to rtol {rtol} in {max_iter} steps')


# ---------------------------------------------------------------------------------------------
# Batched filter with shared covariances (fixed H)
# ---------------------------------------------------------------------------------------------
class GroupedUpdateResult(NamedTuple):
    """Outcome of :func:`update_grouped`; unpacks as ``X, gid, Pg, nis, accepted``."""

    X: np.ndarray           # posterior states, (N, n)
    gid: np.ndarray         # covariance group of each run, (N,) int
    Pg: np.ndarray          # covariance of each group, (G', n, n)
    nis: np.ndarray         # (N,)
    accepted: np.ndarray    # (N,) bool


def update_grouped(X: np.ndarray, gid: np.ndarray, Pg: np.ndarray, Z: np.ndarray, H: np.ndarray,
                   R: np.ndarray, *, gate_threshold: float | np.ndarray | None = None
                   ) -> GroupedUpdateResult:
    """
    :func:`update_batch` for a fixed, shared ``H`` and ``R``, with runs sharing covariances.

    With a fixed ``H`` the covariance recursion does not depend on the data, only on which
    updates the gate accepted, so runs with the same accept/reject history have the same ``P``.
    Runs are kept in covariance groups (``gid``, ``Pg``): the covariance work is done once per
    group and the per-run work is vector-sized.  Exact: the same arithmetic as
    :func:`update_batch` on each run (tested equal to 1e-12).  A group whose runs are split by the
    gate becomes two groups (posterior for the accepted runs, prior for the rejected ones).

    :param X: prior states (N, n).  :param gid: (N,) int, group of each run.
    :param Pg: (G, n, n) group covariances.  :param Z: (N, m).  :param H: (m, n).
    :param R: (m, m).  :param gate_threshold: number or (N,) array; None accepts all.
    """
    X, Pg, Z, H, R = (np.asarray(a, dtype=float) for a in (X, Pg, Z, H, R))
    gid = np.asarray(gid)
    N, n = X.shape
    G = Pg.shape[0]
    Ht = np.ascontiguousarray(H.T)
    HP = H @ Pg                                            # (G, m, n)
    S = symmetrise(HP @ Ht + R)
    L = _cholesky(S, 'innovation covariance S = H P H^T + R')
    Kt = back_substitution(L, forward_substitution(L, HP))  # (G, m, n): K^T = S^-1 H P
    K = _t(Kt)
    nu = Z - X @ Ht                                        # (N, m)
    w = _forward_grouped(L, gid, nu)
    nis_value = np.sum(w * w, axis=1)
    X_new = X + np.einsum('kji,kj->ki', Kt[gid], nu)
    I_KH = np.eye(n) - K @ H
    I_KHt = np.eye(n) - Ht @ Kt
    P_post = symmetrise(I_KH @ Pg @ I_KHt + (K @ R) @ Kt)
    if gate_threshold is None:
        accepted = np.ones(N, dtype=bool)
    else:
        accepted = nis_value <= np.broadcast_to(np.asarray(gate_threshold, dtype=float), (N,))
    if accepted.all():
        return GroupedUpdateResult(X_new, gid, P_post, nis_value, accepted)
    X_new = np.where(accepted[:, None], X_new, X)
    # new groups: posterior of g for accepted runs, prior of g for rejected runs; drop empty ones
    key = np.where(accepted, gid, gid + G)
    used, new_gid = np.unique(key, return_inverse=True)
    both = np.concatenate([P_post, Pg], axis=0)
    return GroupedUpdateResult(X_new, new_gid.reshape(N), both[used], nis_value, accepted)


def nees_grouped(err: np.ndarray, gid: np.ndarray, Pg: np.ndarray) -> np.ndarray:
    """NEES ``e^T P^-1 e`` of runs whose covariances are ``Pg[gid]``, one Cholesky per group."""
    L = _cholesky(np.asarray(Pg, dtype=float), 'P (NEES)')
    w = _forward_grouped(L, np.asarray(gid), np.asarray(err, dtype=float))
    return np.sum(w * w, axis=1)


_FEW_GROUPS = 8


def _forward_grouped(L: np.ndarray, gid: np.ndarray, B: np.ndarray) -> np.ndarray:
    """
    ``forward_substitution(L[gid], B)`` for ``L`` (G, k, k) and ``B`` (N, k): with few groups
    (the usual case: runs share their covariance until the gate splits them) one LAPACK
    triangular solve per group on all its runs at once, else the vectorised row substitution.
    """
    G = L.shape[0]
    if G > _FEW_GROUPS:
        return forward_substitution(L[gid], B)
    if G == 1:
        return scipy.linalg.solve_triangular(L[0], B.T, lower=True, check_finite=False).T
    out = np.empty_like(B)
    for g in range(G):
        idx = np.flatnonzero(gid == g)
        if idx.size:
            out[idx] = scipy.linalg.solve_triangular(L[g], B[idx].T, lower=True, check_finite=False).T
    return out
