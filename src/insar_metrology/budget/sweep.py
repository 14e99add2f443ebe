"""
Install-angle sweep (paper B figures 5-6): the sensitivities to the S-B rotation errors as one
B-to-S install angle runs over a range.

Two readings of "changing the install angle" are offered:

- ``hold='chain'`` (the paper's model, eq. 1 with ``T_BT``, ``R_BT`` given in B): the downstream
  chain B -> T -> A' -> A turns with B, so the baseline itself changes with the install angle;
- ``hold='target'``: the target, antenna and baseline stay where they are in S; only the device
  frame B turns (``T_BT`` and ``R_BT`` are recomputed), so only the axes of the S-B errors change.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from .chain import Chain
from .geometry import DualSideConfig, LinkPose, dof_index
from .sensitivity import to_display

__all__ = ['SweepResult', 'sweep_install_angle']


@dataclass
class SweepResult:
    """
    ``angles_deg`` (n,); ``curves[name]`` (n,) sensitivities in display units, named
    ``'length S-B1 Jx'`` [um/arcsec] or ``'angle S-B2 Jx'`` [arcsec/arcsec]; ``L_m``/``J_deg`` (n,)
    the nominal baseline length and angle at each install angle.
    """

    axis: str
    hold: str
    angles_deg: np.ndarray
    curves: dict[str, np.ndarray]
    length_m: np.ndarray
    angle_deg: np.ndarray

    def extrema(self) -> dict[str, dict]:
        """Per curve, min and max of ``|sensitivity|`` and the install angles [deg] where they occur."""
        out = {}
        for name, v in self.curves.items():
            a = np.abs(v)
            i, j = int(np.argmin(a)), int(np.argmax(a))
            out[name] = dict(min=float(a[i]), min_at_deg=float(self.angles_deg[i]),
                             max=float(a[j]), max_at_deg=float(self.angles_deg[j]))
        return out


def _with_install_angle(cfg: DualSideConfig, axis: int, value_deg: float, hold: str,
                        sides: tuple[int, ...]) -> DualSideConfig:
    new = cfg
    for i in sides:
        side = getattr(new, f'side{i}')
        ang = list(side.s_b.angles_xyz_deg)
        ang[axis] = value_deg
        s_b = dataclasses.replace(side.s_b, angles_xyz_deg=tuple(ang))
        b_t = side.b_t
        if hold == 'target':
            # keep T's origin and orientation in S: T_BT' = C_B'S C_SB T_BT, R_B'T = C_B'S C_SB R_BT
            c_old = side.s_b.dcm_child_from_parent()      # dcm_b_from_s
            c_new = s_b.dcm_child_from_parent()
            turn = c_new @ c_old.T                        # dcm_b'_from_b
            t_bt = turn @ np.asarray(side.b_t.translation_m)
            dcm_t_from_bnew = side.b_t.dcm_child_from_parent() @ turn.T
            # store R_B'T as the intrinsic x-y-z angles of dcm_t_from_b'
            b_t = LinkPose(tuple(float(x) for x in t_bt), _angles_xyz_deg(dcm_t_from_bnew))
        side = dataclasses.replace(side, s_b=s_b, b_t=b_t)
        new = dataclasses.replace(new, **{f'side{i}': side})
    return new


def _angles_xyz_deg(dcm_child_from_parent: np.ndarray) -> tuple[float, float, float]:
    """Intrinsic x-y-z angles [deg] of ``dcm_child_from_parent = C(az) C(ay) C(ax)``."""
    r = dcm_child_from_parent.T          # paper R = Rx(ax) Ry(ay) Rz(az), active
    ay = math.asin(max(-1.0, min(1.0, r[0, 2])))
    ax = math.atan2(-r[1, 2], r[2, 2])
    az = math.atan2(-r[0, 1], r[0, 0])
    return (math.degrees(ax), math.degrees(ay), math.degrees(az))


def sweep_install_angle(cfg: DualSideConfig, axis: str, start_deg: float, stop_deg: float, step_deg: float,
                        hold: str = 'chain', sides: tuple[int, ...] = (1, 2)) -> SweepResult:
    """
    Sweep the B-to-S install angle about ``axis`` ('x', 'y' or 'z') of the given sides from
    ``start_deg`` to ``stop_deg`` (inclusive) by ``step_deg``, other angles as configured.
    """
    if axis not in ('x', 'y', 'z'):
        raise ValueError(f"axis must be 'x', 'y' or 'z', got {axis!r}")
    if hold not in ('chain', 'target'):
        raise ValueError(f"hold must be 'chain' or 'target', got {hold!r}")
    if step_deg <= 0 or stop_deg < start_deg:
        raise ValueError('need step > 0 and stop >= start')
    k = 'xyz'.index(axis)
    n = int(math.floor((stop_deg - start_deg) / step_deg + 1e-9)) + 1
    angles = start_deg + step_deg * np.arange(n)
    param = 'J' + axis
    names = [f'{o} S-B{i} {param}' for o in ('length', 'angle') for i in sides]
    curves = {nm: np.empty(n) for nm in names}
    lengths, jangles = np.empty(n), np.empty(n)
    for j, a in enumerate(angles):
        chain = Chain(_with_install_angle(cfg, k, float(a), hold, sides))
        disp = to_display(chain.sensitivities())
        for nm in names:
            out, link, p = nm.split()
            curves[nm][j] = disp[0 if out == 'length' else 1, dof_index(link, p)]
        lengths[j], jangles[j] = chain.length_m, math.degrees(chain.angle_rad)
    return SweepResult(axis, hold, angles, curves, lengths, jangles)
