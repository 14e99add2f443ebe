"""
Paper B eqs (11)-(14): the dynamic / static split of the first-order baseline error and its
closed-form approximations.

Per side, with the paper's symbols (``R_OS = chain.dcm_o_from_s``; ``R_SB, R_BT, R_TA'`` the
nominal parent-from-child DCMs of levels 0, 1, 2; ``T_SB, T_BT, T_TA', T_A'A`` the translations),
eq. (10) is regrouped by eq. (11) into

    dT_OA = D [dT_BT; lambda] + E [dT_TA'; dT_SB; delta; mu]
    D = R_OS R_SB [ I,  -(R_BT (R_TA' T_A'A + T_TA'))x ]                                  (3 x 6)
    E = R_OS R_SB [ R_BT,  R_SB^-1,  -R_BT (R_TA' T_A'A)x,  -(R_BT (R_TA' T_A'A + T_TA') + T_BT)x ]

(the print of ``E`` is garbled; this is eq. (10)'s terms in eq. (11)'s order).  The paper calls
``dT_BT, lambda`` (the laser/vision measurement of T in B) dynamic and the rest static.

**Rotation-error axes.**  Eq. (10) as printed puts each rotation error where its skew term sits:
``mu`` multiplies a B-axes vector (``R_SB -> R_SB (I + mu x)``: B axes, the child of S-B),
``lambda`` the B-axes vector ``R_BT (...)`` (``R_BT -> (I + lambda x) R_BT``: **B** axes, the parent
of T) and ``delta`` the T-axes vector ``R_TA' T_A'A`` inside ``R_BT`` (``R_TA' -> (I + delta x)
R_TA'``: **T** axes, the parent of A').  ``convention='paper'`` builds D, E as printed (a chain
whose B-T and T-A' links have ``rotation_error_axes: parent`` has these DOFs);
``convention='child'`` puts every rotation error in its child's axes (``lambda`` in T, ``delta`` in
A'; the default ``rotation_error_axes: child``).  Both take translations in parent axes.  The two
differ by ``theta_child = R_k^T phi_parent``.  D and E depend only on the nominal geometry, not on
the error axes a chain is configured with; :func:`chain_groups` splits the chain's own Jacobian.
Eq. (10) has no ``dT_A'A`` term; the A'-A translation (6 of the 42 DOF) is a third group,
``antenna``.

**Small angles, eq. (12).**  The paper expands ``R_BT ~ I + [[0, -a, b], [a, 0, -g], [-b, g, 0]]``
and writes ``lambda = (d alpha, d beta, d gamma)`` with the skew matrix
``[[0, -d alpha, d beta], [d alpha, 0, -d gamma], [-d beta, d gamma, 0]]``: the standard cross
product with the components listed in **z, y, x** order, i.e. ``d alpha = lambda_z``,
``d beta = lambda_y``, ``d gamma = lambda_x``.  Then ``dL_D ~ dT_BT + lambda x p`` with
``p = T_A'A + T_TA' = (X + X0, Y + Y0, Z + Z0)`` (``R_OS R_SB``, ``R_BT`` and ``R_TA'`` taken as I).
Row 2 of the printed vector, ``X0 d alpha - Z0 d gamma``, is this product; rows 1 and 3 as printed
(``-Y0 d beta + Z0 d gamma``, ``-X0 d alpha + Y0 d beta``) are not (the product gives
``-Y0 d alpha + Z0 d beta`` and ``-X0 d beta + Y0 d gamma``).  This module uses the product.

**Closed forms (13), (14).**  ``dL ~ (Y1 - Y2)/L (dY_TA' + dY_SB + dY_BT + (X + X0) d alpha -
(Z + Z0) d gamma)`` per side (side 2 with the minus sign of ``b = T_OA1 - T_OA2``), and
``dA ~ C_A (dL_D + dL_J)`` with ``dL_D + dL_J ~ dT_TA' + dT_SB + dT_BT + lambda x p``.  The
printed ``C_A`` of (14) drops the ``L_S`` of eq. (9)'s first two entries (dimensionally wrong); the
eq. (9) row is used (:meth:`Chain.output_gradients`).  The closed forms contain no ``mu``, ``delta``
or ``dT_A'A`` term, and only the Y (length) or the C_J-weighted (angle) translation components.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from insar_metrology.core.frames import skew
from insar_metrology.budget.chain import Chain
from insar_metrology.budget.geometry import DOFS, N_DOF, dof_index

__all__ = ['CONVENTIONS', 'GROUPS', 'SideSplit', 'side_split', 'split_jacobian', 'split_sensitivities',
           'chain_groups', 'eq12_dynamic', 'eq12_printed', 'closed_form_sensitivities',
           'closed_form_lever', 'group_of_dof']

CONVENTIONS = ('child', 'paper')
#: eq. (11)'s groups, plus the A'-A translation that eq. (10) leaves out
GROUPS = ('dynamic', 'static', 'antenna')
_LEVELS = ('S-B{i}', 'B{i}-T{i}', "T{i}-A{i}'", "A{i}'-A{i}")   # link names of each level, side i


def group_of_dof(i: int) -> str:
    """Eq. (11)'s group of DOF ``i``: B-T is dynamic, S-B and T-A' static, A'-A 'antenna'."""
    lv = DOFS[i].level
    return 'dynamic' if lv == 1 else 'antenna' if lv == 3 else 'static'


@dataclass(frozen=True)
class SideSplit:
    """
    Eq. (11) of one side, O axes: ``D`` (3, 6) on ``[dT_BT; lambda]``, ``E`` (3, 12) on
    ``[dT_TA'; dT_SB; delta; mu]``, and ``A`` (3, 3) on ``dT_A'A`` (not in eq. 10).
    """

    side: int
    convention: str
    D: np.ndarray
    E: np.ndarray
    A: np.ndarray


def _check(convention: str) -> None:
    if convention not in CONVENTIONS:
        raise ValueError(f'unknown convention {convention!r} (one of {", ".join(CONVENTIONS)})')


def side_split(chain: Chain, side: int, convention: str = 'child') -> SideSplit:
    """D and E of eq. (11) for ``side`` (1 or 2), built from eq. (10)'s terms (module doc)."""
    _check(convention)
    sd = chain.sides[side]
    r_os, (r_sb, r_bt, r_ta) = chain.dcm_o_from_s, sd.R
    t_bt, t_ta, t_aa = sd.t[1], sd.t[2], sd.t[3]
    c = r_os @ r_sb
    if convention == 'paper':
        lam = -skew(r_bt @ (r_ta @ t_aa + t_ta))                  # lambda in B axes
        dlt = -r_bt @ skew(r_ta @ t_aa)                            # delta in T axes
    else:
        lam = -r_bt @ skew(r_ta @ t_aa + t_ta)                     # lambda in T axes (child)
        dlt = -r_bt @ r_ta @ skew(t_aa)                            # delta in A' axes (child)
    mu = -skew(r_bt @ (r_ta @ t_aa + t_ta) + t_bt)                 # mu in B axes (both conventions)
    D = c @ np.hstack([np.eye(3), lam])
    E = c @ np.hstack([r_bt, r_sb.T, dlt, mu])
    A = c @ r_bt @ r_ta
    return SideSplit(side, convention, D, E, A)


def split_jacobian(chain: Chain, convention: str = 'child') -> dict[str, np.ndarray]:
    """
    ``{group: d b / d x}``, each (3, 42) in O axes, zero outside the group's columns; the groups
    sum to the first-order baseline Jacobian in ``convention``'s rotation axes.
    """
    out = {g: np.zeros((3, N_DOF)) for g in GROUPS}
    for side in (1, 2):
        s = side_split(chain, side, convention)
        sign = 1.0 if side == 1 else -1.0

        def put(group: str, level: int, block: np.ndarray, first: str = 'X') -> None:
            j = dof_index(_LEVELS[level].format(i=side), first)     # geometry.DOFS: the one layout
            out[group][:, j: j + block.shape[1]] = sign * block

        put('dynamic', 1, s.D)                       # dT_BT, lambda
        put('static', 2, s.E[:, 0:3])                # dT_TA'
        put('static', 0, s.E[:, 3:6])                # dT_SB
        put('static', 2, s.E[:, 6:9], 'Jx')          # delta (T-A' Jx..Jz)
        put('static', 0, s.E[:, 9:12], 'Jx')         # mu (S-B Jx..Jz)
        put('antenna', 3, s.A)
    return out


def split_sensitivities(chain: Chain, convention: str = 'child') -> dict[str, np.ndarray]:
    """``{group: [C_L; C_J] @ jacobian}``, each (2, 42) SI: eq. (11)'s ``C_L [D ..]`` and ``C_A [D ..]``."""
    c_l, c_j = chain.output_gradients()
    c = np.vstack([c_l, c_j])
    return {g: c @ j for g, j in split_jacobian(chain, convention).items()}


def chain_groups(chain: Chain) -> dict[str, np.ndarray]:
    """
    The chain's own first-order Jacobian (:meth:`Chain.baseline_jacobian`, whatever error axes its
    links are configured with) split by eq. (11)'s groups: ``{group: (3, 42)}``, zero outside the
    group's columns.  Equals :func:`split_jacobian` of the convention the chain's links use when
    their rotation errors are in child or parent axes (eq. 10's forms, tested); for install-angle
    (``euler``) errors, as in the shipped geometry, only this function splits the chain's Jacobian.
    """
    jac = chain.baseline_jacobian()
    out = {}
    for g in GROUPS:
        m = np.array([group_of_dof(i) == g for i in range(N_DOF)])
        out[g] = np.where(m[None, :], jac, 0.0)
    return out


def closed_form_lever(chain: Chain, side: int) -> np.ndarray:
    """``p = T_A'A + T_TA' = (X + X0, Y + Y0, Z + Z0)`` of eqs (12)-(13) [m] (``R_TA'`` taken as I)."""
    sd = chain.sides[side]
    return sd.t[3] + sd.t[2]


def eq12_dynamic(chain: Chain, side: int) -> np.ndarray:
    """
    Eq. (12)'s final small-angle form of ``dL_D`` (3, 6) on ``[dT_BT; lambda]`` (lambda as
    (x, y, z) components; the paper's ``(d gamma, d beta, d alpha)``): ``[I, -(p x)]``, i.e.
    ``dT_BT + lambda x p`` with ``R_OS R_SB``, ``R_BT``, ``R_TA'`` taken as I.
    """
    return np.hstack([np.eye(3), -skew(closed_form_lever(chain, side))])


def eq12_printed(chain: Chain, side: int) -> np.ndarray:
    """
    Eq. (12)'s vector as printed, ``(-Y0 d beta + Z0 d gamma, X0 d alpha - Z0 d gamma,
    -X0 d alpha + Y0 d beta)`` on ``lambda = (x, y, z)`` (``d alpha = z``, ``d beta = y``,
    ``d gamma = x``), shape (3, 3); rows 1 and 3 differ from the product (module doc).
    """
    x0, y0, z0 = closed_form_lever(chain, side)
    return np.array([[z0, -y0, 0.0],       # -Y0 d beta + Z0 d gamma
                     [-z0, 0.0, x0],       # X0 d alpha - Z0 d gamma
                     [0.0, y0, -x0]])      # -X0 d alpha + Y0 d beta


def closed_form_sensitivities(chain: Chain) -> np.ndarray:
    """
    Eqs (13) and (14) as sensitivities, shape (2, 42) SI, lambda in the paper's B axes:

    - length, eq. (13): ``(Y1 - Y2)/L`` on dY of S-B, B-T, T-A'; ``(Y1 - Y2)/L (X + X0)`` on
      ``d alpha = lambda_z`` and ``-(Y1 - Y2)/L (Z + Z0)`` on ``d gamma = lambda_x`` (B-T);
    - angle, eq. (14): ``C_J (dT_TA' + dT_SB + dT_BT + lambda x p)`` with eq. (9)'s ``C_J``.

    Both sides, side 2 with the minus sign of ``b = T_OA1 - T_OA2``; every other entry (S-B and
    T-A' rotations, A'-A) is zero: the closed forms do not contain it.
    """
    c_l, c_j = chain.output_gradients()
    cy = chain.baseline_o_m[1] / chain.length_m            # (Y1 - Y2) / L
    out = np.zeros((2, N_DOF))
    for side in (1, 2):
        sign = 1.0 if side == 1 else -1.0
        link = ('S-B{}', 'B{}-T{}', 'T{}-A{}\'')
        names = [link[0].format(side), link[1].format(side, side), link[2].format(side, side)]
        dyn = eq12_dynamic(chain, side)                    # (3, 6): [I, -(p x)]
        x_p, _, z_p = closed_form_lever(chain, side)
        for name in names:                                 # translations enter as I in (13), (14)
            for ax, par in enumerate('XYZ'):
                j = dof_index(name, par)
                if par == 'Y':
                    out[0, j] = sign * cy
                out[1, j] = sign * c_j[ax]
        bt = names[1]
        out[0, dof_index(bt, 'Jz')] = sign * cy * x_p      # (X + X0) d alpha
        out[0, dof_index(bt, 'Jx')] = -sign * cy * z_p     # -(Z + Z0) d gamma
        for ax, par in enumerate(('Jx', 'Jy', 'Jz')):
            out[1, dof_index(bt, par)] = sign * c_j @ dyn[:, 3 + ax]
    return out
