"""
Check a recording without changing it: every MCAP record's framing, every chunk's CRC-32, the
data-section and summary CRCs, the summary against the data; ``PRAGMA integrity_check`` for an
sqlite3 segment; ``metadata.yaml`` against the segment files; and that the bag was closed (a
recording whose recorder was killed still says ``insar_metrology.state: recording``: not OK, however
intact its closed segments; ``bag salvage`` closes it).

The MCAP reader is this module's own record walker (independent of rosbags and of the ``mcap``
library's readers, which stop at the first damaged record): it walks the data section record by
record and, when the framing is lost (a damaged length), goes on from the chunk offsets of the
summary's chunk indexes, so that the good chunks on both sides of a damaged one are found.
A damaged chunk is reported with its file offset and the topics of the channels in it (from its
message indexes and the summary).  :func:`good_chunk_records` gives the records of the good
chunks, which :func:`insar_metrology.bag.salvage.salvage` rewrites.

A CRC of 0 means "not computed" (MCAP): such a chunk's framing is checked but its bytes cannot be
(rosbags writes 0; :class:`~insar_metrology.bag.writer.SegmentedBagWriter` writes real CRCs).
"""

from __future__ import annotations

import sqlite3
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from insar_metrology.bag.errors import BagError
from insar_metrology.bag.layout import (LOCK_FILE, MCAP_MAGIC, MCAP_OPCODES, MCAP_RECORD_HEAD, OPEN_DIR,
                                        STATE_KEY, STORAGE_EXTENSIONS, is_segment_stem, lock_owner,
                                        read_metadata)

__all__ = ['ChunkCheck', 'FileCheck', 'VerifyReport', 'verify_bag', 'verify_mcap_file',
           'verify_sqlite3_file', 'good_chunk_records']

_HEAD = MCAP_RECORD_HEAD
_OP = MCAP_OPCODES


@dataclass
class ChunkCheck:
    """One chunk record of an MCAP file."""

    offset: int                            # file offset of the chunk record
    length: int                            # record length, header included [B]
    messages: int = 0                      # message records in it (0 if damaged)
    channel_ids: set[int] = field(default_factory=set)
    channel_counts: dict[int, int] = field(default_factory=dict)   # messages per channel id
    topics: tuple[str, ...] = ()
    problem: str = ''                      # '' for a good chunk
    crc_checked: bool = False              # False: its CRC is 0 ("not computed")


@dataclass
class FileCheck:
    """The check of one segment file."""

    path: Path
    storage: str
    messages: int = 0                      # readable messages (in good chunks / committed rows)
    topic_counts: dict[str, int] = field(default_factory=dict)   # readable messages per topic
    chunks: list[ChunkCheck] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    # the summary's records [start, end) when its CRC matched (or was not computed); (0, 0) else
    summary_records: tuple[int, int] = (0, 0)

    @property
    def ok(self) -> bool:
        return not self.problems

    @property
    def bad_chunks(self) -> list[ChunkCheck]:
        return [c for c in self.chunks if c.problem]


@dataclass
class VerifyReport:
    """The check of a bag directory (:func:`verify_bag`)."""

    path: Path
    storage: str
    files: list[FileCheck]
    problems: list[str]                    # bag-level: metadata vs files
    notes: list[str] = field(default_factory=list)   # bag-level, not problems (e.g. _damaged/)
    unclosed: str = ''                     # the problem of a bag never closed ('' closed; _unclosed)
    unclosed_hint: str = ''                # and what to do about it (`bag salvage`; `bag verify` adds it)

    @property
    def ok(self) -> bool:
        return not self.unclosed and not self.problems and all(f.ok for f in self.files)

    @property
    def closed(self) -> bool:
        """False: its recorder never closed it (killed, or still recording)."""
        return not self.unclosed

    @property
    def messages(self) -> int:
        return sum(f.messages for f in self.files)

    def first_problem(self) -> str:
        """The first problem, one line (``''`` if none): that the bag was never closed, first."""
        if self.unclosed:
            return self.unclosed
        for f in self.files:
            if f.problems:
                return f.problems[0]
        return self.problems[0] if self.problems else ''

    def all_problems(self) -> list[str]:
        return [self.unclosed] * bool(self.unclosed) + [p for f in self.files for p in f.problems] \
            + list(self.problems)

    def table(self) -> str:
        state = 'OK' if self.ok else \
            f'{"NOT CLOSED" if self.unclosed else "DAMAGED"} ({len(self.all_problems())} problem(s))'
        lines = [f'bag {self.path} ({self.storage}): {len(self.files)} segment(s), '
                 f'{self.messages} readable message(s): {state}']
        for f in self.files:
            bad = len(f.bad_chunks)
            chunks = f', {len(f.chunks)} chunk(s), {bad} damaged' if f.storage == 'mcap' else ''
            lines.append(f'  {f.path.name:<28} {f.messages:>9} msgs{chunks}'
                         f'{"" if f.ok else "  DAMAGED"}')
            lines += [f'    {n}' for n in f.notes]
        lines += [f'  note: {n}' for n in self.notes]
        hint = f'; {self.unclosed_hint}' if self.unclosed and self.unclosed_hint else ''
        lines += [f'  problem: {p}{hint if p == self.unclosed else ""}' for p in self.all_problems()]
        return '\n'.join(lines)


def _u(fmt: str, buf: bytes | memoryview, at: int) -> tuple:
    try:
        return struct.unpack_from(fmt, buf, at)
    except struct.error:
        raise ValueError(f'record too short for its fields (at byte {at})') from None


def _string(buf: bytes | memoryview, at: int) -> tuple[str, int]:
    (n,) = _u('<I', buf, at)
    if at + 4 + n > len(buf):
        raise ValueError(f'string of {n} bytes runs past its record')
    return bytes(buf[at + 4:at + 4 + n]).decode('utf-8', errors='replace'), at + 4 + n


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == '':
        return bytes(data)
    from rosbags.rosbag2.storage_mcap import DECOMPRESSORS

    if compression not in DECOMPRESSORS:
        raise ValueError(f'unsupported chunk compression {compression!r}')
    return DECOMPRESSORS[compression](bytes(data), size)


def _chunk_payload(body: memoryview) -> tuple[bytes, int]:
    """(uncompressed records, stored CRC) of a chunk record body; ValueError if malformed."""
    _start, _end, usize, crc = _u('<QQQI', body, 0)
    compression, at = _string(body, 28)
    (csize,) = _u('<Q', body, at)
    at += 8
    if at + csize != len(body):
        raise ValueError(f'compressed size {csize} does not match the record '
                         f'({len(body) - at} bytes)')
    try:
        raw = _decompress(compression, body[at:], usize)
    except ValueError:
        raise
    except Exception as err:  # noqa: BLE001 - any decompressor error is damage
        raise ValueError(f'cannot decompress ({compression}): {type(err).__name__}') from None
    if len(raw) != usize:
        raise ValueError(f'uncompressed size {len(raw)} is not the stored {usize}')
    return raw, crc


def _walk_records(raw: bytes | memoryview) -> Iterator[tuple[int, int, int]]:
    """(opcode, body start, body end) of the records in ``raw``; ValueError if one is cut."""
    pos = 0
    while pos < len(raw):
        if pos + _HEAD > len(raw):
            raise ValueError(f'record header cut at byte {pos} of {len(raw)}')
        op, length = raw[pos], _u('<Q', raw, pos + 1)[0]
        end = pos + _HEAD + length
        if end > len(raw):
            raise ValueError(f'record at byte {pos} (opcode 0x{op:02x}) runs past the end')
        yield op, pos + _HEAD, end
        pos = end


def _check_chunk(data: memoryview, offset: int, end: int, chunk: ChunkCheck,
                 channels: dict[int, str]) -> None:
    """Fill ``chunk`` (messages, channels, problem) from the chunk record at ``offset``."""
    try:
        raw, crc = _chunk_payload(data[offset + _HEAD:end])
        if crc:
            actual = zlib.crc32(raw)
            if actual != crc:
                raise ValueError(f'CRC mismatch (stored 0x{crc:08x}, computed 0x{actual:08x})')
            chunk.crc_checked = True
        found: dict[int, str] = {}
        for op, start, stop in _walk_records(raw):
            if op == _OP['message']:
                if stop - start < 22:
                    raise ValueError(f'message record of {stop - start} bytes (< 22)')
                chunk.messages += 1
                cid = _u('<H', raw, start)[0]
                chunk.channel_ids.add(cid)
                chunk.channel_counts[cid] = chunk.channel_counts.get(cid, 0) + 1
            elif op == _OP['channel']:
                cid = _u('<H', raw, start)[0]
                found[cid] = _string(raw, start + 4)[0]
        channels.update(found)
    except ValueError as err:
        chunk.messages, chunk.problem = 0, str(err)
        chunk.channel_counts = {}


def _walk_data(data: memoryview, check: FileCheck, channels: dict[int, str],
               crc_state: dict, loose: dict[int, int]) -> int | None:
    """Walk the records after the magic; returns the footer offset (None if none is reached)."""
    pos = len(MCAP_MAGIC)
    last: ChunkCheck | None = None
    while pos < len(data):
        if pos + _HEAD > len(data):
            check.problems.append(f'{check.path}: file ends inside a record header at offset '
                                  f'{pos} (truncated)')
            return None
        op, length = data[pos], _u('<Q', data, pos + 1)[0]
        end = pos + _HEAD + length
        if end > len(data):
            check.problems.append(f'{check.path}: record at offset {pos} (opcode 0x{op:02x}) '
                                  f'runs past the end of the file ({len(data)} B): truncated, '
                                  'or its length is damaged')
            return None
        if op == _OP['chunk']:
            last = ChunkCheck(pos, end - pos)
            _check_chunk(data, pos, end, last, channels)
            check.chunks.append(last)
        elif op == _OP['message_index'] and last is not None and length >= 2:
            last.channel_ids.add(_u('<H', data, pos + _HEAD)[0])
        elif op == _OP['channel'] and length >= 8:
            try:
                cid = _u('<H', data, pos + _HEAD)[0]
                channels.setdefault(cid, _string(data, pos + _HEAD + 4)[0])
            except ValueError:
                pass
        elif op == _OP['message']:
            check.messages += 1
            if length >= 2:
                cid = _u('<H', data, pos + _HEAD)[0]
                loose[cid] = loose.get(cid, 0) + 1
        elif op == _OP['data_end'] and length >= 4:
            crc_state['data_end'] = pos
        elif op == _OP['footer']:
            return pos
        pos = end
    check.problems.append(f'{check.path}: no footer (the file ends at offset {len(data)}: '
                          'truncated, or an unclosed segment)')
    return None


def _summary_chunks(data: memoryview, footer_at: int) -> tuple[list[tuple[int, int, set[int]]],
                                                                 int | None, int, int]:
    """Chunk indexes ``(offset, length, channel ids)``, statistics count, summary start, CRC."""
    summary_start, _offset_start, summary_crc = _u('<QQI', data, footer_at + _HEAD)
    indexes: list[tuple[int, int, set[int]]] = []
    stats: int | None = None
    if not summary_start:
        return indexes, stats, 0, summary_crc
    for op, start, stop in _walk_records(data[summary_start:footer_at]):
        body = data[summary_start + start:summary_start + stop]
        if op == _OP['chunk_index']:
            _s, _e, offset, length, map_len = _u('<QQQQI', body, 0)
            ids = {_u('<H', body, 36 + 10 * k)[0] for k in range(map_len // 10)}
            indexes.append((offset, length, ids))
        elif op == _OP['statistics']:
            stats = _u('<Q', body, 0)[0]
    return indexes, stats, summary_start, summary_crc


def _check_summary(data: memoryview, check: FileCheck, footer_at: int,
                   channels: dict[int, str], crc_state: dict) -> None:
    name = check.path
    if bytes(data[-len(MCAP_MAGIC):]) != MCAP_MAGIC or footer_at + _HEAD + 20 + 8 != len(data):
        check.problems.append(f'{name}: the footer at offset {footer_at} is not followed by the '
                              'closing magic')
    try:
        indexes, stats, summary_start, summary_crc = _summary_chunks(data, footer_at)
    except ValueError as err:
        check.problems.append(f'{name}: damaged summary section: {err}')
        return
    if summary_crc:
        actual = zlib.crc32(data[summary_start:footer_at + _HEAD + 16])
        if actual != summary_crc:
            check.problems.append(f'{name}: summary CRC mismatch (stored 0x{summary_crc:08x}, '
                                  f'computed 0x{actual:08x})')
        else:
            check.summary_records = (summary_start, footer_at)
    elif summary_start:
        check.summary_records = (summary_start, footer_at)
    seen = {c.offset: c for c in check.chunks}
    for offset, length, ids in indexes:
        chunk = seen.get(offset)
        if chunk is None:
            chunk = ChunkCheck(offset, length, channel_ids=set(ids))
            if 0 < offset and offset + length <= footer_at and data[offset] == _OP['chunk'] and \
                    _u('<Q', data, offset + 1)[0] + _HEAD == length:
                _check_chunk(data, offset, offset + length, chunk, channels)
            else:
                chunk.problem = 'no chunk record where the summary\'s chunk index points'
            check.chunks.append(chunk)
            seen[offset] = chunk
        chunk.channel_ids |= ids
    check.chunks.sort(key=lambda c: c.offset)
    if len(indexes) != len(check.chunks):
        check.problems.append(f'{name}: the summary lists {len(indexes)} chunk(s), the data '
                              f'section holds {len(check.chunks)}')
    counted = check.messages + sum(c.messages for c in check.chunks)
    if stats is not None and not check.bad_chunks and stats != counted:
        check.problems.append(f'{name}: the statistics count {stats} messages, the chunks hold '
                              f'{counted}')
    data_end = crc_state.get('data_end')
    if data_end is not None:
        (stored,) = _u('<I', data, data_end + _HEAD)
        if stored and zlib.crc32(data[:data_end]) != stored:
            check.problems.append(f'{name}: data-section CRC mismatch (a record between offset 0 '
                                  f'and {data_end} is damaged)')
        elif not stored:
            check.notes.append('no data-section CRC (written as 0)')


def _trailing_footer(data: memoryview) -> int | None:
    at = len(data) - len(MCAP_MAGIC) - _HEAD - 20
    if at > len(MCAP_MAGIC) and data[at] == _OP['footer'] and _u('<Q', data, at + 1)[0] == 20 \
            and bytes(data[-len(MCAP_MAGIC):]) == MCAP_MAGIC:
        return at
    return None


def verify_mcap_file(path: str | Path) -> FileCheck:
    """Check one MCAP file (module docstring); never raises for damaged content."""
    path = Path(path)
    check = FileCheck(path, 'mcap')
    try:
        data = memoryview(path.read_bytes())
    except OSError as err:
        check.problems.append(f'{path}: cannot read: {err.strerror or err}')
        return check
    if bytes(data[:len(MCAP_MAGIC)]) != MCAP_MAGIC:
        check.problems.append(f'{path}: not an MCAP file (no MCAP magic at offset 0)')
        return check
    channels: dict[int, str] = {}
    crc_state: dict = {}
    loose: dict[int, int] = {}                 # messages outside chunks, per channel id
    try:
        footer_at = _walk_data(data, check, channels, crc_state, loose)
        if footer_at is None:          # framing lost: go on from the summary, if the end is intact
            footer_at = _trailing_footer(data)
        if footer_at is not None:
            _check_summary(data, check, footer_at, channels, crc_state)
    except ValueError as err:
        check.problems.append(f'{path}: malformed record: {err}')
    damaged = []
    for chunk in check.chunks:
        chunk.topics = tuple(sorted({channels.get(i, f'<channel {i}>') for i in chunk.channel_ids}))
        if chunk.problem:
            topics = ', '.join(chunk.topics) or 'unknown topics'
            damaged.append(f'{path}: damaged chunk at offset {chunk.offset} ({topics}): '
                           f'{chunk.problem}')
    check.problems[:0] = damaged
    check.messages += sum(c.messages for c in check.chunks)
    for counts in [loose] + [c.channel_counts for c in check.chunks]:
        for cid, n in counts.items():
            topic = channels.get(cid, f'<channel {cid}>')
            check.topic_counts[topic] = check.topic_counts.get(topic, 0) + n
    unverified = sum(1 for c in check.chunks if not c.problem and not c.crc_checked)
    if unverified:
        check.notes.append(f'{unverified} chunk(s) without a CRC (written as 0): framing checked, '
                           'bytes not verifiable')
    return check


def verify_sqlite3_file(path: str | Path) -> FileCheck:
    """Check one rosbag2 sqlite3 file: ``PRAGMA integrity_check`` and its message count."""
    path = Path(path)
    check = FileCheck(path, 'sqlite3')
    try:
        conn = sqlite3.connect(f'file:{path}?mode=ro', uri=True)
        try:
            rows = [r[0] for r in conn.execute('PRAGMA integrity_check').fetchall()]
            if rows != ['ok']:
                check.problems.append(f'{path}: sqlite3 integrity check failed: {rows[0]}')
            else:
                check.messages = int(conn.execute('SELECT count(*) FROM messages').fetchone()[0])
                rows = conn.execute('SELECT topics.name, count(messages.id) FROM topics LEFT JOIN '
                                    'messages ON topics.id == messages.topic_id '
                                    'GROUP BY topics.id').fetchall()
                for name, n in rows:
                    if n:
                        check.topic_counts[str(name)] = check.topic_counts.get(str(name), 0) + int(n)
        finally:
            conn.close()
    except sqlite3.Error as err:
        check.problems.append(f'{path}: not a readable sqlite3 database: {err}')
    return check


def _listed_counts(info: dict) -> dict[str, int]:
    counts = {}
    entries = info.get('files')
    for entry in entries if isinstance(entries, list) else []:
        if isinstance(entry, dict) and 'path' in entry and 'message_count' in entry:
            counts[Path(str(entry['path'])).name] = int(entry['message_count'])
    return counts


def _rosbags_opens(path: Path) -> list[str]:
    """[] if rosbags' Reader (the reference reader) opens the bag, else its error, one line."""
    from rosbags.rosbag2 import Reader

    try:
        with Reader(path):
            return []
    except Exception as err:  # noqa: BLE001 - rosbags raises ReaderError, KeyError, ...
        text = ' '.join(str(err).split()) or type(err).__name__
        return [f'{path}/metadata.yaml: rosbags cannot open the bag: {text}']


# keys of a rosbag2 metadata.yaml that readers rely on ('files' since metadata version 5)
_REQUIRED_KEYS = ('relative_file_paths', 'message_count', 'topics_with_message_count')
_FILES_SINCE_VERSION = 5


def _listed_topic_counts(meta: Path, info: dict, problems: list[str]) -> dict[str, int] | None:
    """Messages per topic that ``topics_with_message_count`` lists (None if it is unusable)."""
    entries = info.get('topics_with_message_count')
    if entries is None:
        return None
    if not isinstance(entries, list):
        problems.append(f'{meta}: topics_with_message_count is not a list')
        return None
    counts: dict[str, int] = {}
    for k, entry in enumerate(entries):
        topic = entry.get('topic_metadata') if isinstance(entry, dict) else None
        name = topic.get('name') if isinstance(topic, dict) else None
        n = entry.get('message_count') if isinstance(entry, dict) else None
        if not isinstance(name, str) or not isinstance(n, int) or isinstance(n, bool):
            problems.append(f'{meta}: topics_with_message_count[{k}]: malformed entry '
                            '(needs topic_metadata.name and an integer message_count)')
            return None
        counts[name] = counts.get(name, 0) + n
    return counts


def _metadata_problems(path: Path, info: dict, listed: list[str], files: list[FileCheck],
                       storage: str) -> list[str]:
    """metadata.yaml against the segments: keys, file list, per-topic and total counts."""
    meta = path / 'metadata.yaml'
    problems: list[str] = []
    version = info.get('version')
    required = _REQUIRED_KEYS
    if not isinstance(version, int) or version >= _FILES_SINCE_VERSION:
        required += ('files',)
    for key in required:
        if key not in info or info[key] is None:
            problems.append(f'{meta}: no {key!r} (truncated or incomplete metadata; '
                            f'`insar-metrology bag salvage {path}` rebuilds it)')
    entries = info.get('files')
    if isinstance(entries, list):
        named = [Path(str(e['path'])).name for e in entries if isinstance(e, dict) and 'path' in e]
        for k, e in enumerate(entries):
            n = e.get('message_count') if isinstance(e, dict) else None
            if not isinstance(n, int) or isinstance(n, bool):
                problems.append(f'{meta}: files[{k}]: no integer message_count (truncated or '
                                'incomplete metadata)')
        if len(named) != len(entries):
            problems.append(f'{meta}: files: an entry without a path')
        elif sorted(named) != sorted(listed):
            problems.append(f'{meta}: files lists {", ".join(named) or "nothing"}, '
                            f'relative_file_paths lists {", ".join(listed) or "nothing"}')
    elif entries is not None:
        problems.append(f'{meta}: files is not a list')
    ext = STORAGE_EXTENSIONS[storage]
    for fpath in sorted(path.glob(f'*{ext}')):
        if fpath.is_file() and fpath.name not in listed and is_segment_stem(fpath.stem):
            problems.append(f'{fpath}: a segment file that metadata.yaml does not list')
    topic_counts = _listed_topic_counts(meta, info, problems)
    if topic_counts is not None and all(f.ok for f in files) and len(files) == len(listed):
        held: dict[str, int] = {}
        for f in files:
            for topic, n in f.topic_counts.items():
                held[topic] = held.get(topic, 0) + n
        for topic in sorted(set(held) | set(topic_counts)):
            n, m = held.get(topic, 0), topic_counts.get(topic)
            if m is None and n:
                problems.append(f'{meta}: topic {topic} ({n} messages in the segments) is not listed')
            elif m is not None and m != n:
                problems.append(f'{meta}: topic {topic}: lists {m} messages, the segments hold {n}')
    return problems


def _unclosed(path: Path, info: dict) -> tuple[str, str]:
    """
    ``('', '')`` for a closed bag; else the problem of one whose recorder never closed it (its
    ``metadata.yaml`` still says ``insar_metrology.state: recording``, as the writer leaves it
    until ``close()``) and what to do: still being recorded (``_open/LOCK`` names a live process),
    wait; stopped without closing it (SIGKILL), ``bag salvage`` recovers its open segment and
    closes it.  A bag of another writer (no state) is closed.
    """
    custom = info.get('custom_data')
    if not isinstance(custom, dict) or custom.get(STATE_KEY) != 'recording':
        return '', ''
    owner = lock_owner(path)
    if owner is not None:
        return (f'{path}: not closed: still being recorded by process {owner} ({OPEN_DIR}/{LOCK_FILE})',
                f'verify it once the recording has stopped (a stale pid: `insar-metrology bag salvage '
                f'--force {path}`)')
    open_dir = path / OPEN_DIR
    stagings = [d for d in open_dir.iterdir() if d.is_dir() and any(d.iterdir())] if open_dir.is_dir() else []
    held = f' and {OPEN_DIR}/ holds {len(stagings)} unclosed segment(s)' if stagings else ''
    return (f'{path}: not closed: metadata.yaml says {STATE_KEY}: recording{held} (its recorder died '
            'before closing it, e.g. SIGKILL)',
            f'`insar-metrology bag salvage {path}` recovers what is readable and closes it')


def verify_bag(bag_dir: str | Path) -> VerifyReport:
    """
    Check every segment listed in ``metadata.yaml`` and the metadata against them (its keys, its
    file list, the per-topic and total message counts), and that the bag was closed
    (:func:`_unclosed`); changes nothing.

    :raises BagError: not a directory, or no readable ``metadata.yaml``.
    """
    path = Path(bag_dir)
    if not path.is_dir():
        raise BagError(f'{path}: not a directory')
    info = read_metadata(path)
    if info is None:
        raise BagError(f'{path}: no metadata.yaml (run `insar-metrology bag salvage {path}`?)')
    storage = str(info.get('storage_identifier', ''))
    if storage not in STORAGE_EXTENSIONS:
        raise BagError(f'{path}/metadata.yaml: storage_identifier {storage!r} is not one of '
                       f'{sorted(STORAGE_EXTENSIONS)}')
    files, problems = [], []
    try:
        paths = info.get('relative_file_paths')
        if paths is not None and not isinstance(paths, list):
            raise TypeError('relative_file_paths is not a list')
        listed = [Path(str(p)).name for p in paths or []]
        counts = _listed_counts(info)
    except (TypeError, ValueError, AttributeError) as err:
        raise BagError(f'{path}/metadata.yaml: malformed file list: {err}') from None
    for name in listed:
        fpath = path / name
        if not fpath.is_file():
            problems.append(f'{fpath}: listed in metadata.yaml but missing')
            continue
        check = verify_mcap_file(fpath) if storage == 'mcap' else verify_sqlite3_file(fpath)
        if check.ok and counts.get(name, check.messages) != check.messages:
            check.problems.append(f'{fpath}: metadata.yaml lists {counts[name]} messages, the '
                                  f'file holds {check.messages}')
        files.append(check)
    problems += _rosbags_opens(path)
    problems += _metadata_problems(path, info, listed, files, storage)
    total = info.get('message_count')
    if not isinstance(total, (int, type(None))) or isinstance(total, bool):
        problems.append(f'{path}/metadata.yaml: message_count {total!r} is not an integer')
    elif total is not None and all(f.ok for f in files) and len(files) == len(listed) and \
            int(total) != sum(f.messages for f in files):
        problems.append(f'{path}/metadata.yaml: message_count {total} is not the '
                        f'{sum(f.messages for f in files)} messages of its files')
    notes = []
    damaged = path / '_damaged'               # salvage.DAMAGED_DIR (salvage imports this module)
    kept = sorted(p.name for p in damaged.iterdir()) if damaged.is_dir() else []
    if kept:
        notes.append(f'_damaged/ holds {len(kept)} file(s) an earlier salvage kept (the originals '
                     f'of what it rewrote): {", ".join(kept)}')
    return VerifyReport(path, storage, files, problems, notes, *_unclosed(path, info))


def good_chunk_records(check: FileCheck) -> Iterator[object]:
    """
    The ``mcap`` records of a checked file worth keeping: the Schema and Channel records of an
    intact summary, then the Schema, Channel and Message records of the good chunks.
    """
    from io import BytesIO

    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Chunk, Schema
    from mcap.stream_reader import breakup_chunk

    data = check.path.read_bytes()
    start, stop = check.summary_records
    for op, lo, hi in _walk_records(memoryview(data)[start:stop]):
        if op in (_OP['schema'], _OP['channel']):
            stream = ReadDataStream(BytesIO(data[start + lo:start + hi]))
            yield Schema.read(stream) if op == _OP['schema'] else Channel.read(stream)
    for chunk in check.chunks:
        if chunk.problem:
            continue
        body = memoryview(data)[chunk.offset + _HEAD:chunk.offset + chunk.length]
        start, end, usize, crc = struct.unpack_from('<QQQI', body, 0)
        compression, at = _string(body, 28)
        record = Chunk(compression=compression, data=bytes(body[at + 8:]), message_end_time=end,
                       message_start_time=start, uncompressed_crc=crc, uncompressed_size=usize)
        yield from breakup_chunk(record, validate_crc=True)
