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

**Several sides** (issue #16: ``config/dual_side_live.yaml``, :func:`run_dual_config`): each side
is the same four nodes, unchanged, under its own namespace (``/side1``, ``/side2``; the side's
scenario as its typed parameters), with its own run monitor, plus the ``star_sensor`` and the
``baseline_combiner`` (root namespace; :func:`combiner_parameters`; with its own monitor,
:class:`~.monitor.DualMonitor`) and, on the accelerated clock, ``sim_clock`` (:mod:`.sync`): the one ``/clock``
source and the joint flow control (each mast's ``/clock`` and flow input are remapped onto it,
so every mast waits for every side's estimator).  Graph integrity pins every input onto the
publishers of its own side; node names repeat across namespaces, never within one
(:func:`~insar_metrology.core.integrity.node_clashes` compares fully qualified names).  The run
is a :class:`DualRun`: one :class:`~insar_metrology.metrics.GraphRun` per side and the combiner's
outputs (:meth:`Graph.combiner_report`; the figures against the truth: :mod:`.dual`).  ``--bag``
records every side's contract topics, ``attitude/body`` and ``dual/*``
(:func:`~insar_metrology.nodes.topics.dual_contract_topics`), with :func:`dual_custom_data`.
"""

from __future__ import annotations

import dataclasses
import gc
import os
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Mapping

from insar_metrology.core.config import DualSideScenario
from insar_metrology.metrics import GraphRun

if TYPE_CHECKING:
    from rclpy.context import Context
    from rclpy.executors import Executor
    from rclpy.parameter import Parameter

    from insar_metrology.core.config import ScenarioConfig
    from insar_metrology.view.config import ViewConfig

__all__ = ['Graph', 'Side', 'DualRun', 'combiner_parameters', 'dual_custom_data', 'default_executor', 'make_executor', 'run_config', 'run_dual_config',
           'run_graph', 'scenario_parameters', 'star_sensor_parameters', 'split_param_args']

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


def run_dual_config(config: str, *, seed: int | None = None, duration: float | None = None,
                    realtime: bool = False, max_inflight_steps: int | None = None,
                    params: Mapping[str, Any] | None = None) -> DualSideScenario:
    """
    The scenario of a dual-side run (:func:`~insar_metrology.core.config.load_dual_side_live`),
    with the overrides of :func:`run_config` (``seed`` is the file's run seed; ``duration``, the
    clock and the flow-control window apply to every side; ``params``: dotted keys, ``<side>.<key>``
    for one side).  The accelerated window is one step less than the smallest any side allows (at
    least 1): ``/clock`` reaches an estimator through sim_clock, one hop later than in a single
    side's graph, so the estimator's clock at the arrival of a set's first part can be a step behind
    its stamp, and the window leaves that step to it (:mod:`.sync`).  The star sensor's true
    attitude is the geometry file's ``s_in_o`` (:func:`insar_metrology.budget.geometry.load_dual_side`)
    and its seed the run seed.
    """
    from insar_metrology.budget.geometry import load_dual_side
    from insar_metrology.core.config import allowed_inflight_steps, load_dual_side_live
    from insar_metrology.core.frames import rotvec_from_dcm

    typed: dict[str, Any] = {'graph.clock': 'realtime' if realtime else 'accelerated'}
    if seed is not None:
        typed['seed'] = int(seed)
    if duration is not None:
        typed['simulation.duration_s'] = float(duration)
    typed.update(params or {})
    live = load_dual_side_live(config, typed)
    if not realtime and not any(k.endswith('graph.max_inflight_steps') for k in typed):
        window = (max(1, min(allowed_inflight_steps(c) for _, c in live.sides) - 1) if max_inflight_steps is None
                  else int(max_inflight_steps))
        live = load_dual_side_live(config, {**typed, 'graph.max_inflight_steps': window})
    s_in_o = load_dual_side(live.geometry_path).s_in_o
    rotvec = tuple(float(v) for v in rotvec_from_dcm(s_in_o.dcm_child_from_parent()))
    star = dataclasses.replace(live.config.star_sensor, rotvec_s_from_o_rad=rotvec, seed=live.config.seed)
    return dataclasses.replace(live, config=dataclasses.replace(live.config, star_sensor=star))


def star_sensor_parameters(star: Any) -> list[Parameter]:
    """The ``star_sensor.*`` parameters of a :class:`~insar_metrology.core.config.StarSensorConfig`."""
    from rclpy.parameter import Parameter

    from insar_metrology.core.configtools import field_specs
    from insar_metrology.nodes.star_sensor import PREFIX

    kinds = {bool: Parameter.Type.BOOL, int: Parameter.Type.INTEGER, float: Parameter.Type.DOUBLE,
             str: Parameter.Type.STRING}
    out = []
    for name, tp, _, _ in field_specs(type(star)):
        value = getattr(star, name)
        if tp in kinds:
            out.append(Parameter(f'{PREFIX}.{name}', kinds[tp], value))
        else:
            out.append(Parameter(f'{PREFIX}.{name}', Parameter.Type.DOUBLE_ARRAY, [float(v) for v in value]))
    return out


def combiner_parameters(live: DualSideScenario, *, realtime: bool = False) -> list[Parameter]:
    """
    The ``combiner.*`` parameters of the dual-side graph's ``baseline_combiner``: the file's
    ``combiner:`` block (:class:`~insar_metrology.core.config.CombinerConfig`), its geometry file,
    the two sides' namespaces (the side names, file order: side 1 is the +Y arm) and nominal
    baseline lengths (each side's ``|geometry.m_ics_m|``; the nominal ``M`` must agree), and its
    time: on the accelerated clock the newest stamp of its inputs (``combiner.clock: stamps``: the
    inputs are stamped on the sim clock, which then needs no ``/clock`` subscription of its own;
    ``use_sim_time`` stays false), in real time the node's (wall) clock.  The node's other settings
    keep their defaults (:class:`~insar_metrology.nodes.baseline_combiner.CombinerNodeConfig`).
    """
    from rclpy.parameter import Parameter

    from insar_metrology.core.configtools import field_specs
    from insar_metrology.nodes.baseline_combiner import CLOCK_NODE, CLOCK_STAMPS, PREFIX

    kinds = {bool: Parameter.Type.BOOL, int: Parameter.Type.INTEGER, float: Parameter.Type.DOUBLE,
             str: Parameter.Type.STRING}
    comb = live.config.combiner
    out = [Parameter(f'{PREFIX}.{name}', kinds[tp], getattr(comb, name)) for name, tp, _, _ in field_specs(type(comb))]
    import numpy as np

    from insar_metrology.core.configtools import ConfigError
    from insar_metrology.core.estimator import FilterModel

    (n1, c1), (n2, c2) = live.sides
    g1, g2 = FilterModel.from_config(c1).geom, FilterModel.from_config(c2).geom
    if np.max(np.abs(np.asarray(g1.M) - np.asarray(g2.M))) > 1e-12:
        raise ConfigError(f'{live.source}: sides.{n2}.geometry: its nominal M differs from side {n1}\'s (the '
                          'combiner takes one nominal M from the scenario parameters)')
    S, D = Parameter.Type.STRING, Parameter.Type.DOUBLE
    out += [Parameter(f'{PREFIX}.geometry_file', S, live.geometry_path),
            Parameter(f'{PREFIX}.side1_namespace', S, n1), Parameter(f'{PREFIX}.side2_namespace', S, n2),
            Parameter(f'{PREFIX}.side1_mast_length_m', D, float(np.linalg.norm(g1.m))),
            Parameter(f'{PREFIX}.side2_mast_length_m', D, float(np.linalg.norm(g2.m))),
            Parameter(f'{PREFIX}.clock', S, CLOCK_NODE if realtime else CLOCK_STAMPS)]
    return out


def dual_custom_data(live: DualSideScenario) -> dict[str, str]:
    """
    The bag ``custom_data`` of a dual-side run: ``insar_metrology.scenario`` (the file's name),
    ``insar_metrology.seed`` (the run seed), ``insar_metrology.config``: YAML of ``{dual_side_live:
    <the typed top level, with the star sensor's true attitude and seed>, geometry: <the geometry
    file's path>, sides: {<name>: <that side's whole validated scenario>}}``, and per side
    ``insar_metrology.config.<name>``: the side's scenario alone (as a single side's bag carries it).
    """
    from insar_metrology.bag.layout import CONFIG_KEY, SCENARIO_KEY, SEED_KEY
    from insar_metrology.core.configtools import dump_yaml, to_mapping

    out = {CONFIG_KEY: dump_yaml({'dual_side_live': to_mapping(live.config), 'geometry': live.geometry_path,
                                  'sides': {name: to_mapping(c) for name, c in live.sides}}),
           SEED_KEY: str(live.config.seed), SCENARIO_KEY: live.config.name}
    for name, c in live.sides:
        out[f'{CONFIG_KEY}.{name}'] = dump_yaml(to_mapping(c))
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


class Side:
    """
    One side of a graph: its scenario, namespace and nodes (mast_dynamics, camera,
    laser_rangefinder, estimator; :attr:`monitor`, its run monitor).  A single-side graph has one,
    named '' in the root namespace.
    """

    def __init__(self, name: str, cfg: ScenarioConfig, namespace: str = '/') -> None:
        self.name, self.cfg, self.namespace = name, cfg, namespace
        self.mast = self.camera = self.laser = self.estimator = self.monitor = None

    @property
    def graph_nodes(self) -> list:
        """The side's four nodes (mast_dynamics, camera, laser_rangefinder, estimator)."""
        return [self.mast, self.camera, self.laser, self.estimator]

    @property
    def flow(self) -> bool:
        """Accelerated flow control: the mast waits for estimates."""
        return self.cfg.graph.max_inflight_steps > 0 and self.cfg.graph.clock == 'accelerated'

    def finished(self) -> bool:
        """The mast has published its last step and the estimator has fused it."""
        m = self.mast
        return m.done and m.last_stamp_ns >= 0 and self.estimator.last_fused_ns >= m.last_stamp_ns

    def drained(self) -> bool:
        """The side's monitor (and, with flow control, its mast) has every message the counters say was published."""
        mon, mast, est = self.monitor, self.mast, self.estimator
        return (mon.truth_received >= mast.published and mon.estimates_received >= est.published
                and mon.diagnostics_received >= est.diagnostics_published
                and (not self.flow or mast.received_estimates >= est.published))


@dataclass
class DualRun:
    """
    What a multi-side graph run produced: one :class:`GraphRun` per side (its own truth, estimates,
    counts, drops and integrity findings), the star sensor's and sim_clock's counters, and every
    integrity finding of the graph.
    """

    live: DualSideScenario
    sides: dict = field(default_factory=dict)            # side name -> GraphRun
    wall_s: float = 0.0
    sim_s: float = 0.0
    interrupted: bool = False
    star_sensor: dict = field(default_factory=dict)
    sim_clock: dict = field(default_factory=dict)
    integrity: list = field(default_factory=list)
    combiner: dict = field(default_factory=dict)         # Graph.combiner_report (empty: no combiner)
    bag: str | None = None
    recording: object = None                             # the recorder's summary (run --bag)
    drops: dict = field(default_factory=dict)            # the graph's own: 'recorder' with --bag

    @property
    def cfg(self) -> DualSideScenario:
        return self.live


class Graph:
    """
    The nodes of one run, in their own context and executor (a context manager: ``with
    Graph(cfg) as g: run = g.run()``; leaving it destroys the nodes and shuts the context down).

    :param cfg: the scenario (:func:`run_config`), or a dual-side scenario (:func:`run_dual_config`):
        then every side runs under its namespace, with the star sensor (and ``sim_clock`` on the
        accelerated clock), and :meth:`run` returns a :class:`DualRun`.
    :param ros_args: further ROS arguments for the context (no ``-p``: see :func:`split_param_args`).
    :param view: serve the live Foxglove view (the ``visualizer`` node, :attr:`visualizer`) with these
        settings; None: no view.
    :param pin: pin every node's inputs (and the monitor) onto the publishers of this graph
        (:meth:`_pin_inputs`); False: the nodes lock on by the rules of
        :mod:`insar_metrology.core.integrity`, as separate processes (``ros2 run``) do.
    :param combiner: a dual-side graph (two sides) runs the ``baseline_combiner`` (and its monitor);
        False: without it (``bench graph --dual`` measures its share).
    """

    def __init__(self, cfg: ScenarioConfig | DualSideScenario, *, bag: str | None = None,
                 executor_kind: str | None = None, ros_args: list[str] | None = None,
                 view: ViewConfig | None = None, pin: bool = True, combiner: bool = True) -> None:
        import rclpy

        from insar_metrology.nodes.common import check_security

        check_security()
        self.cfg = cfg
        self.live = cfg if isinstance(cfg, DualSideScenario) else None
        if self.live is not None:
            if view is not None:
                from insar_metrology.core.configtools import ConfigError
                raise ConfigError(f'{cfg.source}: a dual-side run serves no live view yet (--view: one side\'s '
                                  'visualizer; issue #16)')
            self.sides = [Side(name, c, f'/{name}') for name, c in self.live.sides]
        else:
            self.sides = [Side('', cfg)]
        self.realtime = self.sides[0].cfg.graph.clock == 'realtime'
        self.bag = None if bag is None else str(bag)
        self.context = rclpy.Context()
        rclpy.init(args=['--ros-args', *(ros_args or [])], context=self.context,
                   signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self.nodes: list = []
        self.recorder = None
        self.view_cfg = view
        self.visualizer = None
        self.star_sensor = None
        self.combiner = None
        self.dual_monitor = None
        self.sync = None
        self.pin = pin
        self.with_combiner = combiner
        self.executor = make_executor(executor_kind or default_executor(self.realtime), self.context)
        try:
            self._create_nodes()
        except BaseException:
            self.close()
            raise

    # the single-side graph's nodes (the first side's in a multi-side graph)
    mast = property(lambda self: self.sides[0].mast)
    camera = property(lambda self: self.sides[0].camera)
    laser = property(lambda self: self.sides[0].laser)
    estimator = property(lambda self: self.sides[0].estimator)
    monitor = property(lambda self: self.sides[0].monitor)

    def _create_side(self, side: Side) -> None:
        from rclpy.parameter import Parameter

        from insar_metrology.nodes.camera import CameraNode
        from insar_metrology.nodes.common import DUAL_SIDE_TOPICS, TOPICS
        from insar_metrology.nodes.estimator import EstimatorNode
        from insar_metrology.nodes.laser_rangefinder import LaserRangefinderNode
        from insar_metrology.nodes.mast_dynamics import MastDynamicsNode

        ctx, params = self.context, scenario_parameters(side.cfg)
        sim_time = [] if self.realtime else [Parameter('use_sim_time', Parameter.Type.BOOL, True)]
        where = {} if self.live is None else {'namespace': side.namespace}
        remaps = None
        if self.live is not None and not self.realtime:     # sim_clock drives /clock and the flow
            remaps = ['--ros-args', '-r', f"{DUAL_SIDE_TOPICS['clock']}:={DUAL_SIDE_TOPICS['side_clock']}",
                      '-r', f"{TOPICS['baseline']}:={DUAL_SIDE_TOPICS['flow']}"]
        side.mast = MastDynamicsNode(context=ctx, parameter_overrides=params, cli_args=remaps, **where)
        self.nodes.append(side.mast)
        side.camera = CameraNode(context=ctx, parameter_overrides=params, **where)
        self.nodes.append(side.camera)
        side.laser = LaserRangefinderNode(context=ctx, parameter_overrides=params, **where)
        self.nodes.append(side.laser)
        side.estimator = EstimatorNode(context=ctx, parameter_overrides=params + sim_time, **where)
        self.nodes.append(side.estimator)

    def _create_nodes(self) -> None:
        from rclpy.parameter import Parameter

        from insar_metrology.graph.monitor import RunMonitor

        ctx = self.context
        for side in self.sides:
            self._create_side(side)
        if self.live is not None:
            from insar_metrology.nodes.star_sensor import StarSensorNode
            first = self.sides[0].cfg
            sim_time = [] if self.realtime else [Parameter('use_sim_time', Parameter.Type.BOOL, True)]
            self.star_sensor = StarSensorNode(context=ctx, parameter_overrides=(
                star_sensor_parameters(self.live.config.star_sensor)
                + scenario_parameters(dataclasses.replace(first, name=self.live.config.name)) + sim_time))
            self.nodes.append(self.star_sensor)
            if len(self.sides) == 2 and self.with_combiner:
                from insar_metrology.nodes.baseline_combiner import BaselineCombinerNode
                self.combiner = BaselineCombinerNode(context=ctx, parameter_overrides=(
                    combiner_parameters(self.live, realtime=self.realtime)
                    + scenario_parameters(dataclasses.replace(first, name=self.live.config.name))))
                self.nodes.append(self.combiner)
            if not self.realtime:
                from insar_metrology.graph.sync import SideSync
                self.sync = SideSync([s.namespace for s in self.sides], first.graph.qos_depth,
                                     first.graph.flow_stall_s, context=ctx)
                self.nodes.append(self.sync)
        for side in self.sides:
            pins = self._pin_side(side) if self.pin else None
            where = {} if self.live is None else {'namespace': side.namespace}
            side.monitor = RunMonitor(side.cfg.graph.qos_depth, receipt_times=self.realtime, context=ctx,
                                      pins=pins, **where)
            self.nodes.append(side.monitor)
        if self.combiner is not None:
            from insar_metrology.graph.monitor import DualMonitor
            from insar_metrology.nodes.attributed import publisher_gid
            pins = ({'baseline': publisher_gid(self.combiner.pub), 'diagnostics': publisher_gid(self.combiner.diag_pub)}
                    if self.pin else None)
            self.dual_monitor = DualMonitor(self.sides[0].cfg.graph.qos_depth, pins=pins, context=ctx)
            self.nodes.append(self.dual_monitor)
        if self.pin:
            self._pin_shared()
        if self.bag:
            from insar_metrology.bag import RecorderConfig
            from insar_metrology.bag.layout import scenario_custom_data
            from insar_metrology.nodes.recorder import RecorderNode
            from insar_metrology.nodes.topics import contract_topics, dual_contract_topics
            if self.live is None:
                topics, custom = contract_topics(), scenario_custom_data(self.cfg)
            else:
                topics, custom = dual_contract_topics([s.namespace for s in self.sides]), dual_custom_data(self.live)
            self.recorder = RecorderNode(RecorderConfig(output=self.bag, topics=tuple(topics)),
                                         context=ctx, node_name='recorder', custom_data=custom)
            self.nodes.append(self.recorder)
        if self.view_cfg is not None:
            from insar_metrology.nodes.visualizer import VisualizerNode
            self.visualizer = VisualizerNode(view=self.view_cfg, context=ctx,
                                             parameter_overrides=scenario_parameters(self.cfg))
            self.nodes.append(self.visualizer)
        for n in self.nodes:
            self.executor.add_node(n)

    def _pin_inputs(self) -> dict[str, bytes]:
        """The single-side graph's pins (:meth:`_pin_side` of its one side)."""
        return self._pin_side(self.sides[0])

    def _pin_side(self, side: Side) -> dict[str, bytes]:
        """
        Graph integrity: pin every input of ``side``'s nodes onto the publishers of that side (a
        second graph on the domain, another side, or an injector, is then never fused, only
        reported); the side's monitor's pins (stream -> GID) are returned.  The estimator's
        ``/clock`` and the mast's flow input are pinned onto ``sim_clock`` in a multi-side graph
        (:meth:`_pin_shared`).
        """
        from insar_metrology.nodes.attributed import publisher_gid
        from insar_metrology.nodes.common import LED_TOPICS, TOPICS

        mast, camera, laser, estimator = side.graph_nodes
        truth = publisher_gid(mast.pub)
        for sensor in (camera, laser):
            sensor.integrity.pin(TOPICS['truth_pose'], truth)
        for topic, pub in zip(LED_TOPICS, camera.pubs):
            estimator.integrity.pin(topic, publisher_gid(pub))
        estimator.integrity.pin(TOPICS['laser'], publisher_gid(laser.pub))
        baseline = publisher_gid(estimator.pub)
        if self.sync is None:
            if mast.accelerated:                              # the estimator's sim time
                estimator.integrity.pin(TOPICS['clock'], publisher_gid(mast.clock_pub))
            if mast.integrity.monitor.inputs:                 # flow control: mast subscribes baseline
                mast.integrity.pin(TOPICS['baseline'], baseline)
        return {'truth': truth, 'baseline': baseline, 'diagnostics': publisher_gid(estimator.diag_pub)}

    def _pin_shared(self) -> None:
        """Multi-side: the estimators' and the star sensor's /clock, the masts' flow, sim_clock's inputs."""
        from insar_metrology.nodes.attributed import publisher_gid
        from insar_metrology.nodes.common import DUAL_SIDE_TOPICS, TOPICS

        if self.combiner is not None:
            c = self.combiner
            for i, side in enumerate(self.sides, start=1):
                c.integrity.pin(c.topics[f'side{i}'], publisher_gid(side.estimator.pub))
                c.integrity.pin(c.topics[f'side{i}_diagnostics'], publisher_gid(side.estimator.diag_pub))
            c.integrity.pin(c.topics['attitude'], publisher_gid(self.star_sensor.pub))
        if self.sync is None:
            return
        clock = publisher_gid(self.sync.clock_pub)
        self.star_sensor.integrity.pin(DUAL_SIDE_TOPICS['clock'], clock)
        if self.combiner is not None and DUAL_SIDE_TOPICS['clock'] in self.combiner.integrity.monitor.inputs:
            self.combiner.integrity.pin(DUAL_SIDE_TOPICS['clock'], clock)      # a combiner on the node clock
        for side in self.sides:
            side.estimator.integrity.pin(DUAL_SIDE_TOPICS['clock'], clock)
            if side.mast.integrity.monitor.inputs:
                side.mast.integrity.pin(TOPICS['baseline'], publisher_gid(self.sync.flow_pubs[side.namespace]))
            self.sync.pin(side.mast.clock_pub.topic_name, side.mast.clock_pub)
            self.sync.pin(side.estimator.pub.topic_name, side.estimator.pub)

    def _name(self, node: Any) -> str:
        """A node as the findings name it: its name (single side), its full name (several sides)."""
        from insar_metrology.core.integrity import full_name

        return node.get_name() if self.live is None else full_name(node.get_name(), node.get_namespace())

    def side_findings(self, side: Side) -> list[str]:
        """The graph integrity findings of ``side``'s nodes and its monitor (:meth:`integrity_findings`)."""
        from insar_metrology.nodes.common import TOPICS

        out: list[str] = []
        for node in side.graph_nodes:
            out += self._node_findings(node)
        topics = {'truth': TOPICS['truth_pose'], 'baseline': TOPICS['baseline'], 'diagnostics': TOPICS['diagnostics']}
        prefix = '' if self.live is None else f'{side.namespace}/'
        for stream, n in sorted(side.monitor.foreign.items()):
            if n:
                gids = ', '.join(sorted(g.hex() for g in side.monitor.foreign_gids[stream]))
                out.append(f'{self._name(side.monitor)}: {prefix}{topics[stream]}: {n} messages of publishers '
                           f'not of this graph (gid {gids}): not used')
        return out

    def _node_findings(self, node: Any) -> list[str]:
        node.integrity.refresh()
        node.integrity.reasons()
        return [f'{self._name(node)}: {r}' for r in node.integrity.monitor.history.values()]

    def integrity_findings(self) -> list[str]:
        """
        Every graph integrity finding of the run: what each node found at any time
        (:attr:`IntegrityMonitor.history`, after a last look at the graph now) and the messages of
        publishers not of this graph the monitors (and sim_clock) received.
        """
        out: list[str] = []
        for side in self.sides:
            out += self.side_findings(side)
        if self.star_sensor is not None:
            out += self._node_findings(self.star_sensor)
        if self.combiner is not None:
            out += self._node_findings(self.combiner)
        if self.dual_monitor is not None:
            for stream, n in sorted(self.dual_monitor.foreign.items()):
                if n:
                    out.append(f'/run_monitor: {self.dual_monitor.topics[stream]}: {n} messages of publishers '
                               'not of this graph: not used')
        if self.sync is not None:
            for topic, n in sorted(self.sync.foreign.items()):
                if n:
                    gids = ', '.join(sorted(g.hex() for g in self.sync.foreign_gids[topic]))
                    out.append(f'/sim_clock: {topic}: {n} messages of publishers not of this graph '
                               f'(gid {gids}): not used')
        return out

    @property
    def graph_nodes(self) -> list:
        """The nodes of the graph: each side's four (mast_dynamics, camera, laser_rangefinder, estimator)."""
        return [n for side in self.sides for n in side.graph_nodes]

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

    def _progress(self) -> tuple[int, int, float]:
        """(step, steps, sim s) of the side furthest behind."""
        mast = min((s.mast for s in self.sides), key=lambda m: m.k)
        return mast.k, mast.steps, mast.k * mast.dt_ns * 1e-9

    def run(self, *, progress: Callable[[int, int, float, float], None] | None = None,
            stop: threading.Event | None = None, timeout_s: float | None = None) -> GraphRun | DualRun:
        """
        Spin until every estimator has fused its side's last step (or ``stop`` is set), let the last
        messages reach the monitors, and report from them (:meth:`report`).

        :param progress: ``progress(step, steps, sim_s, wall_s)``, every 0.5 s of wall time and at the end.
        :raises TimeoutError: not finished within ``timeout_s`` of wall time.
        """
        # what exists now lives as long as the run: keep it out of the garbage collector's scans
        gc.collect()
        gc.freeze()
        t_wall = time.perf_counter()
        outcome = self._spin(t_wall, progress, stop, timeout_s)
        if outcome == 'timeout':
            where = ', '.join(f'{s.name or "graph"}: step {s.mast.k}/{s.mast.steps}, fused '
                              f'{s.estimator.last_fused_ns}' for s in self.sides)
            raise TimeoutError(f'graph run did not finish within {timeout_s} s ({where})')
        if outcome == 'stopped':                      # no new step while the last messages drain
            for side in self.sides:
                side.mast.timer.cancel()
        for side in self.sides:
            side.estimator.flush_diagnostics()        # the last sets' fused_sets
        if self.combiner is not None:
            self._drain_sides_to_combiner(wait_attitude=outcome != 'stopped')
            self.combiner.flush_diagnostics()
        self._drain()
        if self.visualizer is not None:
            self._drain_view()
        wall_s = time.perf_counter() - t_wall
        if progress is not None:
            progress(*self._progress(), wall_s)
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
        next_progress = t_wall
        deadline = None if timeout_s is None else t_wall + timeout_s

        def check_done() -> None:
            nonlocal next_progress
            if finished.done():
                return
            now = time.perf_counter()
            if progress is not None and now >= next_progress:
                progress(*self._progress(), now - t_wall)
                next_progress = now + 0.5
            if all(side.finished() for side in self.sides):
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

    def _drain_sides_to_combiner(self, wait_attitude: bool = True) -> None:
        """
        Spin until the combiner has every side estimate published and, on the accelerated clock, the
        star sensor has published its samples up to the last step (its timer may run after the
        estimators' last fuse) and the combiner has them: its last outputs.  At most _DRAIN_S.
        """
        c, star = self.combiner, self.star_sensor
        last_ns = max(s.mast.last_stamp_ns for s in self.sides)
        due_ns = (-1 if self.realtime or last_ns < 0 or not wait_attitude
                  else last_ns // star.period_ns * star.period_ns)

        def pending() -> bool:
            return (any(c.received[f'side{i}'] < s.estimator.published for i, s in enumerate(self.sides, start=1))
                    or star.last_stamp_ns < due_ns or c.received['attitude'] < star.published)

        t_end = time.perf_counter() + _DRAIN_S
        while pending() and time.perf_counter() < t_end and self.context.ok():
            self.executor.spin_once(timeout_sec=0.02)

    def _dual_drained(self) -> bool:
        mon, c = self.dual_monitor, self.combiner
        return mon is None or (mon.estimates_received >= c.published
                               and mon.diagnostics_received >= c.diagnostics_published)

    def _drain(self) -> None:
        """Spin until every monitor has every message the nodes' counters say was published."""
        t_end = time.perf_counter() + _DRAIN_S
        while not (all(side.drained() for side in self.sides) and self._dual_drained()) \
                and time.perf_counter() < t_end and self.context.ok():
            self.executor.spin_once(timeout_sec=0.02)

    def _drain_view(self) -> None:
        """Spin until the visualizer has the estimator's last diagnostics, then show the last estimate."""
        viz, est = self.visualizer, self.estimator
        t_end = time.perf_counter() + _DRAIN_S
        while viz.diagnostics_received < est.diagnostics_published and time.perf_counter() < t_end \
                and self.context.ok():
            self.executor.spin_once(timeout_sec=0.02)
        viz.flush()

    def report(self, *, interrupted: bool, wall_s: float) -> GraphRun | DualRun:
        """
        The :class:`GraphRun` (what the monitor received, and the nodes' message counters); several
        sides: the :class:`DualRun` of one :class:`GraphRun` per side.
        """
        if self.live is None:
            run = self.side_report(self.sides[0], interrupted=interrupted, wall_s=wall_s)
            run.integrity = self.integrity_findings()
            return run
        sides = {}
        for side in self.sides:
            sides[side.name] = self.side_report(side, interrupted=interrupted, wall_s=wall_s)
            sides[side.name].integrity = self.side_findings(side)
        star = self.star_sensor
        out = DualRun(live=self.live, sides=sides, wall_s=wall_s, interrupted=interrupted, bag=self.bag,
                      sim_s=min(r.sim_s for r in sides.values()),
                      star_sensor={'published': star.published, 'last_stamp_ns': star.last_stamp_ns,
                                   'skipped': star.skipped, 'rate_hz': star.star.rate_hz},
                      integrity=self.integrity_findings())
        if self.combiner is not None:
            out.combiner = self.combiner_report()
        if self.sync is not None:
            out.sim_clock = {'clocks_published': self.sync.clocks_published, 'clock_ns': self.sync.clock_ns,
                             'forwarded': {k.strip('/'): v for k, v in self.sync.forwarded.items()},
                             'stall_releases': self.sync.stall_releases}
        return out

    def combiner_report(self) -> dict:
        """
        What the dual monitor received from the combiner and the combiner's counters: ``estimates``
        (stamp [ns] -> (T_A1A2 [m] (3,), its 3x3 covariance [m^2], the 6x6 published)), ``diagnostics``
        (the values of every dual/diagnostics message, in order), ``published``, ``rejected``,
        ``not_paired``, ``callback_errors``, ``state`` and ``reason`` (the last), and what the run needs
        to compute the truth (:func:`insar_metrology.graph.dual.dual_metrics`): the placements and
        the composer.
        """
        from insar_metrology.core.integrity import shortfall

        c, mon = self.combiner, self.dual_monitor
        return {'estimates': mon.estimates(), 'diagnostics': list(mon.diagnostics), 'published': c.published,
                'diagnostics_published': c.diagnostics_published, 'rejected': dict(c.rejected),
                'not_paired': dict(c.not_paired), 'received': dict(c.received), 'callback_errors': c.callback_errors,
                'state': c.combiner.state, 'reason': c.combiner.reason, 'composer': c.combiner.composer,
                'settings': c.settings,
                'drops': {**{f'{c.topics[f"side{i}"]}->baseline_combiner':
                             shortfall(s.estimator.published, c.received[f'side{i}'])
                             for i, s in enumerate(self.sides, start=1)},
                          f'{c.topics["attitude"]}->baseline_combiner':
                              shortfall(self.star_sensor.published, c.received['attitude']),
                          f'{c.pub.topic_name.lstrip("/")}->run_monitor': shortfall(c.published, mon.estimates_received),
                          f'{c.diag_pub.topic_name.lstrip("/")}->run_monitor':
                              shortfall(c.diagnostics_published, mon.diagnostics_received)}}

    def side_report(self, side: Side, *, interrupted: bool, wall_s: float) -> GraphRun:
        """``side``'s :class:`GraphRun`: what its monitor received, and its nodes' message counters."""
        from insar_metrology.core.integrity import shortfall
        from insar_metrology.nodes.common import LED_TOPICS, TOPICS

        rec = side.monitor.recorded()
        mast, cam, las, est = side.graph_nodes
        truth, leds = TOPICS['truth_pose'], os.path.commonprefix(LED_TOPICS) + '*'
        laser, baseline = TOPICS['laser'], TOPICS['baseline']
        stamps = sorted(rec.estimates)
        run = GraphRun(cfg=side.cfg, truth=rec.truth, estimates=rec.estimates, nis=rec.nis,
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
            # several sides: through sim_clock's flow topic
            f'{baseline}->mast_dynamics': shortfall(est.published, mast.received_estimates) if side.flow else 0,
            f'{truth}->run_monitor': shortfall(mast.published, rec.counts[truth]),
            f'{baseline}->run_monitor': shortfall(est.published, rec.counts[baseline]),
            # a lost diagnostics message loses its batch of fused_sets (every set's NIS)
            f"{TOPICS['diagnostics']}->run_monitor": shortfall(est.diagnostics_published,
                                                               side.monitor.diagnostics_received),
        }
        run.drops['estimator_invalid'] = est.invalid['camera'] + est.invalid['laser']
        run.drops['estimator_too_late'] = sum(est.engine.too_late.values())    # older than filter.max_lag_s
        return run


def run_graph(config: str, *, seed: int | None = None, duration: float | None = None,
              realtime: bool = False, bag: str | None = None,
              progress: Callable[[int, int, float, float], None] | None = None,
              stop: threading.Event | None = None, extra_args: list[str] | None = None,
              params: Mapping[str, Any] | None = None, max_inflight_steps: int | None = None,
              timeout_s: float | None = None, executor_kind: str | None = None,
              view: ViewConfig | None = None) -> GraphRun | DualRun:
    """
    Run the graph of scenario file ``config`` until the estimator has fused the last step (or
    ``stop`` is set): :func:`run_config`, then :class:`Graph` and :meth:`Graph.run`.  A dual-side
    file (``config/dual_side_live.yaml``): :func:`run_dual_config`, every side, a :class:`DualRun`.

    :param params: typed overrides by dotted key (``{'simulation.settle_s': 1.0}``).
    :param extra_args: ROS arguments; their ``-p KEY:=VALUE`` are typed overrides like ``params``
        (applied before them), the others go to the context.
    :param executor_kind: ``'events'`` (rclpy's EventsExecutor, C++, about twice as fast) or
        ``'single'`` (the SingleThreadedExecutor); None: :func:`default_executor`.
    :param view: serve the live Foxglove view with these settings (:class:`Graph`); None: none.
    """
    from insar_metrology.nodes.common import check_security

    check_security()                          # before anything else: refuse to start unsecured
    from insar_metrology.core.config import is_dual_side_live

    from_args, ros_args = split_param_args(extra_args)
    load = run_dual_config if is_dual_side_live(config) else run_config
    cfg = load(config, seed=seed, duration=duration, realtime=realtime,
               max_inflight_steps=max_inflight_steps, params={**from_args, **(params or {})})
    with Graph(cfg, bag=bag, executor_kind=executor_kind, ros_args=ros_args, view=view) as graph:
        return graph.run(progress=progress, stop=stop, timeout_s=timeout_s)
