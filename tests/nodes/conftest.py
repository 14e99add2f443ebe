"""
Shared fixtures of the node tests: a private DDS domain, ROS contexts, subprocess helpers.

The environment is set here, at import, i.e. before any test module calls ``rclpy.init``:

- ``ROS_DOMAIN_ID = 1 + pid % 101`` (1..101): concurrent test runs on one machine do not see each
  other's nodes.  ``test_recorder.py`` computes the same number for its own fixture, so both agree.
- ``ROS_AUTOMATIC_DISCOVERY_RANGE = LOCALHOST``: no discovery traffic leaves the machine.
- ``AMENT_PREFIX_PATH``: ``scripts/test`` sets it to the venv; a bare ``pytest`` gets
  ``sys.prefix`` (where ``pip install`` put ``share/ament_index`` and ``lib/insar_metrology``).

Subprocesses started by the tests inherit all three.

Helpers are fixtures (``ros``, ``procs``), not imports: a second ``conftest.py`` higher up would
shadow ``import conftest``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from types import SimpleNamespace

import pytest

DOMAIN_ID = 1 + os.getpid() % 101
os.environ['ROS_DOMAIN_ID'] = str(DOMAIN_ID)
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
if not os.environ.get('AMENT_PREFIX_PATH'):
    os.environ['AMENT_PREFIX_PATH'] = sys.prefix

REPO = Path(__file__).resolve().parents[2]
CONFIG_DIR = REPO / 'config'
PAPER_A = CONFIG_DIR / 'paper_a.yaml'
SRTM = CONFIG_DIR / 'srtm.yaml'
CONTRACT = REPO / 'msgs_spec' / 'topics.yaml'
# the eight executables of `ros2 run insar_metrology <node>` (setup.py NODES); test_ros2_run.py stops
# them in this order: the star sensor (10 Hz on the wall clock) and the combiner (its diagnostics
# timer) before the recorder, whose drain on SIGINT waits for 0.2 s without a message (of any
# topic: it records all of them by default)
NODE_NAMES = ('mast_dynamics', 'camera', 'laser_rangefinder', 'estimator', 'star_sensor', 'baseline_combiner',
              'recorder', 'visualizer')


@pytest.fixture
def ros_context():
    """A fresh rclpy Context (no signal handlers: pytest keeps its own), always shut down."""
    rclpy = pytest.importorskip('rclpy')
    context = rclpy.Context()
    rclpy.init(context=context, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)


def init_context(args: list[str] | None = None):
    """A new initialised Context with ``args`` (e.g. ``--ros-args --params-file ...``)."""
    import rclpy
    context = rclpy.Context()
    rclpy.init(args=args, context=context, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    return context


def spin_until(executor, condition, timeout_s: float, step_s: float = 0.01) -> bool:
    """Spin ``executor`` until ``condition()`` holds or ``timeout_s`` passes; the final verdict."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        executor.spin_once(timeout_sec=step_s)
    return condition()


def wait_for(condition, timeout_s: float, step_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(step_s)
    return condition()


def subprocess_env(**extra: str) -> dict:
    """The test's environment (domain, discovery range, ament prefix) with unbuffered output."""
    return {**os.environ, 'PYTHONUNBUFFERED': '1', 'RCUTILS_LOGGING_BUFFERED_STREAM': '0',
            'RCUTILS_COLORIZED_OUTPUT': '0', **extra}


class Proc:
    """A subprocess whose stdout and stderr go to files (no pipe can fill up and block it)."""

    def __init__(self, args: list[str], workdir: Path, tag: str, **env: str) -> None:
        self.args = args
        self.out_path = workdir / f'{tag}.stdout'
        self.err_path = workdir / f'{tag}.stderr'
        with open(self.out_path, 'wb') as out, open(self.err_path, 'wb') as err:
            self.popen = subprocess.Popen(args, stdout=out, stderr=err, env=subprocess_env(**env),
                                          cwd=workdir)

    @property
    def stdout(self) -> str:
        return self.out_path.read_text(errors='replace')

    @property
    def stderr(self) -> str:
        return self.err_path.read_text(errors='replace')

    def wait_output(self, text: str, timeout_s: float) -> bool:
        """Wait until ``text`` is in stdout or stderr (False if the process ended first)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in self.stdout or text in self.stderr:
                return True
            if self.popen.poll() is not None:
                return text in self.stdout or text in self.stderr
            time.sleep(0.05)
        return False

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 10.0) -> tuple[int, float]:
        """Send ``sig``; return (exit code, seconds until it exited)."""
        t0 = time.monotonic()
        self.popen.send_signal(sig)
        rc = self.popen.wait(timeout=timeout_s)
        return rc, time.monotonic() - t0

    def kill(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
            self.popen.wait(timeout=10)

    def report(self) -> str:
        return (f'$ {" ".join(map(str, self.args))}\n--- stdout\n{self.stdout[-3000:]}\n'
                f'--- stderr\n{self.stderr[-3000:]}')


@pytest.fixture(scope='session')
def ros():
    """Paths and helpers: ``ros.init_context``, ``ros.spin_until``, ``ros.wait_for``, ..."""
    return SimpleNamespace(init_context=init_context, spin_until=spin_until, wait_for=wait_for,
                           subprocess_env=subprocess_env, repo=REPO, paper_a=PAPER_A, srtm=SRTM,
                           contract=CONTRACT, node_names=NODE_NAMES, domain_id=DOMAIN_ID)


@pytest.fixture
def procs(tmp_path):
    """Start subprocesses with ``procs(args, tag)``; any still running at teardown is killed."""
    started: list[Proc] = []

    def start(args: list[str], tag: str, **env: str) -> Proc:
        p = Proc([str(a) for a in args], tmp_path, tag, **env)
        started.append(p)
        return p

    yield start
    for p in started:
        p.kill()
