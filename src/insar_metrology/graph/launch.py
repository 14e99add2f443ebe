"""
The whole node graph in one process, one executor (``insar-metrology run``, graph/cli.py).

The scenario file is loaded once (:func:`run_config`: the file, then the typed overrides) and
given to every node as typed rclpy parameters (:func:`scenario_parameters`, ``parameter_overrides``;
``ros2 run`` keeps its ``--ros-args --params-file``).  The four nodes (and the recorder with
``--bag``, the visualizer with ``--view``) spin in one executor (rclpy's EventsExecutor for both clocks:
:func:`default_executor`) with the run monitor
(:mod:`.monitor`), a subscriber that records what the graph publishes.  The run's
:class:`~insar_metrology.metrics.GraphRun` (truth, estimates, NIS, latencies) comes from those
messages; the nodes keep no history, only counters (the message counts and drops).
"""

from __future__ import annotations

import gc
import os
import threading
import time
from typing import TYPE_CHECKING, Any, Callable, Mapping

from insar_metrology.metrics import GraphRun

if TYPE_CHECKING:
    from rclpy.context import Context
    from rclpy.executors import Executor
    from rclpy.parameter import Parameter

    from insar_metrology.core.config import ScenarioConfig
    from insar_metrology.view.config import ViewConfig

__all__ = ['Graph', 'default_executor', 'make_executor', 'run_config', 'run_graph',
           'scenario_parameters', 'split_param_args']

_DRAIN_S = 2.0                 # [s, wall] at most, for the last messages to reach the monitor


def split_param_args(args: list[str] | None) -> tuple[dict[str, Any], list[str]]:
    """
    ``-p KEY:=VALUE`` / ``--param KEY:=VALUE`` pairs of ROS arguments -> ``({KEY: value}, the other
    arguments)``; the value is read as YAML (as rcl reads it).  ``--ros-args`` is dropped.
    """
    from insar_metrology.core.configtools import parse_yaml

    params, rest = {}, []
    it = iter(args or ())
    for arg in it:
        if arg in ('-p', '--param'):
            item = next(it, '')
            key, sep, text = item.partition(':=')
            if not sep or not key:
                raise ValueError(f'{arg} {item!r}: expected KEY:=VALUE')
            params[key] = parse_yaml(text)
        elif arg != '--ros-args':
            rest.append(arg)
    return params, rest


def run_config(config: str, *, seed: int | None = None, duration: float | None = None,
               realtime: bool = False, max_inflight_steps: int | None = None,
               params: Mapping[str, Any] | None = None) -> ScenarioConfig:
    """
    The scenario of a run: ``config`` loaded once and validated, then ``seed``, ``duration``,
    the clock, ``params`` (dotted keys, typed values) and the flow-control window applied together
    and validated by the same rules as the file (errors name the file, or the overrides and the key).

    :param max_inflight_steps: accelerated flow control (``graph.max_inflight_steps``, unless
        ``params`` sets it); None: the largest window the estimator allows
        (:func:`~insar_metrology.core.config.allowed_inflight_steps`, 2 steps for paper_a and
        srtm), 0: off.  Real time: the file's value.
    """
    from insar_metrology.core.config import ScenarioConfig, allowed_inflight_steps, load_scenario
    from insar_metrology.core.configtools import ConfigError, from_mapping, to_mapping

    base = load_scenario(config)
    typed: dict[str, Any] = {'graph.clock': 'realtime' if realtime else 'accelerated'}
    if seed is not None:
        typed['simulation.seed'] = int(seed)
    if duration is not None:
        typed['simulation.duration_s'] = float(duration)
    typed.update(params or {})

    def with_overrides(extra: Mapping[str, Any]) -> ScenarioConfig:
        data = to_mapping(base)
        for key, value in {**typed, **extra}.items():
            *path, last = key.split('.')
            d = data
            for part in path:
                if not isinstance(d.get(part, {}), dict):
                    raise ConfigError(f'{config} (overrides): {key}: unknown key')
                d = d.setdefault(part, {})
            d[last] = value
        return from_mapping(ScenarioConfig, data, source=f'{config} (overrides)')

    cfg = with_overrides({})
    if not realtime and 'graph.max_inflight_steps' not in typed:
        window = allowed_inflight_steps(cfg) if max_inflight_steps is None else int(max_inflight_steps)
        cfg = with_overrides({'graph.max_inflight_steps': window})
    return cfg


def scenario_parameters(cfg: ScenarioConfig) -> list[Parameter]:
    """
    Every scenario key of ``cfg`` as a typed rclpy ``Parameter`` (the types the nodes declare,
    :mod:`insar_metrology.nodes.params`: tuples as double arrays), for ``parameter_overrides``.
    """
    from rclpy.parameter import Parameter

    from insar_metrology.core.config import ScenarioConfig
    from insar_metrology.core.configtools import field_specs

    kinds = {bool: Parameter.Type.BOOL, int: Parameter.Type.INTEGER, float: Parameter.Type.DOUBLE,
             str: Parameter.Type.STRING}
    out = []
    for name, tp, _, _ in field_specs(ScenarioConfig):
        value = cfg
        for part in name.split('.'):
            value = getattr(value, part)
        if tp in kinds:
            out.append(Parameter(name, kinds[tp], value))
        else:                                   # tuple[float, ...]
            out.append(Parameter(name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in value]))
    return out


def default_executor(realtime: bool) -> str:
    """
    ``'events'`` (rclpy's EventsExecutor) for both clocks.  The EventsExecutor of these wheels can
    deadlock when it takes a QoS status event while Fast DDS reports one (a reader's mutex and
    rmw_fastrtps' event mutex taken in opposite orders, ros2/rmw_fastrtps#890, fixed upstream in
    2026-06, not in the PyPI build).  The graph's nodes take no deadline or message-lost events
    (a silent sensor is seen from its arrival times, :mod:`insar_metrology.core.health`); the
    one status event left is rclpy's incompatible-QoS handler on every endpoint (the
    estimator's own on its sensor topics), which fires only when an incompatible endpoint
    matches, not in a running graph; measured in real time (paper_a, 25 s, two runs each)
    the EventsExecutor's stamp -> estimate latency is p50 1.8-2.2 ms, p99 4.2-8.2 ms, the
    SingleThreadedExecutor's 3.1-3.8 ms and 12.1-13.1 ms; ``tests/robustness/test_faults.py``
    silences and restarts the camera 20 times on each.  ``realtime`` is kept for callers that
    choose by clock.
    """
    del realtime
    return 'events'


def make_executor(kind: str, context: Context) -> Executor:
    """``'events'``: rclpy's EventsExecutor; ``'single'``: the SingleThreadedExecutor."""
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    from rclpy.executors import SingleThreadedExecutor
    return SingleThreadedExecutor(context=context)


class Graph:
    """
    The nodes of one run, in their own context and executor (a context manager: ``with
    Graph(cfg) as g: run = g.run()``; leaving it destroys the nodes and shuts the context down).

    :param cfg: the scenario (:func:`run_config`).
    :param ros_args: further ROS arguments for the context (no ``-p``: see :func:`split_param_args`).
    :param view: serve the live Foxglove view (the ``visualizer`` node, :attr:`visualizer`) with these
        settings; None: no view.
    :param pin: pin every node's inputs (and the monitor) onto the publishers of this graph
        (:meth:`_pin_inputs`); False: the nodes lock on by the rules of
        :mod:`insar_metrology.core.integrity`, as separate processes (``ros2 run``) do.
    """

    def __init__(self, cfg: ScenarioConfig, *, bag: str | None = None, executor_kind: str | None = None,
                 ros_args: list[str] | None = None, view: ViewConfig | None = None, pin: bool = True) -> None:
        import rclpy

        from insar_metrology.nodes.common import check_security

        check_security()
        self.cfg = cfg
        self.realtime = cfg.graph.clock == 'realtime'
        self.bag = None if bag is None else str(bag)
        self.context = rclpy.Context()
        rclpy.init(args=['--ros-args', *(ros_args or [])], context=self.context,
                   signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self.nodes: list = []
        self.recorder = None
        self.view_cfg = view
        self.visualizer = None
        self.pin = pin
        self.executor = make_executor(executor_kind or default_executor(self.realtime), self.context)
        try:
            self._create_nodes()
        except BaseException:
            self.close()
            raise

    def _create_nodes(self) -> None:
        from rclpy.parameter import Parameter

        from insar_metrology.graph.monitor import RunMonitor
        from insar_metrology.nodes.camera import CameraNode
        from insar_metrology.nodes.estimator import EstimatorNode
        from insar_metrology.nodes.laser_rangefinder import LaserRangefinderNode
        from insar_metrology.nodes.mast_dynamics import MastDynamicsNode

        ctx, params = self.context, scenario_parameters(self.cfg)
        sim_time = [] if self.realtime else [Parameter('use_sim_time', Parameter.Type.BOOL, True)]
        self.mast = MastDynamicsNode(context=ctx, parameter_overrides=params)
        self.nodes.append(self.mast)
        self.camera = CameraNode(context=ctx, parameter_overrides=params)
        self.nodes.append(self.camera)
        self.laser = LaserRangefinderNode(context=ctx, parameter_overrides=params)
        self.nodes.append(self.laser)
        self.estimator = EstimatorNode(context=ctx, parameter_overrides=params + sim_time)
        self.nodes.append(self.estimator)
        pins = self._pin_inputs() if self.pin else None
        self.monitor = RunMonitor(self.cfg.graph.qos_depth, receipt_times=self.realtime, context=ctx, pins=pins)
        self.nodes.append(self.monitor)
        if self.bag:
            from insar_metrology.bag import RecorderConfig
            from insar_metrology.bag.layout import scenario_custom_data
            from insar_metrology.nodes.recorder import RecorderNode
            from insar_metrology.nodes.topics import contract_topics
            self.recorder = RecorderNode(RecorderConfig(output=self.bag, topics=tuple(contract_topics())),
                                         context=ctx, node_name='recorder',
                                         custom_data=scenario_custom_data(self.cfg))
            self.nodes.append(self.recorder)
        if self.view_cfg is not None:
            from insar_metrology.nodes.visualizer import VisualizerNode
            self.visualizer = VisualizerNode(view=self.view_cfg, context=ctx, parameter_overrides=params)
            self.nodes.append(self.visualizer)
        for n in self.nodes:
            self.executor.add_node(n)

    def _pin_inputs(self) -> dict[str, bytes]:
        """
        Graph integrity: pin every node's inputs onto the publishers this graph created (a second
        graph on the domain, or an injector, is then never fused, only reported); the monitor's
        pins (stream -> GID) are returned.
        """
        from insar_metrology.nodes.attributed import publisher_gid
        from insar_metrology.nodes.common import LED_TOPICS, TOPICS

        truth = publisher_gid(self.mast.pub)
        for sensor in (self.camera, self.laser):
            sensor.integrity.pin(TOPICS['truth_pose'], truth)
        for topic, pub in zip(LED_TOPICS, self.camera.pubs):
            self.estimator.integrity.pin(topic, publisher_gid(pub))
        self.estimator.integrity.pin(TOPICS['laser'], publisher_gid(self.laser.pub))
        if self.mast.accelerated:                          # the estimator's sim time
            self.estimator.integrity.pin(TOPICS['clock'], publisher_gid(self.mast.clock_pub))
        baseline = publisher_gid(self.estimator.pub)
        if self.mast.integrity.monitor.inputs:             # flow control: mast subscribes baseline
            self.mast.integrity.pin(TOPICS['baseline'], baseline)
        return {'truth': truth, 'baseline': baseline, 'diagnostics': publisher_gid(self.estimator.diag_pub)}

    def integrity_findings(self) -> list[str]:
        """
        Every graph integrity finding of the run: what each node found at any time
        (:attr:`IntegrityMonitor.history`, after a last look at the graph now) and the messages of
        publishers not of this graph the monitor received.
        """
        from insar_metrology.nodes.common import TOPICS

        out: list[str] = []
        for node in self.graph_nodes:
            node.integrity.refresh()
            node.integrity.reasons()
            out += [f'{node.get_name()}: {r}' for r in node.integrity.monitor.history.values()]
        topics = {'truth': TOPICS['truth_pose'], 'baseline': TOPICS['baseline'], 'diagnostics': TOPICS['diagnostics']}
        for stream, n in sorted(self.monitor.foreign.items()):
            if n:
                gids = ', '.join(sorted(g.hex() for g in self.monitor.foreign_gids[stream]))
                out.append(f'run_monitor: {topics[stream]}: {n} messages of publishers not of this graph '
                           f'(gid {gids}): not used')
        return out

    @property
    def graph_nodes(self) -> list:
        """The four nodes of the graph (mast_dynamics, camera, laser_rangefinder, estimator)."""
        return [self.mast, self.camera, self.laser, self.estimator]

    def __enter__(self) -> 'Graph':
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Destroy the nodes, shut the executor and the context down (idempotent)."""
        import rclpy

        for n in self.nodes:
            try:
                n.destroy_node()
            except Exception:  # noqa: BLE001
                pass
        self.nodes = []
        self.executor.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown(context=self.context)

    def run(self, *, progress: Callable[[int, int, float, float], None] | None = None,
            stop: threading.Event | None = None, timeout_s: float | None = None) -> GraphRun:
        """
        Spin until the estimator has fused the last step (or ``stop`` is set), let the last
        messages reach the monitor, and report from them (:meth:`report`).

        :param progress: ``progress(step, steps, sim_s, wall_s)``, every 0.5 s of wall time and at the end.
        :raises TimeoutError: not finished within ``timeout_s`` of wall time.
        """
        # what exists now lives as long as the run: keep it out of the garbage collector's scans
        gc.collect()
        gc.freeze()
        t_wall = time.perf_counter()
        outcome = self._spin(t_wall, progress, stop, timeout_s)
        if outcome == 'timeout':
            m = self.mast
            raise TimeoutError(f'graph run did not finish within {timeout_s} s '
                               f'(step {m.k}/{m.steps}, fused {self.estimator.last_fused_ns})')
        if outcome == 'stopped':                      # no new step while the last messages drain
            self.mast.timer.cancel()
        self.estimator.flush_diagnostics()            # the last sets' fused_sets
        self._drain()
        if self.visualizer is not None:
            self._drain_view()
        wall_s = time.perf_counter() - t_wall
        if progress is not None:
            progress(self.mast.k, self.mast.steps, self.mast.k * self.mast.dt_ns * 1e-9, wall_s)
        run = self.report(interrupted=outcome == 'stopped', wall_s=wall_s)
        if self.recorder is not None:
            self.recorder.drain(self.executor)
            run.recording = self.recorder.close()
            run.drops['recorder'] = getattr(run.recording, 'dropped', 0)
        return run

    def _spin(self, t_wall: float, progress: Callable[[int, int, float, float], None] | None,
              stop: threading.Event | None, timeout_s: float | None) -> str:
        """
        Spin (in C++ for the EventsExecutor) until ``finished`` completes: a steady 5 ms timer of
        the monitor ends the run ('done', 'stopped', 'timeout') and reports progress, instead of
        a Python loop around every single event.
        """
        from rclpy.clock import Clock, ClockType
        from rclpy.task import Future

        finished = Future()
        mast, estimator = self.mast, self.estimator
        next_progress = t_wall
        deadline = None if timeout_s is None else t_wall + timeout_s

        def check_done() -> None:
            nonlocal next_progress
            if finished.done():
                return
            now = time.perf_counter()
            if progress is not None and now >= next_progress:
                progress(mast.k, mast.steps, mast.k * mast.dt_ns * 1e-9, now - t_wall)
                next_progress = now + 0.5
            if mast.done and mast.last_stamp_ns >= 0 and estimator.last_fused_ns >= mast.last_stamp_ns:
                finished.set_result('done')
            elif stop is not None and stop.is_set():
                finished.set_result('stopped')
            elif deadline is not None and now > deadline:
                finished.set_result('timeout')

        timer = self.monitor.create_timer(0.005, check_done, clock=Clock(clock_type=ClockType.STEADY_TIME))
        try:
            while self.context.ok() and not finished.done():
                self.executor.spin_until_future_complete(finished, timeout_sec=0.1)
        finally:
            self.monitor.destroy_timer(timer)
        return finished.result() if finished.done() else 'stopped'

    def _drain(self) -> None:
        """Spin until the monitor has every message the nodes' counters say was published."""
        mon, mast, est = self.monitor, self.mast, self.estimator
        flow = self.cfg.graph.max_inflight_steps > 0 and not self.realtime

        def complete() -> bool:
            return (mon.truth_received >= mast.published and mon.estimates_received >= est.published
                    and mon.diagnostics_received >= est.diagnostics_published
                    and (not flow or mast.received_estimates >= est.published))

        t_end = time.perf_counter() + _DRAIN_S
        while not complete() and time.perf_counter() < t_end and self.context.ok():
            self.executor.spin_once(timeout_sec=0.02)

    def _drain_view(self) -> None:
        """Spin until the visualizer has the estimator's last diagnostics, then show the last estimate."""
        viz, est = self.visualizer, self.estimator
        t_end = time.perf_counter() + _DRAIN_S
        while viz.diagnostics_received < est.diagnostics_published and time.perf_counter() < t_end \
                and self.context.ok():
            self.executor.spin_once(timeout_sec=0.02)
        viz.flush()

    def report(self, *, interrupted: bool, wall_s: float) -> GraphRun:
        """The :class:`GraphRun`: what the monitor received, and the nodes' message counters."""
        from insar_metrology.core.integrity import shortfall
        from insar_metrology.nodes.common import LED_TOPICS, TOPICS

        rec = self.monitor.recorded()
        mast, cam, las, est = self.graph_nodes
        truth, leds = TOPICS['truth_pose'], os.path.commonprefix(LED_TOPICS) + '*'
        laser, baseline = TOPICS['laser'], TOPICS['baseline']
        stamps = sorted(rec.estimates)
        run = GraphRun(cfg=self.cfg, truth=rec.truth, estimates=rec.estimates, nis=rec.nis,
                       wall_s=wall_s, sim_s=mast.k * mast.dt_ns * 1e-9, interrupted=interrupted,
                       diagnostics=rec.diagnostics, computed_ahead=mast.computed_ahead, bag=self.bag,
                       latencies_ns=[rec.latency_ns[t] for t in stamps if t in rec.latency_ns],
                       processing_ns=[rec.processing_ns[t] for t in stamps if t in rec.processing_ns],
                       receipt_ns=[rec.receipt_ns[t] for t in stamps if t in rec.receipt_ns])
        # seen by the monitor (truth, baseline); the sensors' topics: their publishers' counters
        run.counts = {truth: rec.counts[truth], leds: cam.published, laser: las.published,
                      baseline: rec.counts[baseline]}
        # drops: published minus received, per topic and subscriber (0 when interrupted early),
        # never negative: every node counts only what it received from this graph's publishers
        # (graph integrity), what came from others is in run.integrity
        run.drops = {} if interrupted else {
            f'{truth}->camera': shortfall(mast.published, cam.received + cam.rejected),
            f'{truth}->laser_rangefinder': shortfall(mast.published, las.received + las.rejected),
            f'{leds}->estimator': shortfall(cam.published, est.received['camera']),
            f'{laser}->estimator': shortfall(las.published, est.received['laser']),
            f'{baseline}->mast_dynamics': (shortfall(est.published, mast.received_estimates)
                                           if self.cfg.graph.max_inflight_steps and not self.realtime else 0),
            f'{truth}->run_monitor': shortfall(mast.published, rec.counts[truth]),
            f'{baseline}->run_monitor': shortfall(est.published, rec.counts[baseline]),
            # a lost diagnostics message loses its batch of fused_sets (every set's NIS)
            f"{TOPICS['diagnostics']}->run_monitor": shortfall(est.diagnostics_published, self.monitor.diagnostics_received),
        }
        run.drops['estimator_invalid'] = est.invalid['camera'] + est.invalid['laser']
        run.drops['estimator_too_late'] = sum(est.engine.too_late.values())    # older than filter.max_lag_s
        run.integrity = self.integrity_findings()
        return run


def run_graph(config: str, *, seed: int | None = None, duration: float | None = None,
              realtime: bool = False, bag: str | None = None,
              progress: Callable[[int, int, float, float], None] | None = None,
              stop: threading.Event | None = None, extra_args: list[str] | None = None,
              params: Mapping[str, Any] | None = None, max_inflight_steps: int | None = None,
              timeout_s: float | None = None, executor_kind: str | None = None,
              view: ViewConfig | None = None) -> GraphRun:
    """
    Run the graph of scenario file ``config`` until the estimator has fused the last step (or
    ``stop`` is set): :func:`run_config`, then :class:`Graph` and :meth:`Graph.run`.

    :param params: typed overrides by dotted key (``{'simulation.settle_s': 1.0}``).
    :param extra_args: ROS arguments; their ``-p KEY:=VALUE`` are typed overrides like ``params``
        (applied before them), the others go to the context.
    :param executor_kind: ``'events'`` (rclpy's EventsExecutor, C++, about twice as fast) or
        ``'single'`` (the SingleThreadedExecutor); None: :func:`default_executor`.
    :param view: serve the live Foxglove view with these settings (:class:`Graph`); None: none.
    """
    from insar_metrology.nodes.common import check_security

    check_security()                          # before anything else: refuse to start unsecured
    from_args, ros_args = split_param_args(extra_args)
    cfg = run_config(config, seed=seed, duration=duration, realtime=realtime,
                     max_inflight_steps=max_inflight_steps, params={**from_args, **(params or {})})
    with Graph(cfg, bag=bag, executor_kind=executor_kind, ros_args=ros_args, view=view) as graph:
        return graph.run(progress=progress, stop=stop, timeout_s=timeout_s)
