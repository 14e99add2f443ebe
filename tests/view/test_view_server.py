"""
The view on the wire without ROS (``insar_metrology.view.server``): a WebSocket client speaking the
SDK's subprotocol lists the advertised channels, subscribes, and decodes the frames, the scene and
the plots of an update with the values that went in; ``view.mcap`` writes the same channels.
"""

from __future__ import annotations

import base64
import json
import socket
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('foxglove')
pytest.importorskip('websockets')
pytest.importorskip('google.protobuf')

from fgws import SUBPROTOCOL, FoxgloveClient, protobuf_class  # noqa: E402

from insar_metrology.core.config import load_scenario  # noqa: E402
from insar_metrology.core.frames import dcm_from_rotvec  # noqa: E402
from insar_metrology.core.geometry import Geometry  # noqa: E402
from insar_metrology.view.config import ViewConfig  # noqa: E402
from insar_metrology.view.scene import CHANNELS, SCHEMAS, ViewModel, nis_message  # noqa: E402
from insar_metrology.view.server import SUBPROTOCOL as SERVER_SUBPROTOCOL  # noqa: E402
from insar_metrology.view.server import FoxgloveView, ViewError  # noqa: E402

PAPER_A = Path(__file__).resolve().parents[2] / 'config' / 'paper_a.yaml'
T_NS = 7_050_000_000


@pytest.fixture(scope='module')
def update():
    """One update of paper_a's view from hand-made values (a rotated covariance, a turned baseline)."""
    cfg = load_scenario(PAPER_A)
    geom = Geometry.from_config(cfg.geometry)
    R = dcm_from_rotvec(np.array([0.2, -0.1, 0.4]))
    cov = np.zeros((6, 6))
    cov[:3, :3] = R @ np.diag([1e-8, 4e-8, 2.5e-7]) @ R.T
    cov[3:, 3:] = np.eye(3) * 1e-11
    M_hat = dcm_from_rotvec(np.array([1e-5, -2e-5, 3e-5]))
    m_hat = geom.m + np.array([2e-4, -1e-4, 5e-5])
    f = cfg.camera.focal_length_m
    return ViewModel(cfg, ViewConfig(ellipsoid_k=1000.0)).update(
        (T_NS, m_hat, M_hat, cov), (T_NS, geom.m, geom.M), [np.array([1e-3, -f, 1e-3])] * 3, np.array([0.1, 60.0, 0.2]))


def _served(view: FoxgloveView) -> FoxgloveClient:
    client = FoxgloveClient(view.url)
    assert client.wait(lambda: len(client.channels) == len(CHANNELS), 10.0), client.channels
    client.subscribe(sorted(CHANNELS.values()))
    # the protocol has no acknowledgement: the server's channels have a sink once it took the subscription
    assert client.wait(lambda: view.watched() == set(CHANNELS), 10.0), view.watched()
    return client


def _pose_is(msg_pose, position, rotation) -> None:
    p, q = msg_pose.position, msg_pose.orientation
    assert (p.x, p.y, p.z) == tuple(position)
    assert (q.x, q.y, q.z, q.w) == tuple(rotation)


def test_a_client_sees_the_channels_and_decodes_an_update(update):
    with FoxgloveView(ViewConfig(port=0)) as view, _served(view) as client:
        assert view.port > 0 and client.subprotocol == SUBPROTOCOL == SERVER_SUBPROTOCOL
        assert 'time' in client.server_info['capabilities']
        topics = client.topics()
        assert set(topics) == set(CHANNELS.values())
        assert topics['/view/frames']['schemaName'] == 'foxglove.FrameTransforms'
        assert topics['/view/scene']['schemaName'] == 'foxglove.SceneUpdate'
        assert {topics[CHANNELS[k]]['encoding'] for k in ('frames', 'scene')} == {'protobuf'}
        for key in ('errors', 'nis', 'diagnostics'):
            assert topics[CHANNELS[key]]['encoding'] == 'json'
            assert topics[CHANNELS[key]]['schemaName'] == SCHEMAS[key]['title']
        view.publish(update)
        view.log_json('nis', nis_message(T_NS, 4.5, 9), T_NS)
        assert client.wait(lambda: len(client.received) >= 4 and client.times, 10.0), client.received

        frames = client.messages('/view/frames')
        assert len(frames) == 1 and frames[0].log_time_ns == T_NS
        got = {(t.parent_frame_id, t.child_frame_id): t for t in frames[0].message.transforms}
        assert set(got) == {(t.parent, t.child) for t in update.transforms}
        for t in update.transforms:
            g = got[(t.parent, t.child)]
            assert (g.translation.x, g.translation.y, g.translation.z) == t.translation   # float64 exact
            assert (g.rotation.x, g.rotation.y, g.rotation.z, g.rotation.w) == t.rotation
            assert g.timestamp.seconds * 10**9 + g.timestamp.nanos == T_NS

        scene = client.messages('/view/scene')[0].message
        entities = {e.id: e for e in scene.entities}
        assert list(entities) == [e.id for e in update.entities]
        cov = entities['covariance']
        sphere = next(p for p in update.entities[0].primitives if p.kind == 'sphere')
        assert cov.frame_id == 'ics' and len(cov.spheres) == 1
        _pose_is(cov.spheres[0].pose, sphere.position, sphere.rotation)
        s = cov.spheres[0].size
        assert (s.x, s.y, s.z) == sphere.size
        assert {kv.key: kv.value for kv in cov.metadata}['k'] == '1000'
        assert 'k = 1000' in cov.texts[0].text
        assert len(entities['camera/fov'].lines) == 2 and entities['estimate/markers'].frame_id == 'estimate/led'

        errors = client.messages('/view/errors')[0]
        assert errors.log_time_ns == T_NS and errors.message == update.errors     # JSON floats round-trip
        nis = client.messages('/view/nis')[0].message
        assert nis == nis_message(T_NS, 4.5, 9)
        assert client.times[-1] == T_NS                    # the server's time follows the stamps
        assert client.errors == []


def test_non_finite_values_are_sent_as_null():
    with FoxgloveView(ViewConfig(port=0)) as view, _served(view) as client:
        view.log_json('diagnostics', {'state': 'OK', 'values': {'age_estimate_s': float('inf'), 'n': 3}}, 5)
        assert client.wait(lambda: client.received, 10.0)
        assert client.messages('/view/diagnostics')[0].message == {'state': 'OK',
                                                                    'values': {'age_estimate_s': None, 'n': 3}}


def test_the_mcap_file_holds_what_is_shown(update, tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / 'view.mcap'
    with FoxgloveView(ViewConfig(port=0, mcap=str(path))) as view:
        assert view.watched() == set(CHANNELS)           # the file receives every channel
        view.publish(update)
        view.log_json('nis', nis_message(T_NS, 4.5, 9), T_NS)
    with open(path, 'rb') as f:
        records = [(ch.topic, sc, msg) for sc, ch, msg in make_reader(f).iter_messages()]
    assert sorted(topic for topic, *_ in records) == ['/view/errors', '/view/frames', '/view/nis', '/view/scene']
    frames_schema, frames = next((sc, msg) for topic, sc, msg in records if topic == '/view/frames')
    assert frames_schema.name == 'foxglove.FrameTransforms' and frames.log_time == T_NS
    decoded = protobuf_class(frames_schema.name, base64.b64encode(frames_schema.data).decode()).FromString(frames.data)
    assert [(t.parent_frame_id, t.child_frame_id) for t in decoded.transforms] == \
        [(t.parent, t.child) for t in update.transforms]
    errors = next(msg for topic, _, msg in records if topic == '/view/errors')
    assert json.loads(errors.data) == update.errors


def test_nothing_is_watched_before_a_client_subscribes():
    with FoxgloveView(ViewConfig(port=0)) as view:
        assert view.watched() == set()
        with FoxgloveClient(view.url) as client:
            assert client.wait(lambda: len(client.channels) == len(CHANNELS), 10.0)
            client.subscribe([CHANNELS['nis']])
            assert client.wait(lambda: view.watched() == {'nis'}, 10.0), view.watched()


def test_a_taken_port_is_an_error_that_names_it():
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(ViewError, match=f'cannot serve the Foxglove view on 127.0.0.1:{port}: .*in use'):
            FoxgloveView(ViewConfig(port=port))
