"""
Paper B in the loop (issue #16): the dual-side baseline composed from the two live single-side
estimates and the star-sensor attitude, with the covariance of the budget.

Paper B: "双天线系统中两侧的基线测量系统相同 ... 主要包括安装在卫星本体的测量系统和星敏感器,以及安装在天线
平台端的靶标组" (in the dual-antenna system the baseline measurement systems of the two sides are the
same ... mainly the measurement system and star sensor on the satellite body, and the target group
on the antenna platform), the B and T frames at +-Y: paper A's camera and laser, once per side.
This module is the ROS-free core of the ``baseline_combiner`` node and of ``budget covariance
--measurement-from BAG``: it places each paper-A side on paper B's fitted B-T link, composes paper
B's eqs (1)-(4) with the live B-T poses and the live attitude ``R_OS``, and propagates the
estimators' covariances through the chain's Jacobians, plus the static terms of an allocation.

Placement of a side (:func:`placement`, :class:`SidePlacement`)
---------------------------------------------------------------
The single-side estimator publishes the pose of OCS in ICS: ``m_hat`` (ICS origin -> OCS origin,
ICS axes [m]) and the orientation of OCS in ICS (``q``, REP-103, ``dcm_ics_from_ocs =
dcm_from_quat(q)``), with a 6x6 covariance of ``[dm; theta]`` (REP-103 order, ``theta`` a small
turn of OCS in ICS axes: ``dcm_ics_from_ocs -> dcm_from_rotvec(theta)^T dcm_ics_from_ocs``,
``msgs_spec/topics.yaml`` ``baseline``).  The side sits in paper B's frames as::

    ICS axes in B:  C = dcm_b_from_ics       ICS origin in B: o = ics_origin_b_m
    OCS axes in T:  dcm_t_from_ocs           OCS origin = T origin (the target phase centre)

    T_BT = o + C m_hat                       (B axes, the translation of the B-T link)
    R_BT = dcm_b_from_t = C dcm_ics_from_ocs dcm_t_from_ocs^T

:func:`placement` chooses ``C`` so that the mast, ICS +y (where paper A's nominal ``m = (0, l, 0)``
points, ``core/config.py`` ``GeometryConfig.m_ics_m``; README "Mode shapes": the mast runs along
ICS +y), lies along the fitted ``T_BT`` of ``config/dual_side.yaml``: ``C`` is the smallest turn
that carries the y axis of a base frame onto ``T_BT / |T_BT|``, the base frame being B itself for
a link toward +Y_B and B yawed by 180 deg about z_B for a link toward -Y_B (so ICS z, the antenna
normal, stays near +z_B on both sides, and ICS x is along-track).  ``o = (|T_BT| - l) T_BT/|T_BT|``
puts the ICS origin on the B-T line (zero when the mast is the whole link).  ``dcm_t_from_ocs``
makes the nominal estimate (``m = (0, l, 0)``, the nominal ``M``) land exactly on the fitted link,
so the nominal estimate has zero link error.

The link error DOFs are those of the B-T link of ``config/dual_side.yaml``: translation in its
``translation_error_axes`` (``parent``: B axes, ``dt = T_BT' - T_BT``) and rotation in its
``rotation_error_axes`` (``euler``: the install angles perturbed, ``R_BT' = R_x(ax+th_x) R_y(ay+th_y)
R_z(az+th_z)``; ``child`` / ``parent``: :mod:`.chain`).  A turn ``theta`` of OCS in ICS axes is a
turn ``omega = C theta`` of T in B axes (``R_BT -> dcm_from_rotvec(C theta)^T R_BT``, exactly), so
the Jacobian of the link DOFs with respect to the estimator's ``[dm; theta]`` is block diagonal,
``G = blkdiag(C, A_e^-1 C)`` for ``parent`` / ``euler`` (``A_e``: the parent-axes axes of the three
install angles, :func:`euler_rate_axes`), exact for the translation and the ``parent`` / ``child``
rotations, first order for ``euler``.

Composition (paper B eqs 1-4), :class:`Composer`
------------------------------------------------
Paper B: ``S_O = R_OA S_A + T_OA`` with ``R_OA = R_OS R_SB R_BT R_TA'``, ``T_OA = R_OS R_SB R_BT
R_TA' T_A'A + R_OS R_SB R_BT T_TA' + R_OS R_SB T_BT + R_OS T_SB + T_OS`` (1); "空间基线为两侧天线相位中心
的矢量连线" (the baseline is the vector joining the two antennas' phase centres),
``T_A1A2 = T_OA1 - T_OA2`` (2); ``L = |T_A1A2|`` (3), ``J = atan(T_z / sqrt(T_x^2 + T_y^2))`` (4).  The live chain is :class:`~.chain.Chain` of the
geometry with the two B-T links replaced by the live B-T poses (:meth:`SidePlacement.live_link`) and
``R_OS`` by the star sensor's (:func:`live_geometry`); the static links S-B, T-A', A'-A stay nominal.
``b = T_A1A2`` is in O axes [m]; ``T_OS`` cancels from ``b``, ``R_OS`` does not (it turns ``b``:
``L`` does not depend on it, ``J`` does).

Covariance: with ``e = [side 1 [dm; theta] (6), side 2 (6), attitude phi (3)]`` (``phi`` a small turn
of S in O axes, ``R_OS -> dcm_from_rotvec(phi)^T R_OS``)::

    P_b = J_1 P_1 J_1^T + J_2 P_2 J_2^T + J_a P_a J_a^T + J_x diag(var_static) J_x^T      (3 x 3, m^2)
    J_i = dB_i G_i(live)       (dB_i: the live chain's d b / d(B_i-T_i DOFs), Chain.baseline_jacobian)
    J_a = -[b x]               (d b = phi x b: a turn of the whole chain about the O axes)
    J_x = Chain(live).baseline_jacobian()  (3 x 42)

``var_static`` is the allocation's DOF variance under its rule (:func:`.allocation.error_inputs`;
default ``physical``, sigma = 3-sigma value / 3, sources root-sum-square) with the **measurement**
source of the two B-T links removed (:func:`.allocation.scale_sources` by 0): the estimators now
supply that column.  The rule's systematic offset (``paper``: calibration) is added as a
covariance too: against the truth it is an error like the others.  ``sigma_L^2 = C_L P_b C_L^T``,
``sigma_J^2 = C_J P_b C_J^T`` with ``C_L``, ``C_J`` of eqs (6), (9) at the live ``b``.

How :meth:`Composer.compose` evaluates it (the same numbers, per output only what moves): only
``R_OS`` and the two B-T links are live, so per side ``i`` (``R_0``, ``t_0``: S-B; ``R_1``, ``t_1``:
the live B-T; ``w_2 = t_TA' + R_TA' T_A'A``, static, T axes)::

    u = R_1 w_2,  w_1 = t_1 + u,  y = R_0 w_1,  w_0 = t_0 + y,  T_OA = T_OS + R_OS w_0   (eq. 1 nested, as Chain)
    J_i = +-R_OS R_0 [C, -[u x] C]                       (dB_i G_i: the link conventions cancel, exactly)
    J_x,i diag(var) J_x,i^T = R_OS (S_i + [y x] N_i [y x]^T + R_0 (B_i + [u x] N_1 [u x]^T + R_1 T_i R_1^T) R_0^T) R_OS^T

with ``S_i`` (S-B translation), ``N_i`` (S-B rotation), ``B_i`` (B-T translation in parent axes)
and ``T_i`` (B-T translation in child axes, T-A', A'-A) 3 x 3 constants of the geometry and the
static variances (:class:`_SideTerms`), and ``N_1`` the B-T rotation's (``parent``: its variances;
``child``: turned by ``R_1``; ``euler``: through the live install angles' axes ``A_e``).  The
columns of ``Chain.baseline_jacobian`` are those block products, so this is the formula above
term by term (tested against it at live poses for every link convention, to 1e-12 relative); both
sides are evaluated at once as stacked (2, 3, 3) products, ``[y x] N [y x]^T + R_0 (...) R_0^T`` as
one ``X M X^T``.  :meth:`Composer.chain` and :meth:`Composer.jacobian` (the live Chain) stay the
reference and serve :func:`live_budget`, :func:`truth_baseline`.

Pairing and states, :class:`Combiner`
-------------------------------------
Rule (:func:`pair_index`, the same live and offline): side 1 is the reference; a side-1 sample at
``t1`` pairs with the side-2 sample nearest to ``t1`` and the attitude sample nearest to ``t1``,
provided all three stamps lie within ``pair_tolerance_s`` of each other (max - min, ties to the
earlier sample); the output stamp is ``t1``.  Nothing further apart is ever paired.  The default
tolerance is half the 20 Hz period, so at most one sample of each stream qualifies.

States (the words of :mod:`insar_metrology.core.health`), evaluated at the caller's ``now_s`` (the
same clock as the stamps); a stream is stale when its newest stamp is older than ``stale_after_s``:

- ``INITIALISING`` until the first output (reason ``waiting for ...`` naming the streams not yet
  heard from);
- ``OK``: fresh, outputs published;
- ``DEGRADED``: one side stale (``side1 stale`` / ``side2 stale``); **nothing is published** (no
  propagated estimate: the other side alone does not give the baseline, and a grown covariance of
  a side the combiner cannot see would be a guess); or all fresh but no triple paired for
  ``stale_after_s`` (``no side1/side2/attitude triple within <tol> s``);
- ``COASTING``: both sides, or the attitude, stale (``side1, side2 stale``, ``attitude stale``,
  ``side1, attitude stale`` ...), nothing published;
- ``SAFE``: an output failed its integrity check (non-finite, covariance not PSD), until the next
  good output.  Like the single-side health there is no time-based SAFE.

Units SI throughout (m, rad, s; m^2, rad^2); rotations :mod:`insar_metrology.core.frames`.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Sequence

import numpy as np
from numpy.typing import ArrayLike

from insar_metrology.core.config import CombinerConfig
from insar_metrology.core.frames import (ARCSEC, dcm_from_quat, dcm_from_rotvec, is_dcm, quat_from_dcm,
                                         rotvec_from_dcm, skew)
from insar_metrology.core.health import (STATE_COASTING, STATE_DEGRADED, STATE_INIT, STATE_OK,
                                         STATE_SAFE)
from insar_metrology.budget.allocation import (DEFAULT_RULE, RULES, Allocation, error_inputs, paper_b_allocation,
                                               scale_sources, sigma_by_source)
from insar_metrology.budget.chain import Chain
from insar_metrology.budget.geometry import N_DOF, DualSideConfig, LinkPose, _link_factors, dof_index
from insar_metrology.budget.sensitivity import UM

__all__ = ['SidePlacement', 'placement', 'bt_link_length_m', 'install_angles_xyz', 'euler_rate_axes',
           'live_geometry', 'live_sensitivities', 'attitude_jacobian', 'CombinerSettings', 'draw_static',
           'truth_baseline',
           'CombinedBaseline', 'Composer', 'Combiner', 'pair_index', 'compose_offline', 'LiveBudget',
           'live_budget', 'static_variances', 'bt_dof_indices', 'nearest_index', 'STREAMS', 'N_ERROR']

#: one side's estimate: ``(m_hat [m] (3,) ICS, orientation of OCS in ICS (x, y, z, w))``
SidePose = tuple[ArrayLike, ArrayLike]
#: a recorded side: ``(stamps [s] (n,), positions [m] (n, 3), quaternions (n, 4), covariances (n, 6, 6))``
SideSeries = tuple[ArrayLike, ArrayLike, ArrayLike, ArrayLike]
#: a recorded attitude: ``(stamps [s] (n,), quaternions of S in O (n, 4), covariances [rad^2] (n, 3, 3))``
AttitudeSeries = tuple[ArrayLike, ArrayLike, ArrayLike]

#: The three input streams, as the reasons name them.
STREAMS = ('side1', 'side2', 'attitude')
#: Size of the combiner's input error vector: side 1 (6), side 2 (6), attitude (3).
N_ERROR = 15
_QUAT_TOL = 1e-6          # | |q| - 1 | accepted on a quaternion input
_PSD_TOL = 1e-9           # relative tolerance of the symmetry / eigenvalue checks of a covariance


# ---------------------------------------------------------------------------------------------
# Helpers on LinkPose
def install_angles_xyz(dcm_parent_from_child: np.ndarray, reference_yaw_deg: float = 0.0) -> np.ndarray:
    """
    Inverse of :meth:`.geometry.LinkPose.dcm_child_from_parent`: the intrinsic x-y-z install angles
    ``(ax, ay, az)`` [rad] with ``R = Yaw^T R_x(ax) R_y(ay) R_z(az)`` (active), ``ay`` in [-pi/2, pi/2].

    :param dcm_parent_from_child: ``R_{parent child}``, (3, 3).
    :param reference_yaw_deg: the link's reference yaw [deg].
    :return: shape (3,) [rad].
    """
    yaw = dcm_from_rotvec(np.array([0.0, 0.0, math.radians(reference_yaw_deg)]))
    n = yaw @ np.asarray(dcm_parent_from_child, dtype=float)        # = R_x R_y R_z
    return np.array([math.atan2(-n[1, 2], n[2, 2]), math.atan2(n[0, 2], math.hypot(n[1, 2], n[2, 2])),
                     math.atan2(-n[0, 1], n[0, 0])])


def euler_rate_axes(link: LinkPose) -> np.ndarray:
    """
    ``A_e`` (3, 3): its columns are the parent-axes rotation axes of the install angles x, y', z''
    of ``link`` (``R_{parent child} = M0 M1 M2``, :meth:`.geometry.LinkPose.euler_factors`), so a
    change ``th`` of the angles turns the child by ``omega = A_e th`` in parent axes to first order.
    (The same matrix as the chain's ``'euler'`` Jacobian uses.)
    """
    m0, m1, m2 = _link_factors(link)
    m01 = m0 @ m1
    return np.column_stack([m0[:, 0], m01[:, 1], m01 @ m2[:, 2]])


def _link_with(link: LinkPose, t_m: np.ndarray, dcm_parent_from_child: np.ndarray) -> LinkPose:
    """``link`` moved to translation ``t_m`` and orientation ``dcm_parent_from_child`` (same yaw and axes)."""
    ang = np.degrees(install_angles_xyz(dcm_parent_from_child, link.reference_yaw_deg))
    return dataclasses.replace(link, translation_m=tuple(float(v) for v in t_m),
                               angles_xyz_deg=tuple(float(v) for v in ang))


def _wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + math.pi) % (2.0 * math.pi) - math.pi


def bt_dof_indices(side: int) -> list[int]:
    """Indices of the six B_i-T_i DOFs (X, Y, Z, Jx, Jy, Jz) in the 42-vector of :mod:`.geometry`."""
    return [dof_index(f'B{side}-T{side}', p) for p in ('X', 'Y', 'Z', 'Jx', 'Jy', 'Jz')]


def _side_config(geometry: DualSideConfig, side: int):
    if side not in (1, 2):
        raise ValueError(f'side must be 1 or 2, got {side!r}')
    return geometry.side1 if side == 1 else geometry.side2


def bt_link_length_m(geometry: DualSideConfig, side: int) -> float:
    """``|T_BT|`` of side ``side`` [m]: the mast length that puts the ICS origin at B's origin."""
    return float(np.linalg.norm(_side_config(geometry, side).b_t.translation_m))


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SidePlacement:
    """
    How one side's single-side estimator frames sit in paper B's B and T frames (module docstring).

    :ivar side: 1 (+Y) or 2 (-Y).
    :ivar dcm_b_from_ics: (3, 3), ICS axes -> B axes.
    :ivar dcm_t_from_ocs: (3, 3), OCS axes -> T axes.
    :ivar nominal_m_ics: (3,), the side's nominal baseline vector in ICS [m].
    :ivar link: the nominal B-T link of the side (``config/dual_side.yaml``), whose error
        conventions the link DOFs follow.
    :ivar ics_origin_b_m: (3,), the ICS origin in B axes [m].
    :ivar nominal_dcm_ocs_from_ics: (3, 3), the side's nominal ``M``.
    """

    side: int
    dcm_b_from_ics: np.ndarray
    dcm_t_from_ocs: np.ndarray
    nominal_m_ics: np.ndarray
    link: LinkPose
    ics_origin_b_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    nominal_dcm_ocs_from_ics: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        if self.side not in (1, 2):
            raise ValueError(f'side must be 1 or 2, got {self.side!r}')
        for name in ('dcm_b_from_ics', 'dcm_t_from_ocs', 'nominal_dcm_ocs_from_ics'):
            m = np.array(getattr(self, name), dtype=float)
            if m.shape != (3, 3) or not is_dcm(m, 1e-9):
                raise ValueError(f'{name} must be a (3, 3) rotation matrix')
            object.__setattr__(self, name, m)
        for name in ('nominal_m_ics', 'ics_origin_b_m'):
            v = np.array(getattr(self, name), dtype=float)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f'{name} must be 3 finite numbers')
            object.__setattr__(self, name, v)
        t, r = self.bt_pose_dcm(self.nominal_m_ics, self.nominal_dcm_ocs_from_ics.T)
        if (np.max(np.abs(t - np.asarray(self.link.translation_m))) > 1e-9
                or np.max(np.abs(r - self.link.dcm_child_from_parent().T)) > 1e-12):
            raise ValueError('the nominal side pose does not land on the B-T link (use placement())')

    # -- the live B-T pose ---------------------------------------------------------------------
    def bt_pose_dcm(self, m_hat_ics: np.ndarray, dcm_ics_from_ocs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(T_BT [m] in B axes (3,), R_BT = dcm_b_from_t (3, 3))`` of a side pose."""
        t = self.ics_origin_b_m + self.dcm_b_from_ics @ np.asarray(m_hat_ics, dtype=float)
        r = self.dcm_b_from_ics @ np.asarray(dcm_ics_from_ocs, dtype=float) @ self.dcm_t_from_ocs.T
        return t, r

    def bt_pose(self, m_hat_ics: np.ndarray, q_ocs_in_ics_xyzw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`bt_pose_dcm` of ``m_hat`` (ICS, [m]) and the orientation of OCS in ICS (x, y, z, w)."""
        return self.bt_pose_dcm(m_hat_ics, dcm_from_quat(np.asarray(q_ocs_in_ics_xyzw, dtype=float)))

    def live_link(self, m_hat_ics: np.ndarray, q_ocs_in_ics_xyzw: np.ndarray) -> LinkPose:
        """The B-T :class:`~.geometry.LinkPose` at the live pose (same reference yaw and error axes)."""
        return _link_with(self.link, *self.bt_pose(m_hat_ics, q_ocs_in_ics_xyzw))

    # -- link DOFs -----------------------------------------------------------------------------
    def bt_link_error(self, m_hat_ics: np.ndarray, q_ocs_in_ics_xyzw: np.ndarray) -> np.ndarray:
        """
        The B-T link error DOFs (6,) of a side pose against the nominal link: translation [m] in
        the link's ``translation_error_axes``, rotation [rad] in its ``rotation_error_axes``
        (``euler``: install angles live - nominal, wrapped to [-pi, pi)); exact.
        """
        t, r = self.bt_pose(m_hat_ics, q_ocs_in_ics_xyzw)
        t0 = np.asarray(self.link.translation_m, dtype=float)
        r0 = self.link.dcm_child_from_parent().T
        dt = t - t0 if self.link.translation_error_axes == 'parent' else r0.T @ (t - t0)
        mode = self.link.rotation_error_axes
        if mode == 'euler':
            th = _wrap(install_angles_xyz(r, self.link.reference_yaw_deg) - np.radians(self.link.angles_xyz_deg))
        elif mode == 'child':                 # R' = R E^T
            th = rotvec_from_dcm(r.T @ r0)
        else:                                 # 'parent': R' = E^T R
            th = rotvec_from_dcm(r0 @ r.T)
        return np.concatenate([dt, th])

    def bt_link_jacobian(self, m_hat_ics: np.ndarray | None = None,
                         q_ocs_in_ics_xyzw: np.ndarray | None = None) -> np.ndarray:
        """
        ``G`` (6, 6): the link DOFs of the B-T link taken at the given pose (default: the nominal)
        with respect to the estimator's error ``[dm (ICS, m); theta (small turn of OCS, ICS axes,
        rad)]``.  ``blkdiag(P^T C, Q C)`` with ``P = I`` (parent) or ``R_BT`` (child) and
        ``Q = I`` (parent), ``R_BT^T`` (child), ``A_e^-1`` (euler, :func:`euler_rate_axes`).
        """
        return self.link_jacobian(self.link if m_hat_ics is None else self.live_link(m_hat_ics, q_ocs_in_ics_xyzw))

    def link_jacobian(self, link: LinkPose) -> np.ndarray:
        """:meth:`bt_link_jacobian` at the B-T link ``link`` (:meth:`live_link` of the pose), (6, 6)."""
        c = self.dcm_b_from_ics
        r = link.dcm_child_from_parent().T
        g = np.zeros((6, 6))
        g[:3, :3] = c if link.translation_error_axes == 'parent' else r.T @ c
        mode = link.rotation_error_axes
        if mode == 'parent':
            g[3:, 3:] = c
        elif mode == 'child':
            g[3:, 3:] = r.T @ c
        else:
            g[3:, 3:] = np.linalg.solve(euler_rate_axes(link), c)
        return g

    def bt_link_covariance(self, cov6_ics: np.ndarray) -> np.ndarray:
        """
        The estimator's 6x6 (REP-103 order, ICS axes, small turn of OCS in ICS) mapped to the B-T
        link DOFs, ``G cov G^T`` with ``G`` = :meth:`bt_link_jacobian` at the nominal, (6, 6).
        """
        g = self.bt_link_jacobian()
        out = g @ _covariance(cov6_ics, 6, 'cov6_ics') @ g.T
        return 0.5 * (out + out.T)


def placement(geometry: DualSideConfig, side: int, side_length_m: float, *,
              dcm_ocs_from_ics: np.ndarray | None = None) -> SidePlacement:
    """
    Place a paper-A side (mast of ``side_length_m`` along ICS +y, nominal ``m = (0, l, 0)``, nominal
    ``M = dcm_ocs_from_ics``, default identity) on paper B's fitted B-T link of ``side`` (module
    docstring: the smallest turn from the base frame, ICS origin on the B-T line).

    :param geometry: paper B's geometry (``config/dual_side.yaml``).
    :param side: 1 or 2.
    :param side_length_m: the side's mast length ``l`` [m], > 0.
    """
    link = _side_config(geometry, side).b_t
    if not (math.isfinite(side_length_m) and side_length_m > 0):
        raise ValueError(f'side_length_m must be > 0, got {side_length_m!r}')
    t_bt = np.asarray(link.translation_m, dtype=float)
    length = float(np.linalg.norm(t_bt))
    u = t_bt / length
    base = np.eye(3) if u[1] >= 0 else np.diag([-1.0, -1.0, 1.0])      # B, or B yawed by 180 deg
    e = base[:, 1]
    axis = np.cross(e, u)
    s, c = float(np.linalg.norm(axis)), float(e @ u)
    turn = np.eye(3) if s == 0.0 else dcm_from_rotvec(axis / s * math.atan2(s, c)).T   # active e -> u
    dcm_b_from_ics = turn @ base
    m_nom = np.array([0.0, float(side_length_m), 0.0])
    M = np.eye(3) if dcm_ocs_from_ics is None else np.asarray(dcm_ocs_from_ics, dtype=float)
    r_bt = link.dcm_child_from_parent().T
    dcm_t_from_ocs = r_bt.T @ dcm_b_from_ics @ M.T
    return SidePlacement(side=side, dcm_b_from_ics=dcm_b_from_ics, dcm_t_from_ocs=dcm_t_from_ocs,
                         nominal_m_ics=m_nom, link=link, ics_origin_b_m=(length - side_length_m) * u,
                         nominal_dcm_ocs_from_ics=M)


# ---------------------------------------------------------------------------------------------
def live_geometry(geometry: DualSideConfig, placements: dict[int, SidePlacement],
                  side1: tuple[np.ndarray, np.ndarray], side2: tuple[np.ndarray, np.ndarray],
                  q_os_xyzw: np.ndarray | None = None,
                  links: dict[int, LinkPose] | None = None) -> DualSideConfig:
    """
    ``geometry`` with both B-T links at the live side poses ``(m_hat_ics, q_ocs_in_ics_xyzw)`` and,
    if given, ``R_OS`` at the star sensor's ``q_os_xyzw`` (orientation of S in O); the static links
    stay nominal.  ``links``: the live B-T links of the poses if the caller has them
    (:meth:`SidePlacement.live_link`).
    """
    if links is None:
        links = {1: placements[1].live_link(*side1), 2: placements[2].live_link(*side2)}
    out = dataclasses.replace(
        geometry,
        side1=dataclasses.replace(geometry.side1, b_t=links[1]),
        side2=dataclasses.replace(geometry.side2, b_t=links[2]))
    if q_os_xyzw is not None:
        s = geometry.s_in_o
        out = dataclasses.replace(out, s_in_o=_link_with(s, s.translation_m, dcm_from_quat(np.asarray(q_os_xyzw))))
    return out


def live_sensitivities(geometry: DualSideConfig, placements: dict[int, SidePlacement],
                       side1: tuple[np.ndarray, np.ndarray], side2: tuple[np.ndarray, np.ndarray],
                       q_os_xyzw: np.ndarray | None = None) -> np.ndarray:
    """
    Paper B's 84 sensitivities ``[dL/dx; dJ/dx]`` (2, 42), SI, at the live geometry
    (:func:`live_geometry`): :meth:`.chain.Chain.sensitivities` of the live chain.
    """
    return Chain(live_geometry(geometry, placements, side1, side2, q_os_xyzw)).sensitivities()


def attitude_jacobian(baseline_o_m: np.ndarray) -> np.ndarray:
    """
    ``d b / d phi`` (3, 3) [m/rad] of the baseline ``b`` (O axes) for a small turn ``phi`` of S in O
    axes (``R_OS -> dcm_from_rotvec(phi)^T R_OS``, so ``b -> b + phi x b``): ``-[b x]``.  ``C_L`` of
    it is zero (a turn keeps the length); ``C_J`` of it is not.
    """
    return -skew(np.asarray(baseline_o_m, dtype=float))


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CombinerSettings(CombinerConfig):
    """
    The combiner's settings, SI: :class:`~insar_metrology.core.config.CombinerConfig` (the one
    home of their defaults, the ``combiner:`` block of a dual-side file) and ``rule``, how the
    static allocation becomes variances (:data:`.allocation.RULES`).
    """

    rule: str = DEFAULT_RULE

    @classmethod
    def from_attributes(cls, source: object, **overrides: Any) -> 'CombinerSettings':
        """
        Settings taken from the same-named attributes of ``source`` (e.g. the validated combiner
        block of a dual-side file), those it lacks at their defaults here, then ``overrides``.
        """
        values = {f.name: getattr(source, f.name) for f in dataclasses.fields(cls) if hasattr(source, f.name)}
        values.update(overrides)
        return cls(**values)

    def __post_init__(self) -> None:
        for name in ('pair_tolerance_s', 'stale_after_s', 'requirement_length_m', 'requirement_angle_rad',
                     'k_sigma', 'history_s'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f'{name} must be a finite number > 0, got {v!r}')
        if self.history_s < self.pair_tolerance_s:
            raise ValueError('history_s must be >= pair_tolerance_s')
        if self.rule not in RULES:
            raise ValueError(f'rule must be one of {RULES}, got {self.rule!r}')


@dataclass(frozen=True)
class CombinedBaseline:
    """
    One dual-side baseline.

    :ivar stamp_s: the side-1 stamp of the triple [s]; ``stamps_s`` the three stamps (side 1, side 2,
        attitude) [s].
    :ivar baseline_o_m: ``T_A1A2 = T_OA1 - T_OA2`` in O axes [m], (3,); ``covariance_o_m2`` (3, 3) [m^2].
    :ivar length_m, sigma_length_m: ``L`` and its 1 sigma [m]; ``angle_rad``, ``sigma_angle_rad``: ``J``.
    :ivar margin_length_m: ``requirement - k_sigma sigma_L`` [m] (>= 0: met); ``margin_angle_rad`` [rad].
    :ivar state, reason: the combiner's state (``OK`` for a published output) and why.
    """

    stamp_s: float
    baseline_o_m: np.ndarray
    covariance_o_m2: np.ndarray
    length_m: float
    sigma_length_m: float
    angle_rad: float
    sigma_angle_rad: float
    margin_length_m: float
    margin_angle_rad: float
    state: str
    reason: str
    stamps_s: tuple[float, float, float] = (math.nan, math.nan, math.nan)


# ---------------------------------------------------------------------------------------------
def _covariance(c, n: int, name: str) -> np.ndarray:
    """A finite, symmetric, PSD ``n x n`` covariance from (n, n) or (n*n,) values; ValueError naming ``name``."""
    a = np.array(c, dtype=float)
    if a.shape == (n * n,):
        a = a.reshape(n, n)
    if a.shape != (n, n):
        raise ValueError(f'{name} must have shape ({n}, {n}) or ({n * n},), got {np.shape(c)}')
    if not np.isfinite(a).all():
        raise ValueError(f'{name} has non-finite entries')
    return _symmetric_psd(a, name)


def _symmetric_psd(a: np.ndarray, name: str) -> np.ndarray:
    """A finite square ``a``, checked symmetric and PSD (relative :data:`_PSD_TOL`) and symmetrised; ValueError."""
    scale = float(np.abs(a).max()) if a.size else 0.0
    if a.size and float(np.abs(a - a.T).max()) > _PSD_TOL * scale:
        raise ValueError(f'{name} is not symmetric')
    a = 0.5 * (a + a.T)
    try:
        np.linalg.cholesky(a)                  # positive definite (an estimator's covariance): PSD, cheaply
    except np.linalg.LinAlgError:
        low = float(np.min(np.linalg.eigvalsh(a)))
        if low < -_PSD_TOL * scale:
            raise ValueError(f'{name} is not positive semi-definite (smallest eigenvalue {low:.3g})') from None
    return a


def _vector(v, n: int, name: str) -> np.ndarray:
    a = np.array(v, dtype=float)
    if a.shape != (n,):
        raise ValueError(f'{name} must have shape ({n},), got {np.shape(v)}')
    if not np.isfinite(a).all():
        raise ValueError(f'{name} has non-finite entries')
    return a


def _quaternion(q, name: str) -> np.ndarray:
    a = _vector(q, 4, name)
    x, y, z, w = a.tolist()
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if abs(norm - 1.0) > _QUAT_TOL:
        raise ValueError(f'{name} is not a unit quaternion (norm {norm:.9g})')
    return a / norm


def _stamp(t, name: str) -> float:
    try:
        v = float(t)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a number, got {t!r}') from None
    if not math.isfinite(v):
        raise ValueError(f'{name} must be finite, got {v}')
    return v


class _SideSample(NamedTuple):
    """A checked side estimate: stamp [s], ``m`` (3) [m], ``q`` (4, unit), ``cov`` (6 x 6, or its 36 floats
    row-major as a message carries them) [m^2, m rad, rad^2]; what :meth:`Composer.compose` takes."""

    stamp_s: float
    m: Any
    q: Any
    cov: Any


class _AttSample(NamedTuple):
    """A checked attitude sample: stamp [s], ``q`` (4, unit, S in O), ``cov`` (3 x 3 or 9 floats) [rad^2]."""

    stamp_s: float
    q: Any
    cov: Any


def _side_sample(stamp_s: float, position_m: ArrayLike, orientation_xyzw: ArrayLike,
                 covariance6: ArrayLike) -> _SideSample:
    """A checked side estimate (:meth:`Combiner.add_side`); ValueError naming the field."""
    return _SideSample(_stamp(stamp_s, 'stamp_s'), _vector(position_m, 3, 'position_m'),
                       _quaternion(orientation_xyzw, 'orientation_xyzw'), _covariance(covariance6, 6, 'covariance6'))


def _transposed(c: tuple, n: int) -> tuple:
    """The row-major ``n x n`` matrix ``c`` (a tuple of n*n floats) transposed, as a tuple."""
    return sum((c[j::n] for j in range(n)), ())


def _positive_definite6(c: tuple) -> bool:
    """Whether the symmetric 6 x 6 ``c`` (36 floats, row-major) has a Cholesky factor (positive definite)."""
    sqrt = math.sqrt
    d = c[0]
    if not d > 0.0:
        return False
    l00 = sqrt(d)
    l10, l20, l30, l40, l50 = c[6] / l00, c[12] / l00, c[18] / l00, c[24] / l00, c[30] / l00
    d = c[7] - l10 * l10
    if not d > 0.0:
        return False
    l11 = sqrt(d)
    l21, l31 = (c[13] - l20 * l10) / l11, (c[19] - l30 * l10) / l11
    l41, l51 = (c[25] - l40 * l10) / l11, (c[31] - l50 * l10) / l11
    d = c[14] - l20 * l20 - l21 * l21
    if not d > 0.0:
        return False
    l22 = sqrt(d)
    l32 = (c[20] - l30 * l20 - l31 * l21) / l22
    l42 = (c[26] - l40 * l20 - l41 * l21) / l22
    l52 = (c[32] - l50 * l20 - l51 * l21) / l22
    d = c[21] - l30 * l30 - l31 * l31 - l32 * l32
    if not d > 0.0:
        return False
    l33 = sqrt(d)
    l43 = (c[27] - l40 * l30 - l41 * l31 - l42 * l32) / l33
    l53 = (c[33] - l50 * l30 - l51 * l31 - l52 * l32) / l33
    d = c[28] - l40 * l40 - l41 * l41 - l42 * l42 - l43 * l43
    if not d > 0.0:
        return False
    l54 = (c[34] - l50 * l40 - l51 * l41 - l52 * l42 - l53 * l43) / sqrt(d)
    return c[35] - l50 * l50 - l51 * l51 - l52 * l52 - l53 * l53 - l54 * l54 > 0.0


def _positive_definite3(c: tuple) -> bool:
    """Whether the symmetric 3 x 3 ``c`` (9 floats, row-major) is positive definite (Cholesky)."""
    d = c[0]
    if not d > 0.0:
        return False
    l00 = math.sqrt(d)
    l10, l20 = c[3] / l00, c[6] / l00
    d = c[4] - l10 * l10
    if not d > 0.0:
        return False
    l21 = (c[7] - l20 * l10) / math.sqrt(d)
    return c[8] - l20 * l20 - l21 * l21 > 0.0


def _unit(x: float, y: float, z: float, w: float, name: str) -> tuple[float, float, float, float]:
    """:func:`_quaternion` of four finite floats (the same test, the same division)."""
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if abs(norm - 1.0) > _QUAT_TOL:
        raise ValueError(f'{name} is not a unit quaternion (norm {norm:.9g})')
    return x / norm, y / norm, z / norm, w / norm


def _finite(v: tuple) -> bool:
    """All of the floats ``v`` finite (a NaN or an infinity makes the sum NaN or infinite; an overflow
    of finite values only sends the caller to the element-wise checks)."""
    try:
        return math.isfinite(sum(v))
    except (TypeError, ValueError):
        return False


def _side_sample_of_values(stamp_s: float, values: Sequence[float]) -> _SideSample:
    """
    :func:`_side_sample` of the 43 values of a ``baseline`` message (position, orientation x y z w,
    covariance row-major), the same checks, errors and numbers, on the floats themselves: an exactly
    symmetric positive definite covariance (an estimator's) is accepted as it is (its symmetrisation
    is itself); anything else takes the array checks.  The sample keeps the floats (:meth:`Composer.compose`
    takes them as they are).
    """
    t = _stamp(stamp_s, 'stamp_s')
    v = values if type(values) is tuple else tuple(values)
    if len(v) == 43 and _finite(v):
        q = _unit(*v[3:7], 'orientation_xyzw')
        c = v[7:]
        if c == _transposed(c, 6) and _positive_definite6(c):
            return _SideSample(t, v[:3], q, c)
    a = np.array(v, dtype=float)
    if a.ndim != 1 or a.shape[0] < 7:
        raise ValueError(f'values: the 43 numbers of a baseline message expected, got {np.shape(values)}')
    return _side_sample(t, a[:3], a[3:7], a[7:])


def _att_sample(stamp_s: float, q_os_xyzw: ArrayLike, covariance3: ArrayLike) -> _AttSample:
    """A checked attitude sample (:meth:`Combiner.add_attitude`): floats as :func:`_side_sample_of_values`."""
    t = _stamp(stamp_s, 'stamp_s')
    if type(q_os_xyzw) is tuple and type(covariance3) is tuple and len(q_os_xyzw) == 4 and len(covariance3) == 9 \
            and _finite(q_os_xyzw + covariance3):
        q = _unit(*q_os_xyzw, 'q_os_xyzw')
        if covariance3 == _transposed(covariance3, 3) and _positive_definite3(covariance3):
            return _AttSample(t, q, covariance3)
    return _AttSample(t, _quaternion(q_os_xyzw, 'q_os_xyzw'), _covariance(covariance3, 3, 'covariance3'))


def _check_placements(placements: dict[int, SidePlacement]) -> None:
    if set(placements) != {1, 2} or any(placements[i].side != i for i in (1, 2)):
        raise ValueError('placements must map 1 and 2 to the SidePlacement of that side')


class Composer:
    """
    Paper B eqs (1)-(4) on one triple, with the covariance of the module docstring.

    :param geometry: paper B's nominal geometry.
    :param placements: ``{1: SidePlacement, 2: SidePlacement}``.
    :param static: the allocation of the static terms (its B-T measurement column is dropped), or
        None for no static terms.
    :param settings: :class:`CombinerSettings` (requirements, ``k_sigma``, ``rule``).
    """

    def __init__(self, geometry: DualSideConfig, placements: dict[int, SidePlacement],
                 static: Allocation | None, settings: CombinerSettings) -> None:
        _check_placements(placements)
        self.geometry = geometry
        self.placements = dict(placements)
        self.settings = settings
        self.static = static
        #: per-DOF variance of the static terms (42,), SI
        self.static_var = static_variances(static, settings.rule)
        self._cols = {i: bt_dof_indices(i) for i in (1, 2)}
        # the per-output composition's constants (compose; module docstring)
        self._terms = {i: _side_terms(getattr(geometry, f'side{i}'), self.static_var[21 * (i - 1): 21 * i])
                       for i in (1, 2)}
        self._t_os = np.asarray(geometry.s_in_o.translation_m, dtype=float)
        terms, pls = (self._terms[1], self._terms[2]), (self.placements[1], self.placements[2])
        self._c = np.array([p.dcm_b_from_ics for p in pls])               # (2, 3, 3) per side
        self._dt = np.array([p.dcm_t_from_ocs.T for p in pls])
        self._o = np.array([p.ics_origin_b_m for p in pls])
        self._r_sb = np.array([k.r_sb for k in terms])
        self._t_sb = np.array([k.t_sb for k in terms])
        self._w_t = np.array([k.w_t for k in terms])
        # the static terms in S axes: S-B translation, and B-T translation in parent axes through R_SB
        self._s_const = sum(k.s_const + k.r_sb @ k.b_const @ k.r_sb.T for k in terms)
        self._r0_c = self._r_sb @ self._c
        self._v_bt_rot = np.array([k.v_bt_rot for k in terms])
        self._bt_mode = tuple(k.bt_mode for k in terms)
        self._yaw_bt = np.array([k.yaw_bt for k in terms])
        self._mid = np.zeros((2, 15, 15))
        self._mid[:, :3, :3] = [k.n_sb for k in terms]
        self._mid[:, 6:9, 6:9] = [k.t_const for k in terms]

    def _euler_axes(self, r_bt: np.ndarray) -> np.ndarray:
        """:func:`_euler_axes_at` of both sides' live B-T orientations ``r_bt`` (2, 3, 3) at once."""
        n = (self._yaw_bt @ r_bt)[:, :, 2].tolist()
        local = []
        for n02, n12, n22 in n:
            ax, ay = math.atan2(-n12, n22), math.atan2(n02, math.hypot(n12, n22))
            ca, sa, cb, sb = math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay)
            local.append([[1.0, 0.0, sb], [0.0, ca, -sa * cb], [0.0, sa, ca * cb]])
        return self._yaw_bt.transpose(0, 2, 1) @ np.array(local)

    def nominal_attitude(self) -> np.ndarray:
        """``R_OS`` of the geometry as the star sensor's quaternion (orientation of S in O, x y z w)."""
        return quat_from_dcm(self.geometry.s_in_o.dcm_child_from_parent().T)

    def chain(self, side1: SidePose, side2: SidePose, q_os: ArrayLike | None) -> Chain:
        """The live :class:`~.chain.Chain` of side poses ``(m, q)`` and the attitude ``q_os``."""
        return Chain(live_geometry(self.geometry, self.placements, side1, side2, q_os))

    def jacobian(self, chain: Chain, side1: SidePose, side2: SidePose,
                 jb: np.ndarray | None = None, links: dict[int, LinkPose] | None = None) -> np.ndarray:
        """
        ``d b / d e`` (3, 15) at the live chain: side 1 ``[dm; theta]``, side 2, attitude ``phi``
        (``jb``: the chain's :meth:`~.chain.Chain.baseline_jacobian`, ``links``: the live B-T links
        of the poses, if the caller has them).
        """
        if jb is None:
            jb = chain.baseline_jacobian()
        out = np.empty((3, N_ERROR))
        for i, pose in ((1, side1), (2, side2)):
            pl = self.placements[i]
            g = pl.bt_link_jacobian(*pose) if links is None else pl.link_jacobian(links[i])
            out[:, 6 * (i - 1): 6 * i] = jb[:, self._cols[i]] @ g
        out[:, 12:] = attitude_jacobian(chain.baseline_o_m)
        return out

    def compose(self, side1: tuple, side2: tuple, attitude: tuple, stamps_s: tuple[float, float, float],
                state: str = STATE_OK, reason: str = '') -> CombinedBaseline:
        """
        The :class:`CombinedBaseline` of one triple.

        :param side1: ``(m_hat_ics (3,), q_ocs_in_ics_xyzw (4,), cov6 (6, 6))`` (validated inputs).
        :param side2: the same for side 2.
        :param attitude: ``(q_os_xyzw (4,), cov3 (3, 3))``.
        :param stamps_s: (side 1, side 2, attitude) stamps [s]; the output stamp is the first.
        """
        (m1, q1, c1), (m2, q2, c2) = side1, side2
        rq = np.array([dcm_from_quat(q1), dcm_from_quat(q2)])     # (2, 3, 3) dcm_ics_from_ocs of each side
        r_bt = self._c @ rq @ self._dt                           # R_BT = C M^T dcm_t_from_ocs^T (bt_pose_dcm)
        t_bt = self._o + (self._c @ np.array([m1, m2], dtype=float)[:, :, None])[:, :, 0]
        u = (r_bt @ self._w_t[:, :, None])[:, :, 0]
        y = (self._r_sb @ (t_bt + u)[:, :, None])[:, :, 0]
        w0 = self._t_sb + y
        ux = (u @ _CROSS).reshape(2, 3, 3)
        if self._bt_mode == ('euler', 'euler'):
            axes = self._euler_axes(r_bt)
        else:
            axes = np.array([np.eye(3) if mode == 'parent' else r_bt[k] if mode == 'child'
                             else _euler_axes_at(r_bt[k], self._terms[k + 1].yaw_bt)
                             for k, mode in enumerate(self._bt_mode)])
        # S axes, per side: [y x] N [y x]^T + R_SB ([u x] N_1 [u x]^T + R_BT T R_BT^T + H P H^T) R_SB^T,
        # H = [C, -[u x] C], as one product x mid x^T with x = [[y x], R_SB [u x], R_SB R_BT, R_SB H]
        r0ux = self._r_sb @ ux
        xs = np.empty((2, 3, 15))
        xs[:, :, :3] = (y @ _CROSS).reshape(2, 3, 3)
        xs[:, :, 3:6] = r0ux
        xs[:, :, 6:9] = self._r_sb @ r_bt
        xs[:, :, 9:12] = self._r0_c
        xs[:, :, 12:] = -(r0ux @ self._c)
        mid = self._mid.copy()                                   # blkdiag(N, N_1, T, P)
        mid[:, 3:6, 3:6] = (axes * self._v_bt_rot[:, None, :]) @ axes.transpose(0, 2, 1)
        mid[0, 9:, 9:] = np.reshape(c1, (6, 6))                 # (36 floats or a 6 x 6 array each:
        mid[1, 9:, 9:] = np.reshape(c2, (6, 6))                 #  the two checks' forms may differ)
        q_s = (xs @ mid @ xs.transpose(0, 2, 1)).sum(axis=0) + self._s_const
        r_os = dcm_from_quat(attitude[0])
        t_oa = self._t_os + w0 @ r_os.T                          # T_OA = T_OS + R_OS w_0, per side
        b = t_oa[0] - t_oa[1]
        bx = skew(b)
        bx_, by_, bz_ = b.tolist()
        length = math.sqrt(bx_ * bx_ + by_ * by_ + bz_ * bz_)
        horizontal = math.hypot(bx_, by_)
        if length > 0.0 and horizontal > 0.0:               # eqs (6), (9) at the live b (Chain.output_gradients)
            c_l = b / length
            c_j = np.array([-bz_ * bx_ / (length * length * horizontal), -bz_ * by_ / (length * length * horizontal),
                            horizontal / (length * length)])
        else:                                                # degenerate: fails the integrity check
            c_l = c_j = np.full(3, math.nan)
        with np.errstate(over='ignore', invalid='ignore'):      # an overflow fails the integrity check
            P = r_os @ q_s @ r_os.T + bx @ np.asarray(attitude[1], dtype=float).reshape(3, 3) @ bx.T
            P = 0.5 * (P + P.T)
            s_l = math.sqrt(max(float(c_l @ P @ c_l), 0.0))
            s_j = math.sqrt(max(float(c_j @ P @ c_j), 0.0))
        st = self.settings
        return CombinedBaseline(
            stamp_s=float(stamps_s[0]), baseline_o_m=b, covariance_o_m2=P,
            length_m=length, sigma_length_m=s_l, angle_rad=math.atan2(bz_, horizontal), sigma_angle_rad=s_j,
            margin_length_m=st.requirement_length_m - st.k_sigma * s_l,
            margin_angle_rad=st.requirement_angle_rad - st.k_sigma * s_j, state=state, reason=reason,
            stamps_s=(float(stamps_s[0]), float(stamps_s[1]), float(stamps_s[2])))


#: vec([u x]) = u @ _CROSS (row-major): the cross-product matrices of stacked 3-vectors in one product
_CROSS = np.zeros((3, 9))
_CROSS[2, 1], _CROSS[1, 2], _CROSS[2, 3], _CROSS[0, 5], _CROSS[1, 6], _CROSS[0, 7] = -1.0, 1.0, 1.0, -1.0, -1.0, 1.0


def _euler_axes_at(dcm_parent_from_child: np.ndarray, yaw_dcm: np.ndarray) -> np.ndarray:
    """
    :func:`euler_rate_axes` of a link at orientation ``R = dcm_parent_from_child`` (its install
    angles :func:`install_angles_xyz`; ``yaw_dcm`` = ``dcm_from_rotvec(yaw e_z)`` of its reference
    yaw): ``Yaw^T [e_x, R_x(ax) e_y, R_x(ax) R_y(ay) e_z]`` (the axes depend on ``ax``, ``ay`` only).
    """
    n = yaw_dcm @ dcm_parent_from_child
    ax = math.atan2(-n[1, 2], n[2, 2])
    ay = math.atan2(n[0, 2], math.hypot(n[1, 2], n[2, 2]))
    ca, sa, cb, sb = math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay)
    return yaw_dcm.T @ np.array([[1.0, 0.0, sb], [0.0, ca, -sa * cb], [0.0, sa, ca * cb]])


@dataclass(frozen=True)
class _SideTerms:
    """
    One side's constants of :meth:`Composer.compose` (module docstring, "How compose evaluates it"):
    the static links and the static variances' 3 x 3 terms by the frame they are constant in.

    :ivar r_sb, t_sb: S-B ``R_{S B}`` (3, 3) and ``T_SB`` [m] (3,), S axes.
    :ivar w_t: ``w_2 = T_TA' + R_TA' T_A'A`` [m] (3,), T axes.
    :ivar s_const: S-B translation term [m^2] (S axes).
    :ivar n_sb: S-B rotation term [rad^2] (between ``[y x]``, S axes).
    :ivar b_const: B-T translation term when in parent axes [m^2] (B axes), else zero.
    :ivar t_const: B-T translation in child axes, T-A' translation and rotation, A'-A [m^2] (T axes).
    :ivar bt_mode: the B-T link's ``rotation_error_axes``; ``v_bt_rot`` its rotation variances
        [rad^2] (3,); ``yaw_bt``: ``dcm_from_rotvec(reference yaw e_z)`` of the B-T link.
    """

    r_sb: np.ndarray
    t_sb: np.ndarray
    w_t: np.ndarray
    s_const: np.ndarray
    n_sb: np.ndarray
    b_const: np.ndarray
    t_const: np.ndarray
    bt_mode: str
    v_bt_rot: np.ndarray
    yaw_bt: np.ndarray


def _side_terms(cfg: Any, var21: np.ndarray) -> _SideTerms:
    """:class:`_SideTerms` of side config ``cfg`` (:class:`~.geometry.SideConfig`) and its 21 static variances."""
    sb, bt, ta = cfg.s_b, cfg.b_t, cfg.t_ap
    r0, r2 = sb.dcm_child_from_parent().T, ta.dcm_child_from_parent().T
    t3 = np.asarray(cfg.ap_a.translation_m, dtype=float)
    v = [np.diag(var21[k:k + 3]) for k in range(0, 21, 3)]       # S-B t, r; B-T t, r; T-A' t, r; A'-A t

    def rot(link: LinkPose, r: np.ndarray, w: np.ndarray, var: np.ndarray) -> np.ndarray:
        # the rotation block of Chain.baseline_jacobian without its leading dcm_o_from_parent[k]:
        # child: R_k [w x]; parent: [R_k w x]; euler: [R_k w x] A_e (its square with var between)
        x = r @ skew(w) if link.rotation_error_axes == 'child' else skew(r @ w)
        if link.rotation_error_axes == 'euler':
            x = x @ euler_rate_axes(link)
        return x @ var @ x.T

    def trans(link: LinkPose, r: np.ndarray, var: np.ndarray) -> np.ndarray:
        return var if link.translation_error_axes == 'parent' else r @ var @ r.T

    if sb.rotation_error_axes == 'child':      # R_0 [w_1 x] = [R_0 w_1 x] R_0: y = R_0 w_1 carries it
        n_sb = r0 @ v[1] @ r0.T
    elif sb.rotation_error_axes == 'parent':
        n_sb = v[1]
    else:
        a0 = euler_rate_axes(sb)
        n_sb = a0 @ v[1] @ a0.T
    zero = np.zeros((3, 3))
    b_const = v[2] if bt.translation_error_axes == 'parent' else zero
    t_const = ((v[2] if bt.translation_error_axes == 'child' else zero) + trans(ta, r2, v[4])
               + rot(ta, r2, t3, v[5]) + r2 @ v[6] @ r2.T)
    return _SideTerms(r_sb=r0, t_sb=np.asarray(sb.translation_m, dtype=float),
                      w_t=np.asarray(ta.translation_m, dtype=float) + r2 @ t3,
                      s_const=trans(sb, r0, v[0]), n_sb=n_sb, b_const=b_const, t_const=t_const,
                      bt_mode=bt.rotation_error_axes, v_bt_rot=np.asarray(var21[9:12], dtype=float).copy(),
                      yaw_bt=dcm_from_rotvec(np.array([0.0, 0.0, math.radians(bt.reference_yaw_deg)])))


def static_variances(static: Allocation | None, rule: str = DEFAULT_RULE) -> np.ndarray:
    """
    Per-DOF variance (42,) [m^2, rad^2] of ``static`` under ``rule`` without the B-T measurement
    column (random and systematic parts added); zeros for None.
    """
    if static is None:
        return np.zeros(N_DOF)
    inp = error_inputs(scale_sources(static, 0.0, ('measurement',), links=('B1-T1', 'B2-T2')), rule)
    return inp.sigma_si ** 2 + inp.systematic_si ** 2


def nearest_index(stamps: Sequence[float], t: float) -> int | None:
    """Index of the stamp nearest to ``t`` in ascending ``stamps`` (ties: the earlier), None for an empty sequence."""
    n = len(stamps)
    if n == 0:
        return None
    k = bisect.bisect_left(stamps, t)          # stamps[k - 1] < t <= stamps[k]
    if k == n:
        return n - 1
    if k > 0 and t - stamps[k - 1] <= stamps[k] - t:
        return k - 1
    return k


def pair_index(t1: float, stamps2: Sequence[float], stamps_att: Sequence[float],
               tolerance_s: float) -> tuple[int, int] | None:
    """
    The pairing rule (module docstring): for a side-1 stamp ``t1``, the indices of the side-2 and
    attitude samples nearest to ``t1`` (stamps sorted ascending: ties go to the earlier), if the
    three stamps lie within ``tolerance_s`` (max - min); else None.
    """
    k2, ka = nearest_index(stamps2, t1), nearest_index(stamps_att, t1)
    if k2 is None or ka is None:
        return None
    ts = (t1, stamps2[k2], stamps_att[ka])
    return (k2, ka) if max(ts) - min(ts) <= tolerance_s else None


class Combiner:
    """
    The live combiner: buffers both sides' estimates and the attitude, pairs them, composes.
    Time is the caller's (``now_s``, the clock of the stamps); no ROS.

    :param geometry, placements, static, settings: as :class:`Composer`.
    :ivar state, reason: the state at the last :meth:`combine` / :meth:`status`.
    :ivar last: the last published :class:`CombinedBaseline` (None before the first).
    """

    def __init__(self, geometry: DualSideConfig, placements: dict[int, SidePlacement],
                 static: Allocation | None, settings: CombinerSettings) -> None:
        self.composer = Composer(geometry, placements, static, settings)
        self.settings = settings
        self._buf: dict[str, list] = {name: [] for name in STREAMS}
        self._stamps: dict[str, list[float]] = {name: [] for name in STREAMS}   # of _buf, ascending
        self.state = STATE_INIT
        self.reason = 'waiting for ' + ', '.join(STREAMS)
        self.last: CombinedBaseline | None = None
        self.rejected = 0                      # inputs refused with ValueError

    # -- inputs ------------------------------------------------------------------------------
    def add_side(self, side: int, stamp_s: float, position_m: ArrayLike, orientation_xyzw: ArrayLike,
                 covariance6: ArrayLike) -> None:
        """
        One side's estimate: ``position_m`` = ``m_hat`` (ICS, [m], (3,)), ``orientation_xyzw`` = OCS
        in ICS (unit quaternion), ``covariance6`` (6, 6) or (36,) row-major (REP-103 order, ICS axes).
        Raises ValueError naming the field; a rejected input changes nothing.
        """
        try:
            if side not in (1, 2):
                raise ValueError(f'side must be 1 or 2, got {side!r}')
            sample = _side_sample(stamp_s, position_m, orientation_xyzw, covariance6)
        except ValueError:
            self.rejected += 1
            raise
        self._insert(f'side{side}', sample)

    def add_side_values(self, side: int, stamp_s: float, values: Sequence[float]) -> None:
        """
        :meth:`add_side` of the 43 values of a ``baseline`` message (position [m], orientation
        x y z w, covariance row-major), as the node decodes them: the same checks and errors.
        """
        try:
            if side not in (1, 2):
                raise ValueError(f'side must be 1 or 2, got {side!r}')
            sample = _side_sample_of_values(stamp_s, values)
        except ValueError:
            self.rejected += 1
            raise
        self._insert(f'side{side}', sample)

    def add_attitude(self, stamp_s: float, q_os_xyzw: ArrayLike, covariance3: ArrayLike) -> None:
        """
        The star sensor's body attitude ``R_OS``: orientation of S in O (unit quaternion), covariance
        (3, 3) or (9,) of a small turn in O axes [rad^2].  Raises ValueError naming the field.
        """
        try:
            sample = _att_sample(stamp_s, q_os_xyzw, covariance3)
        except ValueError:
            self.rejected += 1
            raise
        self._insert('attitude', sample)

    def _insert(self, name: str, sample) -> None:
        buf, stamps = self._buf[name], self._stamps[name]
        k = bisect.bisect_left(stamps, sample.stamp_s)
        if k < len(buf) and stamps[k] == sample.stamp_s:
            buf[k] = sample                    # the same stamp again: the newer message wins
        else:
            buf.insert(k, sample)
            stamps.insert(k, sample.stamp_s)
        cut = bisect.bisect_left(stamps, stamps[-1] - self.settings.history_s)
        if cut:                                # older than history_s before the newest
            del buf[:cut], stamps[:cut]

    # -- state -------------------------------------------------------------------------------
    def newest_stamps(self) -> dict[str, float | None]:
        """stream -> its newest stamp [s] (None before the first)."""
        return {n: (b[-1] if b else None) for n, b in self._stamps.items()}

    def stale_streams(self, now_s: float) -> list[str]:
        """The streams (:data:`STREAMS` order) whose newest stamp is older than ``stale_after_s``."""
        lim = self.settings.stale_after_s
        return [n for n, b in self._stamps.items() if not b or now_s - b[-1] > lim]

    def status(self, now_s: float) -> tuple[str, str]:
        """Evaluate and return ``(state, reason)`` at ``now_s`` (module docstring), without composing."""
        now_s = _stamp(now_s, 'now_s')
        return self._evaluate(now_s, self.stale_streams(now_s))

    def _evaluate(self, now_s: float, stale: list[str]) -> tuple[str, str]:
        """:meth:`status` with the stale streams at ``now_s`` known."""
        if self.state == STATE_INIT:
            missing = [n for n, t in self.newest_stamps().items() if t is None]
            if missing:
                self.reason = 'waiting for ' + ', '.join(missing)
            elif stale:
                self.reason = ', '.join(stale) + ' stale'
            else:
                self.reason = f'waiting for a side1/side2/attitude triple within {self.settings.pair_tolerance_s:g} s'
            return self.state, self.reason
        if self.state == STATE_SAFE:
            return self.state, self.reason
        if 'attitude' in stale or {'side1', 'side2'} <= set(stale):
            self.state, self.reason = STATE_COASTING, ', '.join(stale) + ' stale'
        elif stale:
            self.state, self.reason = STATE_DEGRADED, ', '.join(stale) + ' stale'
        elif self.last is not None and now_s - self.last.stamp_s > self.settings.stale_after_s:
            self.state = STATE_DEGRADED
            self.reason = f'no side1/side2/attitude triple within {self.settings.pair_tolerance_s:g} s'
        else:
            self.state, self.reason = STATE_OK, ''
        return self.state, self.reason

    # -- output ------------------------------------------------------------------------------
    def combine(self, now_s: float) -> CombinedBaseline | None:
        """
        The newest not yet published triple (:func:`pair_index`) composed, or None: nothing new to
        pair, or a stream is stale at ``now_s`` (DEGRADED or COASTING: nothing is published then),
        or the output failed its integrity check (SAFE).  A fresh triple always composes, also out of
        the ``no ... triple`` DEGRADED state.
        """
        now_s = _stamp(now_s, 'now_s')
        stale = self.stale_streams(now_s)
        self._evaluate(now_s, stale)
        if stale:                              # DEGRADED, COASTING (or INITIALISING, SAFE): publish nothing
            return None
        b1, b2, ba = self._buf['side1'], self._buf['side2'], self._buf['attitude']
        s2, sa = self._stamps['side2'], self._stamps['attitude']
        last_t = -math.inf if self.last is None else self.last.stamp_s
        for s1 in reversed(b1):
            if s1.stamp_s <= last_t:
                break
            idx = pair_index(s1.stamp_s, s2, sa, self.settings.pair_tolerance_s)
            if idx is None:
                continue
            x2, xa = b2[idx[0]], ba[idx[1]]
            out = self.composer.compose((s1.m, s1.q, s1.cov), (x2.m, x2.q, x2.cov), (xa.q, xa.cov),
                                        (s1.stamp_s, x2.stamp_s, xa.stamp_s))
            problem = _integrity(out)
            if problem:
                self.state, self.reason = STATE_SAFE, f'output integrity: {problem}'
                return None
            self.state, self.reason = STATE_OK, ''
            self.last = out
            return out
        return None


def _integrity(out: CombinedBaseline) -> str:
    """'' if the output is sound, else what is wrong."""
    P = out.covariance_o_m2
    vals = (*out.baseline_o_m.tolist(), *P.ravel().tolist(), out.length_m, out.angle_rad, out.sigma_length_m,
            out.sigma_angle_rad)
    if not _finite(vals) and not all(map(math.isfinite, vals)):
        return 'non-finite baseline or covariance'
    if not _positive_definite3(vals[3:12]):    # positive definite (always, with any static term): PSD, cheaply
        if float(np.min(np.linalg.eigvalsh(P))) < -_PSD_TOL * float(np.abs(P).max()):
            return 'covariance not positive semi-definite'
    return ''


def _series(arrays, name: str, kind: str) -> list:
    """Validated samples of a recorded series (stamps ascending)."""
    try:
        cols = [np.asarray(a, dtype=float) for a in arrays]
    except (TypeError, ValueError):
        raise ValueError(f'{name}: arrays of numbers expected') from None
    if kind == 'side':
        if len(cols) != 4:
            raise ValueError(f'{name}: (stamps_s, positions_m, orientations_xyzw, covariances6) expected')
    elif len(cols) != 3:
        raise ValueError(f'{name}: (stamps_s, q_os_xyzw, covariances3) expected')
    n = cols[0].shape[0] if cols[0].ndim == 1 else -1
    if n < 0 or any(c.shape[:1] != (n,) for c in cols):
        raise ValueError(f'{name}: every array needs the same leading length')
    out = []
    for k in range(n):
        where = f'{name}[{k}]'
        t = _stamp(cols[0][k], f'{where}.stamp_s')
        if kind == 'side':
            out.append(_SideSample(t, _vector(cols[1][k], 3, f'{where}.position_m'),
                                   _quaternion(cols[2][k], f'{where}.orientation_xyzw'),
                                   _covariance(cols[3][k], 6, f'{where}.covariance6')))
        else:
            out.append(_AttSample(t, _quaternion(cols[1][k], f'{where}.q_os_xyzw'),
                                  _covariance(cols[2][k], 3, f'{where}.covariance3')))
    out.sort(key=lambda s: s.stamp_s)
    return out


def draw_static(composer: 'Composer', rng: np.random.Generator) -> np.ndarray:
    """
    One run's static errors (42,) [m, rad] in the DOF order of :data:`.geometry.DOFS`: each
    ``N(0, var)`` with ``var`` the combiner's static variance (:attr:`Composer.static_var`: the
    allocation under its rule, the B-T measurement column removed), drawn once per run and put in
    the truth only (issue #16: "static errors are drawn once per run from an allocation file").
    """
    return rng.standard_normal(N_DOF) * np.sqrt(composer.static_var)


def truth_baseline(composer: 'Composer', side1: SidePose, side2: SidePose, q_os_xyzw: ArrayLike,
                   static_errors: ArrayLike) -> np.ndarray:
    """
    The true dual-side baseline ``T_A1A2`` in O axes [m], (3,): the exact chain of the geometry
    with the sides' **true** B-T poses (each side's truth ``m`` [m] ICS and the orientation of OCS
    in ICS), the true attitude ``R_OS`` (orientation of S in O) and the run's static errors
    (:func:`draw_static`), exactly (:meth:`.chain.Chain.baseline_error` at the live chain).
    """
    chain = composer.chain(side1, side2, q_os_xyzw)
    dx = np.asarray(static_errors, dtype=float).reshape(N_DOF, 1)
    return chain.baseline_o_m + chain.baseline_error(dx)[:, 0]


def compose_offline(geometry: DualSideConfig, placements: dict[int, SidePlacement], static: Allocation | None,
                    settings: CombinerSettings, side1: SideSeries, side2: SideSeries,
                    attitude: AttitudeSeries) -> list[CombinedBaseline]:
    """
    The combiner's composition on recorded series: every side-1 sample that pairs
    (:func:`pair_index`) gives one :class:`CombinedBaseline` (state ``OK``), in stamp order.

    :param side1: ``(stamps_s (n,), positions_m (n, 3), orientations_xyzw (n, 4), covariances6 (n, 6, 6))``.
    :param side2: the same for side 2.
    :param attitude: ``(stamps_s (n,), q_os_xyzw (n, 4), covariances3 (n, 3, 3))``.
    """
    comp = Composer(geometry, placements, static, settings)
    a1, a2 = _series(side1, 'side1', 'side'), _series(side2, 'side2', 'side')
    aa = _series(attitude, 'attitude', 'attitude')
    s2, sa = [s.stamp_s for s in a2], [s.stamp_s for s in aa]
    out = []
    for s1 in a1:
        idx = pair_index(s1.stamp_s, s2, sa, settings.pair_tolerance_s)
        if idx is None:
            continue
        x2, xa = a2[idx[0]], aa[idx[1]]
        out.append(comp.compose((s1.m, s1.q, s1.cov), (x2.m, x2.q, x2.cov), (xa.q, xa.cov),
                                (s1.stamp_s, x2.stamp_s, xa.stamp_s)))
    return out


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LiveBudget:
    """
    The budget with the B-T measurement column replaced by the estimators' posterior covariances,
    beside the allocation's own (at the nominal geometry).  SI; :meth:`summary` in mm / arcsec / um.

    :ivar sigma_length_m, sigma_angle_rad: 1 sigma of ``L`` [m] and ``J`` [rad], live.
    :ivar allocation_sigma_length_m, allocation_sigma_angle_rad: the same with the allocation's
        measurement column (paper B's 300 um / 50 arcsec, 3 sigma), i.e. the linear budget.
    :ivar measurement_sigma3: side -> the estimator's B-T link 3 sigma (6,) [m, rad] (diagonal of
        :meth:`SidePlacement.bt_link_covariance`); ``allocation_measurement_sigma3`` the allocation's
        measurement column as the file prints it (3 sigma).
    :ivar contributions: term ('side1', 'side2', 'attitude', 'static') -> variances (dL^2, dJ^2).
    :ivar k_sigma, requirement_length_m, requirement_angle_rad: the requirement.
    """

    sigma_length_m: float
    sigma_angle_rad: float
    allocation_sigma_length_m: float
    allocation_sigma_angle_rad: float
    measurement_sigma3: dict
    allocation_measurement_sigma3: dict
    contributions: dict
    k_sigma: float
    requirement_length_m: float
    requirement_angle_rad: float
    rule: str

    @property
    def margin_length_m(self) -> float:
        """``requirement - k sigma_L`` [m]; >= 0 when it holds."""
        return self.requirement_length_m - self.k_sigma * self.sigma_length_m

    @property
    def margin_angle_rad(self) -> float:
        """``requirement - k sigma_J`` [rad]."""
        return self.requirement_angle_rad - self.k_sigma * self.sigma_angle_rad

    @property
    def holds(self) -> bool:
        """Both requirements met at ``k_sigma``."""
        return self.margin_length_m >= 0.0 and self.margin_angle_rad >= 0.0

    def summary(self) -> dict:
        """JSON-ready, display units (mm, arcsec, um)."""
        def disp(v):
            v = np.asarray(v)
            return [float(x / UM) for x in v[:3]] + [float(x / ARCSEC) for x in v[3:]]

        k = self.k_sigma
        return dict(
            rule=self.rule, k_sigma=k,
            length_sigma_mm=self.sigma_length_m * 1e3, length_3sigma_mm=3 * self.sigma_length_m * 1e3,
            length_k_sigma_mm=k * self.sigma_length_m * 1e3,
            angle_sigma_arcsec=self.sigma_angle_rad / ARCSEC, angle_3sigma_arcsec=3 * self.sigma_angle_rad / ARCSEC,
            angle_k_sigma_arcsec=k * self.sigma_angle_rad / ARCSEC,
            allocation_length_k_sigma_mm=k * self.allocation_sigma_length_m * 1e3,
            allocation_angle_k_sigma_arcsec=k * self.allocation_sigma_angle_rad / ARCSEC,
            requirement_length_mm=self.requirement_length_m * 1e3,
            requirement_angle_arcsec=self.requirement_angle_rad / ARCSEC,
            margin_length_mm=self.margin_length_m * 1e3, margin_angle_arcsec=self.margin_angle_rad / ARCSEC,
            holds=self.holds,
            measurement_3sigma_um_arcsec={f'side{i}': disp(v) for i, v in self.measurement_sigma3.items()},
            allocation_measurement_3sigma_um_arcsec={f'side{i}': disp(v)
                                                     for i, v in self.allocation_measurement_sigma3.items()},
            contributions_k_sigma_mm_arcsec={
                n: [k * math.sqrt(max(v[0], 0.0)) * 1e3, k * math.sqrt(max(v[1], 0.0)) / ARCSEC]
                for n, v in self.contributions.items()})


def live_budget(geometry: DualSideConfig, placements: dict[int, SidePlacement], static: Allocation | None,
                settings: CombinerSettings, cov6_side1: ArrayLike, cov6_side2: ArrayLike,
                cov3_attitude: ArrayLike | None = None, *,
                reference: Allocation | None = None,
                at: tuple[SidePose, SidePose, ArrayLike] | None = None) -> LiveBudget:
    """
    The budget the flying system achieves: the linear budget at the nominal geometry (the nominal
    side poses and ``R_OS``; or ``at = (side1 (m, q), side2 (m, q), q_os)``, the live poses of a
    triple, where the combiner evaluates it: then equal to its sigma_L, sigma_J; through the same
    :class:`Composer` as the combiner) with each B-T
    measurement term taken from the side's posterior covariance ``cov6_side*`` (6, 6; the
    ``baseline`` topic's convention), the attitude's ``cov3_attitude`` (3, 3; default zero: paper B
    has no attitude term) and ``static`` without its B-T measurement column.

    Beside it, the allocation's own budget: ``reference`` (default ``static``, else paper B's Table 5,
    :func:`.allocation.paper_b_allocation`) with its measurement column, same rule and geometry:
    equal to :func:`.montecarlo.linear_budget` under ``physical``; under ``paper`` it also holds
    the rule's systematic (calibration) covariance, which ``linear_budget`` reports apart.
    """
    comp = Composer(geometry, placements, static, settings)
    c1 = _covariance(cov6_side1, 6, 'cov6_side1')
    c2 = _covariance(cov6_side2, 6, 'cov6_side2')
    ca = np.zeros((3, 3)) if cov3_attitude is None else _covariance(cov3_attitude, 3, 'cov3_attitude')
    if at is None:
        poses = {i: (p.nominal_m_ics, quat_from_dcm(p.nominal_dcm_ocs_from_ics.T)) for i, p in placements.items()}
        q_os = comp.nominal_attitude()
    else:
        poses, q_os = {1: at[0], 2: at[1]}, at[2]
    chain = comp.chain(poses[1], poses[2], q_os)
    jac = comp.jacobian(chain, poses[1], poses[2])
    jx = chain.baseline_jacobian()
    grad = np.vstack(chain.output_gradients())            # (2, 3)

    def out2(j, c):
        g = grad @ j
        return np.diag(g @ c @ g.T).copy()

    contrib = {'side1': out2(jac[:, :6], c1), 'side2': out2(jac[:, 6:12], c2),
               'attitude': out2(jac[:, 12:], ca), 'static': out2(jx, np.diag(comp.static_var))}
    var = sum(contrib.values())
    ref = reference if reference is not None else (static if static is not None else paper_b_allocation())
    inp = error_inputs(ref, settings.rule)
    nominal = Chain(geometry)                              # the allocation's budget: at the nominal geometry
    g_ref = np.vstack(nominal.output_gradients()) @ nominal.baseline_jacobian()
    var_ref = np.diag(g_ref @ np.diag(inp.sigma_si ** 2 + inp.systematic_si ** 2) @ g_ref.T).copy()
    meas = {i: 3.0 * np.sqrt(np.clip(np.diag(placements[i].bt_link_covariance(c)), 0.0, None))
            for i, c in ((1, c1), (2, c2))}
    face = 3.0 * sigma_by_source(ref)['measurement']       # the 3-sigma values as the file prints them
    alloc_meas = {i: face[bt_dof_indices(i)] for i in (1, 2)}
    return LiveBudget(math.sqrt(var[0]), math.sqrt(var[1]), math.sqrt(var_ref[0]), math.sqrt(var_ref[1]),
                      meas, alloc_meas, contrib, settings.k_sigma, settings.requirement_length_m,
                      settings.requirement_angle_rad, settings.rule)
