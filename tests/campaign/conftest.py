"""Shared set-up of the campaign tests."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope='session')
def small_spec():
    """``small_spec(directory, cases, duration_s, dispersions=())`` (:func:`_small_spec`)."""
    return _small_spec


def _small_spec(directory: Path, cases: int, duration_s: float, dispersions: tuple = ()) -> Path:
    """
    ``config/campaign_paper_a_small.yaml`` as a spec file in ``directory``: ``cases`` cases of
    ``duration_s`` simulated seconds each (settled from 1 s), one chunk, case 0's series
    retained, the file's dispersions and then ``dispersions``.
    """
    from insar_metrology.core.configtools import dump_yaml, parse_yaml

    data = parse_yaml((ROOT / 'config' / 'campaign_paper_a_small.yaml').read_text())
    data.update(scenario=str(ROOT / 'config' / 'paper_a.yaml'), cases=cases, chunk_size=cases)
    data['set'] = {'simulation.duration_s': duration_s, 'simulation.settle_s': 1.0}
    data['retain'] = {'indices': [0]}
    data['dispersions'].extend(dispersions)
    spec = directory / 'spec.yaml'
    spec.write_text(dump_yaml(data))
    return spec
