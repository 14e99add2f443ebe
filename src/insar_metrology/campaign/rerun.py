"""
``campaign rerun DIR CASE``: one archived case reproduced in this process from the archive's own
spec (``campaign.yaml``), compared bit for bit with its archived row (seed, dispersed values,
status and every metric).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from insar_metrology.campaign.archive import load_archive_spec, read_cases
from insar_metrology.campaign.case import run_case
from insar_metrology.campaign.spec import METRICS, CampaignSpec
from insar_metrology.core.configtools import ConfigError
from insar_metrology.core.simulation import SimResult

__all__ = ['Rerun', 'rerun_case', 'archived_row']


@dataclass
class Rerun:
    """A re-run case: its fresh row and result, its archived row and the fields that differ."""

    spec: CampaignSpec
    row: dict
    archived: dict
    result: SimResult | None
    differences: list
    schema_changes: list

    @property
    def identical(self) -> bool:
        """True when every compared field is bit-identical."""
        return not self.differences


def archived_row(out: str | Path, index: int) -> dict:
    """The archived row of case ``index``.  :raises ConfigError: not in the archive."""
    table = read_cases(out)
    rows = [r for r in table.to_pylist() if r['index'] == index]
    if not rows:
        raise ConfigError(f'{Path(out) / "cases.parquet"}: case {index} is not archived')
    return rows[0]


def _same(a: float, b: float) -> bool:
    return np.float64(a).tobytes() == np.float64(b).tobytes()


def rerun_case(out: str | Path, index: int) -> Rerun:
    """Re-run case ``index`` of the archive ``out`` and compare it with its archived row."""
    cs, meta = load_archive_spec(out)
    ref = archived_row(out, index)
    row, result = run_case(cs, index)
    diff = []
    if row['seed'] != ref['seed']:
        diff.append(f"seed {row['seed']} != archived {ref['seed']}")
    if row['status'] != ref['status'] or row['reason'] != ref['reason']:
        diff.append(f"status {row['status']!r} ({row['reason']}) != archived {ref['status']!r} ({ref['reason']})")
    for d in cs.dispersions:
        if not _same(row['params'][d.key], ref[f'param.{d.key}']):
            diff.append(f"param.{d.key} {row['params'][d.key]!r} != archived {ref[f'param.{d.key}']!r}")
    for k in METRICS:
        if not _same(row['metrics'][k], ref[f'metric.{k}']):
            diff.append(f"metric.{k} {row['metrics'][k]!r} != archived {ref[f'metric.{k}']!r}")
    return Rerun(cs, row, ref, result, diff, meta['schema_changes'])
