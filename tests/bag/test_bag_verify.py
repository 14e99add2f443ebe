"""
``bag verify`` and the CRCs it checks, against the ``mcap`` library as the second implementation;
salvage of a damaged chunk and of a bag copied under another name; replay of a damaged recording.
"""

from __future__ import annotations

import json
import shutil
import zlib
from collections import Counter
from pathlib import Path

import pytest
from mcap.records import Chunk, DataEnd, Footer, Message
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader, breakup_chunk
from rosbags.rosbag2 import StoragePlugin, Writer

from insar_metrology.bag import read_messages, salvage, topic_counts, verify_bag
from insar_metrology.bag.layout import read_metadata
from insar_metrology.cli import main
from test_bag_corruption import make_bag
from test_bag_writer import POINT, point_cdr, spec


@pytest.fixture(scope='module')
def mcap_bag(tmp_path_factory):
    bag = tmp_path_factory.mktemp('v') / 'rec'
    make_bag(bag, 'mcap')
    return bag


def chunks_of(fpath: Path) -> list[tuple[Chunk, list[Message]]]:
    """The chunks of an MCAP file and their messages, read by the ``mcap`` library."""
    out = []
    for record in StreamReader(str(fpath), emit_chunks=True, validate_crcs=True).records:
        if isinstance(record, Chunk):
            out.append((record, [r for r in breakup_chunk(record, validate_crc=True)
                                 if isinstance(r, Message)]))
    return out


def test_writer_computes_every_crc_and_mcap_agrees(mcap_bag):
    for fpath in sorted(mcap_bag.glob('*.mcap')):
        records = list(StreamReader(str(fpath), emit_chunks=True, validate_crcs=True).records)
        chunks = [r for r in records if isinstance(r, Chunk)]
        assert len(chunks) >= 2 and all(c.uncompressed_crc for c in chunks)
        for c in chunks:       # the stored CRC is the CRC-32 of the uncompressed records
            assert c.uncompressed_crc == zlib.crc32(c.data)
        (data_end,) = [r for r in records if isinstance(r, DataEnd)]
        (footer,) = [r for r in records if isinstance(r, Footer)]
        assert data_end.data_section_crc and footer.summary_crc
        with open(fpath, 'rb') as stream:       # the mcap library checks the summary CRC too
            summary = make_reader(stream, validate_crcs=True).get_summary()
        assert summary is not None and summary.statistics.message_count == sum(
            len(m) for _, m in chunks_of(fpath))


def test_verify_intact_bag(mcap_bag, capsys):
    report = verify_bag(mcap_bag)
    assert report.ok and report.messages == 300 == read_metadata(mcap_bag)['message_count']
    assert main(['bag', 'verify', str(mcap_bag), '--json']) == 0
    out = json.loads(capsys.readouterr().out)
    assert out['ok'] and out['problems'] == [] and out['message_count'] == 300
    assert [s['chunks'] for s in out['segments']] == [len(chunks_of(f)) for f in
                                                      sorted(mcap_bag.glob('*.mcap'))]


def test_rosbags_alone_writes_no_crc_so_a_flip_passes(tmp_path):
    """Why the writer computes CRCs: a bag of rosbags' own writer cannot be checked."""
    w = Writer(tmp_path / 'plain', version=9, storage_plugin=StoragePlugin.MCAP)
    w.open()
    s = spec('/p', POINT)
    conn = w.add_connection(s.name, s.msgtype, msgdef=s.msgdef, rihs01=s.rihs01)
    for i in range(20):
        w.write(conn, 10**9 + i, point_cdr(i))
    w.close()
    fpath = tmp_path / 'plain' / 'plain.mcap'
    data = bytearray(fpath.read_bytes())
    at = data.index(point_cdr(7)) + 30            # inside message 7's x coordinate
    data[at] ^= 0x10
    fpath.write_bytes(bytes(data))
    report = verify_bag(tmp_path / 'plain')
    notes = ' / '.join(report.files[0].notes)
    assert report.ok and '1 chunk(s) without a CRC' in notes and 'no data-section CRC' in notes


def test_damaged_chunk_is_named_and_salvage_keeps_the_others(mcap_bag, tmp_path, capsys):
    bag = tmp_path / 'other_name'
    shutil.copytree(mcap_bag, bag)
    fpath = sorted(bag.glob('*.mcap'))[0]
    chunks = chunks_of(fpath)
    with open(fpath, 'rb') as stream:
        index = make_reader(stream).get_summary().chunk_indexes
    k = 2
    victim, lost = chunks[k]
    offset = index[k].chunk_start_offset
    data = bytearray(fpath.read_bytes())
    data[offset + 200] ^= 0x01                     # inside the chunk's records
    fpath.write_bytes(bytes(data))
    # the chunk's records start after opcode, length, 3 x u64, the CRC, '' and its size
    flipped = bytearray(victim.data)
    flipped[200 - (9 + 24 + 4 + 4 + 8)] ^= 0x01
    topics = sorted({c.topic for c in make_reader(open(fpath, 'rb')).get_summary().channels.values()
                     if c.id in {m.channel_id for m in lost}})

    assert main(['bag', 'verify', str(bag)]) == 1
    out, err = capsys.readouterr()
    assert err.strip() == (f'insar-metrology bag verify: error: {fpath}: damaged chunk at '
                           f'offset {offset} ({", ".join(topics)}): CRC mismatch (stored '
                           f'0x{victim.uncompressed_crc:08x}, computed '
                           f'0x{zlib.crc32(flipped):08x})')
    assert 'DAMAGED' in out

    report = salvage(bag)
    (rec,) = report.recovered
    assert rec.how == 'mcap-good-chunks' and rec.path == fpath.name
    assert (bag / '_damaged' / fpath.name).read_bytes() == bytes(data)      # original kept
    assert verify_bag(bag).ok
    lost_keys = {(m.log_time, bytes(m.data)) for m in lost}
    before = [(m.topic, m.stamp_ns, m.data) for m in read_messages(mcap_bag)]
    after = [(m.topic, m.stamp_ns, m.data) for m in read_messages(bag)]
    # exactly the good chunks: every message but those of the damaged chunk
    assert Counter(after) == Counter(x for x in before if (x[1], x[2]) not in lost_keys)
    assert len(after) == 300 - len(lost) and report.message_count == len(after)
    assert read_metadata(bag)['message_count'] == len(after)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_salvage_of_a_bag_copied_under_another_name(tmp_path, storage):
    orig = tmp_path / 'recorded'
    make_bag(orig, storage)
    copy = tmp_path / 'copied'
    shutil.copytree(orig, copy)
    meta = read_metadata(copy)
    report = salvage(copy)
    assert report.message_count == 300 and not report.recovered
    new = read_metadata(copy)
    assert new['relative_file_paths'] == meta['relative_file_paths']
    assert new['message_count'] == meta['message_count'] == 300
    assert topic_counts(copy) == topic_counts(orig) == {'/mast/pose': 150, '/edm/point': 150}


def test_sqlite3_damage_is_refused_and_changes_nothing(tmp_path, capsys):
    bag = tmp_path / 's'
    make_bag(bag, 'sqlite3')
    fpath = sorted(bag.glob('*.db3'))[1]
    fpath.write_bytes(fpath.read_bytes()[:fpath.stat().st_size // 2])
    meta = (bag / 'metadata.yaml').read_bytes()
    assert main(['bag', 'verify', str(bag)]) == 1
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and f'{fpath}: not a readable sqlite3 database' in err
    assert main(['bag', 'salvage', str(bag)]) == 1
    err = capsys.readouterr().err
    assert err.startswith('insar-metrology bag salvage: error: ') and err.count('\n') == 1
    assert 'cannot salvage a damaged sqlite3 segment' in err
    assert (bag / 'metadata.yaml').read_bytes() == meta


def test_verify_usage_errors(tmp_path, capsys):
    assert main(['bag', 'verify', str(tmp_path / 'none')]) == 2
    assert capsys.readouterr().err == (f'insar-metrology bag verify: error: {tmp_path / "none"}: '
                                       'not a directory\n')
    assert main(['bag', 'verify', str(tmp_path)]) == 2
    assert 'no metadata.yaml' in capsys.readouterr().err


@pytest.mark.ros
def test_replay_refuses_a_damaged_recording_then_replays_the_salvaged_one(recorded_paper_a,
                                                                          tmp_path, capsys):
    """The issue's case: a flip inside a chunk made replay silently yield one step less."""
    _, recorded = recorded_paper_a
    bag = tmp_path / 'flipped'
    shutil.copytree(recorded, bag)
    fpath = sorted(bag.glob('*.mcap'))[0]
    with open(fpath, 'rb') as stream:
        first = make_reader(stream).get_summary().chunk_indexes[0].chunk_start_offset
    data = bytearray(fpath.read_bytes())
    data[first + 4000] ^= 0x04
    fpath.write_bytes(bytes(data))
    assert main(['replay', str(bag)]) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and f'{fpath}: damaged chunk at offset {first} (' in err
    assert 'CRC mismatch' in err and 'bag salvage' in err
    assert main(['bag', 'salvage', str(bag)]) == 0
    capsys.readouterr()
    assert main(['replay', str(bag), '--json']) == 0
    m = json.loads(capsys.readouterr().out)
    assert 0 < m['vs_recorded']['common'] < 500          # the lost chunk's stamps are missing


def test_salvage_of_an_open_segment_stops_at_a_damaged_chunk(tmp_path):
    """After SIGKILL: the flushed chunks are under CRCs, so a flipped one is not copied."""
    from test_bag_salvage import crash, stamps_sec

    bag = tmp_path / 'open'
    size_first, size_second = crash(bag, 'mcap', closed=1, flushed=20, pending=15, cut=True)
    open_file = bag / '_open' / 'open_1' / 'open_1.mcap'
    data = bytearray(open_file.read_bytes())
    data[(size_first + size_second) // 2] ^= 0x01          # inside the second flushed chunk
    open_file.write_bytes(bytes(data))
    (rec,) = salvage(bag).recovered
    assert rec.how == 'mcap-prefix' and rec.message_count == 20
    assert 'crc validation failed in Chunk' in rec.stopped_at
    assert stamps_sec(bag) == list(range(60)) and verify_bag(bag).ok
