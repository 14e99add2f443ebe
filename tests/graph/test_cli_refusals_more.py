"""
More refusals of the commands that start the graph, before anything runs: ``ROS_SECURITY_ENABLE=true``
(one line, exit 3, as every node refuses: this Fast DDS has no DDS-Security) and a ``--view-mcap``
file that cannot be written (its directory missing, or the path a directory: one line naming
``--view-mcap``, exit 2).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import insar_metrology
from insar_metrology.cli import main

ROOT = Path(__file__).resolve().parents[2]
SRC = Path(insar_metrology.__file__).resolve().parents[1]      # the package under test, for the child
PAPER_A, SRTM = ROOT / 'config' / 'paper_a.yaml', ROOT / 'config' / 'srtm.yaml'


def _security_message() -> str:
    from insar_metrology.nodes.common import SecurityError, check_security

    with pytest.raises(SecurityError) as err:
        check_security({'ROS_SECURITY_ENABLE': 'true'})
    return f'insar-metrology: error: {err.value}'


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and 'Traceback' not in err, err
    return lines[0]


def test_run_refuses_security_it_cannot_enforce_before_any_node(tmp_path):
    """A process of its own, as the README runs it: exit 3, the one line, and no bag directory
    (the recorder, the first thing the graph creates, never ran)."""
    bag = tmp_path / 'bag'
    env = dict(os.environ, PYTHONPATH=str(SRC), ROS_SECURITY_ENABLE='true')
    proc = subprocess.run([sys.executable, '-m', 'insar_metrology.cli', 'run', '--config', str(PAPER_A),
                           '--duration', '5', '--bag', str(bag)],
                          capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 3, proc.stderr[-2000:]
    assert _one_line(proc.stderr) == _security_message()
    assert 'Refusing to start unsecured' in proc.stderr and proc.stdout == ''
    assert not bag.exists()


@pytest.mark.parametrize('argv', [
    ('run', '--config', str(PAPER_A), '--duration', '5'),
    ('run', '--config', str(ROOT / 'config' / 'dual_side_live.yaml'), '--duration', '5'),
    ('bench', 'graph', '--duration', '2'),
])
def test_graph_commands_refuse_security_in_process(monkeypatch, capsys, argv):
    monkeypatch.setenv('ROS_SECURITY_ENABLE', 'true')
    assert main(list(argv)) == 3
    out, err = capsys.readouterr()
    assert out == '' and _one_line(err) == _security_message()


@pytest.fixture
def no_graph(monkeypatch):
    """``run``'s graph replaced by a failure: a refusal must come before it."""
    import insar_metrology.graph.cli as graph_cli

    def refused_too_late(*args, **kwargs):
        raise AssertionError('the graph was started before the refusal')

    monkeypatch.setattr(graph_cli, 'run_graph', refused_too_late)


def test_run_refuses_a_view_mcap_in_a_missing_directory_before_it_runs(capsys, tmp_path, no_graph):
    target = tmp_path / 'out' / 'srtm_view.mcap'
    assert main(['run', '--config', str(SRTM), '--view-port', '8766', '--view-mcap', str(target)]) == 2
    out, err = capsys.readouterr()
    assert out == '' and _one_line(err) == (
        f'insar-metrology: error: --view-mcap {target}: {target.parent} is not an existing directory; '
        'nothing was run')
    assert not target.parent.exists()


def test_run_refuses_a_view_mcap_that_is_a_directory_or_under_a_file(capsys, tmp_path, no_graph):
    (tmp_path / 'file').write_text('mine\n', encoding='utf-8')
    for target, why in ((tmp_path, 'is a directory (the view is written to a file)'),
                        (tmp_path / 'file' / 'v.mcap', f'{tmp_path / "file"} is not an existing directory')):
        assert main(['run', '--config', str(PAPER_A), '--view-mcap', str(target)]) == 2
        out, err = capsys.readouterr()
        assert out == '' and _one_line(err) == f'insar-metrology: error: --view-mcap {target}: {why}; nothing was run'
    assert (tmp_path / 'file').read_text(encoding='utf-8') == 'mine\n'


def test_replay_refuses_a_view_mcap_in_a_missing_directory(capsys, tmp_path):
    target = tmp_path / 'out' / 'v.mcap'
    assert main(['replay', str(tmp_path / 'no_bag'), '--view-mcap', str(target)]) == 2
    out, err = capsys.readouterr()
    assert out == '' and _one_line(err) == (
        f'insar-metrology replay: error: --view-mcap {target}: {target.parent} is not an existing directory; '
        'nothing was run')
