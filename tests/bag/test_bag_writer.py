"""SegmentedBagWriter, BagRecorder and the read helpers, without ROS (rosbags + mcap only)."""

from __future__ import annotations

import argparse
import threading
import time

import numpy as np
import pytest
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, \
    QosTime
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from insar_metrology.bag import (
    BagError,
    BagRecorder,
    RecorderConfig,
    SegmentedBagWriter,
    TopicSpec,
    TypeResolver,
    adapt_to_publishers,
    mcap_topic_counts,
    read_messages,
    topic_counts,
)
from insar_metrology.bag.layout import read_metadata
from insar_metrology.bag.read import mcap_messages
from insar_metrology.bag.writer import MCAP_MESSAGE_OVERHEAD_BYTES

STORE = get_typestore(Stores.ROS2_JAZZY)
POSE = 'geometry_msgs/msg/PoseStamped'
POINT = 'geometry_msgs/msg/PointStamped'
INF = QosTime(9223372036, 854775807)


def qos(reliability: QosReliability = QosReliability.RELIABLE,
        durability: QosDurability = QosDurability.VOLATILE, depth: int = 10) -> Qos:
    return Qos(QosHistory.KEEP_LAST, depth, reliability, durability, INF, INF,
               QosLiveliness.AUTOMATIC, INF, False)


def spec(topic: str, msgtype: str, offered: tuple[Qos, ...] = ()) -> TopicSpec:
    definition, _ = TypeResolver().resolve(msgtype)
    return TopicSpec(topic, msgtype, definition.msgdef, definition.rihs01, offered)


def pose_cdr(i: int) -> bytes:
    t = STORE.types
    msg = t[POSE](t['std_msgs/msg/Header'](t['builtin_interfaces/msg/Time'](i, 7), 'mast'),
                  t['geometry_msgs/msg/Pose'](t['geometry_msgs/msg/Point'](i * 0.5, -1.0, 2.0),
                                              t['geometry_msgs/msg/Quaternion'](0., 0., 0., 1.)))
    return bytes(STORE.serialize_cdr(msg, POSE))


def point_cdr(i: int, frame: str = 'edm') -> bytes:
    t = STORE.types
    msg = t[POINT](t['std_msgs/msg/Header'](t['builtin_interfaces/msg/Time'](i, 0), frame),
                   t['geometry_msgs/msg/Point'](float(i), 0.25, -3.0))
    return bytes(STORE.serialize_cdr(msg, POINT))


def write_sequence(writer: SegmentedBagWriter, n_pose: int, n_point: int, seed: int = 3):
    """Interleave the two topics in a seeded random order; returns what was written."""
    rng = np.random.default_rng(seed)
    hp = writer.add_topic(spec('/mast/pose', POSE, (qos(),)))
    hq = writer.add_topic(spec('/edm/point', POINT, (qos(QosReliability.BEST_EFFORT),)))
    order = np.array([0] * n_pose + [1] * n_point)
    rng.shuffle(order)
    written, ip, iq, stamp = [], 0, 0, 1_700_000_000_000_000_000
    for which in order:
        stamp += int(rng.integers(1_000, 2_000_000))
        if which == 0:
            data, topic, handle, ip = pose_cdr(ip), '/mast/pose', hp, ip + 1
        else:
            data, topic, handle, iq = point_cdr(iq), '/edm/point', hq, iq + 1
        writer.write(handle, stamp, data)
        written.append((topic, stamp, data))
    return written


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_split_bag_round_trip_and_metadata(tmp_path, storage):
    bag = tmp_path / 'run'
    limit = 4000
    with SegmentedBagWriter(bag, storage=storage, max_segment_bytes=limit) as writer:
        written = write_sequence(writer, 150, 90)
    ext = '.mcap' if storage == 'mcap' else '.db3'
    # the payload per segment, with overhead, is what decides the split
    sizes = [len(d) + MCAP_MESSAGE_OVERHEAD_BYTES for _, _, d in written]
    expected_segments, acc = 1, 0
    for size in sizes:
        if acc >= limit:
            expected_segments, acc = expected_segments + 1, 0
        acc += size
    files = sorted(p.name for p in bag.iterdir())
    assert files == sorted([f'run_{i}{ext}' for i in range(expected_segments)] + ['metadata.yaml'])
    assert expected_segments >= 5

    got = [(m.topic, m.stamp_ns, m.data) for m in read_messages(bag)]
    assert got == written                       # every message, same order, same bytes
    assert topic_counts(bag) == {'/mast/pose': 150, '/edm/point': 90}

    info = read_metadata(bag)
    assert info['version'] == 9 and info['storage_identifier'] == storage
    assert info['relative_file_paths'] == [f'run_{i}{ext}' for i in range(expected_segments)]
    assert info['message_count'] == 240
    assert sum(f['message_count'] for f in info['files']) == 240
    assert info['starting_time']['nanoseconds_since_epoch'] == written[0][1]
    assert info['duration']['nanoseconds'] == written[-1][1] - written[0][1]
    assert info['custom_data']['insar_metrology.state'] == 'closed'
    topics = {t['topic_metadata']['name']: t for t in info['topics_with_message_count']}
    assert topics['/mast/pose']['message_count'] == 150
    assert topics['/edm/point']['topic_metadata']['type'] == POINT
    assert topics['/edm/point']['topic_metadata']['offered_qos_profiles'][0]['reliability'] \
        == 'best_effort'
    assert topics['/mast/pose']['topic_metadata']['type_description_hash'] == \
        STORE.hash_rihs01(POSE)
    with Reader(bag) as reader:                 # rosbags' view of the same metadata
        assert reader.message_count == 240
        by_topic = reader.topics
        assert by_topic['/mast/pose'].msgcount == 150 and by_topic['/edm/point'].msgcount == 90
        conn = next(c for c in reader.connections if c.topic == '/edm/point')
        assert conn.ext.offered_qos_profiles[0].reliability == QosReliability.BEST_EFFORT
    if storage == 'mcap':                       # a second, independent reader
        assert mcap_topic_counts(bag) == {'/mast/pose': 150, '/edm/point': 90}
        assert sorted((m.topic, m.stamp_ns, m.data) for m in mcap_messages(bag)) == \
            sorted(written)


def test_split_by_duration(tmp_path):
    bag = tmp_path / 'dur'
    with SegmentedBagWriter(bag, max_segment_s=1.0) as writer:
        h = writer.add_topic(spec('/p', POINT))
        for i in range(50):                     # 0.1 s apart: 10 messages per 1 s segment
            writer.write(h, 10**9 * 100 + i * 100_000_000, point_cdr(i))
    info = read_metadata(bag)
    assert [f['message_count'] for f in info['files']] == [10] * 5
    assert [f['duration']['nanoseconds'] for f in info['files']] == [900_000_000] * 5


def test_metadata_lists_closed_segments_while_recording(tmp_path):
    bag = tmp_path / 'live'
    writer = SegmentedBagWriter(bag, max_segment_bytes=1)   # one message per segment
    h = writer.add_topic(spec('/p', POINT))
    for i in range(3):
        writer.write(h, 1000 + i, point_cdr(i))
    info = read_metadata(bag)                  # segments 0 and 1 closed, 2 open
    assert info['relative_file_paths'] == ['live_0.mcap', 'live_1.mcap']
    assert info['custom_data']['insar_metrology.state'] == 'recording'
    assert topic_counts(bag) == {'/p': 2}
    assert (bag / '_open' / 'live_2' / 'live_2.mcap').exists()
    writer.close()
    assert topic_counts(bag) == {'/p': 3}
    assert not (bag / '_open').exists()


def test_writer_refuses_existing_output_and_bad_storage(tmp_path):
    (tmp_path / 'exists').mkdir()
    with pytest.raises(BagError, match='output: .*exists already'):
        SegmentedBagWriter(tmp_path / 'exists')
    with pytest.raises(BagError, match="storage: 'rosbag1'"):
        SegmentedBagWriter(tmp_path / 'new', storage='rosbag1')
    with pytest.raises(BagError, match='max_segment_s'):
        SegmentedBagWriter(tmp_path / 'new', max_segment_s=-1.0)


def test_type_resolver_agrees_with_rosbags_and_names_unknown_types():
    resolver = TypeResolver()
    for msgtype in (POSE, POINT, 'sensor_msgs/msg/NavSatFix'):
        found = resolver.candidates(msgtype)
        assert found, msgtype
        assert {d.rihs01 for d in found} == {STORE.hash_rihs01(msgtype)}
    # the hash of a publisher selects the definition; a mismatch is reported, not hidden
    _, ok = resolver.resolve(POSE, 'RIHS01_' + 'ab' * 32)
    assert ok is False
    with pytest.raises(BagError, match='no message definition found for nopkg/msg/Nothing'):
        resolver.resolve('nopkg/msg/Nothing')


def test_qos_adaptation_follows_ros2_bag():
    rel, be = qos(), qos(QosReliability.BEST_EFFORT)
    tl = qos(durability=QosDurability.TRANSIENT_LOCAL)
    assert adapt_to_publishers([rel, rel], 5).reliable is True
    assert adapt_to_publishers([rel, be], 5).reliable is False
    assert adapt_to_publishers([tl, tl], 5).transient_local is True
    assert adapt_to_publishers([tl, rel], 5).transient_local is False
    assert adapt_to_publishers([], 5) == adapt_to_publishers([rel], 5)


def test_recorder_counts_drops_when_the_queue_is_full(tmp_path):
    recorder = BagRecorder(tmp_path / 'drops', RecorderConfig(queue_size=2, flush_period_s=0.0))
    h = recorder.add_topic(spec('/p', POINT))
    entered, release = threading.Event(), threading.Event()
    real_write = recorder._writer.write

    def blocked_write(*args):
        entered.set()
        release.wait(10)
        real_write(*args)

    recorder._writer.write = blocked_write
    assert recorder.offer(h, 1, point_cdr(0))         # taken by the writer, which blocks
    assert entered.wait(5)
    accepted = [recorder.offer(h, 2 + i, point_cdr(1 + i)) for i in range(9)]
    assert accepted == [True, True] + [False] * 7      # queue of 2, the rest dropped
    release.set()
    summary = recorder.close()
    (stats,) = summary.topics
    assert (stats.received, stats.written, stats.dropped) == (10, 3, 7)
    assert summary.dropped == 7
    assert topic_counts(tmp_path / 'drops') == {'/p': 3}
    info = read_metadata(tmp_path / 'drops')
    assert info['custom_data']['insar_metrology.dropped'] == '{"/p": 7}'
    assert '/p' in summary.table() and ' 7 ' in summary.table()


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_recorder_flushes_periodically(tmp_path, storage):
    recorder = BagRecorder(tmp_path / 'flush', RecorderConfig(storage=storage,
                                                              flush_period_s=0.05))
    h = recorder.add_topic(spec('/p', POINT))
    for i in range(20):
        recorder.offer(h, 1000 + i, point_cdr(i))
    if storage == 'mcap':
        open_file = tmp_path / 'flush' / '_open' / 'flush_0' / 'flush_0.mcap'
        deadline = time.monotonic() + 5
        # header (and nothing else) until the first flush writes the chunk
        while (not open_file.exists() or open_file.stat().st_size < 20 * len(point_cdr(0))) \
                and time.monotonic() < deadline:
            time.sleep(0.02)
        # after a flush the file holds a whole chunk with the 20 messages (> 20 payloads)
        assert open_file.stat().st_size > 20 * len(point_cdr(0))
    summary = recorder.close()
    assert summary.topics[0].written == 20 and not summary.error
    assert topic_counts(tmp_path / 'flush') == {'/p': 20}


def test_bag_cli_registers_salvage(tmp_path, capsys):
    parser = argparse.ArgumentParser(prog='insar-metrology')
    sub = parser.add_subparsers(dest='command', required=True)
    from insar_metrology.cli.bag import add_bag_commands
    add_bag_commands(sub)
    bag = tmp_path / 'c'
    with SegmentedBagWriter(bag) as writer:
        h = writer.add_topic(spec('/p', POINT))
        writer.write(h, 5, point_cdr(0))
    args = parser.parse_args(['bag', 'salvage', str(bag)])
    assert args.func(args) == 0
    assert '1 message(s)' in capsys.readouterr().out
    args = parser.parse_args(['bag', 'salvage', str(tmp_path / 'missing')])
    assert args.func(args) == 1
    assert 'missing: not a directory' in capsys.readouterr().err
