"""
On-disk layout of a segmented recording, and its rosbag2 ``metadata.yaml``.

A recording is one rosbag2 *split bag*, laid out the way ``ros2 bag record --max-bag-size`` lays
it out, plus a staging folder for the segment being written::

    <bag>/                           the bag directory (``output`` parameter)
      metadata.yaml                  rosbag2 metadata, version 9: lists the *closed* segments
      <name>_0.mcap                  closed segments; <name> is the basename of <bag>
      <name>_1.mcap                  (``.db3`` with the sqlite3 storage)
      _open/                         only while recording, or after a crash
        LOCK                         pid of the recording process
        <name>_2/<name>_2.mcap       the open segment, as rosbags' Writer creates it

rosbags' ``Writer`` writes one storage file and writes ``metadata.yaml`` only on ``close()``;
so each segment is written by its own ``Writer`` inside ``_open/<name>_<i>/``, and when it is
closed its file is moved up into ``<bag>/`` and the bag's ``metadata.yaml`` is rewritten
(atomically) with every closed segment.  At any instant, ``<bag>`` is therefore a valid rosbag2
bag of the closed segments; a SIGKILL loses at most the open segment, whose readable prefix
``insar-metrology bag salvage <bag>`` recovers.

``custom_data`` carries ``insar_metrology.state``: ``recording`` (segments still being added),
``closed`` (the recorder closed the bag), or ``salvaged``; and, once closed, the per-topic drop
counts as JSON in ``insar_metrology.dropped``.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import yaml
from rosbags.interfaces import Qos
from rosbags.rosbag2.metadata import dump_qos_v9

from insar_metrology.bag.errors import BagError
from insar_metrology.core.configtools import parse_yaml

__all__ = ['METADATA_VERSION', 'STORAGE_EXTENSIONS', 'OPEN_DIR', 'LOCK_FILE', 'STATE_KEY',
           'DROPPED_KEY', 'CONFIG_KEY', 'SEED_KEY', 'SCENARIO_KEY', 'scenario_custom_data', 'TopicSpec', 'SegmentInfo', 'segment_name', 'segment_index',
           'metadata_dict', 'metadata_text', 'write_metadata', 'read_metadata', 'is_segment_stem', 'lock_owner',
           'MCAP_MAGIC',
           'MCAP_RECORD_HEAD', 'MCAP_OPCODES']

METADATA_VERSION = 9          # rosbag2 metadata version written by Jazzy (QoS as a YAML list)
STORAGE_EXTENSIONS = {'mcap': '.mcap', 'sqlite3': '.db3'}
OPEN_DIR = '_open'
LOCK_FILE = 'LOCK'
STATE_KEY = 'insar_metrology.state'
DROPPED_KEY = 'insar_metrology.dropped'
# the custom_data that makes a recording reproducible (scenario_custom_data; replay reads them)
CONFIG_KEY = 'insar_metrology.config'        # the run's validated scenario, YAML
SEED_KEY = 'insar_metrology.seed'
SCENARIO_KEY = 'insar_metrology.scenario'
_SEGMENT_RE = re.compile(r'^(?P<name>.+)_(?P<index>\d+)$')
# MCAP framing (the writer's CRC sealing and the verifier read it): the magic at both ends, each
# record = opcode (1 B) + body length (u64) + body; the opcodes of the records we look at
MCAP_MAGIC = b'\x89MCAP0\r\n'
MCAP_RECORD_HEAD = 9
MCAP_OPCODES = {'footer': 0x02, 'schema': 0x03, 'channel': 0x04, 'message': 0x05, 'chunk': 0x06,
                'message_index': 0x07, 'chunk_index': 0x08, 'statistics': 0x0B, 'data_end': 0x0F}


def scenario_custom_data(cfg: Any) -> dict[str, str]:
    """
    The bag ``custom_data`` of a recorded run (``cfg``: its :class:`ScenarioConfig`):
    :data:`CONFIG_KEY` (YAML of ``to_mapping(cfg)``, :func:`~insar_metrology.core.configtools.dump_yaml`),
    :data:`SEED_KEY` and :data:`SCENARIO_KEY`.  ``analyze`` and ``replay`` read them back.
    """
    from insar_metrology.core.configtools import dump_yaml, to_mapping

    return {CONFIG_KEY: dump_yaml(to_mapping(cfg)), SEED_KEY: str(cfg.simulation.seed), SCENARIO_KEY: cfg.name}


@dataclass(frozen=True)
class TopicSpec:
    """A recorded topic: what a rosbags connection and a metadata entry need."""

    name: str                          # fully qualified topic name
    msgtype: str                       # 'geometry_msgs/msg/PoseStamped'
    msgdef: str                        # concatenated ros2msg definition (rosbags/rosbag2 style)
    rihs01: str                        # type description hash 'RIHS01_<hex>'
    offered_qos: tuple[Qos, ...] = ()  # QoS profiles offered by the publishers when subscribed
    serialization_format: str = 'cdr'


@dataclass(frozen=True)
class SegmentInfo:
    """A closed segment file of the bag."""

    path: str                          # file name relative to the bag directory
    start_ns: int                      # first receive timestamp (0 if no message) [ns]
    end_ns: int                        # last receive timestamp (0 if no message) [ns]
    message_count: int
    topic_counts: Mapping[str, int] = field(default_factory=dict)

    @property
    def duration_ns(self) -> int:
        return max(0, self.end_ns - self.start_ns)


def segment_name(bag_dir: Path, index: int) -> str:
    """Stem of segment ``index`` of the bag at ``bag_dir``: ``<basename>_<index>``."""
    return f'{Path(bag_dir).name}_{index}'


def segment_index(stem: str) -> int:
    """The index of a segment from its stem (``'run_3'`` -> 3); :class:`BagError` otherwise."""
    match = _SEGMENT_RE.match(stem)
    if match is None:
        raise BagError(f'{stem!r} is not a segment name of the form <name>_<index>')
    return int(match['index'])


def is_segment_stem(stem: str) -> bool:
    """True if ``stem`` has the form ``<name>_<index>`` of a segment (any ``<name>``)."""
    return _SEGMENT_RE.match(stem) is not None


def metadata_dict(storage: str, topics: Sequence[TopicSpec], segments: Sequence[SegmentInfo],
                  custom_data: Mapping[str, str] | None = None) -> dict:
    """The ``metadata.yaml`` content (rosbag2 version 9) of a bag of ``segments``."""
    if storage not in STORAGE_EXTENSIONS:
        raise BagError(f'storage {storage!r} is not one of {sorted(STORAGE_EXTENSIONS)}')
    nonempty = [s for s in segments if s.message_count > 0]
    start = min((s.start_ns for s in nonempty), default=0)
    end = max((s.end_ns for s in nonempty), default=0)
    count = sum(s.message_count for s in segments)
    topic_entries = []
    for topic in topics:
        topic_entries.append({
            'topic_metadata': {
                'name': topic.name,
                'type': topic.msgtype,
                'serialization_format': topic.serialization_format,
                'offered_qos_profiles': dump_qos_v9(list(topic.offered_qos)),
                'type_description_hash': topic.rihs01,
            },
            'message_count': sum(int(s.topic_counts.get(topic.name, 0)) for s in segments),
        })
    return {'rosbag2_bagfile_information': {
        'version': METADATA_VERSION,
        'storage_identifier': storage,
        'relative_file_paths': [s.path for s in segments],
        'duration': {'nanoseconds': max(0, end - start)},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': count,
        'topics_with_message_count': topic_entries,
        'compression_format': '',
        'compression_mode': '',
        'files': [{'path': s.path,
                   'starting_time': {'nanoseconds_since_epoch': s.start_ns},
                   'duration': {'nanoseconds': s.duration_ns},
                   'message_count': s.message_count} for s in segments],
        'custom_data': dict(custom_data) if custom_data else None,
        'ros_distro': 'jazzy',
    }}


def metadata_text(metadata: dict) -> str:
    """The YAML text :func:`write_metadata` writes for ``metadata``."""
    return yaml.safe_dump(metadata, default_flow_style=False, sort_keys=False)


def write_metadata(bag_dir: Path, metadata: dict) -> Path:
    """Write ``<bag_dir>/metadata.yaml`` atomically (temporary file, fsync, rename)."""
    path = Path(bag_dir) / 'metadata.yaml'
    tmp = path.with_name('metadata.yaml.tmp')
    text = metadata_text(metadata)
    with open(tmp, 'w', encoding='utf-8') as out:
        out.write(text)
        out.flush()
        os.fsync(out.fileno())
    os.replace(tmp, path)
    return path


def lock_owner(bag_dir: Path) -> int | None:
    """The pid that ``<bag_dir>/_open/LOCK`` names if that process is alive (and not this one), else None."""
    lock = Path(bag_dir) / OPEN_DIR / LOCK_FILE
    try:
        pid = int(lock.read_text(encoding='utf-8').split()[0])
    except (OSError, ValueError, IndexError):
        return None
    if pid == os.getpid():
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        return pid
    return pid


def read_metadata(bag_dir: Path) -> dict | None:
    """The ``rosbag2_bagfile_information`` mapping of ``<bag_dir>/metadata.yaml``, or None."""
    path = Path(bag_dir) / 'metadata.yaml'
    if not path.exists():
        return None
    try:
        data = parse_yaml(path.read_text(encoding='utf-8'))
        if data is None:
            raise ValueError('the file is empty')
        if not isinstance(data, dict):
            raise ValueError(f'the file holds a {type(data).__name__}, not a mapping')
        if 'rosbag2_bagfile_information' not in data:
            raise ValueError('no rosbag2_bagfile_information key')
        info = data['rosbag2_bagfile_information']
    except (OSError, ValueError, yaml.YAMLError, KeyError, TypeError) as err:
        # one line: PyYAML's messages span several (the mark and a caret)
        raise BagError(f'{path}: unreadable rosbag2 metadata: {" ".join(str(err).split())}') \
            from None
    if not isinstance(info, dict):
        raise BagError(f'{path}: rosbag2_bagfile_information is not a mapping')
    return info
