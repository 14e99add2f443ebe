"""
``colcon build`` of the package (issue #17, item 2), as in a ROS 2 workspace: colcon from PyPI
(``pip install '.[colcon]'``, which ``scripts/test`` installs), run from the project venv.

- The plain build puts the ``ros2 run`` layout in the colcon prefix (the ament index, ``share/``,
  ``lib/insar_metrology/<node>``) and leaves no ``build/``, ``install/`` or ``log/`` in the repo.
- A node started from that install, in the environment of its ``setup.bash`` (the workspace
  overlaid on the venv, which is the underlay that holds rclpy), publishes; the test subscribes.
- ``--symlink-install`` links the install to the sources with the pinned setuptools (< 80).  With
  setuptools >= 80 ``setup.py develop --editable`` is gone and colcon falls back to a plain copy,
  saying so only at INFO level in its log: the pitfall the pin avoids (tested below).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip('rclpy')
pytest.importorskip('colcon_core', reason="colcon is in the 'colcon' extra: pip install '.[colcon]'")

from geometry_msgs.msg import PoseStamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402

from insar_metrology.nodes.common import TOPICS, reliable_qos  # noqa: E402

PACKAGE = 'insar_metrology'
REPO = Path(__file__).resolve().parents[2]
VENV_BIN = Path(sys.executable).parent            # the project venv (`colcon` is installed there)
SITE = f'lib/python{sys.version_info.major}.{sys.version_info.minor}/site-packages'
FALLBACK = "No '--editable' capability in setuptools, falling back to full install"
# what a colcon build in the repo would leave there (the build must use other directories)
LEFTOVERS = ('build', 'install', 'log', f'src/{PACKAGE}.egg-info', f'{PACKAGE}.egg-info')


def _env(**extra: str) -> dict:
    """A user's shell with the venv activated: the test's domain and discovery range, the venv's
    ament prefix (rclpy's underlay), no PYTHONPATH, no colcon defaults from the home directory."""
    env = {k: v for k, v in os.environ.items() if k not in ('PYTHONPATH', 'COLCON_PREFIX_PATH')}
    env['PATH'] = f'{VENV_BIN}{os.pathsep}{env.get("PATH", "")}'
    return {**env, **extra}


def colcon_build(ws: Path, *options: str, **env: str) -> subprocess.CompletedProcess:
    """``colcon build`` of the repository into ``ws/{build,install,log}``; fails the test on error."""
    leftovers = {p for p in LEFTOVERS if (REPO / p).exists()}
    cmd = [str(VENV_BIN / 'colcon'), '--log-base', str(ws / 'log'), 'build', '--base-paths', str(REPO),
           '--build-base', str(ws / 'build'), '--install-base', str(ws / 'install'),
           '--event-handlers', 'console_direct+', *options]
    done = subprocess.run(cmd, cwd=ws, env=_env(COLCON_HOME=str(ws / 'colcon_home'), **env),
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f'$ {" ".join(cmd)}\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}'
    assert 'Finished <<< insar_metrology' in done.stdout, done.stdout[-3000:]
    new = {p for p in LEFTOVERS if (REPO / p).exists()} - leftovers
    assert not new, f'the colcon build left {sorted(new)} in the repository'
    return done


def sourced(ws: Path, script: str) -> list[str]:
    """``bash -c`` running ``script`` after ``source <ws>/install/setup.bash`` (arguments: $1...)."""
    return ['bash', '-c', f'source "{ws}/install/setup.bash" && {script}', 'sourced']


def colcon_log(ws: Path) -> str:
    logs = sorted((ws / 'log').glob('build_*/logger_all.log'))
    return '\n'.join(p.read_text(errors='replace') for p in logs)


@pytest.fixture(scope='module')
def colcon_ws(tmp_path_factory) -> Path:
    """One plain ``colcon build`` for the module's tests: the workspace directory."""
    ws = tmp_path_factory.mktemp('colcon_ws')
    colcon_build(ws)
    return ws


# ------------------------------------------------------------------------ the prefix
def test_colcon_install_has_the_ros2_run_layout(colcon_ws, ros):
    prefix = colcon_ws / 'install' / PACKAGE
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / PACKAGE).is_file()
    share = prefix / 'share' / PACKAGE
    assert (share / 'package.xml').read_bytes() == (REPO / 'package.xml').read_bytes()
    configs = sorted(p.name for p in (REPO / 'config').glob('*.yaml'))
    assert sorted(p.name for p in (share / 'config').glob('*.yaml')) == configs
    for name in configs:
        assert (share / 'config' / name).read_bytes() == (REPO / 'config' / name).read_bytes()
    contract = 'msgs_spec/topics.yaml'
    assert (share / contract).read_bytes() == (REPO / contract).read_bytes()
    lib = prefix / 'lib' / PACKAGE
    found = sorted(p.name for p in lib.iterdir() if p.is_file() and os.access(p, os.X_OK))
    assert found == sorted(ros.node_names)
    assert (prefix / SITE / PACKAGE / 'core' / 'configtools.py').is_file()
    # the hooks that setup.bash runs: the prefix joins AMENT_PREFIX_PATH, its site-packages PYTHONPATH
    dsv = (share / 'package.dsv').read_text()
    hooks = '\n'.join((prefix / line.split(';')[1]).read_text() for line in dsv.splitlines()
                      if line.startswith('source;') and line.endswith('.dsv'))
    assert 'prepend-non-duplicate;AMENT_PREFIX_PATH;' in hooks
    assert f'prepend-non-duplicate;PYTHONPATH;{SITE}' in hooks


def test_sourced_workspace_overlays_the_venv(colcon_ws):
    """After ``source install/setup.bash`` Python and the ament index find the colcon install first."""
    prefix = colcon_ws / 'install' / PACKAGE
    probe = ('python3 -c "import insar_metrology, ament_index_python.packages as a; '
             "print(insar_metrology.__file__); print(a.get_package_prefix('insar_metrology'))\"")
    done = subprocess.run(sourced(colcon_ws, probe), env=_env(), capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    module, found_prefix = done.stdout.split()
    assert Path(module) == prefix / SITE / PACKAGE / '__init__.py'
    assert Path(found_prefix) == prefix


# ------------------------------------------------------------------------ a node from the install
def _pid_environ(pid: int) -> dict[str, str]:
    raw = Path(f'/proc/{pid}/environ').read_bytes()
    return dict(item.split('=', 1) for item in raw.decode(errors='replace').split('\0') if '=' in item)


def test_node_from_colcon_install_publishes(colcon_ws, ros, procs):
    """``mast_dynamics`` run as ``ros2 run`` runs it (``<prefix>/lib/insar_metrology/<node>``, with
    the installed parameters file) publishes the truth pose at 20 Hz (real time); the test's
    subscriber receives it; SIGINT ends it with exit code 0."""
    prefix = colcon_ws / 'install' / PACKAGE
    launcher = prefix / 'lib' / PACKAGE / 'mast_dynamics'
    params = prefix / 'share' / PACKAGE / 'config' / 'paper_a.yaml'
    p = procs(sourced(colcon_ws, 'exec "$@"') + [launcher, '--ros-args', '--params-file', params,
                                                 '-p', 'graph.clock:=realtime',
                                                 '-p', 'simulation.duration_s:=60.0'],
              'mast_colcon', PYTHONPATH='', PATH=_env()['PATH'])
    ctx = ros.init_context()
    node = Node('colcon_probe', context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    got: list[PoseStamped] = []
    node.create_subscription(PoseStamped, '/' + TOPICS['truth_pose'], got.append, reliable_qos(1000))
    try:
        ok = ros.spin_until(executor, lambda: len(got) >= 20 or p.popen.poll() is not None, 60.0)
        assert ok and len(got) >= 20, f'{len(got)} poses received\n{p.report()}'
        assert p.popen.poll() is None, p.report()
        stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in got]
        assert all(b > a for a, b in zip(stamps, stamps[1:]))
        assert {m.header.frame_id for m in got} == {'ics'}
        # the process that publishes is the colcon install's: its environment is setup.bash's
        env = _pid_environ(p.popen.pid)
        assert env['PYTHONPATH'].split(os.pathsep)[0] == str(prefix / SITE), env['PYTHONPATH']
        assert env['AMENT_PREFIX_PATH'].split(os.pathsep)[0] == str(prefix), env['AMENT_PREFIX_PATH']
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    rc, _ = p.stop(timeout_s=15.0)
    assert rc == 0, p.report()
    assert 'Traceback' not in p.stderr, p.report()


# ------------------------------------------------------------------------ --symlink-install
def test_symlink_install_links_the_sources(tmp_path):
    """With the pinned setuptools (< 80, the 'colcon' extra) ``--symlink-install`` links: the
    installed package, data files and launchers resolve into the repository."""
    import setuptools
    from packaging.version import Version

    assert Version(setuptools.__version__) < Version('80'), \
        f"setuptools {setuptools.__version__}: the 'colcon' extra pins < 80 (pip install '.[colcon]')"
    done = colcon_build(tmp_path, '--symlink-install')
    assert FALLBACK not in colcon_log(tmp_path)
    assert 'symbolically linking' in done.stdout
    prefix = tmp_path / 'install' / PACKAGE
    for installed, source in [
            (prefix / 'share' / PACKAGE / 'config' / 'paper_a.yaml', REPO / 'config' / 'paper_a.yaml'),
            (prefix / 'share' / PACKAGE / 'package.xml', REPO / 'package.xml'),
            (prefix / 'lib' / PACKAGE / 'mast_dynamics', REPO / 'scripts' / 'ros2_entry' / 'mast_dynamics')]:
        assert installed.is_symlink() and installed.resolve() == source.resolve(), installed
    probe = 'python3 -c "import insar_metrology; print(insar_metrology.__file__)"'
    out = subprocess.run(sourced(tmp_path, probe), env=_env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert Path(out.stdout.strip()).resolve() == (REPO / 'src' / PACKAGE / '__init__.py').resolve()


def test_symlink_install_with_setuptools_80_silently_copies(tmp_path):
    """The pitfall: with setuptools >= 80 first on the path, the same command succeeds but copies
    (an edit of the sources is not seen until the next build); colcon says so only in its log."""
    target = tmp_path / 'setuptools80'
    pip = subprocess.run([sys.executable, '-m', 'pip', 'install', '--quiet', '--disable-pip-version-check',
                          '--no-deps', '--target', str(target), 'setuptools>=80,<90'],
                         capture_output=True, text=True, timeout=300)
    if pip.returncode != 0:
        pytest.skip(f'setuptools >= 80 not available from the package index: {pip.stderr[-500:]}')
    ws = tmp_path / 'ws'
    ws.mkdir()
    colcon_build(ws, '--symlink-install', PYTHONPATH=str(target))
    assert FALLBACK in colcon_log(ws)
    prefix = ws / 'install' / PACKAGE
    package_dir = prefix / SITE / PACKAGE
    assert package_dir.is_dir() and not package_dir.is_symlink()
    module = package_dir / 'core' / 'configtools.py'
    assert module.is_file() and not module.is_symlink()
    for installed in (prefix / 'share' / PACKAGE / 'config' / 'paper_a.yaml',
                      prefix / 'lib' / PACKAGE / 'mast_dynamics'):
        assert installed.is_file() and not installed.is_symlink(), installed
