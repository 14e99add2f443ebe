"""
The whole node graph on real DDS (``insar_metrology.graph.launch.run_graph``): it matches the topic
contract ``msgs_spec/topics.yaml`` both ways, its estimate is consistent with its own covariance
after convergence, and it reproduces the core simulation (``simulate``) to rounding.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
import yaml

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip('rclpy')

from rclpy.node import Node  # noqa: E402
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy  # noqa: E402

from insar_metrology.core.config import load_scenario  # noqa: E402
from insar_metrology.core.frames import dcm_from_rotvec  # noqa: E402
from insar_metrology.core.simulation import simulate  # noqa: E402
from insar_metrology.graph.launch import run_graph
from insar_metrology.metrics import graph_metrics  # noqa: E402

DURATION_S = 25.0             # settle_s is 20 in both scenarios: 101 settled estimates
GRAPH_NODES = ('mast_dynamics', 'camera', 'laser_rangefinder', 'estimator')
IGNORED_TOPICS = {'/rosout', '/parameter_events'}
_RELIABILITY = {'reliable': ReliabilityPolicy.RELIABLE, 'best_effort': ReliabilityPolicy.BEST_EFFORT}
_DURABILITY = {'volatile': DurabilityPolicy.VOLATILE, 'transient_local': DurabilityPolicy.TRANSIENT_LOCAL}


@pytest.fixture(scope='module')
def contract(ros):
    """The repository's contract file (not an installed copy that may be older)."""
    return yaml.safe_load(ros.contract.read_text())['topics']


@pytest.fixture(scope='module')
def graph_runs(ros):
    """``graph_runs(scenario, executor_kind)``: one run each per module, 25 s simulated."""
    cache = {}

    def get(scenario: str, executor_kind: str = 'single'):
        key = (scenario, executor_kind)
        if key not in cache:
            path = ros.repo / 'config' / f'{scenario}.yaml'
            cache[key] = run_graph(str(path), duration=DURATION_S, executor_kind=executor_kind,
                                   timeout_s=60.0)
        return cache[key]

    return get


def absolute(name: str) -> str:
    return name if name.startswith('/') else f'/{name}'


# ------------------------------------------------------------------------- the contract
def test_live_graph_matches_contract_both_ways(ros, contract):
    """
    While ``run_graph`` runs (paced at real time so the probe has time to look, then stopped), a
    probe node in its own context sees, for every contract topic, its type, exactly the named
    publisher and subscriber nodes, and the contract's reliability / durability on the offering
    side; every topic any graph node publishes or subscribes is in the contract; and what a
    subscriber receives on ``baseline`` and ``truth/outboard_pose`` is what ``run_graph`` reports.
    """
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from rclpy.executors import SingleThreadedExecutor

    from insar_metrology.nodes.common import reliable_qos
    from insar_metrology.nodes.convert import msg_to_baseline, msg_to_pose

    stop = threading.Event()
    result: dict = {}

    def target():
        try:
            result['run'] = run_graph(str(ros.paper_a), duration=DURATION_S, stop=stop, timeout_s=60.0,
                                      extra_args=['-p', 'graph.accel_max_factor:=1.0'])
        except BaseException as err:  # noqa: BLE001  (re-raised in the test thread)
            result['error'] = err

    by_name = {absolute(t['name']): t for t in contract}
    thread = threading.Thread(target=target, name='run_graph')
    ctx = ros.init_context()
    probe = Node('contract_probe', context=ctx)
    received = {'baseline': {}, 'truth': {}}

    def keep(kind, convert):
        def on_msg(msg):
            values = convert(msg)
            received[kind][values[0]] = values            # keyed by stamp [ns]
        return on_msg

    probe.create_subscription(PoseWithCovarianceStamped, 'baseline', keep('baseline', msg_to_baseline),
                              reliable_qos(1000))
    probe.create_subscription(PoseStamped, 'truth/outboard_pose', keep('truth', msg_to_pose),
                              reliable_qos(1000))
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(probe)
    thread.start()
    try:
        def snapshot():
            live = {}
            for topic in by_name:
                pubs = [i for i in probe.get_publishers_info_by_topic(topic) if i.node_name in GRAPH_NODES]
                subs = [i for i in probe.get_subscriptions_info_by_topic(topic)
                        if i.node_name in GRAPH_NODES]
                live[topic] = (pubs, subs)
            return live

        def expected_seen(live):
            return all({i.node_name for i in live[t][0]} >= {spec['publisher']} and
                       {i.node_name for i in live[t][1]} >= set(spec['subscribers'])
                       for t, spec in by_name.items())

        def discovered():
            names = {n for n, _ in probe.get_node_names_and_namespaces()}
            return 'error' in result or (set(GRAPH_NODES) <= names and expected_seen(snapshot()))

        assert ros.spin_until(executor, discovered, 20.0), \
            f'graph not discovered: {result.get("error")!r} {snapshot()}'
        assert 'error' not in result, result['error']
        # late endpoints, if any, show up as extras; meanwhile >= 1 s of estimates arrives
        assert ros.spin_until(executor, lambda: min(len(received['baseline']),
                                                    len(received['truth'])) >= 20, 10.0), \
            (len(received['baseline']), len(received['truth']))
        live = snapshot()
        for topic, spec in by_name.items():
            pubs, subs = live[topic]
            assert sorted(i.node_name for i in pubs) == [spec['publisher']], (topic, pubs)
            assert sorted(i.node_name for i in subs) == sorted(spec['subscribers']), (topic, subs)
            for i in pubs + subs:
                assert i.topic_type == spec['type'], (topic, i.node_name, i.topic_type)
                assert i.node_namespace == '/'
            qos = spec['qos']
            for i in pubs:
                assert i.qos_profile.reliability == _RELIABILITY[qos['reliability']], (topic, i.qos_profile)
                assert i.qos_profile.durability == _DURABILITY[qos['durability']], (topic, i.qos_profile)
            if topic != '/clock':                   # /clock readers are rclpy's TimeSource (best effort)
                for i in subs:
                    assert i.qos_profile.reliability == _RELIABILITY[qos['reliability']], (topic, i.node_name)
        # the other way: nothing outside the contract
        for node in GRAPH_NODES:
            for kind, names in (('publishes', probe.get_publisher_names_and_types_by_node(node, '/')),
                                ('subscribes', probe.get_subscriber_names_and_types_by_node(node, '/'))):
                for topic, types in names:
                    if topic in IGNORED_TOPICS:
                        continue
                    assert topic in by_name, f'{node} {kind} {topic} {types}: not in msgs_spec/topics.yaml'
                    assert types == [by_name[topic]['type']], (node, topic, types)
                    if kind == 'publishes':
                        assert by_name[topic]['publisher'] == node, (node, topic)
                    else:
                        assert node in by_name[topic]['subscribers'], \
                            f'{node} subscribes {topic}, the contract lists {by_name[topic]["subscribers"]}'
    finally:
        stop.set()
        thread.join(timeout=30.0)
        executor.shutdown(timeout_sec=1.0)
        probe.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert not thread.is_alive()
    assert 'error' not in result, result.get('error')
    run = result['run']
    assert run.interrupted
    # a subscriber gets exactly what the run reports (stamps in both; the first estimates may
    # precede the probe's match)
    common = sorted(set(received['baseline']) & set(run.estimates))
    assert len(common) >= 20 and len(common) >= len(received['baseline']) - 1, \
        (len(common), len(received['baseline']))
    for t in common:
        _, m, M, C = received['baseline'][t]
        m_run, M_run, C_run = run.estimates[t]
        np.testing.assert_array_equal(m, m_run)
        np.testing.assert_allclose(M, M_run, atol=1e-14)      # through the quaternion
        np.testing.assert_array_equal(C, C_run)
    common = sorted(set(received['truth']) & set(run.truth))
    assert len(common) >= 20
    for t in common:
        _, m, M = received['truth'][t]
        np.testing.assert_array_equal(m, run.truth[t][0])
        np.testing.assert_allclose(M, run.truth[t][1], atol=1e-14)


def test_contract_lists_every_topic_name_of_the_code(contract):
    """The contract's names are the ones the nodes use (``nodes.common.TOPICS``)."""
    from insar_metrology.nodes.common import LED_TOPICS, TOPICS
    names = {t['name'] for t in contract}
    code = {TOPICS['truth_pose'], TOPICS['laser'], TOPICS['baseline'], TOPICS['diagnostics'],
            *LED_TOPICS, '/clock'}
    assert names == code
    assert len(names) == len(contract) == 8


# ------------------------------------------------------------------------- statistics
def settled_errors(run):
    """(|m_hat - m_true|, sigma per axis) for every estimate with t >= settle_s; ICS axes [m]."""
    cfg = run.cfg
    t0_ns = min(run.truth) - int(round(cfg.simulation.dt_s * 1e9))      # filter time 0
    err, sigma = [], []
    for t_ns in sorted(run.estimates):
        if (t_ns - t0_ns) * 1e-9 < cfg.simulation.settle_s - 1e-9:
            continue
        m, _, C = run.estimates[t_ns]
        m_true, _ = run.truth[t_ns]
        err.append(np.abs(m - m_true))
        sigma.append(np.sqrt(np.diag(C)[:3]))
    return np.array(err), np.array(sigma)


@pytest.mark.parametrize('scenario', ['paper_a', 'srtm'])
def test_settled_estimate_within_3_sigma_of_its_covariance(graph_runs, scenario):
    run = graph_runs(scenario)
    steps = int(round(DURATION_S / run.cfg.simulation.dt_s))
    # nothing lost on the way: every step measured, fused and published
    published = {k: run.counts[k]
                 for k in ('truth/outboard_pose', 'camera/led*', 'laser/reflector', 'baseline')}
    assert published == {'truth/outboard_pose': steps, 'camera/led*': 3 * steps,
                         'laser/reflector': steps, 'baseline': steps}
    assert run.drops and all(v == 0 for v in run.drops.values()), run.drops
    assert len(run.truth) == len(run.estimates) == steps
    assert not run.interrupted
    err, sigma = settled_errors(run)
    assert err.shape == (steps - int(round(run.cfg.simulation.settle_s / run.cfg.simulation.dt_s)) + 1, 3)
    assert np.all(sigma > 0) and np.all(np.isfinite(sigma))
    inside = (err <= 3.0 * sigma).mean(axis=0)              # per axis x, y, z
    assert np.all(inside >= 0.95), f'{scenario}: fraction within 3 sigma per axis {inside}'
    # and the covariance is not uselessly large: the normalised squared error averages O(1)
    # (1 per axis for a consistent filter; 101 time-correlated samples, so a wide band)
    nse = ((err / sigma) ** 2).mean(axis=0)
    assert np.all(nse > 0.05) and np.all(nse < 9.0), f'{scenario}: mean (e/sigma)^2 per axis {nse}'
    m = graph_metrics(run)
    assert m['steps'] == steps and m['seed'] == run.cfg.simulation.seed
    assert 0.8 <= m['nees_fraction_in_band'] <= 1.0, m


# ------------------------------------------------------------------------- graph == simulate
@pytest.mark.parametrize('scenario, executor_kind', [
    ('paper_a', 'single'), ('paper_a', 'events'), ('srtm', 'single'),
])
def test_graph_estimates_equal_core_simulation(ros, graph_runs, hypothesis_terms, scenario, executor_kind):
    """
    Same seed, same duration: the estimate the graph publishes at stamp k dt is the core
    simulation's ``m_hat = m + T[:3] x_filt[k]``, and its covariance is ``J T P_k T^T J^T``
    (J = diag(I, M_hat^T)), to rounding, plus ``J D J^T`` with ``D`` the matched bias hypothesis's
    term where the core's fusion engine publishes one on the same measurements
    (:func:`hypothesis_terms`: paper_a's range test, while its posterior probability is >= 0.1, a
    few clean steps; srtm has no matched test).
    """
    run = graph_runs(scenario, executor_kind)
    cfg = load_scenario(ros.repo / 'config' / f'{scenario}.yaml')
    assert run.cfg.simulation.seed == cfg.simulation.seed
    sim = simulate(cfg, runs=1, seed=run.cfg.simulation.seed, duration_s=DURATION_S, keep_runs=1)
    T, geom = sim.fm.mast.T, sim.fm.geom
    dt_ns = int(round(cfg.simulation.dt_s * 1e9))
    assert sorted(run.estimates) == [k * dt_ns for k in range(1, sim.steps + 1)]
    terms = hypothesis_terms(cfg, sim)
    dm, dM, dC = [], [], []
    for k in range(1, sim.steps + 1):
        m, M, C = run.estimates[k * dt_ns]
        e = T @ sim.x_filt[k, 0]
        m_sim = geom.m + e[:3]
        M_sim = dcm_from_rotvec(e[3:]) @ geom.M
        J = np.eye(6)
        J[3:, 3:] = M_sim.T
        C_sim = J @ (T @ sim.kept_P[k, 0] @ T.T + terms.get(k, 0.0)) @ J.T
        dm.append(np.abs(m - m_sim).max())
        dM.append(np.abs(M - M_sim).max())
        dC.append(np.abs(C - C_sim).max() / np.abs(C_sim).max())
    assert len(terms) <= 0.05 * sim.steps and (scenario == 'paper_a' or not terms)
    # measured: 7e-15 m, <1e-15, 3e-12 relative (paper_a); 7e-15 m, 2e-14 relative (srtm)
    assert max(dm) <= 1e-9, f'max |m_graph - m_sim| = {max(dm):.3g} m'
    assert max(dM) <= 1e-9, f'max |M_graph - M_sim| = {max(dM):.3g}'
    assert max(dC) <= 1e-9, f'max |C_graph - C_sim| / max|C_sim| = {max(dC):.3g}'
    # the truth too: the published pose is the simulation's mast (apparent state + structural)
    dt_true = max(np.abs(run.truth[k * dt_ns][0] - (geom.m + T[:3] @ (sim.x_true[k, 0] + _offset(sim))))
                  .max() for k in range(1, sim.steps + 1))
    assert dt_true <= 1e-9, f'max |m_true_graph - m_true_sim| = {dt_true:.3g} m'


def _offset(sim) -> np.ndarray:
    """The structural offset of run 0 as a 16-state vector (x_true is the apparent state)."""
    off = np.zeros(sim.x_true.shape[-1])
    off[:6] = sim.structural[0]
    return off


def test_run_reports_the_scenario_the_estimator_runs(graph_runs):
    """srtm's ``estimator:`` block selects the EKF; the run's config and summary must say so."""
    run = graph_runs('srtm')
    assert run.cfg.filter.kind == 'ekf'
    assert graph_metrics(run)['filter'] == 'ekf'


# ------------------------------------------------------------------------- real time
def test_realtime_samples_on_the_timer_schedule_with_the_core_truth(ros):
    """
    ``graph.clock: realtime``: every pose is stamped with the instant its timer call was due
    (whole sample periods apart, never ahead of the wall clock), the truth at each stamp is the
    core simulation's at that step (samples a late timer skipped included: the truth steps through
    them), the estimator fuses what it gets, and each latency (stamp -> publication) is positive.
    """
    import time

    cfg = load_scenario(ros.repo / 'config' / 'paper_a.yaml')
    wall0 = time.time_ns()
    run = run_graph(str(ros.repo / 'config' / 'paper_a.yaml'), duration=2.0, realtime=True,
                    extra_args=['-p', 'simulation.settle_s:=1.0'], timeout_s=30.0)
    wall1 = time.time_ns()
    dt_ns = int(round(cfg.simulation.dt_s * 1e9))
    stamps = np.array(sorted(run.truth))
    assert wall0 < stamps[0] and stamps[-1] < wall1
    steps = np.diff(stamps)
    assert np.all(steps % dt_ns == 0) and np.all(steps >= dt_ns), set(steps.tolist())
    index = (stamps - stamps[0]) // dt_ns + 1               # step number of each sample
    n = round(2.0 / cfg.simulation.dt_s)
    assert index[-1] <= n and len(stamps) >= 0.9 * n      # a late timer may skip a sample
    sim = simulate(cfg, runs=1, seed=cfg.simulation.seed, duration_s=2.0, keep_runs=1)
    T, geom = sim.fm.mast.T, sim.fm.geom
    err = max(np.abs(run.truth[t][0] - (geom.m + T[:3] @ (sim.x_true[k, 0] + _offset(sim)))).max()
              for t, k in zip(stamps.tolist(), index.tolist()))
    assert err <= 1e-9, f'max |m_true_graph - m_true_sim| = {err:.3g} m'
    # after the first tick the truth is computed half a period ahead: most samples, same truth
    assert run.computed_ahead >= 0.5 * len(stamps), (run.computed_ahead, len(stamps))
    assert set(run.estimates) <= set(stamps.tolist()) and len(run.estimates) >= 0.9 * len(stamps)
    lat = np.array(run.latencies_ns)
    assert lat.size == len(run.estimates) and np.all(lat > 0) and np.all(lat < 1e9)
    # the estimator's own share (last part taken -> publication) is positive and inside the latency
    proc = np.array(run.processing_ns)
    assert proc.size == lat.size and np.all(proc > 0) and np.all(proc < lat)
