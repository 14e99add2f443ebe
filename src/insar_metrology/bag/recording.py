"""
The recorder's pipeline without ROS: a bounded queue between the subscription callbacks and one
writer thread that owns a :class:`~insar_metrology.bag.writer.SegmentedBagWriter`.

- :meth:`BagRecorder.offer` never blocks the executor: when the queue is full the message is
  *dropped and counted* (per topic); drops are reported by :meth:`BagRecorder.stats`, in the
  closing summary and in the bag's ``custom_data`` (``insar_metrology.dropped``).
- The writer thread flushes the open segment every ``flush_period_s`` (bounded loss on SIGKILL).
- :meth:`BagRecorder.close` drains the queue, closes the bag (with the owner's last ``custom_data``,
  e.g. the recorder's graph integrity findings, :data:`INTEGRITY_KEY`) and returns a summary; it also runs
  at interpreter exit if the owner forgot to call it (the thread is a daemon, so a forgotten
  recorder never hangs the exit).
"""

from __future__ import annotations

import atexit
import json
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from insar_metrology.core.configtools import spec

from insar_metrology.bag.errors import BagError
from insar_metrology.bag.layout import DROPPED_KEY, SegmentInfo, TopicSpec
from insar_metrology.bag.writer import SegmentedBagWriter

__all__ = ['RecorderConfig', 'BagRecorder', 'TopicStats', 'RecordingSummary', 'INTEGRITY_KEY']

#: ``custom_data`` key of the recorder's graph integrity findings: a JSON list of
#: ``{topic, node, gid, why, first_seen_ns}`` (``[]``: watched, nothing found; absent: an older recorder)
INTEGRITY_KEY = 'insar_metrology.integrity'


@dataclass(frozen=True)
class RecorderConfig:
    """Recorder settings; the node declares its ROS parameters from these fields."""

    topics: tuple[str, ...] = spec((), doc="topics to record; empty: every topic discovered; "
                                           "['contract']: the topics of msgs_spec/topics.yaml "
                                           "(relative to the recorder's namespace)")
    output: str = spec('', doc="bag directory to create; '' -> ./rosbag2_<date>-<time>",
                       read_only=True)
    storage: str = spec('mcap', doc='rosbag2 storage plugin', choices=('mcap', 'sqlite3'),
                        read_only=True)
    max_segment_bytes: int = spec(0, unit='B', range=(0, None), read_only=True,
                                  doc='split the bag when a segment holds this much; 0: never')
    max_segment_s: float = spec(0.0, unit='s', range=(0.0, None), read_only=True,
                                doc='split the bag when a segment spans this long; 0: never')
    flush_period_s: float = spec(0.5, unit='s', range=(0.0, 3600.0), read_only=True,
                                 doc='flush the open segment this often (SIGKILL loss); 0: never')
    queue_size: int = spec(100_000, range=(1, None), read_only=True,
                           doc='messages buffered between callbacks and writer; more are dropped')
    subscription_depth: int = spec(0, range=(0, None), read_only=True,
                                   doc='keep-last depth of the recording subscriptions; 0: keep '
                                       'all (a loss then shows as a message_lost event)')
    discovery_period_s: float = spec(0.5, unit='s', range=(0.01, 60.0), read_only=True,
                                     doc='how often the graph is polled for topics/publishers')
    drain_timeout_s: float = spec(30.0, unit='s', range=(0.0, None), read_only=True,
                                  doc='on SIGINT/SIGTERM, the longest the drain of what the middleware '
                                      'holds may take (it ends by itself: quiet, or 3 periods of 0.2 s, '
                                      'then a sweep of the queues)')
    include_hidden_topics: bool = spec(False, read_only=True,
                                       doc='with an empty topic list, record hidden topics too')


@dataclass
class TopicStats:
    name: str
    msgtype: str
    received: int = 0     # offered by the callbacks
    written: int = 0      # in the bag
    dropped: int = 0      # queue full, or offered after close
    failed: int = 0       # lost because the writer had failed
    lost: int = 0         # reported lost by the middleware (message_lost event)


@dataclass
class RecordingSummary:
    path: Path
    storage: str
    segments: tuple[SegmentInfo, ...]
    topics: list[TopicStats] = field(default_factory=list)
    error: str = ''
    integrity: list[str] = field(default_factory=list)     # graph integrity findings (text)

    @property
    def dropped(self) -> int:
        return sum(t.dropped + t.failed + t.lost for t in self.topics)

    def table(self) -> str:
        """A table for people: one line per topic, then the totals."""
        width = max([len('total')] + [len(t.name) for t in self.topics])
        head = f'{"topic":<{width}}  {"received":>9}  {"written":>9}  {"dropped":>8}  {"lost":>6}'
        lines = [f'bag {self.path} ({self.storage}, {len(self.segments)} segment(s))',
                 head + '  type']
        for t in self.topics:
            lines.append(f'{t.name:<{width}}  {t.received:>9}  {t.written:>9}  '
                         f'{t.dropped + t.failed:>8}  {t.lost:>6}  {t.msgtype}')
        lines.append(f'{"total":<{width}}  {sum(t.received for t in self.topics):>9}  '
                     f'{sum(t.written for t in self.topics):>9}  '
                     f'{sum(t.dropped + t.failed for t in self.topics):>8}  '
                     f'{sum(t.lost for t in self.topics):>6}')
        lines.append('(dropped: writer queue full or writer failed; '
                     'lost: reported by the middleware)')
        lines += [f'graph integrity: {text}' for text in self.integrity]
        if self.error:
            lines.append(f'ERROR: {self.error}')
        return '\n'.join(lines)


_STOP = object()
_ADD = -1


class BagRecorder:
    """
    Own a segmented bag and the thread that writes it.

    :param path: bag directory to create (must not exist).
    :param config: storage, segment limits, queue size and flush period.
    :param log: ``log(level, text)`` for warnings and errors ('warn' | 'error'); default: none.
    """

    def __init__(self, path: str | Path, config: RecorderConfig = RecorderConfig(), *,
                 custom_data: dict[str, str] | None = None,
                 log: Callable[[str, str], None] | None = None) -> None:
        self.config = config
        self._log = log or (lambda level, text: None)
        self._writer = SegmentedBagWriter(path, storage=config.storage,
                                          max_segment_bytes=config.max_segment_bytes,
                                          max_segment_s=config.max_segment_s,
                                          custom_data=custom_data)
        self.path = self._writer.path
        self._queue: queue.Queue = queue.Queue(maxsize=config.queue_size)
        self._stats: list[TopicStats] = []
        self._lock = threading.Lock()          # add_topic vs. close
        self._closing = False
        self._summary: RecordingSummary | None = None
        self._error: BaseException | None = None
        self._close_custom: dict[str, str] = {}   # set by close() before the stop marker
        self._thread = threading.Thread(target=self._run, name='bag-writer', daemon=True)
        self._thread.start()
        atexit.register(self.close)

    # ---------------------------------------------------------------- producer side
    def add_topic(self, topic: TopicSpec) -> int:
        """Register a topic; returns the handle for :meth:`offer`. Blocks if the queue is full."""
        with self._lock:
            if self._closing:
                raise BagError(f'{self.path}: recorder is closed; cannot add {topic.name}')
            if any(s.name == topic.name for s in self._stats):
                raise BagError(f'{topic.name}: topic added twice')
            handle = len(self._stats)
            self._stats.append(TopicStats(topic.name, topic.msgtype))
            self._queue.put((_ADD, handle, topic))
        return handle

    def offer(self, handle: int, stamp_ns: int, data: bytes) -> bool:
        """Queue one message; False (and counted as dropped) if the queue is full or closed."""
        stats = self._stats[handle]
        stats.received += 1
        if self._closing:
            stats.dropped += 1
            return False
        try:
            self._queue.put_nowait((handle, stamp_ns, data))
        except queue.Full:
            stats.dropped += 1
            if stats.dropped == 1 or stats.dropped % 1000 == 0:
                self._log('warn', f'{stats.name}: writer queue full ({self.config.queue_size}); '
                                  f'{stats.dropped} message(s) dropped so far')
            return False
        return True

    def count_lost(self, handle: int, count: int) -> None:
        """Count ``count`` messages the middleware reports lost before they reached us."""
        stats = self._stats[handle]
        stats.lost += int(count)
        self._log('warn', f'{stats.name}: the middleware lost {count} message(s) '
                          f'({stats.lost} so far)')

    def stats(self) -> list[TopicStats]:
        """Per-topic counters (a snapshot)."""
        return [TopicStats(**vars(s)) for s in self._stats]

    @property
    def error(self) -> BaseException | None:
        """The writer's failure, if any (the recorder then counts messages as failed)."""
        return self._error

    @property
    def queued(self) -> int:
        return self._queue.qsize()

    # ---------------------------------------------------------------- writer thread
    def _run(self) -> None:
        writer = self._writer
        period = self.config.flush_period_s
        handles: dict[int, int] = {}
        next_flush = time.monotonic() + period
        while True:
            timeout = max(0.0, next_flush - time.monotonic()) if period > 0 else None
            try:
                item = self._queue.get(timeout=timeout)
            except queue.Empty:
                item = None
            if item is _STOP:
                break
            if item is not None:
                handle, stamp_ns, payload = item
                try:
                    if self._error is not None:
                        if handle != _ADD:
                            self._stats[handle].failed += 1
                    elif handle == _ADD:
                        handles[stamp_ns] = writer.add_topic(payload)
                    else:
                        writer.write(handles[handle], stamp_ns, payload)
                        self._stats[handle].written += 1
                except BaseException as err:  # noqa: BLE001 - keep draining, report on close
                    self._fail(err)
                    if handle != _ADD:
                        self._stats[handle].failed += 1
            if period > 0 and time.monotonic() >= next_flush and self._error is None:
                try:
                    writer.flush()
                except BaseException as err:  # noqa: BLE001
                    self._fail(err)
                next_flush = time.monotonic() + period
        try:
            dropped = {s.name: s.dropped + s.failed + s.lost for s in self._stats}
            writer.close({**self._close_custom, DROPPED_KEY: json.dumps(dropped, sort_keys=True)})
        except BaseException as err:  # noqa: BLE001
            self._fail(err)

    def _fail(self, err: BaseException) -> None:
        if self._error is None:
            self._error = err
            self._log('error', f'{self.path}: bag writer failed, messages from now on are lost '
                               f'(counted as dropped): {err}')

    # ---------------------------------------------------------------- closing
    def close(self, timeout_s: float | None = None, *, custom_data: dict[str, str] | None = None,
              integrity: list[str] | tuple[str, ...] = ()) -> RecordingSummary:
        """
        Drain the queue, close the bag, return the summary (idempotent, thread-safe).

        :param custom_data: more ``custom_data`` for the closed bag's ``metadata.yaml``.
        :param integrity: graph integrity findings for the summary (text lines).
        """
        with self._lock:
            if self._summary is not None:
                return self._summary
            self._close_custom = {str(k): str(v) for k, v in (custom_data or {}).items()}
            self._closing = True
            atexit.unregister(self.close)
            self._queue.put(_STOP)   # FIFO: every message queued before is written first
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            raise BagError(f'{self.path}: the bag writer did not finish within {timeout_s} s')
        while True:              # offered after the stop marker (racing a close): dropped
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if item is not _STOP and item[0] != _ADD:
                self._stats[item[0]].dropped += 1
        self._summary = RecordingSummary(self.path, self.config.storage, self._writer.segments,
                                         self.stats(),
                                         '' if self._error is None else str(self._error), list(integrity))
        return self._summary
