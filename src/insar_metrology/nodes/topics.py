"""
The topic contract (``msgs_spec/topics.yaml``) as data: the one home of the topic names.  No
rclpy: offline tools (replay, analyze) use it too.
"""

from __future__ import annotations

from functools import lru_cache

from insar_metrology.core.configtools import load_yaml_mapping
from insar_metrology.core.resources import spec_path


def load_contract() -> list[dict]:
    """Every topic of the contract (dicts with name, type, publisher, subscribers, ...)."""
    return load_yaml_mapping(spec_path('topics.yaml'))['topics']


@lru_cache(maxsize=1)
def _names() -> tuple[tuple[str, str], ...]:
    return tuple((t['key'], t['name']) for t in load_contract())


def topic_names() -> dict[str, str]:
    """``key -> name`` of every contract topic (``'laser' -> 'laser/reflector'``, ``'led1'``, ...)."""
    return dict(_names())


def contract_topics(namespace: str = '/', include_clock: bool = False) -> list[str]:
    """Absolute topic names of the contract under ``namespace``."""
    ns = namespace.rstrip('/')
    out = []
    for t in load_contract():
        name = t['name']
        if name.startswith('/'):
            if include_clock:
                out.append(name)
            continue
        out.append(f'{ns}/{name}')
    return out
