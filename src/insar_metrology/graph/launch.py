"""
The whole node graph in one process, one executor (``insar-metrology run``, graph/cli.py).

The four nodes (and the recorder with ``--bag``) spin in one executor (rclpy's EventsExecutor
when accelerated, the SingleThreadedExecutor in real time: :func:`default_executor`) with a
monitor node that collects the truth, the estimates and the diagnostics.  It returns a
:class:`~insar_metrology.metrics.GraphRun` (truth, estimates, counts, drops, wall time).
"""

from __future__ import annotations

import gc
import os
import threading
import time

from insar_metrology.metrics import GraphRun


def graph_args(config: str, seed: int | None, duration: float | None, realtime: bool,
               extra: list[str] | None = None) -> list[str]:
    """
    The ``--ros-args`` of every node of a run (parameters file plus overrides).  With the
    accelerated clock the estimator runs on sim time (``use_sim_time``, set by :func:`run_graph`);
    the sensors are event-driven (they stamp with the truth's stamp) and need no clock.
    """
    args = ['--ros-args', '--params-file', str(config)]
    if seed is not None:
        args += ['-p', f'simulation.seed:={int(seed)}']
    if duration is not None:
        args += ['-p', f'simulation.duration_s:={float(duration)}']
    args += ['-p', f"graph.clock:={'realtime' if realtime else 'accelerated'}"]
    return args + list(extra or [])


def default_executor(realtime: bool) -> str:
    """
    ``'events'`` for the accelerated clock, ``'single'`` for real time.  The EventsExecutor of
    these wheels can deadlock when a QoS status event (a missed deadline, a lost message) fires
    while it takes another one: a Fast DDS thread and the executor take the reader's mutex and
    rmw_fastrtps' event mutex in opposite orders (ros2/rmw_fastrtps#890, fixed upstream in
    2026-06, not in the PyPI build).  Real-time runs have sensor deadlines (their missed-deadline
    events are how a silent sensor is seen on the wall clock), accelerated runs have none.
    """
    return 'single' if realtime else 'events'


def make_executor(kind: str, context):
    """``'events'``: rclpy's EventsExecutor; ``'single'``: the SingleThreadedExecutor."""
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    from rclpy.executors import SingleThreadedExecutor
    return SingleThreadedExecutor(context=context)


def run_graph(config: str, *, seed: int | None = None, duration: float | None = None,
              realtime: bool = False, bag: str | None = None, progress=None,
              stop: threading.Event | None = None, extra_args: list[str] | None = None,
              max_inflight_steps: int | None = None, timeout_s: float | None = None,
              executor_kind: str | None = None) -> GraphRun:
    """
    Run the graph until the estimator has fused the last step (or ``stop`` is set).

    :param max_inflight_steps: accelerated flow control (``graph.max_inflight_steps``); None:
        the largest window the estimator allows (:func:`~insar_metrology.core.config.allowed_inflight_steps`,
        2 steps for paper_a and srtm), 0: off.
    :param executor_kind: ``'events'`` (rclpy's EventsExecutor, C++, about twice as fast) or
        ``'single'`` (the SingleThreadedExecutor); None: :func:`default_executor`.
    """
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.clock import Clock, ClockType
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.task import Future

    from insar_metrology.core.config import allowed_inflight_steps, load_scenario
    from insar_metrology.nodes.camera import CameraNode
    from insar_metrology.nodes.common import LED_TOPICS, TOPICS, check_security, reliable_qos
    from insar_metrology.nodes.estimator import EstimatorNode
    from insar_metrology.nodes.laser_rangefinder import LaserRangefinderNode
    from insar_metrology.nodes.mast_dynamics import MastDynamicsNode

    check_security()
    cfg = load_scenario(config)                      # validate the file with file/key messages
    extra = list(extra_args or [])
    if max_inflight_steps is None:
        max_inflight_steps = allowed_inflight_steps(cfg)
    if not realtime and max_inflight_steps:
        extra += ['-p', f'graph.max_inflight_steps:={int(max_inflight_steps)}']
    args = graph_args(config, seed, duration, realtime, extra)
    context = rclpy.Context()
    rclpy.init(args=args, context=context, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    nodes = []
    run = GraphRun(cfg=None)
    executor = make_executor(executor_kind or default_executor(realtime), context)
    try:
        mast = MastDynamicsNode(context=context)
        run.cfg = mast.cfg
        sim_time = [] if realtime else [Parameter('use_sim_time', Parameter.Type.BOOL, True)]
        nodes = [mast, CameraNode(context=context), LaserRangefinderNode(context=context),
                 EstimatorNode(context=context, parameter_overrides=sim_time)]
        estimator = nodes[3]
        run.cfg = estimator.cfg      # /** plus the estimator: block (filter.kind)
        monitor = Node('run_monitor', context=context, parameter_overrides=[])
        qos = reliable_qos(run.cfg.graph.qos_depth)

        def on_diag(msg):
            for st in msg.status:
                run.diagnostics = {kv.key: kv.value for kv in st.values}

        monitor.create_subscription(DiagnosticArray, TOPICS['diagnostics'], on_diag, qos)
        nodes.append(monitor)
        recorder = None
        if bag:
            from insar_metrology.bag import RecorderConfig
            from insar_metrology.nodes.recorder import RecorderNode
            from insar_metrology.nodes.topics import contract_topics
            recorder = RecorderNode(RecorderConfig(output=str(bag), topics=tuple(contract_topics())),
                                    context=context, node_name='recorder',
                                    custom_data=scenario_custom_data(estimator.cfg))
            nodes.append(recorder)
            run.bag = str(bag)
        for n in nodes:
            executor.add_node(n)
        # what exists now lives as long as the run: keep it out of the garbage collector's scans
        gc.collect()
        gc.freeze()
        # The executor spins (in C++ for the EventsExecutor) until ``finished`` completes; a
        # steady 5 ms timer of the monitor ends the run (done, stop requested, time-out) and
        # reports progress, instead of a Python loop around every single event.
        finished = Future()
        last_ns = None
        t_wall = time.perf_counter()
        next_progress = t_wall
        deadline = None if timeout_s is None else t_wall + timeout_s

        def check_done() -> None:
            nonlocal last_ns, next_progress
            if finished.done():
                return
            if mast.done and last_ns is None and mast.history:
                last_ns = mast.history[-1][0]             # the stamp of the last pose
            now = time.perf_counter()
            if progress is not None and now >= next_progress:
                progress(mast.k, mast.steps, now - t_wall)
                next_progress = now + 0.5
            if last_ns is not None and estimator.last_fused_ns >= last_ns:
                finished.set_result('done')
            elif stop is not None and stop.is_set():
                finished.set_result('stopped')
            elif deadline is not None and now > deadline:
                finished.set_result('timeout')

        monitor.create_timer(0.005, check_done, clock=Clock(clock_type=ClockType.STEADY_TIME))
        while context.ok() and not finished.done():
            executor.spin_until_future_complete(finished, timeout_sec=0.1)
        if finished.done() and finished.result() == 'stopped':
            run.interrupted = True
        if finished.done() and finished.result() == 'timeout':
            raise TimeoutError(f'graph run did not finish within {timeout_s} s '
                               f'(step {mast.k}/{mast.steps}, fused {estimator.last_fused_ns})')
        # let the last estimate and diagnostics reach the monitor
        t_end = time.perf_counter() + 0.3
        while time.perf_counter() < t_end and context.ok() and mast.received_estimates < estimator.published:
            executor.spin_once(timeout_sec=0.02)
        run.wall_s = time.perf_counter() - t_wall
        run.sim_s = mast.k * mast.dt_ns * 1e-9
        if progress is not None:
            progress(mast.k, mast.steps, run.wall_s)
        cam, las = nodes[1], nodes[2]
        run.truth = {t: (m, M) for t, m, M in mast.history}
        run.estimates = {t: (m, M, C) for t, m, M, C in estimator.output_history}
        truth, leds = TOPICS['truth_pose'], os.path.commonprefix(LED_TOPICS) + '*'
        laser, baseline = TOPICS['laser'], TOPICS['baseline']
        run.counts = {truth: mast.published, leds: cam.published, laser: las.published,
                      baseline: estimator.published}
        # drops: published minus received, per topic and subscriber (0 when interrupted early)
        run.drops = {} if run.interrupted else {
            f'{truth}->camera': mast.published - cam.received - cam.rejected,
            f'{truth}->laser_rangefinder': mast.published - las.received - las.rejected,
            f'{leds}->estimator': cam.published - estimator.received['camera'],
            f'{laser}->estimator': las.published - estimator.received['laser'],
            f'{baseline}->mast_dynamics': (estimator.published - mast.received_estimates
                                           if run.cfg.graph.max_inflight_steps else 0),
        }
        run.drops['estimator_invalid'] = estimator.invalid['camera'] + estimator.invalid['laser']
        run.latencies_ns = list(estimator.latencies_ns)
        run.processing_ns = list(estimator.processing_ns)
        run.computed_ahead = mast.computed_ahead
        run.nis = {t: (v, d) for t, v, d in estimator.nis_history}
        if recorder is not None:
            recorder.drain(executor)
            run.recording = recorder.close()
            run.drops['recorder'] = getattr(run.recording, 'dropped', 0)
    finally:
        for n in nodes:
            try:
                n.destroy_node()
            except Exception:  # noqa: BLE001
                pass
        executor.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown(context=context)
    return run


def scenario_custom_data(cfg) -> dict[str, str]:
    """
    The bag ``custom_data`` that makes a recording reproducible: ``insar_metrology.config`` (the
    estimator's validated scenario, YAML of ``to_mapping(cfg)``), ``insar_metrology.seed`` and
    ``insar_metrology.scenario``.  ``analyze`` and ``replay`` read them back.
    """
    import yaml

    from insar_metrology.core.configtools import to_mapping

    return {'insar_metrology.config': yaml.safe_dump(to_mapping(cfg), sort_keys=False),
            'insar_metrology.seed': str(cfg.simulation.seed),
            'insar_metrology.scenario': cfg.name}
