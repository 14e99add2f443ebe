"""
Metrology geometry of paper A (section 2, fig. 2): exact relations (1), (2), (6) and the
first-order error maps (3)-(5).

Frames (all right-handed; see README "Frames")::

    ICS  inboard antenna phase centre; x along-track, y cross-track (toward the mast), z normal
    OCS  outboard antenna phase centre; axes like ICS
    MT   mast tip; axes like OCS
    ATT  camera lens centre; y = optical axis, pointing at the outboard antenna (eq. 12)
    EDM  laser emitter centre (its output v is given in ATT axes, eq. 6)
    LED  LED marker plate centre; y normal to the plate, pointing away from the inboard antenna
    OCC  corner-cube face centre; axes like LED

Symbols (paper A), with the DCM convention of :mod:`insar_metrology.core.frames`:

    m  ICS origin -> OCS origin, ICS axes [m]       M = dcm_ocs_from_ics
    a  ICS origin -> ATT origin, ICS axes [m]       A = dcm_att_from_ics
    d  OCS origin -> LED origin, OCS axes [m]       D = dcm_led_from_ocs
    l  ATT origin -> LED origin, ATT axes [m]       L = dcm_led_from_att
    q  ATT origin -> EDM origin, ATT axes [m]
    u  LED origin -> OCC origin, LED axes [m]
    v  EDM origin -> OCC origin, ATT axes [m]

Angle errors follow paper A: a DCM ``X`` with angle error ``e`` becomes ``(I - e x) X``, so
``alpha`` (of A) is in ATT axes, ``lambda`` (of L) and ``delta`` (of D) are in LED axes, and the
pointing error ``mu`` (of M) is in OCS axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from insar_metrology.core.config import GeometryConfig
from insar_metrology.core.frames import dcm_from_rotvec, skew

__all__ = ['Geometry', 'baseline_vector', 'baseline_attitude', 'camera_view', 'laser_vector',
           'error_map_full', 'error_map_S', 'error_map_S_inv']


def baseline_vector(a: np.ndarray, A: np.ndarray, l: np.ndarray, L: np.ndarray, D: np.ndarray, d: np.ndarray) -> np.ndarray:
    """
    Baseline vector ``m = a + A^-1 (l - L^-1 D d)`` (paper A eq. 1).

    :param a: ICS origin -> ATT origin, ICS axes, shape (3,) [m].
    :param A: dcm_att_from_ics, (3, 3).
    :param l: ATT origin -> LED origin, ATT axes, (3,) [m].
    :param L: dcm_led_from_att, (3, 3).
    :param D: dcm_led_from_ocs, (3, 3).
    :param d: OCS origin -> LED origin, OCS axes, (3,) [m].
    :return: m, ICS origin -> OCS origin in ICS axes, (3,) [m].
    """
    return a + A.T @ (l - L.T @ (D @ d))


def baseline_attitude(A: np.ndarray, L: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Baseline attitude ``M = D^-1 L A`` = dcm_ocs_from_ics (paper A eq. 2)."""
    return D.T @ L @ A


def camera_view(m: np.ndarray, M: np.ndarray, a: np.ndarray, A: np.ndarray, d: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    What the camera sees, ``(l, L)``, for an outboard pose ``(m, M)``: eqs (1)-(2) inverted,
    ``L = D M A^-1`` and ``l = A (m - a) + L^-1 D d``.

    :return: ``l`` (ATT axes, [m]) and ``L`` (dcm_led_from_att).
    """
    L = D @ M @ A.T
    l = A @ (m - a) + L.T @ (D @ d)
    return l, L


def laser_vector(q: np.ndarray, l: np.ndarray, L: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Laser vector ``v = -q + l + L^-1 u`` (paper A eq. 6): EDM -> OCC, ATT axes [m]."""
    return -q + l + L.T @ u


def error_map_full(a: np.ndarray, A: np.ndarray, l: np.ndarray, L: np.ndarray, D: np.ndarray, d: np.ndarray) -> dict[str, np.ndarray]:
    """
    First-order error maps (3) and (4) with respect to every error source.

    Sources, in this order: ``da`` (ICS, m), ``alpha`` (ATT, rad), ``dl`` (ATT, m),
    ``lambda`` (LED, rad), ``dd`` (OCS, m), ``delta`` (LED, rad).

    (3) ``dm = da + A^-1 [dl - L^-1 D dd + L^-1 (D d)x (lambda - delta) - (l - L^-1 D d)x alpha]``
    (4) ``mu = D^-1 (L alpha + lambda - delta)``

    :return: dict of source name -> (6, 3) block mapping it onto ``[dm (ICS, m); mu (OCS, rad)]``.
    """
    At, Lt, Dt = A.T, L.T, D.T
    Dd = D @ d
    r = l - Lt @ Dd                       # ATT origin -> OCS origin, ATT axes
    zero = np.zeros((3, 3))
    blocks = {
        'da': np.vstack([np.eye(3), zero]),
        'alpha': np.vstack([-At @ skew(r), Dt @ L]),
        'dl': np.vstack([At, zero]),
        'lambda': np.vstack([At @ Lt @ skew(Dd), Dt]),
        'dd': np.vstack([-At @ Lt @ D, zero]),
        'delta': np.vstack([-At @ Lt @ skew(Dd), -Dt]),
    }
    return blocks


def error_map_S(A: np.ndarray, L: np.ndarray, D: np.ndarray, d: np.ndarray) -> np.ndarray:
    """
    ``S`` of eq. (5): ``[dm; mu] = S [dl; lambda]`` with the structural errors set to zero,
    ``S = [[A^-1, A^-1 L^-1 (D d)x], [0, D^-1]]``, shape (6, 6).
    """
    S = np.zeros((6, 6))
    S[:3, :3] = A.T
    S[:3, 3:] = A.T @ L.T @ skew(D @ d)
    S[3:, 3:] = D.T
    return S


def error_map_S_inv(A: np.ndarray, L: np.ndarray, D: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``S^-1 = [[A, -L^-1 (D d)x D], [0, D]]`` (paper A, below eq. 17), shape (6, 6)."""
    Si = np.zeros((6, 6))
    Si[:3, :3] = A
    Si[:3, 3:] = -L.T @ skew(D @ d) @ D
    Si[3:, 3:] = D
    return Si


@dataclass(frozen=True)
class Geometry:
    """
    Nominal geometry as arrays (built from :class:`GeometryConfig`).

    ``markers`` (3, 3): marker ``j`` position in LED axes [m] (row j).  ``l``/``L`` are derived
    from the nominal baseline by :func:`camera_view`.
    """

    a: np.ndarray
    A: np.ndarray
    d: np.ndarray
    D: np.ndarray
    q: np.ndarray
    u: np.ndarray
    markers: np.ndarray
    m: np.ndarray
    M: np.ndarray
    l: np.ndarray
    L: np.ndarray

    @classmethod
    def from_config(cls, cfg: GeometryConfig) -> 'Geometry':
        a = np.array(cfg.a_ics_m, dtype=float)
        A = dcm_from_rotvec(np.array(cfg.rotvec_att_from_ics_rad))
        d = np.array(cfg.d_ocs_m, dtype=float)
        D = dcm_from_rotvec(np.array(cfg.rotvec_led_from_ocs_rad))
        m = np.array(cfg.m_ics_m, dtype=float)
        M = dcm_from_rotvec(np.array(cfg.rotvec_ocs_from_ics_rad))
        l, L = camera_view(m, M, a, A, d, D)
        return cls(a=a, A=A, d=d, D=D, q=np.array(cfg.q_att_m, dtype=float),
                   u=np.array(cfg.u_led_m, dtype=float),
                   markers=np.array(cfg.markers_led_m, dtype=float).reshape(3, 3), m=m, M=M, l=l, L=L)

    def perturbed(self, da: np.ndarray, alpha: np.ndarray, dd: np.ndarray, delta: np.ndarray) -> 'Geometry':
        """
        The geometry with structural errors applied (the truth): ``a + da``, ``(I - alpha x) A``
        made exact as ``dcm_from_rotvec(alpha) A``, ``d + dd``, ``dcm_from_rotvec(delta) D``.
        ``m``, ``M`` (the antenna pose) are unchanged; ``l``, ``L`` are recomputed.
        """
        a = self.a + np.asarray(da)
        A = dcm_from_rotvec(np.asarray(alpha)) @ self.A
        d = self.d + np.asarray(dd)
        D = dcm_from_rotvec(np.asarray(delta)) @ self.D
        l, L = camera_view(self.m, self.M, a, A, d, D)
        return Geometry(a=a, A=A, d=d, D=D, q=self.q, u=self.u, markers=self.markers,
                        m=self.m, M=self.M, l=l, L=L)

    @property
    def S(self) -> np.ndarray:
        return error_map_S(self.A, self.L, self.D, self.d)

    @property
    def S_inv(self) -> np.ndarray:
        return error_map_S_inv(self.A, self.L, self.D, self.d)
