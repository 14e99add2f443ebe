"""
Install-angle sweep (paper B figures 5-6), the features the paper names in it, and the
install-angle synthesis ("反演出最佳安装角度").

Two readings of "changing the install angle":

- ``hold='chain'`` (the paper's model, eq. 1 with ``T_BT``, ``R_BT`` given in B): the downstream
  chain B -> T -> A' -> A turns with B, so the baseline itself changes with the install angle;
- ``hold='target'``: the target, antenna and baseline stay where they are in S; only the device
  frame B turns (``T_BT`` and ``R_BT`` are recomputed), so only the axes of the S-B errors change.

And three readings of "the sensitivity" that the figures plot against the install angle
(:data:`QUANTITIES`; ``docs/budget.md`` tabulates them against the paper):

- ``'error'``: ``|d out / d mu_axis|``, the sensitivity to the S-B rotation error about the swept
  axis (Table 3-4 entries), root-sum-square over the swept sides;
- ``'error-B1'``, ``'error-B2'``: the same for one device alone (signed; NaN if that side is not
  swept);
- ``'error-xyz'``: the same, root-sum-square over all three S-B rotation axes and the swept sides;
- ``'install'``: ``|d out / d theta_install|``, the derivative of the nominal baseline length or
  angle with respect to the install angle itself, all swept sides turning together.  A change of
  the install angle ``a_k`` turns B about ``u_k`` (B axes) with ``u_x = C(az) C(ay) e_x``,
  ``u_y = C(az) e_y``, ``u_z = e_z`` (intrinsic x-y-z angles, :mod:`.geometry`), so
  ``d b / d a_k = sum_i +-R_OS R_SB_i (u_k x w_i)`` with ``w_i`` the antenna in B_i axes, and
  ``d out / d a_k = C_out . d b / d a_k`` (eqs 6, 9).  With child-axis S-B errors this equals
  ``sum_i s(S-B_i rot) . u_k``.  With ``hold='target'`` the nominal baseline does not move: the
  derivative is identically zero.

All quantities are SI inside (m/rad, rad/rad); the edge shows them per degree (um/deg, arcsec/deg),
the unit of the paper's figure 5 ("0.044 um/(deg)").
"""

from __future__ import annotations

from collections.abc import Sequence

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from insar_metrology.core.frames import ARCSEC, DEG, dcm_from_rotvec
from insar_metrology.budget.allocation import Allocation
from insar_metrology.budget.chain import Chain
from insar_metrology.budget.geometry import DualSideConfig, dof_index
from insar_metrology.budget.sensitivity import UM, to_display

__all__ = ['SweepResult', 'sweep_install_angle', 'QUANTITIES', 'SIDES', 'with_install_angles',
           'install_rotation_axes', 'Extremum', 'local_extrema', 'CurveFeatures', 'curve_features',
           'FeatureRow', 'compare_with_paper', 'score_rows', 'Reading', 'evaluate_readings',
           'DEFAULT_READING', 'SynthesisResult', 'angle_budget_at', 'synthesise_install_angles',
           'DEFAULT_BOUNDS_DEG', 'parse_bounds', 'sweep_features', 'format_features', 'format_readings',
           'format_synthesis', 'LOCATION_TOL_DEG', 'VALUE_FACTOR']

QUANTITIES = ('error', 'error-B1', 'error-B2', 'error-xyz', 'install')
#: the swept sides, by their command-line name
SIDES = {'both': (1, 2), '1': (1,), '2': (2,)}


@dataclass
class SweepResult:
    """
    ``angles_deg`` (n,); ``curves[name]`` (n,) signed per-side sensitivities in display units, named
    ``'length S-B1 Jx'`` [um/arcsec] or ``'angle S-B2 Jx'`` [arcsec/arcsec]; ``length_m`` /
    ``angle_deg`` (n,) the nominal baseline length and angle at each install angle;
    ``quantity_si[(quantity, output)]`` (n,) every reading of :data:`QUANTITIES` in SI
    ([m/rad] for ``output='length'``, [rad/rad] for ``'angle'``; signed where a sign exists).
    """

    axis: str
    hold: str
    angles_deg: np.ndarray
    curves: dict[str, np.ndarray]
    length_m: np.ndarray
    angle_deg: np.ndarray
    sides: tuple[int, ...] = (1, 2)
    quantity_si: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)

    def extrema(self) -> dict[str, dict]:
        """Per curve, min and max of ``|sensitivity|`` and the install angles [deg] where they occur."""
        out = {}
        for name, v in self.curves.items():
            a = np.abs(v)
            i, j = int(np.argmin(a)), int(np.argmax(a))
            out[name] = dict(min=float(a[i]), min_at_deg=float(self.angles_deg[i]),
                             max=float(a[j]), max_at_deg=float(self.angles_deg[j]))
        return out

    def quantity_per_deg(self, quantity: str, output: str) -> np.ndarray:
        """``|quantity|`` in the figure unit: [um/deg] (length) or [arcsec/deg] (angle), shape (n,)."""
        return np.abs(_signed_per_deg(self, quantity, output))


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
            # (the reference yaw is folded into the angles; other fields of the link are kept)
            b_t = dataclasses.replace(side.b_t, translation_m=tuple(float(x) for x in t_bt),
                                      angles_xyz_deg=_angles_xyz_deg(dcm_t_from_bnew), reference_yaw_deg=0.0)
        side = dataclasses.replace(side, s_b=s_b, b_t=b_t)
        new = dataclasses.replace(new, **{f'side{i}': side})
    return new


def with_install_angles(cfg: DualSideConfig, angles_deg: np.ndarray | Sequence[float], hold: str = 'chain',
                        sides: tuple[int, ...] = (1, 2)) -> DualSideConfig:
    """
    ``cfg`` with the B-to-S install angles ``(ax, ay, az)`` [deg] on ``sides`` (see ``hold``); an
    entry ``None`` leaves that angle as configured.
    """
    if hold not in ('chain', 'target'):
        raise ValueError(f"hold must be 'chain' or 'target', got {hold!r}")
    new = cfg
    for k, a in enumerate(angles_deg):
        if a is not None:
            new = _with_install_angle(new, k, float(a), hold, sides)
    return new


def _angles_xyz_deg(dcm_child_from_parent: np.ndarray) -> tuple[float, float, float]:
    """Intrinsic x-y-z angles [deg] of ``dcm_child_from_parent = C(az) C(ay) C(ax)``."""
    r = dcm_child_from_parent.T          # paper R = Rx(ax) Ry(ay) Rz(az), active
    ay = math.asin(max(-1.0, min(1.0, r[0, 2])))
    ax = math.atan2(-r[1, 2], r[2, 2])
    az = math.atan2(-r[0, 1], r[0, 0])
    return (math.degrees(ax), math.degrees(ay), math.degrees(az))


def install_rotation_axes(angles_xyz_deg: np.ndarray | Sequence[float]) -> np.ndarray:
    """
    Rows ``u_x, u_y, u_z`` (3, 3): the child-axis rotation-error vectors equivalent to a unit
    increase of each intrinsic x-y-z install angle (``d C / d a_k = -[u_k x] C``).
    """
    ax, ay, az = (float(a) * DEG for a in angles_xyz_deg)
    cz = dcm_from_rotvec(np.array([0.0, 0.0, az]))
    cy = dcm_from_rotvec(np.array([0.0, ay, 0.0]))
    return np.array([cz @ cy @ np.array([1.0, 0.0, 0.0]), cz @ np.array([0.0, 1.0, 0.0]),
                     np.array([0.0, 0.0, 1.0])])


def _install_baseline_derivative(chain: Chain, k: int, sides: tuple[int, ...]) -> np.ndarray:
    """
    ``d b / d a_k`` [m/rad] in O axes, ``hold='chain'``: turning B by ``da_k`` turns ``w_1`` (A in B
    axes, fixed) with it, ``d(R_SB w_1) = R_SB (u_k x w_1)``; independent of the error-axes
    convention of the S-B sensitivities.
    """
    db = np.zeros(3)
    for i in sides:
        sd = chain.sides[i]
        u = install_rotation_axes(getattr(chain.config, f'side{i}').s_b.angles_xyz_deg)[k]
        db += (1.0 if i == 1 else -1.0) * (sd.dcm_o_from_parent[1] @ np.cross(u, sd.w[1]))
    return db


def _quantities(chain: Chain, k: int, sides: tuple[int, ...], hold: str) -> dict[tuple[str, str], float]:
    sens = chain.sensitivities()                       # SI (2, 42)
    grads = chain.output_gradients() if hold == 'chain' else None
    db = _install_baseline_derivative(chain, k, sides) if hold == 'chain' else None
    out = {}
    for o, name in enumerate(('length', 'angle')):
        same = [sens[o, dof_index(f'S-B{i}', 'J' + 'xyz'[k])] for i in sides]
        allx = [sens[o, dof_index(f'S-B{i}', 'J' + a)] for i in sides for a in 'xyz']
        out[('error', name)] = same[0] if len(same) == 1 else math.sqrt(sum(v * v for v in same))
        out[('error-xyz', name)] = math.sqrt(sum(v * v for v in allx))
        for i in (1, 2):                               # one device's error alone (nan if not swept)
            out[(f'error-B{i}', name)] = (sens[o, dof_index(f'S-B{i}', 'J' + 'xyz'[k])] if i in sides
                                          else float('nan'))
        if hold == 'target':
            out[('install', name)] = 0.0               # the nominal baseline does not move
        else:
            out[('install', name)] = float(grads[o] @ db)
    return out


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
    if not sides or any(i not in (1, 2) for i in sides):
        raise ValueError(f'sides must be a non-empty subset of (1, 2), got {sides!r}')
    if step_deg <= 0 or stop_deg < start_deg:
        raise ValueError('need step > 0 and stop >= start')
    k = 'xyz'.index(axis)
    n = int(math.floor((stop_deg - start_deg) / step_deg + 1e-9)) + 1
    angles = start_deg + step_deg * np.arange(n)
    param = 'J' + axis
    names = [f'{o} S-B{i} {param}' for o in ('length', 'angle') for i in sides]
    curves = {nm: np.empty(n) for nm in names}
    qsi = {(q, o): np.empty(n) for q in QUANTITIES for o in ('length', 'angle')}
    lengths, jangles = np.empty(n), np.empty(n)
    for j, a in enumerate(angles):
        chain = Chain(_with_install_angle(cfg, k, float(a), hold, sides))
        disp = to_display(chain.sensitivities())
        for nm in names:
            out, link, p = nm.split()
            curves[nm][j] = disp[0 if out == 'length' else 1, dof_index(link, p)]
        for key, v in _quantities(chain, k, sides, hold).items():
            qsi[key][j] = v
        lengths[j], jangles[j] = chain.length_m, math.degrees(chain.angle_rad)
    return SweepResult(axis, hold, angles, curves, lengths, jangles, tuple(sides), qsi)


# -- features of a curve ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Extremum:
    """An interior local extremum of ``|v|``: ``kind`` 'max' or 'min', refined location [deg] and value."""

    kind: str
    at_deg: float
    value: float


def local_extrema(angles_deg: np.ndarray, values: np.ndarray) -> list[Extremum]:
    """
    Interior local extrema of ``|values|`` on a uniform grid, refined between grid points: a minimum
    where the signed values change sign is the linear-interpolation root (value 0); any other
    extremum is the vertex of the parabola through the three grid points.  Plateaus (equal
    neighbours) count once, at their first point.
    """
    x = np.asarray(angles_deg, dtype=float)
    v = np.asarray(values, dtype=float)
    a = np.abs(v)
    out = []
    n = len(a)
    for i in range(1, n - 1):
        left, mid, right = a[i - 1], a[i], a[i + 1]
        kind = 'max' if (mid > left and mid >= right) else 'min' if (mid < left and mid <= right) else None
        if kind is None:
            continue
        if mid == right:                                    # plateau: must end going the other way
            j = i + 1
            while j < n - 1 and a[j + 1] == mid:
                j += 1
            if j >= n - 1 or (kind == 'max') != (a[j + 1] < mid):
                continue
        h = x[i + 1] - x[i]
        at, val = float(x[i]), float(mid)
        root = None
        if kind == 'min' and mid == 0.0:
            root = float(x[i])
        elif kind == 'min':
            for p, q in ((i - 1, i), (i, i + 1)):
                if v[p] * v[q] < 0:
                    root = x[p] + (x[q] - x[p]) * v[p] / (v[p] - v[q])
        if root is not None:
            at, val = float(root), 0.0
        else:
            den = left - 2.0 * mid + right
            if den != 0.0:
                off = 0.5 * (left - right) / den
                if abs(off) <= 1.0:
                    at = float(x[i] + off * h)
                    val = max(float(mid - 0.25 * (left - right) * off), 0.0)    # |v| >= 0
        out.append(Extremum(kind, at, val))
    return out


@dataclass(frozen=True)
class CurveFeatures:
    """
    Features of ``|v|`` over a sweep: the global max/min (refined between grid points when
    interior, else at the end point), the interior local max and min nearest 0 deg (``None`` if there is none), and whether the curve
    rises toward both ends (the largest value on each side of the global minimum sits at that end).
    """

    max_value: float
    max_at_deg: float
    min_value: float
    min_at_deg: float
    peak_near_zero: Extremum | None
    valley_near_zero: Extremum | None
    rises_to_both_ends: bool
    median: float
    value_at: dict[float, float]

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d['value_at'] = {str(k): v for k, v in self.value_at.items()}
        return d


def curve_features(angles_deg: np.ndarray, values: np.ndarray, probe_deg: tuple[float, ...] = (1.0,)) -> CurveFeatures:
    """:class:`CurveFeatures` of ``|values|`` sampled at ``angles_deg`` (uniform, ascending)."""
    x = np.asarray(angles_deg, dtype=float)
    a = np.abs(np.asarray(values, dtype=float))
    if x.shape != a.shape or x.size < 3:
        raise ValueError('need matching angle and value arrays of at least 3 points')
    i_max, i_min = int(np.argmax(a)), int(np.argmin(a))
    ext = local_extrema(x, values)
    step = float(x[1] - x[0])

    def refined(i: int, kind: str) -> tuple[float, float]:
        # an interior global extremum takes the refined location of its local extremum
        cands = [e for e in ext if e.kind == kind and abs(e.at_deg - x[i]) <= step]
        if 0 < i < len(a) - 1 and cands:
            e = min(cands, key=lambda e: abs(e.at_deg - x[i]))
            return e.value, e.at_deg
        return float(a[i]), float(x[i])

    max_v, max_at = refined(i_max, 'max')
    min_v, min_at = refined(i_min, 'min')
    peaks = [e for e in ext if e.kind == 'max']
    valleys = [e for e in ext if e.kind == 'min']
    near = (lambda es: min(es, key=lambda e: (abs(e.at_deg), e.at_deg)) if es else None)
    rises = (0 < i_min < len(a) - 1 and int(np.argmax(a[:i_min + 1])) == 0
             and int(np.argmax(a[i_min:])) == len(a) - 1 - i_min)
    return CurveFeatures(max_v, max_at, min_v, min_at,
                         near(peaks), near(valleys), bool(rises), float(np.median(a)),
                         {p: float(np.interp(p, x, a)) for p in probe_deg})


# -- the paper's named features vs ours ----------------------------------------------------------
@dataclass(frozen=True)
class FeatureRow:
    """One named feature: ``kind`` 'location' [deg], 'value' [the figure's unit] or 'check' (bool)."""

    name: str
    kind: str
    paper: float | bool
    ours: float | bool | None
    unit: str
    match: bool
    quote: str

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


#: location tolerance [deg] and value factor for a named feature to count as reproduced
LOCATION_TOL_DEG = 2.0
VALUE_FACTOR = 2.0
MISSING_LOCATION_ERROR_DEG = 180.0


def compare_with_paper(features: dict[tuple[str, str], CurveFeatures]) -> list[FeatureRow]:
    """
    Compare ``features[(output, axis)]`` (output 'length' in um/deg, 'angle' in arcsec/deg, axes
    'x', 'y', 'z') with the features the paper names for figures 5-6 (:data:`.paper.PAPER_FIG5_6`).
    A location matches within :data:`LOCATION_TOL_DEG`, a value within a factor :data:`VALUE_FACTOR`.
    """
    from insar_metrology.budget.paper import PAPER_FIG5_6 as P

    L = {a: features[('length', a)] for a in 'xyz'}
    A = {a: features[('angle', a)] for a in 'xyz'}
    rows = []

    def loc(name, paper, ours, quote):
        rows.append(FeatureRow(name, 'location', paper, ours, 'deg',
                               ours is not None and abs(ours - paper) <= LOCATION_TOL_DEG, quote))

    y_max = L['y'].max_value
    rows.append(FeatureRow('fig5 length Y max', 'value', P['length_y_max_um_per_deg'], y_max, 'um/deg',
                           y_max > 0 and abs(math.log10(y_max / P['length_y_max_um_per_deg']))
                           <= math.log10(VALUE_FACTOR), P['quotes']['length_y_max']))
    rows.append(FeatureRow('fig5 length Y max below X and Z minima', 'check', True,
                           bool(y_max < min(L['x'].min_value, L['z'].min_value)),
                           '', bool(y_max < min(L['x'].min_value, L['z'].min_value)), P['quotes']['length_y_max']))
    loc('fig5 length X min at', P['length_x_min_at_deg'], L['x'].min_at_deg, P['quotes']['length_xz_min'])
    loc('fig5 length Z min at', P['length_z_min_at_deg'], L['z'].min_at_deg, P['quotes']['length_xz_min'])
    rises = L['x'].rises_to_both_ends and L['z'].rises_to_both_ends
    rows.append(FeatureRow('fig5 length X, Z rise toward both ends', 'check', True, rises, '', rises,
                           P['quotes']['length_xz_min']))
    pk = A['x'].peak_near_zero
    loc('fig6 angle X peak at (local max nearest 0)', P['angle_x_peak_at_deg'],
        None if pk is None else pk.at_deg, P['quotes']['angle_peak_valleys'])
    for a, key in (('y', 'angle_y_valley_at_deg'), ('z', 'angle_z_valley_at_deg')):
        vl = A[a].valley_near_zero
        loc(f'fig6 angle {a.upper()} valley at (local min nearest 0)', P[key],
            None if vl is None else vl.at_deg, P['quotes']['angle_peak_valleys'])
    # "高一到两个量级": at least one order (the paper calls its own Table 4 ratios 29 and 66 at 1 deg
    # "一个数量级", so "an order" is read as >= 10x), below three orders
    ratios = [A['x'].median / max(A[a].median, 1e-300) for a in 'yz']
    ok = all(10.0 <= r < 1000.0 for r in ratios)
    rows.append(FeatureRow('fig6 angle X one to two orders above Y, Z (median ratio)', 'check', True,
                           ok, '', ok, P['quotes']['angle_orders']))
    at1 = [A['x'].value_at[1.0] / max(A[a].value_at[1.0], 1e-300) for a in 'yz']
    ok1 = all(10.0 <= r < 1000.0 for r in at1)
    rows.append(FeatureRow('fig6 angle X an order above Y, Z at 1 deg', 'check', True, ok1, '', ok1,
                           P['quotes']['angle_orders']))
    return rows


def score_rows(rows: list[FeatureRow]) -> dict:
    """
    The score of one reading: ``matched`` named features (of ``total``), then the mean absolute
    location error [deg] over the five named locations (a missing one counts
    :data:`MISSING_LOCATION_ERROR_DEG`), then ``|log10(ours / paper)|`` of the Y maximum.
    Readings rank by most matched, then smallest mean location error.
    """
    locs = [r for r in rows if r.kind == 'location']
    errs = [MISSING_LOCATION_ERROR_DEG if r.ours is None else abs(r.ours - r.paper) for r in locs]
    val = next(r for r in rows if r.kind == 'value')
    return dict(matched=sum(r.match for r in rows), total=len(rows),
                mean_location_error_deg=float(np.mean(errs)),
                y_max_log10_ratio=float(math.log10(val.ours / val.paper)) if val.ours and val.ours > 0
                else None)


@dataclass(frozen=True)
class Reading:
    """One reading of figures 5-6: what is plotted (``quantity``), what is held, which sides turn."""

    quantity: str
    hold: str
    sides: str

    def __post_init__(self) -> None:
        if self.quantity not in QUANTITIES:
            raise ValueError(f'--quantity must be one of {", ".join(QUANTITIES)}, got {self.quantity!r}')
        if self.hold not in ('chain', 'target'):
            raise ValueError(f"--hold must be 'chain' or 'target', got {self.hold!r}")
        if self.sides not in SIDES:
            raise ValueError(f'--sides must be one of {", ".join(SIDES)}, got {self.sides!r}')
        if self.quantity.startswith('error-B') and int(self.quantity[-1]) not in SIDES[self.sides]:
            raise ValueError(f'--quantity {self.quantity} needs side {self.quantity[-1]} swept (--sides)')

    @property
    def label(self) -> str:
        return f'{self.quantity} / hold={self.hold} / sides={self.sides}'


#: the reading ``budget sweep`` reports by default: the top of the measured readings table in
#: docs/budget.md (ranking of :func:`score_rows`, fixed before the table was measured) with the
#: fitted geometry of config/dual_side.yaml.  Three readings tie at the top (4/10 matched, mean
#: location error 23.3 deg: the S-B rotation-error sensitivity with the target held, for B1, B2 or
#: both); of the tie, the one over both devices.  Re-run ``budget sweep --readings`` after a
#: geometry change and update this line if the top reading changes.
DEFAULT_READING = Reading('error', 'target', 'both')


def sweep_features(cfg: DualSideConfig, reading: Reading, start_deg: float = -90.0, stop_deg: float = 90.0,
                   step_deg: float = 0.1, sweeps: dict | None = None) -> dict[tuple[str, str], CurveFeatures]:
    """Features of the reading's length and angle curves for the three axes (sweeps reused if given)."""
    feats = {}
    for axis in 'xyz':
        key = (axis, reading.hold, reading.sides)
        res = None if sweeps is None else sweeps.get(key)
        if res is None:
            res = sweep_install_angle(cfg, axis, start_deg, stop_deg, step_deg, reading.hold, SIDES[reading.sides])
            if sweeps is not None:
                sweeps[key] = res
        for out in ('length', 'angle'):
            feats[(out, axis)] = curve_features(res.angles_deg, _signed_per_deg(res, reading.quantity, out))
    return feats


def _signed_per_deg(res: SweepResult, quantity: str, output: str) -> np.ndarray:
    if quantity not in QUANTITIES:
        raise ValueError(f'quantity must be one of {QUANTITIES}, got {quantity!r}')
    return res.quantity_si[(quantity, output)] * (DEG / (UM if output == 'length' else ARCSEC))


def evaluate_readings(cfg: DualSideConfig, step_deg: float = 0.1, readings: list[Reading] | None = None,
                      start_deg: float = -90.0, stop_deg: float = 90.0
                      ) -> list[tuple[Reading, list[FeatureRow], dict]]:
    """
    Every reading (default: all quantities x holds x sides) scored against the paper's named features
    over -90..90 deg, best first (:func:`score_rows`).
    """
    if readings is None:
        # 'install' with hold='target' is identically zero (the nominal baseline does not move): left out
        # 'error-B<i>' only with both sides swept (with one side it is 'error' or NaN)
        readings = [Reading(q, h, s) for q in QUANTITIES for h in ('chain', 'target') for s in SIDES
                    if not (q == 'install' and h == 'target') and not (q.startswith('error-B') and s != 'both')]
    sweeps: dict = {}
    out = []
    for r in readings:
        rows = compare_with_paper(sweep_features(cfg, r, start_deg, stop_deg, step_deg, sweeps=sweeps))
        out.append((r, rows, score_rows(rows)))
    out.sort(key=lambda t: (-t[2]['matched'], t[2]['mean_location_error_deg']))
    return out


# -- install-angle synthesis ----------------------------------------------------------------------
#: default installation bounds [deg] per axis: the paper rules out only pitch angles near +-90 deg
#: ("实际安装的俯仰角不可能这么大") and keeps its own valleys at 10.7 and 25.2 deg as candidates,
#: so +-30 deg contains every angle the paper entertains; tighter bounds via ``--bounds-deg``.
DEFAULT_BOUNDS_DEG = ((-30.0, 30.0), (-30.0, 30.0), (-30.0, 30.0))


def parse_bounds(text: str | None) -> tuple[tuple[float, float], ...]:
    """
    ``'LO,HI'`` (all three axes) or ``'LO,HI;LO,HI;LO,HI'`` (x; y; z) [deg] -> three (lo, hi) pairs.
    Raises ``ValueError`` naming ``--bounds-deg``.
    """
    if text is None:
        return DEFAULT_BOUNDS_DEG
    parts = [p for p in text.replace(' ', '').split(';')]
    try:
        pairs = [tuple(float(v) for v in p.split(',')) for p in parts]
    except ValueError:
        raise ValueError(f'--bounds-deg: expected LO,HI or LO,HI;LO,HI;LO,HI in degrees, got {text!r}') from None
    if len(pairs) == 1:
        pairs = pairs * 3
    if len(pairs) != 3 or any(len(p) != 2 for p in pairs):
        raise ValueError(f'--bounds-deg: expected LO,HI or LO,HI;LO,HI;LO,HI in degrees, got {text!r}')
    for (lo, hi), a in zip(pairs, 'xyz'):
        if not (-90.0 <= lo <= hi <= 90.0) or not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f'--bounds-deg: axis {a} needs -90 <= LO <= HI <= 90, got {lo}, {hi}')
    return tuple(pairs)


def angle_budget_at(cfg: DualSideConfig, alloc: Allocation, angles_deg: np.ndarray | Sequence[float], hold: str = 'chain', sides: tuple[int, ...] = (1, 2),
                    confidence: float = 1.6) -> tuple[float, float]:
    """
    Linear budget ``J Sigma J^T`` of ``alloc`` with the B-to-S install angles ``angles_deg`` [deg]:
    ``(angle k-sigma [rad], length k-sigma [m])``.  ``J`` holds all 84 sensitivities of that
    geometry (the swept sensitivities), ``Sigma`` the allocation's DOF variances.
    """
    from insar_metrology.budget.montecarlo import linear_budget

    lin = linear_budget(Chain(with_install_angles(cfg, angles_deg, hold, sides)), alloc, confidence)
    return confidence * lin.std_angle_rad, confidence * lin.std_length_m


@dataclass
class SynthesisResult:
    """
    Install angles [deg] minimising the ``k``-sigma baseline angle error within ``bounds_deg``:
    ``per_axis[a]`` one axis at a time (the others at their configured values), ``joint_deg`` all
    three together (grid of ``grid_step_deg`` then a bounded Nelder-Mead refine).  Errors in SI.
    """

    bounds_deg: tuple[tuple[float, float], ...]
    hold: str
    sides: tuple[int, ...]
    confidence: float
    allocation: str
    nominal_deg: tuple[float, float, float]
    nominal_angle_rad: float
    nominal_length_m: float
    per_axis: dict[str, dict]
    joint_deg: tuple[float, float, float]
    joint_angle_rad: float
    joint_length_m: float
    joint_at_bound: tuple[bool, bool, bool]
    grid_step_deg: float
    grid_best_deg: tuple[float, float, float]
    grid_best_angle_rad: float
    evaluations: int

    def summary(self) -> dict:
        k = 1.0 / ARCSEC
        return dict(
            bounds_deg=[list(b) for b in self.bounds_deg], hold=self.hold, sides=list(self.sides),
            confidence=self.confidence, allocation=self.allocation, nominal_deg=list(self.nominal_deg),
            nominal_angle_k_sigma_arcsec=self.nominal_angle_rad * k,
            nominal_length_k_sigma_mm=self.nominal_length_m * 1e3,
            per_axis={a: dict(best_deg=d['best_deg'], angle_k_sigma_arcsec=d['angle_rad'] * k,
                              at_bound=d['at_bound']) for a, d in self.per_axis.items()},
            joint_deg=list(self.joint_deg), joint_angle_k_sigma_arcsec=self.joint_angle_rad * k,
            joint_length_k_sigma_mm=self.joint_length_m * 1e3, joint_at_bound=list(self.joint_at_bound),
            grid_step_deg=self.grid_step_deg, grid_best_deg=list(self.grid_best_deg),
            grid_best_angle_k_sigma_arcsec=self.grid_best_angle_rad * k, evaluations=self.evaluations)


def _grid(lo: float, hi: float, step: float) -> np.ndarray:
    n = max(int(math.floor((hi - lo) / step + 1e-9)), 0)
    g = lo + step * np.arange(n + 1)
    return g if g[-1] >= hi - 1e-9 else np.append(g, hi)


def synthesise_install_angles(cfg: DualSideConfig, alloc: Allocation,
                              bounds_deg: Sequence[tuple[float, float]] = DEFAULT_BOUNDS_DEG, hold: str = 'chain',
                              sides: tuple[int, ...] = (1, 2), confidence: float = 1.6,
                              axis_step_deg: float = 0.1, grid_step_deg: float | None = None,
                              xtol_deg: float = 1e-4) -> SynthesisResult:
    """
    Choose the B-to-S install angles (the same on every swept side) that minimise the ``k``-sigma
    baseline angle error of the linear budget (:func:`angle_budget_at`) within ``bounds_deg``:
    per axis on a grid of ``axis_step_deg`` refined by bounded scalar minimisation, then jointly on a
    grid of ``grid_step_deg`` (default: 1/20 of the widest bound, at least 0.5 deg) refined by
    bounded Nelder-Mead from the best grid point.  The refine never returns worse than the grid.
    """
    from scipy.optimize import minimize, minimize_scalar

    bounds = tuple((float(lo), float(hi)) for lo, hi in bounds_deg)
    if len(bounds) != 3 or any(not lo <= hi for lo, hi in bounds):
        raise ValueError(f'bounds_deg must be three (lo, hi) pairs with lo <= hi, got {bounds_deg!r}')
    if grid_step_deg is not None and not grid_step_deg > 0:
        raise ValueError(f'--grid-step must be > 0, got {grid_step_deg}')
    if not axis_step_deg > 0:
        raise ValueError(f'axis_step_deg must be > 0, got {axis_step_deg}')
    side0 = getattr(cfg, f'side{sides[0]}').s_b.angles_xyz_deg
    nominal = tuple(float(a) for a in side0)
    count = [0]

    def f(angles) -> float:
        count[0] += 1
        return angle_budget_at(cfg, alloc, angles, hold, sides, confidence)[0]

    per_axis = {}
    for k, a in enumerate('xyz'):
        lo, hi = bounds[k]

        def g(v, k=k):
            ang = [None, None, None]            # the other two axes stay as configured
            ang[k] = float(v)
            return f(ang)

        grid = _grid(lo, hi, axis_step_deg)
        vals = np.array([g(v) for v in grid])
        i = int(np.argmin(vals))
        best, best_v = float(grid[i]), float(vals[i])
        a_lo, a_hi = float(grid[max(i - 1, 0)]), float(grid[min(i + 1, len(grid) - 1)])
        if a_hi > a_lo:
            r = minimize_scalar(g, bounds=(a_lo, a_hi), method='bounded', options=dict(xatol=xtol_deg))
            if r.fun < best_v:
                best, best_v = float(r.x), float(r.fun)
        per_axis[a] = dict(best_deg=best, angle_rad=best_v, at_bound=bool(min(best - lo, hi - best) <= 1e-3),
                           grid_deg=grid, grid_angle_rad=vals)

    if grid_step_deg is None:
        grid_step_deg = max(max(hi - lo for lo, hi in bounds) / 20.0, 0.5)
    axes = [_grid(lo, hi, grid_step_deg) for lo, hi in bounds]
    best, best_v = None, math.inf
    for ax in axes[0]:
        for ay in axes[1]:
            for az in axes[2]:
                v = f((ax, ay, az))
                if v < best_v:
                    best, best_v = (float(ax), float(ay), float(az)), v
    grid_best, grid_best_v = best, best_v
    r = minimize(f, np.array(best), method='Nelder-Mead', bounds=bounds,
                 options=dict(xatol=xtol_deg, fatol=1e-12 * max(best_v, 1e-30), maxiter=4000,
                              initial_simplex=_simplex(best, grid_step_deg, bounds)))
    if r.fun < best_v:
        best, best_v = tuple(float(np.clip(x, lo, hi)) for x, (lo, hi) in zip(r.x, bounds)), float(r.fun)
    a_rad, l_m = angle_budget_at(cfg, alloc, best, hold, sides, confidence)
    n_a, n_l = angle_budget_at(cfg, alloc, (None, None, None), hold, sides, confidence)
    at_bound = tuple(bool(min(x - lo, hi - x) <= 1e-3) for x, (lo, hi) in zip(best, bounds))
    return SynthesisResult(bounds, hold, tuple(sides), confidence, getattr(alloc, 'description', ''), nominal,
                           n_a, n_l, per_axis, best, a_rad, l_m, at_bound, float(grid_step_deg), grid_best,
                           grid_best_v, count[0])


def _simplex(x0, step, bounds) -> np.ndarray:
    """Initial simplex of half a grid step around ``x0``, kept inside ``bounds``."""
    pts = [np.array(x0, dtype=float)]
    for k in range(3):
        p = np.array(x0, dtype=float)
        lo, hi = bounds[k]
        p[k] = p[k] + 0.5 * step if p[k] + 0.5 * step <= hi else p[k] - 0.5 * step
        p[k] = min(max(p[k], lo), hi)
        pts.append(p)
    return np.array(pts)


# -- text for people (the CLI prints these) --------------------------------------------------------
def _fmt(v) -> str:
    if v is None:
        return 'none'
    if isinstance(v, bool):
        return 'yes' if v else 'no'
    return f'{v:.4g}'


def format_features(reading: Reading, rows: list[FeatureRow], score: dict) -> str:
    """The paper's named features of figures 5-6 against ours, one reading."""
    lines = [f'paper B figures 5-6, reading {reading.label}: named features, paper vs ours',
             f'  {"feature":<58}{"paper":>9}{"ours":>11}  {"unit":<7}{"match":>6}']
    for r in rows:
        lines.append(f'  {r.name:<58}{_fmt(r.paper):>9}{_fmt(r.ours):>11}  {r.unit:<7}{_fmt(r.match):>6}')
    lines.append(f'  score: {score["matched"]}/{score["total"]} matched (location within {LOCATION_TOL_DEG:g} deg, '
                 f'value within x{VALUE_FACTOR:g}); mean location error {score["mean_location_error_deg"]:.1f} deg; '
                 f'Y max log10(ours/paper) '
                 f'{"n/a" if score["y_max_log10_ratio"] is None else format(score["y_max_log10_ratio"], "+.2f")}')
    return '\n'.join(lines)


def format_readings(table: list[tuple[Reading, list[FeatureRow], dict]]) -> str:
    """All readings, best first: the named locations, the Y maximum, the checks and the score."""
    from insar_metrology.budget.paper import PAPER_FIG5_6 as P

    head = (f'  {"reading":<34}{"Ymax um/deg":>12}{"Xmin":>7}{"Zmin":>7}{"Xpk":>7}{"Yval":>7}{"Zval":>7}'
            f'{"checks":>8}{"matched":>9}{"loc err":>9}')
    paper = (f'  {"paper":<34}{P["length_y_max_um_per_deg"]:>12.4g}{P["length_x_min_at_deg"]:>7.1f}'
             f'{P["length_z_min_at_deg"]:>7.1f}{P["angle_x_peak_at_deg"]:>7.1f}{P["angle_y_valley_at_deg"]:>7.1f}'
             f'{P["angle_z_valley_at_deg"]:>7.1f}{"4/4":>8}')
    lines = ['readings of figures 5-6 scored against the paper (best first; locations in deg)', head, paper]
    for reading, rows, sc in table:
        val = next(r for r in rows if r.kind == 'value')
        locs = [r for r in rows if r.kind == 'location']
        checks = [r for r in rows if r.kind == 'check']
        loc_txt = ''.join(f'{"-" if r.ours is None else f"{r.ours:.1f}":>7}' for r in locs)
        lines.append(f'  {reading.label:<34}{val.ours:>12.4g}{loc_txt}{sum(r.match for r in checks):>6}/'
                     f'{len(checks)}{sc["matched"]:>6}/{sc["total"]}{sc["mean_location_error_deg"]:>9.1f}')
    lines.append(f'  checks: Y max below the X, Z minima; X, Z rise toward both ends; angle X one to two '
                 f'orders above Y, Z; and at 1 deg an order above.  matched: locations within '
                 f'{LOCATION_TOL_DEG:g} deg, value within x{VALUE_FACTOR:g}, checks passed; ranked by matched, '
                 f'then mean location error (a missing feature counts {MISSING_LOCATION_ERROR_DEG:g} deg)')
    return '\n'.join(lines)


def format_synthesis(res: SynthesisResult) -> str:
    """The install-angle synthesis for people."""
    k = 1.0 / ARCSEC
    b = ', '.join(f'{a} {lo:g}..{hi:g}' for a, (lo, hi) in zip('xyz', res.bounds_deg))
    sides = '+'.join(f'S-B{i}' for i in res.sides)
    lines = [f'install-angle synthesis: minimise the {res.confidence:g}-sigma baseline angle error of the linear '
             f'budget J Sigma J^T (all 84 sensitivities at each angle)',
             f'  allocation: {res.allocation}; hold={res.hold}; install angles set on {sides}; bounds [deg]: {b}',
             f'  at the configured angles ({", ".join(f"{a:g}" for a in res.nominal_deg)}) deg: '
             f'angle {res.nominal_angle_rad * k:.4f} arcsec, length {res.nominal_length_m * 1e3:.4f} mm']
    for a, d in res.per_axis.items():
        lines.append(f'  axis {a} alone (others configured): best {d["best_deg"]:8.3f} deg -> '
                     f'{d["angle_rad"] * k:.4f} arcsec{"  [at the bound]" if d["at_bound"] else ""}')
    flags = ''.join(f' {a}' for a, f in zip('xyz', res.joint_at_bound) if f)
    grid_best = ', '.join(f'{a:g}' for a in res.grid_best_deg)
    lines.append(f'  joint (grid step {res.grid_step_deg:g} deg: best ({grid_best})'
                 f' -> {res.grid_best_angle_rad * k:.4f} arcsec; then bounded Nelder-Mead):')
    lines.append(f'    (ax, ay, az) = ({", ".join(f"{a:.3f}" for a in res.joint_deg)}) deg -> angle '
                 f'{res.joint_angle_rad * k:.4f} arcsec, length {res.joint_length_m * 1e3:.4f} mm'
                 f'{"  [at the bound:" + flags + "]" if flags else ""}  ({res.evaluations} budget evaluations)')
    return '\n'.join(lines)
