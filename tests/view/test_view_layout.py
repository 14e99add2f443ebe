"""
The Foxglove layout of the repository (``config/foxglove_layout.json``) opens what the view
serves: every panel of the mosaic is configured, every message path names an advertised channel
and a field of its JSON schema, and the 3-D panels follow frames the view publishes.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from insar_metrology.view.scene import CHANNELS, LINKS, ROOT_FRAME, SCHEMAS, TREES, frame_id

LAYOUT = Path(__file__).resolve().parents[2] / 'config' / 'foxglove_layout.json'


@pytest.fixture(scope='module')
def layout() -> dict:
    return json.loads(LAYOUT.read_text())


def _leaves(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    return _leaves(node['first']) + _leaves(node['second'])


def _panels(layout: dict) -> list[str]:
    """Every panel id of the mosaic, the tabs' layouts included."""
    out = []
    todo = _leaves(layout['layout'])
    while todo:
        pid = todo.pop(0)
        out.append(pid)
        if pid.startswith('Tab!'):
            for tab in layout['configById'][pid]['tabs']:
                todo += _leaves(tab['layout'])
    return out


def _paths(layout: dict) -> list[str]:
    out = []
    for pid, cfg in layout['configById'].items():
        out += [p['value'] for p in cfg.get('paths', [])]
        if 'topicPath' in cfg:
            out.append(cfg['topicPath'])
    return out


def test_every_panel_is_placed_once_and_configured(layout):
    panels = _panels(layout)
    assert sorted(panels) == sorted(layout['configById'])
    assert len(panels) == len(set(panels))
    kinds = {pid.split('!')[0] for pid in panels}
    assert {'3D', 'Plot', 'StateTransitions', 'RawMessages', 'Tab'} <= kinds


def test_every_message_path_is_a_field_of_a_channel(layout):
    by_topic = {CHANNELS[k]: SCHEMAS[k] for k in SCHEMAS}
    paths = _paths(layout)
    assert len(paths) >= 20
    for path in paths:
        topic, _, fields = path.partition('.')
        assert topic in by_topic, path
        node = by_topic[topic]
        for name in fields.split('.'):
            assert name in node.get('properties', {}), f'{path}: no field {name!r} in {node.get("title", topic)}'
            node = node['properties'][name]
    plotted = {p.split('.')[0] for p in paths}
    assert plotted == {CHANNELS['errors'], CHANNELS['nis'], CHANNELS['diagnostics']}


def test_the_3d_panels_show_the_scene_in_published_frames(layout):
    frames = {ROOT_FRAME} | {frame_id(t, k) for t in TREES for k in LINKS}
    three_d = {pid: cfg for pid, cfg in layout['configById'].items() if pid.startswith('3D!')}
    assert len(three_d) == 2
    for cfg in three_d.values():
        assert cfg['followTf'] in frames
        assert set(cfg['topics']) == {CHANNELS['scene']}
        assert cfg['layers']['grid']['frameId'] in frames
