"""
``replay`` and ``analyze`` without ROS (issue #13, item 5): the commands run in a Python where
rclpy and the ROS message packages cannot be imported, on the bag of the session's live run
(``tests/conftest.py``; recording it needs ROS, reading it must not), and print the metrics the
in-process tools and the live graph computed.

The blocker is a ``sys.meta_path`` finder installed before anything else runs (a ``-c`` prelude):
every import of a blocked package raises ImportError and is logged on stderr, so even an import
that some code caught and survived shows up; at exit the child lists the ROS modules it holds (none).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros          # the bag comes from a live graph run

ROOT = Path(__file__).resolve().parents[2]
SRC = ROOT / 'src'
TOL = 1e-9
BLOCKED = ('rclpy', 'rosidl_runtime_py', 'geometry_msgs', 'std_msgs', 'diagnostic_msgs',
           'builtin_interfaces', 'rosgraph_msgs', 'rcl_interfaces')
MARK = 'NO-ROS:'

PRELUDE = f'''
import atexit, sys
from importlib.abc import MetaPathFinder

BLOCKED = {BLOCKED!r}


def _is_ros(name):
    top = name.partition('.')[0]
    return top in BLOCKED or top.startswith('rosidl')


class _NoRos(MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if _is_ros(name):
            sys.stderr.write('{MARK} blocked import of ' + name + '\\n')
            raise ImportError('{MARK} ' + name + ' is made unimportable by the test')
        return None


assert not [m for m in sys.modules if _is_ros(m)], 'ROS imported before the blocker'
sys.meta_path.insert(0, _NoRos())


@atexit.register
def _report():
    pkg = sys.modules.get('insar_metrology')
    sys.stderr.write('{MARK} exit ros_modules=' + repr(sorted(m for m in sys.modules if _is_ros(m)))
                     + ' package=' + str(getattr(pkg, '__file__', None)) + '\\n')
'''
CLI = "import runpy\nrunpy.run_module('insar_metrology.cli', run_name='__main__', alter_sys=True)\n"


def _python(body: str, *args: str, block: bool = True, cwd: Path | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, MPLBACKEND='Agg',
               PYTHONPATH=os.pathsep.join(p for p in (str(SRC), os.environ.get('PYTHONPATH', '')) if p))
    code = (PRELUDE if block else '') + body
    return subprocess.run([sys.executable, '-c', code, *args], capture_output=True, text=True, env=env,
                          cwd=cwd or ROOT, timeout=600)


def _assert_ran_without_ros(proc: subprocess.CompletedProcess) -> None:
    """Exit code 0, no blocked import attempted, no ROS module held, this tree's package."""
    assert proc.returncode == 0, proc.stderr
    marks = [line for line in proc.stderr.splitlines() if line.startswith(MARK)]
    assert marks == [f'{MARK} exit ros_modules=[] package={SRC / "insar_metrology" / "__init__.py"}'], \
        proc.stderr


def _assert_close(want, got, where: str = '') -> None:
    """Equal structures; floats to TOL (relative and absolute), nan where nan."""
    if isinstance(want, float) or isinstance(got, float):
        if isinstance(want, float) and math.isnan(want):
            assert isinstance(got, float) and math.isnan(got), where
        else:
            assert got == pytest.approx(want, rel=TOL, abs=TOL), where
    elif isinstance(want, dict):
        assert isinstance(got, dict) and set(got) == set(want), where
        for k in want:
            _assert_close(want[k], got[k], f'{where}.{k}')
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), where
        for i, (a, b) in enumerate(zip(want, got)):
            _assert_close(a, b, f'{where}[{i}]')
    else:
        assert got == want, where


def _as_json(m: dict) -> dict:
    """What ``--json`` prints of an in-process result (tuples as lists, numpy floats as floats)."""
    return json.loads(json.dumps(m))


@pytest.fixture(scope='module')
def recorded(recorded_paper_a):
    """The session's live recorded run (tests/conftest.py): ``(GraphRun, bag path)``."""
    return recorded_paper_a


# ---------------------------------------------------------------------------- the blocker
def test_the_blocker_blocks_and_only_ros():
    """Negative control: in the child, rclpy and the message packages fail to import (ImportError);
    rosbags and numpy import; without the prelude the same interpreter imports rclpy."""
    names = ('rclpy', 'rclpy.serialization', 'geometry_msgs.msg', 'std_msgs.msg', 'diagnostic_msgs.msg',
             'builtin_interfaces.msg', 'rosidl_runtime_py', 'rosbags.typesys', 'numpy')
    body = ('import importlib, json\nout = {}\n'
            f'for name in {names!r}:\n'
            '    try:\n        importlib.import_module(name)\n        out[name] = "imported"\n'
            '    except ImportError as err:\n        out[name] = type(err).__name__ + ": " + str(err)\n'
            'print(json.dumps(out))\n')
    blocked = _python(body)
    assert blocked.returncode == 0, blocked.stderr
    got = json.loads(blocked.stdout)
    for name in names[:7]:
        assert got[name] == f'ImportError: {MARK} {name.partition(".")[0]} is made unimportable by the test', name
        assert f'{MARK} blocked import of {name.partition(".")[0]}' in blocked.stderr
    assert got['rosbags.typesys'] == got['numpy'] == 'imported'

    direct = _python('import rclpy\n')
    assert direct.returncode != 0
    assert 'ImportError: NO-ROS: rclpy is made unimportable by the test' in direct.stderr

    control = _python('import rclpy, rclpy.serialization, geometry_msgs.msg, diagnostic_msgs.msg\n'
                      'print("ok")\n', block=False)
    assert control.returncode == 0 and control.stdout == 'ok\n', control.stderr


def test_the_offline_tools_import_without_ros():
    """Every module of offline/, and the CLI with all its sub-commands, import with ROS blocked."""
    body = ('import importlib, pkgutil, sys\n'
            'import insar_metrology.offline.replay\n'
            'import insar_metrology.offline as off\n'
            'for info in pkgutil.walk_packages(off.__path__, off.__name__ + "."):\n'
            '    importlib.import_module(info.name)\n'
            'from insar_metrology.cli import build_parser\n'
            'build_parser()\n'
            'print("\\n".join(sorted(m for m in sys.modules if m.startswith("insar_metrology."))))\n')
    proc = _python(body)
    _assert_ran_without_ros(proc)
    mods = set(proc.stdout.split())
    assert {'insar_metrology.offline.replay', 'insar_metrology.offline.analysis',
            'insar_metrology.offline.studies', 'insar_metrology.cli'} <= mods
    assert 'insar_metrology.nodes.convert' not in mods


# ---------------------------------------------------------------------------- the commands
def test_replay_runs_without_ros(recorded):
    from insar_metrology.metrics import graph_metrics
    from insar_metrology.offline.replay import run_replay

    run, bag = recorded
    proc = _python(CLI, 'replay', str(bag), '--json')
    _assert_ran_without_ros(proc)
    got = json.loads(proc.stdout)
    _assert_close(_as_json(run_replay(bag)), got)                   # = the in-process replay
    assert got['reproduces_live'] is True and got['tuned'] is False
    assert got['vs_recorded']['common'] == 500 and got['vs_recorded']['max_position_m'] <= TOL
    assert got['vs_recorded']['max_covariance_rel'] <= TOL
    assert got['rejected'] == {'camera': 0, 'laser': 0} and got['fused'] >= 500
    live = _as_json(graph_metrics(run))                               # = the live graph's metrics
    assert 'length_rmse_mm' in live and 'nis_fraction_in_band' in live
    _assert_close(live, {k: got[k] for k in live})

    text = _python(CLI, 'replay', str(bag))                           # the plain command
    _assert_ran_without_ros(text)
    assert 'reproduces the live estimates to 1e-9: yes' in text.stdout
    assert f"length RMSE        {got['length_rmse_mm']:.4f} mm" in text.stdout


def test_analyze_runs_without_ros(recorded, tmp_path):
    from insar_metrology.metrics import graph_metrics
    from insar_metrology.offline.analysis import PLOT_FILES, REPORT_FILE, analyze_bag

    run, bag = recorded
    out = tmp_path / 'analysis'
    proc = _python(CLI, 'analyze', str(bag), '--out', str(out), '--json')
    _assert_ran_without_ros(proc)
    got = json.loads(proc.stdout)
    want = _as_json(analyze_bag(bag, plots=False))                    # = the in-process analysis
    assert set(got) == set(want) | {'plots', 'report'}
    _assert_close(want, {k: got[k] for k in want})
    assert got['nis_source'] == 'recomputed by replay' and got['steps'] == 500
    _assert_close(_as_json(graph_metrics(run)), {k: got[k] for k in graph_metrics(run)})  # = live
    # the figures and the report, written by the child
    assert got['plots'] == [str(out / name) for name in PLOT_FILES]
    for name in PLOT_FILES:
        data = (out / name).read_bytes()
        assert data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) > 5000, name
    assert got['report'] == str(out / REPORT_FILE)
    page = (out / REPORT_FILE).read_text(encoding='utf-8')
    assert page.startswith('<!DOCTYPE html>') and all(f'src="{n}"' in page for n in PLOT_FILES)
    assert f"<th>length_rmse_mm</th><td>{got['length_rmse_mm']:.6g}</td>" in page
