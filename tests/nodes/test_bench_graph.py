"""``insar-metrology bench graph`` runs to the end with tiny durations (a smoke test: no timing is asserted)."""

from __future__ import annotations

import argparse
import json

from insar_metrology.bench.graph import add_bench_graph


def test_bench_graph_reports_every_figure(ros, capfd):      # fd capture: faulthandler needs a fileno
    p = argparse.ArgumentParser()
    add_bench_graph(p.add_subparsers(dest='command', required=True))
    args = p.parse_args(['graph', '--duration', '3', '--latency-duration', '2', '--rates', '20,200',
                         '--rate-duration', '1', '--json'])
    assert args.func(args) == 0
    res = json.loads(capfd.readouterr().out)
    assert [r['executor'] for r in res['rtf']] == ['events', 'single']
    for r in res['rtf']:
        assert abs(r['sim_s'] - 3.0) < 1e-9 and r['real_time_factor'] > 0 and r['drops'] == 0
    lat = res['latency']
    assert lat['estimates'] >= 30 and 0 < lat['p50_ms'] <= lat['p99_ms'] <= lat['max_ms']
    assert [r['rate_hz'] for r in res['rates']] == [20.0, 200.0]
    for r in res['rates']:                  # 1 s at the rate: every set sent is received and fused
        assert r['sets_sent'] == round(r['rate_hz']) and r['fused'] == r['sets_sent'], r
        assert r['drops'] == 0 and r['invalid'] == 0 and r['held'], r
    assert res['highest_rate_held_hz'] == 200.0
