"""
The figure helpers every plot uses: matplotlib on Agg (imported on first use), saving, an error
curve with its 3-sigma band, and chi-square consistency bands.
"""

from __future__ import annotations

from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ['pyplot', 'save_figure', 'band_axis', 'consistency_bands']


def pyplot() -> ModuleType:
    """matplotlib.pyplot on the Agg backend (imported on first use: the core never needs it)."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Figure, path: str | Path, dpi: int = 90) -> Path:
    """Lay out, write and close ``fig``; the path written."""
    path = Path(path)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return path


def band_axis(ax: Axes, t: np.ndarray, err: np.ndarray, sig: np.ndarray, label: str, unit: str, color: str,
              settle_s: float | None = None, sigma_label: str = '±3σ (filter)',
              paper: tuple[float, str] | None = None, whole_band: bool = False) -> None:
    """
    An error curve with its ±3σ band on ``ax``.

    :param settle_s: draws the start of the settled part [s] (None: not drawn).
    :param paper: ``(value, label)`` in the plotted unit: the paper's stated magnitude, drawn as
        ±value (dotted red), so a figure shows ours against the paper's.
    :param whole_band: scale the y axis to the whole band after the first step (the convergence
        shows), not only its settled part.
    """
    ax.plot(t, err, color=color, lw=0.8, label=f'{label} error')
    ax.plot(t, sig, 'k--', lw=0.7, label=sigma_label)
    ax.plot(t, -sig, 'k--', lw=0.7)
    if settle_s is not None:
        ax.axvline(settle_s, color='0.6', lw=0.6, ls=':')
    lim = np.nanpercentile(np.abs(np.concatenate([err[1:], sig[len(sig) // 10:]])), 99.5) * 1.3
    if whole_band and len(sig) > 1:
        lim = max(lim, 1.1 * float(np.nanmax(sig[1:])))
    if paper is not None:
        value, text = paper
        ax.axhline(value, color='C3', lw=0.9, ls=':', label=text)
        ax.axhline(-value, color='C3', lw=0.9, ls=':')
        lim = max(lim, 1.3 * value) if np.isfinite(lim) else 1.3 * value
    if np.isfinite(lim) and lim > 0:
        ax.set_ylim(-lim, lim)
    ax.set_ylabel(f'{label} [{unit}]')
    ax.grid(True, alpha=0.3)
    ax.legend(loc='upper right', fontsize=7)


def consistency_bands(values: np.ndarray, dof: np.ndarray, p: float = 0.95) -> dict:
    """
    Run-averaged statistic and its two-sided ``p`` chi^2 band, per step.

    :param values: NEES or NIS per step and run, shape (K, N).
    :param dof: degrees of freedom per step and run, shape (K, N) or a scalar.
    :return: ``avg`` (K,) = mean over runs; ``lo``, ``hi`` (K,) =
        ``chi2.ppf((1 -/+ p)/2, sum of dof) / N`` (NaN where a step has no dof).
    """
    from insar_metrology.core.kalman import chi2_band_total

    values = np.asarray(values, dtype=float)
    N = values.shape[1]
    dof_sum = np.broadcast_to(np.asarray(dof, dtype=float), values.shape).sum(axis=1)
    lo, hi = chi2_band_total(dof_sum, N, p)
    avg = np.where(dof_sum > 0, values.sum(axis=1) / N, np.nan)
    return {'avg': avg, 'lo': lo, 'hi': hi}
