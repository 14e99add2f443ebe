"""
Fit of the dual-side geometry and the error-axes conventions to paper B's Tables 3-4 (issue #12 item 4).

The paper gives no coordinates; it gives the 84 sensitivity magnitudes (Tables 3-4) "测量天线臂在
120 m 距离下" (with the measurement antenna arm at 120 m) and "基线测量系统到星本体系三轴角度真值均为
1°" (the true three-axis angles of the baseline measurement system to the star-sensor body frame
are all 1°).  This module searches for the rigid chain (:mod:`.chain`) that reproduces them:

- **objective**: the log-ratio ``r = ln(|model| / |paper|)`` of every entry, in the paper's display
  units (:mod:`.sensitivity`), minimised by ``scipy.optimize.least_squares`` with the robust loss
  ``soft_l1`` and ``f_scale`` = :data:`F_SCALE` (a ratio off by more than ~1.35x counts linearly,
  not quadratically: a few transcription errors cannot pull the fit);
- **the one zero entry** (Table 4, T1-A1' Jz, printed 0.00000) cannot enter a log-ratio: it is read
  as the rounding bound ``|value| < 0.5e-5 arcsec/arcsec`` (:data:`ZERO_BOUND`), residual
  ``max(0, ln(|model| / 0.5e-5))``;
- **continuous parameters**: per side the B-T translation and install angles, the T-A' translation
  and install angles, the A'-A offset; the S-B translation of side 1 (side 2's is held: a common
  shift of both B origins is invisible in the baseline); the pitch of S in O; all inside the bounds
  of :func:`parameters` (one home for them).  The S-B install angles are held at the paper's 1°;
- **discrete parameters**: per link (S-B, B-T, T-A', the same on both sides: "双天线系统中两侧的基线测量
  系统相同", the measurement systems of the two sides are identical), the axes of its translation
  error (``parent``/``child``) and of its rotation error (``child``/``parent``/``euler``), see
  :class:`.geometry.LinkPose`: 6^3 = 216 combinations, all enumerated;
- **search**: stage 1 fits every combination from today's geometry (the hand derivation of
  ``docs/budget.md``); stage 2 refits the best :data:`N_REFINE` combinations from ``starts`` seeded
  random points inside the bounds; the lowest robust cost wins.

No ROS; numpy/scipy only.  SI inside; the table values are in the paper's display units.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from insar_metrology.budget.chain import Chain
from insar_metrology.budget.geometry import (ROTATION_ERROR_AXES, TRANSLATION_ERROR_AXES, DualSideConfig, LinkPose, Offset, SideConfig,
                       dof_index)
from insar_metrology.budget.paper import PAPER_SENSITIVITIES
from insar_metrology.budget.sensitivity import OUTPUTS, to_display

__all__ = ['HAND_DERIVED', 'ZERO_BOUND', 'F_SCALE', 'N_REFINE', 'ANCHORS', 'ANCHOR_WEIGHT', 'weights', 'Entry',
           'ENTRIES', 'log_ratios', 'Score', 'score',
           'FitParameter', 'parameters', 'LINK_KEYS', 'Conventions', 'all_conventions', 'conventions_of',
           'with_conventions', 'vector_of', 'config_from_vector', 'FitResult', 'fit', 'outliers', 'bounds_ok',
           'report', 'format_report']

#: Rounding bound of the paper's one printed zero (Table 4, T1-A1' Jz: "0.000 00") [arcsec/arcsec].
ZERO_BOUND = 0.5e-5
#: ``f_scale`` of the soft_l1 loss, in units of the natural-log ratio (ln 1.35 = 0.30).
F_SCALE = 0.3
#: The entries that the paper's text singles out (section 4), held close by :data:`ANCHOR_WEIGHT`:
#: the Y-position length entries ("较大的位置灵敏度主要集中在 Y 方向 ... 将近 1:1"), the pitch and yaw
#: length entries of the two links of frame B, S-B and B-T ("有关测量系即 B 系的俯仰与偏航角灵敏度较大,
#: 最大能达十几微米每角秒": the pitch and yaw sensitivities concerning the measurement frame, frame B,
#: are large, up to a dozen or more um per arcsec; they are Table 3's eight largest angle entries), the
#: Z-position angle entries ("位置参数在 Z 轴方向的影响较大") and the B pitch angle entries
#: ("测量装置在星本体上安装标定等带来的俯仰角度误差贡献最为突出").
ANCHORS = tuple([('length', link, 'Y') for link in ('S-B1', 'B1-T1', "T1-A1'", 'S-B2', 'B2-T2', "T2-A2'")]
                + [('length', link, p) for link in ('S-B1', 'B1-T1', 'S-B2', 'B2-T2') for p in ('Jx', 'Jz')]
                + [('angle', link, 'Z') for link in ('S-B1', 'B1-T1', "T1-A1'", 'S-B2', 'B2-T2', "T2-A2'")]
                + [('angle', link, 'Jx') for link in ('S-B1', 'S-B2')])
#: Weight of an anchor's log-ratio in the objective (1 for every other entry): an anchor off by 3 %
#: costs like another entry off by 35 %.
ANCHOR_WEIGHT = 10.0
#: Number of stage-1 combinations refitted from random starts in stage 2.
N_REFINE = 6
#: The links whose conventions are fitted, as :class:`.geometry.SideConfig` fields.
LINK_KEYS = ('s_b', 'b_t', 't_ap')


@dataclass(frozen=True)
class Entry:
    """One of the 84 published sensitivities: ``row`` 0 length / 1 angle, ``col`` the DOF index."""

    output: str
    link: str
    parameter: str
    paper: float        # |value| in display units
    row: int
    col: int


ENTRIES = tuple(Entry(o, link, p, v, OUTPUTS.index(o), dof_index(link, p))
                for (o, link, p), v in PAPER_SENSITIVITIES.items())
_ROWS = np.array([e.row for e in ENTRIES])
_COLS = np.array([e.col for e in ENTRIES])
_PAPER = np.array([e.paper for e in ENTRIES])
_FINITE = _PAPER > 0.0
assert int(np.sum(~_FINITE)) == 1
_ANCHOR = np.array([(e.output, e.link, e.parameter) in ANCHORS for e in ENTRIES])
assert int(np.sum(_ANCHOR)) == len(ANCHORS) == 22


def log_ratios(sens_display: np.ndarray) -> np.ndarray:
    """
    ``ln(|model| / paper)`` for the 84 entries (order of :data:`ENTRIES`), shape (84,).

    The paper's zero entry gets ``max(0, ln(|model| / ZERO_BOUND))`` (zero when the model rounds to
    0.00000 as well).

    :param sens_display: sensitivities in display units, shape (2, 42) (:func:`.sensitivity.to_display`).
    """
    m = np.abs(np.asarray(sens_display)[_ROWS, _COLS])
    r = np.empty(len(ENTRIES))
    with np.errstate(divide='ignore'):
        r[_FINITE] = np.log(m[_FINITE] / _PAPER[_FINITE])
    r[~_FINITE] = np.log(np.maximum(m[~_FINITE], ZERO_BOUND) / ZERO_BOUND)
    return r


@dataclass(frozen=True)
class Score:
    """RMS of the natural-log ratios: over the 83 finite entries, and over 84 with the zero as a bound."""

    rms_83: float
    rms_84: float
    ratios: np.ndarray           # |model| / paper, (84,), nan for the zero entry
    log_ratios: np.ndarray       # (84,), see log_ratios
    model: np.ndarray            # signed model values in display units, (84,)


def score(config: DualSideConfig) -> Score:
    """Score a geometry against Tables 3-4 (the definition of the RMS log-ratio quoted in the docs)."""
    s = to_display(Chain(config).sensitivities())
    r = log_ratios(s)
    model = s[_ROWS, _COLS]
    ratios = np.full(len(ENTRIES), np.nan)
    ratios[_FINITE] = np.abs(model[_FINITE]) / _PAPER[_FINITE]
    return Score(float(np.sqrt(np.mean(r[_FINITE] ** 2))), float(np.sqrt(np.mean(r ** 2))), ratios, r, model)


#: Today's geometry before the fit: the hand derivation of docs/budget.md ("Geometry"), the default
#: until issue #12 item 4; the fit's stage-1 start and the "before" of the report.
HAND_DERIVED = DualSideConfig(
    s_in_o=LinkPose((0.0, 0.0, 0.0), (0.0, 0.98, 0.0)),
    side1=SideConfig(s_b=LinkPose((1.03, 0.485, 0.0), (1.0, 1.0, 1.0)),
                     b_t=LinkPose((-1.222, 60.55, -4.236), (0.0, 0.0, 0.0)),
                     t_ap=LinkPose((0.5, 0.5126, 0.4872), (34.45, 0.0, 0.0)),
                     ap_a=Offset((0.0, -0.039, -0.176))),
    side2=SideConfig(s_b=LinkPose((0.0, -0.485, 0.0), (1.0, 1.0, 1.0)),
                     b_t=LinkPose((-3.43, -62.33, -2.504), (0.0, 0.0, 0.0)),
                     t_ap=LinkPose((0.5, -0.3582, 0.8393), (-32.54, 0.0, 0.0)),
                     ap_a=Offset((0.0, 0.039, -0.176))))


# -- the continuous parameters and their bounds -----------------------------------------------------
@dataclass(frozen=True)
class FitParameter:
    """One continuous fit parameter: ``path`` as in the YAML (``side1.b_t.translation_m[1]``)."""

    path: str
    lo: float
    hi: float
    unit: str
    why: str


def parameters() -> tuple[FitParameter, ...]:
    """
    The fitted parameters and their physical bounds (the one home of the bounds; docs/budget.md, "Geometry",
    gives the reasons).  Signs: side 1 is the +Y arm, side 2 the -Y arm.
    """
    out = [FitParameter('s_in_o.angles_xyz_deg[1]', -5.0, 5.0, 'deg',
                        'pitch of the star-sensor reference S in O: a few degrees at most')]
    for i, sg in ((1, 1.0), (2, -1.0)):
        side = f'side{i}'
        yb = (0.0, 3.0) if sg > 0 else (-3.0, 0.0)
        arm = (55.0, 65.0) if sg > 0 else (-65.0, -55.0)
        if i == 1:
            # gauge: moving both B origins by the same vector (S axes) leaves the baseline and all
            # 84 sensitivities unchanged, so side 2's T_SB is held and side 1's is the offset B2 -> B1
            out += [
                FitParameter(f'{side}.s_b.translation_m[0]', -3.0, 3.0, 'm', 'B on the satellite body (< 3 m)'),
                FitParameter(f'{side}.s_b.translation_m[1]', *yb, 'm', 'B on its own side of the body (< 3 m)'),
                FitParameter(f'{side}.s_b.translation_m[2]', -3.0, 3.0, 'm', 'B on the satellite body (< 3 m)')]
        out += [
            FitParameter(f'{side}.b_t.translation_m[0]', -10.0, 10.0, 'm', 'arm sideways offset'),
            FitParameter(f'{side}.b_t.translation_m[1]', *arm, 'm', 'arm: 120 m arm distance, 60 +- 5 m per side'),
            FitParameter(f'{side}.b_t.translation_m[2]', -10.0, 10.0, 'm', 'arm vertical offset'),
        ]
        out += [FitParameter(f'{side}.b_t.angles_xyz_deg[{a}]', -10.0, 10.0, 'deg',
                             'target frame T within 10 deg of B') for a in range(3)]
        out += [FitParameter(f'{side}.t_ap.translation_m[{a}]', -2.0, 2.0, 'm',
                             'antenna centre within 2 m of the target group') for a in range(3)]
        out += [FitParameter(f'{side}.t_ap.angles_xyz_deg[0]', -60.0, 60.0, 'deg', 'antenna look tilt about x'),
                FitParameter(f'{side}.t_ap.angles_xyz_deg[1]', -10.0, 10.0, 'deg', "A' within 10 deg of T"),
                FitParameter(f'{side}.t_ap.angles_xyz_deg[2]', -10.0, 10.0, 'deg', "A' within 10 deg of T")]
        out += [FitParameter(f'{side}.ap_a.translation_m[{a}]', -0.5, 0.5, 'm',
                             "A' -> A deformation offset below 0.5 m") for a in range(3)]
    return tuple(out)


def _split(path: str) -> tuple[list[str], int]:
    head, _, idx = path.partition('[')
    return head.split('.'), int(idx.rstrip(']'))


def _get(config, path: str) -> float:
    keys, idx = _split(path)
    obj = config
    for k in keys:
        obj = getattr(obj, k)
    return float(obj[idx])


def vector_of(config: DualSideConfig, params: tuple[FitParameter, ...] | None = None) -> np.ndarray:
    """The fit vector of ``config`` (units of :func:`parameters`: m, deg)."""
    return np.array([_get(config, p.path) for p in (params or parameters())])


def config_from_vector(x: np.ndarray, template: DualSideConfig,
                       params: tuple[FitParameter, ...] | None = None) -> DualSideConfig:
    """``template`` with the fit parameters replaced by ``x``; everything else (conventions, yaw) kept."""
    params = params or parameters()
    vals: dict[tuple[str, ...], list[float]] = {}
    for p, v in zip(params, x):
        keys, idx = _split(p.path)
        key = tuple(keys)
        if key not in vals:
            vals[key] = list(_get_tuple(template, keys))
        vals[key][idx] = float(v)

    def rebuild(obj, prefix: tuple[str, ...]):
        changes = {}
        for f in dataclasses.fields(obj):
            key = prefix + (f.name,)
            if key in vals:
                changes[f.name] = tuple(vals[key])
            elif dataclasses.is_dataclass(getattr(obj, f.name)) and any(k[:len(key)] == key for k in vals):
                changes[f.name] = rebuild(getattr(obj, f.name), key)
        return dataclasses.replace(obj, **changes) if changes else obj

    return rebuild(template, ())


def _get_tuple(config, keys: list[str]) -> tuple:
    obj = config
    for k in keys:
        obj = getattr(obj, k)
    return obj


# -- the discrete parameters -----------------------------------------------------------------------
#: ``((translation_error_axes, rotation_error_axes) for S-B, B-T, T-A')``, both sides alike.
Conventions = tuple[tuple[str, str], tuple[str, str], tuple[str, str]]


def all_conventions() -> list[Conventions]:
    """The 216 combinations, in a fixed order."""
    per_link = list(itertools.product(TRANSLATION_ERROR_AXES, ROTATION_ERROR_AXES))
    return [tuple(c) for c in itertools.product(per_link, repeat=3)]


def conventions_of(config: DualSideConfig) -> Conventions:
    """The conventions of side 1 (the fit keeps both sides alike)."""
    return tuple((getattr(config.side1, k).translation_error_axes, getattr(config.side1, k).rotation_error_axes)
                 for k in LINK_KEYS)


def with_conventions(config: DualSideConfig, conv: Conventions) -> DualSideConfig:
    """``config`` with the conventions ``conv`` on both sides."""
    sides = {}
    for name in ('side1', 'side2'):
        side = getattr(config, name)
        sides[name] = dataclasses.replace(side, **{
            k: dataclasses.replace(getattr(side, k), translation_error_axes=t, rotation_error_axes=r)
            for k, (t, r) in zip(LINK_KEYS, conv)})
    return dataclasses.replace(config, **sides)


# -- the fit ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FitResult:
    """The outcome of :func:`fit`."""

    config: DualSideConfig
    conventions: Conventions
    before: Score
    after: Score
    cost: float                                    # robust cost 0.5 sum rho(r^2) of the winner
    stage1: list                                   # [(cost, rms_83, conventions)], sorted by cost
    starts: int
    seed: int
    wall_s: float


def weights(anchor_weight: float = ANCHOR_WEIGHT) -> np.ndarray:
    """Objective weights of the 84 entries, shape (84,): ``anchor_weight`` on :data:`ANCHORS`, else 1."""
    return np.where(_ANCHOR, anchor_weight, 1.0)


def _residuals(x, template, params, w):
    return w * log_ratios(to_display(Chain(config_from_vector(x, template, params)).sensitivities()))


def _solve(x0, template, params, lo, hi, max_nfev, w):
    from scipy.optimize import least_squares

    x0 = np.clip(x0, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))
    res = least_squares(_residuals, x0, bounds=(lo, hi), args=(template, params, w), loss='soft_l1',
                        f_scale=F_SCALE, x_scale='jac', max_nfev=max_nfev)
    res.fun = res.fun / w            # plain log-ratios again, for the RMS
    return res


def fit(start: DualSideConfig | None = None, starts: int = 3, seed: int = 0,
        conventions: list[Conventions] | None = None, n_refine: int = N_REFINE, stage1_nfev: int = 60,
        max_nfev: int = 300, anchor_weight: float = ANCHOR_WEIGHT,
        progress: Callable[[str], None] | None = None) -> FitResult:
    """
    Fit geometry and conventions to Tables 3-4 (see the module docstring).

    :param start: stage-1 start and template (default: :data:`HAND_DERIVED`); its reference yaws,
        S-B install angles and translation of S are held.
    :param starts: random starts per refined combination (stage 2), drawn from
        ``numpy.random.default_rng(seed)`` uniformly inside the bounds.
    :param conventions: combinations to try (default: all 216).
    :param n_refine: stage-1 combinations refined in stage 2.
    :param stage1_nfev: function-evaluation budget of each stage-1 run (a screening).
    :param max_nfev: function-evaluation budget of each stage-2 run.
    :param anchor_weight: weight of the :data:`ANCHORS` in the objective (1: plain log-ratios).
    :param progress: called with one line of text per finished run.
    """
    t0 = time.perf_counter()
    w = weights(anchor_weight)
    start = start or HAND_DERIVED
    params = parameters()
    lo = np.array([p.lo for p in params])
    hi = np.array([p.hi for p in params])
    x_start = vector_of(start, params)
    combos = conventions or all_conventions()
    stage1 = []
    for n, conv in enumerate(combos):
        res = _solve(x_start, with_conventions(start, conv), params, lo, hi, stage1_nfev, w)
        stage1.append((float(res.cost), _rms(res.fun), conv, res.x))
        if progress:
            progress(f'stage 1 {n + 1}/{len(combos)}: {_conv_text(conv)}: cost {res.cost:.4f}, '
                     f'rms {stage1[-1][1]:.4f}')
    stage1.sort(key=lambda t: t[0])
    rng = np.random.default_rng(seed)
    best = None
    for _, _, conv, x in stage1[:n_refine]:
        tpl = with_conventions(start, conv)
        x0s = [x] + [lo + (hi - lo) * rng.random(len(params)) for _ in range(starts)]
        for s, x0 in enumerate(x0s):
            res = _solve(x0, tpl, params, lo, hi, max_nfev, w)
            if best is None or res.cost < best[0]:
                best = (float(res.cost), _rms(res.fun), conv, res.x)
            if progress:
                what = 'stage-1 point' if s == 0 else f'random start {s}/{starts}'
                progress(f'stage 2 {_conv_text(conv)} from {what}: cost {res.cost:.4f}, rms {_rms(res.fun):.4f}')
    cfg = config_from_vector(best[3], with_conventions(start, best[2]), params)
    return FitResult(cfg, best[2], score(start), score(cfg), best[0],
                     [(c, rms, conv) for c, rms, conv, _ in stage1], starts, seed, time.perf_counter() - t0)


def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(r[_FINITE] ** 2)))


def _conv_text(conv: Conventions) -> str:
    return ', '.join(f'{name} {t}/{r}' for name, (t, r) in zip(('S-B', 'B-T', "T-A'"), conv))


def outliers(sc: Score, threshold: float = math.log(1.5)) -> list[tuple[Entry, float]]:
    """Entries whose ``|ln ratio|`` exceeds ``threshold`` (default: off by more than 1.5x), worst first."""
    out = [(e, float(r)) for e, r in zip(ENTRIES, sc.log_ratios) if abs(r) > threshold]
    return sorted(out, key=lambda t: -abs(t[1]))


def bounds_ok(config: DualSideConfig) -> bool:
    """Every fit parameter of ``config`` inside its bounds."""
    x = vector_of(config)
    return all(p.lo <= v <= p.hi for p, v in zip(parameters(), x))

# -- report ----------------------------------------------------------------------------------------
def report(before: Score, after: Score, config: DualSideConfig) -> dict:
    """The fit's outcome as plain data (the CLI's ``--json``): RMS before/after, entries, outliers."""
    from insar_metrology.core.configtools import to_mapping

    entries = []
    for n, e in enumerate(ENTRIES):
        entries.append(dict(output=e.output, link=e.link, parameter=e.parameter, paper=e.paper,
                            model_before=float(before.model[n]), model=float(after.model[n]),
                            ratio_before=_nan_none(before.ratios[n]), ratio=_nan_none(after.ratios[n]),
                            log_ratio=float(after.log_ratios[n])))
    return dict(rms_log_ratio_83_before=before.rms_83, rms_log_ratio_83=after.rms_83,
                rms_log_ratio_84_before=before.rms_84, rms_log_ratio_84=after.rms_84,
                conventions={name: dict(translation_error_axes=t, rotation_error_axes=r)
                             for name, (t, r) in zip(('S-B', 'B-T', "T-A'"), conventions_of(config))},
                outliers=[dict(output=e.output, link=e.link, parameter=e.parameter, log_ratio=r)
                          for e, r in outliers(after)],
                entries=entries, geometry=to_mapping(config),
                definition='natural-log ratio ln(|model|/paper) in the paper display units; rms_83 over '
                           'the 83 nonzero entries, rms_84 with Table 4 T1-A1\' Jz (0.00000) as '
                           f'|value| < {ZERO_BOUND:g}')


def _nan_none(v: float) -> float | None:
    return None if not math.isfinite(v) else float(v)


def format_report(before: Score, after: Score, config: DualSideConfig) -> str:
    """Entry-by-entry table (paper, model, ratio, before and after), RMS before/after, outliers."""
    unit = {('length', False): 'um/um', ('length', True): 'um/arcsec', ('angle', False): 'arcsec/um',
            ('angle', True): 'arcsec/arcsec'}
    lines = [f'{"table":<6}{"link":<9}{"par":<4}{"unit":<14}{"paper":>10}{"before":>12}{"ratio":>8}'
             f'{"fitted":>12}{"ratio":>8}']
    for n, e in enumerate(ENTRIES):
        tab = 'T3' if e.output == 'length' else 'T4'
        flag = '  <- outlier' if abs(after.log_ratios[n]) > math.log(1.5) else ''

        def fr(sc: Score) -> str:           # the zero entry: |model| / bound, 'b', floored at 1
            return f'{sc.ratios[n]:>8.3f}' if e.paper > 0 else f'{math.exp(sc.log_ratios[n]):>7.3f}b'
        lines.append(f'{tab:<6}{e.link:<9}{e.parameter:<4}{unit[(e.output, e.parameter.startswith("J"))]:<14}'
                     f'{e.paper:>10.6g}{before.model[n]:>12.5g}{fr(before)}{after.model[n]:>12.5g}{fr(after)}{flag}')
    conv = conventions_of(config)
    lines += [f'  b: the paper prints 0.00000, read as |value| < {ZERO_BOUND:g}; '
              f'shown is max(1, |model| / {ZERO_BOUND:g})', '',
              f'RMS ln(|model|/paper), 83 nonzero entries: before {before.rms_83:.4f}, fitted {after.rms_83:.4f}',
              f'RMS over 84 (T1-A1\' Jz angle as |value| < {ZERO_BOUND:g}): before {before.rms_84:.4f}, '
              f'fitted {after.rms_84:.4f}',
              'conventions (translation/rotation error axes, both sides): ' + _conv_text(conv),
              f'S pitch in O: {config.s_in_o.angles_xyz_deg[1]:.4f} deg',
              'outliers (|ratio| off by more than 1.5x):']
    for e, r in outliers(after):
        lines.append(f'  {e.output:<7}{e.link:<9}{e.parameter:<4} ratio {math.exp(r):.3f}')
    return '\n'.join(lines)
