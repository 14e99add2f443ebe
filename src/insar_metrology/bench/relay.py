"""
The reference of ``bench graph``'s latency: a bare rclpy relay chain with the graph's hops,
message types, QoS, rate, executor and process layout, and no computation (issue #13, item 7).

Hops (as in :func:`insar_metrology.graph.launch.run_graph` in real time):

- ``truth``: a wall timer at ``simulation.dt_s`` publishes a ``PoseStamped`` (reliable QoS),
  stamped with the instant the timer was due, like ``mast_dynamics`` (a late call counts in the
  latency; periods the timer misses are skipped and counted);
- ``camera``: on each pose, three ``PointStamped`` on the LED topics; ``laser``: one
  ``PointStamped`` (the sensor QoS, with the real-time deadline), at the sensors' decimation;
- ``estimator``: takes the parts of a step and, on the last one, publishes a
  ``PoseWithCovarianceStamped`` with the step's stamp;
- ``monitor``: subscribes to it (the end of the chain) and ends the run on a 5 ms steady timer.

Every node subscribes with ``raw=True`` and publishes ``bytes`` (:mod:`insar_metrology.nodes.cdr`),
all in one process, one executor (:func:`~insar_metrology.graph.launch.default_executor` for
real time).  The step index rides in the first value of each message, so that no node computes
anything.  Measured like the graph's estimator, on the wall clock: stamp -> the estimator hop's
publication (``latencies_ns``), the estimator hop's own share (callback start -> publication,
``processing_ns``), and stamp -> receipt at the end (``receipt_ns``).  The topics are the
contract's under a private namespace (:data:`NAMESPACE`).
"""

from __future__ import annotations

import collections
import gc
import time
from dataclasses import dataclass, field

import numpy as np
import rclpy
from geometry_msgs.msg import PointStamped, PoseStamped, PoseWithCovarianceStamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.task import Future

from insar_metrology.core.config import load_scenario, sensor_decimation
from insar_metrology.core.configtools import replace_path
from insar_metrology.nodes.cdr import POINT_STAMPED, POSE_STAMPED, POSE_WITH_COVARIANCE_STAMPED
from insar_metrology.nodes.common import LED_TOPICS, TOPICS, reliable_qos, sensor_qos
from insar_metrology.nodes.convert import FRAME_ATT, FRAME_EDM, FRAME_ICS

__all__ = ['NAMESPACE', 'ChainRun', 'run_chain', 'chain_latency']

#: The chain's namespace: its topics are ``/bench_chain/<contract name>``.
NAMESPACE = 'bench_chain'
_POSE = (0.0, 60.0, 0.0, 0.0, 0.0, 0.0, 1.0)       # values after the step index (unused)
_COV = (0.0,) * 36


@dataclass
class ChainRun:
    """What a run of the chain counted and measured (latencies on the wall clock [ns])."""

    steps: int = 0                                   # steps scheduled (duration / dt)
    published: dict = field(default_factory=dict)    # hop -> messages published
    received: dict = field(default_factory=dict)     # hop's input -> messages received
    latencies_ns: list = field(default_factory=list)   # stamp -> estimator hop's publication
    processing_ns: list = field(default_factory=list)  # estimator hop: callback start -> publication
    receipt_ns: list = field(default_factory=list)     # stamp -> receipt at the end of the chain
    incomplete: int = 0                              # steps whose parts did not all arrive
    skipped: int = 0                                 # periods missed by late timer calls
    wall_s: float = 0.0

    @property
    def drops(self) -> dict:
        """Per hop: messages published minus received."""
        p, r = self.published, self.received
        return {'truth->camera': p['truth'] - r['camera'], 'truth->laser': p['truth'] - r['laser'],
                'camera->estimator': p['camera'] - r['estimator_camera'],
                'laser->estimator': p['laser'] - r['estimator_laser'],
                'estimator->monitor': p['estimator'] - r['monitor']}


class _Truth(Node):
    """The timer publisher (``mast_dynamics``'s schedule, no truth computed)."""

    def __init__(self, cfg, steps: int, **kwargs) -> None:
        super().__init__('truth', namespace=NAMESPACE, **kwargs)
        self.dt_ns = int(round(cfg.simulation.dt_s * 1e9))
        self.steps, self.k, self.published, self.skipped = steps, 0, 0, 0
        self.last_ns: int | None = None
        self.done = False
        self.pub = self.create_publisher(PoseStamped, TOPICS['truth_pose'], reliable_qos(cfg.graph.qos_depth))
        self.timer = None

    def start(self) -> None:
        self.timer = self.create_timer(self.dt_ns * 1e-9, self._tick)

    def _tick(self) -> None:
        now = self.get_clock().now().nanoseconds
        until = self.timer.time_until_next_call()
        t_ns = now if until is None else min(now + until - self.dt_ns, now)   # when it was due
        if self.last_ns is None:
            self.last_ns = t_ns - self.dt_ns
        n = int(round((t_ns - self.last_ns) / self.dt_ns))
        if n <= 0 or self.done:
            return
        if self.k + n > self.steps:
            self.done = True
            return
        self.last_ns += n * self.dt_ns
        self.k += n
        self.skipped += n - 1
        self.pub.publish(POSE_STAMPED.encode(self.last_ns, FRAME_ICS, (float(self.k),) + _POSE[1:]))
        self.published += 1


class _Sensor(Node):
    """A sensor hop: each due pose -> ``len(topics)`` ``PointStamped`` with its stamp."""

    def __init__(self, cfg, sensor: str, topics: tuple[str, ...], frame: str, **kwargs) -> None:
        super().__init__(sensor, namespace=NAMESPACE, **kwargs)
        self.every = sensor_decimation(cfg)[sensor]
        self.frame, self.received, self.published = frame, 0, 0
        qos = sensor_qos(cfg, sensor)
        self.pubs = [self.create_publisher(PointStamped, t, qos) for t in topics]
        self.create_subscription(PoseStamped, TOPICS['truth_pose'], self._on_pose,
                                 reliable_qos(cfg.graph.qos_depth), raw=True)

    def _on_pose(self, data: bytes) -> None:
        t_ns, _, values = POSE_STAMPED.decode(data)
        self.received += 1
        if int(values[0]) % self.every:
            return
        for pub in self.pubs:
            pub.publish(POINT_STAMPED.encode(t_ns, self.frame, (values[0], 0.0, 0.0)))
            self.published += 1


class _Estimator(Node):
    """The estimator hop: publishes a ``PoseWithCovarianceStamped`` when a step's parts are in."""

    def __init__(self, cfg, **kwargs) -> None:
        super().__init__('estimator', namespace=NAMESPACE, **kwargs)
        every = sensor_decimation(cfg)
        self.expected = lambda k: len(LED_TOPICS) * (k % every['camera'] == 0) + (k % every['laser'] == 0)
        self.pending: dict[int, int] = collections.defaultdict(int)
        self.received = collections.Counter()
        self.published, self.last_ns = 0, -1
        self.latencies_ns, self.processing_ns = [], []
        for topic, sensor in [(t, 'camera') for t in LED_TOPICS] + [(TOPICS['laser'], 'laser')]:
            self.create_subscription(PointStamped, topic, lambda data, s=sensor: self._on_part(data, s),
                                     sensor_qos(cfg, sensor), raw=True)   # no status events taken, as the estimator
        self.pub = self.create_publisher(PoseWithCovarianceStamped, TOPICS['baseline'],
                                         reliable_qos(cfg.graph.qos_depth))

    def _on_part(self, data: bytes, sensor: str) -> None:
        now = self.get_clock().now().nanoseconds        # the callback's start (the estimator's too)
        t_ns, _, values = POINT_STAMPED.decode(data)
        self.received[sensor] += 1
        k = int(values[0])
        self.pending[k] += 1
        if self.pending[k] < self.expected(k):
            return
        del self.pending[k]
        self.pub.publish(POSE_WITH_COVARIANCE_STAMPED.encode(t_ns, FRAME_ICS, (values[0],) + _POSE[1:] + _COV))
        published_ns = time.time_ns()
        self.latencies_ns.append(published_ns - t_ns)
        self.processing_ns.append(published_ns - now)
        self.published += 1
        self.last_ns = max(self.last_ns, t_ns)


def _nodes(cfg, steps: int, context) -> tuple:
    truth = _Truth(cfg, steps, context=context)
    camera = _Sensor(cfg, 'camera', LED_TOPICS, FRAME_ATT, context=context)
    laser = _Sensor(cfg, 'laser', (TOPICS['laser'],), FRAME_EDM, context=context)
    estimator = _Estimator(cfg, context=context)
    monitor = Node('monitor', namespace=NAMESPACE, context=context)
    return truth, camera, laser, estimator, monitor


def _wait_matched(executor, nodes: tuple, timeout_s: float) -> None:
    """Spin until every publisher of the chain sees its subscribers (nothing is lost to discovery)."""
    truth, camera, laser, estimator, _ = nodes
    pubs = [truth.pub] + camera.pubs + laser.pubs + [estimator.pub]
    want = [2] + [1] * (len(camera.pubs) + len(laser.pubs) + 1)
    deadline = time.monotonic() + timeout_s
    while any(p.get_subscription_count() < w for p, w in zip(pubs, want)):
        if time.monotonic() > deadline:
            raise TimeoutError(f'bench chain: the publishers of {NAMESPACE} did not match their '
                               f'subscribers within {timeout_s} s')
        executor.spin_once(timeout_sec=0.01)


def _collect(run: ChainRun, nodes: tuple, received: list) -> None:
    """Copy the nodes' counts and measurements into ``run``."""
    truth, camera, laser, estimator, _ = nodes
    run.published = {'truth': truth.published, 'camera': camera.published, 'laser': laser.published,
                     'estimator': estimator.published}
    run.received = {'camera': camera.received, 'laser': laser.received, 'monitor': len(received),
                    'estimator_camera': estimator.received['camera'],
                    'estimator_laser': estimator.received['laser']}
    run.latencies_ns, run.processing_ns = list(estimator.latencies_ns), list(estimator.processing_ns)
    run.receipt_ns, run.incomplete, run.skipped = list(received), len(estimator.pending), truth.skipped


def run_chain(config: str, duration: float, *, executor_kind: str | None = None,
              timeout_s: float = 120.0) -> ChainRun:
    """
    Run the chain for ``duration`` [s] of wall time at ``config``'s rate and QoS (real-time
    clock), in this process; see the module docstring.  Raises TimeoutError if discovery or the
    run takes longer than ``timeout_s``.
    """
    from insar_metrology.graph.launch import default_executor, make_executor

    cfg = replace_path(load_scenario(config), 'graph.clock', 'realtime')
    steps = int(round(duration / cfg.simulation.dt_s))
    context = rclpy.Context()
    rclpy.init(context=context, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    executor = make_executor(executor_kind or default_executor(realtime=True), context)
    nodes, run = (), ChainRun(steps=steps)
    try:
        nodes = _nodes(cfg, steps, context)
        truth, camera, laser, estimator, monitor = nodes
        received = []
        monitor.create_subscription(PoseWithCovarianceStamped, TOPICS['baseline'],
                                    lambda data: received.append(time.time_ns() - POSE_WITH_COVARIANCE_STAMPED
                                                                 .decode(data)[0]),
                                    reliable_qos(cfg.graph.qos_depth), raw=True)
        for n in nodes:
            executor.add_node(n)
        _wait_matched(executor, nodes, timeout_s)
        gc.collect()
        gc.freeze()                                  # as run_graph: out of the collector's scans
        finished, t_wall = Future(), time.perf_counter()
        grace: list[float] = []

        def check_done() -> None:                    # run_graph's 5 ms monitor timer
            now = time.perf_counter()
            if finished.done() or not truth.done:
                if now - t_wall > timeout_s and not finished.done():
                    finished.set_result('timeout')
                return
            if not grace:
                grace.append(now)                    # when the last step was published
            if estimator.last_ns >= truth.last_ns or now - grace[0] > 1.0:   # lost parts: give up
                finished.set_result('done')

        monitor.create_timer(0.005, check_done, clock=Clock(clock_type=ClockType.STEADY_TIME))
        truth.start()
        while context.ok() and not finished.done():
            executor.spin_until_future_complete(finished, timeout_sec=0.1)
        if finished.result() == 'timeout':
            raise TimeoutError(f'bench chain did not finish within {timeout_s} s (step {truth.k}/{steps})')
        t_end = time.perf_counter() + 0.3            # let the last estimate reach the monitor
        while time.perf_counter() < t_end and len(received) < estimator.published:
            executor.spin_once(timeout_sec=0.02)
        run.wall_s = time.perf_counter() - t_wall
        _collect(run, nodes, received)
    finally:
        for n in nodes:
            n.destroy_node()
        executor.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown(context=context)
    return run


def chain_latency(config: str, duration: float) -> dict:
    """
    :func:`run_chain`'s figures with the keys of ``bench graph``'s graph latency [ms]: p50, p99,
    max and p99 after the first second of stamp -> estimate, the estimator hop's own share,
    stamp -> receipt at the end, counts and drops.
    """
    run = run_chain(config, duration)
    if not run.latencies_ns:
        raise RuntimeError(f'bench chain: no step completed in {duration} s ({run.published}, {run.drops})')
    lat, proc = np.array(run.latencies_ns) * 1e-6, np.array(run.processing_ns) * 1e-6
    rec = np.array(run.receipt_ns) * 1e-6
    cfg = load_scenario(config)
    per_s = int(round(1.0 / (cfg.simulation.dt_s * min(sensor_decimation(cfg).values()))))
    steady = lat[per_s:] if lat.size > per_s else lat
    return {'estimates': int(lat.size), 'steps': run.steps, 'p50_ms': float(np.percentile(lat, 50)),
            'p99_ms': float(np.percentile(lat, 99)), 'max_ms': float(lat.max()),
            'p99_steady_ms': float(np.percentile(steady, 99)),
            'processing_p50_ms': float(np.percentile(proc, 50)),
            'processing_p99_ms': float(np.percentile(proc, 99)),
            'receipt_p50_ms': float(np.percentile(rec, 50)) if rec.size else float('nan'),
            'receipt_p99_ms': float(np.percentile(rec, 99)) if rec.size else float('nan'),
            'drops': sum(run.drops.values()), 'incomplete': run.incomplete, 'skipped': run.skipped}
