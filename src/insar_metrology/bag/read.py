"""
Reading a recording back: every segment, in order, through rosbags' ``Reader`` (the reference)
or, for MCAP, independently through the ``mcap`` library (a second implementation to compare).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from rosbags.rosbag2 import Reader

from insar_metrology.bag.errors import BagError
from insar_metrology.bag.layout import read_metadata

__all__ = ['BagMessage', 'read_messages', 'topic_counts', 'mcap_messages', 'mcap_topic_counts',
           'segment_files']


@dataclass(frozen=True)
class BagMessage:
    topic: str
    msgtype: str
    stamp_ns: int    # receive time [ns]
    data: bytes      # serialized CDR


def read_messages(bag_dir: str | Path) -> Iterator[BagMessage]:
    """Every message of the bag (all segments listed in ``metadata.yaml``), with rosbags."""
    path = Path(bag_dir)
    try:
        with Reader(path) as reader:
            for conn, stamp, data in reader.messages():
                yield BagMessage(conn.topic, conn.msgtype, int(stamp), bytes(data))
    except FileNotFoundError as err:
        raise BagError(f'{path}: {err}') from None


def topic_counts(bag_dir: str | Path) -> dict[str, int]:
    """Messages per topic, counted by reading every message with rosbags."""
    return dict(Counter(m.topic for m in read_messages(bag_dir)))


def segment_files(bag_dir: str | Path) -> list[Path]:
    """The segment files listed in ``metadata.yaml``, in order."""
    path = Path(bag_dir)
    info = read_metadata(path)
    if info is None:
        raise BagError(f'{path}: no metadata.yaml (run `insar-metrology bag salvage {path}`?)')
    return [path / Path(p).name for p in info.get('relative_file_paths', [])]


def mcap_messages(bag_dir: str | Path) -> Iterator[BagMessage]:
    """
    Every message of an MCAP bag, read with the ``mcap`` library (summary and indexes), which
    checks the chunk CRCs (a mismatch raises :class:`BagError` naming the file).
    """
    from mcap.reader import make_reader
    from mcap.stream_reader import CRCValidationError

    for fpath in segment_files(bag_dir):
        if fpath.suffix != '.mcap':
            raise BagError(f'{fpath}: not an MCAP file')
        with open(fpath, 'rb') as stream:
            reader = make_reader(stream, validate_crcs=True)
            try:
                for schema, channel, message in reader.iter_messages(log_time_order=False):
                    yield BagMessage(channel.topic, schema.name if schema else '',
                                     message.log_time, message.data)
            except CRCValidationError as err:
                raise BagError(f'{fpath}: {err}') from None


def mcap_topic_counts(bag_dir: str | Path) -> dict[str, int]:
    """Messages per topic of an MCAP bag, counted with the ``mcap`` library."""
    return dict(Counter(m.topic for m in mcap_messages(bag_dir)))
