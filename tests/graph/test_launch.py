"""
The launcher (``insar_metrology.graph.launch``): the scenario loaded once with typed overrides,
given to the nodes as typed parameters (the same configuration as ``--params-file``), and nodes
that keep no per-step containers (issue #13 item 6: the run reads the topics instead).
"""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip('rclpy')

from insar_metrology.core.config import load_scenario  # noqa: E402
from insar_metrology.core.configtools import ConfigError  # noqa: E402
from insar_metrology.core.faults import _ONSET_SPAN  # noqa: E402
from insar_metrology.graph.launch import Graph, run_config, scenario_parameters, split_param_args  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
PAPER_A, SRTM = ROOT / 'config' / 'paper_a.yaml', ROOT / 'config' / 'srtm.yaml'


# ------------------------------------------------------------------------- configuration
def test_split_param_args_reads_values_as_yaml():
    params, rest = split_param_args(['--ros-args', '-p', 'simulation.settle_s:=1.0', '--log-level', 'warn',
                                     '--param', 'graph.max_inflight_steps:=2', '-p', 'name:=x'])
    assert params == {'simulation.settle_s': 1.0, 'graph.max_inflight_steps': 2, 'name': 'x'}
    assert rest == ['--log-level', 'warn']
    with pytest.raises(ValueError, match=r"-p 'simulation\.seed=3': expected KEY:=VALUE"):
        split_param_args(['-p', 'simulation.seed=3'])


def test_run_config_applies_the_overrides_together_and_names_a_bad_key():
    file = load_scenario(PAPER_A)
    # settle_s 1 < duration 2 only together (one at a time, 20 >= 2 would be refused)
    cfg = run_config(str(PAPER_A), seed=7, duration=2.0, params={'simulation.settle_s': 1.0})
    assert (cfg.simulation.seed, cfg.simulation.duration_s, cfg.simulation.settle_s) == (7, 2.0, 1.0)
    assert cfg.graph.clock == 'accelerated' and cfg.graph.max_inflight_steps == 2      # allowed window
    assert cfg.geometry == file.geometry and cfg.mast == file.mast
    assert run_config(str(PAPER_A), max_inflight_steps=0).graph.max_inflight_steps == 0
    rt = run_config(str(PAPER_A), realtime=True)
    assert rt.graph.clock == 'realtime' and rt.graph.max_inflight_steps == file.graph.max_inflight_steps
    with pytest.raises(ConfigError, match=r'paper_a\.yaml \(overrides\): simulation\.settle_s: 20\.0 must be below '
                                          r'simulation\.duration_s 2\.0'):
        run_config(str(PAPER_A), duration=2.0)
    with pytest.raises(ConfigError, match=r'\(overrides\): simulation\.dt_s: expected float'):
        run_config(str(PAPER_A), params={'simulation.dt_s': 'fast'})
    with pytest.raises(ConfigError, match=r'\(overrides\): simulation\.dt_s\.x: unknown key'):
        run_config(str(PAPER_A), params={'simulation.dt_s.x': 1.0})


def _declared(args: list[str] | None, overrides: list | None, name: str):
    from rclpy.node import Node

    from insar_metrology.nodes.params import declare_scenario

    ctx = rclpy.Context()
    rclpy.init(args=args, context=ctx, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        node = Node(name, context=ctx, parameter_overrides=overrides)
        try:
            return declare_scenario(node)
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


@pytest.mark.parametrize('path', [PAPER_A, SRTM])
def test_typed_parameters_give_the_nodes_the_params_file_scenario(path):
    """
    ``scenario_parameters`` (in process) and ``--params-file`` (``ros2 run``) declare the same
    scenario on the estimator, srtm's ``estimator:`` block (the EKF) included; and the typed
    overrides arrive unchanged.
    """
    cfg = load_scenario(path)
    from_file = _declared(['--ros-args', '--params-file', str(path)], None, 'estimator')
    typed = _declared(['--ros-args'], scenario_parameters(cfg), 'estimator')
    assert typed == from_file == cfg
    assert typed.filter.kind == ('ekf' if path == SRTM else 'kf')
    run = run_config(str(path), seed=11, duration=3.5, params={'simulation.settle_s': 0.5,
                                                                'geometry.m_ics_m': [0.0, 59.5, 0.25]})
    assert _declared(['--ros-args'], scenario_parameters(run), 'mast_dynamics') == run


# ------------------------------------------------------------------------- no history
def _sizes(obj, path: str, out: dict, seen: set, depth: int = 0) -> None:
    """Sizes of every container reachable from ``obj``'s attributes (our own objects, 4 levels)."""
    items = vars(obj).items() if hasattr(obj, '__dict__') else ()
    for name, value in items:
        if id(value) in seen:
            continue
        seen.add(id(value))
        key = f'{path}.{name}'
        if isinstance(value, (list, tuple, dict, set, frozenset, collections.deque, bytes, bytearray)):
            out[key] = len(value)
            inner = value.values() if isinstance(value, dict) else value
            if not isinstance(value, (bytes, bytearray)) and depth < 4:
                for i, v in enumerate(list(inner)[:64]):
                    if type(v).__module__.startswith('insar_metrology'):
                        _sizes(v, f'{key}[{i}]', out, seen, depth + 1)
        elif isinstance(value, np.ndarray):
            out[key] = value.size
        elif type(value).__module__.startswith('insar_metrology') and depth < 4:
            _sizes(value, key, out, seen, depth + 1)


def _run_and_measure(duration: float) -> tuple[dict, dict, int]:
    cfg = run_config(str(PAPER_A), duration=duration, params={'simulation.settle_s': 1.0})
    with Graph(cfg) as graph:
        run = graph.run(timeout_s=120.0)
        nodes, monitor = {}, {}
        for node in graph.graph_nodes:
            _sizes(node, node.get_name(), nodes, set())
        _sizes(graph.monitor, 'run_monitor', monitor, set())
    return nodes, monitor, len(run.estimates)


def test_nodes_hold_no_per_step_containers():
    """
    After 5 s and 20 s of the graph (100 and 400 steps), every list, dict, deque, set and array
    reachable from the four nodes has the same size, up to a few entries (pending sets, a bounded
    cache): nothing grows with the run.  The monitor, which records the run, does grow (the measure sees growth).
    """
    short, short_monitor, n_short = _run_and_measure(5.0)
    long, long_monitor, n_long = _run_and_measure(20.0)
    assert (n_short, n_long) == (100, 400)
    assert short.keys() == long.keys() and len(long) > 50, sorted(set(short) ^ set(long))
    # measured: only the mast model's Phi/Q cache by time step (8 -> 10 entries; at most 256);
    # and, with fault detection (on by default), bounded by design: the roll-back history of the
    # last filter.fault_rollback_window sets and each sensor monitor's last samples (a deque)
    f = load_scenario(PAPER_A).filter
    bounded = {'estimator.engine._history': f.fault_rollback_window,
               **{f'estimator.engine.monitors[{i}].recent': 512 + f.fault_recovery_window for i in (0, 1)},
               # and the values each statistic took since it last restarted (the ramp onset's)
               **{f'estimator.engine.monitors[{i}].{h}': _ONSET_SPAN for i in (0, 1) for h in ('_hist', '_mhist')}}
    grown = {k: (short[k], long[k]) for k in long
             if long[k] > short[k] + 4 and not long[k] <= bounded.get(k, -1)}
    assert not grown, grown
    assert long['estimator.fused_sets'] == 0                 # flushed at the end of the run
    assert long_monitor['run_monitor._baseline'] - short_monitor['run_monitor._baseline'] == 300
