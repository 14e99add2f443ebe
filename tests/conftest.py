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
def hypothesis_terms():
    """
    ``terms(cfg, sim) -> {k: term}``: the matched bias hypothesis's share of the published
    covariance (core/faults.py, "The bias hypothesis in the covariance"; the output's frame, before
    the node's J) at each step k of run 0 of ``sim`` (a :func:`~insar_metrology.core.simulation.simulate`
    result of ``cfg``), by the ROS-free core: run 0's raw measurements through a
    :class:`~insar_metrology.core.fusion.FusionEngine` of ``cfg`` and one of ``filter.fault_prior``
    0 (stamped ``k dt``, as the graph stamps them), the difference of their output covariances;
    only the steps where it is nonzero.
    """
    import numpy as np

    def terms(cfg, sim) -> dict:
        from insar_metrology.core.configtools import replace_path
        from insar_metrology.core.fusion import FusionEngine
        from insar_metrology.offline.faults import feed_raw_step

        dt_ns = int(round(cfg.simulation.dt_s * 1e9))
        engines = (FusionEngine(cfg), FusionEngine(replace_path(cfg, 'filter.fault_prior', 0.0)))
        zl, _, fl = sim.raw_run0['laser']
        out = {}
        for k in range(1, sim.steps + 1):
            t_ns = k * dt_ns
            evs = []
            for eng in engines:
                feed_raw_step(eng, sim.raw_run0['camera'], (zl, fl), k, t_ns)
                evs.append({ev.t_ns: ev for ev in eng.release(t_ns)})
            for t, a in evs[0].items():
                b = evs[1][t]
                if a.output is not None and not np.array_equal(a.output.error_cov, b.output.error_cov):
                    out[t // dt_ns] = a.output.error_cov - b.output.error_cov
        return out
    return terms
