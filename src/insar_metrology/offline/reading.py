"""
Paper A's unit reading, found by search (issue #12 item 1).

Paper A (Wang, Wang, Yang 2010, section 5.1) prints its simulation matrices without units::

    P0  = diag(1e-5 I3, 1e-4 I3, 1e-4 I10)      Thr = diag(1e-6 I3, 1e-4 I3)
    rho = diag(0, 1e-4, 0, 1e-4, ...)           R   = diag(1e-6 I6, 1e-6 I3)      dt = 0.05 s, 100 s

and reports (section 5.2) the x length error settling near 0.2 mm after a visible decrease
(Fig. 4), a length error of about 2 mm (Fig. 5, the three components of dm) and a pointing error
of about 3 arcsec (Fig. 6, the three components of mu).  This module enumerates a declared
family of readings of the printed numbers, maps each to an SI :class:`ScenarioConfig`, and scores
it by the covariance recursion (Riccati) of paper A's linear filter over the paper's 100 s.

The family (:func:`family`) is the product of these per-group choices (no pruning):

========================  ==========================================================  =========
group                     choices                                                      count
========================  ==========================================================  =========
P0 positions x_p          m, mm, um  (the printed 1e-5 is in unit^2)                    3
P0 attitudes x_a          rad, mrad, arcsec                                             3
P0 modal states           prefix 1, milli, micro of the base units (below)              3
Thr positions             m, mm, um                                                     3
Thr attitudes             rad, mrad, arcsec                                             3
rho modal rates           prefix 1, milli, micro                                        3
Q time basis              per 0.05 s step, or per second (a spectral density)           2
camera image plane        m, mm, um, pixel (10 um pitch), focal-length units            5
focal length f            0.05, 0.1, 0.2, 0.5, 1.0 m (the paper gives none)             5
laser (EDM) vector        m, mm, um                                                     3
========================  ==========================================================  =========

``3^7 * 2 * 5 * 5 = 109350`` readings.  Modal states: a bending amplitude is the tip deflection
[m] and its rate [m/s], the torsion amplitude the tip twist [rad] and its rate [rad/s] (README,
"Mode shapes"); a modal prefix scales all of them alike (milli: mm, mm/s, mrad, mrad/s).  The
printed modal amplitude noise of rho is 0 in every reading.  Per second: the printed Thr and rho
are white-noise spectral densities [unit^2/s], discretised exactly (``noise_spec: continuous``,
Van Loan; ``value * dt`` per step for the bias random walk).  Focal-length units: the printed
image coordinates are ``x_j / f`` (eq. 12 divided by f), so the centroid sigma is ``1e-3 f`` and
does not depend on f.  In the linear model the camera enters only through ``sigma_c / f``, so
readings that differ only in f under that unit are ties (kept, so the product stays explicit).

Scoring (:func:`score_family`).  For each reading the filter covariance of the linear model
``Z = H X + U`` (paper A's simulation) is propagated from ``P0`` over the paper's 2000 steps,
predict then update (eqs 19-23); with the true model this is the actual error covariance.  The
three figures come from the posterior 1-sigma of ``[dm; mu]`` at t = 100 s (eq. 8, ``T P T^T``):

- ``x``: dm_x (Fig. 4's "stable value (about 0.2 mm)");
- ``length``: the largest of the three components of dm (Fig. 5's "about 2 mm");
- ``mu``: the largest of the three components of mu (Fig. 6's "about 3 arcsec").

Target reading (how a printed "about" compares with a sigma; :data:`TARGET_READINGS`).  Figs 3-6
are error traces of one simulation ("the error before estimation is large, the error after
estimation decreases and finally reaches a stable value"), and the length and pointing errors
"can reach" (可达) the millimetre and arcsecond level: a value read off a trace is the band it stays
in, its envelope.  The primary reading is therefore the envelope ``3 sigma`` of the largest
component; ``3 sigma`` RMS over components and ``1 sigma`` (largest, RMS) are scored beside it.
``score`` is ``max(|ln(ours / paper)|)`` over the three; a reading *matches* when the score is
at most ``ln 1.5`` and Fig. 4's decrease is visible (:func:`decrease_visible`).

Screening.  The exact recursion costs about 20 us per reading and step; the whole family is
first screened by a doubling of the Riccati map (:func:`riccati_power`: the 1999-step map of
every distinct ``(Phi, Q, H, R)`` applied to every P0 at once), which loses accuracy where one
step's information is ~1e18 times the prior (tested against the recursion).  Recomputed by the
exact recursion (:func:`riccati_history`, core's batched filter updates), and only those ranked
and printed: every reading that may match under some target reading (screened score within
``ln(1.5 * 1.1)`` and a first-update / end ratio of sigma_x of at least ``0.9 * 2``, both
necessary), the ``top`` best by the primary score and the ``top`` best among those that may show
the decrease, the 3 best of each target reading, and the hand-chosen reading of
``config/paper_a.yaml`` at issue #12 (:data:`TODAY`).  ``screen_check`` reports the screen's largest deviation on the recomputed rows.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from insar_metrology.core import kalman, paper_a
from insar_metrology.core.config import ScenarioConfig, load_scenario
from insar_metrology.core.configtools import ConfigError, SubParsers, replace_path
from insar_metrology.core.estimator import FilterModel, initial_covariance
from insar_metrology.core.frames import ARCSEC

__all__ = ['PRINTED', 'PAPER_TARGETS', 'LENGTH_UNITS', 'ANGLE_UNITS', 'MODAL_PREFIXES', 'Q_BASES',
           'IMAGE_UNITS', 'PIXEL_PITCH_M', 'FOCAL_LENGTHS_M', 'GROUPS', 'FAMILY_SIZE', 'Reading',
           'family', 'TODAY', 'TARGET_READINGS', 'figures', 'score', 'closeness', 'decrease_visible',
           'riccati_history', 'riccati_power', 'score_family', 'monte_carlo', 'reading_yaml',
           'add_reading_command', 'MATCH_FACTOR', 'DECREASE_RATIO', 'SETTLE_WINDOW_S']

# --------------------------------------------------------------------------------------------
# the printed numbers (paper A, section 5.1), unit-free
# --------------------------------------------------------------------------------------------
PRINTED = {
    'P0_pos': 1e-5, 'P0_att': 1e-4, 'P0_modal': 1e-4,       # P0 = diag(1e-5 I3, 1e-4 I3, 1e-4 I10)
    'Thr_pos': 1e-6, 'Thr_att': 1e-4,                       # Thr = diag(1e-6 I3, 1e-4 I3)
    'rho_amp': 0.0, 'rho_rate': 1e-4,                       # rho = diag(0, 1e-4, 0, 1e-4, ...)
    'R_camera': 1e-6, 'R_laser': 1e-6,                      # R = diag(1e-6 I6, 1e-6 I3)
    'dt_s': 0.05, 'duration_s': 100.0,                      # "sampling period 0.05 s", "100 s"
}

# the paper's results (section 5.2, core.paper_a): x error [mm], length error [mm], pointing [arcsec]
PAPER_TARGETS = {'x_mm': paper_a.FIG4_X_ERROR_M * 1e3, 'length_mm': paper_a.FIG5_LENGTH_ERROR_M * 1e3,
                 'mu_arcsec': paper_a.FIG6_POINTING_ERROR_RAD / ARCSEC}
MATCH_FACTOR = 1.5                 # "within a factor 1.5" of every target (issue #12)

# units: the SI value of one unit (variances scale by its square)
LENGTH_UNITS = {'m': 1.0, 'mm': 1e-3, 'um': 1e-6}
ANGLE_UNITS = {'rad': 1.0, 'mrad': 1e-3, 'arcsec': ARCSEC}
MODAL_PREFIXES = {'1': 1.0, 'milli': 1e-3, 'micro': 1e-6}   # of m, m/s (bending), rad, rad/s (torsion)
Q_BASES = {'step': 'per_step', 'second': 'continuous'}      # -> MastConfig.noise_spec
PIXEL_PITCH_M = 10e-6              # stated pixel pitch of the 'px' image-plane unit
IMAGE_UNITS = {'m': 1.0, 'mm': 1e-3, 'um': 1e-6, 'px': PIXEL_PITCH_M, 'f': None}   # 'f': x/f units
FOCAL_LENGTHS_M = (0.05, 0.1, 0.2, 0.5, 1.0)

GROUPS = (('p0_pos', tuple(LENGTH_UNITS)), ('p0_att', tuple(ANGLE_UNITS)),
          ('p0_modal', tuple(MODAL_PREFIXES)), ('thr_pos', tuple(LENGTH_UNITS)),
          ('thr_att', tuple(ANGLE_UNITS)), ('rho_modal', tuple(MODAL_PREFIXES)),
          ('q_basis', tuple(Q_BASES)), ('image', tuple(IMAGE_UNITS)),
          ('focal_m', FOCAL_LENGTHS_M), ('laser', tuple(LENGTH_UNITS)))
FAMILY_SIZE = math.prod(len(c) for _, c in GROUPS)


@dataclass(frozen=True)
class Reading:
    """One reading of paper A's printed numbers: a unit per group (see the module docstring)."""

    p0_pos: str
    p0_att: str
    p0_modal: str
    thr_pos: str
    thr_att: str
    rho_modal: str
    q_basis: str
    image: str
    focal_m: float
    laser: str

    def __post_init__(self) -> None:
        for name, choices in GROUPS:
            if getattr(self, name) not in choices:
                raise ConfigError(f'reading.{name}: {getattr(self, name)!r} is not one of '
                                  f'{", ".join(map(str, choices))}')

    @property
    def name(self) -> str:
        """Compact label, e.g. ``P0 m,rad,1 | Thr m,rad /step | rho 1 | cam mm f0.5 | laser m``."""
        return (f'P0 {self.p0_pos},{self.p0_att},{self.p0_modal} | Thr {self.thr_pos},{self.thr_att} '
                f'/{self.q_basis} | rho {self.rho_modal} | cam {self.image} f{self.focal_m:g} | '
                f'laser {self.laser}')

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    # the SI values of this reading ------------------------------------------------------
    def centroid_sigma_m(self) -> float:
        """Camera centroid sigma on the focal plane [m]: sqrt(R_camera) in the image unit."""
        unit = IMAGE_UNITS[self.image]
        unit_m = self.focal_m if unit is None else unit
        return math.sqrt(PRINTED['R_camera']) * unit_m

    def si_values(self) -> dict:
        """The SI configuration values of this reading (keys: dotted config paths)."""
        Lt, At = LENGTH_UNITS[self.thr_pos], ANGLE_UNITS[self.thr_att]
        Mr = MODAL_PREFIXES[self.rho_modal]
        Lp, Ap, Mp = LENGTH_UNITS[self.p0_pos], ANGLE_UNITS[self.p0_att], MODAL_PREFIXES[self.p0_modal]
        return {
            'mast.noise_spec': Q_BASES[self.q_basis],
            'mast.thermal_var': (PRINTED['Thr_pos'] * Lt ** 2,) * 3 + (PRINTED['Thr_att'] * At ** 2,) * 3,
            'mast.modal_var': (PRINTED['rho_amp'] * Mr ** 2, PRINTED['rho_rate'] * Mr ** 2) * 5,
            'initial.bias_pos_var_m2': PRINTED['P0_pos'] * Lp ** 2,
            'initial.bias_att_var_rad2': PRINTED['P0_att'] * Ap ** 2,
            'initial.modal_var': PRINTED['P0_modal'] * Mp ** 2,
            'camera.focal_length_m': float(self.focal_m),
            'camera.centroid_sigma_m': self.centroid_sigma_m(),
            'laser.sigma_m': math.sqrt(PRINTED['R_laser']) * LENGTH_UNITS[self.laser],
            'simulation.dt_s': PRINTED['dt_s'],
            'simulation.duration_s': PRINTED['duration_s'],
            'simulation.measurement_model': 'linear',
        }

    def to_config(self, base: ScenarioConfig, name: str = 'paper_a') -> ScenarioConfig:
        """``base`` (geometry, mast frequencies, seeds...) with this reading's SI values."""
        cfg = replace_path(base, 'name', name, source='reading')
        for key, value in self.si_values().items():
            cfg = replace_path(cfg, key, value, source=f'reading {self.name}')
        return cfg


def family() -> list[Reading]:
    """Every reading of the family, in ``itertools.product`` order of :data:`GROUPS`."""
    names = [n for n, _ in GROUPS]
    return [Reading(**dict(zip(names, combo))) for combo in itertools.product(*(c for _, c in GROUPS))]


# the hand-chosen reading of config/paper_a.yaml at issue #12 (README, "Paper A unit reading")
TODAY = Reading(p0_pos='m', p0_att='rad', p0_modal='1', thr_pos='m', thr_att='rad', rho_modal='1',
                q_basis='step', image='mm', focal_m=0.5, laser='m')


def _default_base() -> ScenarioConfig:
    from insar_metrology.core.resources import config_path

    return load_scenario(config_path('paper_a.yaml'))


# --------------------------------------------------------------------------------------------
# figures, score and Fig. 4's decrease
# --------------------------------------------------------------------------------------------
# target readings: (statistic multiplier, how the three components are summarised)
TARGET_READINGS = {
    '3sigma-max': (3.0, 'max'),      # primary: envelope of an error trace, largest component
    '3sigma-rms': (3.0, 'rms'),      # envelope, RMS over the three components
    '1sigma-max': (1.0, 'max'),      # RMS error, largest of the three components
    '1sigma-rms': (1.0, 'rms'),      # RMS error, RMS over the three components
}
PRIMARY = '3sigma-max'

# Fig. 4, "the error after estimation shows a decreasing trend and finally reaches a stable value"
DECREASE_RATIO = 2.0               # sigma_x after the first update / sigma_x at 100 s, at least
SETTLE_TOL = 0.10                  # settled: within 10 % of the value at 100 s
SETTLE_WINDOW_S = (5.0, 80.0)      # the settling time must lie in this window [s]


def figures(sig6: np.ndarray, target: str = PRIMARY) -> np.ndarray:
    """
    The three figures ``[x mm, length mm, mu arcsec]`` from the 1-sigma of ``[dm (m); mu (rad)]``
    (..., 6), under a target reading of :data:`TARGET_READINGS`.
    """
    if target not in TARGET_READINGS:
        raise ConfigError(f'target reading {target!r}: expected one of {", ".join(TARGET_READINGS)}')
    k, how = TARGET_READINGS[target]
    sig6 = np.asarray(sig6, dtype=float)
    agg = (lambda s: s.max(axis=-1)) if how == 'max' else (lambda s: np.sqrt(np.mean(s ** 2, axis=-1)))
    return np.stack([k * sig6[..., 0] * 1e3, k * agg(sig6[..., :3]) * 1e3,
                     k * agg(sig6[..., 3:]) / ARCSEC], axis=-1)


def score(fig: np.ndarray) -> np.ndarray:
    """``max |ln(ours / paper)|`` over the three figures (..., 3) -> (...)."""
    paper = np.array([PAPER_TARGETS['x_mm'], PAPER_TARGETS['length_mm'], PAPER_TARGETS['mu_arcsec']])
    with np.errstate(divide='ignore', invalid='ignore'):
        r = np.abs(np.log(np.asarray(fig, dtype=float) / paper))
    return np.where(np.isfinite(r), r, np.inf).max(axis=-1)


def closeness(fig: np.ndarray) -> np.ndarray:
    """``sum |ln(ours / paper)|`` over the three figures: the tie-break of equal scores."""
    paper = np.array([PAPER_TARGETS['x_mm'], PAPER_TARGETS['length_mm'], PAPER_TARGETS['mu_arcsec']])
    with np.errstate(divide='ignore', invalid='ignore'):
        r = np.abs(np.log(np.asarray(fig, dtype=float) / paper))
    return np.where(np.isfinite(r), r, np.inf).sum(axis=-1)


def _rank_key(row: dict, target: str) -> tuple:
    """
    Matching readings first, then the score, the closeness, a visible decrease, the larger
    decrease ratio (ties of readings that differ only in P0), the family index.
    """
    f = row[target]
    return (not f['match'], round(f['score'], 6), round(f['closeness'], 6),
            not row['decrease']['visible'], -round(row['decrease']['ratio'], 6), row['index'])


def decrease_visible(sigma_x: np.ndarray, dt: float) -> dict:
    """
    Fig. 4's decrease, from the history of sigma_x after each update (K,), steps 1..K.

    ``ratio`` = sigma_x after the first update / sigma_x at the end; ``settle_s`` = the time
    after which sigma_x stays within 10 % of its end value; the decrease is *visible* when
    ``ratio >= 2`` (a decrease, by more than the spread of one trace about its sigma) and
    ``5 s <= settle_s <= 80 s`` (a trend over at least 5 % of the paper's 100 s axis, not a
    one-step drop, and a stable value over at least its last 20 %).
    """
    s = np.asarray(sigma_x, dtype=float)
    end = s[-1]
    ratio = float(s[0] / end)
    out = np.nonzero(np.abs(s / end - 1.0) > SETTLE_TOL)[0]
    settle = 0.0 if out.size == 0 else float((out[-1] + 2) * dt)   # step index i is t = (i+1) dt
    visible = ratio >= DECREASE_RATIO and SETTLE_WINDOW_S[0] <= settle <= SETTLE_WINDOW_S[1]
    return {'ratio': ratio, 'settle_s': settle, 'visible': bool(visible)}


# --------------------------------------------------------------------------------------------
# covariance recursion: exact (core's batched filter) and the doubling screen
# --------------------------------------------------------------------------------------------
def riccati_history(Phi: np.ndarray, Q: np.ndarray, H: np.ndarray, R: np.ndarray, P0: np.ndarray,
                    steps: int, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    Paper A's filter covariance over ``steps`` steps for B systems at once: per step
    ``P = Phi P Phi^T + Q`` then the Joseph-form update with all nine rows
    (:func:`kalman.predict_batch`, :func:`kalman.update_batch`; the camera-then-laser sequence
    of the simulation gives the same posterior, R being block diagonal).

    :param Phi, Q: (B, 16, 16); :param H: (B, 9, 16); :param R: (B, 9, 9); :param P0: (B, 16, 16).
    :param rows: (r, 16) linear functionals whose 1-sigma is recorded at every step (e.g. eq. 8's
        rows of T).
    :return: ``(sigma (steps, B, r), P_post at the last step (B, 16, 16))``.
    """
    B, n = P0.shape[0], P0.shape[-1]
    X = np.zeros((B, n))
    Z = np.zeros((B, H.shape[1]))
    P = np.array(P0, dtype=float)
    sig = np.zeros((steps, B, rows.shape[0]))
    for k in range(steps):
        _, P = kalman.predict_batch(X, P, Phi, Q)
        P = kalman.update_batch(X, P, Z, H, R).P
        sig[k] = np.sqrt(np.maximum(np.einsum('ri,bij,rj->br', rows, P, rows), 0.0))
    return sig, P


def _t(A: np.ndarray) -> np.ndarray:
    return np.swapaxes(A, -1, -2)


def _compose(m1, m2):
    """
    The Riccati map ``m1`` after ``m2``; a map ``(A, G, W)`` is ``X -> W + A X (I + G X)^-1 A^T``
    (one step: ``A = Phi``, ``G = H^T R^-1 H``, ``W = Q`` on the prior covariance).
    """
    A1, G1, W1 = m1
    A2, G2, W2 = m2
    I = np.eye(A1.shape[-1])
    M = I + W2 @ G1
    MA2 = np.linalg.solve(M, A2)
    A = A1 @ MA2
    G = kalman.symmetrise(G2 + _t(A2) @ G1 @ MA2)
    W = kalman.symmetrise(W1 + A1 @ W2 @ np.linalg.solve(_t(M), _t(A1)))
    return A, G, W


def riccati_power(Phi: np.ndarray, Q: np.ndarray, H: np.ndarray, R: np.ndarray, k: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The k-step Riccati map of the prior covariance, by doubling (batched over a leading axis)."""
    G = kalman.symmetrise(_t(H) @ np.linalg.solve(R, H))
    base, out = (Phi, G, Q), None
    while k:
        if k & 1:
            out = base if out is None else _compose(base, out)
        k >>= 1
        if k:
            base = _compose(base, base)
    return out


def _apply(m, X: np.ndarray) -> np.ndarray:
    A, G, W = m
    Y = kalman.symmetrise(np.linalg.solve(np.eye(X.shape[-1]) + X @ G, X))
    return kalman.symmetrise(W + A @ Y @ _t(A))


# --------------------------------------------------------------------------------------------
# the family's table
# --------------------------------------------------------------------------------------------
def _systems(readings: Sequence[Reading], base: ScenarioConfig):
    """
    The distinct matrices of the readings, each from :class:`FilterModel` of a representative
    reading's scenario: ``Phi, Q`` per process-noise key (Thr, rho, time basis), ``H`` per focal
    length, ``R`` per (image unit, f, laser), ``P0`` per P0 key.  Returns per reading the index
    of its ``(Phi, Q, H, R)`` system and of its P0, the system stacks, the P0 stack and eq. (8)'s T.
    """
    keys = {
        'q': lambda r: (r.thr_pos, r.thr_att, r.rho_modal, r.q_basis),
        'h': lambda r: (r.focal_m,),
        'r': lambda r: (r.image, r.focal_m, r.laser),
        'p0': lambda r: (r.p0_pos, r.p0_att, r.p0_modal),
    }
    found: dict = {k: {} for k in keys}
    mats: dict = {k: [] for k in keys}
    idx = {k: np.zeros(len(readings), dtype=int) for k in keys}
    T = None
    for j, r in enumerate(readings):
        for k, key in keys.items():
            kk = key(r)
            if kk not in found[k]:
                cfg = r.to_config(base)
                if k == 'p0':
                    mats[k].append(initial_covariance(cfg))
                else:
                    fm = FilterModel.from_config(cfg)
                    T = fm.mast.T
                    mats[k].append(fm.discretise(cfg.simulation.dt_s) if k == 'q'
                                   else fm.meas.H0 if k == 'h' else fm.R)
                found[k][kk] = len(mats[k]) - 1
            idx[k][j] = found[k][kk]
    combo = np.stack([idx['q'], idx['h'], idx['r']], axis=1)
    uniq, si = np.unique(combo, axis=0, return_inverse=True)
    Phis = np.array([m[0] for m in mats['q']])
    Qs = np.array([m[1] for m in mats['q']])
    Hs, Rs = np.array(mats['h']), np.array(mats['r'])
    stack = [Phis[uniq[:, 0]], Qs[uniq[:, 0]], Hs[uniq[:, 1]], Rs[uniq[:, 2]]]
    return si.ravel(), idx['p0'], stack, np.array(mats['p0']), T


def _sig6(P: np.ndarray, T: np.ndarray) -> np.ndarray:
    return np.sqrt(np.maximum(np.einsum('ri,...ij,rj->...r', T, P, T), 0.0))


def _screen(si, pi, stack, p0s, T, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """
    Doubling screen of every reading: the 1-sigma of ``[dm; mu]`` after the last update (N, 6)
    and sigma_x after the first update (N,) (exact: one predict and one update).
    """
    Phi, Q, H, R = stack
    G = kalman.symmetrise(_t(H) @ np.linalg.solve(R, H))
    power = riccati_power(Phi, Q, H, R, steps - 1)
    out = np.zeros((si.size, 6))
    first = np.zeros(si.size)
    I = np.eye(Phi.shape[-1])
    for p in range(p0s.shape[0]):
        sel = np.nonzero(pi == p)[0]
        s = si[sel]
        P1 = kalman.symmetrise(Phi[s] @ p0s[p] @ _t(Phi[s]) + Q[s])          # prior at step 1
        post1 = kalman.symmetrise(np.linalg.solve(I + P1 @ G[s], P1))
        first[sel] = _sig6(post1, T)[:, 0]
        Pk = _apply(tuple(a[s] for a in power), P1)                           # prior at step K
        post = kalman.symmetrise(np.linalg.solve(I + Pk @ G[s], Pk))
        out[sel] = _sig6(post, T)
    return out, first


def _summary(row: dict, target: str) -> dict:
    return {'reading': row['reading'], 'units': row['units'], 'rank': row['rank'],
            'family_rank': row['family_rank'], **row[target],
            'decrease': row['decrease']}


def _check_rates(base: ScenarioConfig) -> None:
    for sensor in ('camera', 'laser'):            # the recursion updates both sensors every step
        rate = getattr(base, sensor).rate_hz
        if abs(rate * PRINTED['dt_s'] - 1.0) > 1e-9:
            raise ConfigError(f'{sensor}.rate_hz: the reading study runs paper A\'s filter with every sensor '
                              f'at 1 / dt = {1 / PRINTED["dt_s"]:g} Hz, got {rate:g} Hz')


def _pick(readings: Sequence[Reading], scores_screen: dict, may_decrease: np.ndarray, top: int,
          extra: Sequence[Reading]) -> np.ndarray:
    """
    The readings recomputed exactly: every reading that may match under some target reading
    (screened score within the factor, with a 10 % margin), the `top` best by the primary score,
    the `top` best of those that may show Fig. 4's decrease (first-update / end ratio >=
    DECREASE_RATIO, necessary for it), the 3 best of each target reading, and ``extra``.
    """
    pick = set()
    for t, sc in scores_screen.items():
        pick |= set(np.nonzero((sc <= math.log(MATCH_FACTOR * 1.1)) & may_decrease)[0].tolist())
        order = np.argsort(sc, kind='stable')
        pick |= set(order[:3].tolist())
        pick |= set(order[may_decrease[order]][:3].tolist())
    order = np.argsort(scores_screen[PRIMARY], kind='stable')
    pick |= set(order[:top].tolist())
    pick |= set(order[may_decrease[order]][:top].tolist())
    index = {r: j for j, r in enumerate(readings)}
    pick |= {index[r] for r in extra if r in index}
    return np.array(sorted(pick))


def _exact_history(si: np.ndarray, pi: np.ndarray, stack: tuple, p0s: np.ndarray, T: np.ndarray,
                   pick: np.ndarray, steps: int, chunk: int) -> np.ndarray:
    """The exact Riccati sigma history (steps, picked, 6) of the picked readings, in chunks."""
    Phi, Q, H, R = stack
    sig_hist = np.zeros((steps, pick.size, 6))
    for c in range(0, pick.size, chunk):
        sel = pick[c:c + chunk]
        s = si[sel]
        sig_hist[:, c:c + chunk], _ = riccati_history(Phi[s], Q[s], H[s], R[s], p0s[pi[sel]], steps, T)
    return sig_hist


def _row(reading: Reading, idx: int, sig_x_hist: np.ndarray, sig6: np.ndarray) -> dict:
    """One ranked row: the reading's end-of-run figures under every target reading."""
    dec = decrease_visible(sig_x_hist, PRINTED['dt_s'])
    row = {'reading': reading.name, 'units': reading.as_dict(), 'index': int(idx),
           'sigma_dm_mm': [float(v) for v in sig6[:3] * 1e3],
           'sigma_mu_arcsec': [float(v) for v in sig6[3:] / ARCSEC],
           'decrease': dec, 'today': reading == TODAY}
    for t in TARGET_READINGS:
        fig = figures(sig6, t)
        sc = float(score(fig))
        row[t] = {'x_mm': float(fig[0]), 'length_mm': float(fig[1]), 'mu_arcsec': float(fig[2]),
                  'score': sc, 'closeness': float(closeness(fig)),
                  'match': bool(sc <= math.log(MATCH_FACTOR) and dec['visible'])}
    row['score'] = row[PRIMARY]['score']
    row['match'] = row[PRIMARY]['match']
    row['closeness'] = row[PRIMARY]['closeness']
    return row


def _alternatives(rows: list[dict], scores_screen: dict) -> dict:
    """Per target reading: matches, figures within the factor over the family, the best rows."""
    alternatives = {}
    for t in TARGET_READINGS:
        ranked = sorted(rows, key=lambda r: _rank_key(r, t))
        with_decrease = [r for r in ranked if r['decrease']['visible']]
        alternatives[t] = {
            'matches': int(sum(r[t]['match'] for r in rows)),
            # over the whole family (the screen, exact to a few 1e-12 on the recomputed rows)
            'figures_within': int(np.sum(scores_screen[t] <= math.log(MATCH_FACTOR))),
            'best': _summary(ranked[0], t),
            'best_with_decrease': _summary(with_decrease[0], t) if with_decrease else None}
    return alternatives


def score_family(base: ScenarioConfig | None = None, readings: Sequence[Reading] | None = None,
                 top: int = 15, extra: Sequence[Reading] = (TODAY,), chunk: int = 128) -> dict:
    """
    Score a family of readings (default: all of :func:`family`).

    :return: dict with ``rows`` (the exactly recomputed readings, ranked: matching readings first,
        then by primary score), ``screened`` (count), ``family_size``, ``alternatives`` (per
        target reading: count of matches and best row), ``screen_check`` (largest relative
        deviation of the screen from the exact recursion on the recomputed rows).
    """
    base = _default_base() if base is None else base
    _check_rates(base)
    readings = family() if readings is None else list(readings)
    steps = int(round(PRINTED['duration_s'] / PRINTED['dt_s']))
    si, pi, stack, p0s, T = _systems(readings, base)
    sig_screen, sigx_first = _screen(si, pi, stack, p0s, T, steps)
    scores_screen = {t: score(figures(sig_screen, t)) for t in TARGET_READINGS}
    with np.errstate(divide='ignore', invalid='ignore'):
        may_decrease = sigx_first / sig_screen[:, 0] >= DECREASE_RATIO * (1 - 0.1)
    pick = _pick(readings, scores_screen, may_decrease, top, extra)
    sig_hist = _exact_history(si, pi, stack, p0s, T, pick, steps, chunk)
    rows = [_row(readings[idx], idx, sig_hist[:, j, 0], sig_hist[-1, j]) for j, idx in enumerate(pick)]
    rows.sort(key=lambda r: _rank_key(r, PRIMARY))
    screened = np.sort(scores_screen[PRIMARY])
    for rank, r in enumerate(rows, 1):
        r['rank'] = rank
        # position in the whole family by the screened primary score (ties share the best rank)
        r['family_rank'] = int(np.searchsorted(screened, r['score'] - 1e-6) + 1)
    dev = np.abs(sig_screen[pick] / sig_hist[-1] - 1.0)
    return {'family_size': len(readings), 'declared_size': FAMILY_SIZE, 'systems': len(stack[0]),
            'recomputed': int(pick.size), 'rows': rows, 'alternatives': _alternatives(rows, scores_screen),
            'primary': PRIMARY, 'paper': dict(PAPER_TARGETS), 'match_factor': MATCH_FACTOR,
            'screen_check': float(np.nanmax(dev)), 'steps': steps, 'dt_s': PRINTED['dt_s'],
            'sigma_x_history_best_mm': [float(v) for v in
                                        sig_hist[:, list(pick).index(rows[0]['index']), 0] * 1e3]}


# --------------------------------------------------------------------------------------------
# Monte Carlo confirmation
# --------------------------------------------------------------------------------------------
def monte_carlo(reading: Reading, base: ScenarioConfig | None = None, runs: int = 20, seed: int = 2010,
                settled_from_s: float = 80.0, measurement_model: str = 'linear') -> dict:
    """
    Seeded Monte Carlo of one reading through the batched simulation: the RMS over runs and the
    steps ``t >= settled_from_s`` of each component of ``[dm; mu]`` (eq. 8), beside the filter's
    own 1-sigma over the same steps (the covariance recursion along the same runs).
    """
    from insar_metrology.core.simulation import simulate

    base = _default_base() if base is None else base
    cfg = replace_path(reading.to_config(base), 'simulation.measurement_model', measurement_model,
                       source='monte_carlo')
    res = simulate(cfg, runs=runs, seed=seed, keep_runs=1)
    T = res.fm.mast.T
    keep = res.t >= settled_from_s
    keep[0] = False
    err = (res.x_filt[keep] - res.x_true[keep]) @ T.T                        # (k, N, 6)
    rms = np.sqrt(np.mean(err ** 2, axis=(0, 1)))
    sig = np.sqrt(np.mean(np.einsum('ri,kij,rj->kr', T, res.kept_P[keep, 0], T), axis=0))
    scale = np.r_[np.full(3, 1e3), np.full(3, 1.0 / ARCSEC)]
    rejected = {s: int((~a[1:]).sum()) for s, a in res.accepted.items()}
    return {'reading': reading.name, 'runs': runs, 'seed': seed, 'settled_from_s': settled_from_s,
            'measurement_model': measurement_model,
            'rms_mm_arcsec': [float(v) for v in rms * scale],
            'sigma_mm_arcsec': [float(v) for v in sig * scale],
            'ratio': [float(v) for v in rms / sig],
            'nees_mean': float(res.nees[1:].mean()), 'rejected': rejected,
            'samples': int(keep.sum()) * runs}


# --------------------------------------------------------------------------------------------
# the scenario file of a reading
# --------------------------------------------------------------------------------------------
def _yaml_float(x: float) -> str:
    """A float that YAML 1.1 (PyYAML) reads as a float: always with a decimal point."""
    text = f"{float(x):.15g}"
    mant, e, exp = text.partition('e')
    if '.' not in mant:
        mant += '.0'
    return mant + (f'e{int(exp)}' if e else '')


def reading_yaml(reading: Reading, row: dict, base: ScenarioConfig | None = None,
                 verdict: str = '', name: str = 'paper_a', which: str = 'ranks first') -> str:
    """
    A scenario / ROS 2 parameters file of ``reading``, commented with its table figures and
    ``verdict`` (comment lines, e.g. whether any reading of the family matches).

    :param name: the scenario name (``name:`` in the file).
    :param which: how the search chose it, for the header ("ranks first", ...).
    """
    base = _default_base() if base is None else base
    cfg = reading.to_config(base)
    p = row[PRIMARY]
    v = reading.si_values()
    fmt = lambda t: '[' + ', '.join(_yaml_float(x) for x in t) + ']'  # noqa: E731
    return f"""# Paper A (Wang, Wang, Yang 2010), section 5.1, values as printed, under the reading that the
# search of `insar-metrology study reading` {which} (docs/reproduction.md; issue #12).
# Written by `insar-metrology study reading --write ...`; do not edit by hand.
#
# This file is both a scenario (`insar-metrology simulate|run --config FILE`) and a ROS 2
# parameters file (`ros2 run insar_metrology <node> --ros-args --params-file FILE`): the `/**`
# block is read by every node, the `estimator` block by the estimator only.  The linear model
# `Z = H X + U` (eq. 16) is what the paper simulated; the exact sensors work under this reading
# too (`--set simulation.measurement_model=exact`).
#
# Reading (the paper prints no units; SI inside):
#   P0  = diag(1e-5 I3, 1e-4 I3, 1e-4 I10): positions in {reading.p0_pos}^2, attitudes in {reading.p0_att}^2,
#         modal states with prefix {reading.p0_modal} (bending m, m/s; torsion rad, rad/s)
#   Thr = diag(1e-6 I3, 1e-4 I3): positions {reading.thr_pos}^2, attitudes {reading.thr_att}^2, per {reading.q_basis}
#   rho = diag(0, 1e-4, ...): modal rates with prefix {reading.rho_modal}, per {reading.q_basis}
#   R   = diag(1e-6 I6, 1e-6 I3): camera in ({reading.image})^2 on the focal plane, f = {reading.focal_m:g} m
#         (the paper gives no focal length: the one free choice); laser in {reading.laser}^2
#   omega in Hz ("of the order of 0.1 Hz"), w_i = 2 pi f_i.
# Rank {row['family_rank']} of {FAMILY_SIZE} readings (covariance recursion over the paper's 100 s; figures: 3 sigma at
# t = 100 s, largest component): x {p['x_mm']:.3g} mm (paper ~0.2), length {p['length_mm']:.3g} mm (~2),
# mu {p['mu_arcsec']:.3g} arcsec (~3); sigma_x falls by x{row['decrease']['ratio']:.3g} from the first update
# and settles (10 %) at {row['decrease']['settle_s']:.3g} s; score max|ln ratio| = {p['score']:.3f}.
# 1 sigma at t = 100 s: dm = {', '.join(f'{x:.3g}' for x in row['sigma_dm_mm'])} mm (ICS x, y, z),
# mu = {', '.join(f'{x:.3g}' for x in row['sigma_mu_arcsec'])} arcsec (OCS x, y, z)
# (the three figures {'' if p['score'] <= math.log(MATCH_FACTOR) else 'NOT '}within a factor {MATCH_FACTOR}; Fig. 4's decrease
# {'' if row['decrease']['visible'] else 'NOT '}visible: {'a match' if p['match'] else 'no match'}).
{''.join('# ' + line + chr(10) for line in verdict.splitlines())}/**:
  ros__parameters:
    name: {name}
    simulation:
      duration_s: {cfg.simulation.duration_s}        # "simulation time 100 s"
      dt_s: {cfg.simulation.dt_s}               # "sampling period 0.05 s"
      measurement_model: linear
      seed: {cfg.simulation.seed}
      settle_s: {cfg.simulation.settle_s}
    mast:
      length_m: {cfg.mast.length_m}
      frequencies_hz: {fmt(cfg.mast.frequencies_hz)}
      damping: {fmt(cfg.mast.damping)}
      noise_spec: {v['mast.noise_spec']}
      thermal_var: {fmt(v['mast.thermal_var'])}   # Thr = diag(1e-6 I3, 1e-4 I3)
      modal_var: {fmt(v['mast.modal_var'])}   # rho
    camera:
      rate_hz: {cfg.camera.rate_hz}
      focal_length_m: {_yaml_float(v['camera.focal_length_m'])}
      centroid_sigma_m: {_yaml_float(v['camera.centroid_sigma_m'])}   # R camera entries 1e-6 {reading.image}^2
      fov_half_angle_rad: {cfg.camera.fov_half_angle_rad}
    laser:
      rate_hz: {cfg.laser.rate_hz}
      sigma_m: {_yaml_float(v['laser.sigma_m'])}             # R laser entries 1e-6 {reading.laser}^2
    initial:
      bias_pos_var_m2: {_yaml_float(v['initial.bias_pos_var_m2'])}   # P0 = diag(1e-5 I3, 1e-4 I3, 1e-4 I10)
      bias_att_var_rad2: {_yaml_float(v['initial.bias_att_var_rad2'])}
      modal_var: {_yaml_float(v['initial.modal_var'])}
      truth_from_prior: {str(cfg.initial.truth_from_prior).lower()}   # the estimate starts at X0 = 0 as in the paper; the truth ~ N(0, P0)
/**/estimator:               # any namespace (/side1/estimator too): rcl's wildcard
  ros__parameters:
    filter:
      kind: {cfg.filter.kind}
"""


# --------------------------------------------------------------------------------------------
# CLI: insar-metrology study reading
# --------------------------------------------------------------------------------------------
def _print_table(res: dict, top: int) -> None:
    p = res['paper']
    print(f"paper A unit reading: {res['family_size']} readings (declared product {res['declared_size']}), "
          f"{res['systems']} distinct (Phi, Q, H, R); {res['recomputed']} recomputed exactly "
          f"(screen deviation <= {res['screen_check']:.2g} on those)")
    print(f"targets ({PRIMARY}: 3 sigma at t = 100 s, largest component): x {p['x_mm']} mm, length {p['length_mm']} mm, "
          f"mu {p['mu_arcsec']} arcsec; match: all within x{res['match_factor']} and Fig. 4's decrease "
          f"visible (ratio >= {DECREASE_RATIO:g}, settles in {SETTLE_WINDOW_S[0]:g}-{SETTLE_WINDOW_S[1]:g} s)")
    head = (f"{'rank':>4} {'family':>6}  {'reading':<70} {'x mm':>8} {'/0.2':>6} {'len mm':>8} {'/2':>6} "
            f"{'mu asec':>8} {'/3':>6} {'decr':>6} {'settle':>7} {'vis':>4} {'score':>6} {'match':>5}")
    print(head)
    shown = [r for r in res['rows'] if r['rank'] <= top]
    shown += [r for r in res['rows'] if r['today'] and r['rank'] > top]
    for r in shown:
        f = r[PRIMARY]
        d = r['decrease']
        tag = '  <- hand-chosen (config/paper_a.yaml at issue #12)' if r['today'] else ''
        print(f"{r['rank']:>4} {r['family_rank']:>6}  {r['reading']:<70} {f['x_mm']:8.3g} {f['x_mm'] / p['x_mm']:6.2f} "
              f"{f['length_mm']:8.3g} {f['length_mm'] / p['length_mm']:6.2f} {f['mu_arcsec']:8.3g} "
              f"{f['mu_arcsec'] / p['mu_arcsec']:6.2f} {d['ratio']:6.2f} {d['settle_s']:6.2f}s "
              f"{'yes' if d['visible'] else 'no':>4} {f['score']:6.3f} {'yes' if f['match'] else 'no':>5}{tag}")
    print('by target reading: readings whose three figures are within the factor / that also show the '
          'decrease; the closest reading, and the closest with the decrease visible:')
    for t, a in res['alternatives'].items():
        print(f"  {t:<11} figures within x{res['match_factor']}: {a['figures_within']}, matches: {a['matches']}")
        for label, b in (('closest', a['best']), ('closest with decrease', a['best_with_decrease'])):
            if b is None:
                print(f'    {label}: none')
                continue
            d = b['decrease']
            print(f"    {label + ':':<23} {b['reading']}: x {b['x_mm']:.3g} mm, length {b['length_mm']:.3g} mm, "
                  f"mu {b['mu_arcsec']:.3g} arcsec, score {b['score']:.3f}; decrease x{d['ratio']:.3g}, "
                  f"settles {d['settle_s']:.3g} s")


def _verdict(res: dict) -> str:
    """The table's conclusion in words (printed and written into the scenario file)."""
    alt = res['alternatives']
    matches = {t: a['matches'] for t, a in alt.items()}
    if any(matches.values()):
        return 'Matching readings per target reading: ' + ', '.join(f'{t} {n}' for t, n in matches.items())
    b = alt[PRIMARY]['best_with_decrease']
    text = (f"No reading of the {res['family_size']} matches all three figures within a factor "
            f"{res['match_factor']}\nwith Fig. 4's decrease visible, under any of the "
            f"{len(alt)} target readings.")
    if b is not None:
        text += (f"\nClosest with the decrease visible (rank {b['family_rank']} of the family): {b['reading']}:\n  x {b['x_mm']:.3g} mm, "
                 f"length {b['length_mm']:.3g} mm, mu {b['mu_arcsec']:.3g} arcsec (score {b['score']:.3f}).")
    return text


def _study_reading(args: argparse.Namespace) -> int:
    if args.top < 1:
        raise ConfigError(f'--top: must be >= 1, got {args.top}')
    if args.runs < 0:
        raise ConfigError(f'--runs: must be >= 0, got {args.runs}')
    base = load_scenario(args.config) if args.config else _default_base()
    res = score_family(base, top=args.top)
    best = res['rows'][0]
    best_reading = Reading(**best['units'])
    if args.runs:
        confirm = [best['units']]
        alt = res['alternatives'][PRIMARY]['best_with_decrease']
        if alt is not None and alt['units'] != best['units']:
            confirm.append(alt['units'])
        if args.today and TODAY.as_dict() not in confirm:
            confirm.append(TODAY.as_dict())
        res['monte_carlo'] = [monte_carlo(Reading(**u), base, runs=args.runs, seed=args.seed)
                              for u in confirm]
        if args.exact:
            res['exact_sensors'] = monte_carlo(best_reading, base, runs=args.runs, seed=args.seed,
                                               measurement_model='exact')
    if args.write:
        Path(args.write).write_text(reading_yaml(best_reading, best, base, verdict=_verdict(res)))
        res['written'] = args.write
    if args.write_decreasing:
        alt = res['alternatives'][PRIMARY]['best_with_decrease']
        if alt is None:
            raise ConfigError('--write-decreasing: no reading of the family shows the decrease')
        row = next(r for r in res['rows'] if r['units'] == alt['units'])
        Path(args.write_decreasing).write_text(reading_yaml(
            Reading(**alt['units']), row, base, verdict=_verdict(res), name='paper_a_decreasing',
            which="ranks first among the readings whose Fig. 4 x error visibly decreases"))
        res['written_decreasing'] = args.write_decreasing
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    _print_table(res, args.top)
    print(_verdict(res))
    for mc in res.get('monte_carlo', []) + ([res['exact_sensors']] if 'exact_sensors' in res else []):
        print(f"Monte Carlo ({mc['measurement_model']} sensors) {mc['reading']}: {mc['runs']} runs, seed "
              f"{mc['seed']}, t >= {mc['settled_from_s']:g} s")
        print('  component        dm_x    dm_y    dm_z [mm]   mu_x    mu_y    mu_z [arcsec]')
        print('  MC RMS       ' + ' '.join(f'{v:7.4g}' for v in mc['rms_mm_arcsec']))
        print('  filter sigma ' + ' '.join(f'{v:7.4g}' for v in mc['sigma_mm_arcsec']))
        print('  RMS / sigma  ' + ' '.join(f'{v:7.3f}' for v in mc['ratio'])
              + f"   (NEES mean {mc['nees_mean']:.2f} of 16; gate rejections {mc['rejected']})")
    for key in ('written', 'written_decreasing'):
        if key in res:
            print(f'wrote {res[key]}')
    return 0


def add_reading_command(study_subparsers: SubParsers) -> None:
    """Register ``study reading`` on the ``study`` sub-parsers."""
    p = study_subparsers.add_parser('reading', help="search paper A's unit readings against its "
                                                    'stated results (ranked table)')
    p.add_argument('--config', help='base scenario for geometry and mast (default: shipped paper_a.yaml)')
    p.add_argument('--top', type=int, default=15, help='rows to print (default 15)')
    p.add_argument('--runs', type=int, default=20,
                   help='Monte Carlo runs of the rank-1 reading and of the closest reading with the '
                        'decrease visible (default 20; 0: none)')
    p.add_argument('--today', action='store_true',
                   help='also run the hand-chosen reading (config/paper_a.yaml at issue #12)')
    p.add_argument('--seed', type=int, default=2010, help='Monte Carlo seed (default 2010)')
    p.add_argument('--exact', action='store_true', help='also run the best reading with exact sensors')
    p.add_argument('--write', metavar='PATH.yaml', help='write the best reading as a scenario file')
    p.add_argument('--write-decreasing', metavar='PATH.yaml',
                   help="write the best reading whose Fig. 4 x error visibly decreases as a scenario file")
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=_study_reading)
