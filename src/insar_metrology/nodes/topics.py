"""
The topic contract (``msgs_spec/topics.yaml``) as data: the one home of the topic names.  No
rclpy: offline tools (replay, analyze) use it too.
"""

from __future__ import annotations

import copy
from functools import lru_cache

from insar_metrology.core.configtools import load_yaml_mapping
from insar_metrology.core.resources import spec_path

#: the lists of the contract: one side's graph, the body's topics, the dual-side launcher's
SECTIONS = ('topics', 'body_topics', 'dual_side_topics')


def load_contract(section: str = 'topics') -> list[dict]:
    """
    Every topic of one list of the contract (dicts with name, type, publisher, subscribers, ...):
    ``'topics'`` (one side's graph, the default), ``'body_topics'`` or ``'dual_side_topics'``.
    """
    if section not in SECTIONS:
        raise ValueError(f'contract section {section!r}: expected one of {", ".join(SECTIONS)}')
    return copy.deepcopy(_contract()[section])


@lru_cache(maxsize=1)
def _contract() -> dict[str, list]:
    """The contract file, parsed once per process (48 ms a parse: every node's integrity watch asks)."""
    data = load_yaml_mapping(spec_path('topics.yaml'))
    return {section: data.get(section, []) for section in SECTIONS}


@lru_cache(maxsize=None)
def _names(section: str = 'topics') -> tuple[tuple[str, str], ...]:
    return tuple((t['key'], t['name']) for t in load_contract(section))


def body_topic_names() -> dict[str, str]:
    """``key -> name`` of the body's topics (``'attitude_body' -> 'attitude/body'``, root namespace)."""
    return dict(_names('body_topics'))


def dual_side_topic_names() -> dict[str, str]:
    """``key -> name`` of the dual-side launcher's topics (``'flow'``, ``'side_clock'``, ``'clock'``)."""
    return dict(_names('dual_side_topics'))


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


def dual_contract_topics(namespaces: list[str] | tuple[str, ...]) -> list[str]:
    """
    Absolute topic names of a dual-side graph's contract: every side's (:func:`contract_topics` under
    each namespace) and the body's (``body_topics``: ``/attitude/body``, ``/dual/baseline``,
    ``/dual/diagnostics``), in that order.
    """
    out = [t for ns in namespaces for t in contract_topics(ns)]
    return out + ['/' + t['name'].lstrip('/') for t in load_contract('body_topics')]
