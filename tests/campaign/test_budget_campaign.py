"""
The budget Monte Carlo as a campaign (#15 item 7): seeded blocks, merged in block order, on Dask.
A block's moments against the one-stream Monte Carlo of the block's seed (a second implementation),
the merge against the pooled statistics, 1 worker / 2 workers / another task size / this process
bit for bit, the statistics against the one-stream run and the linear budget, two worker processes
really used, a worker's peak RSS flat in the number of samples, and the command line.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
from scipy import stats

pytest.importorskip('dask.distributed')

import psutil  # noqa: E402  (a dependency of distributed)

from insar_metrology.budget.allocation import paper_b_allocation  # noqa: E402
from insar_metrology.budget.blocks import (INNER_CHUNK, BlockMerger, BlockPlan, block_seed,  # noqa: E402
                                           blocked_inputs, kept_samples, montecarlo_blocks,
                                           run_blocked_montecarlo)
from insar_metrology.budget.chain import Chain  # noqa: E402
from insar_metrology.budget.geometry import DualSideConfig  # noqa: E402
from insar_metrology.budget.montecarlo import linear_budget, run_montecarlo, run_rule_montecarlo  # noqa: E402
from insar_metrology.campaign.budget_mc import peak_rss_mb, run_budget_campaign  # noqa: E402
from insar_metrology.campaign.run import start_client  # noqa: E402
from insar_metrology.cli import main  # noqa: E402
from insar_metrology.cli.budget_blocked import sample_count  # noqa: E402

SEED = 2024


def _bits(res) -> bytes:
    return np.array([res.samples, res.mean_length_m, res.mean_angle_rad, res.std_length_m,
                     res.std_angle_rad], np.float64).tobytes()


@pytest.fixture(scope='module')
def chain():
    return Chain(DualSideConfig())


@pytest.fixture(scope='module')
def client2():
    client, cluster = start_client(workers=2)
    yield client
    client.close()
    cluster.close()


def test_block_plan_and_seeds():
    plan = BlockPlan(50_000, 20_000)
    assert (plan.blocks, [plan.size(b) for b in range(3)]) == (3, [20_000, 20_000, 10_000])
    assert BlockPlan(7 * 20_000, 20_000).tasks(3) == [(0, 3), (3, 3), (6, 1)]
    assert block_seed(5, 3).spawn_key == (0, 3)
    assert block_seed(5, 3).generate_state(4).tolist() == \
        np.random.SeedSequence(5).spawn(1)[0].spawn(4)[3].generate_state(4).tolist()
    with pytest.raises(ValueError, match=r'^samples must be >= 2, got 1$'):
        BlockPlan(1, 10)
    assert (sample_count('1e9'), sample_count('2.5e6'), sample_count('123456789012345678901')) == \
        (10 ** 9, 2_500_000, 123456789012345678901)


def test_block_moments_equal_the_one_stream_run_of_the_block_seed(chain):
    """Under the paper rule (with its systematic offset): block b = run_montecarlo(seed=block_seed(b))."""
    inp = blocked_inputs(chain, paper_b_allocation(), 'paper', seed=SEED)
    assert inp.offset_si is not None
    plan = BlockPlan(50_000, 20_000)                            # 20000 = 16384 + 3616: two sub-chunks
    rows = montecarlo_blocks(inp, plan, 0, plan.blocks)
    for b in range(plan.blocks):
        n = plan.size(b)
        ref = run_montecarlo(chain, inp.sigma_si, n, seed=block_seed(SEED, b), chunk=INNER_CHUNK, keep=n,
                             offset_si=inp.offset_si)
        for x, (mean, m2) in ((ref.kept_length_m, rows[b, 1:3]), (ref.kept_angle_rad, rows[b, 3:5])):
            assert mean == pytest.approx(np.mean(x), rel=1e-12)
            assert m2 == pytest.approx(np.sum((x - np.mean(x)) ** 2), rel=1e-12)
        assert rows[b, 0] == n
    assert not np.array_equal(rows[0], rows[1])                  # every block its own stream


def test_merge_equals_the_pooled_statistics_in_any_arrival_order(chain):
    inp = blocked_inputs(chain, paper_b_allocation(), seed=SEED)
    plan = BlockPlan(50_000, 20_000)
    res = run_blocked_montecarlo(inp, plan)
    dl, dj = kept_samples(inp, plan, plan.samples)
    assert dl.size == plan.samples
    assert res.std_length_m == pytest.approx(np.std(dl, ddof=1), rel=1e-12)
    assert res.std_angle_rad == pytest.approx(np.std(dj, ddof=1), rel=1e-12)
    assert res.mean_length_m == pytest.approx(np.mean(dl), rel=1e-10)
    m = BlockMerger(plan)
    for b in (2, 0):
        m.add(b, montecarlo_blocks(inp, plan, b, 1))
    assert (m.next_block, m.samples_done) == (1, 20_000)          # block 2 held until block 1 comes
    with pytest.raises(ValueError, match=r'^merged 1 of 3 blocks$'):
        m.result(1.6, SEED, 0.0)
    m.add(1, montecarlo_blocks(inp, plan, 1, 1))
    assert _bits(m.result(1.6, SEED, 0.0)) == _bits(res)


def test_one_and_two_workers_and_task_sizes_agree_bit_for_bit(chain, client2):
    inp = blocked_inputs(chain, paper_b_allocation(), seed=SEED)
    plan = BlockPlan(400_000, 20_000)
    here = run_blocked_montecarlo(inp, plan)
    two = [run_budget_campaign(inp, plan, client=client2, task_blocks=k) for k in (3, 7)]
    one = run_budget_campaign(inp, plan, workers=1, task_blocks=3)
    assert [r.tasks for r in two] == [7, 3] and one.workers == 1
    assert {_bits(r.result) for r in two + [one]} == {_bits(here)}
    # statistically the one-stream Monte Carlo of the same allocation and seed (other draws) ...
    ref = run_rule_montecarlo(chain, paper_b_allocation(), plan.samples, seed=SEED)
    for a, b, se_a, se_b in zip((here.std_length_m, here.std_angle_rad), (ref.std_length_m, ref.std_angle_rad),
                                here.std_standard_error(), ref.std_standard_error()):
        assert abs(a - b) < 4.0 * math.hypot(se_a, se_b)
        assert a != b
    # ... and the linear budget: (n - 1) s^2 / sigma^2 within chi2(n - 1)'s two-sided 99.9 % interval
    lin = linear_budget(chain, paper_b_allocation())
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], plan.samples - 1)
    for s, sigma in ((here.std_length_m, lin.std_length_m), (here.std_angle_rad, lin.std_angle_rad)):
        assert lo < (plan.samples - 1) * s * s / (sigma * sigma) < hi


def test_two_worker_processes_are_used(chain, client2):
    inp = blocked_inputs(chain, paper_b_allocation(), seed=1)
    plan = BlockPlan(40 * 2048, 2048)
    run = run_budget_campaign(inp, plan, client=client2, task_blocks=1)
    pids = {int(v) for v in client2.run(os.getpid).values()}
    assert len(pids) == 2 and os.getpid() not in pids
    assert len(run.used_by) == 2 and {int(k.rsplit(':', 1)[1]) for k in run.used_by} == pids
    assert sum(run.used_by.values()) == plan.blocks and run.workers == 2
    assert set(run.worker_peak_rss_mb) == set(run.used_by)


def _grow(mb: int) -> tuple[float, float]:
    """On a worker: the current RSS [MB], then the peak RSS after touching ``mb`` MB more."""
    current = psutil.Process().memory_info().rss / 2 ** 20
    int(np.ones(mb * 131072).sum())
    return current, peak_rss_mb()


def test_worker_peak_rss_does_not_grow_with_the_samples(chain, client2):
    inp = blocked_inputs(chain, paper_b_allocation(), seed=3)
    small = run_budget_campaign(inp, BlockPlan(2 * 65536, 65536), client=client2)
    big = run_budget_campaign(inp, BlockPlan(8_000_000, 1 << 19), client=client2)
    grown = {k: big.worker_peak_rss_mb[k] - small.worker_peak_rss_mb[k] for k in small.worker_peak_rss_mb}
    # keeping the samples would take 8 bytes x 2 outputs x 4e6 samples = 64 MB per worker
    assert len(grown) == 2 and max(grown.values()) < 25.0, grown
    for current, peak in client2.run(_grow, 80).values():             # the probe sees 80 MB more
        assert peak > current + 70.0


def _cli_json(capsys, *argv: str) -> dict:
    assert main(['budget', 'montecarlo', '--json', *argv]) == 0
    return json.loads(capsys.readouterr().out)


def test_cli_dask_equals_in_process_blocks(capsys, client2):
    args = ('--samples', '1.2e5', '--block', '10000', '--rule', 'paper', '--seed', '7')
    here = _cli_json(capsys, *args)
    dask = _cli_json(capsys, *args, '--workers', '2', '--task-blocks', '5')
    on = _cli_json(capsys, *args, '--scheduler', client2.scheduler.address, '--task-blocks', '2')
    assert (on['engine']['scheduler'], on['engine']['tasks']) == (client2.scheduler.address, 6)
    assert on['length_k_sigma_mm'] == here['length_k_sigma_mm'] and on['angle_mean_arcsec'] == here['angle_mean_arcsec']
    assert {k: here['engine'][k] for k in ('engine', 'block', 'blocks')} == \
        {'engine': 'in-process', 'block': 10000, 'blocks': 12}
    e = dask['engine']
    assert (e['engine'], e['workers'], e['blocks'], e['tasks'], e['task_blocks']) == ('dask', 2, 12, 3, 5)
    for k in ('samples', 'length_k_sigma_mm', 'angle_k_sigma_arcsec', 'length_mean_um', 'angle_mean_arcsec',
              'linear_length_k_sigma_mm'):
        assert dask[k] == here[k], k
    assert here['samples'] == 120_000
    legacy = _cli_json(capsys, '--samples', '1.2e5', '--rule', 'paper', '--seed', '7')
    assert 'engine' not in legacy and legacy['length_k_sigma_mm'] != here['length_k_sigma_mm']


@pytest.mark.parametrize('argv, message', [
    (('--samples', '2.5'), "argument --samples: expected a whole number, got '2.5'"),
    (('--workers', '0'), '--workers: must be >= 1, got 0'),
    (('--block', '10'), '--block: must be in [256, 1048576], got 10'),
    (('--task-blocks', '0'), '--task-blocks: must be in [1, 65536], got 0'),
    (('--workers', '2', '--scheduler', 'tcp://127.0.0.1:8786'),
     '--workers: not with --scheduler (the cluster at --scheduler has its own workers)'),
    (('--block', '1024', '--seed', '-1'), '--seed: must be >= 0 with the block engine, got -1'),
])
def test_cli_errors_name_the_option_and_the_program(capsys, argv, message):
    try:
        rc = main(['budget', 'montecarlo', *argv])
    except SystemExit as e:                  # argparse's own type errors
        rc = e.code
    assert rc == 2
    assert capsys.readouterr().err.splitlines()[-1] == f'insar-metrology budget montecarlo: error: {message}'
