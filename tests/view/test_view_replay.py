"""
``replay --view``: the view of a replayed bag, without ROS (the session's recorded live run,
``tests/conftest.py``).  Every replayed estimate is drawn when unpaced; paced, the updates are
spaced by the view's rate in sim time and a client that connects while the replay waits sees them;
the command runs where ROS cannot be imported, and ``replay`` without ``--view`` where foxglove-sdk
cannot.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.ros          # the bag comes from a live graph run

pytest.importorskip('foxglove')
pytest.importorskip('websockets')

from fgws import FoxgloveClient, protobuf_class  # noqa: E402

from insar_metrology.offline.replay import load_recording, run_replay  # noqa: E402
from insar_metrology.view.config import ViewConfig  # noqa: E402
from insar_metrology.view.scene import CHANNELS  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SRC = ROOT / 'src'


def _mcap_messages(path: Path) -> dict[str, list]:
    """topic -> [(log_time, decoded)] of an MCAP file written by the view."""
    import base64

    from mcap.reader import make_reader

    out: dict[str, list] = {}
    with open(path, 'rb') as f:
        for schema, channel, msg in make_reader(f).iter_messages():
            if channel.message_encoding == 'json':
                value = json.loads(msg.data)
            else:
                value = protobuf_class(schema.name, base64.b64encode(schema.data).decode()).FromString(msg.data)
            out.setdefault(channel.topic, []).append((msg.log_time, value))
    return out


def test_unpaced_replay_draws_every_replayed_estimate(recorded_paper_a, tmp_path):
    live, bag = recorded_paper_a
    mcap = tmp_path / 'replay.mcap'
    out = run_replay(bag, view=ViewConfig(port=0, mcap=str(mcap)), view_speed=0.0, view_wait_s=0.0)
    assert out['reproduces_live'] and out['view']['updates'] == out['steps'] == len(live.estimates)
    got = _mcap_messages(mcap)
    frames = got[CHANNELS['frames']]
    assert [t for t, _ in frames] == sorted(live.estimates)
    for t, msg in frames:
        ocs = next(tr for tr in msg.transforms if tr.child_frame_id == 'estimate/ocs')
        truth = next(tr for tr in msg.transforms if tr.child_frame_id == 'truth/ocs')
        p = np.array([ocs.translation.x, ocs.translation.y, ocs.translation.z])
        assert np.abs(p - live.estimates[t][0]).max() <= 1e-9          # replay = live (to round-off)
        assert (truth.translation.x, truth.translation.y, truth.translation.z) == tuple(live.truth[t][0])
    errors = {t: m for t, m in got[CHANNELS['errors']]}
    assert set(errors) == set(live.estimates)
    t = max(errors)
    assert [errors[t]['position_error_mm'][a] for a in 'xyz'] == pytest.approx(
        (live.estimates[t][0] - live.truth[t][0]) * 1e3, abs=1e-6)
    nis = {t: (m['nis'], m['dof']) for t, m in got[CHANNELS['nis']]}
    assert nis.keys() == {t for t, (_, dof) in live.nis.items() if dof > 0}
    assert all(nis[t] == pytest.approx(live.nis[t], rel=1e-9) for t in nis)
    states = [m['state'] for _, m in got[CHANNELS['diagnostics']]]
    assert states and states[-1] == 'OK'                                 # the recorded estimator's


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def test_a_paced_replay_waits_for_a_client_and_spaces_its_updates(recorded_paper_a):
    live, bag = recorded_paper_a
    port, speed, rate = _free_port(), 25.0, 30.0
    result: dict = {}
    player = threading.Thread(target=lambda: result.update(run_replay(
        bag, view=ViewConfig(port=port, rate_hz=rate), view_speed=speed, view_wait_s=30.0)))
    player.start()
    client = None
    deadline = time.monotonic() + 30.0
    while client is None and time.monotonic() < deadline:
        try:
            client = FoxgloveClient(f'ws://127.0.0.1:{port}', timeout_s=2.0)
        except OSError:
            time.sleep(0.05)
    assert client is not None, 'the replay never served its view'
    with client:
        assert client.wait(lambda: len(client.channels) == len(CHANNELS), 10.0)
        client.subscribe(sorted(CHANNELS.values()))
        player.join(timeout=60.0)
        assert not player.is_alive()
        sent = result['view']
        assert client.wait(lambda: len(client.messages(CHANNELS['frames'])) == sent['updates'], 10.0)
        stamps = [r.log_time_ns for r in client.messages(CHANNELS['frames'])]
    # an update every speed / rate_hz of sim time: the first estimate at or after the previous + spacing
    spacing, expected, next_ns = int(speed / rate * 1e9), [], -1
    for t in sorted(live.estimates):
        if t >= next_ns:
            expected.append(t)
            next_ns = t + spacing
    assert stamps == expected                       # from the first estimate on: it waited for the client
    assert len(stamps) == sent['updates'] >= 20


_BLOCKER = '''
import sys
from importlib.abc import MetaPathFinder
BLOCKED = set(sys.argv.pop(1).split(','))
class _Block(MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.partition('.')[0] in BLOCKED or name.startswith('rosidl'):
            raise ImportError(name + ' is made unimportable by the test')
sys.meta_path.insert(0, _Block())
import runpy, atexit
atexit.register(lambda: sys.stderr.write('HELD ' + repr(sorted(m for m in sys.modules
                                                             if m.partition('.')[0] in BLOCKED)) + '\\n'))
runpy.run_module('insar_metrology.cli', run_name='__main__', alter_sys=True)
'''
_ROS = ('rclpy', 'geometry_msgs', 'std_msgs', 'diagnostic_msgs', 'builtin_interfaces', 'rosgraph_msgs',
        'rcl_interfaces')


def _cli(blocked: tuple[str, ...], *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, MPLBACKEND='Agg', PYTHONPATH=str(SRC))
    return subprocess.run([sys.executable, '-c', _BLOCKER, ','.join(blocked), *args], capture_output=True,
                          text=True, env=env, cwd=ROOT, timeout=300)


def test_replay_view_needs_no_ros(recorded_paper_a, tmp_path):
    _, bag = recorded_paper_a
    mcap = tmp_path / 'v.mcap'
    proc = _cli(_ROS, 'replay', str(bag), '--view-port', '0', '--view-mcap', str(mcap), '--view-speed', '0',
                '--view-wait', '0', '--json')
    assert proc.returncode == 0, proc.stderr
    assert 'HELD []' in proc.stderr
    out = json.loads(proc.stdout)
    assert out['view']['updates'] == out['steps'] and mcap.stat().st_size > 0
    assert len(load_recording(bag).truth) > 0


def test_replay_without_the_view_needs_no_foxglove(recorded_paper_a):
    _, bag = recorded_paper_a
    plain = _cli(('foxglove',), 'replay', str(bag), '--json')
    assert plain.returncode == 0, plain.stderr
    assert json.loads(plain.stdout)['reproduces_live'] and 'HELD []' in plain.stderr
    viewed = _cli(('foxglove',), 'replay', str(bag), '--view', '--view-wait', '0')
    assert viewed.returncode == 2
    assert "the live view needs foxglove-sdk: pip install 'insar_metrology[view]'" in viewed.stderr
    assert 'Traceback' not in viewed.stderr
