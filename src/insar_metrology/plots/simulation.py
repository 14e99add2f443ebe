"""
Figures of a closed-loop simulation (``simulate --plots DIR``): paper A's figures 3-6 for one run,
the baseline length and angle errors (paper B's ``L`` and ``J``), and the NEES/NIS consistency
plot over all runs.

matplotlib is imported lazily (Agg backend), so the rest of the package does not need it.
:func:`simulation_plot_data` returns every plotted array, so a test can check the numbers without
reading pixels.

Conventions: errors are ``estimate - truth`` with the apparent truth ``X_app`` of
:mod:`insar_metrology.core.simulation`; the baseline error of eq. (8) is ``[dm; mu] = T X``
(``dm`` in ICS axes [m], ``mu`` in OCS axes [rad]); the 3-sigma bands come from the filter's full
covariance of the plotted run, ``T P T^T`` (``SimResult.kept_P``); displayed in mm and arcsec.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from insar_metrology.core.frames import ARCSEC
from insar_metrology.plots.figure import band_axis, consistency_bands, pyplot, save_figure

if TYPE_CHECKING:
    from insar_metrology.core.simulation import SimResult

__all__ = ['simulation_plot_data', 'plot_simulation', 'plot_paper_a_figures', 'PAPER_A_FIGURES']

_AXES = ('x', 'y', 'z')


def simulation_plot_data(result: SimResult, run: int = 0) -> dict:
    """
    Every array that :func:`plot_simulation` draws.

    :param result: a :class:`insar_metrology.core.simulation.SimResult`.
    :param run: the run to show (must be one of the kept runs, ``< kept_P.shape[1]``).
    :return: dict with ``t`` (K+1,) [s] and, per step,

        - ``before_mm`` (K+1, 3): true baseline error ``T X_app`` (ICS, before estimation) [mm];
        - ``after_mm`` (K+1, 3): ``T (x_filt - x_true)`` position rows [mm];
        - ``after_3sigma_mm`` (K+1, 3): 3 sqrt(diag(T P T^T)) of the same rows [mm];
        - ``pointing_arcsec`` (K+1, 3) and ``pointing_3sigma_arcsec`` (K+1, 3): the attitude rows
          (``mu``, OCS axes) [arcsec];
        - ``length_mm``, ``length_3sigma_mm`` (K+1,): baseline length error ``|m_hat| - |m|`` and
          3 sqrt(C_L T_p P T_p^T C_L^T) (paper B eq. 6) [mm];
        - ``angle_arcsec``, ``angle_3sigma_arcsec`` (K+1,): baseline angle error ``J(m_hat) - J(m)``
          and its 3-sigma by ``C_J`` (paper B eqs 4, 9) [arcsec];
        - ``nees`` / ``nis``: :func:`consistency_bands` of NEES (16 dof) and NIS (summed dof of the
          step's camera and laser updates), steps 1..K (``t_stat`` their times).
    """
    from insar_metrology.core.estimator import length_angle, length_angle_gradients

    n_keep = result.kept_P.shape[1]
    if not 0 <= run < n_keep:
        raise ValueError(f'run {run} has no kept covariance (kept runs: 0..{n_keep - 1})')
    fm = result.fm
    T = fm.mast.T                                   # (6, 16), eq. (8)
    xt = result.x_true[:, run]                      # (K+1, 16)
    xf = result.x_filt[:, run]
    P = result.kept_P[:, run]                       # (K+1, 16, 16)
    e6 = (xf - xt) @ T.T                            # [dm; mu] error
    E6 = np.einsum('ij,kjl,ml->kim', T, P, T)       # T P T^T
    sig6 = 3.0 * np.sqrt(np.clip(np.diagonal(E6, axis1=1, axis2=2), 0.0, None))
    m0 = fm.geom.m
    L_f, J_f = length_angle(m0 + xf @ T[:3].T)
    L_t, J_t = length_angle(m0 + xt @ T[:3].T)
    C_L, C_J = length_angle_gradients(m0)
    Epos = E6[:, :3, :3]
    sig_L = 3.0 * np.sqrt(np.einsum('i,kij,j->k', C_L, Epos, C_L))
    sig_J = 3.0 * np.sqrt(np.einsum('i,kij,j->k', C_J, Epos, C_J))
    return {
        't': result.t,
        'before_mm': (xt @ T[:3].T) * 1e3,
        'after_mm': e6[:, :3] * 1e3,
        'after_3sigma_mm': sig6[:, :3] * 1e3,
        'pointing_arcsec': e6[:, 3:] / ARCSEC,
        'pointing_3sigma_arcsec': sig6[:, 3:] / ARCSEC,
        'length_mm': (L_f - L_t) * 1e3,
        'length_3sigma_mm': sig_L * 1e3,
        'angle_arcsec': (J_f - J_t) / ARCSEC,
        'angle_3sigma_arcsec': sig_J / ARCSEC,
        't_stat': result.t[1:],
        'nees': consistency_bands(result.nees[1:], 16),
        'nis': consistency_bands(result.nis[1:], result.nis_dof[1:]),
        'runs': result.runs,
    }


def _title(result, what: str, run: int | None = 0) -> str:
    who = f', run {run}' if run is not None else f', {result.runs} runs'
    return (f'{what}\n{result.cfg.name} ({result.cfg.simulation.measurement_model} model, '
            f'{result.fm.kind}), seed {result.seed}{who}')


#: File names of paper A's figures 3-6 and the extra baseline length / angle figure, in order.
PAPER_A_FIGURES = ('fig3_x_error_before.png', 'fig4_x_error_after.png', 'fig5_length_error.png',
                   'fig6_pointing_error.png', 'length_angle_error.png')


def plot_paper_a_figures(d: dict, outdir: Path, title: str, settle_s: float | None = None,
                         sigma_label: str = '±3σ (filter)') -> list[Path]:
    """
    Paper A's figures 3-6 as the paper plots them, and paper B's ``L``/``J`` as an extra figure.

    Fig. 3 the x component of the baseline error before estimation; Fig. 4 the x error after
    estimation; Fig. 5 the three components of ``dm`` (ICS); Fig. 6 the three components of the
    pointing error ``mu`` (eq. 4) -- each with the paper's stated magnitude marked
    (:mod:`insar_metrology.core.paper_a`).  ``length_angle_error.png``: paper B's baseline length
    ``L`` and angle ``J`` (not paper A's pointing).

    :param d: plot data with ``t``, ``before_mm``, ``after_mm``, ``after_3sigma_mm``,
        ``pointing_arcsec``, ``pointing_3sigma_arcsec``, ``length_mm``, ``length_3sigma_mm``,
        ``angle_arcsec``, ``angle_3sigma_arcsec`` (:func:`simulation_plot_data`,
        :func:`insar_metrology.offline.analysis.bag_plot_data`).
    :return: the paths written, in the order of :data:`PAPER_A_FIGURES`.
    """
    from insar_metrology.core import paper_a

    plt = pyplot()
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    t = d['t']
    x_paper = (paper_a.FIG4_X_ERROR_M * 1e3, 'paper A: ≈0.2 mm (Fig. 4)')
    paths = []

    fig, ax = plt.subplots(figsize=(7, 3.6))
    ax.plot(t, d['before_mm'][:, 0], lw=0.8)
    ax.set_xlabel('time [s]')
    ax.set_ylabel('x error before estimation [mm]')
    ax.set_title(f'Fig. 3: baseline x error before estimation (true dm_x, ICS)\n{title}', fontsize=9)
    ax.grid(True, alpha=0.3)
    paths.append(save_figure(fig, outdir / PAPER_A_FIGURES[0]))

    fig, ax = plt.subplots(figsize=(7, 3.6))
    band_axis(ax, t, d['after_mm'][:, 0], d['after_3sigma_mm'][:, 0], 'x', 'mm', 'C0', settle_s,
              sigma_label, paper=x_paper, whole_band=True)
    ax.set_xlabel('time [s]')
    ax.set_title(f'Fig. 4: baseline x error after estimation (dm_x, ICS)\n{title}', fontsize=9)
    paths.append(save_figure(fig, outdir / PAPER_A_FIGURES[1]))

    for fname, key, unit, paper, what in (
            (PAPER_A_FIGURES[2], 'after', 'mm', (paper_a.FIG5_LENGTH_ERROR_M * 1e3, 'paper A: ≈2 mm (Fig. 5)'),
             'Fig. 5: baseline length error dm after estimation, three components (ICS)'),
            (PAPER_A_FIGURES[3], 'pointing', 'arcsec',
             (paper_a.FIG6_POINTING_ERROR_RAD / ARCSEC, 'paper A: ≈3″ (Fig. 6)'),
             'Fig. 6: pointing error mu (eq. 4) after estimation, three components (OCS)')):
        err, sig = d[f'{key}_{unit}'], d[f'{key}_3sigma_{unit}']
        fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
        for i, ax in enumerate(axes):
            band_axis(ax, t, err[:, i], sig[:, i], _AXES[i], unit, f'C{i}', settle_s, sigma_label,
                      paper=paper)
        axes[-1].set_xlabel('time [s]')
        axes[0].set_title(f'{what}\n{title}', fontsize=9)
        paths.append(save_figure(fig, outdir / fname))

    fig, axes = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    band_axis(axes[0], t, d['length_mm'], d['length_3sigma_mm'], 'length L', 'mm', 'C0', settle_s,
              sigma_label)
    band_axis(axes[1], t, d['angle_arcsec'], d['angle_3sigma_arcsec'], 'baseline angle J', 'arcsec',
              'C1', settle_s, sigma_label)
    axes[1].set_xlabel('time [s]')
    axes[0].set_title(f'Baseline length L and baseline angle J (paper B eqs 3-4; not paper A\'s '
                      f'pointing)\n{title}', fontsize=9)
    paths.append(save_figure(fig, outdir / PAPER_A_FIGURES[4]))
    return paths


def plot_simulation(result: SimResult, outdir: Path, run: int = 0) -> list[Path]:
    """
    Write the figures of ``result`` as PNGs into ``outdir`` (created if needed).

    :data:`PAPER_A_FIGURES` (paper A's figures 3-6 of run ``run``, and paper B's L and J with
    3-sigma; :func:`plot_paper_a_figures`), then ``nees_nis.png`` (run-averaged NEES and NIS
    against their 95 % chi^2 bands).

    :return: the paths written, in that order.
    """
    plt = pyplot()
    outdir = Path(outdir)
    d = simulation_plot_data(result, run)
    paths = plot_paper_a_figures(d, outdir, _title(result, '', run).strip())

    fig, axes = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    ts = d['t_stat']
    for ax, key, label in ((axes[0], 'nees', 'NEES (16 dof)'), (axes[1], 'nis', 'NIS (camera + laser)')):
        b = d[key]
        ax.plot(ts, b['avg'], lw=0.8, label=f'run-averaged {label}')
        ax.plot(ts, b['lo'], 'k--', lw=0.7, label='95 % χ² band')
        ax.plot(ts, b['hi'], 'k--', lw=0.7)
        inside = np.mean((b['avg'] >= b['lo']) & (b['avg'] <= b['hi']))
        ax.set_ylabel(f'{key.upper()} [1]')
        ax.grid(True, alpha=0.3)
        ax.legend(loc='upper right', fontsize=7, title=f'{100 * inside:.1f} % of steps in band',
                  title_fontsize=7)
    axes[1].set_xlabel('time [s]')
    axes[0].set_title(_title(result, 'Filter consistency: run-averaged NEES and NIS', None), fontsize=9)
    paths.append(save_figure(fig, outdir / 'nees_nis.png'))
    return paths
