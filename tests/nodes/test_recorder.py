"""
The recorder node with real DDS and real rosbag2 files: in-process (the Python API, in a test
executor) and as a subprocess stopped by SIGINT, SIGTERM and SIGKILL.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip('rclpy')

from geometry_msgs.msg import PointStamped, PoseStamped  # noqa: E402
from rclpy.duration import Duration  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rosbags.rosbag2 import Reader  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from insar_metrology.bag import (  # noqa: E402
    RecorderConfig,
    mcap_topic_counts,
    read_messages,
    salvage,
    topic_counts,
)
from insar_metrology.bag.layout import read_metadata  # noqa: E402
from insar_metrology.nodes.recorder import DRAIN_PERIODS, RecorderNode  # noqa: E402

STORE = get_typestore(Stores.ROS2_JAZZY)
DOMAIN_ID = 1 + os.getpid() % 101          # 1..101, distinct for concurrent runs
POSE_TOPIC, POINT_TOPIC = '/mast/pose', '/edm/point'


@pytest.fixture(scope='module', autouse=True)
def ros_env():
    """Private DDS domain, localhost discovery; for this process and the recorders it starts."""
    keys = ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')
    old = {k: os.environ.get(k) for k in keys}
    os.environ['ROS_DOMAIN_ID'] = str(DOMAIN_ID)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    yield
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture
def ctx():
    context = rclpy.Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)


def reliable(depth: int) -> QoSProfile:
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)


def best_effort(depth: int) -> QoSProfile:
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT)


def spin_until(executor, condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        executor.spin_once(timeout_sec=0.01)
    return condition()


def wait_matched(publishers, timeout_s: float, executor=None) -> None:
    deadline = time.monotonic() + timeout_s
    while not all(p.get_subscription_count() >= 1 for p in publishers):
        assert time.monotonic() < deadline, 'the recorder never subscribed'
        if executor is not None:
            executor.spin_once(timeout_sec=0.01)
        else:
            time.sleep(0.02)


def pose(i: int) -> PoseStamped:
    msg = PoseStamped()
    msg.header.stamp.sec = i
    msg.header.frame_id = 'mast_tip'
    msg.pose.position.x = 0.5 * i
    msg.pose.orientation.w = 1.0
    return msg


def point(i: int) -> PointStamped:
    msg = PointStamped()
    msg.header.stamp.sec = i
    msg.header.frame_id = 'edm'
    msg.point.x = float(i)
    return msg


def stamps_by_topic(bag: Path) -> dict[str, list[int]]:
    """header.stamp.sec of every message, per topic, in bag order (the publish index)."""
    out: dict[str, list[int]] = {}
    for m in read_messages(bag):
        if m.msgtype not in ('geometry_msgs/msg/PoseStamped', 'geometry_msgs/msg/PointStamped'):
            continue                       # /rosout, /parameter_events of an all-topics bag
        out.setdefault(m.topic, []).append(
            STORE.deserialize_cdr(m.data, m.msgtype).header.stamp.sec)
    return out


def publish_paced(pubs_and_makers, n: int, executor=None, every: int = 20,
                  pause_s: float = 0.002) -> None:
    for i in range(n):
        for pub, make in pubs_and_makers:
            pub.publish(make(i))
        if i % every == every - 1:
            if executor is not None:
                executor.spin_once(timeout_sec=pause_s)
            else:
                time.sleep(pause_s)


# ------------------------------------------------------------------------- in-process
def test_in_process_counts_content_metadata_and_qos(ctx, tmp_path):
    n = 300
    bag = tmp_path / 'inproc'
    executor = SingleThreadedExecutor(context=ctx)
    recorder = RecorderNode(RecorderConfig(topics=(POSE_TOPIC, POINT_TOPIC), output=str(bag),
                                           max_segment_bytes=8000, discovery_period_s=0.1,
                                           flush_period_s=0.2), context=ctx)
    test = Node('test_publisher', context=ctx)
    executor.add_node(recorder)
    executor.add_node(test)
    try:
        pose_pub = test.create_publisher(PoseStamped, POSE_TOPIC, reliable(100))
        point_pub = test.create_publisher(PointStamped, POINT_TOPIC, reliable(100))
        wait_matched([pose_pub, point_pub], 10.0, executor)
        t0 = time.time_ns()
        publish_paced([(pose_pub, pose), (point_pub, point)], n, executor)
        assert spin_until(executor, lambda: sum(s.written for s in recorder.stats()) == 2 * n,
                          10.0), recorder.stats()
        t1 = time.time_ns()
        sub_info = [i for i in test.get_subscriptions_info_by_topic(POSE_TOPIC)
                    if i.node_name == 'recorder']
        assert sub_info[0].qos_profile.reliability == ReliabilityPolicy.RELIABLE
        summary = recorder.close()
    finally:
        executor.shutdown()
        recorder.destroy_node()
        test.destroy_node()

    assert {t.name: (t.received, t.written, t.dropped, t.lost) for t in summary.topics} == {
        POSE_TOPIC: (n, n, 0, 0), POINT_TOPIC: (n, n, 0, 0)}
    # every message, in publish order, with its content
    assert stamps_by_topic(bag) == {POSE_TOPIC: list(range(n)), POINT_TOPIC: list(range(n))}
    first = next(m for m in read_messages(bag) if m.topic == POSE_TOPIC)
    decoded = STORE.deserialize_cdr(first.data, first.msgtype)
    assert decoded.header.frame_id == 'mast_tip' and decoded.pose.orientation.w == 1.0
    # receive-time stamps (the node clock), not header stamps
    stamps = [m.stamp_ns for m in read_messages(bag)]
    assert t0 <= min(stamps) and max(stamps) <= t1
    # the mcap library reads the same bag
    assert mcap_topic_counts(bag) == {POSE_TOPIC: n, POINT_TOPIC: n}
    # metadata: split bag, types, counts, the publishers' offered QoS
    info = read_metadata(bag)
    assert len(info['relative_file_paths']) >= 3
    assert info['relative_file_paths'] == [f'inproc_{i}.mcap'
                                           for i in range(len(info['relative_file_paths']))]
    assert info['message_count'] == 2 * n == sum(f['message_count'] for f in info['files'])
    topics = {t['topic_metadata']['name']: t for t in info['topics_with_message_count']}
    assert {k: (v['topic_metadata']['type'], v['message_count']) for k, v in topics.items()} == {
        POSE_TOPIC: ('geometry_msgs/msg/PoseStamped', n),
        POINT_TOPIC: ('geometry_msgs/msg/PointStamped', n)}
    (offered,) = topics[POSE_TOPIC]['topic_metadata']['offered_qos_profiles']
    # as discovery reports it (ros2 bag stores the same): history and depth are not announced
    assert (offered['reliability'], offered['durability'], offered['history'],
            offered['depth']) == ('reliable', 'volatile', 'unknown', 0)
    assert offered['deadline'] == {'sec': 9223372036, 'nsec': 854775807}
    assert topics[POSE_TOPIC]['topic_metadata']['type_description_hash'] == \
        STORE.hash_rihs01('geometry_msgs/msg/PoseStamped')
    assert info['custom_data']['insar_metrology.state'] == 'closed'
    assert json.loads(info['custom_data']['insar_metrology.dropped']) == {POSE_TOPIC: 0,
                                                                         POINT_TOPIC: 0}
    with Reader(bag) as reader:
        assert {k: v.msgcount for k, v in reader.topics.items()} == {POSE_TOPIC: n,
                                                                     POINT_TOPIC: n}


def test_all_topics_late_topics_qos_adaptation_sqlite3(ctx, tmp_path):
    n = 200
    bag = tmp_path / 'alltopics'
    executor = SingleThreadedExecutor(context=ctx)
    test = Node('test_publisher', context=ctx)
    rel_pub = test.create_publisher(PoseStamped, '/mixed', reliable(50))
    be_pub = test.create_publisher(PoseStamped, '/mixed', best_effort(50))
    tl_pub = test.create_publisher(
        PointStamped, '/latched',
        QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE,
                   durability=DurabilityPolicy.TRANSIENT_LOCAL))
    hidden_pub = test.create_publisher(PointStamped, '/_hidden', reliable(10))
    for i in range(3):
        tl_pub.publish(point(i))              # before the recorder exists: latched history
    recorder = RecorderNode(RecorderConfig(output=str(bag), storage='sqlite3',
                                           max_segment_s=0.02, discovery_period_s=0.1),
                            context=ctx)
    executor.add_node(recorder)
    executor.add_node(test)
    try:
        assert spin_until(executor, lambda: {'/mixed', '/latched'} <= set(
            recorder.recorded_topics()), 10.0)
        # a topic that appears after the recorder started is picked up
        late_pub = test.create_publisher(PointStamped, '/late', reliable(100))
        wait_matched([late_pub, rel_pub, be_pub], 10.0, executor)
        publish_paced([(late_pub, point), (rel_pub, pose)], n, executor, pause_s=0.01)
        hidden_pub.publish(point(0))
        assert spin_until(executor, lambda: {s.name: s.written for s in recorder.stats()}.get(
            '/late') == n, 10.0)
        assert spin_until(executor, lambda: {s.name: s.written for s in recorder.stats()}.get(
            '/latched') == 3, 5.0)
        subs = {i.node_name: i for i in test.get_subscriptions_info_by_topic('/mixed')}
        assert subs['recorder'].qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
        subs = {i.node_name: i for i in test.get_subscriptions_info_by_topic('/latched')}
        assert subs['recorder'].qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
        summary = recorder.close()
    finally:
        executor.shutdown()
        recorder.destroy_node()
        test.destroy_node()

    counts = topic_counts(bag)
    assert counts['/late'] == n and counts['/latched'] == 3
    assert 0 < counts['/mixed'] <= n                 # best effort: recorded, not guaranteed
    assert '/_hidden' not in counts and '/_hidden' not in recorder.recorded_topics()
    assert {t.name: t.written for t in summary.topics} == {
        **{k: v for k, v in counts.items()}, **{t.name: 0 for t in summary.topics
                                                if t.name not in counts}}
    assert all(t.dropped == 0 for t in summary.topics)
    assert stamps_by_topic(bag)['/late'] == list(range(n))
    info = read_metadata(bag)
    assert info['storage_identifier'] == 'sqlite3'
    assert all(p.endswith('.db3') for p in info['relative_file_paths'])
    assert len(info['relative_file_paths']) >= 2      # split by duration
    topics = {t['topic_metadata']['name']: t['topic_metadata']
              for t in info['topics_with_message_count']}
    assert sorted(q['reliability'] for q in topics['/mixed']['offered_qos_profiles']) == \
        ['best_effort', 'reliable']
    assert topics['/latched']['offered_qos_profiles'][0]['durability'] == 'transient_local'


# ------------------------------------------------------------------------- subprocesses
def start_recorder(tmp_path: Path, bag: Path, *params: str) -> tuple[subprocess.Popen, Path]:
    env = {**os.environ, 'PYTHONUNBUFFERED': '1'}      # the installed package, as the test imports
    log = tmp_path / f'{bag.name}.log'
    args = [sys.executable, '-m', 'insar_metrology.nodes.recorder', '--ros-args',
            '-p', f'output:={bag}', '-p', f'topics:=[{POSE_TOPIC},{POINT_TOPIC}]',
            '-p', 'discovery_period_s:=0.1']
    for p in params:
        args += ['-p', p]
    with open(log, 'wb') as out:
        proc = subprocess.Popen(args, env=env, stdout=out, stderr=subprocess.STDOUT)
    return proc, log


def publish_to_subprocess(ctx, n: int, depth: int = 1000) -> None:
    node = Node('test_publisher', context=ctx)
    try:
        pubs = [node.create_publisher(PoseStamped, POSE_TOPIC, reliable(depth)),
                node.create_publisher(PointStamped, POINT_TOPIC, reliable(depth))]
        wait_matched(pubs, 30.0)
        publish_paced(list(zip(pubs, (pose, point))), n)
        for pub in pubs:     # the recorder's reader has every message (acknowledged)
            assert pub.wait_for_all_acked(Duration(seconds=10))
    finally:
        node.destroy_node()


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_signal_stops_recorder_without_loss(ctx, tmp_path, sig):
    n = 400
    bag = tmp_path / f'sig{int(sig)}'
    proc, log = start_recorder(tmp_path, bag, 'max_segment_bytes:=20000')
    try:
        publish_to_subprocess(ctx, n)
        proc.send_signal(sig)             # at once: what DDS holds must be drained, not lost
        assert proc.wait(timeout=30) == 0, log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
    text = log.read_text()
    assert f'{POSE_TOPIC}' in text and 'total' in text        # the closing table
    assert stamps_by_topic(bag) == {POSE_TOPIC: list(range(n)), POINT_TOPIC: list(range(n))}
    info = read_metadata(bag)
    assert info['custom_data']['insar_metrology.state'] == 'closed'
    assert info['message_count'] == 2 * n
    assert not (bag / '_open').exists()


LIVE_HZ = 20.0                               # the live publisher of the drain tests


def test_drain_with_a_live_publisher_is_bounded_and_takes_the_backlog(ctx, tmp_path):
    """In process: a 20 Hz publisher in the drain's own executor (it never lets the recorder go
    quiet) and a backlog of points acknowledged before the stop, with a drain period so short that
    the backlog is left to the final sweep: the drain ends after at most DRAIN_PERIODS periods,
    and every message published before it is in the closed bag."""
    n = 500
    bag = tmp_path / 'drained'
    executor = SingleThreadedExecutor(context=ctx)
    recorder = RecorderNode(RecorderConfig(topics=(POSE_TOPIC, POINT_TOPIC), output=str(bag),
                                           discovery_period_s=0.1), context=ctx)
    test = Node('test_publisher', context=ctx)
    pose_pub = test.create_publisher(PoseStamped, POSE_TOPIC, reliable(1000))
    point_pub = test.create_publisher(PointStamped, POINT_TOPIC, reliable(1000))
    sent = []

    def tick() -> None:
        pose_pub.publish(pose(len(sent)))
        sent.append(len(sent))

    for node in (recorder, test):
        executor.add_node(node)
    try:
        wait_matched([pose_pub, point_pub], 10.0, executor)
        test.create_timer(1.0 / LIVE_HZ, tick)
        assert spin_until(executor, lambda: len(sent) >= 10, 30.0)
        for i in range(n):                       # the backlog: not taken before the stop
            point_pub.publish(point(i))
        assert point_pub.wait_for_all_acked(Duration(seconds=10))
        assert pose_pub.wait_for_all_acked(Duration(seconds=10))
        before = len(sent)                       # published before the stop
        quiet_s = 0.001
        recorder.drain(executor, quiet_s=quiet_s)
        result = recorder.drain_result
        summary = recorder.close()
    finally:
        executor.shutdown()
        recorder.destroy_node()
        test.destroy_node()
    assert not result.cut and result.swept > 0, result          # the sweep took what was queued
    # spun until the cap, plus at most one spin of the executor's callbacks (margin: 20 ms)
    assert result.periods <= DRAIN_PERIODS + 0.02 / quiet_s, result
    stamps = stamps_by_topic(bag)
    assert stamps[POINT_TOPIC] == list(range(n))
    assert stamps[POSE_TOPIC][:before] == list(range(before))
    assert summary.dropped == 0 and read_metadata(bag)['custom_data']['insar_metrology.state'] == 'closed'


def test_sigint_with_a_live_20hz_publisher_drains_bounded_and_loses_nothing(ctx, tmp_path):
    """
    The recorder process stopped by SIGINT while a 20 Hz publisher keeps publishing (it used to
    wait for a 0.2 s quiet spell that never came, until drain_timeout_s): it exits 0 after at most
    DRAIN_PERIODS drain periods (its log), the bag is closed and readable, and every message
    acknowledged before the signal is in it.
    """
    bag = tmp_path / 'live'
    proc, log = start_recorder(tmp_path, bag)
    node = Node('test_publisher', context=ctx)
    try:
        pub = node.create_publisher(PoseStamped, POSE_TOPIC, reliable(1000))
        wait_matched([pub], 30.0)
        i, stop_at, stopped = 0, 40, None
        while proc.poll() is None and i < stop_at + int(120 * LIVE_HZ):   # a hang: ends the loop
            pub.publish(pose(i))
            if i == stop_at:
                assert pub.wait_for_all_acked(Duration(seconds=10))    # the recorder's reader has 0..i
                proc.send_signal(signal.SIGINT)
                stopped = i
            i += 1
            time.sleep(1.0 / LIVE_HZ)
        assert proc.wait(timeout=30) == 0, log.read_text()
    finally:
        node.destroy_node()
        if proc.poll() is None:
            proc.kill()
    text = log.read_text()
    assert 'drain stopped after' not in text, text
    line = next(ln for ln in text.splitlines() if 'drained' in ln)
    periods = float(line.split(' drain period(s)')[0].rsplit(' ', 1)[1])
    assert periods <= DRAIN_PERIODS + 0.5, line           # margin: one late spin on a loaded machine
    assert i - stopped <= int(60 * LIVE_HZ), f'{i - stopped} published after SIGINT'
    poses = stamps_by_topic(bag)[POSE_TOPIC]
    assert poses == list(range(len(poses))) and len(poses) > stopped, (stopped, poses[-5:])
    info = read_metadata(bag)
    assert info['custom_data']['insar_metrology.state'] == 'closed' and not (bag / '_open').exists()
    assert info['message_count'] == len(poses)
    print(f'SIGINT at {stopped}: {len(poses)} recorded, {i - stopped} published until the exit; {line}')


def test_sigkill_loses_at_most_the_open_segment_and_salvage_recovers(ctx, tmp_path):
    n = 400
    bag = tmp_path / 'killed'
    proc, log = start_recorder(tmp_path, bag, 'max_segment_bytes:=6000', 'flush_period_s:=0.1')
    try:
        publish_to_subprocess(ctx, n)
        time.sleep(1.0)                   # several flush periods
        proc.kill()
        assert proc.wait(timeout=10) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
    before = read_metadata(bag)
    assert before['custom_data']['insar_metrology.state'] == 'recording'
    closed_files = list(before['relative_file_paths'])
    assert len(closed_files) >= 2
    closed = stamps_by_topic(bag)           # closed segments read back as they are
    n_closed = sum(len(v) for v in closed.values())
    assert 0 < n_closed < 2 * n
    for topic, stamps in closed.items():   # a contiguous prefix per topic
        assert stamps == list(range(len(stamps))), topic
    assert list((bag / '_open').iterdir()), 'no open segment left behind'

    report = salvage(bag)
    assert len(report.recovered) == 1 and report.recovered[0].how == 'mcap-prefix'
    recovered = report.recovered[0].message_count
    assert recovered > 0
    after = stamps_by_topic(bag)
    n_after = sum(len(v) for v in after.values())
    assert n_after == n_closed + recovered <= 2 * n
    for topic, stamps in after.items():    # still a contiguous prefix, closed part unchanged
        assert stamps == list(range(len(stamps))), topic
        assert stamps[:len(closed.get(topic, []))] == closed.get(topic, [])
    info = read_metadata(bag)
    assert info['relative_file_paths'][:len(closed_files)] == closed_files
    assert info['message_count'] == n_after
    assert info['custom_data']['insar_metrology.state'] == 'salvaged'
    print(f'SIGKILL: {n_closed} in closed segments, {recovered} salvaged, '
          f'{2 * n - n_after} lost of {2 * n}')
