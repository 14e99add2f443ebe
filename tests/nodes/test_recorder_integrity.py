"""
Graph integrity in the recorder and the visualizer (issue #14 item 2), report only: the publishers
of the contract topics they subscribe to are watched (GIDs, node names); a second publisher, or one
whose node is not the contract's, is flagged once and exposed (the bag's ``custom_data``
``insar_metrology.integrity``; the visualizer's findings and log), and its data is recorded /
shown all the same.

- the watch's rule, on made-up listings (no DDS);
- an injector on ``camera/led1`` during a recording: the bag holds every sample of both
  publishers and the finding names the injector (node and GID); a clean recording has none;
- a publisher of another node on ``baseline``: the visualizer names it once and keeps its data.

Real DDS, wall clock: assertions on events and counts, never on timings.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip('rclpy')

from geometry_msgs.msg import PointStamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from insar_metrology.bag import RecorderConfig, read_messages  # noqa: E402
from insar_metrology.bag.layout import read_metadata  # noqa: E402
from insar_metrology.bag.recording import INTEGRITY_KEY  # noqa: E402
from insar_metrology.core.integrity import Endpoint  # noqa: E402
from insar_metrology.nodes.attributed import publisher_gid  # noqa: E402
from insar_metrology.nodes.integrity import PublisherWatch, contract_publishers  # noqa: E402
from insar_metrology.nodes.recorder import RecorderNode  # noqa: E402

STORE = get_typestore(Stores.ROS2_JAZZY)
LED1, LASER = '/camera/led1', '/laser/reflector'
REPO_CONFIG = Path(__file__).resolve().parents[2] / 'config'
N = 60                                   # samples per publisher


# ------------------------------------------------------------------------- the rule, no DDS
def _watch(*topics: str) -> PublisherWatch:
    w = PublisherWatch(None)             # observe() needs no node
    for t in topics:
        w.topics[t] = contract_publishers(t)
    return w


def test_contract_publishers_by_namespace_and_list():
    assert contract_publishers('/camera/led1') == (frozenset({'camera'}), '/')
    assert contract_publishers('/side1/camera/led1') == (frozenset({'camera'}), '/side1')
    assert contract_publishers('/clock') == (frozenset({'mast_dynamics', 'sim_clock'}), '')
    assert contract_publishers('/side2/flow') == (frozenset({'sim_clock'}), '')
    assert contract_publishers('/rosout') is None and contract_publishers('/mast/pose') is None


def test_watch_flags_foreign_and_second_publishers_once():
    cam, inj = Endpoint(b'\x01' * 16, 'camera'), Endpoint(b'\x02' * 16, 'injector')
    cam2 = Endpoint(b'\x03' * 16, 'camera')
    w = _watch(LED1)
    assert w.observe(LED1, [cam], 1) == []                         # the contract's publisher: clean
    (f,) = w.observe(LED1, [cam, inj], 2)
    assert (f.publisher, f.first_seen_ns) == (inj, 2) and "not the contract's publisher (camera in /)" in f.why
    assert '/injector' in f.text() and inj.gid.hex() in f.text() and cam.gid.hex() in f.text()
    assert w.observe(LED1, [cam, inj], 3) == []                    # once per finding
    (g,) = w.observe(LED1, [inj, cam2, cam], 4)                    # the first camera stays the topic's
    assert g.publisher == cam2 and 'a second publisher' in g.why
    assert [d['node'] for d in w.as_dicts()] == ['/injector', '/camera']
    assert w.observe(LED1, [], 5) == [] and len(w.findings) == 2   # gone: still evidence

    # a sole publisher of another node; another namespace's camera; a node not known yet
    w = _watch(LASER, '/side1/camera/led1')
    (h,) = w.observe(LASER, [Endpoint(b'\x04' * 16, 'test_publisher')], 1)
    assert "not the contract's publisher (laser_rangefinder in /)" in h.why and 'besides' not in h.why
    (k,) = w.observe('/side1/camera/led1', [Endpoint(b'\x05' * 16, 'camera', '/side2')], 1)
    assert k.publisher.name == '/side2/camera'
    unknown = Endpoint(b'\x06' * 16, '_NODE_NAME_UNKNOWN_', '_NODE_NAMESPACE_UNKNOWN_')
    w = _watch(LED1)
    assert w.observe(LED1, [unknown], 1) == []                     # decided at a later look
    assert w.observe(LED1, [Endpoint(unknown.gid, 'camera')], 2) == []
    (u,) = w.observe(LED1, [Endpoint(unknown.gid, 'camera'), Endpoint(b'\x07' * 16, '_NODE_NAME_UNKNOWN_')], 3)
    assert 'not known yet' in u.why
    assert u.publisher.name == '?' and '?' in u.text()
    w.observe(LED1, [Endpoint(unknown.gid, 'camera'), Endpoint(b'\x07' * 16, 'injector')], 4)
    (d,) = w.as_dicts()                                            # its name, learnt since
    assert d['node'] == '/injector' and "not the contract's publisher (camera in /)" in d['why']


# ------------------------------------------------------------------------- the recorder, real DDS
def _spin_until(executor, condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        executor.spin_once(timeout_sec=0.01)
    return condition()


def _point(i: int, x: float) -> PointStamped:
    msg = PointStamped()
    msg.header.stamp.sec = i
    msg.header.frame_id = 'att'
    msg.point.x = x
    return msg


def _record(ctx, tmp_path, name: str, injector: bool):
    """A recording of ``camera/led1`` and ``laser/reflector`` by their contract nodes (and, with
    ``injector``, a node ``injector`` on ``camera/led1`` too, alive over several discovery polls);
    returns (bag, summary, the injector's GID or None, samples published per (topic, x))."""
    bag = tmp_path / name
    executor = SingleThreadedExecutor(context=ctx)
    recorder = RecorderNode(RecorderConfig(topics=('contract',), output=str(bag), discovery_period_s=0.1),
                            context=ctx)
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    camera = Node('camera', context=ctx)
    laser = Node('laser_rangefinder', context=ctx)
    nodes = [recorder, camera, laser]
    pubs = [(camera.create_publisher(PointStamped, LED1, qos), 1.0),
            (laser.create_publisher(PointStamped, LASER, qos), 2.0)]
    gid = None
    if injector:
        inj = Node('injector', context=ctx)
        nodes.append(inj)
        pub = inj.create_publisher(PointStamped, LED1, qos)
        pubs.append((pub, 3.0))
        gid = publisher_gid(pub)
    for n in nodes:
        executor.add_node(n)
    try:
        assert _spin_until(executor, lambda: all(p.get_subscription_count() >= 1 for p, _ in pubs), 20.0)
        for i in range(N):                        # ~1 s: several discovery polls while all publish
            for p, x in pubs:
                p.publish(_point(i, x))
            t_end = time.monotonic() + 0.015
            while time.monotonic() < t_end:
                executor.spin_once(timeout_sec=0.005)
        assert _spin_until(executor, lambda: recorder.received_count() == N * len(pubs), 20.0), recorder.stats()
        if injector:                              # flagged while recording (before the close's last look)
            assert _spin_until(executor, lambda: recorder.integrity_findings, 10.0)
        summary = recorder.close()
    finally:
        executor.shutdown()
        for n in nodes:
            n.destroy_node()
    return bag, summary, gid


def _by_topic_and_x(bag) -> dict:
    out: dict = {}
    for m in read_messages(bag):
        if m.msgtype == 'geometry_msgs/msg/PointStamped':
            msg = STORE.deserialize_cdr(m.data, m.msgtype)
            out.setdefault((m.topic, msg.point.x), []).append(msg.header.stamp.sec)
    return out


def test_an_injector_during_a_recording_is_recorded_and_named_in_the_bag(ros_context, tmp_path):
    bag, summary, gid = _record(ros_context, tmp_path, 'injected', injector=True)
    # every sample of every publisher, the injector's too (report only: foreign data is evidence)
    assert _by_topic_and_x(bag) == {(LED1, 1.0): list(range(N)), (LED1, 3.0): list(range(N)),
                                    (LASER, 2.0): list(range(N))}
    assert {t.name: (t.received, t.written, t.dropped) for t in summary.topics
            if t.name in (LED1, LASER)} == {LED1: (2 * N, 2 * N, 0), LASER: (N, N, 0)}
    # the finding, once, naming the injector by node and GID
    info = read_metadata(bag)
    assert info['custom_data']['insar_metrology.state'] == 'closed'
    (finding,) = json.loads(info['custom_data'][INTEGRITY_KEY])
    assert (finding['topic'], finding['node'], finding['gid']) == (LED1, '/injector', gid.hex())
    assert "not the contract's publisher (camera in /)" in finding['why'] and finding['first_seen_ns'] > 0
    (line,) = summary.integrity
    assert '/injector' in line and gid.hex() in line and 'graph integrity: ' + line in summary.table()


def test_a_clean_recording_has_no_finding(ros_context, tmp_path):
    bag, summary, _ = _record(ros_context, tmp_path, 'clean', injector=False)
    assert _by_topic_and_x(bag) == {(LED1, 1.0): list(range(N)), (LASER, 2.0): list(range(N))}
    assert json.loads(read_metadata(bag)['custom_data'][INTEGRITY_KEY]) == []
    assert summary.integrity == [] and 'graph integrity' not in summary.table()


# ------------------------------------------------------------------------- the visualizer
def test_the_visualizer_names_a_foreign_publisher_and_shows_its_data(ros_context):
    pytest.importorskip('foxglove')
    from geometry_msgs.msg import PoseWithCovarianceStamped

    from insar_metrology.graph.launch import run_config, scenario_parameters
    from insar_metrology.nodes.visualizer import VisualizerNode
    from insar_metrology.view.config import ViewConfig

    cfg = run_config(str(REPO_CONFIG / 'paper_a.yaml'))
    executor = SingleThreadedExecutor(context=ros_context)
    view = VisualizerNode(view=ViewConfig(port=0), context=ros_context, parameter_overrides=scenario_parameters(cfg))
    inj = Node('injector', context=ros_context)
    pub = inj.create_publisher(PoseWithCovarianceStamped, '/baseline',
                               QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    for n in (view, inj):
        executor.add_node(n)
    try:
        assert _spin_until(executor, lambda: pub.get_subscription_count() >= 1, 20.0)
        msg = PoseWithCovarianceStamped()
        msg.header.stamp.sec, msg.header.frame_id = 7, 'ics'
        pub.publish(msg)
        assert _spin_until(executor, lambda: view._baseline is not None and view.integrity_findings, 20.0)
        _spin_until(executor, lambda: False, 3 * cfg.graph.integrity_poll_s)      # more polls: still one
        (f,) = view.integrity_findings
        assert (f.topic, f.publisher.name, f.publisher.gid) == ('/baseline', '/injector', publisher_gid(pub))
        assert "not the contract's publisher (estimator in /)" in f.why
    finally:
        executor.shutdown()
        view.destroy_node()
        inj.destroy_node()
