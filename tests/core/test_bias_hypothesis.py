"""
The bias hypotheses in the published covariance (core/faults.py, "The bias hypothesis in the
covariance"): the posterior weight, the evidence of a matched CUSUM, the steady state response
per unit bias, and what the engine publishes with and without them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from insar_metrology.core import faults
from insar_metrology.core.config import load_scenario
from insar_metrology.core.configtools import replace_path
from insar_metrology.core.estimator import length_angle_gradients
from insar_metrology.core.fusion import FusionEngine
from insar_metrology.core.resources import config_path
from insar_metrology.offline.faults import fault_run

T0 = 1_700_000_000_000_000_000


def _cfg(name: str, **keys):
    cfg = load_scenario(config_path(f'{name}.yaml'))
    for key, value in keys.items():
        cfg = replace_path(cfg, key.replace('__', '.'), value)
    return cfg


def test_the_weight_is_bayes_rule_on_the_bayes_factor():
    """Reference values: a Bayes factor of 1 gives the prior, (1 - p) / p even odds, none without a prior."""
    p = 1e-3
    assert faults.bias_weight(0.0, p) == pytest.approx(p, rel=1e-12)
    assert faults.bias_weight(math.log((1 - p) / p), p) == pytest.approx(0.5, rel=1e-12)
    assert faults.bias_weight(math.log(3 * (1 - p) / p), p) == pytest.approx(0.75, rel=1e-12)
    assert faults.bias_weight(1e6, p) == 1.0
    assert faults.bias_weight(50.0, 0.0) == 0.0


@pytest.mark.parametrize('total, n, tau', [(0.0, 1, 0.49), (3.0, 10, 0.49), (-40.0, 80, 0.49), (5.0, 3, 2.0)])
def test_the_evidence_is_the_gaussian_marginal_likelihood(total, n, tau):
    """
    Two implementations that must agree: the closed form against the integrals over the step mu
    of the likelihood of n N(mu, 1) samples summing to ``total`` (the sum is sufficient), with
    mu ~ N(0, tau^2): the Bayes factor against mu = 0, the posterior mean and variance.
    """
    from scipy import integrate, stats
    like = lambda mu: stats.norm.pdf(total, n * mu, math.sqrt(n)) * stats.norm.pdf(mu, 0.0, tau)  # noqa: E731
    lo, hi = -12 * tau + total / n, 12 * tau + total / n
    z = integrate.quad(like, lo, hi, epsabs=1e-15, epsrel=1e-11, limit=200)[0]
    m1 = integrate.quad(lambda mu: mu * like(mu), lo, hi, epsabs=1e-15, epsrel=1e-11, limit=200)[0] / z
    m2 = integrate.quad(lambda mu: mu * mu * like(mu), lo, hi, epsabs=1e-15, epsrel=1e-11, limit=200)[0] / z
    log_bf, mean, var = faults.bias_evidence(total, n, tau)
    assert log_bf == pytest.approx(math.log(z / stats.norm.pdf(total, 0.0, math.sqrt(n))), abs=1e-9)
    assert mean == pytest.approx(m1, abs=1e-9) and var == pytest.approx(m2 - m1 * m1, rel=1e-7)


def test_the_window_is_the_stronger_cusum_side_since_its_last_zero():
    """
    A matched statistic of constant value c > k from a restart: its CUSUM is n (c - k) after n
    samples, so the window sums to n c (and the mirror image for -c); none before a sample.
    """
    mon = faults.SensorMonitor('laser', faults.FaultSettings())
    mon.add_matched(('y bias',), (0.25,), (1e9,))
    assert mon.matched_evidence() == [(0.0, 0)]
    for _ in range(10):
        mon.observe([0.0, 0.0, 0.0], None, True, None, [1.0])
    (total, n), = mon.matched_evidence()
    assert n == 10 and total == pytest.approx(10.0, rel=1e-12)
    mon.clear()
    for _ in range(4):
        mon.observe([0.0, 0.0, 0.0], None, True, None, [-1.5])
    (total, n), = mon.matched_evidence()
    assert n == 4 and total == pytest.approx(-6.0, rel=1e-12)


def test_the_steady_response_is_where_the_filter_settles_on_a_constant_bias():
    """
    Two implementations that must agree: the output's response ``T U e_r b`` (closed form) against
    the filter itself fed noise-free measurements of a zero state with a bias b on the laser range
    (paper_a, row 7), 20 000 sets: its output converges to it (the range at once, the slow constant
    attitude states in ~1000 s: within 3 % then).
    """
    eng = FusionEngine(_cfg('paper_a'))
    m = eng.matched
    r = m.rows.index(7)
    b = 5e-3                                                    # [m]
    run = FusionEngine(_cfg('paper_a', filter__fault_detection=False))
    z = run.model.meas.z0.copy()
    z[7] += b
    T = run.model.mast.T
    for k in range(20000):
        t_ns = T0 + k * run.dt_ns
        for j in range(3):
            run.add_marker(j, t_ns, z[2 * j:2 * j + 2], t_ns)
        run.add_laser(t_ns, z[6:], t_ns)
        run.release(t_ns)
    got, expected = T @ run.est.x, T @ m.U[:, r] * b
    assert np.linalg.norm(got - expected) <= 1e-3 * np.linalg.norm(expected)
    assert np.linalg.norm(got[3:] - expected[3:]) <= 0.03 * np.linalg.norm(expected[3:])
    assert abs(expected[1] - b) < 0.02 * b                      # (mostly the range: the filter follows the laser)


def test_the_hypothesis_adds_a_rank_one_term_along_the_response_and_the_sigmas_follow():
    """
    A biased range (paper_a, 3 sigma from the start, 150 sets or until the alarm): the published
    covariance minus the filter's own is w (b^2 + var b) u u^T with u = T U e_r (rank one, >= 0),
    the length sigma is C_L's of the published covariance; with fault_prior 0 it is the filter's.
    """
    with_h, own = FusionEngine(_cfg('paper_a')), FusionEngine(_cfg('paper_a', filter__fault_prior=0.0))
    rng = np.random.default_rng(4)
    fm = with_h.model
    sig = np.sqrt(np.diag(fm.R))
    u = fm.mast.T @ with_h.matched.U[:, 0]
    grew = seen = 0
    for k in range(150):
        z = fm.meas.z0 + sig * rng.standard_normal(9)
        z[7] += 3.0 * 1.6e-3
        t_ns = T0 + k * with_h.dt_ns
        evs = []
        for eng in (with_h, own):
            for j in range(3):
                eng.add_marker(j, t_ns, z[2 * j:2 * j + 2], t_ns)
            eng.add_laser(t_ns, z[6:], t_ns)
            evs.append(eng.release(t_ns))
        (a,), (b,) = evs
        if a.output is None:
            continue
        if a.faults:                                    # (the alarm: the laser excluded, the term gone)
            assert np.array_equal(a.output.error_cov, b.output.error_cov) and with_h.hypotheses == {}
            break
        assert np.array_equal(a.output.m, b.output.m)                            # the filter is unchanged
        D = a.output.error_cov - b.output.error_cov
        carried = not np.array_equal(a.output.error_cov, b.output.error_cov)
        assert (set(with_h.hypotheses) == {'laser: y bias'}) == carried            # named while it is in
        assert all(0.1 <= w <= 1.0 for w in with_h.hypotheses.values())
        seen += carried
        scale = float(u @ D @ u) / float(u @ u) ** 2
        assert scale >= 0.0
        np.testing.assert_allclose(D, scale * np.outer(u, u), rtol=0, atol=1e-12 * np.abs(b.output.error_cov).max())
        C_L, _ = length_angle_gradients(a.output.m)
        assert a.output.sigma_length_m == pytest.approx(math.sqrt(C_L @ a.output.error_cov[:3, :3] @ C_L), rel=1e-12)
        grew += scale * float(u @ u) > 0.01 * float(u @ b.output.error_cov @ u) / float(u @ u)
    assert grew >= 10                                   # the evidence of the bias shows in the covariance
    assert with_h.hypothesis_outputs == seen and own.hypothesis_outputs == 0


def test_no_matched_test_no_change():
    """srtm has no matched test: its outputs are the filter's own, bit for bit, whatever the prior."""
    keys = {'simulation__settle_s': 2.0}
    a = fault_run(_cfg('srtm', **keys), 'laser', 1, 3.0, onset_s=5.0, end_s=10.0, duration_s=12.0, seed=2)
    b = fault_run(_cfg('srtm', filter__fault_prior=0.0, **keys), 'laser', 1, 3.0, onset_s=5.0, end_s=10.0,
                  duration_s=12.0, seed=2)
    assert a.nees6 == b.nees6 and a.inside == b.inside


def test_a_3_sigma_range_bias_is_covered_while_the_test_collects_evidence():
    """
    paper_a, a 3-sigma laser range bias for 10 s (6 seeded runs): inside 3 sigma during the fault,
    the worst run, 0.010 with the filter's own covariance and >= 0.4 with the hypothesis at the
    default prior; the clean steps' 6-dof NEES before it drops by < 10 % (3 % measured over 10 runs).
    """
    runs = {}
    for prior in (0.0, 1e-3):
        cfg = _cfg('paper_a', filter__fault_prior=prior)
        runs[prior] = [fault_run(cfg, 'laser', 1, 3.0, 0.0, 10.0, 20.0, 30.0, seed) for seed in range(6)]
    during = {p: min(r.inside_fraction(r.onset_k, r.end_k) for r in rs) for p, rs in runs.items()}
    nees = {p: np.mean([np.mean([v for k, v in r.nees6.items() if 100 < k < r.onset_k]) for r in rs])
            for p, rs in runs.items()}
    assert during[0.0] <= 0.1 and during[1e-3] >= 0.4
    assert 0.9 * nees[0.0] <= nees[1e-3] <= nees[0.0]
    assert _cfg('paper_a').filter.fault_prior == 1e-3
