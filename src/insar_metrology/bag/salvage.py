"""
Salvage a recording whose process died without closing it (SIGKILL, power loss, OOM killer).

After such a death the bag directory holds the closed segments (intact, listed in a possibly
stale ``metadata.yaml``) and, under ``_open/<name>_<i>/``, the open segment: an MCAP file with no
summary and no footer (its last chunk possibly cut short), or an sqlite3 database with a hot
rollback journal.  :func:`salvage`

1. recovers each open segment: for MCAP, reads records with the ``mcap`` library's
   :class:`~mcap.stream_reader.StreamReader` until the first incomplete or invalid record, and
   rewrites that readable prefix as a closed MCAP file through rosbags' Writer; for sqlite3, lets
   SQLite roll the journal back to the last committed flush; a segment that its writer had
   already closed is just moved;
2. checks every closed segment (:mod:`insar_metrology.bag.verify`: chunk, data-section and
   summary CRCs, framing; sqlite3 ``integrity_check``); a damaged MCAP segment is rewritten from
   its good chunks (the ones before and after the damage) and the original is kept in
   ``_damaged/``; a damaged sqlite3 segment is an error;
3. rebuilds ``metadata.yaml`` from the segment files themselves (topics, types, QoS, message
   counts, start and end times), keeping the old ``custom_data`` and setting
   ``insar_metrology.state: salvaged``.

Segments are the files ``<name>_<i>.mcap|.db3`` present in the directory, whatever ``<name>`` is
(a bag copied under another name keeps its files' names).  Salvage never writes a
``metadata.yaml`` that lists fewer readable messages than the old one let a reader read: it
refuses, one line, and changes nothing listed.  It refuses too, changing nothing, when the old
metadata lists a segment file that is missing (unless the files present hold every message it
lists), or lists messages of which not one can be recovered: the old metadata is then the only
record of what the bag held, and rewriting it would gain nothing.  Before it rewrites
``metadata.yaml`` it keeps the old one in ``_damaged/``; a file an earlier salvage kept there is
never overwritten (the new copy gets a numbered name, ``<stem>.<n><suffix>``, and the report
says so).  A ``metadata.yaml`` that already lists the segments as they are is left untouched.
It refuses to touch a bag whose ``_open/LOCK`` names a live process, unless forced.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Iterator

from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.metadata import parse_qos
from rosbags.rosbag2.storage_mcap import McapReader
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader

from insar_metrology.bag.errors import BagError
from insar_metrology.bag.layout import (
    LOCK_FILE,
    METADATA_VERSION,
    OPEN_DIR,
    STATE_KEY,
    STORAGE_EXTENSIONS,
    SegmentInfo,
    TopicSpec,
    is_segment_stem,
    lock_owner,
    metadata_dict,
    metadata_text,
    read_metadata,
    segment_index,
    write_metadata,
)
from insar_metrology.bag.typeinfo import definition_from_msgdef
from insar_metrology.bag.verify import FileCheck, good_chunk_records, verify_mcap_file, \
    verify_sqlite3_file
from insar_metrology.bag.writer import enable_mcap_crcs, seal_mcap_crcs

__all__ = ['salvage', 'SalvageReport', 'RecoveredSegment']

_SALVAGE_DIR = '_salvage'
DAMAGED_DIR = '_damaged'        # where salvage keeps the originals of rewritten damaged segments


@dataclass
class RecoveredSegment:
    path: str                 # file name in the bag directory
    how: str                  # 'moved' (writer had closed it) | 'mcap-prefix' | 'sqlite3-rollback'
    #                           | 'mcap-good-chunks' (a damaged closed segment, rewritten)
    message_count: int
    topic_counts: dict[str, int] = field(default_factory=dict)
    stopped_at: str = ''      # why reading stopped (MCAP): the first unreadable record
    kept_as: str = ''         # 'mcap-good-chunks': where the damaged original is kept (_damaged/...)


@dataclass
class SalvageReport:
    path: Path
    storage: str
    segments: list[SegmentInfo]
    recovered: list[RecoveredSegment]
    notes: list[str] = field(default_factory=list)     # e.g. an unreadable old metadata.yaml
    kept: list[str] = field(default_factory=list)      # files kept in _damaged/ by this salvage
    metadata_rewritten: bool = True

    @property
    def message_count(self) -> int:
        return sum(s.message_count for s in self.segments)

    def table(self) -> str:
        lines = [f'bag {self.path} ({self.storage}): {len(self.segments)} segment(s), '
                 f'{self.message_count} message(s)']
        for seg in self.segments:
            rec = next((r for r in self.recovered if r.path == seg.path), None)
            note = f'  recovered ({rec.how})' if rec else ''
            if rec and rec.stopped_at:
                label = 'damage' if rec.how == 'mcap-good-chunks' else 'stopped at'
                note += f'; {label}: {rec.stopped_at}'
            lines.append(f'  {seg.path:<28} {seg.message_count:>9} msgs{note}')
        if not self.recovered:
            lines.append('  no open segment found: nothing to recover, ' +
                         ('metadata rebuilt' if self.metadata_rewritten else
                          'metadata.yaml already lists the segments (unchanged)'))
        lines += [f'  note: {n}' for n in self.notes]
        lines += [f'  kept: {k}' for k in self.kept]
        return '\n'.join(lines)


class _StrictStream:
    """A read-only stream whose short read raises: the mcap reader then stops at a cut record."""

    def __init__(self, raw: BinaryIO) -> None:
        self._raw = raw

    def read(self, size: int = -1) -> bytes:
        data = self._raw.read(size)
        if size is not None and size >= 0 and len(data) != size:
            raise EOFError(f'file ends inside a record ({len(data)} of {size} bytes)')
        return data


def _keep(bag_dir: Path, src: Path, name: str, *, move: bool) -> tuple[str, str]:
    """
    Keep ``src`` in ``<bag_dir>/_damaged/`` as ``name``, or, when an earlier salvage kept a file
    of that name there, as ``<stem>.<n><suffix>`` (the first free ``n`` >= 1): a copy kept earlier
    is never overwritten.  Moves (``move``) or copies ``src``; returns where it is kept
    (``_damaged/<name>``) and a line for the report.
    """
    damaged = bag_dir / DAMAGED_DIR
    damaged.mkdir(exist_ok=True)
    target, n = damaged / name, 0
    stem, suffix = Path(name).stem, Path(name).suffix
    while target.exists():
        n += 1
        target = damaged / f'{stem}.{n}{suffix}'
    if move:
        os.replace(src, target)
    else:
        shutil.copy2(src, target)
    line = f'{src.name} -> {DAMAGED_DIR}/{target.name}'
    if n:
        earlier = [DAMAGED_DIR + '/' + name] + [f'{DAMAGED_DIR}/{stem}.{k}{suffix}' for k in range(1, n)]
        line += f' (earlier copies kept: {", ".join(earlier)})'
    return f'{DAMAGED_DIR}/{target.name}', line


def _copy_records(records: Iterator[object], writer: Writer, src: Path,
                  known_hashes: dict[tuple[str, str], str], lost: list[int] | None = None
                  ) -> tuple[dict[str, int], str]:
    """
    Write the messages of ``records`` (mcap Schema/Channel/Message) through ``writer``.

    A message of an undefined channel is an error, or, with ``lost``, counted in ``lost[0]``
    (its definition was in a damaged chunk).
    """
    from mcap.records import Channel, Footer, Message, Schema

    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    conns: dict[int, object] = {}
    counts: dict[str, int] = {}
    stopped = 'end of data'
    try:
        for record in records:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                if lost is not None and record.channel_id not in channels:
                    lost[0] += 1
                    continue
                if record.channel_id not in conns:
                    channel = channels[record.channel_id]
                    schema = schemas[channel.schema_id]
                    msgdef = schema.data.decode('utf-8')
                    rihs01 = known_hashes.get((channel.topic, schema.name)) or \
                        definition_from_msgdef(schema.name, msgdef, str(src)).rihs01
                    conns[record.channel_id] = writer.add_connection(
                        channel.topic, schema.name, msgdef=msgdef, rihs01=rihs01,
                        serialization_format=channel.message_encoding,
                        offered_qos_profiles=parse_qos(
                            channel.metadata.get('offered_qos_profiles', '')))
                writer.write(conns[record.channel_id], record.log_time, record.data)
                topic = channels[record.channel_id].topic
                counts[topic] = counts.get(topic, 0) + 1
            elif isinstance(record, Footer):
                break
    except (BagError, KeyError) as err:
        raise BagError(f'{src}: inconsistent MCAP records: {err}') from None
    except Exception as err:  # noqa: BLE001 - any unreadable record ends the prefix
        stopped = f'{type(err).__name__}: {err}' if str(err) else type(err).__name__
    return counts, stopped


def _rewrite_mcap(records: Iterator[object], src: Path, work: Path,
                  known_hashes: dict[tuple[str, str], str], lost: list[int] | None = None
                  ) -> tuple[Path, dict[str, int], str]:
    """Write ``records`` as a closed MCAP file ``<work>/<work.name>.mcap`` (CRCs sealed)."""
    writer = Writer(work, version=METADATA_VERSION, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    enable_mcap_crcs(writer)
    try:
        counts, stopped = _copy_records(records, writer, src, known_hashes, lost)
    except BagError:
        writer.abort()
        shutil.rmtree(work, ignore_errors=True)
        raise
    writer.close()
    out = work / (work.name + '.mcap')
    seal_mcap_crcs(out)
    return out, counts, stopped


def _recover_mcap(src: Path, bag_dir: Path, stem: str,
                  known_hashes: dict[tuple[str, str], str]) -> RecoveredSegment:
    """Rewrite the readable prefix of the unclosed MCAP ``src`` as ``<bag_dir>/<stem>.mcap``."""
    from mcap.stream_reader import StreamReader

    work = bag_dir / _SALVAGE_DIR / stem
    with open(src, 'rb') as raw:
        stream = _StrictStream(raw)
        reader = StreamReader(stream, record_size_limit=1 << 31,  # type: ignore[arg-type]
                              validate_crcs=True)
        out, counts, stopped = _rewrite_mcap(reader.records, src, work, known_hashes)
    fname = stem + '.mcap'
    os.replace(out, bag_dir / fname)
    shutil.rmtree(work, ignore_errors=True)
    return RecoveredSegment(fname, 'mcap-prefix', sum(counts.values()), counts, stopped)


def _recover_sqlite3(src: Path, bag_dir: Path, stem: str) -> RecoveredSegment:
    """Roll ``src`` back to its last commit (SQLite does it on open) and move it into the bag."""
    try:
        conn = sqlite3.connect(src)
        try:
            (check,) = conn.execute('PRAGMA integrity_check').fetchone()
            rows = conn.execute('SELECT topics.name, count(messages.id) FROM topics LEFT JOIN '
                                'messages ON topics.id == messages.topic_id '
                                'GROUP BY topics.id').fetchall()
        finally:
            conn.close()
    except sqlite3.Error as err:
        raise BagError(f'{src}: cannot recover sqlite3 segment: {err}') from None
    if check != 'ok':
        raise BagError(f'{src}: sqlite3 integrity check failed: {check}')
    fname = stem + '.db3'
    os.replace(src, bag_dir / fname)
    counts = {name: int(n) for name, n in rows}
    return RecoveredSegment(fname, 'sqlite3-rollback', sum(counts.values()), counts)


def _detect_storage(bag_dir: Path, old: dict | None) -> str:
    if old and isinstance(old.get('storage_identifier'), str) and \
            old['storage_identifier'] in STORAGE_EXTENSIONS:
        return str(old['storage_identifier'])
    for storage, ext in STORAGE_EXTENSIONS.items():
        if any(bag_dir.glob(f'*{ext}')) or any((bag_dir / OPEN_DIR).glob(f'*/*{ext}')):
            return storage
    raise BagError(f'{bag_dir}: no .mcap or .db3 segment found; not a recording?')


def _listed(old: dict | None) -> list[str]:
    """The file names the old metadata lists ([] if it lists none or the list is malformed)."""
    paths = (old or {}).get('relative_file_paths')
    return [Path(str(p)).name for p in paths] if isinstance(paths, list) else []


def _segment_files(bag_dir: Path, ext: str, old: dict | None) -> list[Path]:
    """
    The segment files of the bag: every ``<name>_<i><ext>`` in the directory, whatever ``<name>``
    (a copied bag keeps its files' names), plus any other file the old metadata lists.
    """
    listed = _listed(old)
    files = {p.name: p for p in bag_dir.glob(f'*{ext}') if p.is_file() and is_segment_stem(p.stem)}
    files.update({n: bag_dir / n for n in listed if (bag_dir / n).is_file()})
    order = {n: i for i, n in enumerate(listed)}

    def key(p: Path) -> tuple:
        index = segment_index(p.stem) if is_segment_stem(p.stem) else order.get(p.name, 0)
        return index, order.get(p.name, 1 << 30), p.name

    return sorted(files.values(), key=key)


def _check_file(fpath: Path, storage: str) -> FileCheck:
    return verify_mcap_file(fpath) if storage == 'mcap' else verify_sqlite3_file(fpath)


def _claimed_count(old: dict | None) -> int | None:
    """The messages the old metadata says the bag holds (None if it does not say, readably)."""
    total = (old or {}).get('message_count')
    if isinstance(total, int) and not isinstance(total, bool):
        return total
    files = (old or {}).get('files')
    if isinstance(files, list) and files and all(
            isinstance(e, dict) and isinstance(e.get('message_count'), int) for e in files):
        return sum(int(e['message_count']) for e in files)
    return None


def _listed_file_count(old: dict | None, name: str) -> int | None:
    files = (old or {}).get('files')
    for entry in files if isinstance(files, list) else []:
        if isinstance(entry, dict) and Path(str(entry.get('path', ''))).name == name and \
                isinstance(entry.get('message_count'), int):
            return int(entry['message_count'])
    return None


def _refuse_missing(path: Path, old: dict | None, storage: str, ext: str) -> None:
    """
    Refuse (BagError, nothing changed) when the old metadata lists a segment file that is not in
    the directory, unless the segment files present hold every message the old metadata lists (a
    damaged file name in the metadata): rebuilding would list fewer messages, and the old
    metadata is the only record of what the missing segment held.
    """
    missing = [n for n in _listed(old) if not (path / n).is_file()]
    if not missing:
        return
    claimed = _claimed_count(old)
    if claimed is not None:
        present = sum(_check_file(f, storage).messages for f in _segment_files(path, ext, old))
        if present >= claimed:
            return
    held = [_listed_file_count(old, n) for n in missing]
    what = f'{len(missing)} segment(s) listed in metadata.yaml are missing: ' + ', '.join(
        f'{n}' + ('' if c is None else f' ({c} messages)') for n, c in zip(missing, held))
    if len(missing) == 1:
        what = f'segment {missing[0]} listed in metadata.yaml is missing' + \
            ('' if held[0] is None else f' (it held {held[0]} of the '
             f'{claimed if claimed is not None else "?"} messages listed)')
    copies = [n for n in missing if (path / DAMAGED_DIR / n).is_file()]
    hint = f'; a copy of {", ".join(copies)} is in {DAMAGED_DIR}/' if copies else ''
    raise BagError(f'{path}: {what}{hint}; refusing to rewrite metadata.yaml to list fewer '
                   'messages (nothing changed; restore the file, or move metadata.yaml away to '
                   'rebuild it from the segments that are left)')


def _readable_listed(bag_dir: Path, old: dict | None, storage: str) -> int:
    """Messages a reader can read through the old metadata: the readable ones of its files."""
    total = 0
    for name in _listed(old):
        if (bag_dir / name).is_file():
            total += _check_file(bag_dir / name, storage).messages
    return total


def _describe(fpath: Path, storage: str, topics: dict[str, TopicSpec],
              known_hashes: dict[tuple[str, str], str]) -> SegmentInfo:
    """SegmentInfo of a closed segment file; adds its topics to ``topics``."""
    reader = McapReader(fpath) if storage == 'mcap' else Sqlite3Reader(fpath)
    try:
        reader.open()
    except Exception as err:  # noqa: BLE001 - rosbags raises ReaderError and others
        raise BagError(f'{fpath}: unreadable segment: {err}') from None
    try:
        counts: dict[str, int] = {}
        for conn in reader.connections:
            counts[conn.topic] = counts.get(conn.topic, 0) + conn.msgcount
            if conn.topic in topics:
                continue
            rihs01 = known_hashes.get((conn.topic, conn.msgtype)) or conn.digest
            if not rihs01 and conn.msgdef.data:
                rihs01 = definition_from_msgdef(conn.msgtype, conn.msgdef.data, str(fpath)).rihs01
            topics[conn.topic] = TopicSpec(conn.topic, conn.msgtype, conn.msgdef.data, rihs01,
                                           tuple(conn.ext.offered_qos_profiles),
                                           conn.ext.serialization_format)
        meta = reader.metadata
        count = int(meta.message_count)
        return SegmentInfo(fpath.name, int(meta.start_time) if count else 0,
                           int(meta.end_time) - 1 if count else 0, count, counts)
    finally:
        reader.close()


def _known_hashes(old: dict | None) -> dict[tuple[str, str], str]:
    known: dict[tuple[str, str], str] = {}
    entries = (old or {}).get('topics_with_message_count', []) or []
    for entry in entries if isinstance(entries, list) else []:
        meta = entry.get('topic_metadata') if isinstance(entry, dict) else None
        if isinstance(meta, dict) and all(isinstance(meta.get(k), str) for k in
                                          ('name', 'type', 'type_description_hash')):
            known[(meta['name'], meta['type'])] = meta['type_description_hash']
    return known


def _read_old_metadata(path: Path, notes: list[str], unreadable: list[str]) -> dict | None:
    """The old metadata, or None if there is none or it is unreadable (then why, in ``unreadable``)."""
    try:
        old = read_metadata(path)
    except BagError as err:
        unreadable.append(str(err))
        return None
    if old is not None and not isinstance(old.get('custom_data') or {}, dict):
        notes.append('metadata.yaml: custom_data is not a mapping; dropped')
        old = {k: v for k, v in old.items() if k != 'custom_data'}
    return old


def _recover_open(path: Path, storage: str, ext: str,
                  known_hashes: dict[tuple[str, str], str]) -> list[RecoveredSegment]:
    """Recover the segments left in ``_open/`` (step 1 of the module docstring)."""
    recovered: list[RecoveredSegment] = []
    open_dir = path / OPEN_DIR
    stagings = sorted((d for d in open_dir.iterdir() if d.is_dir()),
                      key=lambda d: segment_index(d.name)) if open_dir.is_dir() else []
    for staging in stagings:
        stem = staging.name
        src = staging / (stem + ext)
        if not src.exists():
            shutil.rmtree(staging)              # opened, nothing written yet
            continue
        if (path / src.name).exists():
            raise BagError(f'{src}: a closed segment {path / src.name} exists too; '
                           'resolve by hand')
        if (staging / 'metadata.yaml').exists():  # the writer closed it, the move was cut
            os.replace(src, path / src.name)
            recovered.append(RecoveredSegment(src.name, 'moved', -1))
        elif storage == 'mcap':
            recovered.append(_recover_mcap(src, path, stem, known_hashes))
        else:
            recovered.append(_recover_sqlite3(src, path, stem))
        shutil.rmtree(staging)
    if open_dir.is_dir():
        (open_dir / LOCK_FILE).unlink(missing_ok=True)
        try:
            open_dir.rmdir()
        except OSError:
            pass
    return recovered


def _repair_damaged(path: Path, files: list[Path], storage: str,
                    known_hashes: dict[tuple[str, str], str]
                    ) -> tuple[dict[str, Path], list[RecoveredSegment]]:
    """Rewrite each damaged closed segment from its good chunks into ``_salvage/``."""
    repaired: dict[str, Path] = {}
    recovered: list[RecoveredSegment] = []
    for fpath in files:
        check = _check_file(fpath, storage)
        if check.ok:
            continue
        if storage != 'mcap':
            raise BagError(f'{check.problems[0]}; cannot salvage a damaged sqlite3 segment')
        work = path / _SALVAGE_DIR / fpath.stem
        lost = [0]
        out, counts, stopped = _rewrite_mcap(good_chunk_records(check), fpath, work,
                                             known_hashes, lost)
        repaired[fpath.name] = out
        why = check.problems[0]
        if lost[0]:
            why += f'; {lost[0]} message(s) of good chunks dropped: their channel was defined ' \
                   'only in a damaged chunk'
        if stopped != 'end of data':
            why += f'; stopped at: {stopped}'
        recovered.append(RecoveredSegment(fpath.name, 'mcap-good-chunks', sum(counts.values()),
                                          counts, why))
    return repaired, recovered


def _refuse_fewer(path: Path, n_files: int, before: int, after: int, claimed: int | None, recovered: bool,
                  rewritten: list[RecoveredSegment]) -> None:
    """
    Refuse (BagError, nothing changed yet) a rewrite that would list fewer readable messages
    (``after``) than the old metadata lets a reader read (``before``), or an empty bag where the
    old metadata lists ``claimed`` messages and no open segment was recovered.
    """
    if after < before:
        raise BagError(f'{path}: salvage found {n_files} segment file(s) with {after} '
                       f'readable message(s), fewer than the {before} that metadata.yaml '
                       'lists readable now; refusing to rewrite it (nothing changed)')
    if after == 0 and claimed and not recovered:
        why = next((r.stopped_at for r in rewritten if r.stopped_at), '')
        raise BagError(f'{path}: no readable message in its {n_files} segment file(s)'
                       f'{f" ({why})" if why else ""}, and metadata.yaml lists {claimed}; '
                       'refusing to rewrite it to an empty bag (nothing changed; '
                       f'`insar-metrology bag verify {path}` names the damage)')


def salvage(bag_dir: str | Path, *, force: bool = False) -> SalvageReport:
    """
    Recover the open segment(s) of an unclosed recording, rewrite damaged closed segments from
    their good chunks, and rewrite ``metadata.yaml`` (module docstring).

    Safe to run on a bag that was closed properly (it only rebuilds the metadata) and to run
    again after an interrupted salvage.

    :param force: salvage even if ``_open/LOCK`` names a live process.
    :raises BagError: not a bag directory, still being recorded, a damaged sqlite3 segment, or
        the new metadata would list fewer readable messages than the old one (nothing listed by
        the old metadata is then changed).
    """
    path = Path(bag_dir)
    if not path.is_dir():
        raise BagError(f'{path}: not a directory')
    owner = lock_owner(path)
    if owner is not None and not force:
        raise BagError(f'{path}: still being recorded by process {owner} '
                       f'(stop it first, or force if that pid is stale)')
    notes: list[str] = []
    kept: list[str] = []
    meta_path = path / 'metadata.yaml'
    old_text = meta_path.read_bytes() if meta_path.is_file() else None
    unreadable: list[str] = []
    old = _read_old_metadata(path, notes, unreadable)
    storage = _detect_storage(path, old)
    ext = STORAGE_EXTENSIONS[storage]
    _refuse_missing(path, old, storage, ext)
    known_hashes = _known_hashes(old)
    before = _readable_listed(path, old, storage)

    shutil.rmtree(path / _SALVAGE_DIR, ignore_errors=True)   # an interrupted earlier salvage
    recovered = _recover_open(path, storage, ext, known_hashes)
    files = _segment_files(path, ext, old)
    try:
        repaired, rewritten = _repair_damaged(path, files, storage, known_hashes)
        topics: dict[str, TopicSpec] = {}
        segments = [_describe(repaired.get(f.name, f), storage, topics, known_hashes)
                    for f in files]
        after = sum(s.message_count for s in segments)
        claimed = _claimed_count(old)
        _refuse_fewer(path, len(files), before, after, claimed, bool(recovered), rewritten)
        for name, out in repaired.items():          # keep the damaged originals
            where, line = _keep(path, path / name, name, move=True)
            kept.append(line)
            for rec in rewritten:
                if rec.path == name:
                    rec.kept_as = where
            os.replace(out, path / name)
    finally:
        shutil.rmtree(path / _SALVAGE_DIR, ignore_errors=True)
    recovered += rewritten
    for rec in recovered:
        if rec.how == 'moved':
            seg = next(s for s in segments if s.path == rec.path)
            rec.message_count, rec.topic_counts = seg.message_count, dict(seg.topic_counts)
    custom = dict((old or {}).get('custom_data') or {})
    if recovered or custom.get(STATE_KEY) != 'closed':
        custom[STATE_KEY] = 'salvaged'
    metadata = metadata_dict(storage, list(topics.values()), segments, custom)
    rewrite = old_text is None or metadata_text(metadata).encode('utf-8') != old_text
    if rewrite and old_text is not None:            # keep the metadata it replaces
        where, line = _keep(path, meta_path, 'metadata.yaml', move=False)
        kept.append(line)
        if unreadable:
            notes.insert(0, f'{unreadable[0]}: rebuilt from the segment files (its custom_data is '
                         f'lost; the damaged file is kept as {where})')
    if rewrite:
        if claimed is not None and after < claimed:
            notes.append(f'metadata.yaml listed {claimed} message(s); {after} are readable in the '
                         f'segments, {claimed - after} could not be recovered (the old metadata.yaml '
                         f'and any damaged original are kept in {DAMAGED_DIR}/)')
        write_metadata(path, metadata)
    return SalvageReport(path, storage, segments, recovered, notes, kept, rewrite)
