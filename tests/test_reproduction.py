"""
The reproduction of both papers (docs/reproduction.md), pinned: each reproduced figure within the
tolerance the issue states, the verdicts of the searches, the figures the doc prints, and every
Chinese passage of the docs found in the papers' text.

Paper A's figures are recomputed here by a textbook covariance recursion (an implementation
independent of ``reading.py``) and by the batched Monte Carlo; paper B's by the linear budget and
the fit scorer.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from insar_metrology.core import paper_a
from insar_metrology.core.config import load_scenario
from insar_metrology.core.estimator import FilterModel
from insar_metrology.core.frames import ARCSEC

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config'
DOC = ROOT / 'docs' / 'reproduction.md'
SEEDS = ROOT.parent / 'shared' / 'seeds'
FACTOR = 1.5                         # issue #12: "each within a factor 1.5 of the paper"
PAPER = np.array([paper_a.FIG4_X_ERROR_M, paper_a.FIG5_LENGTH_ERROR_M, paper_a.FIG6_POINTING_ERROR_RAD])


def _riccati_sigma6(cfg) -> np.ndarray:
    """1-sigma of [dm; mu] (eq. 8) after every step of paper A's linear filter from P0, (K, 6)."""
    fm = FilterModel.from_config(cfg)
    dt = cfg.simulation.dt_s
    Phi, Q = fm.discretise(dt)
    H, R, T = fm.meas.H0, fm.R, fm.mast.T
    P = fm.P0.copy()
    out = []
    for _ in range(int(round(cfg.simulation.duration_s / dt))):
        P = Phi @ P @ Phi.T + Q
        K = np.linalg.solve(H @ P @ H.T + R, H @ P).T          # (21)
        A = np.eye(len(P)) - K @ H
        P = A @ P @ A.T + K @ R @ K.T                            # (23), Joseph
        out.append(np.sqrt(np.diag(T @ P @ T.T)))
    return np.array(out)


def _figures(sig6_end: np.ndarray) -> np.ndarray:
    """The paper's three figures from a 1-sigma [dm; mu]: 3 sigma of x, of the largest dm, of the largest mu."""
    return 3.0 * np.array([sig6_end[0], sig6_end[:3].max(), sig6_end[3:].max()])


@pytest.fixture(scope='module')
def rank1():
    return _riccati_sigma6(load_scenario(CONFIG / 'paper_a.yaml'))


@pytest.fixture(scope='module')
def decreasing():
    return _riccati_sigma6(load_scenario(CONFIG / 'paper_a_decreasing.yaml'))


def _settle_s(sig_x: np.ndarray, dt: float) -> float:
    """Time after which sigma_x stays within 10 % of its final value [s]."""
    off = np.abs(sig_x / sig_x[-1] - 1.0) > 0.1
    return float((np.nonzero(off)[0].max() + 1) * dt) if off.any() else 0.0


def test_paper_a_three_figures_within_the_factor(rank1):
    ratio = _figures(rank1[-1]) / PAPER
    assert np.all((ratio >= 1 / FACTOR) & (ratio <= FACTOR)), ratio
    # ... but Fig. 4's decrease is not visible under this reading: sigma_x barely falls
    assert rank1[0, 0] / rank1[-1, 0] < 2.0


def test_paper_a_decreasing_reading_shows_fig4_but_misses_mu(decreasing):
    ratio = _figures(decreasing[-1]) / PAPER
    assert decreasing[0, 0] / decreasing[-1, 0] >= 2.0                  # Fig. 4 decreases ...
    assert 5.0 <= _settle_s(decreasing[:, 0], 0.05) <= 80.0             # ... as a trend, then settles
    assert 1 / FACTOR <= ratio[0] <= FACTOR and 1 / FACTOR <= ratio[1] <= FACTOR
    assert ratio[2] > FACTOR                                            # mu: the conflict of the verdict


def test_paper_a_monte_carlo_confirms_the_figures():
    """The batched closed-loop simulation (an independent path) gives the same three figures."""
    from insar_metrology.core.simulation import simulate

    cfg = load_scenario(CONFIG / 'paper_a.yaml')
    r = simulate(cfg, runs=20, seed=2010)
    settled = r.t >= 80.0
    T = r.fm.mast.T
    e = (r.x_filt[settled] - r.x_true[settled]) @ T.T                 # (k, runs, 6)
    rms = np.sqrt(np.mean(e ** 2, axis=(0, 1)))
    ratio = _figures(rms) / PAPER
    assert np.all((ratio >= 1 / FACTOR) & (ratio <= FACTOR)), ratio


def test_the_doc_prints_the_figures(rank1):
    text = DOC.read_text(encoding='utf-8')
    x, length, mu = _figures(rank1[-1])
    assert f'{x * 1e3:.3f} mm (3σ at 100 s' in text
    assert f'{length * 1e3:.2f} mm (3σ, largest component y' in text
    assert f'{mu / ARCSEC:.2f}″ (3σ, largest component z' in text


def test_paper_b_table5_and_fit_as_the_doc_says():
    from insar_metrology.budget import fit
    from insar_metrology.budget.allocation import paper_b_allocation
    from insar_metrology.budget.chain import Chain
    from insar_metrology.budget.geometry import DualSideConfig
    from insar_metrology.budget.montecarlo import linear_budget
    from insar_metrology.budget.paper import PAPER_MC_LENGTH_MM

    lin = linear_budget(Chain(DualSideConfig()), paper_b_allocation(), 1.6, rule='paper')
    assert abs(lin.length_k_sigma_mm / PAPER_MC_LENGTH_MM - 1) <= 0.03       # issue #12: within 3 %
    sc = fit.score(DualSideConfig())
    assert sc.rms_83 < 0.69                                                   # issue #12: below 0.69
    text = DOC.read_text(encoding='utf-8')
    assert f'RMS ln(\\|ours\\|/paper) **{sc.rms_83:.3f}**' in text
    assert f'({sc.rms_84:.3f} over 84)' in text
    assert f'{lin.length_k_sigma_mm:.3f} mm' in text


CJK = '\u4e00-\u9fff'


@pytest.mark.skipif(not SEEDS.is_dir(), reason='the papers (../shared/seeds) are not beside this checkout')
def test_every_chinese_passage_in_the_docs_is_in_the_papers():
    """Quotes are the paper's words: each run of Chinese characters occurs in the OCR text (with
    every non-Chinese character removed on both sides, so formulae and spacing do not matter)."""
    # each paper on its own: a passage must stand in one of them, not across the two
    seeds = [''.join(re.findall(f'[{CJK}]+', p.read_text(encoding='utf-8'))) for p in sorted(SEEDS.glob('*.txt'))]
    assert len(seeds) == 2
    files = [ROOT / 'README.md', *sorted((ROOT / 'docs').rglob('*.md')), *sorted((ROOT / 'src').rglob('*.py')),
             *sorted(CONFIG.glob('*.yaml')), *sorted((ROOT / 'msgs_spec').glob('*'))]
    runs, missing = 0, []
    for f in files:
        for run in re.findall(f'[{CJK}]{{2,}}', f.read_text(encoding='utf-8')):
            runs += 1
            if not any(run in seed for seed in seeds):
                missing.append(f'{f.relative_to(ROOT)}: {run}')
    assert runs > 100                                  # the docs do quote the papers
    assert not missing, '\n'.join(missing)
