"""
The installed package as ROS 2 tools see it, and the processes' lifecycle.

- ``ros2 run insar_metrology <node>``: there is no ros2 CLI here, so the test does what ``ros2 run``
  does: find the package prefix through ``ament_index_python`` (``AMENT_PREFIX_PATH``, set by
  ``scripts/test``) and run the executable in ``<prefix>/lib/insar_metrology/``.
- The node processes and ``insar-metrology run`` stop on SIGINT and SIGTERM with exit code 0 and
  no traceback; a bad parameters file stops a launcher with exit code 2.

The launchers run the *installed* package (``pip install .``): after changing ``src/``,
``scripts/test --co -q`` reinstalls.
"""

from __future__ import annotations

import os
import signal
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip('rclpy')
ament = pytest.importorskip('ament_index_python.packages')

from rclpy.node import Node  # noqa: E402

PACKAGE = 'insar_metrology'
# what each node logs once it is up (camera and laser_rangefinder log nothing at start: the probe
# node's view of the graph is the readiness signal for all six)
START_LINES = {'mast_dynamics': 'scenario paper_a:', 'estimator': 'scenario paper_a:',
               'camera': 'scenario paper_a:', 'laser_rangefinder': 'scenario paper_a:',
               'recorder': 'recording ', 'visualizer': 'scenario paper_a: Foxglove view at ws://127.0.0.1:'}


@pytest.fixture(scope='module')
def prefix() -> Path:
    return Path(ament.get_package_prefix(PACKAGE))


# ------------------------------------------------------------------------- the ament index
def test_package_is_in_the_ament_index(prefix):
    prefixes = [Path(p).resolve() for p in os.environ['AMENT_PREFIX_PATH'].split(os.pathsep) if p]
    assert prefix.resolve() in prefixes
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / PACKAGE).is_file()
    share = Path(ament.get_package_share_directory(PACKAGE))
    assert share == prefix / 'share' / PACKAGE
    package_xml = share / 'package.xml'
    assert package_xml.is_file()
    root = ET.parse(package_xml).getroot()
    assert root.findtext('name') == PACKAGE
    assert root.findtext('export/build_type') == 'ament_python'
    assert PACKAGE in ament.get_packages_with_prefixes()


def test_ros2_run_executables(ros, prefix):
    """``ros2 run`` lists the executable files of ``<prefix>/lib/<package>``: exactly the six nodes."""
    lib = prefix / 'lib' / PACKAGE
    found = sorted(p.name for p in lib.iterdir() if p.is_file() and os.access(p, os.X_OK))
    assert found == sorted(ros.node_names)
    for name in ros.node_names:
        # the launcher runs the prefix's own interpreter (the venv's, which has rclpy)
        assert (lib / name).read_text().rstrip().endswith(f'-m insar_metrology.nodes.{name} "$@"')
        console = prefix / 'bin' / name                 # the console script of the same name
        assert console.is_file() and os.access(console, os.X_OK), console
    assert os.access(prefix / 'bin' / 'insar-metrology', os.X_OK)


def test_installed_data_match_the_repository(ros, prefix):
    """The installed config and contract are the repository's (else: reinstall, see module doc)."""
    share = prefix / 'share' / PACKAGE
    for rel in ('config/paper_a.yaml', 'config/srtm.yaml', 'msgs_spec/topics.yaml'):
        installed = share / rel
        assert installed.is_file(), installed
        assert installed.read_bytes() == (ros.repo / rel).read_bytes(), \
            f'{installed} differs from the repository: reinstall (scripts/test --co -q)'


# ------------------------------------------------------------------------- the launchers run
@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_ros2_run_starts_every_node_and_signal_stops_it(ros, prefix, procs, tmp_path, sig):
    """All six launchers at once (one params file, 25 s scenario); each joins the graph, then
    ``sig`` ends it with exit code 0 within 5 s and nothing on stderr that looks like a crash."""
    started = {}
    for name in ros.node_names:
        args = [prefix / 'lib' / PACKAGE / name, '--ros-args', '--params-file', ros.paper_a,
                '-p', 'simulation.duration_s:=25.0']
        if name == 'recorder':
            args += ['-p', f'output:={tmp_path / "bag"}']
        if name == 'visualizer':
            args += ['-p', 'view.port:=0']            # any free port, never Foxglove's 8765 in a test
        started[name] = procs(args, name)
    ctx = ros.init_context()
    probe = Node('launcher_probe', context=ctx)
    try:
        def up():
            return set(ros.node_names) <= {n for n, _ in probe.get_node_names_and_namespaces()}

        assert ros.wait_for(lambda: up() or any(p.popen.poll() is not None for p in started.values()), 60.0)
        for name, p in started.items():
            assert p.popen.poll() is None, f'{name} ended early\n{p.report()}'
        assert up(), {n for n, _ in probe.get_node_names_and_namespaces()}
        for name, line in START_LINES.items():
            assert started[name].wait_output(line, 10.0), started[name].report()
        # and it is the real graph: the sensors are subscribed to the truth (discovery of the
        # endpoints may lag the node names a little: wait for it)
        def subscribers():
            return {i.node_name for i in probe.get_subscriptions_info_by_topic('/truth/outboard_pose')}

        ros.wait_for(lambda: {'camera', 'laser_rangefinder'} <= subscribers(), 10.0)
        assert {'camera', 'laser_rangefinder'} <= subscribers()
    finally:
        probe.destroy_node()
        rclpy.try_shutdown(context=ctx)
    for name, p in started.items():
        rc, dt = p.stop(sig, timeout_s=15.0)
        assert rc == 0, f'{name}: exit {rc}\n{p.report()}'
        assert dt < 5.0, f'{name}: took {dt:.2f} s to stop'
        assert 'Traceback' not in p.stderr, p.report()
    assert (tmp_path / 'bag' / 'metadata.yaml').is_file()      # the recorder closed its bag


def test_ros2_run_bad_params_file_exits_2(ros, prefix, procs, tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('/**:\n  ros__parameters:\n    laser:\n      sigma_m: -1.0e-3\n')
    p = procs([prefix / 'lib' / PACKAGE / 'laser_rangefinder', '--ros-args', '--params-file', bad],
              'laser_bad')
    assert p.popen.wait(timeout=60) == 2, p.report()
    assert 'laser_rangefinder: error: parameter: laser.sigma_m' in p.stderr, p.report()
    assert 'Traceback' not in p.stderr


# ------------------------------------------------------------------------- insar-metrology run
@pytest.mark.parametrize('sig, how', [
    (signal.SIGINT, 'module'), (signal.SIGTERM, 'module'), (signal.SIGINT, 'console_script'),
], ids=['SIGINT-module', 'SIGTERM-module', 'SIGINT-console_script'])
def test_graph_run_stops_on_signal(ros, prefix, procs, sig, how):
    cmd = ([sys.executable, '-m', 'insar_metrology.cli'] if how == 'module'
           else [prefix / 'bin' / 'insar-metrology'])
    # 1000 s simulated: still running when the signal comes.  On a domain of its own: the nodes the
    # tests above started by hand can stay listed until their DDS lease runs out (a `camera` was, in
    # one CI run), and `run` rightly exits 4 on another node of the same name on its domain
    domain = str(ros.domain_id + 101)
    p = procs(cmd + ['run', '--config', ros.paper_a, '--duration', '1000'], f'run_{how}_{int(sig)}',
              ROS_DOMAIN_ID=domain)
    assert p.wait_output('[run] step', 60.0), p.report()
    time.sleep(0.5)                                 # well inside the run
    assert p.popen.poll() is None, p.report()
    rc, dt = p.stop(sig, timeout_s=15.0)
    assert rc == 0, p.report()
    assert dt <= 2.0, f'took {dt:.2f} s to stop after {signal.Signals(sig).name}'
    assert 'Traceback' not in p.stderr, p.report()
    assert '(interrupted)' in p.stdout, p.report()
    assert 'length RMSE' in p.stdout and 'messages' in p.stdout
