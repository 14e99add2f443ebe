"""
The dual-side figures of a live run (issue #16): the combiner's published ``dual/baseline`` against
the true dual-side baseline.

**Truth.**  The static errors of paper B's chain (S-B installation, T-A' calibration, A'-A
deformation, the B-T links' calibration / thermal / drift: the allocation without its B-T
measurement column, :attr:`~insar_metrology.budget.live.Composer.static_var`) are drawn **once per
run** by :func:`~insar_metrology.budget.live.draw_static` with
:func:`~insar_metrology.core.config.static_rng` of the dual-side file's run seed (``SeedSequence([seed,
STATIC_STREAM])``, ``STATIC_STREAM`` = 16: the one rule, shared with ``offline.dual``), and exist in
the truth only.  The true dual baseline at a paired triple is
:func:`~insar_metrology.budget.live.truth_baseline` of the two sides' true poses
(``truth/outboard_pose`` of each side at the triple's side stamps, monitored per side), the true
``R_OS`` (the geometry's ``s_in_o``, the star sensor's true attitude) and that draw.

**Figures**: :func:`insar_metrology.metrics.dual_figures` (their one definition: the requirement
figures from the RMS published sigma, the RMSE beside them, the 3-dof NEES, the 3-sigma fractions;
after ``simulation.settle_s`` of side 1) of the rows this module aligns: per published output its
side-1 stamp, ``T_A1A2`` and 3 x 3 [m, m^2, frame O], the published sigma_L, sigma_J (those of
its own 3 x 3, ``sqrt(C P C^T)`` with eqs (6), (9) at the published ``T_A1A2``: the numbers the
combiner's ``dual/diagnostics`` carry for it, which are periodic, as ``analyze`` of a bag takes
them) and the truth at the triple's side stamps (side 2's by the pairing rule: the side-2 estimate
its monitor received nearest to the side-1 stamp, :func:`~insar_metrology.budget.live.nearest_index`,
within ``pair_tolerance_s``); beside them the run's
``published``, ``final_state``, ``final_reason``, ``rejected``, ``not_paired``, ``pair_tolerance_s``
and ``static_seed``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from insar_metrology.core.config import STATIC_STREAM, static_rng
from insar_metrology.metrics import dual_figures

__all__ = ['dual_metrics']


def _pose(truth: dict, t_ns: int):
    from insar_metrology.core.frames import quat_from_dcm

    m, M = truth[t_ns]
    return np.asarray(m, dtype=float), quat_from_dcm(np.asarray(M).T)


def dual_metrics(run: Any) -> dict:
    """The dual-side figures of a :class:`~insar_metrology.graph.launch.DualRun` (module docstring)."""
    from insar_metrology.budget.live import nearest_index, draw_static, truth_baseline
    from insar_metrology.core.estimator import length_angle_gradients

    comb = run.combiner
    if not comb:
        return {}
    composer, st = comb['composer'], comb['settings']
    names = list(run.sides)
    truth1, truth2 = run.sides[names[0]].truth, run.sides[names[1]].truth
    side2_ns = sorted(run.sides[names[1]].estimates)
    side2_s = [t * 1e-9 for t in side2_ns]              # the combiner's stamps [s] (its buffers' floats)
    seed = int(run.live.config.seed)
    out: dict[str, Any] = {'published': comb['published'], 'final_state': comb['state'],
                           'final_reason': comb['reason'], 'rejected': sum(comb['rejected'].values()),
                           'not_paired': sum(comb['not_paired'].values()), 'pair_tolerance_s': st.pair_tolerance_s,
                           'static_seed': [seed, STATIC_STREAM]}
    static = draw_static(composer, static_rng(seed))
    q_os_true = composer.nominal_attitude()
    first = run.live.sides[0][1]
    dt_ns = int(round(first.simulation.dt_s * 1e9))
    t0 = (min(truth1) - dt_ns) if truth1 else 0
    t_s, b_hat, cov, s_l, s_j, b_true = [], [], [], [], [], []
    for t_ns, (b, P, _) in sorted(comb['estimates'].items()):
        k2 = nearest_index(side2_s, t_ns * 1e-9)             # the side-2 sample the combiner paired (rule of pair_index)
        if k2 is None or abs(side2_s[k2] - t_ns * 1e-9) > st.pair_tolerance_s:
            continue
        t2 = side2_ns[k2]
        if t_ns not in truth1 or t2 not in truth2:
            continue
        c_l, c_j = length_angle_gradients(b)
        t_s.append((t_ns - t0) * 1e-9)
        b_hat.append(b)
        cov.append(P)
        s_l.append(math.sqrt(max(float(c_l @ P @ c_l), 0.0)))
        s_j.append(math.sqrt(max(float(c_j @ P @ c_j), 0.0)))
        b_true.append(truth_baseline(composer, _pose(truth1, t_ns), _pose(truth2, t2), q_os_true, static))
    out.update(dual_figures(np.array(t_s), np.array(b_hat).reshape(-1, 3), np.array(cov).reshape(-1, 3, 3),
                            np.array(s_l), np.array(s_j), np.array(b_true).reshape(-1, 3), first.simulation.settle_s,
                            st.k_sigma, st.requirement_length_m, st.requirement_angle_rad))
    if not t_s:
        out['error'] = 'no dual-side estimate could be aligned with both sides\' truth'
    return out
