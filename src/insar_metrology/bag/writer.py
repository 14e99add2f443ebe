"""
:class:`SegmentedBagWriter`: a rosbag2 split bag written through rosbags, one segment at a time.

Layout and metadata: see :mod:`insar_metrology.bag.layout`.  Single-threaded: one thread owns a
writer (the recorder's writer thread, see :mod:`insar_metrology.bag.recording`).

rosbags' MCAP writer keeps up to 1 MiB of messages in an in-memory chunk, and its sqlite3 writer
commits only on ``close()``; a SIGKILL would lose all of that.  :meth:`SegmentedBagWriter.flush`
therefore ends the MCAP chunk and flushes the file (or commits the sqlite3 transaction), so the
readable prefix of an open segment is at most one flush period old.  This reaches into rosbags'
storage objects (``storage.close_chunk``, ``storage.bio``, ``storage.conn``), which is why the
rosbags version is pinned to the tested range; without those attributes flushing is skipped and
:attr:`SegmentedBagWriter.flush_supported` is False.

rosbags writes every MCAP CRC as 0 ("not computed"), so a flipped bit would go unnoticed.
:func:`enable_mcap_crcs` makes its storage write each chunk's ``uncompressed_crc`` (CRC-32 of the
chunk's records, also in the open segment, so salvage can check it), and :func:`seal_mcap_crcs`
fills in the data-section CRC (``DataEnd``) and the summary CRC (``Footer``) of a closed file:
every byte of a closed segment but the trailing magic is then under a CRC that
:mod:`insar_metrology.bag.verify` checks.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path
from typing import Mapping

from rosbags.interfaces import Connection
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.errors import WriterError

from insar_metrology.bag.errors import BagError
from insar_metrology.bag.layout import (
    LOCK_FILE,
    MCAP_MAGIC,
    MCAP_OPCODES,
    MCAP_RECORD_HEAD,
    METADATA_VERSION,
    OPEN_DIR,
    STATE_KEY,
    STORAGE_EXTENSIONS,
    SegmentInfo,
    TopicSpec,
    metadata_dict,
    segment_name,
    write_metadata,
)

__all__ = ['SegmentedBagWriter', 'MCAP_MESSAGE_OVERHEAD_BYTES', 'enable_mcap_crcs',
           'seal_mcap_crcs']

_PLUGINS = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
# opcode 1 + record length 8 + channel id 2 + sequence 4 + log time 8 + publish time 8
MCAP_MESSAGE_OVERHEAD_BYTES = 31


# a chunk's uncompressed_crc follows its start, end and uncompressed size (3 x u64); the footer
# (3 fields, 20 B) is the last record before the closing magic, DataEnd (a u32) the one before
# the summary
_RECORD_HEAD = MCAP_RECORD_HEAD
_CHUNK_CRC_AT = _RECORD_HEAD + 24
_MAGIC_LEN = len(MCAP_MAGIC)
_FOOTER_LEN = _RECORD_HEAD + 20
_DATA_END_LEN = _RECORD_HEAD + 4
_OP_FOOTER, _OP_DATA_END = MCAP_OPCODES['footer'], MCAP_OPCODES['data_end']


def enable_mcap_crcs(writer: Writer) -> bool:
    """
    Make the (open) rosbags ``writer``'s MCAP storage write every chunk's ``uncompressed_crc``.

    Returns False (and changes nothing) for another storage or a rosbags without ``close_chunk``.
    """
    storage = writer.storage
    close_chunk = getattr(storage, 'close_chunk', None)
    if close_chunk is None or not hasattr(storage, 'chunk') or not hasattr(storage, 'bio'):
        return False

    def close_chunk_with_crc() -> None:
        crc = zlib.crc32(storage.chunk.bio.getbuffer())      # type: ignore[union-attr]
        start = storage.bio.tell()                           # type: ignore[union-attr]
        close_chunk()
        end = storage.bio.tell()                             # type: ignore[union-attr]
        storage.bio.seek(start + _CHUNK_CRC_AT)              # type: ignore[union-attr]
        storage.bio.write(struct.pack('<I', crc))            # type: ignore[union-attr]
        storage.bio.seek(end)                                # type: ignore[union-attr]

    storage.close_chunk = close_chunk_with_crc               # type: ignore[union-attr]
    return True


def _crc_of_range(stream, start: int, stop: int) -> int:
    stream.seek(start)
    crc, left = 0, stop - start
    while left > 0:
        block = stream.read(min(left, 1 << 20))
        if not block:
            raise BagError(f'{getattr(stream, "name", "?")}: file ends at {stop - left}')
        crc, left = zlib.crc32(block, crc), left - len(block)
    return crc


def seal_mcap_crcs(path: str | Path) -> None:
    """
    Write the data-section CRC (``DataEnd``) and the summary CRC (``Footer``) of the closed MCAP
    file ``path`` as rosbags laid it out (``DataEnd`` right before the summary).

    :raises BagError: the file does not end with a footer and a ``DataEnd`` where rosbags puts them.
    """
    path = Path(path)
    with open(path, 'r+b') as stream:
        size = stream.seek(0, os.SEEK_END)
        footer_at = size - _MAGIC_LEN - _FOOTER_LEN
        stream.seek(footer_at)
        head = stream.read(_RECORD_HEAD + 16)
        if len(head) != _RECORD_HEAD + 16 or head[0] != _OP_FOOTER:
            raise BagError(f'{path}: no MCAP footer at offset {footer_at}; cannot seal its CRCs')
        summary_start = struct.unpack_from('<Q', head, _RECORD_HEAD)[0]
        data_end_at = summary_start - _DATA_END_LEN
        stream.seek(data_end_at)
        rec = stream.read(_RECORD_HEAD)
        if data_end_at < _MAGIC_LEN or len(rec) != _RECORD_HEAD or rec[0] != _OP_DATA_END or \
                struct.unpack_from('<Q', rec, 1)[0] != 4:
            raise BagError(f'{path}: no MCAP DataEnd record at offset {data_end_at}; cannot seal')
        data_crc = _crc_of_range(stream, 0, data_end_at)
        stream.seek(data_end_at + _RECORD_HEAD)
        stream.write(struct.pack('<I', data_crc))
        summary_crc = _crc_of_range(stream, summary_start, footer_at + _RECORD_HEAD + 16)
        stream.seek(footer_at + _RECORD_HEAD + 16)
        stream.write(struct.pack('<I', summary_crc))
        stream.flush()
        os.fsync(stream.fileno())


def _flush_storage(storage: object) -> bool:
    """Make what the storage has been given readable after a crash; False if unsupported."""
    try:
        if hasattr(storage, 'close_chunk'):          # rosbags McapWriter
            if storage.chunk.bio.tell():             # type: ignore[attr-defined]
                storage.close_chunk()                # type: ignore[attr-defined]
            storage.bio.flush()                      # type: ignore[attr-defined]
            return True
        if hasattr(storage, 'conn'):                 # rosbags Sqlite3Writer
            storage.conn.commit()                    # type: ignore[attr-defined]
            return True
    except AttributeError:
        return False
    return False


class SegmentedBagWriter:
    """
    Write a rosbag2 bag split into segments by size and/or duration.

    :param path: bag directory to create; it must not exist (bags are never overwritten).
    :param storage: ``'mcap'`` or ``'sqlite3'``.
    :param max_segment_bytes: start a new segment once the open one holds this many bytes of
        messages (payload + per-message record overhead); 0 disables [B].
    :param max_segment_s: start a new segment once a message's receive time is this far past
        the open segment's first message; 0 disables [s].
    :param custom_data: extra ``custom_data`` for ``metadata.yaml`` (str -> str).
    """

    def __init__(self, path: str | Path, *, storage: str = 'mcap', max_segment_bytes: int = 0,
                 max_segment_s: float = 0.0, custom_data: Mapping[str, str] | None = None) -> None:
        self.path = Path(path)
        if storage not in STORAGE_EXTENSIONS:
            raise BagError(f'storage: {storage!r} is not one of {sorted(STORAGE_EXTENSIONS)}')
        if max_segment_bytes < 0:
            raise BagError(f'max_segment_bytes: {max_segment_bytes} is negative')
        if max_segment_s < 0:
            raise BagError(f'max_segment_s: {max_segment_s} is negative')
        if self.path.exists():
            raise BagError(f'output: {self.path} exists already; a bag is never overwritten')
        self.storage = storage
        self.max_segment_bytes = int(max_segment_bytes)
        self.max_segment_ns = int(round(max_segment_s * 1e9))
        self._custom = {str(k): str(v) for k, v in (custom_data or {}).items()}
        self._topics: list[TopicSpec] = []
        self._by_name: dict[str, int] = {}
        self._segments: list[SegmentInfo] = []
        self._totals: list[int] = []
        self._writer: Writer | None = None
        self._conns: list[Connection] = []
        self._index = -1
        self._closed = False
        self.flush_supported = True
        try:
            self.path.mkdir(parents=True)
            (self.path / OPEN_DIR).mkdir()
            (self.path / OPEN_DIR / LOCK_FILE).write_text(f'{os.getpid()}\n', encoding='utf-8')
        except OSError as err:
            raise BagError(f'output: cannot create bag directory {self.path}: {err}') from None
        self._seg_counts: list[int] = []
        self._write_metadata('recording')
        # The first segment opens on first use, so that the thread which writes also opens it
        # (an sqlite3 connection must stay in the thread that created it).

    # ---------------------------------------------------------------- properties
    @property
    def topics(self) -> tuple[TopicSpec, ...]:
        return tuple(self._topics)

    @property
    def segments(self) -> tuple[SegmentInfo, ...]:
        """The closed segments, in order."""
        return tuple(self._segments)

    @property
    def segment_index(self) -> int:
        """Index of the open segment (of the last one once closed; -1 before the first use)."""
        return self._index

    def message_counts(self) -> dict[str, int]:
        """Messages written so far, per topic (closed and open segments)."""
        return {t.name: n for t, n in zip(self._topics, self._totals)}

    # ---------------------------------------------------------------- segments
    def _staging(self, index: int) -> Path:
        return self.path / OPEN_DIR / segment_name(self.path, index)

    def _ensure_open(self) -> None:
        if self._writer is None:
            self._open_segment()

    def _open_segment(self) -> None:
        self._index += 1
        writer = Writer(self._staging(self._index), version=METADATA_VERSION,
                        storage_plugin=_PLUGINS[self.storage])
        try:
            writer.open()
        except (WriterError, OSError) as err:
            raise BagError(f'output: cannot open segment {self._staging(self._index)}: '
                           f'{err}') from None
        if self.storage == 'mcap':
            enable_mcap_crcs(writer)
        self._writer = writer
        self._conns = [self._add_connection(t) for t in self._topics]
        self._seg_counts = [0] * len(self._topics)
        self._seg_bytes = 0
        self._seg_start = 0
        self._seg_end = 0
        self._unflushed = False

    def _add_connection(self, topic: TopicSpec) -> Connection:
        assert self._writer is not None
        try:
            return self._writer.add_connection(
                topic.name, topic.msgtype, msgdef=topic.msgdef, rihs01=topic.rihs01,
                serialization_format=topic.serialization_format,
                offered_qos_profiles=list(topic.offered_qos))
        except WriterError as err:
            raise BagError(f'{topic.name}: cannot add topic to the bag: {err}') from None

    def _close_segment(self) -> SegmentInfo:
        assert self._writer is not None
        stem = segment_name(self.path, self._index)
        staging = self._staging(self._index)
        fname = stem + STORAGE_EXTENSIONS[self.storage]
        writer, self._writer = self._writer, None
        try:
            writer.close()
            if self.storage == 'mcap':
                seal_mcap_crcs(staging / fname)
            os.replace(staging / fname, self.path / fname)
            (staging / 'metadata.yaml').unlink(missing_ok=True)
            staging.rmdir()
        except (WriterError, OSError) as err:
            raise BagError(f'{staging}: cannot close segment {fname}: {err}') from None
        count = sum(self._seg_counts)
        info = SegmentInfo(fname, self._seg_start if count else 0, self._seg_end if count else 0,
                           count, {t.name: n for t, n in zip(self._topics, self._seg_counts)})
        self._segments.append(info)
        return info

    def _write_metadata(self, state: str, extra: Mapping[str, str] | None = None) -> None:
        custom = {**self._custom, STATE_KEY: state, **(extra or {})}
        try:
            write_metadata(self.path, metadata_dict(self.storage, self._topics, self._segments,
                                                    custom))
        except OSError as err:
            raise BagError(f'{self.path / "metadata.yaml"}: cannot write: {err}') from None

    def rotate(self) -> SegmentInfo:
        """Close the open segment (and publish it in ``metadata.yaml``), open the next one."""
        self._check_open()
        self._ensure_open()
        info = self._close_segment()
        self._write_metadata('recording')
        self._open_segment()
        return info

    # ---------------------------------------------------------------- writing
    def _check_open(self) -> None:
        if self._closed:
            raise BagError(f'{self.path}: the bag is closed')

    def add_topic(self, topic: TopicSpec) -> int:
        """Add a topic to this and every later segment; returns its handle for :meth:`write`."""
        self._check_open()
        if topic.name in self._by_name:
            raise BagError(f'{topic.name}: topic added twice')
        self._ensure_open()
        conn = self._add_connection(topic)
        handle = len(self._topics)
        self._topics.append(topic)
        self._by_name[topic.name] = handle
        self._totals.append(0)
        self._conns.append(conn)
        self._seg_counts.append(0)
        return handle

    def write(self, handle: int, stamp_ns: int, data: bytes | memoryview) -> None:
        """Write one serialized message of topic ``handle`` received at ``stamp_ns`` [ns]."""
        self._check_open()
        if not 0 <= handle < len(self._topics):
            raise BagError(f'{self.path}: unknown topic handle {handle}')
        stamp_ns = int(stamp_ns)
        self._ensure_open()
        if sum(self._seg_counts):
            too_big = self.max_segment_bytes and self._seg_bytes >= self.max_segment_bytes
            too_long = self.max_segment_ns and stamp_ns - self._seg_start >= self.max_segment_ns
            if too_big or too_long:
                self.rotate()
        assert self._writer is not None
        try:
            self._writer.write(self._conns[handle], stamp_ns, data)
        except (WriterError, OSError) as err:
            raise BagError(f'{self._staging(self._index)}: write failed: {err}') from None
        if not sum(self._seg_counts):
            self._seg_start = self._seg_end = stamp_ns
        self._seg_start = min(self._seg_start, stamp_ns)
        self._seg_end = max(self._seg_end, stamp_ns)
        self._seg_counts[handle] += 1
        self._totals[handle] += 1
        self._seg_bytes += len(data) + MCAP_MESSAGE_OVERHEAD_BYTES
        self._unflushed = True

    def flush(self) -> bool:
        """Make the open segment's messages so far salvageable after a crash (module doc)."""
        self._check_open()
        if self._writer is None or not self._unflushed or not self.flush_supported:
            return False
        assert self._writer is not None and self._writer.storage is not None
        try:
            ok = _flush_storage(self._writer.storage)
        except OSError as err:
            raise BagError(f'{self._staging(self._index)}: flush failed: {err}') from None
        self.flush_supported = ok
        self._unflushed = False
        return ok

    def close(self, custom_data: Mapping[str, str] | None = None) -> tuple[SegmentInfo, ...]:
        """Close the open segment and write the final ``metadata.yaml`` (idempotent)."""
        if self._closed:
            return self.segments
        self._closed = True
        self._ensure_open()
        self._close_segment()
        self._write_metadata('closed', custom_data)
        try:
            (self.path / OPEN_DIR / LOCK_FILE).unlink(missing_ok=True)
            (self.path / OPEN_DIR).rmdir()
        except OSError:
            pass  # a stray file in _open/ is left for the user to see
        return self.segments

    def __enter__(self) -> SegmentedBagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        # Close on every exit, exceptions included: everything written is valid data.
        self.close()

