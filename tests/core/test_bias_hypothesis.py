"""
The bias hypotheses in the published covariance (core/faults.py, "The bias hypothesis in the
covariance"): the posterior weight, the evidence of a matched CUSUM and of the onset hypotheses
(the bias's time-varying signature), the steady state response per unit bias and the one after n
samples, and what the engine publishes with and without them.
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


def _mixture_by_hand(m, T, window, ons, prior, onset_prior):
    """
    The published term of the laser range test written out from its evidence: the window's
    ``(total, n)`` and the onset bank's ``(z, I, j0)``; Bayes' rule over no bias, the window and every
    onset, each onset's bias posterior by the conjugate model, along ``T U_j e_r`` (j its fused
    samples).  ``(term or None, total posterior probability)``.
    """
    total, n = window
    tau_s, tau_b = 2.0 * m.k[0], 2.0 * m.k[0] / m.a[0]
    odds = {}
    if n > 0:
        d = 1.0 + n * tau_s * tau_s
        odds['window'] = prior * math.exp(total * total * tau_s * tau_s / (2.0 * d) - 0.5 * math.log(d))
    slots = 0
    if ons is not None:
        z, I, j0 = ons
        slots = len(z)
        for j, (zj, Ij) in enumerate(zip(z, I)):
            d = 1.0 + Ij * tau_b * tau_b
            odds[j0 + j] = onset_prior * math.exp(zj * zj * tau_b * tau_b / (2.0 * d) - 0.5 * math.log(d))
    den = 1.0 - prior - slots * onset_prior + sum(odds.values())
    w = sum(odds.values()) / den
    if w < 0.1:
        return None, w
    term = np.zeros((6, 6))
    for key, o in odds.items():
        if key == 'window':
            d = 1.0 + n * tau_s * tau_s
            mean, var, u = total * tau_s * tau_s / d / m.a[0], tau_s * tau_s / d / m.a[0] ** 2, T @ m.response(0, n)
        else:
            zj, Ij = ons[0][key - ons[2]], ons[1][key - ons[2]]
            d = 1.0 + Ij * tau_b * tau_b
            mean, var, u = zj * tau_b * tau_b / d, tau_b * tau_b / d, T @ m.response(0, key)
        term += (o / den) * (mean * mean + var) * np.outer(u, u)
    return term, w


def test_the_hypotheses_add_the_mixture_term_along_the_responses_and_the_sigmas_follow():
    """
    A biased range (paper_a, 3 sigma from the start, 150 sets or until the alarm): the published
    covariance minus the filter's own is, written out here from the test's window (its sum and
    samples) and its onset bank (sums, informations), the mixture's second moment: per hypothesis
    (the window's; each onset's) its posterior probability (Bayes' rule over all of them and no
    bias) times ``E[b^2]`` along ``T U_n e_r``, ``n`` its samples (>= 0, sums of rank-one terms);
    named with the total probability, which is >= 0.1; the length sigma is C_L's of the published
    covariance; with fault_prior 0 it is the filter's.
    """
    gen = _biased_pair(4, 150)
    with_h, own = next(gen)
    m, T = with_h.matched, with_h.model.mast.T
    grew = seen = onset_share = 0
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
        mon = with_h.monitors['laser']
        window, = mon.matched_evidence()
        ons = mon.onsets[0].evidence()
        expected, w = _mixture_by_hand(m, T, window, ons, 1e-3, 1e-5)
        if not carried:
            assert expected is None
            continue
        assert with_h.hypotheses['laser: y bias'] == pytest.approx(w, rel=1e-12) and 0.1 <= w <= 1.0
        np.testing.assert_allclose(D, expected, rtol=0, atol=1e-12 * np.abs(b.output.error_cov).max())
        assert np.linalg.eigvalsh(D).min() >= -1e-12 * np.abs(D).max()
        window_only, _ = _mixture_by_hand(m, T, window, None, 1e-3, 0.0)
        onset_share += window_only is None or not np.allclose(D, window_only, rtol=1e-6, atol=0)
        C_L, _ = length_angle_gradients(a.output.m)
        assert a.output.sigma_length_m == pytest.approx(math.sqrt(C_L @ a.output.error_cov[:3, :3] @ C_L), rel=1e-12)
        u = T @ m.response(0, max(window[1], 1))
        grew += float(u @ D @ u) > 0.01 * float(u @ b.output.error_cov @ u)
    assert grew >= 10                                   # the evidence of the bias shows in the covariance
    assert onset_share >= 10                            # and the onsets' part of it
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
    the worst run, 0.010 with the filter's own covariance, >= 0.4 with the window hypothesis alone
    (measured 0.625) and at least that with the onsets too (0.650; mean over the runs 0.708 ->
    0.799: asked >= +0.05); the clean steps' 6-dof NEES before it drops by < 10 % (3 % measured
    over 10 runs; the onsets change it by < 1e-4).
    """
    runs = {}
    for name, keys in (('own', {'filter__fault_prior': 0.0}), ('window', {'filter__fault_onset_prior': 0.0}),
                       ('onsets', {})):
        cfg = _cfg('paper_a', **keys)
        runs[name] = [fault_run(cfg, 'laser', 1, 3.0, 0.0, 10.0, 20.0, 30.0, seed) for seed in range(6)]
    during = {p: [r.inside_fraction(r.onset_k, r.end_k) for r in rs] for p, rs in runs.items()}
    nees = {p: np.mean([np.mean([v for k, v in r.nees6.items() if 100 < k < r.onset_k]) for r in rs])
            for p, rs in runs.items()}
    assert min(during['own']) <= 0.1 and min(during['window']) >= 0.4
    assert min(during['onsets']) >= min(during['window'])
    assert np.mean(during['onsets']) >= np.mean(during['window']) + 0.05
    assert 0.9 * nees['own'] <= nees['window'] <= nees['own'] and abs(nees['onsets'] - nees['window']) <= 1e-3 * nees['own']
    assert _cfg('paper_a').filter.fault_prior == 1e-3


def _steady_onset_signatures(eng, J):
    """The whitened signatures ``S^-1 rho_j`` and informations of the range row, from the definitions (the steady filter)."""
    from insar_metrology.core.kalman import steady_state_covariance
    Phi, Q = eng.model.discretise(eng.cfg.simulation.dt_s)
    H, R = eng.model.meas.H0, eng.model.R
    P = steady_state_covariance(Phi, Q, H, R, P0=eng.model.P0).P_prior
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    e_r = np.zeros(9)
    e_r[7] = 1.0
    x, W, info = np.zeros(16), [], []
    for _ in range(J):
        rho = e_r - H @ Phi @ x                           # the innovation's mean per unit bias, j fused samples in
        W.append(np.linalg.solve(S, rho))
        info.append(rho @ W[-1])
        x = x + K @ (e_r - H @ Phi @ x) + (Phi - np.eye(16)) @ x   # x_{j+1} = (I - K H) Phi x_j + K e_r
    return np.array(W), np.array(info)


def _onsets_by_hand(W, info, nus, fused, J):
    """
    Every onset's ``(z, I)`` by its definition, keyed by its slot (the fused samples since it):
    an onset at each sample after a fused one (or the first), ``z = sum_s w_{j(s)}^T nu_s`` and
    ``I = sum_s |w_{j(s)}|^2`` over its samples, ``j(s)`` the fused samples between the onset and
    ``s``, a rejected sample's term clipped to 3 of its sigma; onsets of J fused samples or more
    are gone.
    """
    want = {}
    for t0 in [t for t in range(len(nus)) if t == 0 or fused[t - 1]]:
        z = I = 0.0
        j = 0
        for s in range(t0, len(nus)):
            if j >= J:
                break
            dz = W[j] @ nus[s]
            if not fused[s]:
                dz = max(-3.0 * math.sqrt(info[j]), min(3.0 * math.sqrt(info[j]), dz))
            z, I = z + dz, I + info[j]
            j += fused[s]
        if j < J:
            want[j] = (z, I)
    return want


@pytest.mark.parametrize('steps', [14, 600])
def test_the_onset_evidence_is_its_matched_sums_written_out(steps):
    """
    Two implementations that must agree (1e-12): the onset bank of paper_a's range test fed seeded
    innovations, some of them rejected by the filter (one far outside: clipped), against its
    definition written out here (:func:`_onsets_by_hand`): 14 samples, and 600 (the bank full,
    the rejected samples' slots expired: its fast path).  The signatures are the steady filter's,
    from the definitions; the log Bayes factors are the conjugate ones.
    """
    eng = FusionEngine(_cfg('paper_a'))
    m = eng.matched
    J = m.onset_info.shape[1]
    W, info = _steady_onset_signatures(eng, 20)
    np.testing.assert_allclose(m.onset_W[0][:20], W, rtol=1e-9, atol=1e-9 * np.abs(W).max())
    np.testing.assert_allclose(m.onset_info[0][:20], info, rtol=1e-9)
    W, info = m.onset_W[0], m.onset_info[0]
    rng = np.random.default_rng(7)
    sig = np.sqrt(np.diag(eng.model.R)) * 1.6
    nus = [sig * rng.standard_normal(9) for _ in range(steps)]
    nus[9] = nus[9] + 40e-3 * np.eye(9)[7]                       # a 25-sigma range outlier
    fused = [True, True, False, True, True, True, False, False, True, False] + [True] * (steps - 10)
    fused[13] = False
    bank = faults.OnsetBank(info, 2.0 * m.k[0] / m.a[0])
    for nu, f in zip(nus, fused):
        bank.step(m.onset_statistics(nu, None)[0], f)
    want = _onsets_by_hand(W, info, nus, fused, J)
    z, I, j0 = bank.evidence()
    assert j0 == (0 if steps == 14 else 1) and sorted(want) == list(range(j0, j0 + len(z)))
    assert (len(z) == J - 1) == (steps == 600) and bool(bank._irregular) == (steps == 14)
    np.testing.assert_allclose(z, [want[j][0] for j in sorted(want)], rtol=1e-12, atol=1e-12 * np.abs(z).max())
    np.testing.assert_allclose(I, [want[j][1] for j in sorted(want)], rtol=1e-12)
    tau = 2.0 * m.k[0] / m.a[0]
    lbf, _ = bank.log_bf()
    by_hand = [zj * zj * tau * tau / (2 * (1 + Ij * tau * tau)) - 0.5 * math.log(1 + Ij * tau * tau) for zj, Ij in zip(z, I)]
    np.testing.assert_allclose(lbf, by_hand, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize('total, n, tau', [(0.0, 1, 0.49), (3.0, 10, 0.49), (-40.0, 80, 0.49), (5.0, 3, 2.0)])
def test_the_onset_evidence_generalises_the_windows(total, n, tau):
    """``onset_evidence`` with the information of n unit-variance samples (I = n) is ``bias_evidence``."""
    got = faults.onset_evidence(total, float(n), tau)
    want = faults.bias_evidence(total, n, tau)
    for g, w in zip(got, want):
        assert float(g) == pytest.approx(w, rel=1e-12, abs=1e-15)


def test_the_onset_signatures_are_the_filters_own_innovations():
    """
    Two implementations that must agree: the innovation's mean ``rho_j b`` a range bias ``b`` causes
    ``j`` fused samples after its onset (:attr:`MatchedRows.onset_W` = ``S^-1 rho_j``) against the
    filter itself, settled for 30 000 noise-free sets (its gain at the steady one) and then fed the
    bias: its innovations at j = 0 (the whole bias), 1, 2, 10, 100 and 255, within 1e-6 of b.
    """
    eng = FusionEngine(_cfg('paper_a'))
    m = eng.matched
    S = None
    from insar_metrology.core.kalman import steady_state_covariance
    Phi, Q = eng.model.discretise(eng.cfg.simulation.dt_s)
    H, R = eng.model.meas.H0, eng.model.R
    S = H @ steady_state_covariance(Phi, Q, H, R, P0=eng.model.P0).P_prior @ H.T + R
    rho = (S @ m.onset_W[0].T).T                                  # (J, 9)
    b = 5e-3                                                    # [m]
    run = FusionEngine(_cfg('paper_a', filter__fault_detection=False))
    z0 = run.model.meas.z0
    settle = 30000
    assert rho[0] == pytest.approx(np.eye(9)[7], abs=1e-12)
    for k in range(settle + 256):
        j = k - settle
        zk = z0.copy()
        zk[7] += b if j >= 0 else 0.0
        t_ns = T0 + k * run.dt_ns
        if j in (0, 1, 2, 10, 100, 255):
            x = run.est.predicted((t_ns - run.origin_ns) * 1e-9)[0][0]
            nu = zk - z0 - H @ x
            np.testing.assert_allclose(nu, rho[j] * b, rtol=0, atol=1e-6 * b)
        for i in range(3):
            run.add_marker(i, t_ns, zk[2 * i:2 * i + 2], t_ns)
        run.add_laser(t_ns, zk[6:], t_ns)
        run.release(t_ns)


def _onset_run(seed: int, onset_prior: float, settle: int = 400, after: int = 200):
    """
    paper_a fed i.i.d. noisy sets around the zero state, a 3-sigma laser range bias after ``settle``
    sets: ``(first, clean_on, clean)``, the first biased sample (1-based) whose published covariance
    carries the hypothesis (None: none before the alarm or the end), and the clean sets (after 100)
    that carry one, of how many.
    """
    eng = FusionEngine(_cfg('paper_a', filter__fault_onset_prior=onset_prior))
    rng = np.random.default_rng(seed)
    sig = np.sqrt(np.diag(eng.model.R))
    first, clean_on, clean = None, 0, 0
    for k in range(settle + after):
        z = eng.model.meas.z0 + sig * rng.standard_normal(9)
        z[7] += 3.0 * 1.62e-3 if k >= settle else 0.0
        t_ns = T0 + k * eng.dt_ns
        for j in range(3):
            eng.add_marker(j, t_ns, z[2 * j:2 * j + 2], t_ns)
        eng.add_laser(t_ns, z[6:], t_ns)
        eng.release(t_ns)
        on = bool(eng.hypotheses)
        if k >= settle:
            if on and first is None:
                first = k - settle + 1
            if eng.faults():
                break
        elif k >= 100:
            clean, clean_on = clean + 1, clean_on + on
    return first, clean_on, clean


def test_an_onset_brings_the_hypothesis_in_sooner_and_clean_data_stay_without():
    """
    A 3-sigma range bias after 20 s of clean paper_a sets (20 seeds): the published covariance
    takes the hypothesis in (posterior >= 0.1) no later than with the window hypothesis alone in
    every run (Bayes' rule: the onsets only add odds), sooner in the median (measured 23.5 against
    30.5 samples) and within 3 samples in >= 2 runs (measured 2; the window alone: none); the clean
    sets before it carry a hypothesis at <= 0.3 % of the steps (measured 0.1 %, as the window alone).
    """
    firsts = {}
    for p in (1e-5, 0.0):
        got = [_onset_run(seed, p) for seed in range(20)]
        firsts[p] = [g[0] if g[0] is not None else 10**6 for g in got]
        assert sum(g[1] for g in got) <= 0.003 * sum(g[2] for g in got)
    assert all(a <= b for a, b in zip(firsts[1e-5], firsts[0.0]))
    assert np.median(firsts[1e-5]) <= np.median(firsts[0.0]) - 4
    assert sum(a <= 3 for a in firsts[1e-5]) >= 2 and sum(a <= 3 for a in firsts[0.0]) == 0
    assert _cfg('paper_a').filter.fault_onset_prior == 1e-5
