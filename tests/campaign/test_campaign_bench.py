"""``bench campaign`` prints every figure of issue #15 (small sizes; no timing is asserted)."""

from __future__ import annotations

import json

import pytest

pytest.importorskip('dask.distributed')

from insar_metrology.cli import main  # noqa: E402


def test_bench_campaign_prints_its_figures(capsys):
    rc = main(['bench', 'campaign', '--runs', '20', '--steps', '20', '--cases', '6', '--chunk', '3',
               '--memory-cases', '6', '--memory-steps', '10', '--json'])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for key in ('batched_run_steps_per_s', 'draw_only_run_steps_per_s', 'batched_cost_over_draw',
                'campaign_case_run_steps_per_s', 'campaign_case_over_batched', 'dask_overhead', 'scaling_1_to_2',
                'ungated_cost_over_draw'):
        assert out[key] > -1.0 and out[key] == out[key], key
    assert set(out['peak_rss_mb_per_worker']) == {'6'}
    assert all(len(v) == 2 and min(v) > 10 for v in out['peak_rss_mb_per_worker'].values())
    assert set(out['rejected_updates']) == {'camera', 'laser'} and len(out['ungated_s']) == len(out['batched_s'])
