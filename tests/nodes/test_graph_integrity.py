"""
Graph integrity over real DDS (issue #14 item 2): the real nodes, unpinned (as separate
``ros2 run`` processes lock on) unless said otherwise, against

- an injector on ``camera/led1`` that republishes every real marker 1 mm off on the focal plane
  with the real, current stamp: flagged ``DEGRADED`` with the injector named, and the real
  camera's parts all still fused (fused camera sets and position error against a clean run of
  the same seed);
- a second publisher on ``baseline`` stamping far ahead: reported, and ignored by the
  accelerated flow control;
- two ``insar-metrology run`` graphs on one domain: both exit non-zero and name the clash, and
  their figures are their own (no negative drop counts).
"""

from __future__ import annotations

import collections
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('rclpy')

REPO = Path(__file__).resolve().parents[2]
PAPER_A = REPO / 'config' / 'paper_a.yaml'
DURATION_S = 20.0
OFFSET_M = 1e-3                 # the injector's offset on the focal plane
LEAD_NS = 10_000_000            # its stamps: 10 ms before the real ones


def _graph_run(extra_nodes=None, *, pin: bool = False):
    """One accelerated run of paper_a (seed 14) with ``extra_nodes(graph)`` added; (run, graph values)."""
    from insar_metrology.graph.launch import Graph, run_config

    cfg = run_config(str(PAPER_A), seed=14, duration=DURATION_S, params={'simulation.settle_s': 5.0})
    with Graph(cfg, executor_kind='single', pin=pin) as g:
        added = extra_nodes(g) if extra_nodes is not None else []
        for n in added:
            g.nodes.append(n)
            g.executor.add_node(n)
        run = g.run(timeout_s=300.0)
        est, mast = g.estimator, g.mast
        out = {'camera_updates': est.est.updates['camera'], 'published': est.published, 'steps': mast.steps,
               'values': est.diagnostics_values(), 'states': est.state,
               'mast_received': mast.received_estimates, 'mast_uncaused': mast.uncaused_estimates,
               'mast_foreign': mast.integrity.monitor.foreign(), 'estimate_stamp_ns': mast.estimate_stamp_ns,
               'last_stamp_ns': mast.last_stamp_ns, 'extra': [getattr(n, 'sent', 0) for n in added]}
    return run, out


def _position_rms_m(run) -> float:
    settle = min(run.truth) + int(run.cfg.simulation.settle_s * 1e9)
    err = [run.estimates[t][0] - run.truth[t][0] for t in sorted(run.estimates)
           if t in run.truth and t >= settle]
    return float(np.sqrt(np.mean(np.sum(np.square(err), axis=1))))


def _injector(graph):
    """
    ``injector``: at every truth step (its clock), a point on ``camera/led1`` stamped 10 ms before
    the step (a valid, current stamp, after the last fused one) with the real marker's last value
    1 mm off on the focal plane: unprotected, it comes first and the real part 10 ms later is
    dropped by the rate guard as an overrun, while the gate rejects the injected one.
    """
    from geometry_msgs.msg import PointStamped, PoseStamped
    from rclpy.node import Node

    from insar_metrology.nodes.common import LED_TOPICS, TOPICS, reliable_qos, sensor_qos
    from insar_metrology.nodes.convert import FRAME_ATT, cdr_to_point, cdr_to_pose, point_cdr

    node = Node('injector', context=graph.context, parameter_overrides=[])
    pub = node.create_publisher(PointStamped, LED_TOPICS[0], sensor_qos(graph.cfg, 'camera'))
    node.sent, node.real, mine = 0, None, collections.deque(maxlen=16)

    def on_marker(data: bytes) -> None:
        t_ns, p = cdr_to_point(data, FRAME_ATT, 'led1')
        if t_ns not in mine:                     # the real camera's (it hears itself too)
            node.real = p

    def on_truth(data: bytes) -> None:
        t_ns, _, _ = cdr_to_pose(data, 'truth')
        if node.real is not None:
            p = node.real
            mine.append(t_ns - LEAD_NS)
            pub.publish(point_cdr((p[0] + OFFSET_M, p[1], p[2]), t_ns - LEAD_NS, FRAME_ATT))
            node.sent += 1

    node.create_subscription(PointStamped, LED_TOPICS[0], on_marker, 1000, raw=True)
    node.create_subscription(PoseStamped, TOPICS['truth_pose'], on_truth, reliable_qos(1000), raw=True)
    return [node]


def test_an_injector_on_a_marker_topic_is_flagged_and_the_real_camera_is_still_fused():
    clean, c = _graph_run()
    attacked, a = _graph_run(_injector)
    sent = a['extra'][0]
    assert 0.9 * a['steps'] <= sent <= a['steps'], sent    # at work all along, once per real marker
    # the real camera's parts are all fused, the estimate rate is not doubled
    assert a['camera_updates'] >= c['camera_updates'] - 3, (a['camera_updates'], c['camera_updates'])
    assert a['published'] <= 1.02 * a['steps'] and a['published'] >= 0.98 * c['published']
    # the position error is the clean run's (same seed), not tripled
    rms_c, rms_a = _position_rms_m(clean), _position_rms_m(attacked)
    assert rms_a <= 1.1 * rms_c + 2e-5, (rms_a, rms_c)
    # flagged, with the injector named, and its samples counted, not fused
    v = a['values']
    assert v['foreign_camera'] >= 0.9 * sent and v['overruns_camera'] == 0 and v['invalid_camera'] == 0
    assert '/injector' in v['integrity'] and v['publishers_camera'] == 2
    assert a['states'] == 'DEGRADED'
    assert any('/injector' in r for r in attacked.integrity)
    assert attacked.diagnostics.get('state') == 'DEGRADED'
    assert all(d >= 0 for d in attacked.drops.values()), attacked.drops
    print(f'\n[integrity] injector on led1 ({sent} samples, 1 mm off): camera sets fused {a["camera_updates"]} '
          f'(clean {c["camera_updates"]}), estimates {a["published"]} (clean {c["published"]}), position '
          f'RMS {rms_a * 1e3:.4f} mm (clean {rms_c * 1e3:.4f} mm), foreign {v["foreign_camera"]}, '
          f'state {a["states"]}')


def _rogue_baseline(graph):
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from rclpy.node import Node

    from insar_metrology.nodes.common import TOPICS, reliable_qos
    from insar_metrology.nodes.convert import time_msg

    node = Node('rogue', context=graph.context, parameter_overrides=[])
    pub = node.create_publisher(PoseWithCovarianceStamped, TOPICS['baseline'], reliable_qos(1000))
    node.sent = 0
    msg = PoseWithCovarianceStamped()
    msg.header.frame_id = 'ics'

    def on_truth(data: bytes) -> None:      # one far-future "estimate" per truth step
        msg.header.stamp = time_msg(10**15 + node.sent)
        pub.publish(msg)
        node.sent += 1

    node.create_subscription(PoseStamped, TOPICS['truth_pose'], on_truth, reliable_qos(1000), raw=True)
    return [node]


def test_a_second_publisher_on_baseline_is_reported_and_flow_control_ignores_it():
    run, r = _graph_run(_rogue_baseline)
    assert r['extra'][0] >= 0.9 * r['steps']
    v = r['values']
    assert v['other_publishers_baseline'] >= 1 and '/rogue' in v['integrity']
    assert any('/rogue' in f and 'baseline' in f for f in run.integrity), run.integrity
    # the mast heard its own estimator only: never an estimate it did not cause
    assert r['mast_foreign'] >= 0.9 * r['extra'][0]
    assert r['estimate_stamp_ns'] <= r['last_stamp_ns']
    assert 0.98 * r['published'] <= r['mast_received'] <= r['published']
    assert r['published'] >= 0.98 * r['steps']
    assert all(d >= 0 for d in run.drops.values()), run.drops


def test_two_run_graphs_on_one_domain_both_fail_and_name_the_clash():
    env = dict(os.environ, PYTHONPATH=str(REPO / 'src'))
    cmd = [sys.executable, '-m', 'insar_metrology.cli', 'run', '--config', str(PAPER_A), '--duration', '120',
           '--json']
    procs = [subprocess.Popen(cmd + ['--seed', str(seed)], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for seed in (1, 2)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 4, (p.returncode, err[-2000:])
        assert 'graph integrity' in err
        m = json.loads(out)
        findings = '\n'.join(m['integrity'])
        assert 'other node(s) named /estimator' in findings, findings
        assert 'estimator: /baseline: 1 other publisher(s)' in findings, findings
        assert 'run_monitor: baseline' in findings
        # the run's own figures: not mixed with the other graph's
        assert all(v >= 0 for v in m['drops'].values()), m['drops']
        assert m['messages']['baseline'] <= 2400 + 5, m['messages']     # 120 s at 20 Hz: its own only
        assert m['length_rmse_mm'] < 2.0, m['length_rmse_mm']
        print(f"\n[integrity] two graphs: exit {p.returncode}, {len(m['integrity'])} findings, length RMSE "
              f"{m['length_rmse_mm']:.3f} mm, final_state {m['final_state']}")
