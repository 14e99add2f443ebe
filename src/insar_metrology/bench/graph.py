"""
``insar-metrology bench graph``: figures of the ROS 2 node graph, measured in one run.

1. Accelerated real-time factor: ``paper_a``, 100 s of simulated time, the whole graph in one
   process (EventsExecutor and SingleThreadedExecutor).
2. Real-time latency: the graph on wall-clock timers; for every estimate, the time from the
   measurements' stamp (their acquisition time, set by mast_dynamics) to the estimate's
   publication, p50 and p99, and the estimator's own share of it (from the start of the
   callback that took the set's last part to the publication); then, in the same process, the
   bare relay chain (:mod:`.relay`) measured the same way, and the ratios graph / chain.
3. Highest sensor rate held with zero drops: the estimator node in this process, a sensor load
   generator (3 LED markers + laser per stamp, realistic values) in a second process publishing
   at rate R on wall time; a rate is held when every message is received and fused and the
   estimator keeps up (no backlog at the end).

4. Out-of-sequence parts (:mod:`.refilter`, the fusion engine alone): the cost of the history
   and the re-filter cost per late part, as multiples of an in-order set (``--refilter``: only
   this).

``bench graph --view`` measures only the cost of the live view (:func:`view_cost`): the
accelerated real-time factor without and with the ``visualizer`` node, alternating, and its ratio.

``bench graph --dual`` measures only the cost of the dual-side graph (:func:`dual_cost`, issue #16):
the accelerated wall time of ``config/dual_side_live.yaml`` (ten nodes: two sides of four, the star
sensor, the combiner, plus sim_clock) against one side's graph alone (side 1's scenario, its own
flow-control window), the same duration, in this process, alternating; the median of the per-pair
ratios (goal <= 2.2).  ``--dual-floor`` adds a third kind of run: the dual-side graph whose
combiner composes for free (:func:`free_composition`: every output the first one, restamped), so
that the combiner's other work (taking, decoding, checking and pairing its inputs, publishing its
outputs and diagnostics) is measured alone: the floor of any faster composition.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from typing import Iterator

import numpy as np

from insar_metrology.bench.refilter import print_refilter_cost, refilter_cost
from insar_metrology.core.configtools import SubParsers
from insar_metrology.core.resources import config_path

_LOADGEN = textwrap.dedent('''
    import sys, time
    import numpy as np
    import rclpy
    from geometry_msgs.msg import PointStamped
    from insar_metrology.core.config import load_scenario
    from insar_metrology.core.estimator import FilterModel
    from insar_metrology.nodes.common import LED_TOPICS, TOPICS, sensor_qos
    from insar_metrology.nodes.convert import point_cdr, FRAME_ATT, FRAME_EDM
    cfg_path, rate, duration = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
    cfg = load_scenario(cfg_path)
    fm = FilterModel.from_config(cfg)
    rng = np.random.default_rng(1)
    rclpy.init()
    node = rclpy.create_node('loadgen')
    pubs = [node.create_publisher(PointStamped, t, sensor_qos(cfg, 'camera')) for t in LED_TOPICS]
    las = node.create_publisher(PointStamped, TOPICS['laser'], sensor_qos(cfg, 'laser'))
    t_end = time.time() + 30
    while time.time() < t_end and sum(p.get_subscription_count() for p in pubs + [las]) < 4:
        time.sleep(0.05)
    time.sleep(0.5)
    period = 1.0 / rate
    n = int(duration * rate)
    f = cfg.camera.focal_length_m
    sig = np.sqrt(np.diag(fm.R))
    t0 = time.perf_counter()
    t0_ns = time.time_ns()
    period_ns = int(round(1e9 / rate))
    sent = 0
    for k in range(n):
        target = t0 + k * period
        while time.perf_counter() < target:
            pass
        stamp = t0_ns + k * period_ns        # the acquisition schedule (late publishes count as latency)
        z = fm.meas.z0 + sig * rng.standard_normal(9)
        for j, p in enumerate(pubs):        # serialized like the sensor nodes (nodes.cdr)
            p.publish(point_cdr((z[2 * j], -f, z[2 * j + 1]), stamp, FRAME_ATT))
        las.publish(point_cdr(z[6:].tolist(), stamp, FRAME_EDM))
        sent += 1
    print(sent, flush=True)
    time.sleep(1.0)
    node.destroy_node()
    rclpy.shutdown()
''')


def _idle_penalty(repeats: int = 40) -> dict:
    """
    The machine's cost of running after an idle period: one 16 x 16 matmul back to back, and
    right after a 50 ms sleep (paper A's sample period).  On a shared VM the caches are cold
    again after ~20 ms idle, so every 20 Hz sample pays it on every step of its path.
    """
    A = np.random.default_rng(0).standard_normal((16, 16))
    out = {}
    for name, pause in (('warm_us', 0.0), ('after_50ms_sleep_us', 0.05)):
        t = []
        for _ in range(repeats):
            if pause:
                time.sleep(pause)
            t0 = time.perf_counter_ns()
            A @ A
            t.append(time.perf_counter_ns() - t0)
        out[name] = float(np.median(t[5:])) * 1e-3
    return out


def _rtf(executor: str, duration: float) -> dict:
    from insar_metrology.graph.launch import run_graph
    from insar_metrology.core.config import load_scenario
    path = str(config_path('paper_a.yaml'))
    settle = load_scenario(path).simulation.settle_s
    extra = [] if duration > settle else ['-p', f'simulation.settle_s:={0.5 * duration!r}']
    run = run_graph(path, duration=duration, executor_kind=executor, extra_args=extra)
    return {'executor': executor, 'sim_s': run.sim_s, 'wall_s': run.wall_s,
            'real_time_factor': run.sim_s / run.wall_s, 'drops': sum(run.drops.values())}


def _latency(duration: float) -> dict:
    from insar_metrology.graph.launch import run_graph
    run = run_graph(str(config_path('paper_a.yaml')), duration=duration, realtime=True,
                    extra_args=['-p', 'simulation.settle_s:=1.0'])      # the real-time default executor
    lat = np.array(run.latencies_ns) * 1e-6
    proc = np.array(run.processing_ns) * 1e-6
    steady = lat[20:]                      # after the first second at 20 Hz
    return {'estimates': int(lat.size), 'p50_ms': float(np.percentile(lat, 50)),
            'p99_ms': float(np.percentile(lat, 99)), 'max_ms': float(lat.max()),
            'p99_steady_ms': float(np.percentile(steady, 99)), 'drops': sum(run.drops.values()),
            'processing_p50_ms': float(np.percentile(proc, 50)),
            'processing_p99_ms': float(np.percentile(proc, 99))}


def _rate(rate_hz: float, duration: float, workdir: Path) -> dict:
    """Estimator in this process, load generator in a child process, at ``rate_hz``."""
    import rclpy

    from insar_metrology.graph.monitor import RunMonitor
    from insar_metrology.nodes.estimator import EstimatorNode

    dt = 1.0 / rate_hz
    params = workdir / f'rate_{int(rate_hz)}.yaml'
    params.write_text(textwrap.dedent(f'''
        /**:
          ros__parameters:
            name: bench_rate
            simulation: {{dt_s: {dt!r}, duration_s: {duration + 5.0!r}, settle_s: 0.0}}
            camera: {{rate_hz: {rate_hz!r}, focal_length_m: 0.5, centroid_sigma_m: 1.0e-6}}
            laser: {{rate_hz: {rate_hz!r}, sigma_m: 1.0e-3}}
            graph: {{clock: realtime, qos_depth: 1000, max_wait_s: 0.05}}
    '''))
    context = rclpy.Context()
    rclpy.init(args=['--ros-args', '--params-file', str(params)], context=context)
    est = EstimatorNode(context=context)
    mon = RunMonitor(est.cfg.graph.qos_depth, streams=('diagnostics',), context=context)  # fused_sets
    from insar_metrology.graph.launch import default_executor, make_executor
    ex = make_executor(default_executor(realtime=True), context)
    ex.add_node(est)
    ex.add_node(mon)
    child = subprocess.Popen([sys.executable, '-c', _LOADGEN, str(params), str(rate_hz), str(duration)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t_end = time.time() + duration + 60
        while child.poll() is None and time.time() < t_end:
            ex.spin_once(timeout_sec=0.01)
        quiet = time.time() + 1.0
        while time.time() < quiet:
            ex.spin_once(timeout_sec=0.01)
        est.flush_diagnostics()
        while mon.diagnostics_received < est.diagnostics_published and time.time() < quiet + 2.0:
            ex.spin_once(timeout_sec=0.01)
        rec = mon.recorded()
        out, err = child.communicate(timeout=10)
        sent = int(out.split()[0]) if out.split() else 0
        expected = {'camera': 3 * sent, 'laser': sent}
        lat = np.array([rec.latency_ns[t] for t in sorted(rec.latency_ns)]) * 1e-6
        proc = np.array([rec.processing_ns[t] for t in sorted(rec.processing_ns)]) * 1e-6
        res = {
            'rate_hz': rate_hz, 'sets_sent': sent,
            'received_camera': est.received['camera'], 'received_laser': est.received['laser'],
            'fused': len(rec.nis), 'invalid': sum(est.invalid.values()),
            'drops': (expected['camera'] - est.received['camera']) + (expected['laser'] - est.received['laser']),
            'backlog': len(est.engine.assembler.pending),
            'latency_p50_ms': float(np.percentile(lat, 50)) if lat.size else float('nan'),
            'latency_p99_ms': float(np.percentile(lat, 99)) if lat.size else float('nan'),
            # steady state: after the first second (discovery, first allocations)
            'latency_p99_steady_ms': (float(np.percentile(lat[int(rate_hz):], 99))
                                      if lat.size > 2 * rate_hz else float('nan')),
            'processing_p50_ms': float(np.percentile(proc, 50)) if proc.size else float('nan'),
            'processing_p99_ms': float(np.percentile(proc, 99)) if proc.size else float('nan'),
        }
        res['overruns'] = sum(est.overruns.values())
        res['held'] = res['drops'] == 0 and res['fused'] == sent and res['invalid'] == 0 and sent > 0
        return res
    finally:
        if child.poll() is None:
            child.kill()
        est.destroy_node()
        mon.destroy_node()
        ex.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown(context=context)


def _vs_chain(duration: float, lat: dict) -> tuple[dict, dict]:
    """
    The bare relay chain (:mod:`.relay`: the graph's hops, types, QoS, rate, executor and process
    layout, no computation) run for ``duration`` [s] right after the graph's real-time run, and
    the graph's latency ``lat`` against it: ratios graph / chain of the stamp -> estimate p50
    and p99, and issue #13's goals (p99 ratio <= 1.3, the estimator's own share p99 <= 1 ms).
    """
    from insar_metrology.bench.relay import chain_latency
    chain = chain_latency(str(config_path('paper_a.yaml')), duration)
    p99_ratio = lat['p99_ms'] / chain['p99_ms']
    return chain, {'p50_ratio': lat['p50_ms'] / chain['p50_ms'], 'p99_ratio': p99_ratio,
                   'p99_ratio_goal': 1.3, 'p99_ratio_goal_met': p99_ratio <= 1.3,
                   'estimator_share_p99_ms': lat['processing_p99_ms'], 'estimator_share_goal_ms': 1.0,
                   'estimator_share_goal_met': lat['processing_p99_ms'] <= 1.0}


def view_cost(duration: float, repeats: int) -> dict:
    """
    The live view's cost: ``repeats`` pairs of accelerated ``paper_a`` runs, without and with the
    view, alternating (so both see the same machine); the view on a free port with every channel
    written to an MCAP file (a consumer of everything it builds, as a subscribed Foxglove is).
    ``cost`` = 1 - best RTF with / best RTF without (goal <= 0.10): on a shared machine noise only
    slows a run down, so the fastest run of each kind is the least disturbed one; ``cost_median``
    the same with the medians (the spread between runs shows in the lists); ``busy_fraction``: the
    visualizer's own callbacks' wall time / the run's wall time (median); ``cpu_ratio``: the
    process's CPU time (all threads: the SDK's server and writer too) per simulated second, median
    with / median without (steadier than the RTF on a loaded machine).
    """
    import resource

    from insar_metrology.graph.launch import Graph, run_config
    from insar_metrology.view.config import ViewConfig

    def cpu_s() -> float:
        r = resource.getrusage(resource.RUSAGE_SELF)
        return r.ru_utime + r.ru_stime

    path = str(config_path('paper_a.yaml'))
    cfg = run_config(path, duration=duration,
                     params={} if duration > 20.0 else {'simulation.settle_s': 0.5 * duration})
    rtf: dict[str, list[float]] = {'without': [], 'with': []}
    cpu: dict[str, list[float]] = {'without': [], 'with': []}
    busy, updates, nis = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(repeats):
            for mode in ('without', 'with'):
                view = ViewConfig(port=0, mcap=os.path.join(tmp, f'view{i}.mcap')) if mode == 'with' else None
                with Graph(cfg, view=view) as graph:
                    c0 = cpu_s()
                    run = graph.run()
                    cpu[mode].append((cpu_s() - c0) / run.sim_s)
                    if view is not None:
                        busy.append(graph.visualizer.busy_s / run.wall_s)
                        updates.append(graph.visualizer.view.updates)
                        nis.append(graph.visualizer.view.messages['nis'])
                rtf[mode].append(run.sim_s / run.wall_s)
    med = {k: float(np.median(v)) for k, v in rtf.items()}
    best = {k: float(np.max(v)) for k, v in rtf.items()}
    cost = 1.0 - best['with'] / best['without']
    cpu_ratio = float(np.median(cpu['with']) / np.median(cpu['without']))
    return {'cpu_ms_per_sim_s_without': float(np.median(cpu['without'])) * 1e3,
            'cpu_ms_per_sim_s_with': float(np.median(cpu['with'])) * 1e3, 'cpu_ratio': cpu_ratio,
            'sim_s': duration, 'repeats': repeats, 'rtf_without': rtf['without'], 'rtf_with': rtf['with'],
            'rtf_without_median': med['without'], 'rtf_with_median': med['with'],
            'rtf_without_best': best['without'], 'rtf_with_best': best['with'], 'cost': cost,
            'cost_median': 1.0 - med['with'] / med['without'],
            'cost_goal': 0.10, 'cost_goal_met': cost <= 0.10, 'busy_fraction': float(np.median(busy)),
            'updates': updates, 'nis_messages': nis}


@contextlib.contextmanager
def free_composition() -> Iterator[None]:
    """
    While open, :meth:`insar_metrology.budget.live.Composer.compose` costs (almost) nothing: each
    composer's first output, restamped with the triple's stamps, for every triple (a benchmark's
    floor, never a result: the outputs are wrong).
    """
    from insar_metrology.budget import live

    compose = live.Composer.compose
    first: dict[int, object] = {}

    def free(self, side1, side2, attitude, stamps_s, *args, **kwargs):
        out = first.get(id(self))
        if out is None:
            out = first[id(self)] = compose(self, side1, side2, attitude, stamps_s, *args, **kwargs)
        return dataclasses.replace(out, stamp_s=float(stamps_s[0]), stamps_s=tuple(float(s) for s in stamps_s))

    live.Composer.compose = free
    try:
        yield
    finally:
        live.Composer.compose = compose


def dual_cost(duration: float, repeats: int, executor: str | None = None, floor: bool = False) -> dict:
    """
    The dual-side graph's cost: ``repeats`` pairs of accelerated runs of the same duration, one
    side's graph (side 1's scenario of ``config/dual_side_live.yaml`` in a single-side graph, its own
    window, :func:`~insar_metrology.core.config.allowed_inflight_steps`), the dual-side graph, and the
    dual-side graph without the combiner (its share), alternating (the order reversed every
    repeat, so all see the same machine).  ``ratio`` = the
    median of the per-pair wall-time ratios dual / single (goal <= 2.2); also each run's wall time,
    the combiner's outputs, and the drops.  ``floor``: also the dual-side graph with
    :func:`free_composition` (``dual_free_composition``), in the same alternation.
    """
    from insar_metrology.core.config import allowed_inflight_steps
    from insar_metrology.graph.launch import Graph, run_dual_config

    path = str(config_path('dual_side_live.yaml'))
    params = {} if duration > 10.0 else {'simulation.settle_s': 0.5 * duration}
    live = run_dual_config(path, duration=duration, params=params)
    single = live.side(live.side_names[0])
    single = dataclasses.replace(single, graph=dataclasses.replace(single.graph,
                                                                   max_inflight_steps=allowed_inflight_steps(single)))
    order = ('single', 'dual', 'dual_no_combiner') + (('dual_free_composition',) if floor else ())
    wall: dict[str, list[float]] = {mode: [] for mode in order}
    published, drops = [], []
    for i in range(repeats):
        for mode in (order if i % 2 == 0 else order[::-1]):
            free = free_composition() if mode == 'dual_free_composition' else contextlib.nullcontext()
            with free, Graph(single if mode == 'single' else live, executor_kind=executor,
                             combiner=mode in ('dual', 'dual_free_composition')) as graph:
                run = graph.run()
            wall[mode].append(run.wall_s)
            if mode == 'dual_free_composition':
                continue
            if mode == 'dual_no_combiner':
                drops.append(sum(sum(r.drops.values()) for r in run.sides.values()))
            elif mode == 'dual':
                published.append(run.combiner['published'])
                drops.append(sum(sum(r.drops.values()) for r in run.sides.values())
                             + sum(run.combiner['drops'].values()))
            else:
                drops.append(sum(run.drops.values()))
    ratios = [d / s for s, d in zip(wall['single'], wall['dual'])]
    ratio = float(np.median(ratios))
    ratios_nc = [d / s for s, d in zip(wall['single'], wall['dual_no_combiner'])]
    extra = {}
    if floor:
        ratios_free = [d / s for s, d in zip(wall['single'], wall['dual_free_composition'])]
        extra = {'wall_dual_free_composition_s': wall['dual_free_composition'],
                 'wall_dual_free_composition_median_s': float(np.median(wall['dual_free_composition'])),
                 'ratios_free_composition': ratios_free, 'ratio_free_composition': float(np.median(ratios_free))}
    return {'sim_s': duration, 'repeats': repeats, 'executor': executor or 'events',
            'wall_single_s': wall['single'], 'wall_dual_s': wall['dual'], 'ratios': ratios,
            'wall_single_median_s': float(np.median(wall['single'])),
            'wall_dual_median_s': float(np.median(wall['dual'])),
            'wall_dual_no_combiner_s': wall['dual_no_combiner'],
            'wall_dual_no_combiner_median_s': float(np.median(wall['dual_no_combiner'])),
            'ratios_no_combiner': ratios_nc, 'ratio_no_combiner': float(np.median(ratios_nc)),
            'ratio': ratio, 'ratio_goal': 2.2, 'ratio_goal_met': ratio <= 2.2,
            'combiner_published': published, 'drops': int(sum(drops)), **extra}


def _print_dual_cost(v: dict) -> None:
    print(f"bench graph --dual (config/dual_side_live.yaml vs side 1 alone, accelerated, {v['sim_s']:.0f} s "
          f"simulated, {v['repeats']} pairs, alternating, {v['executor']} executor)")
    print(f"  one side (4 nodes):       wall median {v['wall_single_median_s']:.2f} s "
          f"({', '.join(f'{w:.2f}' for w in v['wall_single_s'])})")
    print(f"  dual side (10 nodes):     wall median {v['wall_dual_median_s']:.2f} s "
          f"({', '.join(f'{w:.2f}' for w in v['wall_dual_s'])}); combiner outputs per run "
          f"{', '.join(str(n) for n in v['combiner_published'])}; drops {v['drops']}")
    print(f"  dual side without the combiner (8 nodes + star sensor): wall median "
          f"{v['wall_dual_no_combiner_median_s']:.2f} s ({', '.join(f'{w:.2f}' for w in v['wall_dual_no_combiner_s'])})")
    print(f"  dual / one side: median x{v['ratio']:.2f} (pairs {', '.join(f'{r:.2f}' for r in v['ratios'])}); "
          f"goal <= x{v['ratio_goal']}: {'met' if v['ratio_goal_met'] else 'NOT met'}; without the combiner "
          f"x{v['ratio_no_combiner']:.2f} (pairs {', '.join(f'{r:.2f}' for r in v['ratios_no_combiner'])})")
    if 'ratio_free_composition' in v:
        print(f"  dual side, the composition free (the combiner's other work alone): wall median "
              f"{v['wall_dual_free_composition_median_s']:.2f} s "
              f"({', '.join(f'{w:.2f}' for w in v['wall_dual_free_composition_s'])}); / one side: median "
              f"x{v['ratio_free_composition']:.2f} (pairs {', '.join(f'{r:.2f}' for r in v['ratios_free_composition'])})")


def _print_view_cost(v: dict) -> None:
    print(f"bench graph --view (paper_a, accelerated, {v['sim_s']:.0f} s simulated, {v['repeats']} runs each, "
          "alternating; the view writing every channel to MCAP)")
    print(f"  without the view: real-time factor best {v['rtf_without_best']:.1f}, median "
          f"{v['rtf_without_median']:.1f} ({', '.join(f'{r:.1f}' for r in v['rtf_without'])})")
    print(f"  with the view:    real-time factor best {v['rtf_with_best']:.1f}, median "
          f"{v['rtf_with_median']:.1f} ({', '.join(f'{r:.1f}' for r in v['rtf_with'])}); "
          f"{v['updates'][0]} updates (frames, scene, errors) and {v['nis_messages'][0]} NIS messages per run")
    print(f"  view cost: {100 * v['cost']:.1f} % of the accelerated real-time factor, best runs (goal <= "
          f"{100 * v['cost_goal']:.0f} %: {'met' if v['cost_goal_met'] else 'NOT met'}); medians "
          f"{100 * v['cost_median']:.1f} %; the visualizer's own callbacks {100 * v['busy_fraction']:.1f} % "
          "of the wall time")
    print(f"  process CPU per simulated second: {v['cpu_ms_per_sim_s_without']:.1f} ms without, "
          f"{v['cpu_ms_per_sim_s_with']:.1f} ms with the view (x{v['cpu_ratio']:.3f}; every thread, the SDK's too)")


_DEFAULT_REPEATS = 5             # --view-repeats, --dual-repeats


def _repeats(args: argparse.Namespace) -> None:
    """The mode options: each only with its mode (refused, not ignored, without it), repeats >= 1."""
    from insar_metrology.core.configtools import ConfigError

    for mode, options in (('view', ('view_repeats',)), ('dual', ('dual_repeats', 'dual_floor'))):
        given = [o for o in options if getattr(args, o) not in (None, False)]
        if given and not getattr(args, mode):
            names = ', '.join('--' + o.replace('_', '-') for o in given)
            raise ConfigError(f'{names}: only with --{mode}')
        key = f'{mode}_repeats'
        n = _DEFAULT_REPEATS if getattr(args, key) is None else getattr(args, key)
        if n < 1:
            raise ConfigError(f"--{key.replace('_', '-')}: must be >= 1, got {n}")
        setattr(args, key, n)


def bench_graph(args: argparse.Namespace) -> int:
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    _repeats(args)
    if args.view:
        v = view_cost(args.duration, args.view_repeats)
        if args.json:
            print(json.dumps({'view': v}, indent=2))
        else:
            _print_view_cost(v)
        return 0
    if args.dual:
        v = dual_cost(args.duration, args.dual_repeats, floor=args.dual_floor)
        if args.json:
            print(json.dumps({'dual': v}, indent=2))
        else:
            _print_dual_cost(v)
        return 0
    if args.refilter:
        r = refilter_cost()
        print(json.dumps({'refilter': r}, indent=2) if args.json else 'bench graph --refilter (paper_a)')
        if not args.json:
            print_refilter_cost(r)
        return 0
    res = {'rtf': [], 'latency': None, 'rates': []}
    for ex in ('events', 'single'):
        res['rtf'].append(_rtf(ex, args.duration))
    res['latency'] = _latency(args.latency_duration)
    res['chain'], res['vs_chain'] = _vs_chain(args.latency_duration, res['latency'])
    res['idle_penalty'] = _idle_penalty()
    with tempfile.TemporaryDirectory() as tmp:
        for rate in [float(r) for r in args.rates.split(',')]:
            res['rates'].append(_rate(rate, args.rate_duration, Path(tmp)))
    held = [r['rate_hz'] for r in res['rates'] if r['held']]
    res['highest_rate_held_hz'] = max(held) if held else 0.0
    res['refilter'] = refilter_cost()
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print('bench graph (paper_a)')
    for r in res['rtf']:
        print(f"  accelerated, {r['executor']:6s} executor: {r['sim_s']:.0f} s simulated in "
              f"{r['wall_s']:.2f} s -> real-time factor {r['real_time_factor']:.1f} (drops {r['drops']})")
    lat = res['latency']
    print(f"  real time: latency stamp -> estimate over {lat['estimates']} estimates: "
          f"p50 {lat['p50_ms']:.3f} ms, p99 {lat['p99_ms']:.3f} ms (after the first second "
          f"{lat['p99_steady_ms']:.3f} ms), max {lat['max_ms']:.3f} ms; of which the estimator "
          f"(last part taken -> publication) p50 {lat['processing_p50_ms']:.3f} ms, "
          f"p99 {lat['processing_p99_ms']:.3f} ms")
    ch, vs = res['chain'], res['vs_chain']
    print(f"  bare relay chain (same hops, types, QoS, rate, executor, process; no computation) over "
          f"{ch['estimates']} steps: stamp -> estimate p50 {ch['p50_ms']:.3f} ms, p99 {ch['p99_ms']:.3f} ms "
          f"(receipt at the end p50 {ch['receipt_p50_ms']:.3f}, p99 {ch['receipt_p99_ms']:.3f} ms; "
          f"estimator hop p99 {ch['processing_p99_ms']:.3f} ms; drops {ch['drops']})")
    print(f"  graph / bare chain: p50 x{vs['p50_ratio']:.2f}, p99 x{vs['p99_ratio']:.2f} (goal <= "
          f"x{vs['p99_ratio_goal']}: {'met' if vs['p99_ratio_goal_met'] else 'NOT met'}); estimator's "
          f"own share p99 {vs['estimator_share_p99_ms']:.3f} ms (goal <= {vs['estimator_share_goal_ms']} ms: "
          f"{'met' if vs['estimator_share_goal_met'] else 'NOT met'})")
    pen = res['idle_penalty']
    print(f"  this machine: a 16x16 matmul takes {pen['warm_us']:.1f} us back to back, "
          f"{pen['after_50ms_sleep_us']:.1f} us right after a 50 ms sleep (caches cold after idle)")
    print('  sensor rate (estimator alone, load in a second process):')
    for r in res['rates']:
        print(f"    {r['rate_hz']:7.0f} Hz: sent {r['sets_sent']} sets, fused {r['fused']}, drops {r['drops']}, "
              f"overruns {r['overruns']}, backlog {r['backlog']}, latency p50 {r['latency_p50_ms']:.3f} "
              f"ms, p99 {r['latency_p99_ms']:.3f} ms (after 1 s {r['latency_p99_steady_ms']:.3f} ms; "
              f"estimator p50 {r['processing_p50_ms']:.3f}, p99 {r['processing_p99_ms']:.3f} ms) -> "
              f"{'held' if r['held'] else 'NOT held'}")
    print(f"  highest rate held with zero drops: {res['highest_rate_held_hz']:.0f} Hz")
    print_refilter_cost(res['refilter'])
    return 0


def add_bench_graph(bench_subparsers: SubParsers) -> None:
    b = bench_subparsers.add_parser('graph', help='ROS graph: real-time factor, latency, max rate')
    b.add_argument('--duration', type=float, default=100.0, help='accelerated run [s of sim time]')
    b.add_argument('--latency-duration', type=float, default=10.0, help='real-time run [s]')
    b.add_argument('--rates', default='20,100,500,1000,1500', help='sensor rates to try [Hz] (20: paper_a)')
    b.add_argument('--rate-duration', type=float, default=3.0, help='seconds per rate')
    b.add_argument('--view', action='store_true',
                   help="only the live view's cost: accelerated real-time factor without and with it")
    b.add_argument('--refilter', action='store_true',
                   help='only the out-of-sequence figures (the fusion engine alone, no ROS)')
    b.add_argument('--view-repeats', type=int, default=None,
                   help=f'--view: runs of each kind (alternating; default {_DEFAULT_REPEATS})')
    b.add_argument('--dual', action='store_true',
                   help="only the dual-side graph's cost: its accelerated wall time over one side's (issue #16)")
    b.add_argument('--dual-repeats', type=int, default=None,
                   help=f'--dual: runs of each kind (alternating; default {_DEFAULT_REPEATS})')
    b.add_argument('--dual-floor', action='store_true',
                   help='--dual: also the dual-side graph with a free composition (the floor of the '
                        "combiner's other work)")
    b.add_argument('--json', action='store_true')
    b.set_defaults(func=bench_graph)
