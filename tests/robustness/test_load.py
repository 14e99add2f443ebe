"""
Issue #7, load (cases 15-16): ten times the nominal rate on every sensor topic from a separate
publisher process, and a soak of one simulated hour of the whole graph with memory, threads and
file descriptors measured.  Durations: ``ROBUSTNESS_LOAD_S`` (default 10 s of wall time at 10x, to keep
the suite under 4 minutes; the issue asks 60 s: ``ROBUSTNESS_LOAD_S=60``), ``ROBUSTNESS_SOAK_S`` (default
3600 s simulated).
"""

from __future__ import annotations

import gc
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from robust_harness import PAPER_A, REPO

pytestmark = [pytest.mark.ros, pytest.mark.slow]

LOAD_S = float(os.environ.get('ROBUSTNESS_LOAD_S', '10'))
SOAK_S = float(os.environ.get('ROBUSTNESS_SOAK_S', '3600'))
_PAGE = os.sysconf('SC_PAGE_SIZE')


def rss_mb() -> float:
    with open('/proc/self/statm') as f:
        return int(f.read().split()[1]) * _PAGE / 2**20


def handles() -> dict:
    return {'threads': threading.active_count(), 'tasks': len(os.listdir('/proc/self/task')),
            'fds': len(os.listdir('/proc/self/fd'))}


# A lean publisher: every sensor topic at rate_hz (stamped with the wall clock), for duration_s;
# prints the number of messages it published per topic.  Its values move by 1 nm a message: the
# same value over and over is a frozen sensor, excluded (filter.fault_frozen_*), not load.
_PUBLISHER = r'''
import sys, time
import rclpy
from geometry_msgs.msg import PointStamped
from rclpy.executors import SingleThreadedExecutor
from insar_metrology.core.config import load_scenario
from insar_metrology.nodes.common import LED_TOPICS, TOPICS, sensor_qos
rate, duration = float(sys.argv[1]), float(sys.argv[2])
cfg = load_scenario(sys.argv[3])
rclpy.init()
node = rclpy.create_node('babbler')
pubs = [(node.create_publisher(PointStamped, t, sensor_qos(cfg, 'camera')), 'att') for t in LED_TOPICS]
pubs.append((node.create_publisher(PointStamped, TOPICS['laser'], sensor_qos(cfg, 'laser')), 'edm'))
while min(p.get_subscription_count() for p, _ in pubs) < 1:
    time.sleep(0.01)
msg = PointStamped()
f = cfg.camera.focal_length_m
count = 0
t_end = time.monotonic() + duration
next_t = time.monotonic()
clock = node.get_clock()
while time.monotonic() < t_end:
    now = clock.now().nanoseconds
    msg.header.stamp.sec, msg.header.stamp.nanosec = now // 10**9, now % 10**9
    for p, frame in pubs:
        msg.header.frame_id = frame
        eps = 1e-9 * (count % 1000)      # (never the same value twice in a row: a frozen sensor is a fault)
        msg.point.x, msg.point.y, msg.point.z = (eps, -f, 0.0) if frame == 'att' else (0.15 + eps, 59.5, -0.1)
        p.publish(msg)
    count += 1
    next_t += 1.0 / rate
    time.sleep(max(0.0, next_t - time.monotonic()))
print(count, flush=True)
node.destroy_node()
rclpy.shutdown()
'''


# ------------------------------------------------------------------------------ case 15
def test_ten_times_the_rate_on_every_topic_is_bounded_and_counted(rig, tmp_path):
    """
    Case 15: 200 Hz on each of the four sensor topics (10 x 20 Hz) for ``LOAD_S`` s of wall
    time into a real-time estimator: the rate guard drops what comes faster than 2x the nominal
    rate (counted as overruns), the assembler holds at most ``graph.max_pending_stamps`` stamps,
    DDS queues are keep-last ``graph.qos_depth``, memory stays flat, nothing escapes spin().
    """
    r = rig(sim_time=False)
    cfg = r.cfg
    rate = 10 * cfg.camera.rate_hz
    env = {**os.environ, 'PYTHONPATH': str(REPO / 'src')}
    proc = subprocess.Popen([sys.executable, '-c', _PUBLISHER, str(rate), str(LOAD_S), str(PAPER_A)],
                            env=env, stdout=subprocess.PIPE, stderr=open(tmp_path / 'babbler.stderr', 'wb'),
                            text=True)
    try:
        rss, pending_max = [], 0
        t0 = time.monotonic()
        next_sample = t0
        while proc.poll() is None and time.monotonic() - t0 < LOAD_S + 30:
            r.executor.spin_once(timeout_sec=0.01)
            pending_max = max(pending_max, len(r.est.engine.assembler.pending))
            if time.monotonic() >= next_sample:
                rss.append((time.monotonic() - t0, rss_mb()))
                next_sample += 1.0
        r.spin_for(1.0)                                    # drain
        published = int(proc.communicate(timeout=30)[0].split()[-1])
    finally:
        if proc.poll() is None:
            proc.kill()
    v = r.values()
    received = dict(r.est.received)
    fused = r.est.est.updates['camera'] + r.est.est.rejections['camera']   # camera updates tried
    lost = {'camera': 3 * published - received['camera'], 'laser': published - received['laser']}
    # every received message is accounted for: fused in a set, invalid, or an overrun
    assert v['callback_errors'] == 0 and v['safe_entries'] == 0
    assert published >= 0.8 * rate * LOAD_S, published
    assert received['laser'] >= 0.9 * published, (received, published)
    # the rate guard: at most 2x the nominal rate is fused, the rest counted
    nominal = cfg.laser.rate_hz * LOAD_S
    assert fused <= 2.2 * nominal, (fused, nominal)
    assert v['overruns_laser'] >= 0.7 * received['laser'] and v['overruns_camera'] >= 0.7 * received['camera']
    # bounded queues: the assembler's pending stamps, and memory
    assert pending_max <= cfg.graph.max_pending_stamps
    half = [m for t, m in rss if t >= 0.5 * LOAD_S]
    assert max(half) - min(half) < 10.0, rss
    # and the node is still up: it fuses the next good data
    assert r.est.published > 0 and r.all_finite()
    print(f'\n[case 15] {LOAD_S:.0f} s at {rate:.0f} Hz x 4 topics: published {published} per topic, '
          f'received {received}, lost in DDS {lost}, overruns camera {v["overruns_camera"]} laser '
          f'{v["overruns_laser"]}, invalid {v["invalid_camera"]}/{v["invalid_laser"]}, camera updates '
          f'tried {fused} ({fused / LOAD_S:.1f} Hz), pending max {pending_max}, RSS {rss[0][1]:.1f} -> '
          f'{rss[-1][1]:.1f} MB')


# ------------------------------------------------------------------------------ case 16
def _soak(seconds: float):
    """The whole graph (as run_graph builds it) for ``seconds`` of sim time, RSS sampled."""
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.parameter import Parameter

    from insar_metrology.nodes.camera import CameraNode
    from insar_metrology.nodes.estimator import EstimatorNode
    from insar_metrology.nodes.laser_rangefinder import LaserRangefinderNode
    from insar_metrology.nodes.mast_dynamics import MastDynamicsNode

    ctx = rclpy.Context()
    rclpy.init(args=['--ros-args', '--params-file', str(PAPER_A), '-p', f'simulation.duration_s:={seconds}',
                     '-p', 'graph.max_inflight_steps:=2'],
               context=ctx, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    ex = EventsExecutor(context=ctx)
    nodes = []
    samples = []
    try:
        mast = MastDynamicsNode(context=ctx)
        sim = [Parameter('use_sim_time', Parameter.Type.BOOL, True)]
        nodes = [mast, CameraNode(context=ctx), LaserRangefinderNode(context=ctx),
                 EstimatorNode(context=ctx, parameter_overrides=sim)]
        est = nodes[3]
        for n in nodes:
            ex.add_node(n)
        t0 = time.monotonic()
        next_sample = 0
        last_ns = mast.steps * mast.dt_ns
        while ctx.ok() and not (mast.done and est.last_fused_ns >= last_ns):
            ex.spin_once(timeout_sec=0.05)
            if mast.k >= next_sample:
                samples.append((mast.k * mast.dt_ns * 1e-9, rss_mb(), time.monotonic() - t0))
                next_sample += 2000
            if time.monotonic() - t0 > seconds / 10:           # >= 10x real time or fail
                raise TimeoutError(f'soak too slow: step {mast.k}/{mast.steps}')
        samples.append((mast.k * mast.dt_ns * 1e-9, rss_mb(), time.monotonic() - t0))
        return samples, est.diagnostics_values(), mast.k
    finally:
        for n in nodes:
            n.destroy_node()
        ex.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown(context=ctx)


def test_one_hour_soak_memory_is_flat():
    """Case 16: one simulated hour (72000 steps) of the whole graph: RSS sampled every 100 s of sim time."""
    samples, diag, steps = _soak(SOAK_S)
    t = np.array([s[0] for s in samples])
    m = np.array([s[1] for s in samples])
    after = t >= 0.25 * t[-1]                  # after the allocator's warm-up
    slope = np.polyfit(t[after], m[after], 1)[0] * 3600.0       # MB per simulated hour
    growth = m[after].max() - m[after].min()
    wall = samples[-1][2]
    print(f'\n[case 16] {steps} steps ({t[-1]:.0f} s sim) in {wall:.0f} s wall (x{t[-1] / wall:.0f}); RSS '
          f'{m[0]:.1f} -> {m[-1]:.1f} MB, after 25 %: growth {growth:.2f} MB, slope {slope:.2f} MB/h; '
          f'state {diag["state"]}, published {diag["published"]}')
    assert steps == int(round(SOAK_S / 0.05))
    assert diag['callback_errors'] == 0 and diag['safe_entries'] == 0
    assert int(diag['invalid_camera']) == 0 and int(diag['overruns_camera']) == 0
    # flat: a leak of 100 bytes per step would be 7 MB over the hour
    assert growth < 5.0 and abs(slope) < 4.0, (growth, slope, samples)


def test_repeated_graph_runs_leak_no_threads_or_handles():
    """Case 16: five create/shutdown cycles of run_graph in one process: threads, tasks, fds come back."""
    from insar_metrology.graph.launch import run_graph

    counts, rss = [], []
    for i in range(5):
        run = run_graph(str(PAPER_A), duration=3.0, timeout_s=60.0, extra_args=['-p', 'simulation.settle_s:=1.0'])
        assert run.counts['baseline'] == 60 and not run.interrupted
        del run
        gc.collect()
        time.sleep(0.2)
        counts.append(handles())
        rss.append(rss_mb())
    print(f'\n[case 16] after each of 5 run_graph cycles: {counts}; RSS {[round(x, 1) for x in rss]} MB')
    first, last = counts[0], counts[-1]
    assert last['threads'] <= first['threads'], counts
    assert last['tasks'] <= first['tasks'], counts
    assert last['fds'] <= first['fds'], counts
    assert rss[-1] - rss[0] < 15.0, rss


def test_a_standalone_estimator_keeps_no_history(monkeypatch):
    """
    Case 16: ``main()`` (``ros2 run``) builds the same node as ``run_graph``: no history at all
    (none of the old in-process histories exists; its only batch, the fused sets since the last
    diagnostics message, is empty at the start and bounded by ``FUSED_SETS_MAX``).  That the
    containers stay bounded over a run: tests/graph/test_monitor.py.
    """
    import rclpy

    import insar_metrology.nodes.estimator as mod

    made = []

    def fake_run_node(make_node, name, argv):
        ctx = rclpy.Context()
        rclpy.init(context=ctx, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        try:
            from rclpy.node import Node
            original = Node.__init__

            def with_context(self, *args, **kwargs):
                kwargs.setdefault('context', ctx)
                original(self, *args, **kwargs)

            monkeypatch.setattr(Node, '__init__', with_context)
            node = make_node()
            made.append({'name': name, 'histories': [k for k in ('output_history', 'nis_history', 'coast_history',
                                                                 'latencies_ns', 'processing_ns', 'history')
                                                     if hasattr(node, k)],
                         'fused_sets': list(node.fused_sets)})
            node.destroy_node()
        finally:
            rclpy.try_shutdown(context=ctx)
        return 0

    monkeypatch.setattr(mod, 'run_node', fake_run_node)
    assert mod.main([]) == 0
    assert made == [{'name': 'estimator', 'histories': [], 'fused_sets': []}]
    assert mod.FUSED_SETS_MAX == 256
