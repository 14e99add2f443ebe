"""
The dual-side graph of issue #16 (``config/dual_side_live.yaml``; ``graph.launch`` with several
sides, ``graph.sync``, the ``star_sensor`` and ``baseline_combiner`` nodes):

- the dual-side file and its typed blocks (sides, seeds, star sensor, combiner), errors by key;
- two sides of the existing nodes under ``/side1`` and ``/side2`` in one process, accelerated:
  every side complete, no drops, no integrity finding, and each side's estimates equal to the core
  simulation of its own seed (the shared clock and the joint flow control fuse no set early);
  the star sensor's attitudes are its seeded draws around paper B's ``s_in_o``;
- the live graph against the contract: each side's topics under its namespace, published and
  subscribed within it (and by the root's sim_clock and baseline_combiner as the contract's
  ``dual_side_subscribers`` say), ``/clock`` from ``sim_clock`` only, ``attitude/body`` from the
  star sensor, ``dual/baseline`` and ``dual/diagnostics`` from the combiner;
- the combiner: one output per paired triple, each equal to the offline composition of the
  recorded side estimates and attitudes (``budget.live.compose_offline``) to 1e-9, the ``run``
  summary's ``dual`` block; faults, live: a side's sensors stop -> DEGRADED naming it, nothing
  published after, never paired beyond the tolerance; the attitude stops -> COASTING;
- a message on ``/side1/laser/reflector`` never reaches ``/side2``'s estimator;
- integrity: the same node names in two namespaces do not clash, a second estimator in one side's
  namespace does; lock-on prefers the contract's publisher in the subscriber's own namespace;
- real time: both sides, the star sensor on the wall clock;
- ``ros2 run`` with ``-r __ns:=/side1``.

Wall-clock tests assert on events and counts, with margins, never on timings.
"""

from __future__ import annotations

import signal
import threading
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
DUAL = REPO / 'config' / 'dual_side_live.yaml'
PAPER_A = REPO / 'config' / 'paper_a.yaml'
DURATION_S = 10.0
STEPS = 200                        # 10 s at 20 Hz
SIDES = ('side1', 'side2')
ARCSEC = np.pi / 180 / 3600


# ------------------------------------------------------------------------- the file (no ROS)
def test_dual_side_file_sides_seeds_and_typed_blocks():
    from insar_metrology.core.config import load_dual_side_live, load_scenario

    live = load_dual_side_live(DUAL)
    paper_a = load_scenario(PAPER_A)
    assert live.side_names == SIDES
    for i, (name, cfg) in enumerate(live.sides, start=1):
        assert cfg.simulation.seed == live.config.seed + i            # independent sides
        assert cfg.mast == paper_a.mast and cfg.camera == paper_a.camera and cfg.laser == paper_a.laser
        assert cfg.geometry == paper_a.geometry and cfg.filter == paper_a.filter
        assert cfg.simulation.settle_s == 5.0 and cfg.name == f'paper_a_{name}'
    c = live.config.combiner
    assert (c.pair_tolerance_s, c.stale_after_s, c.requirement_length_m, c.k_sigma) == (0.025, 0.25, 1e-3, 1.6)
    assert c.requirement_angle_rad == pytest.approx(2 * ARCSEC, rel=1e-12)
    assert live.config.star_sensor.rate_hz == 10.0
    assert live.config.star_sensor.sigma_rad == pytest.approx(ARCSEC, rel=1e-12)
    assert Path(live.geometry_path) == REPO / 'config' / 'dual_side.yaml'
    over = load_dual_side_live(DUAL, {'seed': 7, 'simulation.duration_s': 12.0, 'side2.laser.sigma_m': 2e-3,
                                      'combiner.k_sigma': 3.0})
    assert [c.simulation.seed for _, c in over.sides] == [8, 9]
    assert [c.simulation.duration_s for _, c in over.sides] == [12.0, 12.0]
    assert [c.laser.sigma_m for _, c in over.sides] == [paper_a.laser.sigma_m, 2e-3]
    assert over.config.combiner.k_sigma == 3.0


@pytest.mark.parametrize('text, match', [
    ('sides: {side1: {include: paper_a.yaml, simulation: {seed: 3}}}', r'sides\.side1\.simulation\.seed: derived'),
    ('sides: {side1: {include: paper_a.yaml}, side2: {include: paper_a.yaml, simulation: {dt_s: 0.1}}}',
     r'sides\.side2\.simulation\.dt_s: 0\.1, side side1 has 0\.05'),
    ('sides: {side1: {include: paper_a.yaml}}\ncombiner: {k_sigmaa: 2.0}', r'combiner\.k_sigmaa: unknown key'),
    ('sides: {side1: {include: paper_a.yaml}}\ncombiner: {requirement_angle_rad: -1.0}',
     r'combiner\.requirement_angle_rad: value -1\.0 is out of range'),
    ('sides: {side1: {include: paper_a.yaml}}\nstar_sensor: {seed: 4}', r'star_sensor\.seed: not set here'),
    ('sides: {Side1: {include: paper_a.yaml}}', r'sides\.Side1: a side name is its ROS namespace'),
    ('sides: {side1: {include: paper_a.yaml, laser: {sigma_m: 0.0}}}', r'sides\.side1: laser\.sigma_m'),
])
def test_dual_side_file_errors_name_the_key(tmp_path, text, match):
    from insar_metrology.core.config import ConfigError, load_dual_side_live

    for name in ('paper_a.yaml', 'dual_side.yaml'):
        (tmp_path / name).write_text((REPO / 'config' / name).read_text())
    path = tmp_path / 'live.yaml'
    path.write_text(text + '\n')
    with pytest.raises(ConfigError, match=match):
        load_dual_side_live(path)


def test_lock_on_prefers_the_contract_publisher_of_its_own_namespace():
    """Unpinned (``ros2 run``): /side1's estimator locks onto /side1/laser_rangefinder, not a same-named
    node of /side2 publishing on /side1's topic; an absolute topic (/clock) takes any namespace."""
    from insar_metrology.core.integrity import Endpoint, InputLock, node_clashes

    lock = InputLock('/side1/laser/reflector', 'laser_rangefinder', expected_namespace='/side1')
    own, other = b'\x01' * 16, b'\x02' * 16
    lock.observe([Endpoint(other, 'laser_rangefinder', '/side2'), Endpoint(own, 'laser_rangefinder', '/side1')])
    assert not lock.admit(other, 0) and lock.admit(own, 1) and lock.locked == own
    assert 'laser_rangefinder' in lock.reason(2) and '/side2/laser_rangefinder' in lock.reason(2)
    clock = InputLock('/clock', 'mast_dynamics')
    clock.observe([Endpoint(other, 'mast_dynamics', '/side2')])
    assert clock.admit(other, 0)
    names = ['/side1/estimator', '/side2/estimator', '/side1/mast_dynamics', '/side2/mast_dynamics']
    assert node_clashes('/side1/estimator', names) == 0
    assert node_clashes('/side1/estimator', names + ['/side1/estimator']) == 1


# ------------------------------------------------------------------------- the graph
rclpy = pytest.importorskip('rclpy')


def _attitude_probe(graph):
    """A subscriber on /attitude/body in the graph's context: every message kept."""
    from rclpy.node import Node
    from sensor_msgs.msg import Imu

    from insar_metrology.nodes.common import BODY_TOPICS, reliable_qos

    node = Node('attitude_probe', context=graph.context, parameter_overrides=[])
    node.msgs = []
    node.create_subscription(Imu, BODY_TOPICS['attitude_body'], node.msgs.append, reliable_qos(1000))
    return node


#: the flow-control stall escape (for a dead sensor) off in the tests that compare estimates to the
#: number: on a loaded machine a 0.25 s pause of the process would let a mast step unwaited-for
NO_STALL = {'graph.flow_stall_s': 30.0}


def _dual_run(extra=None, *, realtime: bool = False, duration: float = DURATION_S, params=None):
    """One run of the dual-side file with ``extra(graph)`` nodes added; (run, graph values)."""
    from insar_metrology.graph.launch import Graph, run_dual_config

    live = run_dual_config(str(DUAL), duration=duration, realtime=realtime, params={**NO_STALL, **(params or {})})
    with Graph(live, executor_kind='single') as g:
        added = extra(g) if extra is not None else []
        for n in added:
            g.nodes.append(n)
            g.executor.add_node(n)
        run = g.run(timeout_s=300.0)
        out = {'values': {s.name: s.estimator.diagnostics_values() for s in g.sides},
               'received': {s.name: dict(s.estimator.received) for s in g.sides},
               'published': {s.name: (s.camera.published, s.laser.published) for s in g.sides},
               'star_messages': [getattr(n, 'msgs', None) for n in added],
               'extra': [getattr(n, 'sent', 0) for n in added], 'live': live,
               'stalled_steps': {s.name: s.mast.stalled_steps for s in g.sides},
               'flow': [(n.spread, n.lead) for n in added if hasattr(n, 'spread')],
               'names': {(n.get_namespace(), n.get_name()) for n in g.graph_nodes}}
    return run, out


def _flow_observer(graph):
    """
    A steady 1 ms timer in the graph's executor (the nodes' state is read between callbacks) keeping
    the largest spread of the masts' steps and the largest lead of any mast over the slowest
    estimator's last fused step.
    """
    from rclpy.clock import Clock, ClockType
    from rclpy.node import Node

    node = Node('flow_observer', context=graph.context, parameter_overrides=[])
    node.spread = node.lead = 0
    dt_ns = graph.sides[0].mast.dt_ns

    def look() -> None:
        ks = [s.mast.k for s in graph.sides]
        fused = min(max(s.estimator.last_fused_ns, 0) // dt_ns for s in graph.sides)
        node.spread = max(node.spread, max(ks) - min(ks))
        node.lead = max(node.lead, max(ks) - fused)

    node.create_timer(0.001, look, clock=Clock(clock_type=ClockType.STEADY_TIME))
    return node


@pytest.fixture(scope='module')
def dual():
    """The accelerated dual-side run of the file, 10 s, with an /attitude/body probe and a flow observer."""
    return _dual_run(lambda g: [_attitude_probe(g), _flow_observer(g)])


def test_two_sides_run_complete_under_their_namespaces(dual):
    run, out = dual
    assert out['names'] == {(f'/{s}', n) for s in SIDES
                            for n in ('mast_dynamics', 'camera', 'laser_rangefinder', 'estimator')}
    assert set(run.sides) == set(SIDES) and not run.interrupted
    for name, side in run.sides.items():
        assert side.counts == {'truth/outboard_pose': STEPS, 'camera/led*': 3 * STEPS, 'laser/reflector': STEPS,
                               'baseline': STEPS}, (name, side.counts)
        assert side.drops and all(v == 0 for v in side.drops.values()), (name, side.drops)
        assert len(side.truth) == len(side.estimates) == STEPS
        assert side.diagnostics['state'] == 'OK' and side.diagnostics['integrity'] == ''
        assert side.integrity == []
        assert out['values'][name]['domain_clashes'] == 0
        assert out['values'][name]['other_publishers_baseline'] == 0      # keys as in one side's graph
    assert run.integrity == []                  # the same node names in two namespaces: no clash
    # the combiner: every triple paired (20 Hz sides, 10 Hz attitude: every second side-1 stamp)
    c = run.combiner
    assert c['published'] == STEPS // 2 and len(c['estimates']) == STEPS // 2, c['published']
    assert c['state'] == 'OK' and c['reason'] == '' and c['callback_errors'] == 0
    assert c['rejected'] == {'side1': 0, 'side2': 0, 'attitude': 0} and c['not_paired'] == {'side1': 0, 'side2': 0}
    assert all(v == 0 for v in c['drops'].values()), c['drops']
    assert out['stalled_steps'] == {'side1': 0, 'side2': 0} and run.sim_clock['stall_releases'] == 0
    # the flow control waits for both estimators: no mast more than window + 1 steps ahead of the
    # slower estimator's last fused step, nor of the other mast (window: one step below max_wait_s's)
    window = out['live'].side('side1').graph.max_inflight_steps
    assert window == 1
    spread, lead = out['flow'][0]
    assert spread <= window + 1 and lead <= window + 1, (spread, lead)
    assert run.sim_clock['forwarded'] == {'side1': STEPS, 'side2': STEPS}
    assert run.sim_clock['clock_ns'] == int(DURATION_S * 1e9)
    # the two sides are independent draws (seed + 1, seed + 2): different truths
    t = sorted(run.sides['side1'].truth)[-1]
    assert np.abs(run.sides['side1'].truth[t][0] - run.sides['side2'].truth[t][0]).max() > 1e-6


def test_run_summary_has_per_side_figures(dual):
    """``run --json`` of a dual-side run: each side's figures, the star sensor's and sim_clock's counters."""
    import json

    from insar_metrology.graph.cli import summary, summary_lines

    run, _ = dual
    m = json.loads(json.dumps(summary(run)))
    assert m['scenario'] == 'dual_side_live' and m['seed'] == 2016 and m['clock'] == 'accelerated'
    assert set(m['sides']) == set(SIDES) and m['integrity'] == [] and not m['interrupted']
    for name, side in m['sides'].items():
        assert side['seed'] == 2016 + SIDES.index(name) + 1 and side['steps'] == STEPS
        assert 0 < side['length_rmse_mm'] < 5.0 and 0.8 <= side['nees_fraction_in_band'] <= 1.0
        assert side['messages']['baseline'] == STEPS and all(v == 0 for v in side['drops'].values())
    assert m['star_sensor']['published'] >= 90 and m['sim_clock']['forwarded'] == {'side1': STEPS, 'side2': STEPS}
    lines = summary_lines(m)
    assert any(line.startswith('  [side2] length RMSE') for line in lines), lines
    d = m['dual']
    assert d['published'] == STEPS // 2 and d['final_state'] == 'OK' and d['rejected'] == 0
    assert d['static_seed'] == [2016, 16] and d['k_sigma'] == 1.6
    assert d['settled_steps'] == sum(1 for k in range(1, STEPS // 2 + 1) if k * 0.1 >= 5.0)
    for key in ('length_rmse_mm', 'angle_rmse_arcsec', 'length_k_sigma_mm', 'angle_k_sigma_arcsec',
                'length_k_sigma_empirical_mm', 'angle_k_sigma_empirical_arcsec'):
        assert 0 < d[key] < 10, (key, d[key])
    assert d['margin_length_mm'] == pytest.approx(1.0 - d['length_k_sigma_mm'], abs=1e-12)
    assert d['margin_angle_arcsec'] == pytest.approx(2.0 - d['angle_k_sigma_arcsec'], abs=1e-9)
    assert 0.0 <= d['nees_fraction_in_band'] <= 1.0 and d['nees_band'][0] < 3 < d['nees_band'][1]
    assert 0.9 <= d['inside_3sigma_fraction_length'] <= 1.0 and 0.9 <= d['inside_3sigma_fraction_angle'] <= 1.0
    assert any(line.startswith('  [dual] length RMSE') for line in lines), lines
    assert any(line.startswith('  [dual] NEES (3 dof) in band') for line in lines), lines


def test_run_dual_figures_equal_the_offline_run_of_the_same_seed(dual):
    """One definition (metrics.dual_figures), one static draw (core.config.static_rng): the live run's
    ``dual`` block equals the offline dual-side run of the file's seed (offline.dual.simulate_dual), 1e-9."""
    from insar_metrology.graph.dual import dual_metrics
    from insar_metrology.offline.dual import simulate_dual

    run, _ = dual
    d = dual_metrics(run)
    ref = simulate_dual(str(DUAL), duration_s=DURATION_S).metrics()
    assert d['static_seed'] == ref['static_seed'] == [2016, 16]
    for key in ('steps', 'settled_steps', 'settle_s', 'length_rmse_mm', 'angle_rmse_arcsec', 'length_sigma_mm',
                'angle_sigma_arcsec', 'length_k_sigma_mm', 'angle_k_sigma_arcsec', 'margin_length_mm',
                'margin_angle_arcsec', 'length_k_sigma_empirical_mm', 'angle_k_sigma_empirical_arcsec', 'nees_mean',
                'nees_fraction_in_band', 'inside_3sigma_fraction_length', 'inside_3sigma_fraction_angle'):
        assert d[key] == pytest.approx(ref[key], rel=1e-9, abs=1e-12), (key, d[key], ref[key])
    assert d['requirement_holds'] == ref['requirement_holds'] and d['nees_band'] == ref['nees_band']


def test_the_combiner_equals_the_offline_composition_of_the_recorded_streams(dual):
    """Every dual/baseline is compose_offline of the side estimates and attitudes the monitors and the
    probe received (the same pairing rule, the same composition), to 1e-9 m and 1e-9 relative; each
    triple's stamps lie within the tolerance and the output carries the side-1 stamp."""
    from insar_metrology.budget.live import compose_offline
    from insar_metrology.core.frames import quat_from_dcm

    run, out = dual
    comb = run.combiner
    comp = comb['composer']

    def side(name):
        est = run.sides[name].estimates
        ts = sorted(est)
        return (np.array(ts) * 1e-9, np.array([est[t][0] for t in ts]),
                np.array([quat_from_dcm(est[t][1].T) for t in ts]), np.array([est[t][2] for t in ts]))

    msgs = out['star_messages'][0]
    att = (np.array([m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in msgs]),
           np.array([[m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w] for m in msgs]),
           np.array([np.reshape(m.orientation_covariance, (3, 3)) for m in msgs]))
    offline = compose_offline(comp.geometry, comp.placements, comp.static, comb['settings'],
                              side('side1'), side('side2'), att)
    assert len(offline) == len(comb['estimates']) == STEPS // 2
    for o in offline:
        t_ns = int(round(o.stamp_s * 1e9))
        b, P, C = comb['estimates'][t_ns]
        assert np.abs(b - o.baseline_o_m).max() <= 1e-9
        assert np.abs(P - o.covariance_o_m2).max() <= 1e-9 * np.abs(o.covariance_o_m2).max()
        assert np.all(C[3:, :] == 0) and np.all(C[:, 3:] == 0)
        assert max(o.stamps_s) - min(o.stamps_s) <= comb['settings'].pair_tolerance_s
    for d in comb['diagnostics']:
        stamps = [int(d[f'stamp_{k}_ns']) for k in ('side1', 'side2', 'attitude')]
        if stamps[0] > 0:
            assert max(stamps) - min(stamps) <= 25_000_000, stamps


@pytest.mark.parametrize('side', SIDES)
def test_each_side_equals_the_core_simulation_of_its_seed(dual, side):
    """The shared clock and the joint flow control fuse every set complete: the side's estimates are
    ``simulate`` of its scenario (seed + i) to rounding, as a single side's are (test_graph.py)."""
    from insar_metrology.core.frames import dcm_from_rotvec
    from insar_metrology.core.simulation import simulate

    run, out = dual
    cfg = out['live'].side(side)
    sim = simulate(cfg, runs=1, seed=cfg.simulation.seed, duration_s=DURATION_S, keep_runs=1)
    T, geom = sim.fm.mast.T, sim.fm.geom
    dt_ns = int(round(cfg.simulation.dt_s * 1e9))
    est = run.sides[side].estimates
    assert sorted(est) == [k * dt_ns for k in range(1, sim.steps + 1)]
    dm, dC = [], []
    for k in range(1, sim.steps + 1):
        m, M, C = est[k * dt_ns]
        e = T @ sim.x_filt[k, 0]
        M_sim = dcm_from_rotvec(e[3:]) @ geom.M
        J = np.eye(6)
        J[3:, 3:] = M_sim.T
        C_sim = J @ (T @ sim.kept_P[k, 0] @ T.T) @ J.T
        dm.append(np.abs(m - (geom.m + e[:3])).max())
        dC.append(np.abs(C - C_sim).max() / np.abs(C_sim).max())
    assert max(dm) <= 1e-9 and max(dC) <= 1e-9, (max(dm), max(dC))


def test_star_sensor_publishes_its_seeded_draws_around_s_in_o(dual):
    from insar_metrology.budget.geometry import load_dual_side
    from insar_metrology.core.frames import dcm_from_quat, dcm_from_rotvec, rotvec_from_dcm
    from insar_metrology.nodes.star_sensor import FRAME_O, STREAM

    run, out = dual
    msgs = out['star_messages'][0]
    star = out['live'].config.star_sensor
    period_ns = int(round(1e9 / star.rate_hz))
    n = int(DURATION_S * star.rate_hz)
    assert 0.9 * n <= len(msgs) <= n and run.star_sensor['published'] >= len(msgs)
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs]
    assert stamps == [k * period_ns for k in range(1, len(msgs) + 1)]          # k / rate, in order
    r_os = load_dual_side(out['live'].geometry_path).s_in_o.dcm_child_from_parent().T   # paper B's R_OS
    rng = np.random.default_rng([out['live'].config.seed, STREAM])
    errors = []
    for m in msgs:
        assert m.header.frame_id == FRAME_O
        assert m.angular_velocity_covariance[0] == -1.0 and m.linear_acceleration_covariance[0] == -1.0
        np.testing.assert_allclose(np.reshape(m.orientation_covariance, (3, 3)), star.sigma_rad ** 2 * np.eye(3))
        q = np.array([m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w])
        measured = dcm_from_quat(q)                                   # dcm_o_from_s, measured
        theta = star.sigma_rad * rng.standard_normal(3)               # the node's draw, replayed
        np.testing.assert_allclose(measured, (dcm_from_rotvec(theta) @ r_os.T).T, atol=1e-12)
        errors.append(rotvec_from_dcm(measured.T @ r_os))            # the turn of S, in S axes
    rms = float(np.sqrt(np.mean(np.square(errors))))
    assert 0.7 * star.sigma_rad < rms < 1.3 * star.sigma_rad, rms / star.sigma_rad


def _live_snapshot(probe, topics):
    out = {}
    for t in topics:
        out[t] = ({(i.node_namespace, i.node_name) for i in probe.get_publishers_info_by_topic(t)},
                  {(i.node_namespace, i.node_name) for i in probe.get_subscriptions_info_by_topic(t)})
    return out


def test_live_dual_graph_matches_the_contract_per_namespace(ros):
    """
    Paced at real time and stopped: every side's contract topic under its namespace has the contract's
    publisher and subscribers of that namespace only; /clock is sim_clock's alone; attitude/body is the
    star sensor's; no side node publishes or subscribes anything outside its namespace but /clock.
    """
    import yaml
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from insar_metrology.graph.launch import Graph, run_dual_config

    contract = yaml.safe_load(ros.contract.read_text())
    live = run_dual_config(str(DUAL), duration=30.0, params={'graph.accel_max_factor': 1.0})
    dual_topics = {t['key']: t for t in contract['dual_side_topics']}
    expect = {}
    for s in SIDES:
        for t in contract['topics']:
            if t['name'].startswith('/'):
                continue
            subs = set(t['subscribers']) - {'mast_dynamics'}    # its flow input is remapped onto sim_clock's
            expect[f'/{s}/{t["name"]}'] = ({(f'/{s}', t['publisher'])}, {(f'/{s}', n) for n in subs})
        for t in contract['topics']:                      # the root's nodes on the side's topics
            for n in t.get('dual_side_subscribers', ()):
                expect[f'/{s}/{t["name"]}'][1].add(('/', n))
        for key in ('side_clock', 'flow'):
            t = dual_topics[key]
            owner = lambda n: ('/', n) if n == 'sim_clock' else (f'/{s}', n)   # noqa: E731
            expect[f'/{s}/{t["name"]}'] = ({owner(t['publisher'])}, {owner(n) for n in t['subscribers']})
    clock = dual_topics['clock']
    expect['/clock'] = ({('/', clock['publisher'])}, {(f'/{s}', 'estimator') for s in SIDES}
                        | {('/', n) for n in clock['subscribers'] if n != 'estimator'})
    assert {t['name'] for t in contract['body_topics']} == {'attitude/body', 'dual/baseline', 'dual/diagnostics'}
    for body in contract['body_topics']:
        expect[f"/{body['name']}"] = ({('/', body['publisher'])}, {('/', n) for n in body['subscribers']})
    ignore = {'run_monitor', 'contract_probe'}
    stop, result = threading.Event(), {}
    ctx = ros.init_context()
    probe = Node('contract_probe', context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(probe)

    def target():
        try:
            with Graph(live) as g:
                result['run'] = g.run(stop=stop, timeout_s=120.0)
        except BaseException as err:  # noqa: BLE001
            result['error'] = err

    thread = threading.Thread(target=target)
    thread.start()
    try:
        # An endpoint can be discovered before its node's name (rmw's graph message): it lists as
        # _NODE_NAME_UNKNOWN_ meanwhile, so the graph has settled only when every entry matches.
        last = {}

        def seen():
            last['snap'] = _live_snapshot(probe, expect)
            return 'error' in result or all(
                {e for e in pubs if e[1] not in ignore} == want[0]
                and {e for e in subs if e[1] not in ignore} == want[1]
                for (pubs, subs), want in ((last['snap'][t], expect[t]) for t in expect))

        ok = ros.spin_until(executor, seen, 30.0)
        assert 'error' not in result, result['error']
        snap = last['snap']
        assert ok, {t: (snap[t], expect[t]) for t in expect if snap[t] != expect[t]}
        for t, (pubs, subs) in snap.items():
            assert {e for e in pubs if e[1] not in ignore} == expect[t][0], t
            assert {e for e in subs if e[1] not in ignore} == expect[t][1], (t, subs)
        allowed = set(expect) | {'/rosout', '/parameter_events'}     # the root's nodes: the contract's topics only
        for node in ('baseline_combiner', 'star_sensor', 'sim_clock'):
            for names in (probe.get_publisher_names_and_types_by_node(node, '/'),
                          probe.get_subscriber_names_and_types_by_node(node, '/')):
                assert {topic for topic, _ in names} <= allowed, (node, names)
        for s in SIDES:                                  # the other way: nothing outside the namespace
            for node in ('mast_dynamics', 'camera', 'laser_rangefinder', 'estimator'):
                for names in (probe.get_publisher_names_and_types_by_node(node, f'/{s}'),
                              probe.get_subscriber_names_and_types_by_node(node, f'/{s}')):
                    for topic, _ in names:
                        assert topic.startswith(f'/{s}/') or topic in ('/clock', '/rosout', '/parameter_events'), \
                            (s, node, topic)
    finally:
        stop.set()
        thread.join(timeout=60.0)
        executor.shutdown(timeout_sec=1.0)
        probe.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert 'error' not in result, result.get('error')
    assert result['run'].interrupted and result['run'].integrity == [], result['run'].integrity


def _side1_injector(graph):
    """``injector`` (root namespace): a laser point 1 km off, stamped at every truth step of side 1,
    on /side1/laser/reflector."""
    from geometry_msgs.msg import PointStamped, PoseStamped
    from rclpy.node import Node

    from insar_metrology.nodes.common import TOPICS, reliable_qos, sensor_qos
    from insar_metrology.nodes.convert import FRAME_EDM, cdr_to_pose, point_cdr

    node = Node('injector', context=graph.context, parameter_overrides=[])
    pub = node.create_publisher(PointStamped, f"/side1/{TOPICS['laser']}", sensor_qos(graph.sides[0].cfg, 'laser'))
    node.sent = 0

    def on_truth(data: bytes) -> None:
        t_ns, _, _ = cdr_to_pose(data, 'truth')
        pub.publish(point_cdr((1000.0, 1000.0, 1000.0), t_ns, FRAME_EDM))
        node.sent += 1

    node.create_subscription(PoseStamped, f"/side1/{TOPICS['truth_pose']}", on_truth, reliable_qos(1000), raw=True)
    return [node]


def test_a_message_on_side1_never_reaches_side2s_estimator(dual):
    clean, _ = dual
    run, out = _dual_run(_side1_injector)
    sent = out['extra'][0]
    assert sent >= 0.9 * STEPS
    assert out['stalled_steps'] == {'side1': 0, 'side2': 0} and run.sim_clock['stall_releases'] == 0
    v1, v2 = out['values']['side1'], out['values']['side2']
    # side 2: only its own laser, every sample of it, nothing foreign, nothing rejected
    assert out['received']['side2']['laser'] == out['published']['side2'][1] == STEPS
    assert v2['foreign_laser'] == 0 and v2['publishers_laser'] == 1 and v2['invalid_laser'] == 0
    assert v2['gate_rejections_laser'] == 0 and v2['integrity'] == '' and v2['state'] == 'OK'
    assert run.sides['side2'].integrity == []
    for t, (m, _, C) in run.sides['side2'].estimates.items():    # the clean run's estimates, exactly
        np.testing.assert_array_equal(m, clean.sides['side2'].estimates[t][0])
        np.testing.assert_array_equal(C, clean.sides['side2'].estimates[t][2])
    # side 1: the injector seen, named, its samples counted and never fused
    assert v1['foreign_laser'] >= 0.9 * sent and v1['publishers_laser'] == 2
    assert v1['gate_rejections_laser'] == 0 and v1['invalid_laser'] == 0
    assert '/injector' in v1['integrity'] and v1['state'] == 'DEGRADED'
    assert any('/side1/estimator' in f and '/injector' in f for f in run.integrity), run.integrity
    assert not any(f.startswith('/side2/') for f in run.integrity), run.integrity
    for t, (m, _, _) in run.sides['side1'].estimates.items():
        np.testing.assert_array_equal(m, clean.sides['side1'].estimates[t][0])


def _second_estimator_in_side1(graph):
    from insar_metrology.graph.launch import scenario_parameters
    from insar_metrology.nodes.estimator import EstimatorNode
    from rclpy.parameter import Parameter

    params = scenario_parameters(graph.sides[0].cfg) + [Parameter('use_sim_time', Parameter.Type.BOOL, True)]
    return [EstimatorNode(context=graph.context, namespace='/side1', parameter_overrides=params)]


def test_a_second_estimator_in_one_sides_namespace_is_a_clash():
    run, out = _dual_run(_second_estimator_in_side1, duration=5.0, params={'simulation.settle_s': 1.0})
    findings = '\n'.join(run.integrity)
    assert 'other node(s) named /side1/estimator' in findings, findings
    assert '/side1/estimator: /side1/baseline: 1 other publisher(s)' in findings, findings
    assert out['values']['side1']['domain_clashes'] >= 1
    assert not any(f.startswith('/side2/') for f in run.integrity), findings
    assert out['values']['side2']['domain_clashes'] == 0 and out['values']['side2']['integrity'] == ''
    # the second estimator's estimates were never taken for side 1's (monitor, sim_clock pinned)
    assert run.sides['side1'].counts['baseline'] == 100
    assert all(v >= 0 for s in run.sides.values() for v in s.drops.values())


def _fault_run(fault: str, *, duration: float, fault_step: int = 40, after_s: float = 1.5):
    """
    A dual-side run (SingleThreadedExecutor) in which, once side 1's mast reached ``fault_step`` and
    the combiner published, ``fault`` happens: ``'sensors'`` (side 1's camera and laser leave the
    executor: its estimator gets nothing more) or ``'attitude'`` (the star sensor's timer is
    cancelled).  Stopped ``after_s`` of sim time later (a dead side never finishes its run), or at
    the end of the run.  Returns (run, what the observer saw).
    """
    from rclpy.clock import Clock, ClockType
    from rclpy.node import Node

    from insar_metrology.graph.launch import Graph, run_dual_config

    live = run_dual_config(str(DUAL), duration=duration, params={'graph.flow_stall_s': 0.1,
                                                                 'simulation.settle_s': 1.0})
    stop = threading.Event()
    seen = {}
    with Graph(live, executor_kind='single') as g:
        side1, comb = g.sides[0], g.combiner
        obs = Node('fault_observer', context=g.context, parameter_overrides=[])

        def look() -> None:
            now = side1.estimator.get_clock().now().nanoseconds        # the sim clock (the combiner's time is its stamps)
            if 'fault_ns' not in seen:
                if side1.mast.k >= fault_step and comb.published >= 5:
                    seen.update(fault_ns=now, published_at_fault=comb.published,
                                fused_at_fault=side1.estimator.last_fused_ns,
                                attitude_at_fault=g.star_sensor.last_stamp_ns)
                    if fault == 'sensors':
                        g.executor.remove_node(side1.camera)
                        g.executor.remove_node(side1.laser)
                    else:
                        g.star_sensor.timer.cancel()
            elif now - seen['fault_ns'] >= after_s * 1e9 and comb.combiner.state != 'OK':
                stop.set()

        obs.create_timer(0.001, look, clock=Clock(clock_type=ClockType.STEADY_TIME))
        g.nodes.append(obs)
        g.executor.add_node(obs)
        run = g.run(stop=stop, timeout_s=240.0)
        seen.update(coasted_side1=side1.estimator.coasted, fused_side1=side1.estimator.last_fused_ns,
                    side2_published=g.sides[1].estimator.published, stall_releases=g.sync.stall_releases,
                    attitude_last=g.star_sensor.last_stamp_ns)
    return run, seen


def _states(comb):
    return [(d['state'], d['reason'], d['level']) for d in comb['diagnostics']]


def test_a_side_whose_sensors_stop_makes_the_combiner_degraded_by_name():
    """Side 1's sensors stop: its estimator fuses nothing more, then coasts (predictions stamped at
    publication); the combiner goes DEGRADED 'side1 stale' (level WARN), publishes nothing with a
    stamp after side 1's last fused set, leaves the coasted predictions unpaired, and never pairs
    stamps further apart than the tolerance; side 2 goes on (the flow control does not wait for the
    dead side)."""
    run, seen = _fault_run('sensors', duration=30.0)
    assert 'fault_ns' in seen, seen
    comb = run.combiner
    assert comb['state'] == 'DEGRADED' and comb['reason'] == 'side1 stale', (comb['state'], comb['reason'])
    assert ('DEGRADED', 'side1 stale', 1) in _states(comb)
    assert max(comb['estimates']) <= seen['fused_side1'], (max(comb['estimates']), seen)
    assert comb['published'] <= seen['published_at_fault'] + 3, (comb['published'], seen)
    assert seen['coasted_side1'] > 0 and comb['not_paired']['side1'] > 0, (seen, comb['not_paired'])
    for d in comb['diagnostics']:
        stamps = [int(d[f'stamp_{k}_ns']) for k in ('side1', 'side2', 'attitude')]
        if stamps[0] > 0:
            assert max(stamps) - min(stamps) <= 25_000_000, stamps
    assert seen['side2_published'] >= seen['fault_ns'] // 50_000_000 + 10      # side 2 went on
    assert run.integrity == []


def test_the_attitude_stopping_makes_the_combiner_coast():
    """The star sensor stops: COASTING 'attitude stale' (level WARN), nothing published after the
    last attitude sample (beyond the tolerance); both sides run to their end."""
    run, seen = _fault_run('attitude', duration=5.0, after_s=100.0)
    assert 'fault_ns' in seen and not run.interrupted, seen
    comb = run.combiner
    assert comb['state'] == 'COASTING' and comb['reason'] == 'attitude stale', (comb['state'], comb['reason'])
    assert ('COASTING', 'attitude stale', 1) in _states(comb)
    assert max(comb['estimates']) <= seen['attitude_last'] + 25_000_000, (max(comb['estimates']), seen)
    assert all(len(s.estimates) == 100 for s in run.sides.values())
    assert run.integrity == []


def test_run_bag_records_both_sides_the_attitude_and_the_combiner(tmp_path):
    """``run --config config/dual_side_live.yaml --bag DIR``: every side's contract topics under its
    namespace, attitude/body and dual/*, each with the count its publisher sent; the custom_data carry
    the run (the whole dual-side configuration and each side's scenario)."""
    import yaml

    from insar_metrology.bag.layout import CONFIG_KEY, SCENARIO_KEY, SEED_KEY
    from insar_metrology.core.configtools import from_mapping, parse_yaml
    from insar_metrology.core.config import ScenarioConfig
    from insar_metrology.graph.launch import run_graph

    bag = tmp_path / 'dual'
    run = run_graph(str(DUAL), duration=3.0, bag=str(bag), params={'simulation.settle_s': 1.0}, timeout_s=120.0)
    assert run.bag == str(bag) and run.drops == {'recorder': 0} and run.integrity == []
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    counts = {t['topic_metadata']['name']: t['message_count'] for t in meta['topics_with_message_count']}
    want = {f'/{s}/{t}' for s in SIDES for t in ('truth/outboard_pose', 'camera/led1', 'camera/led2', 'camera/led3',
                                                  'laser/reflector', 'baseline', 'diagnostics')}
    assert set(counts) == want | {'/attitude/body', '/dual/baseline', '/dual/diagnostics'}, sorted(counts)
    for s in SIDES:
        assert counts[f'/{s}/baseline'] == counts[f'/{s}/truth/outboard_pose'] == 60
    assert counts['/dual/baseline'] == run.combiner['published'] == 30
    assert counts['/dual/diagnostics'] == run.combiner['diagnostics_published']
    assert counts['/attitude/body'] == run.star_sensor['published']
    custom = meta['custom_data']
    assert custom[SCENARIO_KEY] == 'dual_side_live' and custom[SEED_KEY] == '2016'
    whole = parse_yaml(custom[CONFIG_KEY])
    assert set(whole) == {'dual_side_live', 'geometry', 'sides'} and list(whole['sides']) == list(SIDES)
    for i, s in enumerate(SIDES, start=1):
        cfg = from_mapping(ScenarioConfig, parse_yaml(custom[f'{CONFIG_KEY}.{s}']))
        assert cfg == run.live.side(s) and cfg.simulation.seed == 2016 + i


def test_bench_graph_dual_reports_the_ratio():
    """``bench graph --dual --dual-floor`` (smoke, tiny: no timing is asserted): one run of each kind,
    every figure; the free composition is undone after the bench."""
    from insar_metrology.bench.graph import dual_cost
    from insar_metrology.budget.live import Composer

    compose = Composer.compose
    v = dual_cost(2.0, 1, floor=True)
    assert Composer.compose is compose
    assert len(v['wall_single_s']) == len(v['wall_dual_s']) == len(v['wall_dual_no_combiner_s']) == 1
    assert v['ratio'] == v['ratios'][0] == v['wall_dual_s'][0] / v['wall_single_s'][0] > 0
    assert v['combiner_published'] == [20] and v['drops'] == 0 and v['ratio_goal'] == 2.2
    assert v['ratio_free_composition'] == v['wall_dual_free_composition_s'][0] / v['wall_single_s'][0] > 0


def test_free_composition_restamps_the_first_output_and_is_undone():
    """The benchmark's free composition: every triple gets the first triple's numbers with its own
    stamps while open; the real composition again after (and on an exception)."""
    from insar_metrology.bench.graph import free_composition
    from insar_metrology.budget.allocation import load_allocation
    from insar_metrology.budget.geometry import load_dual_side
    from insar_metrology.budget.live import CombinerSettings, Composer, placement
    from insar_metrology.core.config import CombinerConfig
    from insar_metrology.core.resources import config_path

    geometry = load_dual_side(config_path('dual_side.yaml'))
    pl = {i: placement(geometry, i, 9.5) for i in (1, 2)}
    comp = Composer(geometry, pl, load_allocation(config_path('budget_paper_b.yaml')),
                    CombinerSettings.from_attributes(CombinerConfig()))
    cov6, q = np.diag([1e-8, 1e-8, 1e-8, 1e-10, 1e-10, 1e-10]), (0.0, 0.0, 0.0, 1.0)
    side = lambda dy: (np.array([0.0, 9.5 + dy, 0.0]), q, cov6)          # noqa: E731
    att = (comp.nominal_attitude(), np.eye(3) * 1e-10)
    real_a, real_b = comp.compose(side(0.0), side(0.0), att, (1.0, 1.0, 1.0)), comp.compose(side(1e-3), side(0.0), att, (2.0, 2.0, 2.0))
    assert real_a.length_m != real_b.length_m
    compose = Composer.compose
    with free_composition():
        a = comp.compose(side(0.0), side(0.0), att, (1.0, 1.0, 1.0))
        b = comp.compose(side(1e-3), side(0.0), att, (2.0, 2.5, 2.25))
    assert Composer.compose is compose
    assert a.length_m == b.length_m == real_a.length_m and np.array_equal(a.covariance_o_m2, b.covariance_o_m2)
    assert (b.stamp_s, b.stamps_s) == (2.0, (2.0, 2.5, 2.25))
    with pytest.raises(RuntimeError, match='inside'):
        with free_composition():
            raise RuntimeError('inside')
    assert Composer.compose is compose
    assert comp.compose(side(1e-3), side(0.0), att, (2.0, 2.0, 2.0)).length_m == real_b.length_m


def test_realtime_dual_side_runs_both_sides_and_the_star_sensor():
    run, out = _dual_run(lambda g: [_attitude_probe(g)], realtime=True, duration=2.0,
                         params={'simulation.settle_s': 1.0})
    assert run.sim_clock == {}                                   # no sim_clock on the wall clock
    for name, side in run.sides.items():
        assert len(side.estimates) >= 0.8 * 40, (name, len(side.estimates))
        assert side.integrity == []
    msgs = out['star_messages'][0]
    assert 10 <= len(msgs) <= 25, len(msgs)                      # 10 Hz for ~2 s of wall time
    stamps = np.diff([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs])
    assert np.all(stamps % 100_000_000 == 0) and np.all(stamps > 0)   # whole periods apart
    assert run.integrity == []
    assert np.all(np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs]) % 100_000_000 == 0)
    # every sampler's wall-clock schedule is on the grid of its period since the epoch
    # (nodes.common.GridTimer): both sides' stamps are equal and every attitude stamp is one of them
    for name, side in run.sides.items():
        t = np.array(sorted(side.estimates))
        assert len(t) and np.all(t % 50_000_000 == 0), (name, t[:5])
    # so the combiner pairs every attitude sample that both sides cover (exact triples); before,
    # each schedule began at its own first timer call and the phases decided whether any pair
    # fell within the 0.025 s tolerance
    comb = run.combiner
    assert comb['diagnostics'] and comb['received']['attitude'] >= 10 and comb['callback_errors'] == 0
    assert min(comb['received']['side1'], comb['received']['side2']) >= 0.8 * 40, comb['received']
    assert sum(comb['rejected'].values()) == 0
    assert comb['published'] >= 0.6 * comb['received']['attitude'], (comb['published'], comb['received'])
    for d in comb['diagnostics']:
        stamps = [int(d[f'stamp_{k}_ns']) for k in ('side1', 'side2', 'attitude')]
        if stamps[0] > 0:
            assert stamps[0] == stamps[1] == stamps[2], stamps


# ------------------------------------------------------------------------- ros2 run
def test_ros2_run_with_a_namespace(ros, procs):
    """``ros2 run insar_metrology <node> --ros-args ... -r __ns:=/side1`` for the four side nodes, the
    star sensor and the combiner (root namespace): the nodes are in /side1, /side1/baseline carries /side1/estimator's
    estimates, /attitude/body the star sensor's, /dual/diagnostics the combiner's (waiting for side2); SIGINT ends
    each with exit code 0."""
    import sys

    ament = pytest.importorskip('ament_index_python.packages')
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import Imu

    from insar_metrology.nodes.common import reliable_qos

    lib = Path(ament.get_package_prefix('insar_metrology')) / 'lib' / 'insar_metrology'
    started = {}
    # the combiner and the star sensor first, up before the mast starts its accelerated clock: their
    # timers run on that clock, and the mast does not wait for late subscribers (the star sensor
    # started last missed the clock in some runs: 0 attitudes)
    for name in ('baseline_combiner', 'star_sensor', 'mast_dynamics', 'camera', 'laser_rangefinder', 'estimator'):
        # the installed launcher, as test_ros2_run.py (not installed yet: the module from src)
        installed = (lib / name).exists()
        exe = [lib / name] if installed else [sys.executable, '-m', f'insar_metrology.nodes.{name}']
        env = {} if installed else {'PYTHONPATH': str(REPO / 'src')}
        args = exe + ['--ros-args', '--params-file', ros.paper_a, '-p', 'simulation.duration_s:=600.0']
        if name not in ('star_sensor', 'baseline_combiner'):
            args += ['-r', '__ns:=/side1']
        if name in ('estimator', 'star_sensor', 'baseline_combiner'):
            args += ['-p', 'use_sim_time:=true']
        started[name] = procs(args, name, **env)
        if name == 'baseline_combiner':
            assert started[name].wait_output('combining /side1 and /side2', 60.0), started[name].report()
        if name == 'star_sensor':
            assert started[name].wait_output('attitude at', 60.0), started[name].report()
    ctx = ros.init_context()
    probe = Node('ns_probe', context=ctx)
    got = {'baseline': [], 'attitude': [], 'dual': []}
    probe.create_subscription(PoseWithCovarianceStamped, '/side1/baseline', got['baseline'].append, reliable_qos(1000))
    probe.create_subscription(Imu, '/attitude/body', got['attitude'].append, reliable_qos(1000))
    probe.create_subscription(DiagnosticArray, '/dual/diagnostics', got['dual'].append, reliable_qos(1000))
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(probe)
    try:
        want = ({('/side1', n) for n in ('mast_dynamics', 'camera', 'laser_rangefinder', 'estimator')}
                | {('/', 'star_sensor'), ('/', 'baseline_combiner')})

        def up():
            return want <= {(ns, n) for n, ns in probe.get_node_names_and_namespaces()}

        assert ros.spin_until(executor, lambda: up() or any(p.popen.poll() is not None for p in started.values()), 60.0)
        for name, p in started.items():
            assert p.popen.poll() is None, f'{name} ended early\n{p.report()}'
        assert ros.spin_until(executor, lambda: len(got['baseline']) >= 20 and len(got['attitude']) >= 5, 60.0), \
            (len(got['baseline']), len(got['attitude']), started['estimator'].report())

        def names():                   # an endpoint's node name can lag its discovery: wait for the names
            ends = lambda info, topic: {(i.node_namespace, i.node_name) for i in info(topic)}   # noqa: E731
            return (ends(probe.get_publishers_info_by_topic, '/side1/baseline'),
                    ends(probe.get_subscriptions_info_by_topic, '/side1/camera/led1'),
                    ends(probe.get_subscriptions_info_by_topic, '/side1/baseline'))

        def settled():
            pubs, led_subs, baseline_subs = names()
            return (pubs == {('/side1', 'estimator')} and ('/side1', 'estimator') in led_subs
                    and ('/', 'baseline_combiner') in baseline_subs)

        ros.spin_until(executor, settled, 10.0)
        pubs, led_subs, baseline_subs = names()
        assert pubs == {('/side1', 'estimator')}
        assert ('/side1', 'estimator') in led_subs
        assert not probe.get_publishers_info_by_topic('/baseline')          # nothing left in the root namespace
        assert got['attitude'][0].header.frame_id == 'o'
        assert got['baseline'][0].header.frame_id == 'ics'
        # the combiner hears side 1 and the attitude; side 2 is not running: it waits for it, by name
        assert ('/', 'baseline_combiner') in baseline_subs
        def dual_values():
            return {kv.key: kv.value for kv in got['dual'][-1].status[0].values} if got['dual'] else {}

        assert ros.spin_until(executor, lambda: dual_values().get('reason') == 'waiting for side2', 30.0), \
            (dual_values(), started['baseline_combiner'].report())
        values = {kv.key: kv.value for kv in got['dual'][-1].status[0].values}
        assert got['dual'][-1].status[0].name == 'baseline_combiner'
        assert values['state'] == 'INITIALISING' and values['reason'] == 'waiting for side2', values
    finally:
        executor.shutdown(timeout_sec=1.0)
        probe.destroy_node()
        rclpy.try_shutdown(context=ctx)
    for name, p in started.items():
        rc, _ = p.stop(signal.SIGINT, timeout_s=15.0)
        assert rc == 0, f'{name}: exit {rc}\n{p.report()}'
        assert 'Traceback' not in p.stderr, p.report()
