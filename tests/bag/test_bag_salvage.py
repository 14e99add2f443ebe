"""Salvage after a real SIGKILL of a writing process (no ROS: the writer is driven directly)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from rosbags.typesys import Stores, get_typestore

from insar_metrology.bag import BagError, read_messages, salvage, topic_counts
from insar_metrology.bag.layout import read_metadata

STORE = get_typestore(Stores.ROS2_JAZZY)

# The child writes segments of 40 messages (max_segment_bytes), then in the open segment
# `flushed` messages, flushes, prints the file size, `pending` more (never flushed), and
# SIGKILLs itself: the open segment has no footer and a chunk that only lived in memory.
CHILD = textwrap.dedent('''
    import os, signal, sys
    from insar_metrology.bag import SegmentedBagWriter, TopicSpec, TypeResolver
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    t = store.types
    bag, storage, closed, flushed, pending, cut = sys.argv[1], sys.argv[2], *map(int, sys.argv[3:])
    d, _ = TypeResolver().resolve('geometry_msgs/msg/PointStamped')
    def cdr(i):
        m = t['geometry_msgs/msg/PointStamped'](
            t['std_msgs/msg/Header'](t['builtin_interfaces/msg/Time'](i, 0), 'edm'),
            t['geometry_msgs/msg/Point'](float(i), 0.0, 0.0))
        return bytes(store.serialize_cdr(m, 'geometry_msgs/msg/PointStamped'))
    size = 40 * (len(cdr(0)) + 31)
    w = SegmentedBagWriter(bag, storage=storage, max_segment_bytes=size)
    h = w.add_topic(TopicSpec('/p', d.msgtype, d.msgdef, d.rihs01))
    i = 0
    for _ in range(closed * 40 + flushed):
        w.write(h, 10**9 + i, cdr(i)); i += 1
    w.flush()
    open_file = w.path / '_open' / f'{w.path.name}_{w.segment_index}'
    f = next(open_file.iterdir())
    print(os.path.getsize(f), flush=True)
    for _ in range(pending):
        w.write(h, 10**9 + i, cdr(i)); i += 1
    if cut:
        w.flush()
        print(os.path.getsize(f), flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
''')


def crash(bag: Path, storage: str, closed: int, flushed: int, pending: int,
          cut: bool = False) -> list[int]:
    env = dict(os.environ)                  # children import the installed package, like the test
    proc = subprocess.run([sys.executable, '-c', CHILD, str(bag), storage, str(closed),
                           str(flushed), str(pending), str(int(cut))],
                          capture_output=True, text=True, env=env, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    return [int(x) for x in proc.stdout.split()]


def stamps_sec(bag: Path) -> list[int]:
    return [STORE.deserialize_cdr(m.data, m.msgtype).header.stamp.sec for m in read_messages(bag)]


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_sigkill_loses_only_the_unflushed_tail(tmp_path, storage):
    bag = tmp_path / 'k'
    crash(bag, storage, closed=3, flushed=25, pending=7)
    ext = '.mcap' if storage == 'mcap' else '.db3'
    # before salvage: the metadata lists the 3 closed segments, which read back intact
    assert read_metadata(bag)['relative_file_paths'] == [f'k_{i}{ext}' for i in range(3)]
    assert stamps_sec(bag) == list(range(120))
    assert (bag / '_open' / 'k_3' / f'k_3{ext}').exists()
    with pytest.raises(BagError, match='still being recorded'):
        # a LOCK naming a live process (this test's parent) is respected
        (bag / '_open' / 'LOCK').write_text(f'{os.getppid()}\n')
        salvage(bag)
    report = salvage(bag, force=True)
    assert [r.path for r in report.recovered] == [f'k_3{ext}']
    # exactly the flushed messages come back; the 7 that never left memory are lost
    assert report.recovered[0].message_count == 25
    assert stamps_sec(bag) == list(range(145))
    info = read_metadata(bag)
    assert info['relative_file_paths'] == [f'k_{i}{ext}' for i in range(4)]
    assert [f['message_count'] for f in info['files']] == [40, 40, 40, 25]
    assert info['message_count'] == 145
    assert info['files'][3]['starting_time']['nanoseconds_since_epoch'] == 10**9 + 120
    assert info['files'][3]['duration']['nanoseconds'] == 24
    assert info['custom_data']['insar_metrology.state'] == 'salvaged'
    topic = info['topics_with_message_count'][0]['topic_metadata']
    assert topic['type_description_hash'] == STORE.hash_rihs01('geometry_msgs/msg/PointStamped')
    assert not (bag / '_open').exists()
    # idempotent: a second salvage changes nothing
    assert salvage(bag).message_count == 145


def test_salvage_stops_at_a_cut_chunk(tmp_path):
    bag = tmp_path / 'cut'
    size_first, size_second = crash(bag, 'mcap', closed=1, flushed=20, pending=15, cut=True)
    open_file = bag / '_open' / 'cut_1' / 'cut_1.mcap'
    assert open_file.stat().st_size == size_second
    # cut the file inside the second chunk, as a crash in the middle of its write would
    with open(open_file, 'r+b') as f:
        f.truncate((size_first + size_second) // 2)
    report = salvage(bag)
    (rec,) = report.recovered
    assert rec.message_count == 20 and 'EOFError' in rec.stopped_at
    assert topic_counts(bag) == {'/p': 60}
    assert stamps_sec(bag) == list(range(60))


def test_salvage_cli_json(tmp_path):
    bag = tmp_path / 'j'
    crash(bag, 'mcap', closed=0, flushed=12, pending=0)
    env = dict(os.environ)                  # children import the installed package, like the test
    code = ('import sys, argparse; from insar_metrology.cli.bag import add_bag_commands\n'
            'p = argparse.ArgumentParser(); add_bag_commands(p.add_subparsers())\n'
            'a = p.parse_args(sys.argv[1:]); sys.exit(a.func(a))')
    out = subprocess.run([sys.executable, '-c', code, 'bag', 'salvage', str(bag), '--json'],
                         capture_output=True, text=True, env=env, timeout=60)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report['message_count'] == 12
    assert report['recovered'][0]['how'] == 'mcap-prefix'
