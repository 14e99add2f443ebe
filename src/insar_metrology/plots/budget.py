"""Plots of the budget (matplotlib, imported lazily, Agg backend): figures 5-7 of paper B."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from insar_metrology.plots.figure import pyplot, save_figure

__all__ = ['plot_sensitivities', 'plot_sweep', 'plot_histograms']


def plot_sensitivities(sens_display: np.ndarray, path: str | Path) -> Path:
    """Bar chart of the 84 sensitivities |value| (display units, log scale), one panel per table."""
    from insar_metrology.budget.geometry import DOFS

    plt = pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(14, 9))
    for o, out in enumerate(('length', 'angle')):
        for c, kind in enumerate(('position', 'angle')):
            ds = [d for d in DOFS if d.kind == kind]
            vals = np.abs([sens_display[o, d.index] for d in ds])
            order = np.argsort(-vals)
            ax = axes[o, c]
            ax.bar(range(len(ds)), np.maximum(vals[order], 1e-9), color='C0' if o == 0 else 'C1')
            ax.set_yscale('log')
            ax.set_xticks(range(len(ds)))
            ax.set_xticklabels([f'{ds[i].link} {ds[i].parameter}' for i in order], rotation=90, fontsize=7)
            unit = {('length', 'position'): 'um/um', ('length', 'angle'): 'um/arcsec',
                    ('angle', 'position'): 'arcsec/um', ('angle', 'angle'): 'arcsec/arcsec'}[(out, kind)]
            ax.set_title(f'baseline {out} vs {kind} parameters [{unit}]')
            ax.grid(True, axis='y', alpha=0.3)
    return save_figure(fig, path, dpi=110)


def plot_sweep(result: dict, path: str | Path) -> Path:
    """Sensitivity vs install angle (figures 5-6), with min/max marked."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8))
    ext = result.extrema()
    for c, out in enumerate(('length', 'angle')):
        ax = axes[c]
        for name, v in result.curves.items():
            if not name.startswith(out):
                continue
            line, = ax.plot(result.angles_deg, np.abs(v), label=name)
            e = ext[name]
            ax.plot([e['min_at_deg']], [e['min']], 'v', color=line.get_color())
            ax.plot([e['max_at_deg']], [e['max']], '^', color=line.get_color())
            ax.annotate(f"min {e['min']:.4g} @ {e['min_at_deg']:.1f} deg", (e['min_at_deg'], e['min']),
                        fontsize=7, xytext=(4, 4), textcoords='offset points')
            ax.annotate(f"max {e['max']:.4g} @ {e['max_at_deg']:.1f} deg", (e['max_at_deg'], e['max']),
                        fontsize=7, xytext=(4, -10), textcoords='offset points')
        ax.set_xlabel(f'B-to-S install angle about {result.axis} [deg]')
        ax.set_ylabel('|sensitivity| [um/arcsec]' if out == 'length' else '|sensitivity| [arcsec/arcsec]')
        ax.set_title(f'{out} sensitivity to S-B J{result.axis} (hold={result.hold})')
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    return save_figure(fig, path, dpi=110)


def plot_histograms(dl_m: np.ndarray, dj_rad: np.ndarray, std_l_m: float, std_j_rad: float, k: float,
                    path: str | Path) -> Path:
    """Histograms of the MC length [um] and angle [arcsec] errors with their +-k sigma lines (figure 7)."""
    from insar_metrology.budget.sensitivity import ARCSEC

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, x, s, unit, name in ((axes[0], dl_m * 1e6, std_l_m * 1e6, 'um', 'length'),
                                 (axes[1], dj_rad / ARCSEC, std_j_rad / ARCSEC, 'arcsec', 'angle')):
        ax.hist(x, bins=80, color='C0' if name == 'length' else 'C1', alpha=0.8)
        for sgn in (-1, 1):
            ax.axvline(sgn * k * s, color='k', ls='--')
        ax.set_title(f'baseline {name} error: {k} sigma = {k * s:.4g} {unit}')
        ax.set_xlabel(f'{name} error [{unit}]')
        ax.set_ylabel('samples')
    return save_figure(fig, path, dpi=110)


def plot_sweep_features(sweeps: dict, quantity: str, path: str | Path, title: str = '') -> Path:
    """
    Figures 5-6 side by side for one reading: ``|quantity|`` of the length [um/deg] and angle
    [arcsec/deg] against the install angle of each axis (``sweeps[axis]`` a ``SweepResult``), log
    scale, with the paper's named feature locations as dashed lines in the axis colour.
    """
    from insar_metrology.budget.paper import PAPER_FIG5_6 as P

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8))
    named = {'length': {'x': P['length_x_min_at_deg'], 'z': P['length_z_min_at_deg']},
             'angle': {'x': P['angle_x_peak_at_deg'], 'y': P['angle_y_valley_at_deg'],
                       'z': P['angle_z_valley_at_deg']}}
    for c, out in enumerate(('length', 'angle')):
        ax = axes[c]
        for n, axis in enumerate('xyz'):
            res = sweeps[axis]
            v = res.quantity_per_deg(quantity, out)
            ax.semilogy(res.angles_deg, np.maximum(v, 1e-12), color=f'C{n}', label=f'{axis.upper()} axis')
            if axis in named[out]:
                ax.axvline(named[out][axis], color=f'C{n}', ls='--', lw=0.8)
        if out == 'length':
            ax.axhline(P['length_y_max_um_per_deg'], color='C1', ls=':', lw=0.8)
        ax.set_xlabel('B-to-S install angle [deg] (other two at their configured values)')
        ax.set_ylabel(f'|{quantity}| [{"um/deg" if out == "length" else "arcsec/deg"}]')
        ax.set_title(f'baseline {out} ({"fig. 5" if out == "length" else "fig. 6"}); dashed: paper features')
        ax.grid(True, which='both', alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, path, dpi=110)
