"""
``insar-metrology run``: the whole node graph in one process, one executor.

    insar-metrology run --config FILE --duration S [--realtime] [--bag DIR] [--seed K] [--json]
                        [--executor events|single]

The four nodes (and the recorder with ``--bag``) spin in one executor (rclpy's EventsExecutor
when accelerated, the SingleThreadedExecutor in real time: :func:`default_executor`) with a
monitor node that collects the truth, the estimates and the diagnostics.  At the end it prints
the metrics of ``simulate`` (estimate against truth, one run), message counts, drops, wall time
and the real-time factor.  SIGINT/SIGTERM stop it cleanly (exit 0).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np


@dataclass
class GraphRun:
    """What a graph run produced (for the summary and the tests)."""

    cfg: object
    stamps_ns: list = field(default_factory=list)
    truth: dict = field(default_factory=dict)          # stamp -> (m, M)
    estimates: dict = field(default_factory=dict)      # stamp -> (m, M, cov6)
    nis: dict = field(default_factory=dict)            # stamp -> (nis sum, dof sum)
    counts: dict = field(default_factory=dict)
    drops: dict = field(default_factory=dict)
    wall_s: float = 0.0
    sim_s: float = 0.0
    interrupted: bool = False
    diagnostics: dict = field(default_factory=dict)
    latencies_ns: list = field(default_factory=list)
    processing_ns: list = field(default_factory=list)  # estimator: last part taken -> publication
    computed_ahead: int = 0                            # real time: poses the mast computed ahead
    bag: str | None = None
    recording: object = None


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

    from .core.config import allowed_inflight_steps, load_scenario
    from .nodes.camera import CameraNode
    from .nodes.common import LED_TOPICS, TOPICS, check_security, reliable_qos
    from .nodes.estimator import EstimatorNode
    from .nodes.laser_rangefinder import LaserRangefinderNode
    from .nodes.mast_dynamics import MastDynamicsNode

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
            from .bag import RecorderConfig
            from .nodes.recorder import RecorderNode
            from .nodes.topics import contract_topics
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

    from .core.configtools import to_mapping

    return {'insar_metrology.config': yaml.safe_dump(to_mapping(cfg), sort_keys=False),
            'insar_metrology.seed': str(cfg.simulation.seed),
            'insar_metrology.scenario': cfg.name}


def graph_metrics(run: GraphRun) -> dict:
    """The ``simulate`` metrics of one graph run (estimate against truth, settled part)."""
    from .core import kalman
    from .core.kalman import chi2_band, chi2_band_total

    from .core.estimator import FilterModel, length_angle, length_angle_gradients
    from .core.frames import ARCSEC
    from .core.frames import rotvec_from_dcm

    cfg = run.cfg
    fm = FilterModel.from_config(cfg)
    stamps = sorted(t for t in run.estimates if t in run.truth)
    if not stamps:
        return {'error': 'no estimate could be aligned with the truth'}
    t0 = min(run.truth) - int(round(cfg.simulation.dt_s * 1e9))
    ts = np.array([(t - t0) * 1e-9 for t in stamps])
    settled = ts >= cfg.simulation.settle_s
    if not settled.any():
        settled = np.ones_like(ts, dtype=bool)
    m_est = np.array([run.estimates[t][0] for t in stamps])
    m_true = np.array([run.truth[t][0] for t in stamps])
    L_e, J_e = length_angle(m_est)
    L_t, J_t = length_angle(m_true)
    dL, dJ = (L_e - L_t)[settled], (J_e - J_t)[settled]
    # NEES of the published 6-dof pose error with the published covariance (ICS axes)
    nees, mu = [], []
    for t in stamps:
        m, M, C = run.estimates[t]
        mt, Mt = run.truth[t]
        rot = rotvec_from_dcm(M.T @ Mt)            # OCS turn estimate -> truth, in ICS axes
        e = np.concatenate([m - mt, -rot])         # the axes of the published covariance
        nees.append(kalman.nees(e, C))
        # pointing error mu_hat - mu (paper A eq. 4) in OCS axes: M_hat M^T = R(mu_hat - mu)
        mu.append(rotvec_from_dcm(M @ Mt.T))
    nees = np.array(nees)
    mu_xyz = np.sqrt(np.mean(np.array(mu)[settled] ** 2, axis=0))
    lo, hi = chi2_band(6, 1, 0.95)
    nis_pairs = np.array([run.nis[t] for t in stamps if t in run.nis and run.nis[t][1] > 0]).reshape(-1, 2)
    nis_lo, nis_hi = chi2_band_total(nis_pairs[:, 1], 1, 0.95)
    nis_in = (nis_lo <= nis_pairs[:, 0]) & (nis_pairs[:, 0] <= nis_hi)
    C_L, C_J = length_angle_gradients(fm.geom.m)
    var_L = np.mean([C_L @ run.estimates[t][2][:3, :3] @ C_L for t in np.array(stamps)[settled]])
    var_J = np.mean([C_J @ run.estimates[t][2][:3, :3] @ C_J for t in np.array(stamps)[settled]])
    rms = lambda a: float(np.sqrt(np.mean(a ** 2)))  # noqa: E731
    return {
        'scenario': cfg.name, 'measurement_model': cfg.simulation.measurement_model,
        'filter': cfg.filter.kind,
        'length_rmse_mm': rms(dL) * 1e3, 'baseline_angle_rmse_arcsec': rms(dJ) / ARCSEC,
        'pointing_rmse_arcsec': float(np.sqrt(np.mean(mu_xyz ** 2))) / ARCSEC,
        'pointing_rmse_arcsec_xyz': [float(v) / ARCSEC for v in mu_xyz],
        'nees_fraction_in_band': float(np.mean((nees >= lo) & (nees <= hi))),
        'nis_fraction_in_band': float(np.mean(nis_in)) if nis_in.size else float('nan'),
        'nees_mean_6dof': float(nees.mean()),
        # one run: the bound is the filter's own covariance (the Riccati covariance for the
        # linear model); see simulate for the Monte Carlo PCRLB
        'crlb_ratio_length': rms(dL) / float(np.sqrt(var_L)),
        'crlb_ratio_baseline_angle': rms(dJ) / float(np.sqrt(var_J)),
        'runs': 1, 'steps': len(stamps), 'settled_from_s': cfg.simulation.settle_s,
        'seed': cfg.simulation.seed,
    }


def _run(args: argparse.Namespace) -> int:
    stop = threading.Event()

    def on_signal(signum, frame):  # noqa: ARG001
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    tty = sys.stderr.isatty()

    def progress(k, K, wall):
        if args.json and not tty:
            return
        sim = k * run_dt
        rtf = sim / wall if wall > 0 else 0.0
        print(f'\r[run] step {k}/{K}  sim {sim:7.2f} s  wall {wall:6.2f} s  x{rtf:7.1f}', end='',
              file=sys.stderr, flush=True)

    from .core.config import load_scenario
    run_dt = load_scenario(args.config).simulation.dt_s
    try:
        run = run_graph(args.config, seed=args.seed, duration=args.duration, realtime=args.realtime,
                        bag=args.bag, progress=progress, stop=stop, executor_kind=args.executor)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    print('', file=sys.stderr)
    m = graph_metrics(run)
    m.update({'messages': run.counts, 'drops': run.drops, 'wall_s': run.wall_s, 'sim_s': run.sim_s,
              'real_time_factor': run.sim_s / run.wall_s if run.wall_s > 0 else 0.0,
              'interrupted': run.interrupted, 'clock': 'realtime' if args.realtime else 'accelerated',
              'final_state': run.diagnostics.get('state')})
    if run.latencies_ns:
        lat = np.array(run.latencies_ns) * 1e-6
        m['latency_ms_p50'] = float(np.percentile(lat, 50))
        m['latency_ms_p99'] = float(np.percentile(lat, 99))
    if run.bag:
        m['bag'] = run.bag
    if args.json:
        print(json.dumps(m, indent=2))
        return 0
    print(f"run {m['scenario']} ({m['measurement_model']} model, {m['filter']}), seed {m['seed']}, "
          f"{m['clock']} clock{' (interrupted)' if run.interrupted else ''}")
    if 'error' in m:
        print(f"  {m['error']}")
    else:
        print(f"  length RMSE        {m['length_rmse_mm']:.4f} mm")
        print(f"  baseline angle RMSE {m['baseline_angle_rmse_arcsec']:.4f} arcsec (paper B's J)")
        print(f"  pointing RMSE      {m['pointing_rmse_arcsec']:.4f} arcsec per axis (paper A's mu; x y z "
              f"{' '.join(f'{v:.3f}' for v in m['pointing_rmse_arcsec_xyz'])})")
        print(f"  NEES (6 dof) in band {m['nees_fraction_in_band']:.3f} of {m['steps']} estimates; "
              f"NIS in band {m['nis_fraction_in_band']:.3f}")
    print(f"  messages           {', '.join(f'{k} {v}' for k, v in run.counts.items())}")
    print(f"  drops              {', '.join(f'{k} {v}' for k, v in run.drops.items())}")
    print(f"  wall {run.wall_s:.2f} s for {run.sim_s:.2f} s simulated: real-time factor "
          f"{m['real_time_factor']:.1f}")
    if 'latency_ms_p50' in m:
        print(f"  latency stamp -> estimate: p50 {m['latency_ms_p50']:.3f} ms, p99 {m['latency_ms_p99']:.3f} ms")
    return 0


def add_graph_commands(subparsers) -> None:
    p = subparsers.add_parser('run', help='the whole ROS 2 graph in one process')
    p.add_argument('--config', required=True, help='scenario / parameters file (config/*.yaml)')
    p.add_argument('--duration', type=float, help='simulated time [s]')
    p.add_argument('--realtime', action='store_true', help='wall-clock timers instead of sim time')
    p.add_argument('--bag', metavar='DIR', help='record the contract topics to this rosbag2 directory')
    p.add_argument('--seed', type=int)
    p.add_argument('--json', action='store_true')
    p.add_argument('--executor', choices=('events', 'single'), default=None,
                   help="rclpy executor: 'events' (EventsExecutor; the default when accelerated) or "
                        "'single' (SingleThreadedExecutor; the default with --realtime, see "
                        "graph_cli.default_executor)")
    p.set_defaults(func=_run)
