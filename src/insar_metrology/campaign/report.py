"""
``campaign report DIR``: what a campaign says, from its archive alone.

- per metric, over the ok cases: mean, sigma, the 5/50/95/99th percentiles, ``mean + 1.6 sigma``
  (the one-sided 95 % bound of a normal metric) and, for each ``--require METRIC=VALUE``, the
  fraction of cases with the metric at most the value;
- a histogram per metric;
- what drives the error: for each reported metric and dispersed parameter, Spearman's rank
  correlation (with its p-value) and the coefficient of an ordinary least-squares regression of
  the metric on all the dispersed parameters (standardised: the metric's change per 1 sigma of
  the parameter) with its 95 % confidence interval (Student t, n - p - 1 dof);
- the failure list (index, seed, reason);
- ``DIR/report/index.html`` with the figures, and ``DIR/report/report.json``.
"""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from insar_metrology.campaign.archive import load_archive_spec, read_cases
from insar_metrology.core.configtools import ConfigError

__all__ = ['REPORT_METRICS', 'metric_stats', 'regression', 'sensitivities', 'campaign_report']

#: The metrics a report covers by default.
REPORT_METRICS = ('length_rmse_mm', 'baseline_angle_rmse_arcsec', 'pointing_rmse_arcsec', 'nees_mean')


def metric_stats(values: np.ndarray, requirement: float | None = None) -> dict:
    """Summary statistics of one metric over cases (see the module docstring)."""
    v = np.asarray(values, float)
    p = np.percentile(v, [5, 50, 95, 99]) if v.size else [np.nan] * 4
    sigma = float(v.std(ddof=1)) if v.size > 1 else float('nan')
    out = {'n': int(v.size), 'mean': float(v.mean()) if v.size else float('nan'), 'sigma': sigma,
           'p5': float(p[0]), 'p50': float(p[1]), 'p95': float(p[2]), 'p99': float(p[3]),
           'mean_plus_1p6sigma': float(v.mean() + 1.6 * sigma) if v.size else float('nan')}
    if requirement is not None:
        out['requirement'] = float(requirement)
        out['fraction_meeting'] = float(np.mean(v <= requirement)) if v.size else float('nan')
    return out


def regression(y: np.ndarray, X: np.ndarray, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """
    OLS of ``y`` on the columns of ``X`` standardised (plus an intercept): the coefficients per
    1 sigma of each column and their ``level`` confidence half-widths (Student t).
    """
    from scipy.stats import t as student

    X = np.asarray(X, float)
    n, k = X.shape
    sd = X.std(axis=0, ddof=1)
    sd[sd == 0] = 1.0
    A = np.column_stack([np.ones(n), (X - X.mean(axis=0)) / sd])
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    dof = n - k - 1
    if dof < 1:
        return coef[1:], np.full(k, np.inf)
    s2 = float(np.sum((y - A @ coef) ** 2)) / dof
    cov = s2 * np.linalg.pinv(A.T @ A)
    half = student.ppf(0.5 + level / 2, dof) * np.sqrt(np.diag(cov))
    return coef[1:], half[1:]


def sensitivities(y: np.ndarray, params: Mapping[str, np.ndarray]) -> list[dict]:
    """Per parameter: Spearman's rho and p-value, and the OLS coefficient per 1 sigma with its 95 % CI."""
    from scipy.stats import spearmanr

    names = list(params)
    if not names or len(y) < 3:
        return []
    X = np.column_stack([params[k] for k in names])
    coef, half = regression(y, X)
    out = []
    for j, name in enumerate(names):
        rho, pval = spearmanr(X[:, j], y)
        out.append({'param': name, 'spearman_rho': float(rho), 'spearman_p': float(pval),
                    'coef_per_sigma': float(coef[j]), 'ci95': [float(coef[j] - half[j]), float(coef[j] + half[j])]})
    return sorted(out, key=lambda r: -abs(r['spearman_rho']) if np.isfinite(r['spearman_rho']) else 0.0)


def _histogram(path: Path, name: str, v: np.ndarray, stats: dict) -> Path:
    from insar_metrology.plots.figure import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    ax.hist(v, bins=max(10, min(60, v.size // 10)), color='tab:blue', alpha=0.8)
    ax.axvline(stats['mean'], color='k', lw=0.8, label='mean')
    ax.axvline(stats['mean_plus_1p6sigma'], color='tab:red', lw=0.8, ls='--', label='mean + 1.6σ')
    if 'requirement' in stats:
        ax.axvline(stats['requirement'], color='tab:green', lw=1.0, label='requirement')
    ax.set_xlabel(name)
    ax.set_ylabel('cases')
    ax.legend(fontsize=7)
    return save_figure(fig, path)


def _html(rep: dict, figures: Sequence[str]) -> str:
    e = html.escape
    rows = ''.join(f"<tr><td>{e(m)}</td>" + ''.join(f'<td>{s.get(k, ""):.6g}</td>' if isinstance(s.get(k), float)
                                                     else f'<td>{s.get(k, "")}</td>'
                                                     for k in ('n', 'mean', 'sigma', 'p5', 'p50', 'p95', 'p99',
                                                               'mean_plus_1p6sigma', 'fraction_meeting'))
                   + '</tr>' for m, s in rep['stats'].items())
    sens = ''.join(f"<tr><td>{e(m)}</td><td>{e(r['param'])}</td><td>{r['spearman_rho']:.3f}</td>"
                   f"<td>{r['spearman_p']:.2g}</td><td>{r['coef_per_sigma']:.4g}</td>"
                   f"<td>[{r['ci95'][0]:.4g}, {r['ci95'][1]:.4g}]</td></tr>"
                   for m, rs in rep['sensitivities'].items() for r in rs)
    fails = ''.join(f"<tr><td>{f['index']}</td><td>{f['seed']}</td><td>{e(f['reason'])}</td></tr>"
                    for f in rep['failures'])
    imgs = ''.join(f'<img src="{e(f)}" alt="{e(f)}">' for f in figures)
    head = ('<tr><th>metric</th><th>n</th><th>mean</th><th>σ</th><th>p5</th><th>p50</th><th>p95</th>'
            '<th>p99</th><th>mean+1.6σ</th><th>meeting</th></tr>')
    return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{e(rep['name'])}</title></head><body>"
            f"<h1>Campaign {e(rep['name'])}</h1><p>{rep['ok']} ok, {len(rep['failures'])} failed of "
            f"{rep['cases']} cases; spec sha256 {e(rep['spec_sha256'])}</p>"
            f"<h2>Metrics</h2><table border=1>{head}{rows}</table><h2>Histograms</h2>{imgs}"
            "<h2>What drives the error</h2><table border=1><tr><th>metric</th><th>parameter</th>"
            f"<th>Spearman ρ</th><th>p</th><th>OLS per 1σ</th><th>95 % CI</th></tr>{sens}</table>"
            f"<h2>Failures</h2><table border=1><tr><th>case</th><th>seed</th><th>reason</th></tr>{fails}</table>"
            '</body></html>')


def campaign_report(out: str | Path, requirements: Mapping[str, float] | None = None,
                    metrics: Sequence[str] = REPORT_METRICS) -> dict:
    """Write ``DIR/report/`` (index.html, report.json, histograms) and return the report."""
    out = Path(out)
    cs, meta = load_archive_spec(out)
    table = read_cases(out)
    if table.num_rows == 0:
        raise ConfigError(f'{out / "cases.parquet"}: no archived cases to report')
    requirements = dict(requirements or {})
    rows = table.to_pylist()
    ok = [r for r in rows if r['status'] == 'ok']
    rdir = out / 'report'
    rdir.mkdir(exist_ok=True)
    params = {d.key: np.array([r[f'param.{d.key}'] for r in ok]) for d in cs.dispersions}
    rep = {'name': cs.config.name, 'cases': cs.config.cases, 'archived': len(rows), 'ok': len(ok),
           'spec_sha256': meta['spec_sha256'], 'stats': {}, 'sensitivities': {},
           'failures': [{'index': r['index'], 'seed': r['seed'], 'reason': r['reason']}
                        for r in rows if r['status'] != 'ok']}
    figures = []
    for m in list(metrics) + [k for k in requirements if k not in metrics]:
        if f'metric.{m}' not in table.column_names:
            raise ConfigError(f'--require: {m!r} is not a metric of {out / "cases.parquet"}')
        v = np.array([r[f'metric.{m}'] for r in ok], float)
        rep['stats'][m] = metric_stats(v, requirements.get(m))
        rep['sensitivities'][m] = sensitivities(v, params)
        if v.size:
            figures.append(_histogram(rdir / f'hist_{m}.png', m, v, rep['stats'][m]).name)
    rep['figures'] = figures
    (rdir / 'report.json').write_text(json.dumps(rep, indent=2), encoding='utf-8')
    (rdir / 'index.html').write_text(_html(rep, figures), encoding='utf-8')
    return rep
