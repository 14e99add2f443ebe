"""
Mast flexible dynamics (paper A eqs 7-11) and its exact discretisation.

State ``X`` (16,), paper A eq. (7)::

    X = [x_p, y_p, z_p, x_a, y_a, z_a,  m1, m1', m2, m2', ..., m5, m5']

``x`` (6) is the baseline error of the still mast: position bias [m] in ICS axes and attitude
bias [rad] in OCS axes (the same components as ``[dm; mu]``).  ``m_i`` is the amplitude of mode
``i`` and ``m_i'`` its rate; the modes are, in order, 1st roll, 1st yaw, 2nd roll, 2nd yaw and
torsion.  Bending amplitudes are the tip deflection [m]; the torsion amplitude is the tip twist
[rad].  Eq. (8) maps the state onto the baseline error::

    [dm; mu] = T X,   T = [I6, C E1, 0, C E2, 0, ..., C E5, 0]   (6 x 16)

Mode shapes ``C E_i`` (not given by the paper)
-----------------------------------------------
The mast is modelled as a uniform Euler-Bernoulli cantilever of length ``ell`` along ICS +y from
its root ``r0`` (mast tip ``MT = r0 + ell y``).  The bending mode shapes are::

    phi_n(s) = cosh(b_n s) - cos(b_n s) - sigma_n (sinh(b_n s) - sin(b_n s)),
    sigma_n = (cosh(b_n ell) + cos(b_n ell)) / (sinh(b_n ell) + sin(b_n ell)),

with ``b_1 ell = 1.875104069`` and ``b_2 ell = 4.694091133`` (roots of
``cos(b ell) cosh(b ell) = -1``).  Normalised to a unit tip deflection, the tip slope per unit
deflection is ``kappa_n = phi_n'(ell) / phi_n(ell)`` [1/m] (1.3765/ell and 4.7825/ell).
The modal frequencies are taken from the configuration, not from the beam's stiffness: a real
mast carries a tip mass and a damper, and paper A gives measured frequencies.

- Roll (n = 1, 2): the tip deflects along ICS +z and turns about ICS +x by ``+kappa_n`` per metre
  (turning +y towards +z is a positive rotation about x).
- Yaw (n = 1, 2): the tip deflects along ICS +x and turns about ICS +z by ``-kappa_n``.
- Torsion: the uniform-shaft first mode ``sin(pi s / 2 ell)``; the tip turns about ICS +y by the
  amplitude and does not translate.

The outboard phase centre sits at ``r = m - MT`` from the tip, rigidly attached, so a tip turn
``theta`` (ICS axes) moves it by ``theta x r``.  Each column is therefore
``C E_i = [t_i + theta_i x r; M theta_i]`` with ``t_i`` the tip translation (ICS) and
``M theta_i`` the turn in OCS axes.

Dynamics and discretisation
---------------------------
Each mode is a damped oscillator ``F_i = [[0, 1], [-w_i^2, -2 xi_i w_i]]`` with
``w_i = 2 pi f_i`` (paper A's frequencies are in Hz).  ``Phi(dt) = blkdiag(I6, expm(F dt))``
(eq. 10), computed exactly: block by block, each oscillator block in closed form (tested equal
to :func:`scipy.linalg.expm` of the whole 16 x 16 ``F dt``; see ``MastModel._discretise_blocks``).

Process noise (eq. 11, ``Q = blkdiag(Thr, rho)``) has two readings, chosen by
``MastConfig.noise_spec``:

- ``per_step`` (paper A): the configured variances are the covariance added in one nominal step
  ``dt0``.  A step of another length ``dt`` adds ``Q_step * dt / dt0``: exact for the bias random
  walk, a first-order approximation for the modes (equal at ``dt = dt0``).
- ``continuous``: the variances are white-noise spectral densities ``Qc`` [unit^2/s] on
  ``dX/dt = F_full X + w``; ``Q(dt) = int_0^dt e^{F s} Qc e^{F' s} ds``, computed exactly with
  Van Loan's method.
"""

from __future__ import annotations

from collections.abc import Sequence

import math

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from insar_metrology.core.config import MastConfig
from insar_metrology.core.frames import skew
from insar_metrology.core.state import BIAS, MODE_AMPLITUDES, MODE_RATES, MODES, N_BIAS, N_MODES, N_STATE, mode_block

__all__ = ['N_STATE', 'N_MODES', 'cantilever_tip_slope', 'mode_matrix', 'state_map',
           'modal_F', 'continuous_F', 'transition', 'van_loan', 'noise_factor', 'MastModel']

_BETA_L = (1.8751040687119611, 4.6940911329741745)


def cantilever_tip_slope(n: int, length_m: float) -> float:
    """
    Tip slope per unit tip deflection ``phi_n'(ell)/phi_n(ell)`` [1/m] of the n-th (1-based)
    Euler-Bernoulli cantilever bending mode.
    """
    bl = _BETA_L[n - 1]
    sigma = (np.cosh(bl) + np.cos(bl)) / (np.sinh(bl) + np.sin(bl))
    phi = np.cosh(bl) - np.cos(bl) - sigma * (np.sinh(bl) - np.sin(bl))
    dphi = (np.sinh(bl) + np.sin(bl) - sigma * (np.cosh(bl) - np.cos(bl))) * bl / length_m
    return float(dphi / phi)


def mode_matrix(cfg: MastConfig, m_ics: np.ndarray, M: np.ndarray) -> np.ndarray:
    """
    Modal transfer ``C = [C E1, ..., C E5]`` (6 x 5): column i is ``[dm (ICS, m); mu (OCS, rad)]``
    per unit amplitude of mode i (see the module docstring).

    :param m_ics: nominal baseline (ICS origin -> OCS origin), ICS axes [m].
    :param M: nominal dcm_ocs_from_ics.
    """
    tip = np.asarray(cfg.root_ics_m, dtype=float) + np.array([0.0, cfg.length_m, 0.0])
    r = np.asarray(m_ics, dtype=float) - tip
    k1 = cantilever_tip_slope(1, cfg.length_m)
    k2 = cantilever_tip_slope(2, cfg.length_m)
    ex, ey, ez = np.eye(3)
    # (tip translation [m per unit amplitude], tip turn [rad per unit amplitude]), ICS axes
    shapes = [
        (ez, k1 * ex),     # 1st roll
        (ex, -k1 * ez),    # 1st yaw
        (ez, k2 * ex),     # 2nd roll
        (ex, -k2 * ez),    # 2nd yaw
        (np.zeros(3), ey),  # torsion (amplitude = tip twist [rad])
    ]
    C = np.zeros((6, N_MODES))
    for i, (t, theta) in enumerate(shapes):
        C[:3, i] = t + skew(theta) @ r
        C[3:, i] = M @ theta
    return C


def state_map(C: np.ndarray) -> np.ndarray:
    """``T = [I6, C E1, 0, ..., C E5, 0]`` of eq. (8), shape (6, 16)."""
    T = np.zeros((6, N_STATE))
    T[:, BIAS] = np.eye(N_BIAS)
    T[:, MODE_AMPLITUDES] = C
    return T


def modal_F(frequencies_hz: Sequence[float], damping: Sequence[float]) -> np.ndarray:
    """``F = blkdiag(F_1..F_5)``, ``F_i = [[0, 1], [-w^2, -2 xi w]]``, ``w = 2 pi f`` (10 x 10)."""
    n = len(frequencies_hz)
    F = np.zeros((2 * n, 2 * n))
    for i, (f, xi) in enumerate(zip(frequencies_hz, damping)):
        w = 2.0 * np.pi * f
        F[2 * i, 2 * i + 1] = 1.0
        F[2 * i + 1, 2 * i] = -w * w
        F[2 * i + 1, 2 * i + 1] = -2.0 * xi * w
    return F


def continuous_F(frequencies_hz: Sequence[float], damping: Sequence[float]) -> np.ndarray:
    """The 16 x 16 continuous-time system matrix ``blkdiag(0_6, F)``."""
    Ff = np.zeros((N_STATE, N_STATE))
    Ff[MODES, MODES] = modal_F(frequencies_hz, damping)
    return Ff


def transition(F_full: np.ndarray, dt: float) -> np.ndarray:
    """``Phi(dt) = expm(F dt)`` = ``blkdiag(I6, expm(F dt))`` for the 16-state model (eq. 10)."""
    return expm(F_full * dt)


def van_loan(F_full: np.ndarray, Qc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """
    Exact discretisation of ``dX/dt = F X + w``, ``E[w w'] = Qc delta(t)`` (Van Loan 1978).

    :return: ``(Phi, Qd)`` with ``Qd = int_0^dt e^{F s} Qc e^{F' s} ds``.
    """
    n = F_full.shape[0]
    big = np.zeros((2 * n, 2 * n))
    big[:n, :n] = -F_full
    big[:n, n:] = Qc
    big[n:, n:] = F_full.T
    E = expm(big * dt)
    Phi = E[n:, n:].T
    Qd = Phi @ E[:n, n:]
    return Phi, 0.5 * (Qd + Qd.T)


def noise_factor(Q: np.ndarray) -> np.ndarray:
    """
    A factor ``G`` with ``G G^T = Q`` for a symmetric positive semi-definite ``Q`` (zero rows and
    columns allowed, e.g. paper A's zero modal-amplitude noise): Cholesky of the nonzero block.
    """
    Q = np.asarray(Q, dtype=float)
    nz = np.diag(Q) > 0.0
    G = np.zeros_like(Q)
    if nz.any():
        G[np.ix_(nz, nz)] = np.linalg.cholesky(Q[np.ix_(nz, nz)])
    return G


@dataclass
class MastModel:
    """
    The linear mast model: ``F`` (16 x 16), process-noise specification, and ``T`` (6 x 16).

    :param F_full: continuous system matrix [1/s].
    :param noise: diag of Thr and rho (16,), per step of ``dt0`` or per second (see ``noise_spec``).
    :param noise_spec: ``'per_step'`` or ``'continuous'``.
    :param dt0: nominal step [s] for ``per_step``.
    :param C: mode matrix (6 x 5).
    :param impulse_rate: modal-rate jump per thruster impulse (5,), [m/s] or [rad/s].
    """

    F_full: np.ndarray
    noise: np.ndarray
    noise_spec: str
    dt0: float
    C: np.ndarray
    impulse_rate: np.ndarray

    def __post_init__(self) -> None:
        self.T = state_map(self.C)
        self._cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    @classmethod
    def from_config(cls, cfg: MastConfig, dt0: float, m_ics: np.ndarray, M: np.ndarray,
                    frequency_scale: float = 1.0, damping_scale: float = 1.0) -> 'MastModel':
        freqs = np.asarray(cfg.frequencies_hz) * frequency_scale
        damp = np.asarray(cfg.damping) * damping_scale
        noise = np.concatenate([np.asarray(cfg.thermal_var), np.asarray(cfg.modal_var)])
        return cls(F_full=continuous_F(freqs, damp), noise=noise, noise_spec=cfg.noise_spec,
                   dt0=dt0, C=mode_matrix(cfg, m_ics, M),
                   impulse_rate=np.asarray(cfg.impulse_rate, dtype=float))

    def discretise(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``(Phi(dt), Q(dt))``; cached per ``dt``.  ``dt = 0`` gives ``(I, 0)``."""
        if not np.isfinite(dt) or dt < 0.0:
            raise ValueError(f'dt must be finite and >= 0, got {dt!r}')
        key = float(dt)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        Phi, Q = self._discretise_blocks(float(dt))
        if len(self._cache) < 256:
            self._cache[key] = (Phi, Q)
        return Phi, Q

    def _discretise_blocks(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """
        ``expm(F dt)`` and ``Q(dt)`` block by block: ``F`` is block diagonal (the six bias states,
        then one 2 x 2 oscillator per mode) and the noise is diagonal, so each block discretises
        on its own.  The oscillator's transition has the closed form (``l = xi w``,
        ``wd = w sqrt(1 - xi^2)``)::

            e^{-l t} [[cos + (l/wd) sin, sin/wd], [-(w^2/wd) sin, cos - (l/wd) sin]]   (wd t)

        and its continuous-noise covariance comes from Van Loan on the 4 x 4 block.  Equal to the
        full 16-state ``expm`` / :func:`van_loan` to rounding (tested), and fast enough for a new
        ``dt`` at every measurement of a real-time run.
        """
        n = N_STATE
        Phi = np.eye(n)
        Q = np.zeros((n, n))
        scale = dt if self.noise_spec == 'continuous' else dt / self.dt0
        Q[BIAS, BIAS] = np.diag(self.noise[BIAS]) * scale     # bias random walk: exact either way
        for i in range(N_MODES):
            b = mode_block(i)
            Fi = self.F_full[b, b]
            w2, two_l = -Fi[1, 0], -Fi[1, 1]
            if Fi[0, 1] == 1.0 and Fi[0, 0] == 0.0 and w2 > 0.0 and two_l * two_l < 4.0 * w2:
                lam, wd = 0.5 * two_l, math.sqrt(w2 - 0.25 * two_l * two_l)
                e, c, sn = math.exp(-lam * dt), math.cos(wd * dt), math.sin(wd * dt)
                Phi[b, b] = e * np.array([[c + lam / wd * sn, sn / wd], [-w2 / wd * sn, c - lam / wd * sn]])
                if self.noise_spec == 'continuous':
                    Q[b, b] = van_loan(Fi, np.diag(self.noise[b]), dt)[1]
            else:                                              # not an underdamped oscillator
                if self.noise_spec == 'continuous':
                    Phi[b, b], Q[b, b] = van_loan(Fi, np.diag(self.noise[b]), dt)
                else:
                    Phi[b, b] = transition(Fi, dt)
            if self.noise_spec != 'continuous':
                Q[b, b] = np.diag(self.noise[b]) * scale
        return Phi, Q

    def impulse(self) -> np.ndarray:
        """State increment ``Psi u_k`` of one thruster impulse (16,)."""
        du = np.zeros(N_STATE)
        du[MODE_RATES] = self.impulse_rate
        return du
