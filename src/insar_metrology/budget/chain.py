"""
The coordinate chain of paper B (eqs 1-4), exactly and to first order (eqs 6, 9, 10).

Per side, with level ``k`` = 0 (S-B), 1 (B-T), 2 (T-A'), 3 (A'-A), ``R_k`` the nominal
``dcm_parent_from_child`` and ``t_k`` the child origin in parent axes [m], the antenna centre
``A`` seen from the parent of level ``k`` is (eq. 1, nested)::

    w_3 = t_3                      (A in A' axes)
    w_k = t_k + R_k w_{k+1}        (A in the parent-of-k axes);  T_OA = T_OS + R_OS w_0 (O axes)

With errors ``dt_k`` [m] and ``theta_k`` [rad] in the axes that the link's configuration names
(:class:`~.geometry.LinkPose` ``translation_error_axes``, ``rotation_error_axes``), the perturbed
link is ``t_k' = t_k + P_k dt_k`` (``P_k = I`` for 'parent', ``R_k`` for 'child': nominal child
axes) and, with ``E_k = dcm_from_rotvec(theta_k)`` (:mod:`insar_metrology.core.frames`),

- 'child':  ``R_k' = R_k E_k^T``  (the default);
- 'parent': ``R_k' = E_k^T R_k``;
- 'euler':  ``R_k' = M0 X M1 Y M2 Z`` with ``R_k = M0 M1 M2`` (:meth:`~.geometry.LinkPose.euler_factors`)
  and ``X, Y, Z`` the active rotations by ``theta_k`` x, y, z about e_x, e_y, e_z, i.e. the install
  angles perturbed.

The *error* of ``w`` then obeys, exactly, with ``v = w_{k+1} + dw_{k+1}`` and
``D(theta) = E^T - I`` (``D(theta) u = s theta x u + c theta x (theta x u)``, Rodrigues,
``s = sin t / t``, ``c = (1 - cos t) / t^2``, ``t = |theta|``)::

    dw_3 = dt_3
    'child':  dw_k = P_k dt_k + R_k [ D(theta_k) v + dw_{k+1} ]
    'parent': dw_k = P_k dt_k + D(theta_k) (R_k v) + R_k dw_{k+1}
    'euler':  the same step through the three factors, each elementary rotation in error form.
  Working with the
errors instead of differencing two 60 m chains keeps full relative precision on micrometre errors,
which is what lets the vectorised and per-sample implementations agree to 1e-12.

Outputs (eqs 2-4), with ``b = T_A1A2 = T_OA1 - T_OA2`` in O axes [m]: the length ``L = |b|`` [m]
and the angle to the O horizontal plane ``J = atan(b_z / sqrt(b_x^2 + b_y^2))`` [rad].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from insar_metrology.core.frames import DEG, skew
from insar_metrology.budget.geometry import (DOFS, N_DOF, DualSideConfig, SideConfig, _link_dcm, _link_factors,
                                             dcm_from_angles_xyz)

__all__ = ['Chain', 'output_errors_from_baseline_error', 'baseline_error_loop', 'output_errors_loop',
           'exact_outputs_naive']

# Per side: 21 error components, in the DOF order of geometry.DOFS.
_SIDE_SLICES = {1: slice(0, 21), 2: slice(21, 42)}
# Offsets inside one side's 21-vector: (translation slice, rotation slice or None) per level.
_LEVEL_SLICES = ((slice(0, 3), slice(3, 6)), (slice(6, 9), slice(9, 12)),
                 (slice(12, 15), slice(15, 18)), (slice(18, 21), None))


@dataclass(frozen=True)
class _Side:
    R: tuple[np.ndarray, ...]         # nominal dcm_parent_from_child, levels 0..2, (3, 3)
    t: tuple[np.ndarray, ...]         # child origin in parent axes [m], levels 0..3, (3,)
    w: tuple[np.ndarray, ...]         # A in the parent-of-level-k axes [m], levels 0..3, (3,)
    dcm_o_from_parent: tuple[np.ndarray, ...]   # levels 0..3, (3, 3)
    t_axes: tuple[str, ...]           # translation_error_axes, levels 0..2 (level 3: parent)
    r_axes: tuple[str, ...]           # rotation_error_axes, levels 0..2
    M: tuple[tuple[np.ndarray, ...], ...]        # euler factors (M0, M1, M2), levels 0..2
    Mw: tuple[tuple[np.ndarray, np.ndarray], ...]  # (M2 w_{k+1}, M1 M2 w_{k+1}), levels 0..2


def _side(cfg: SideConfig, dcm_o_from_s: np.ndarray) -> _Side:
    links = (cfg.s_b, cfg.b_t, cfg.t_ap)
    R = tuple(_link_dcm(p).T for p in links)             # cached by the link's value (read-only)
    t = tuple(np.asarray(p.translation_m, dtype=float) for p in links) + (
        np.asarray(cfg.ap_a.translation_m, dtype=float),)
    w = [None, None, None, t[3]]
    for k in (2, 1, 0):
        w[k] = t[k] + R[k] @ w[k + 1]
    c = [dcm_o_from_s]
    for k in range(3):
        c.append(c[-1] @ R[k])
    M = tuple(_link_factors(p) for p in links)
    Mw = tuple((M[k][2] @ w[k + 1], M[k][1] @ M[k][2] @ w[k + 1]) for k in range(3))
    return _Side(R, t, tuple(w), tuple(c), tuple(p.translation_error_axes for p in links),
                 tuple(p.rotation_error_axes for p in links), M, Mw)


def _euler_axes(M: tuple[np.ndarray, ...]) -> np.ndarray:
    """(3, 3): columns are the parent-axes rotation axes of the three install angles (x, y', z'')."""
    m0, m1, m2 = M
    m01 = m0 @ m1
    out = np.empty((3, 3))
    out[:, 0], out[:, 1], out[:, 2] = m0[:, 0], m01[:, 1], m01 @ m2[:, 2]
    return out


class Chain:
    """
    The nominal dual-side chain and its error propagation.

    :param config: nominal geometry.
    """

    def __init__(self, config: DualSideConfig):
        self.config = config
        s = config.s_in_o
        #: dcm_o_from_s (paper R_OS), (3, 3)
        self.dcm_o_from_s = s.dcm_child_from_parent().T
        self.t_os_o_m = np.asarray(s.translation_m, dtype=float)
        self.sides = {1: _side(config.side1, self.dcm_o_from_s), 2: _side(config.side2, self.dcm_o_from_s)}
        #: T_OA of each side in O axes [m]
        self.t_oa_o_m = {i: self.t_os_o_m + self.dcm_o_from_s @ sd.w[0] for i, sd in self.sides.items()}
        #: nominal baseline b = T_A1A2 = T_OA1 - T_OA2 in O axes [m], shape (3,)
        self.baseline_o_m = self.t_oa_o_m[1] - self.t_oa_o_m[2]
        b = self.baseline_o_m
        self.length_m = float(np.linalg.norm(b))
        self.horizontal_m = float(math.hypot(b[0], b[1]))
        self.angle_rad = float(math.atan2(b[2], self.horizontal_m))

    # -- first order ---------------------------------------------------------------------------
    def output_gradients(self) -> tuple[np.ndarray, np.ndarray]:
        """
        ``C_L`` (eq. 6, [m/m]) and ``C_J`` (eq. 9, [rad/m]): gradients of ``L`` and ``J`` with respect
        to the baseline vector ``b`` in O axes, each shape (3,).
        """
        x, y, z = self.baseline_o_m
        L, Ls = self.length_m, self.horizontal_m
        c_l = self.baseline_o_m / L
        c_j = np.array([-z * x / (L * L * Ls), -z * y / (L * L * Ls), Ls / (L * L)])
        return c_l, c_j

    def baseline_jacobian(self) -> np.ndarray:
        """
        First-order ``d b / d x`` (eq. 10 for all 42 DOF): shape (3, 42), O axes [m/m] for translation
        DOFs and [m/rad] for rotation DOFs.  Side 2 enters with a minus sign (``b = T_OA1 - T_OA2``).
        """
        jac = np.zeros((3, N_DOF))
        for i, sd in self.sides.items():
            sign = 1.0 if i == 1 else -1.0
            base = _SIDE_SLICES[i].start
            for k, (ts, rs) in enumerate(_LEVEL_SLICES):
                # translation error of level k: d T_OA = dcm_o_from_parent dt (parent axes) or
                # dcm_o_from_child dt (child axes)
                child_t = k < 3 and sd.t_axes[k] == 'child'
                jac[:, base + ts.start: base + ts.stop] = sign * sd.dcm_o_from_parent[k + 1 if child_t else k]
                if rs is None:
                    continue
                if sd.r_axes[k] == 'child':
                    # d T_OA = dcm_o_from_child (theta x w_{k+1}) = -dcm_o_from_child [w_{k+1} x] theta
                    block = -sd.dcm_o_from_parent[k + 1] @ skew(sd.w[k + 1])
                else:
                    # parent axes: d T_OA = dcm_o_from_parent (omega x R_k w_{k+1}), omega = theta
                    # ('parent') or the install-angle axes times theta ('euler')
                    block = -sd.dcm_o_from_parent[k] @ skew(sd.R[k] @ sd.w[k + 1])
                    if sd.r_axes[k] == 'euler':
                        block = block @ _euler_axes(sd.M[k])
                jac[:, base + rs.start: base + rs.stop] = sign * block
        return jac

    def sensitivities(self) -> np.ndarray:
        """
        Analytic first-order sensitivities (eqs 6, 9, 10): ``[dL/dx; dJ/dx]``, shape (2, 42), SI
        ([m/m], [m/rad], [rad/m], [rad/rad]).  See :mod:`insar_metrology.budget.sensitivity` for units.
        """
        c_l, c_j = self.output_gradients()
        return np.vstack([c_l, c_j]) @ self.baseline_jacobian()

    # -- exact ---------------------------------------------------------------------------------
    def baseline_error(self, dx: np.ndarray) -> np.ndarray:
        """
        Exact error of the baseline vector, vectorised.

        :param dx: DOF errors, shape (42, n) (SI: m, rad; frames as in :mod:`.geometry`); each row
            contiguous (structure of arrays).
        :return: ``delta b`` in O axes [m], shape (3, n).
        """
        dx = np.asarray(dx, dtype=float)
        if dx.ndim != 2 or dx.shape[0] != N_DOF:
            raise ValueError(f'dx must have shape (42, n), got {dx.shape}')
        d = [self._side_error(i, dx[_SIDE_SLICES[i]]) for i in (1, 2)]
        return self.dcm_o_from_s @ (d[0] - d[1])

    def _side_error(self, i: int, e: np.ndarray) -> np.ndarray:
        sd = self.sides[i]
        dw = e[18:21].copy()                                  # dw_3 = dt_3, A' axes
        for k in (2, 1, 0):
            ts, rs = _LEVEL_SLICES[k]
            th = e[rs]                                        # (3, n), axes per sd.r_axes[k]
            mode = sd.r_axes[k]
            child_t = sd.t_axes[k] == 'child'                 # then R_k dt_k: folded into R_k (...)
            if mode == 'child':
                v = dw + sd.w[k + 1][:, None]                 # w_{k+1} + dw_{k+1}
                inner = _rot_minus_identity(th, v)
                inner += dw
                if child_t:
                    inner += e[ts]
                dw = sd.R[k] @ inner
            elif mode == 'parent':
                u = sd.R[k] @ (dw + sd.w[k + 1][:, None])     # R_k v, parent axes
                dw = _rot_minus_identity(th, u) + sd.R[k] @ (dw + e[ts] if child_t else dw)
            else:                                             # 'euler': through M2 Z, M1 Y, M0 X
                m0, m1, m2 = sd.M[k]
                zero = np.zeros_like(th[0])
                v = dw + sd.w[k + 1][:, None]
                d = m2 @ (_rot_minus_identity(np.stack([zero, zero, th[2]]), v) + dw)
                p = d + sd.Mw[k][0][:, None]                  # M2 Z v
                d = m1 @ (_rot_minus_identity(np.stack([zero, th[1], zero]), p) + d)
                q = d + sd.Mw[k][1][:, None]                  # M1 Y M2 Z v
                dw = m0 @ (_rot_minus_identity(np.stack([th[0], zero, zero]), q) + d)
                if child_t:
                    dw += sd.R[k] @ e[ts]
            if not child_t:
                dw += e[ts]
        return dw

    def output_errors(self, dx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Exact errors of the baseline length [m] and angle [rad], vectorised.

        :param dx: DOF errors, shape (42, n) [m, rad].
        :return: ``(dL, dJ)``, each shape (n,).
        """
        return output_errors_from_baseline_error(self.baseline_o_m, self.baseline_error(dx))

    def exact_sensitivities(self, step_m: float = 1e-6, step_rad: float = 1e-6) -> np.ndarray:
        """
        Sensitivities by central differences of the exact chain, shape (2, 42), SI like
        :meth:`sensitivities`.
        """
        h = np.array([step_rad if d.kind == 'angle' else step_m for d in DOFS])
        dx = np.zeros((N_DOF, 2 * N_DOF))
        idx = np.arange(N_DOF)
        dx[idx, idx] = h
        dx[idx, N_DOF + idx] = -h
        dl, dj = self.output_errors(dx)
        return np.vstack([(dl[:N_DOF] - dl[N_DOF:]) / (2 * h), (dj[:N_DOF] - dj[N_DOF:]) / (2 * h)])


def _rot_minus_identity(th: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``D(theta) v = (E^T - I) v = s theta x v + c theta x (theta x v)``, columns of (3, n), exactly."""
    s, c = _rodrigues_coefficients(th)
    u0 = th[1] * v[2] - th[2] * v[1]
    u1 = th[2] * v[0] - th[0] * v[2]
    u2 = th[0] * v[1] - th[1] * v[0]
    r0 = th[1] * u2 - th[2] * u1
    r1 = th[2] * u0 - th[0] * u2
    r2 = th[0] * u1 - th[1] * u0
    out = np.empty_like(v)
    out[0] = s * u0 + c * r0
    out[1] = s * u1 + c * r1
    out[2] = s * u2 + c * r2
    return out


def _rodrigues_coefficients(th: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``sin t / t`` and ``(1 - cos t)/t^2`` of the rotation vectors ``th`` (3, n), full precision."""
    t2 = th[0] * th[0] + th[1] * th[1] + th[2] * th[2]
    # Taylor series in t^2, exact to double precision for t < 1e-2 rad (next terms < 1e-27).
    s = 1.0 + t2 * (-1.0 / 6 + t2 * (1.0 / 120 + t2 * (-1.0 / 5040 + t2 * (1.0 / 362880))))
    c = 0.5 + t2 * (-1.0 / 24 + t2 * (1.0 / 720 + t2 * (-1.0 / 40320 + t2 * (1.0 / 3628800))))
    big = t2 >= 1e-4
    if np.any(big):
        t = np.sqrt(t2[big])
        s[big] = np.sin(t) / t
        c[big] = 2.0 * np.sin(0.5 * t) ** 2 / t2[big]
    return s, c


def output_errors_from_baseline_error(b: np.ndarray, db: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    Exact ``dL`` [m] and ``dJ`` [rad] of the baseline ``b`` (3,) [m] perturbed by ``db`` (3, ...) [m],
    both in O axes, without cancellation:
    ``dL = (2 b.db + |db|^2) / (|b + db| + |b|)`` and
    ``dJ = atan2(rho dz - z drho, rho rho' + z z')`` with ``rho`` the horizontal norm.
    """
    db = np.asarray(db, dtype=float)
    bx, by, bz = (float(v) for v in b)
    L = math.sqrt(bx * bx + by * by + bz * bz)
    rho = math.hypot(bx, by)
    dx, dy, dz = db[0], db[1], db[2]
    nx, ny, nz = bx + dx, by + dy, bz + dz
    dh2 = 2.0 * (bx * dx + by * dy) + dx * dx + dy * dy        # rho'^2 - rho^2
    rho_new = np.sqrt(nx * nx + ny * ny)
    drho = dh2 / (rho_new + rho)
    dl = (dh2 + 2.0 * bz * dz + dz * dz) / (np.sqrt(nx * nx + ny * ny + nz * nz) + L)
    dj = np.arctan2(rho * dz - bz * drho, rho * rho_new + bz * nz)
    return dl, dj


# -- the per-sample reference oracle -------------------------------------------------------------
def baseline_error_loop(chain: Chain, dx: np.ndarray) -> np.ndarray:
    """
    Straightforward per-sample implementation of :meth:`Chain.baseline_error` (the test oracle).

    Builds each perturbation matrix ``D_k = E_k^T - I = s [theta x] + c [theta x]^2`` with
    :func:`insar_metrology.core.frames.skew` and walks the chain one sample and one link at a time.

    :param dx: shape (42, n) [m, rad].
    :return: ``delta b`` in O axes [m], shape (3, n).
    """
    dx = np.asarray(dx, dtype=float)
    n = dx.shape[1]
    out = np.empty((3, n))
    for j in range(n):
        e = dx[:, j]
        dw_side = []
        for i in (1, 2):
            sd = chain.sides[i]
            es = e[_SIDE_SLICES[i]]
            dw = es[18:21].copy()
            for k in (2, 1, 0):
                ts, rs = _LEVEL_SLICES[k]
                th = es[rs]
                t2 = float(th @ th)
                if t2 == 0.0:
                    s, c = 1.0, 0.5
                else:
                    t = math.sqrt(t2)
                    s = math.sin(t) / t
                    c = 2.0 * math.sin(0.5 * t) ** 2 / t2
                dt = sd.R[k] @ es[ts] if sd.t_axes[k] == 'child' else es[ts]
                mode = sd.r_axes[k]
                if mode == 'euler':       # the three factors as matrices, perturbed one by one
                    m0, m1, m2 = sd.M[k]
                    dm = [_d_matrix(np.array([th[0], 0.0, 0.0])), _d_matrix(np.array([0.0, th[1], 0.0])),
                          _d_matrix(np.array([0.0, 0.0, th[2]]))]
                    v = sd.w[k + 1] + dw
                    d = m2 @ (dm[2] @ v + dw)
                    d = m1 @ (dm[1] @ (sd.Mw[k][0] + d) + d)
                    dw = dt + m0 @ (dm[0] @ (sd.Mw[k][1] + d) + d)
                    continue
                K = skew(th)
                D = s * K + c * (K @ K)
                if mode == 'child':
                    dw = dt + sd.R[k] @ (D @ (sd.w[k + 1] + dw) + dw)
                else:
                    dw = dt + D @ (sd.R[k] @ (sd.w[k + 1] + dw)) + sd.R[k] @ dw
            dw_side.append(dw)
        out[:, j] = chain.dcm_o_from_s @ (dw_side[0] - dw_side[1])
    return out


def _d_matrix(th: np.ndarray) -> np.ndarray:
    """``D(theta) = E^T - I = s [theta x] + c [theta x]^2`` as a (3, 3) matrix (the loop oracle's form)."""
    t2 = float(th @ th)
    if t2 == 0.0:
        return np.zeros((3, 3))
    t = math.sqrt(t2)
    K = skew(th)
    return math.sin(t) / t * K + 2.0 * math.sin(0.5 * t) ** 2 / t2 * (K @ K)


def output_errors_loop(chain: Chain, dx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample ``(dL [m], dJ [rad])``, each shape (n,): the oracle for :meth:`Chain.output_errors`."""
    db = baseline_error_loop(chain, dx)
    dl = np.empty(db.shape[1])
    dj = np.empty(db.shape[1])
    for j in range(db.shape[1]):
        a, b = output_errors_from_baseline_error(chain.baseline_o_m, db[:, j])
        dl[j], dj[j] = float(a), float(b)
    return dl, dj


def exact_outputs_naive(config: DualSideConfig, dx: np.ndarray) -> tuple[float, float]:
    """
    ``(L [m], J [rad])`` of the chain rebuilt from scratch with perturbed DCMs (eq. 1 as printed):
    an independent textbook evaluation for tests.  ``dx`` shape (42,).
    """
    from insar_metrology.core.frames import dcm_from_rotvec

    def side(cfg: SideConfig, e: np.ndarray) -> np.ndarray:
        poses = (cfg.s_b, cfg.b_t, cfg.t_ap)
        R = []
        t = []
        for k, p in enumerate(poses):
            yaw = dcm_from_rotvec(np.array([0.0, 0.0, math.radians(p.reference_yaw_deg)]))
            install = dcm_from_angles_xyz(np.asarray(p.angles_xyz_deg) * DEG)
            th = e[6 * k + 3: 6 * k + 6]
            if p.rotation_error_axes == 'child':
                dcm_c_p = dcm_from_rotvec(th) @ install @ yaw
            elif p.rotation_error_axes == 'parent':
                dcm_c_p = install @ yaw @ dcm_from_rotvec(th)
            else:                                              # 'euler': the install angles perturbed
                dcm_c_p = dcm_from_angles_xyz(np.asarray(p.angles_xyz_deg) * DEG + th) @ yaw
            R.append(dcm_c_p.T)
            dt = e[6 * k: 6 * k + 3]
            if p.translation_error_axes == 'child':           # nominal child axes
                dt = (install @ yaw).T @ dt
            t.append(np.asarray(p.translation_m) + dt)
        t_apa = np.asarray(cfg.ap_a.translation_m) + e[18:21]
        R_os = (dcm_from_angles_xyz(np.asarray(config.s_in_o.angles_xyz_deg) * DEG) @ dcm_from_rotvec(
            np.array([0.0, 0.0, math.radians(config.s_in_o.reference_yaw_deg)]))).T
        t_os = np.asarray(config.s_in_o.translation_m)
        # eq. (1): T_OA = R_OS R_SB R_BT R_TA' T_A'A + R_OS R_SB R_BT T_TA' + R_OS R_SB T_BT + R_OS T_SB + T_OS
        return (R_os @ R[0] @ R[1] @ R[2] @ t_apa + R_os @ R[0] @ R[1] @ t[2] + R_os @ R[0] @ t[1]
                + R_os @ t[0] + t_os)

    dx = np.asarray(dx, dtype=float)
    b = side(config.side1, dx[:21]) - side(config.side2, dx[21:])
    return float(np.linalg.norm(b)), float(math.atan(b[2] / math.hypot(b[0], b[1])))
