"""The topic contract (``msgs_spec/topics.yaml``) as data."""

from __future__ import annotations

from ..core.configtools import load_yaml_mapping
from ..resources import spec_path


def load_contract() -> list[dict]:
    """Every topic of the contract (dicts with name, type, publisher, subscribers, ...)."""
    return load_yaml_mapping(spec_path('topics.yaml'))['topics']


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
