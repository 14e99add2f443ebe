"""
``run`` reports from what the graph publishes (issue #13 item 6): the run monitor's codec
(``fused_sets``, the baseline bytes), and the metrics of a live run, computed from the topics,
against two independent sources: the recorded bag of the same run (read back by the bag reader,
the NIS recomputed by replay) and the core simulation of the same seed.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from insar_metrology.metrics import GraphRun, graph_metrics

ROOT = Path(__file__).resolve().parents[2]
TOL = 1e-9


# ------------------------------------------------------------------------- the codec
def test_fused_sets_round_trip_exactly():
    pytest.importorskip('rclpy')
    from insar_metrology.nodes.estimator import format_fused_sets, parse_fused_sets

    entries = [(50_000_000, 0.1 + 0.2, 9), (100_000_000, 0, 0),
               (1_700_000_000_123_456_789, 12.345678901234567, 3, 1_234_567, 456_789)]
    text = format_fused_sets(entries)
    assert text == ('50000000:0.30000000000000004:9,100000000:0:0,'
                    '1700000000123456789:12.345678901234567:3:1234567:456789')
    back = parse_fused_sets(text)
    assert back == [(50_000_000, 0.30000000000000004, 9), (100_000_000, 0.0, 0),
                    (1_700_000_000_123_456_789, 12.345678901234567, 3, 1_234_567, 456_789)]
    assert parse_fused_sets('') == []
    with pytest.raises(ValueError, match=r"fused_sets entry '5:1\.0': expected stamp_ns:nis:dof"):
        parse_fused_sets('1:2.0:3,5:1.0')


def test_baseline_bytes_decode_as_the_deserialised_message():
    """The monitor's decoder gives what ``msg_to_baseline`` gives on rclpy's message, bit for bit."""
    pytest.importorskip('rclpy')
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.serialization import deserialize_message

    from insar_metrology.core.frames import dcm_from_rotvec
    from insar_metrology.graph.monitor import baseline_from_cdr
    from insar_metrology.nodes.convert import baseline_cdr, msg_to_baseline

    rng = np.random.default_rng(6)
    A = rng.standard_normal((6, 6))

    class Out:                                  # a BaselineOutput's published fields
        m = np.array([0.01, 60.002, -0.003])
        M = dcm_from_rotvec(np.array([1e-4, -2e-5, 3e-4]))

    cov = A @ A.T
    data = baseline_cdr(Out, 1_234_567_890_123, cov)
    t, m, M, C = baseline_from_cdr(data)
    t2, m2, M2, C2 = msg_to_baseline(deserialize_message(data, PoseWithCovarianceStamped))
    assert t == t2 == 1_234_567_890_123
    np.testing.assert_array_equal(m, m2)
    np.testing.assert_array_equal(M, M2)
    np.testing.assert_array_equal(C, C2)
    np.testing.assert_array_equal(C, cov)
    np.testing.assert_allclose(M, Out.M, atol=1e-15)


# ------------------------------------------------------------------------- metrics from topics
def _close(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    if isinstance(a, float):
        return math.isclose(a, b, rel_tol=TOL, abs_tol=TOL)
    return a == b


@pytest.mark.ros
def test_metrics_from_the_topics_equal_those_of_the_recorded_bag(recorded_paper_a):
    """
    The live run's truth, estimates and NIS (from the monitor: truth and baseline topics, the
    diagnostics' ``fused_sets``) are the recorded bag's messages, read back by the bag reader, and
    the NIS that replay recomputes from the bag's sensor messages; so are the metrics.
    """
    from insar_metrology.nodes.estimator import parse_fused_sets
    from insar_metrology.offline.replay import load_recording, recorded_config, replay

    run, bag = recorded_paper_a
    rec = load_recording(bag)
    steps = 500
    assert len(run.truth) == len(rec.truth) == len(run.estimates) == len(rec.estimates) == steps
    assert run.truth.keys() == rec.truth.keys() and run.estimates.keys() == rec.estimates.keys()
    for t in run.truth:
        np.testing.assert_array_equal(run.truth[t][0], rec.truth[t][0])
        np.testing.assert_array_equal(run.truth[t][1], rec.truth[t][1])
        for a, b in zip(run.estimates[t], rec.estimates[t]):
            np.testing.assert_array_equal(a, b)
    # every fused set is in the recorded diagnostics too (fused_sets, 1 Hz and the final flush)
    recorded_nis = {t: (v, d) for _, values in rec.diagnostics
                    for t, v, d, *_ in parse_fused_sets(values.get('fused_sets', ''))}
    assert recorded_nis == run.nis and len(run.nis) == steps
    result = replay(rec, recorded_config(rec))
    assert result.nis.keys() == run.nis.keys()
    for t, (v, d) in run.nis.items():
        assert result.nis[t][1] == d > 0 and result.nis[t][0] == pytest.approx(v, rel=TOL, abs=TOL)
    live = graph_metrics(run)
    from_bag = graph_metrics(GraphRun(cfg=recorded_config(rec), truth=rec.truth, estimates=rec.estimates,
                                      nis=result.nis))
    assert live['steps'] == steps and 'error' not in live
    assert _close(live, from_bag), (live, from_bag)


@pytest.mark.ros
def test_metrics_from_the_topics_equal_the_core_simulation(recorded_paper_a, hypothesis_terms):
    """
    The same metrics (``graph_metrics``) of the core simulation of the same seed and duration:
    its truth (apparent state + structural offset), its estimates and covariance (the graph's
    ``m_hat``, ``M_hat`` and ``J T P T^T J^T``, plus ``J D J^T`` with ``D`` the matched bias
    hypothesis's term where the core's fusion engine publishes one: :func:`hypothesis_terms`) and
    its per-step NIS and dof.
    """
    from insar_metrology.core.frames import dcm_from_rotvec
    from insar_metrology.core.simulation import simulate

    run, _ = recorded_paper_a
    cfg = run.cfg
    sim = simulate(cfg, runs=1, seed=cfg.simulation.seed, duration_s=cfg.simulation.duration_s, keep_runs=1)
    T, geom = sim.fm.mast.T, sim.fm.geom
    dt_ns = int(round(cfg.simulation.dt_s * 1e9))
    off = np.zeros(sim.x_true.shape[-1])
    off[:6] = sim.structural[0]
    core = GraphRun(cfg=cfg)
    terms = hypothesis_terms(cfg, sim)
    for k in range(1, sim.steps + 1):
        e_true, e = T @ (sim.x_true[k, 0] + off), T @ sim.x_filt[k, 0]
        core.truth[k * dt_ns] = (geom.m + e_true[:3], dcm_from_rotvec(e_true[3:]) @ geom.M)
        M = dcm_from_rotvec(e[3:]) @ geom.M
        J = np.eye(6)
        J[3:, 3:] = M.T
        C = J @ (T @ sim.kept_P[k, 0] @ T.T + terms.get(k, 0.0)) @ J.T
        core.estimates[k * dt_ns] = (geom.m + e[:3], M, C)
        core.nis[k * dt_ns] = (float(sim.nis[k, 0]), int(sim.nis_dof[k, 0]))
    assert run.nis.keys() == core.nis.keys()
    # measured: NIS 5e-12 relative, the metrics 7e-13 relative at most (length RMSE)
    assert max(abs(run.nis[t][0] - core.nis[t][0]) / max(1.0, core.nis[t][0]) for t in run.nis) <= TOL
    assert all(run.nis[t][1] == core.nis[t][1] for t in run.nis)
    live, ref = graph_metrics(run), graph_metrics(core)
    assert live.keys() == ref.keys()
    for key in live:
        if isinstance(live[key], float):
            assert live[key] == pytest.approx(ref[key], rel=TOL, abs=TOL), key
        elif key == 'pointing_rmse_arcsec_xyz':
            assert live[key] == pytest.approx(ref[key], rel=TOL), key
        else:
            assert live[key] == ref[key], key
