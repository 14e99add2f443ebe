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


def test_the_response_after_n_samples_is_the_filters_own():
    """
    Two implementations that must agree: the response ``T U_n e_r b`` to a bias that began ``n``
    samples ago (:meth:`MatchedRows.response`, ``U_n = (I - A^n) U``) against the filter itself,
    settled for 30 000 noise-free sets (its gain at the steady one) and then fed a bias b on the
    laser range: after 1, 100 and 215 biased sets its output is there (1e-6 in all, 2e-3 in the
    attitude), where the steady ``T U e_r b`` misses the attitude by > 90 %.  The table and the
    closed form ``U - A^n U`` agree.
    """
    m = FusionEngine(_cfg('paper_a')).matched
    i = m.rows.index(7)
    for n in (0, 1, 7, 300, 2000):
        np.testing.assert_allclose(m.response(i, n), m.U[:, i] - np.linalg.matrix_power(m.A, n) @ m.U[:, i],
                                   rtol=0, atol=1e-13 * np.abs(m.U[:, i]).max())
    assert np.array_equal(m.response(i, 0), np.zeros(16))
    b = 5e-3                                                    # [m]
    run = FusionEngine(_cfg('paper_a', filter__fault_detection=False))
    z = run.model.meas.z0.copy()
    T = run.model.mast.T
    settle = 30000
    for k in range(settle + 215):
        zk = z.copy()
        zk[7] += b if k >= settle else 0.0
        t_ns = T0 + k * run.dt_ns
        for j in range(3):
            run.add_marker(j, t_ns, zk[2 * j:2 * j + 2], t_ns)
        run.add_laser(t_ns, zk[6:], t_ns)
        run.release(t_ns)
        n = k - settle + 1
        if n in (1, 100, 215):
            got, want, steady = T @ run.est.x, T @ m.response(i, n) * b, T @ m.U[:, i] * b
            assert np.linalg.norm(got - want) <= 1e-6 * np.linalg.norm(want), n
            assert np.linalg.norm(got[3:] - want[3:]) <= 2e-3 * np.linalg.norm(want[3:]), n
            assert np.linalg.norm(got[3:] - steady[3:]) >= 0.9 * np.linalg.norm(steady[3:]), n


def _biased_pair(seed: int, steps: int, late_every: int = 0):
    """
    paper_a with and without the hypothesis (fault_prior 1e-3 and 0), fed the same noisy sets with
    a 3-sigma laser range bias from the start; with ``late_every``, every such laser part arrives 3
    sets late (re-filtered).  Yields ``(k, published, own)`` per release (the events' lists) until
    the alarm, and the two engines first.
    """
    with_h, own = FusionEngine(_cfg('paper_a')), FusionEngine(_cfg('paper_a', filter__fault_prior=0.0))
    yield with_h, own
    rng = np.random.default_rng(seed)
    fm = with_h.model
    sig = np.sqrt(np.diag(fm.R))
    held = {}
    for k in range(steps):
        z = fm.meas.z0 + sig * rng.standard_normal(9)
        z[7] += 3.0 * 1.6e-3
        t_ns = T0 + k * with_h.dt_ns
        late = late_every and k % late_every == 0
        evs = []
        for eng in (with_h, own):
            for j in range(3):
                eng.add_marker(j, t_ns, z[2 * j:2 * j + 2], t_ns)
            if not late:
                eng.add_laser(t_ns, z[6:], t_ns)
            if k - 3 in held:                                   # (its set released without it)
                eng.add_laser(T0 + (k - 3) * with_h.dt_ns, held[k - 3], t_ns)
            evs.append(eng.release(t_ns))
        if late:
            held[k] = z[6:].copy()
        yield k, evs[0], evs[1]
        if with_h.faults():
            return


def test_the_hypothesis_adds_a_rank_one_term_along_the_response_and_the_sigmas_follow():
    """
    A biased range (paper_a, 3 sigma from the start, 150 sets or until the alarm): the published
    covariance minus the filter's own is, written out here from the test's window (its sum and
    samples), ``w (E[mu]^2 + var mu) / a^2 u u^T`` with ``u = T U_n e_r`` the response after the
    window's n samples and w Bayes' rule on the conjugate Bayes factor (rank one, >= 0); the length
    sigma is C_L's of the published covariance; with fault_prior 0 it is the filter's.
    """
    gen = _biased_pair(4, 150)
    with_h, own = next(gen)
    m, T = with_h.matched, with_h.model.mast.T
    grew = seen = 0
    for k, (a,), (b,) in gen:
        if a.output is None:
            continue
        if a.faults:                                    # (the alarm: the laser excluded, the term gone)
            assert np.array_equal(a.output.error_cov, b.output.error_cov) and with_h.hypotheses == {}
            break
        assert np.array_equal(a.output.m, b.output.m)                            # the filter is unchanged
        D = a.output.error_cov - b.output.error_cov
        carried = not np.array_equal(a.output.error_cov, b.output.error_cov)
        assert (set(with_h.hypotheses) == {'laser: y bias'}) == carried            # named while it is in
        seen += carried
        (total, n), = with_h.monitors['laser'].matched_evidence()
        tau = 2.0 * m.k[0]
        d = 1.0 + n * tau * tau
        log_bf = total * total * tau * tau / (2.0 * d) - 0.5 * math.log(d)
        w = 1e-3 * math.exp(log_bf) / (1e-3 * math.exp(log_bf) + 1.0 - 1e-3)
        u = T @ m.response(0, n)
        expected = (w * ((total * tau * tau / d) ** 2 + tau * tau / d) / m.a[0] ** 2) * np.outer(u, u)
        if not carried:
            assert w < 0.1
            continue
        assert with_h.hypotheses['laser: y bias'] == pytest.approx(w, rel=1e-12) and 0.1 <= w <= 1.0
        np.testing.assert_allclose(D, expected, rtol=0, atol=1e-12 * np.abs(b.output.error_cov).max())
        C_L, _ = length_angle_gradients(a.output.m)
        assert a.output.sigma_length_m == pytest.approx(math.sqrt(C_L @ a.output.error_cov[:3, :3] @ C_L), rel=1e-12)
        grew += float(u @ D @ u) > 0.01 * float(u @ b.output.error_cov @ u)
    assert grew >= 10                                   # the evidence of the bias shows in the covariance
    assert with_h.hypothesis_outputs == seen and own.hypothesis_outputs == 0


def test_the_published_covariance_is_consistent_while_it_carries_a_hypothesis():
    """
    chi^2 bound: on the sets whose published covariance carries the hypothesis (a 3-sigma range
    bias, 4 seeds, until the alarm), the 6-dof error against the truth (the zero state) is inside
    chi^2_6(0.997) at >= 90 % of them (99 % measured; 30 % with the steady response, whose
    attitude share is 20-80 times the bias's; < 5 % with the filter's own covariance).
    """
    from scipy.stats import chi2

    bound = chi2.ppf(0.997, 6)
    own_in, pub_in = [], []
    for seed in range(4):
        gen = _biased_pair(seed, 400)
        next(gen)
        for k, (a,), (b,) in gen:
            if a.output is None or a.faults or k < 20 or np.array_equal(a.output.error_cov, b.output.error_cov):
                continue
            e = a.output.error
            pub_in.append(float(e @ np.linalg.solve(a.output.error_cov, e)) <= bound)
            own_in.append(float(e @ np.linalg.solve(b.output.error_cov, e)) <= bound)
    assert len(pub_in) >= 200
    assert np.mean(pub_in) >= 0.9 and np.mean(own_in) <= 0.05


def test_re_filtered_sets_neither_count_nor_name_a_hypothesis():
    """
    Late laser parts (every 4th, 3 sets late: the sets are fused again): ``hypothesis_outputs``
    counts the published outputs that carried the hypothesis (those release returns), not the
    re-fused ones, and ``hypotheses`` names those of the last published output.
    """
    gen = _biased_pair(4, 200, late_every=4)
    with_h, _ = next(gen)
    carried = 0
    for k, evs_h, evs_own in gen:
        assert [e.t_ns for e in evs_h] == [e.t_ns for e in evs_own]
        last = None
        for x, y in zip(evs_h, evs_own):
            if x.output is not None:
                last = not np.array_equal(x.output.error_cov, y.output.error_cov)
                carried += last
        if last is not None:
            assert bool(with_h.hypotheses) == last, k
    assert with_h.refiltered_sets > 0 and carried > 10
    assert with_h.hypothesis_outputs == carried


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
