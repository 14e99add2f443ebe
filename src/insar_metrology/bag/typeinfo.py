"""
Message definitions and type hashes for the bag writer (what ``ros2 bag`` stores per topic).

A raw subscription gives only CDR bytes and a type name.  A rosbag2 file also needs the message
definition (MCAP schema, sqlite3 ``message_definitions``) and the RIHS01 type description hash.
:class:`TypeResolver` takes them from two sources, in order:

1. the ``.msg`` files installed on this machine (``<prefix>/share/<pkg>/msg/<Type>.msg`` under
   ``sys.prefix`` and every ``AMENT_PREFIX_PATH`` entry), which is what ``ros2 bag`` uses;
2. rosbags' built-in Jazzy type store.

When the publishers' hash is known (from the graph), the first source whose hash matches it
wins; otherwise the first source that knows the type.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from insar_metrology.bag.errors import BagError

__all__ = ['TypeDefinition', 'TypeResolver', 'definition_from_msgdef']


@dataclass(frozen=True)
class TypeDefinition:
    msgtype: str      # 'pkg/msg/Name'
    msgdef: str       # concatenated ros2msg text, dependencies after '=' * 80 separators
    rihs01: str       # 'RIHS01_<64 hex>'
    source: str       # where it came from: a .msg path or 'rosbags:ros2_jazzy'


def _dependencies(fields: Iterable) -> set[str]:
    """Names of the message types referenced by rosbags field descriptors."""
    found: set[str] = set()

    def walk(node: object) -> None:
        if isinstance(node, str):
            if '/' in node:
                found.add(node)
        elif isinstance(node, (tuple, list)):
            for item in node:
                walk(item)

    for _, desc in fields:
        walk(desc)
    return found


def _share_dirs(extra: Sequence[Path] = ()) -> list[Path]:
    prefixes = [Path(p) for p in extra]
    prefixes.append(Path(sys.prefix))
    prefixes += [Path(p) for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    seen: list[Path] = []
    for prefix in prefixes:
        share = prefix / 'share'
        if share.is_dir() and share not in seen:
            seen.append(share)
    return seen


def definition_from_msgdef(msgtype: str, msgdef: str, source: str = '') -> TypeDefinition:
    """Parse a concatenated ros2msg definition (e.g. an MCAP schema) and hash it."""
    store = get_typestore(Stores.EMPTY)
    try:
        store.register(get_types_from_msg(msgdef, msgtype))
        rihs01 = store.hash_rihs01(msgtype)
    except Exception as err:  # rosbags raises several types on a bad definition
        raise BagError(f'cannot parse the message definition of {msgtype}'
                       f'{" from " + source if source else ""}: {err}') from None
    return TypeDefinition(msgtype, msgdef, rihs01, source or 'msgdef')


class TypeResolver:
    """Look up message definitions and RIHS01 hashes by type name (see the module docstring)."""

    def __init__(self, extra_prefixes: Sequence[Path] = ()) -> None:
        self._builtin = get_typestore(Stores.ROS2_JAZZY)
        self._shares = _share_dirs(extra_prefixes)
        self._cache: dict[str, list[TypeDefinition]] = {}

    def _from_share(self, msgtype: str) -> TypeDefinition | None:
        store = get_typestore(Stores.EMPTY)
        pending = [msgtype]
        loaded: dict[str, object] = {}
        first_path = ''
        while pending:
            name = pending.pop()
            if name in loaded:
                continue
            pkg, _, short = name.partition('/msg/')
            path = next((s / pkg / 'msg' / f'{short}.msg' for s in self._shares
                         if (s / pkg / 'msg' / f'{short}.msg').is_file()), None)
            if path is None:
                return None
            first_path = first_path or str(path)
            try:
                types = get_types_from_msg(path.read_text(encoding='utf-8'), name)
            except Exception:  # noqa: BLE001 - an unparsable file is "not found here"
                return None
            loaded.update(types)
            for _, fields in types.values():
                pending.extend(d for d in _dependencies(fields) if d not in loaded)
        try:
            store.register(loaded)
            msgdef, _ = store.generate_msgdef(msgtype, ros_version=2)
            rihs01 = store.hash_rihs01(msgtype)
        except Exception:  # noqa: BLE001
            return None
        return TypeDefinition(msgtype, msgdef, rihs01, first_path)

    def _from_builtin(self, msgtype: str) -> TypeDefinition | None:
        if msgtype not in self._builtin.fielddefs:
            return None
        msgdef, _ = self._builtin.generate_msgdef(msgtype, ros_version=2)
        return TypeDefinition(msgtype, msgdef, self._builtin.hash_rihs01(msgtype),
                              'rosbags:ros2_jazzy')

    def candidates(self, msgtype: str) -> list[TypeDefinition]:
        if msgtype not in self._cache:
            found = [self._from_share(msgtype), self._from_builtin(msgtype)]
            self._cache[msgtype] = [d for d in found if d is not None]
        return self._cache[msgtype]

    def resolve(self, msgtype: str, expected_rihs01: str = '') -> tuple[TypeDefinition, bool]:
        """
        The definition of ``msgtype``, and whether its hash equals ``expected_rihs01``.

        :raises BagError: no source knows the type.
        """
        if '/msg/' not in msgtype:
            raise BagError(f'{msgtype!r} is not a message type name of the form pkg/msg/Name')
        found = self.candidates(msgtype)
        if not found:
            raise BagError(f'no message definition found for {msgtype} (looked in '
                           f'{", ".join(map(str, self._shares)) or "no share dir"} and in '
                           "rosbags' Jazzy types)")
        if expected_rihs01:
            for definition in found:
                if definition.rihs01 == expected_rihs01:
                    return definition, True
            return found[0], False
        return found[0], True
