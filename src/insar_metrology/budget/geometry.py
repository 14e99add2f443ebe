"""
Dual-side geometry of paper B (eqs 1-4) and its 42 degrees of freedom.

Frames, per side ``i`` (1 = +Y arm, 2 = -Y arm), from the orbit frame outwards::

    O --(T_OS, R_OS)--> S --(T_SB, R_SB)--> B_i --(T_BT, R_BT)--> T_i --(T_TA', R_TA')--> A'_i --(T_A'A)--> A_i

- ``O`` orbit frame; ``S`` star-sensor mounting reference (satellite body); ``B_i`` baseline
  measurement device mounting reference; ``T_i`` target phase centre; ``A'_i`` antenna geometric
  centre as installed; ``A_i`` actual antenna centre after deformation.
- Every link is a *parent* -> *child* pose: ``translation_m`` is the child origin in **parent axes**
  [m] (the paper's ``T_{parent child}``, "expressed in the parent"), and the child orientation is
  given by three install angles ``angles_xyz_deg`` [deg at the YAML edge, rad inside].
- Rotation convention: :mod:`insar_metrology.core.frames`.  The angles are an intrinsic x-y-z
  sequence, ``dcm_child_from_parent = C(az e_z) C(ay e_y) C(ax e_x)`` with
  ``C = dcm_from_rotvec``; its transpose is the paper's ``R_{parent child} = R_x R_y R_z``
  (active elementary rotations), section 3.

The 42 degrees of freedom (paper section 4) are, per side, the translation errors [m] and the
rotation errors [rad] of S-B, B-T and T-A', and the translation error of A'-A (parent axes; no
rotation: the orientation of A does not move its origin).  The axes of each link's errors are
configuration (``translation_error_axes``, ``rotation_error_axes`` of :class:`LinkPose`); the
defaults are parent axes for translations and child axes for rotations.  A child-axes rotation
error ``theta`` turns the child frame: ``dcm_child_from_parent -> dcm_from_rotvec(theta) @
dcm_child_from_parent``, i.e. ``(I - theta x) dcm_child_from_parent`` to first order, the project's
convention.  For S-B this is exactly the paper's ``mu`` (eq. 10); see ``docs/budget.md`` for
``lambda`` and ``delta``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from insar_metrology.core.configtools import ConfigError, load_dataclass, spec
from insar_metrology.core.frames import dcm_from_rotvec

_DCM_CACHE = 256             # distinct install-angle triples kept (the static links, a few live ones)

__all__ = ['LinkPose', 'Offset', 'SideConfig', 'DualSideConfig', 'load_dual_side', 'dump_dual_side',
           'dcm_from_angles_xyz', 'LINKS', 'LINK_LABELS', 'DOFS', 'N_DOF', 'Dof', 'dof_index', 'ConfigError',
           'TRANSLATION_ERROR_AXES', 'ROTATION_ERROR_AXES']

Vec3 = tuple[float, float, float]
#: Axes in which a link's translation error is expressed (see :class:`LinkPose`).
TRANSLATION_ERROR_AXES = ('parent', 'child')
#: Axes in which a link's rotation error is expressed (see :class:`LinkPose`).
ROTATION_ERROR_AXES = ('child', 'parent', 'euler')
_ANG = dict(unit='deg', length=3, range=(-180.0, 180.0))
_POS = dict(unit='m', length=3, range=(-1.0e4, 1.0e4))


def dcm_from_angles_xyz(angles_rad: np.ndarray) -> np.ndarray:
    """
    ``dcm_child_from_parent`` of the intrinsic x-y-z install angles ``(ax, ay, az)`` [rad].

    The child frame is the parent turned by ``ax`` about x, then by ``ay`` about the new y, then by
    ``az`` about the newest z; the transpose is the paper's ``R_x R_y R_z``.

    :param angles_rad: shape (3,) [rad].
    :return: DCM, shape (3, 3).
    """
    ax, ay, az = (float(a) for a in angles_rad)
    return _angles_dcm(ax, ay, az).copy()


def _turn(axis: int, angle: float) -> np.ndarray:
    """``dcm_from_rotvec(angle e_axis)`` (a frame turned about one axis: I - [theta x] to first order), directly."""
    c, s = math.cos(angle), math.sin(angle)
    i, j = (axis + 1) % 3, (axis + 2) % 3
    out = np.zeros((3, 3))
    out[axis, axis] = 1.0
    out[i, i] = out[j, j] = c
    out[i, j], out[j, i] = s, -s
    return out


@functools.lru_cache(maxsize=_DCM_CACHE)
def _angles_dcm(ax: float, ay: float, az: float) -> np.ndarray:
    """C(az e_z) C(ay e_y) C(ax e_x) (cached: the live combiner rebuilds the static links' chain per output)."""
    return _turn(2, az) @ _turn(1, ay) @ _turn(0, ax)


@functools.lru_cache(maxsize=_DCM_CACHE)
def _euler_factors(ax: float, ay: float, az: float, yaw: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    y = _turn(2, yaw)
    return y.T @ _turn(0, ax).T, _turn(1, ay).T, _turn(2, az).T


@dataclass(frozen=True)
class LinkPose:
    """A parent -> child pose: child origin in parent axes, and the child's install angles."""

    translation_m: Vec3 = spec((0.0, 0.0, 0.0), **_POS,
                               doc='child origin in parent axes (paper T_{parent child})')
    angles_xyz_deg: Vec3 = spec((0.0, 0.0, 0.0), **_ANG,
                                doc='child install angles, intrinsic x-y-z, applied after the '
                                    'reference yaw (dcm_child_from_parent = C(az) C(ay) C(ax) C(yaw))')
    reference_yaw_deg: float = spec(0.0, unit='deg', range=(-180.0, 180.0),
                                    doc='yaw of the mounting reference about the parent z axis, before '
                                        'the install angles (180 for a device mirrored onto the -Y side)')
    translation_error_axes: str = spec(
        'parent', choices=TRANSLATION_ERROR_AXES,
        doc="axes of the link's translation error: 'parent' (the axes of T_{parent child}) or 'child' "
            '(the nominal child axes: t -> t + R_{parent child} dt); unused for s_in_o')
    rotation_error_axes: str = spec(
        'child', choices=ROTATION_ERROR_AXES,
        doc="axes of the link's rotation error theta: 'child' (R -> R E^T, the child frame turned about "
            "its own axes), 'parent' (R -> E^T R, turned about the parent axes) or 'euler' (theta "
            'perturbs the install angles: R -> R_x(ax+th_x) R_y(ay+th_y) R_z(az+th_z)); E^T = '
            'dcm_from_rotvec(theta)^T, R = R_{parent child}; unused for s_in_o')

    def dcm_child_from_parent(self) -> np.ndarray:
        """``dcm_child_from_parent``, shape (3, 3), from the reference yaw and the install angles."""
        return _link_dcm(self).copy()

    def euler_factors(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        ``(M0, M1, M2)`` with ``R_{parent child} = M0 M1 M2``: ``M0 = Yaw^T R_x(ax)``, ``M1 = R_y(ay)``,
        ``M2 = R_z(az)`` (active elementary rotations, each (3, 3)); the factors between which an
        ``'euler'`` rotation error enters.
        """
        return tuple(m.copy() for m in _link_factors(self))


@functools.lru_cache(maxsize=_DCM_CACHE)
def _link_dcm(link: LinkPose) -> np.ndarray:
    """:meth:`LinkPose.dcm_child_from_parent`, cached by the link's value (read-only: the live combiner
    rebuilds a chain of mostly static links per output)."""
    ax, ay, az = (math.radians(float(a)) for a in link.angles_xyz_deg)
    out = _angles_dcm(ax, ay, az) @ _turn(2, math.radians(link.reference_yaw_deg))
    out.flags.writeable = False
    return out


@functools.lru_cache(maxsize=_DCM_CACHE)
def _link_factors(link: LinkPose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:meth:`LinkPose.euler_factors`, cached by the link's value (read-only)."""
    ax, ay, az = (math.radians(float(a)) for a in link.angles_xyz_deg)
    out = _euler_factors(ax, ay, az, math.radians(link.reference_yaw_deg))
    for m in out:
        m.flags.writeable = False
    return out


@dataclass(frozen=True)
class Offset:
    """A translation-only link (A' -> A): child origin in parent axes."""

    translation_m: Vec3 = spec((0.0, 0.0, 0.0), **_POS,
                               doc="A origin in A' axes (paper T_{A'A}), the deformation offset")


@dataclass(frozen=True)
class SideConfig:
    """One side of the dual-side system: the chain S -> B -> T -> A' -> A."""

    s_b: LinkPose = spec(LinkPose(), doc='S -> B: measurement device on the satellite body')
    b_t: LinkPose = spec(LinkPose(), doc='B -> T: what the laser/vision system measures')
    t_ap: LinkPose = spec(LinkPose(), doc="T -> A': ground-calibrated target to antenna centre")
    ap_a: Offset = spec(Offset(), doc="A' -> A: on-orbit deformation of the antenna centre")


# Default geometry: fitted to paper B's Tables 3-4 (budget/fit.py, issue #12 item 4; docs/budget.md,
# "Geometry"). config/dual_side.yaml repeats it with comments; a test checks they are identical.
_SIDE1 = SideConfig(
    s_b=LinkPose((0.99869, 0.55942, -0.01238), (1.0, 1.0, 1.0),
                 translation_error_axes='parent', rotation_error_axes='euler'),
    b_t=LinkPose((-1.27705, 61.94183, -3.64022), (-2.12037, -2.68978, -3.12009),
                 translation_error_axes='parent', rotation_error_axes='euler'),
    t_ap=LinkPose((0.50425, -0.81839, -0.24486), (-33.09052, 0.4716, 1.24773),
                 translation_error_axes='parent', rotation_error_axes='euler'),
    ap_a=Offset((0.00052, 0.1121, -0.06086)),
)
_SIDE2 = SideConfig(
    s_b=LinkPose((0.0, -0.485, 0.0), (1.0, 1.0, 1.0),
                 translation_error_axes='parent', rotation_error_axes='euler'),
    b_t=LinkPose((-2.36808, -62.15121, -1.20955), (-0.58371, -3.89819, -1.35696),
                 translation_error_axes='parent', rotation_error_axes='euler'),
    t_ap=LinkPose((-0.50418, -0.67763, -0.54242), (-45.57174, 1.67914, 0.13177),
                 translation_error_axes='parent', rotation_error_axes='euler'),
    ap_a=Offset((0.00251, 0.13511, 0.01217)),
)
_S_IN_O = LinkPose((0.0, 0.0, 0.0), (0.0, 1.15126, 0.0))


@dataclass(frozen=True)
class DualSideConfig:
    """Paper B dual-side geometry (nominal values, "truth" of the sensitivity analysis)."""

    s_in_o: LinkPose = spec(_S_IN_O, doc='O -> S: star-sensor reference in the orbit frame '
                                            '(cancels from the baseline vector, not from its angle)')
    side1: SideConfig = spec(_SIDE1, doc='the +Y side (antenna 1)')
    side2: SideConfig = spec(_SIDE2, doc='the -Y side (antenna 2)')


def load_dual_side(path: str | Path) -> DualSideConfig:
    """Load and validate ``config/dual_side.yaml``-style geometry (raises :class:`ConfigError`)."""
    return load_dataclass(DualSideConfig, path)


def dump_dual_side(config: DualSideConfig, path: str | Path, header: str = '') -> None:
    """Write ``config`` as YAML that :func:`load_dual_side` reads back equal; ``header`` becomes comments."""
    from insar_metrology.core.configtools import dump_yaml, to_mapping

    text = ''.join(f'# {line}\n' for line in header.splitlines())
    text += dump_yaml(to_mapping(config), default_flow_style=None)
    Path(path).write_text(text, encoding='utf-8')


# ---------------------------------------------------------------------------------------------
# The 42 degrees of freedom, in the paper's link numbering (1), (2), (3), (3+), (4), (5), (6), (6+).
LINKS = ('S-B1', 'B1-T1', "T1-A1'", "A1'-A1", 'S-B2', 'B2-T2', "T2-A2'", "A2'-A2")
LINK_LABELS = dict(zip(LINKS, ('(1)', '(2)', '(3)', '(3+)', '(4)', '(5)', '(6)', '(6+)')))


@dataclass(frozen=True)
class Dof:
    """
    One degree of freedom: ``kind`` is 'position' [m] or 'angle' [rad]; the axes are the link's
    ``translation_error_axes`` / ``rotation_error_axes`` (defaults: parent / child).
    """

    index: int
    link: str
    parameter: str      # X, Y, Z (translation) or Jx, Jy, Jz (rotation), as in the paper's tables
    kind: str
    side: int           # 1 or 2
    level: int          # 0 S-B, 1 B-T, 2 T-A', 3 A'-A
    axis: int           # 0, 1, 2


def _build_dofs() -> tuple[Dof, ...]:
    out = []
    for li, link in enumerate(LINKS):
        side, level = 1 + li // 4, li % 4
        params = ('X', 'Y', 'Z') if level == 3 else ('X', 'Y', 'Z', 'Jx', 'Jy', 'Jz')
        for p in params:
            kind = 'angle' if p.startswith('J') else 'position'
            axis = 'XYZ'.index(p[-1].upper())
            out.append(Dof(len(out), link, p, kind, side, level, axis))
    return tuple(out)


DOFS = _build_dofs()
N_DOF = len(DOFS)
assert N_DOF == 42


def dof_index(link: str, parameter: str) -> int:
    """Index of the DOF ``(link, parameter)`` in the 42-vector, e.g. ``dof_index('B1-T1', 'Y')``."""
    for d in DOFS:
        if d.link == link and d.parameter == parameter:
            return d.index
    raise KeyError(f'no degree of freedom {link} {parameter}')
