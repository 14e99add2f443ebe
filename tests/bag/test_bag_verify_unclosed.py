"""
``bag verify`` of a recording whose recorder never closed it (a real SIGKILL of a writing process,
``test_bag_salvage.crash``: ``metadata.yaml`` still says ``insar_metrology.state: recording``,
``_open/`` holds the open segment): not OK however intact its closed segments are, one line
naming the bag and ``bag salvage``, exit 1; after ``bag salvage`` it verifies OK.
"""

from __future__ import annotations

import json
import os
import shutil

import pytest

from insar_metrology.bag import verify_bag
from insar_metrology.bag.layout import read_metadata
from insar_metrology.cli import main
from test_bag_salvage import crash


def _unclosed(bag, held: str = ' and _open/ holds 1 unclosed segment(s)') -> str:
    """The problem verify_bag reports (the first)."""
    return (f'{bag}: not closed: metadata.yaml says insar_metrology.state: recording{held} (its recorder '
            'died before closing it, e.g. SIGKILL)')


def _error(bag, held: str = ' and _open/ holds 1 unclosed segment(s)') -> str:
    """What ``bag verify`` prints on stderr: the problem and what to do."""
    return (f'insar-metrology bag verify: error: {_unclosed(bag, held)}; `insar-metrology bag salvage {bag}` '
            'recovers what is readable and closes it\n')


def _verify(capsys, bag, *more: str) -> tuple[int, str, str]:
    rc = main(['bag', 'verify', str(bag), *more])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.parametrize('storage, closed', [('mcap', 0), ('mcap', 2), ('sqlite3', 0), ('sqlite3', 2)])
def test_verify_of_a_killed_recording_is_not_ok_and_salvage_closes_it(tmp_path, capsys, storage, closed):
    bag = tmp_path / 'killed'
    crash(bag, storage, closed=closed, flushed=12, pending=3)
    assert read_metadata(bag)['custom_data']['insar_metrology.state'] == 'recording'
    meta = (bag / 'metadata.yaml').read_bytes()
    rc, out, err = _verify(capsys, bag)
    assert rc == 1
    assert err == _error(bag)
    assert out.splitlines()[0] == (f'bag {bag} ({storage}): {closed} segment(s), {40 * closed} readable '
                                   'message(s): NOT CLOSED (1 problem(s))')
    assert out.splitlines()[-1] == f'  problem: {_error(bag).split("error: ", 1)[1].rstrip()}'
    report = verify_bag(bag)
    assert not report.ok and not report.closed and report.all_problems() == [_unclosed(bag)]
    assert all(f.ok for f in report.files)                  # the closed segments are intact
    assert (bag / 'metadata.yaml').read_bytes() == meta and (bag / '_open').is_dir()   # changed nothing

    assert main(['bag', 'salvage', str(bag)]) == 0
    capsys.readouterr()
    assert read_metadata(bag)['custom_data']['insar_metrology.state'] == 'salvaged'
    rc, out, err = _verify(capsys, bag)
    assert rc == 0 and err == ''
    assert out.splitlines()[0] == (f'bag {bag} ({storage}): {closed + 1} segment(s), {40 * closed + 12} '
                                   'readable message(s): OK')


def test_verify_json_says_not_closed(tmp_path, capsys):
    bag = tmp_path / 'j'
    crash(bag, 'mcap', closed=1, flushed=5, pending=0)
    rc, out, err = _verify(capsys, bag, '--json')
    d = json.loads(out)
    assert rc == 1 and err == _error(bag)
    assert d['ok'] is False and d['closed'] is False and d['problems'] == [_unclosed(bag)]
    assert d['message_count'] == 40 and [s['ok'] for s in d['segments']] == [True]
    main(['bag', 'salvage', str(bag)])
    capsys.readouterr()
    rc, out, _ = _verify(capsys, bag, '--json')
    d = json.loads(out)
    assert rc == 0 and d['ok'] is True and d['closed'] is True and d['message_count'] == 45


def test_verify_of_a_recording_still_being_written_names_the_process(tmp_path, capsys):
    bag = tmp_path / 'live'
    crash(bag, 'mcap', closed=1, flushed=5, pending=0)
    (bag / '_open' / 'LOCK').write_text(f'{os.getppid()}\n')          # a live process (this test's parent)
    rc, _, err = _verify(capsys, bag)
    assert rc == 1 and err == (
        f'insar-metrology bag verify: error: {bag}: not closed: still being recorded by process '
        f'{os.getppid()} (_open/LOCK); verify it once the recording has stopped (a stale pid: '
        f'`insar-metrology bag salvage --force {bag}`)\n')


def test_verify_of_an_unclosed_recording_copied_without_its_open_segment(tmp_path, capsys):
    """The closed segments alone, as a copy without ``_open/`` leaves them: still never closed."""
    bag = tmp_path / 'copied'
    crash(bag, 'mcap', closed=2, flushed=5, pending=0)
    shutil.rmtree(bag / '_open')
    rc, _, err = _verify(capsys, bag)
    assert rc == 1 and err == _error(bag, held='')
    assert main(['bag', 'salvage', str(bag)]) == 0
    capsys.readouterr()
    assert _verify(capsys, bag)[0] == 0 and verify_bag(bag).messages == 80


def test_a_closed_recording_and_a_bag_of_another_writer_stay_ok(tmp_path, capsys):
    """Closed (state closed), or written without our state key (rosbags' Writer): OK as before."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from insar_metrology.bag import SegmentedBagWriter
    from test_bag_writer import POINT, point_cdr, spec

    ours = tmp_path / 'ours'
    with SegmentedBagWriter(ours) as w:
        h = w.add_topic(spec('/p', POINT))
        for i in range(5):
            w.write(h, 1000 + i, point_cdr(i))
    other = tmp_path / 'other'
    s = spec('/p', POINT)
    with Writer(other, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection(s.name, s.msgtype, msgdef=s.msgdef, rihs01=s.rihs01)
        w.write(conn, 1000, point_cdr(0))
    assert 'insar_metrology.state' not in (read_metadata(other).get('custom_data') or {})
    for bag in (ours, other):
        rc, out, err = _verify(capsys, bag)
        assert rc == 0 and err == '' and out.splitlines()[0].endswith(': OK'), (bag, out, err)
