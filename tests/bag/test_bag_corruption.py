"""
Seeded random damage to real bags (bit flips and truncations of a segment file), and what
``bag verify``, ``bag salvage`` and ``analyze`` make of each: a one-line error and a non-zero exit,
or a recovery whose messages are all original ones, never a readable bag made unreadable, never
a traceback, never a hang (every command runs under an alarm; a few also as real processes).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from insar_metrology.bag import SegmentedBagWriter, read_messages
from insar_metrology.bag.verify import verify_bag
from insar_metrology.cli import main
from test_bag_writer import write_sequence

SEED = 20261216
N_MCAP_FLIPS, N_MCAP_CUTS, N_SQLITE, N_META = 36, 18, 12, 12      # 78 cases
ROOT = Path(__file__).resolve().parents[2]


class Hang(Exception):
    pass


def _alarm(signum, frame):
    raise Hang('command did not return within 60 s')


def make_bag(path: Path, storage: str) -> list[tuple[str, int, bytes]]:
    """300 messages of two topics in 3 segments; MCAP: a chunk every 25 messages (flushes)."""
    writer = SegmentedBagWriter(path, storage=storage, max_segment_bytes=12_000)
    write = writer.write
    n = [0]

    def write_and_flush(*args):
        write(*args)
        n[0] += 1
        if n[0] % 25 == 0:
            writer.flush()

    writer.write = write_and_flush
    written = write_sequence(writer, 150, 150, seed=11)
    writer.close()
    return written


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp('orig')
    out = {}
    for storage in ('mcap', 'sqlite3'):
        written = make_bag(root / f'rec_{storage}', storage)
        out[storage] = (root / f'rec_{storage}', {(t, s, d) for t, s, d in written})
    return out


def damage_cases() -> list[tuple[str, str, int]]:
    """(storage, 'flip'|'cut', case number); the offsets are drawn from the seed at run time."""
    cases = [('mcap', 'flip', k) for k in range(N_MCAP_FLIPS)]
    cases += [('mcap', 'cut', k) for k in range(N_MCAP_CUTS)]
    cases += [('sqlite3', 'flip' if k % 2 else 'cut', k) for k in range(N_SQLITE)]
    cases += [('mcap', 'meta-flip' if k % 2 else 'meta-cut', k) for k in range(N_META)]
    return cases


def damage(bag: Path, storage: str, kind: str, k: int) -> str:
    """Flip one bit or truncate one segment file of ``bag``, drawn from (SEED, kind, k)."""
    rng = np.random.default_rng([SEED, ['flip', 'cut', 'meta-flip', 'meta-cut'].index(kind), k,
                                 storage == 'mcap'])
    ext = '.mcap' if storage == 'mcap' else '.db3'
    files = sorted(bag.glob(f'*{ext}'))
    target = bag / 'metadata.yaml' if kind.startswith('meta') else \
        files[int(rng.integers(len(files)))]
    data = bytearray(target.read_bytes())
    if kind.endswith('flip'):
        at = int(rng.integers(len(data)))
        data[at] ^= 1 << int(rng.integers(8))
        what = f'bit flip at {at}'
    else:
        at = int(rng.integers(1, len(data)))
        del data[at:]
        what = f'truncated to {at}'
    target.write_bytes(bytes(data))
    return f'{target.name}: {what}'


def run(argv: list[str], capsys) -> tuple[int, str, str]:
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(60)
    try:
        rc = main(argv)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    out, err = capsys.readouterr()
    return rc, out, err


def readable(bag: Path) -> tuple[list[tuple[str, int, bytes]], str]:
    """The messages rosbags reads from ``bag`` before it stops, and why it stopped."""
    got = []
    try:
        for m in read_messages(bag):
            got.append((m.topic, m.stamp_ns, m.data))
    except Exception as err:  # noqa: BLE001 - a damaged bag may make rosbags raise anything
        return got, f'{type(err).__name__}: {err}'
    return got, ''


def one_line_error(err: str, command: str) -> None:
    assert 'Traceback' not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f'insar-metrology {command}: error: '), err


@pytest.mark.parametrize('storage,kind,k', damage_cases())
def test_damage_is_reported_or_recovered_never_spread(tmp_path, bags, capsys, storage, kind, k):
    orig, originals = bags[storage]
    bag = tmp_path / f'copy_{k}'                     # copied under another name, on purpose
    shutil.copytree(orig, bag)
    what = damage(bag, storage, kind, k)
    before, _ = readable(bag)
    meta_before = (bag / 'metadata.yaml').read_bytes()

    rc, out, err = run(['bag', 'verify', str(bag)], capsys)
    detected = rc != 0
    if kind.startswith('meta'):
        return check_metadata_damage(bag, rc, err, before, capsys, what)
    assert rc in (0, 1), (what, err)
    if storage == 'mcap':         # every byte of a closed MCAP segment is under a CRC
        assert rc == 1, (what, out)
    verified = verify_bag(bag)
    if rc == 1:
        one_line_error(err, 'bag verify')
        assert not verified.ok and verified.first_problem() in err
        rc_a, _, err_a = run(['analyze', str(bag), '--out', str(tmp_path / 'a')], capsys)
        assert rc_a == 2
        one_line_error(err_a, 'analyze')
        assert verified.first_problem() in err_a       # refused for the damage, before reading
    assert (bag / 'metadata.yaml').read_bytes() == meta_before    # verify changed nothing

    rc, out, err = run(['bag', 'salvage', str(bag)], capsys)
    assert rc in (0, 1), (what, err)
    if rc == 1:
        one_line_error(err, 'bag salvage')
        assert (bag / 'metadata.yaml').read_bytes() == meta_before
        return
    after, stopped = readable(bag)
    assert not stopped, (what, stopped)
    assert len(after) >= len(before), what            # no readable message lost
    # nothing damaged let through; sqlite3 has no checksum over its rows, so a flip inside a
    # message's bytes passes integrity_check (docs/failure_behaviour.md) and reads back flipped
    assert set(after) <= originals or (storage == 'sqlite3' and not detected), what
    rc, _, err = run(['bag', 'verify', str(bag)], capsys)
    if storage == 'mcap':
        assert rc == 0, (what, err)
        # exactly the messages of the good chunks come back: the original chunks at the offsets
        # that the damaged file still holds intact
        assert len(after) == good_chunk_messages(orig, verified), what
        assert verified.messages == len(after)


def check_metadata_damage(bag: Path, rc: int, err: str, before: list, capsys, what: str) -> None:
    """A damaged metadata.yaml: verify says so (or it still reads right); salvage rebuilds it."""
    assert rc in (0, 1, 2), (what, err)
    if rc:
        one_line_error(err, 'bag verify')
    rc, _, err = run(['bag', 'salvage', str(bag)], capsys)
    assert rc == 0, (what, err)
    after, stopped = readable(bag)
    assert not stopped and len(after) == 300 >= len(before), what    # the segments are intact
    assert run(['bag', 'verify', str(bag)], capsys)[0] == 0, what


def good_chunk_messages(orig: Path, damaged) -> int:
    """Messages of the original bag's chunks that are intact in ``damaged`` (a VerifyReport)."""
    reference = {f.path.name: f for f in verify_bag(orig).files}
    total = 0
    for check in damaged.files:
        counts = {c.offset: c.messages for c in reference[check.path.name].chunks}
        total += sum(counts[c.offset] for c in check.chunks if not c.problem)
    return total


@pytest.mark.parametrize('case', [0, 1, 2])
def test_damaged_bag_commands_as_real_processes(tmp_path, bags, case):
    """The installed command itself, with a timeout: exit codes and one line on stderr."""
    orig, _ = bags['mcap']
    bag = tmp_path / 'copy'
    shutil.copytree(orig, bag)
    damage(bag, 'mcap', 'flip' if case != 1 else 'cut', 100 + case)
    env = dict(os.environ, PYTHONPATH=str(ROOT / 'src'))
    for command, codes in ((['bag', 'verify'], {1}), (['analyze'], {2}),
                           (['bag', 'salvage'], {0, 1})):
        proc = subprocess.run([sys.executable, '-m', 'insar_metrology.cli', *command, str(bag)],
                              capture_output=True, text=True, env=env, timeout=120)
        assert proc.returncode in codes, (command, proc.stderr)
        if proc.returncode:
            one_line_error(proc.stderr, ' '.join(command))
