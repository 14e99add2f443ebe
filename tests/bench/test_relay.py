"""
The bare relay chain of ``bench graph`` (bench/relay.py) on real DDS: counts and events only, no
timing is asserted (the chain's latency is a benchmark figure, reported as a ratio).
"""

from __future__ import annotations

import argparse
import json
import math
import textwrap

from insar_metrology.bench.graph import add_bench_graph
from insar_metrology.bench.relay import run_chain


def _check_latencies(run) -> None:
    """Per completed step: 0 < estimator hop's share < stamp -> publication < stamp -> receipt."""
    assert len(run.latencies_ns) == len(run.processing_ns) == run.published['estimator']
    assert len(run.receipt_ns) == run.received['monitor']
    for lat, proc, rec in zip(run.latencies_ns, run.processing_ns, run.receipt_ns):
        assert 0 < proc < lat < rec, (proc, lat, rec)


def test_every_step_reaches_the_end_of_the_chain(ros):
    run = run_chain(str(ros.paper_a), 2.0)
    assert run.steps == 40                            # 2 s at paper A's 20 Hz
    k = run.published['truth'] + run.skipped          # the last step published
    assert run.steps - 10 <= k <= run.steps and run.published['truth'] >= 0.8 * run.steps, run
    assert run.drops == dict.fromkeys(run.drops, 0), run.drops     # reliable, in process: none lost
    assert run.incomplete == 0
    assert run.published['camera'] == 3 * run.published['truth']   # three LED topics per pose
    assert run.published['laser'] == run.published['truth']
    assert run.published['estimator'] == run.received['monitor'] == run.published['truth']
    _check_latencies(run)


def test_the_chain_follows_the_sensor_decimation(ros, tmp_path):
    """Camera at 10 Hz, laser at 20 Hz: the estimator hop completes a step with or without LEDs."""
    cfg = tmp_path / 'decimated.yaml'
    cfg.write_text(textwrap.dedent('''
        /**:
          ros__parameters:
            name: decimated
            simulation: {dt_s: 0.05, duration_s: 100.0}
            camera: {rate_hz: 10.0}
            laser: {rate_hz: 20.0}
    '''))
    run = run_chain(str(cfg), 2.0)
    assert run.drops == dict.fromkeys(run.drops, 0) and run.incomplete == 0, run
    assert run.published['laser'] == run.published['estimator'] == run.published['truth']
    assert run.published['camera'] % 3 == 0
    k = run.published['truth'] + run.skipped
    assert abs(run.published['camera'] // 3 - k // 2) <= run.skipped, run     # even steps only
    _check_latencies(run)


def test_bench_graph_reports_the_ratio_to_the_chain(ros, capfd):   # fd capture: faulthandler needs a fileno
    p = argparse.ArgumentParser()
    add_bench_graph(p.add_subparsers(dest='command', required=True))
    args = p.parse_args(['graph', '--duration', '2', '--latency-duration', '2', '--rates', '20',
                         '--rate-duration', '1', '--json'])
    assert args.func(args) == 0
    res = json.loads(capfd.readouterr().out)
    chain, vs = res['chain'], res['vs_chain']
    assert chain['estimates'] >= 30 and chain['drops'] == 0
    assert 0 < chain['p50_ms'] <= chain['p99_ms'] <= chain['max_ms']
    for key in ('p50_ratio', 'p99_ratio', 'estimator_share_p99_ms'):
        assert math.isfinite(vs[key]) and vs[key] > 0, (key, vs)
    assert vs['p99_ratio'] == res['latency']['p99_ms'] / chain['p99_ms']
    assert vs['p99_ratio_goal_met'] == (vs['p99_ratio'] <= 1.3)
    assert vs['estimator_share_goal_met'] == (vs['estimator_share_p99_ms'] <= 1.0)
