"""
The live view of a running graph: the ``visualizer`` node in the graph's executor, real DDS, and a
WebSocket client speaking the SDK's subprotocol (``fgws``) that lists the advertised channels,
subscribes, and decodes the frames, the scene and the plots.  Their contents are checked against
what the estimator published (``baseline``, ``diagnostics``: the run's monitor records them) and
the truth (``truth/outboard_pose``), at the same stamps; accelerated and in real time.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip('rclpy')
pytest.importorskip('foxglove')
pytest.importorskip('websockets')
pytest.importorskip('google.protobuf')

import scipy.stats  # noqa: E402
from fgws import FoxgloveClient  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from insar_metrology.core.frames import ARCSEC, dcm_from_quat  # noqa: E402
from insar_metrology.core.health import STATES  # noqa: E402
from insar_metrology.graph.launch import Graph, run_config, scenario_parameters  # noqa: E402
from insar_metrology.nodes.params import ParameterError  # noqa: E402
from insar_metrology.nodes.visualizer import VisualizerNode  # noqa: E402
from insar_metrology.view.config import ViewConfig  # noqa: E402
from insar_metrology.view.scene import CHANNELS, SCHEMAS  # noqa: E402

PAPER_A = Path(__file__).resolve().parents[2] / 'config' / 'paper_a.yaml'


def _run_with_view(cfg, view: ViewConfig) -> dict:
    """Run ``cfg``'s graph with its view (``Graph(view=...)``) and a subscribed client; what everyone saw."""
    with Graph(cfg, view=view) as graph:
        viz = graph.visualizer
        with FoxgloveClient(viz.view.url) as client:
            assert client.wait(lambda: len(client.channels) == len(CHANNELS), 10.0), client.channels
            advertised = client.topics()
            client.subscribe(sorted(CHANNELS.values()))
            assert client.wait(lambda: viz.view.watched() == set(CHANNELS), 10.0)
            # the run drains the visualizer too: the estimator's last diagnostics, the last estimate
            run = graph.run(timeout_s=120.0)
            sent = dict(viz.view.messages)
            assert client.wait(lambda: all(len(client.messages(CHANNELS[k])) == n for k, n in sent.items()), 10.0), \
                (sent, {k: len(client.messages(CHANNELS[k])) for k in sent})
            return {'run': run, 'advertised': advertised, 'sent': sent, 'unmatched': viz.unmatched,
                    'callback_errors': viz.callback_errors, 'k': viz.model.k, 'times': list(client.times),
                    'client_errors': list(client.errors),
                    **{key: client.messages(topic) for key, topic in CHANNELS.items()}}


@pytest.fixture(scope='module')
def accelerated():
    cfg = run_config(str(PAPER_A), duration=25.0)
    return _run_with_view(cfg, ViewConfig(port=0, rate_hz=200.0))


@pytest.fixture(scope='module')
def realtime():
    cfg = run_config(str(PAPER_A), duration=3.0, realtime=True, params={'simulation.settle_s': 1.0})
    return _run_with_view(cfg, ViewConfig(port=0))


def _transforms(frames_msg) -> dict:
    return {t.child_frame_id: t for t in frames_msg.transforms}


def _origin(t) -> np.ndarray:
    return np.array([t.translation.x, t.translation.y, t.translation.z])


def _dcm(t) -> np.ndarray:
    """dcm_parent_from_child of a decoded FrameTransform."""
    q = t.rotation
    return dcm_from_quat(np.array([q.x, q.y, q.z, q.w]))


def _compose(tfs: dict, child: str) -> tuple[np.ndarray, np.ndarray]:
    p, R = np.zeros(3), np.eye(3)
    while child in tfs:
        t = tfs[child]
        p, R = _dcm(t) @ p + _origin(t), _dcm(t) @ R
        child = t.parent_frame_id
    assert child == 'ics'
    return p, R


@pytest.mark.parametrize('mode', ['accelerated', 'realtime'])
def test_the_client_lists_the_channels(mode, request):
    seen = request.getfixturevalue(mode)
    adv = seen['advertised']
    assert set(adv) == set(CHANNELS.values())
    assert adv[CHANNELS['frames']]['schemaName'] == 'foxglove.FrameTransforms'
    assert adv[CHANNELS['scene']]['schemaName'] == 'foxglove.SceneUpdate'
    assert all(adv[CHANNELS[k]]['schemaName'] == SCHEMAS[k]['title'] for k in ('errors', 'nis', 'diagnostics'))
    run = seen['run']
    assert seen['client_errors'] == [] and seen['callback_errors'] == 0
    # every update has the truth of its stamp (a real-time estimate coasting past the truth would not)
    assert seen['unmatched'] == sum(f.log_time_ns not in run.truth for f in seen['frames']) == 0
    assert not run.interrupted and len(run.estimates) > 40
    assert len(seen['frames']) == len(seen['scene']) == seen['sent']['frames']
    # accelerated: a fraction of the estimates (view.rate_hz of wall time); real time: nearly all of them
    assert len(seen['frames']) >= (5 if mode == 'accelerated' else 0.5 * len(run.estimates))
    assert max(f.log_time_ns for f in seen['frames']) == max(run.estimates)       # the last estimate is shown
    assert seen['times'][-1] == max(run.estimates)


@pytest.mark.parametrize('mode', ['accelerated', 'realtime'])
def test_the_frames_are_the_published_estimate_and_the_truth(mode, request):
    seen = request.getfixturevalue(mode)
    run = seen['run']
    for f in seen['frames']:
        t = f.log_time_ns
        tfs = _transforms(f.message)
        m_hat, M_hat, _ = run.estimates[t]
        m, M = run.truth[t]
        ocs = tfs['estimate/ocs']
        assert tuple(_origin(ocs)) == tuple(m_hat)                      # float64, bit for bit
        assert np.allclose(_dcm(ocs), M_hat.T, atol=1e-14)
        assert tuple(_origin(tfs['truth/ocs'])) == tuple(m)
        assert np.allclose(_dcm(tfs['truth/ocs']), M.T, atol=1e-14)
        for tree, (mm, MM) in (('estimate', (m_hat, M_hat)), ('truth', (m, M))):
            p, R = _compose(tfs, f'{tree}/ocs_chain')                   # ics -> att -> led -> ocs (eqs 1-2)
            assert np.allclose(p, mm, atol=1e-9) and np.allclose(R, MM.T, atol=1e-12)
        assert all(tr.timestamp.seconds * 10**9 + tr.timestamp.nanos == t for tr in f.message.transforms)


@pytest.mark.parametrize('mode', ['accelerated', 'realtime'])
def test_the_scene_draws_the_published_covariance(mode, request):
    seen = request.getfixturevalue(mode)
    run, k = seen['run'], seen['k']
    for s in seen['scene']:
        entities = {e.id: e for e in s.message.entities}
        m_hat, _, C = run.estimates[s.log_time_ns]
        cov = entities['covariance']
        assert cov.frame_id == 'ics' and {kv.key: kv.value for kv in cov.metadata}['k'] == f'{k:g}'
        sphere = cov.spheres[0]
        p, q, size = sphere.pose.position, sphere.pose.orientation, sphere.size
        assert (p.x, p.y, p.z) == tuple(m_hat)
        V = dcm_from_quat(np.array([q.x, q.y, q.z, q.w]))
        semi = np.array([size.x, size.y, size.z]) / (2.0 * k)         # sigma along the sphere's axes
        assert np.allclose(V @ np.diag(semi ** 2) @ V.T, C[:3, :3], rtol=1e-9, atol=1e-20)
        assert {'estimate/markers', 'truth/markers', 'camera/fov', 'camera/lines_of_sight', 'laser/vector',
                'mast'} <= set(entities)


@pytest.mark.parametrize('mode', ['accelerated', 'realtime'])
def test_the_error_plots_are_the_estimate_against_the_truth(mode, request):
    seen = request.getfixturevalue(mode)
    run = seen['run']
    assert len(seen['errors']) == len(seen['frames'])
    for r in seen['errors']:
        msg, t = r.message, r.log_time_ns
        m_hat, M_hat, C = run.estimates[t]
        m, M = run.truth[t]
        assert msg['stamp_ns'] == t
        assert [msg['position_error_mm'][a] for a in 'xyz'] == pytest.approx((m_hat - m) * 1e3, abs=1e-12)
        assert [msg['position_3sigma_mm'][a] for a in 'xyz'] == pytest.approx(3e3 * np.sqrt(np.diag(C)[:3]), rel=1e-12)
        assert msg['length_error_mm'] == pytest.approx((np.linalg.norm(m_hat) - np.linalg.norm(m)) * 1e3, abs=1e-9)
        # mu_hat - mu in OCS axes (M_hat M^T = R(mu_hat - mu)), by scipy: rotvec of the active rotation
        mu = Rotation.from_matrix((M_hat @ M.T).T).as_rotvec()
        assert [msg['pointing_error_arcsec'][a] for a in 'xyz'] == pytest.approx(mu / ARCSEC, abs=1e-6)
        sigma_mu = np.sqrt(np.diag(M_hat @ C[3:, 3:] @ M_hat.T))
        assert [msg['pointing_3sigma_arcsec'][a] for a in 'xyz'] == pytest.approx(3 * sigma_mu / ARCSEC, rel=1e-9)


@pytest.mark.parametrize('mode', ['accelerated', 'realtime'])
def test_the_nis_plot_is_every_fused_set(mode, request):
    seen = request.getfixturevalue(mode)
    run = seen['run']
    got = {r.message['stamp_ns']: r.message for r in seen['nis']}
    assert len(got) == len(seen['nis'])                                 # one message per set
    assert set(got) == {t for t, (_, dof) in run.nis.items() if dof > 0}
    for t, msg in got.items():
        assert (msg['nis'], msg['dof']) == run.nis[t]                   # the estimator's own values, exactly
        lo, hi = scipy.stats.chi2.ppf([0.025, 0.975], msg['dof'])
        assert (msg['band_low'], msg['band_high']) == pytest.approx((lo, hi), rel=1e-12)
        assert msg['in_band'] == (lo <= msg['nis'] <= hi)


@pytest.mark.parametrize('mode', ['accelerated', 'realtime'])
def test_the_diagnostics_plot_follows_the_estimator(mode, request):
    seen = request.getfixturevalue(mode)
    last = seen['diagnostics'][-1].message
    final = seen['run'].diagnostics                          # the monitor's copy of the last message
    assert last['state'] == final['state'] and last['state_code'] == STATES.index(final['state'])
    assert final['state'] in ('OK', 'DEGRADED')     # DEGRADED: a real-time sensor late on a loaded machine
    assert last['values']['published'] == int(final['published'])
    assert last['values']['updates_laser'] == int(final['updates_laser'])


def test_a_bad_view_parameter_stops_the_node_naming_it(ros_ctx):
    cfg = run_config(str(PAPER_A))
    bad = scenario_parameters(cfg) + [Parameter('view.port', Parameter.Type.INTEGER, 70000)]
    with pytest.raises(ParameterError, match='view.port: value 70000 is out of range'):
        VisualizerNode(context=ros_ctx, parameter_overrides=bad)
    wrong = scenario_parameters(cfg) + [Parameter('view.rate_hz', Parameter.Type.STRING, 'fast')]
    with pytest.raises(ParameterError, match='view.rate_hz'):
        VisualizerNode(context=ros_ctx, parameter_overrides=wrong)


@pytest.fixture
def ros_ctx():
    context = rclpy.Context()
    rclpy.init(context=context, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)


def test_run_graph_with_a_view_shows_the_last_estimate_and_every_nis(tmp_path):
    """``run --view`` wiring: the graph drains the visualizer (the estimator's last diagnostics, the
    last estimate) before it reports; the MCAP file of ``--view-mcap`` holds what was shown."""
    from mcap.reader import make_reader

    from insar_metrology.graph.launch import run_graph

    mcap = tmp_path / 'run.mcap'
    run = run_graph(str(PAPER_A), duration=25.0, view=ViewConfig(port=0, mcap=str(mcap)), timeout_s=120.0)
    with open(mcap, 'rb') as f:
        times: dict[str, list[int]] = {}
        for _, channel, msg in make_reader(f).iter_messages():
            times.setdefault(channel.topic, []).append(msg.log_time)
    assert max(times[CHANNELS['frames']]) == max(run.estimates)
    assert sorted(times[CHANNELS['nis']]) == sorted(t for t, (_, dof) in run.nis.items() if dof > 0)
    assert len(times[CHANNELS['frames']]) == len(times[CHANNELS['errors']]) >= 1


def test_bench_graph_view_reports_the_cost(capfd):      # fd capture: faulthandler needs a fileno
    import argparse
    import json

    from insar_metrology.bench.graph import add_bench_graph

    p = argparse.ArgumentParser()
    add_bench_graph(p.add_subparsers(dest='command', required=True))
    args = p.parse_args(['graph', '--view', '--duration', '3', '--view-repeats', '1', '--json'])
    assert args.func(args) == 0
    v = json.loads(capfd.readouterr().out)['view']
    assert v['repeats'] == 1 and len(v['rtf_with']) == len(v['rtf_without']) == 1
    assert v['cost'] == pytest.approx(1.0 - max(v['rtf_with']) / max(v['rtf_without']), rel=1e-12)
    assert v['cost_median'] == pytest.approx(1.0 - v['rtf_with_median'] / v['rtf_without_median'], rel=1e-12)
    assert v['cost_goal_met'] == (v['cost'] <= 0.10)
    assert v['updates'][0] >= 1 and v['nis_messages'][0] == 60 and 0.0 < v['busy_fraction'] < 1.0


def test_the_node_without_foxglove_stops_with_the_message(tmp_path):
    """The ``view`` extra missing: ``visualizer`` exits 2 naming it, no traceback; a taken port likewise."""
    import os
    import subprocess
    import sys

    code = ('import sys\nfrom importlib.abc import MetaPathFinder\n'
            'class B(MetaPathFinder):\n'
            '    def find_spec(self, name, path=None, target=None):\n'
            '        if name.partition(".")[0] == "foxglove":\n'
            '            raise ImportError(name + " is made unimportable by the test")\n'
            'sys.meta_path.insert(0, B())\n'
            'from insar_metrology.nodes.visualizer import main\n'
            f'raise SystemExit(main(["visualizer", "--ros-args", "--params-file", {str(PAPER_A)!r}]))\n')
    env = dict(os.environ, PYTHONPATH=str(PAPER_A.parents[1] / 'src'))
    proc = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "visualizer: error: the live view needs foxglove-sdk: pip install 'insar_metrology[view]'" in proc.stderr
    assert 'Traceback' not in proc.stderr
    import socket
    with socket.socket() as taken:
        taken.bind(('127.0.0.1', 0))
        taken.listen()
        port = taken.getsockname()[1]
        code = ('from insar_metrology.nodes.visualizer import main\n'
                f'raise SystemExit(main(["visualizer", "--ros-args", "--params-file", {str(PAPER_A)!r}, '
                f'"-p", "view.port:={port}"]))\n')
        proc = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert f'visualizer: error: cannot serve the Foxglove view on 127.0.0.1:{port}: ' in proc.stderr
    assert 'view.port' in proc.stderr and 'Traceback' not in proc.stderr
