"""
Session-wide test setup: every ROS test of this run uses one private DDS domain and
localhost-only discovery (set at import, before any ``rclpy.init``), and the live recorded run
that the analysis and replay tests share.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ['ROS_DOMAIN_ID'] = str(1 + os.getpid() % 101)        # 1..101, one per test run

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope='session')
def recorded_paper_a(tmp_path_factory):
    """One live 25 s paper_a graph run recorded to a bag: ``(GraphRun, bag path)``."""
    pytest.importorskip('rclpy')
    from insar_metrology.graph.launch import run_graph

    bag = tmp_path_factory.mktemp('recorded') / 'bag'
    run = run_graph(str(ROOT / 'config' / 'paper_a.yaml'), duration=25.0, bag=str(bag), timeout_s=120.0)
    assert run.drops['recorder'] == 0 and not run.interrupted
    return run, bag


@pytest.fixture(scope='session')
def hypothesis_split():
    """
    ``split(C_pub, C_own, v) -> beta``: asserts that a published covariance is the filter's own
    plus the matched bias hypothesis's term ``beta v v^T`` (``beta >= 0``, ``v`` its direction:
    core/faults.py, "The bias hypothesis in the covariance"), to 1e-9 of ``max |C_own|``; 0 for
    a term below that.
    """
    import numpy as np

    def split(C_pub, C_own, v) -> float:
        D = np.asarray(C_pub) - np.asarray(C_own)
        v = np.asarray(v, dtype=float)
        beta = float(v @ D @ v) / float(v @ v) ** 2
        tol = 1e-9 * np.abs(C_own).max()
        assert beta >= -tol and np.abs(D - beta * np.outer(v, v)).max() <= tol, (beta, np.abs(D).max())
        return beta if beta * float(v @ v) > tol else 0.0        # (rounding: none)
    return split
