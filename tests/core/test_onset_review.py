"""
Review of 646b79e (onset hypotheses in the published covariance): the onset bank against a
reference written out from its definition on random fused / rejected patterns (every step, both
paths), the conjugate evidence against numerical integration, the mixture's early exit against
the full Bayes' rule, and the engine's handling of the banks (incomplete sets, exclusion,
rejected parts, bad input).  Seeded throughout.

The tests marked ``# regression test`` failed on that commit (defects found by the review, fixed since).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from insar_metrology.core import faults
from insar_metrology.core.config import load_scenario
from insar_metrology.core.configtools import replace_path
from insar_metrology.core.fusion import FusionEngine
from insar_metrology.core.resources import config_path

T0 = 1_700_000_000_000_000_000
RANGE_SIGMA = 1.62e-3                      # paper_a's laser range innovation sigma [m]


def _cfg(name: str = 'paper_a', **keys):
    cfg = load_scenario(config_path(f'{name}.yaml'))
    for key, value in keys.items():
        cfg = replace_path(cfg, key.replace('__', '.'), value)
    return cfg


def _feed(eng: FusionEngine, k: int, z: np.ndarray, laser: bool = True, markers=(0, 1, 2)) -> list:
    t_ns = T0 + k * eng.dt_ns
    for j in markers:
        eng.add_marker(j, t_ns, z[2 * j:2 * j + 2], t_ns)
    if laser:
        eng.add_laser(t_ns, z[6:], t_ns)
    return eng.release(t_ns)


# --------------------------------------------------------------------------------------------
# the bank and the evidence, against their definitions


class _ReferenceBank:
    """The onsets by definition: one per sample after a fused one; each sums its clipped statistics."""

    def __init__(self, info: np.ndarray, clip: float = 3.0) -> None:
        self.info, self.clip, self.J = np.asarray(info, dtype=float), clip, len(info)
        self.reset()

    def reset(self) -> None:
        self.onsets: list[list] = []          # [z, I, j]
        self.prev_fused = True

    def step(self, d: np.ndarray, fused: bool) -> None:
        if self.prev_fused:
            self.onsets.append([0.0, 0.0, 0])
        for o in self.onsets:
            j = o[2]
            dz = float(d[j])
            if not fused:
                lim = self.clip * math.sqrt(self.info[j])
                dz = max(-lim, min(lim, dz))
            o[0] += dz
            o[1] += self.info[j]
            o[2] += fused
        self.onsets = [o for o in self.onsets if o[2] < self.J]
        self.prev_fused = fused

    def evidence(self):
        """``{slot: (z, I)}`` of the onsets that have seen a sample."""
        return {o[2]: (o[0], o[1]) for o in self.onsets}


@pytest.mark.parametrize('J, p_reject, seed', [(8, 0.3, 0), (8, 0.05, 1), (16, 0.6, 2), (256, 0.02, 3),
                                                (256, 0.0, 4), (256, 0.001, 6), (5, 0.9, 5)])
def test_the_bank_is_its_definition_at_every_step_on_random_patterns(J, p_reject, seed):
    """
    Two implementations that must agree (1e-10): :class:`OnsetBank` against the onsets written
    out, at every step of random fused / rejected patterns with resets (the fast path, the
    irregular countdown, its expiry, a rejected first sample, runs of rejections); ``evidence``,
    ``log_bf`` (both its paths) and ``posterior`` (both) against :func:`onset_evidence` of the
    reference's sums.
    """
    rng = np.random.default_rng(seed)
    info = rng.uniform(0.2, 3.0, J)
    tau = 0.7
    bank, ref = faults.OnsetBank(info, tau), _ReferenceBank(info)
    steps = 6 * J + 40
    resets = set(rng.choice(steps, size=2, replace=False).tolist())
    fast = 0
    for k in range(steps):
        if k in resets:
            bank.reset()
            ref.reset()
        fused = bool(rng.random() >= p_reject)
        d = rng.standard_normal(J) * np.sqrt(info) * (6.0 if not fused else 1.0)   # rejected ones clip
        fast += fused and bank.n == J and not bank._irregular
        bank.step(d, fused)
        ref.step(d, fused)
        want = ref.evidence()
        got = bank.evidence()
        if not want:
            assert got is None and bank.log_bf() is None
            continue
        z, I, j0 = got
        assert sorted(want) == list(range(j0, j0 + len(z))), k
        wz = np.array([want[j][0] for j in sorted(want)])
        wI = np.array([want[j][1] for j in sorted(want)])
        np.testing.assert_allclose(z, wz, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(I, wI, rtol=1e-10)
        lbf_want, mean_want, var_want = faults.onset_evidence(wz, wI, tau)
        lbf, j1 = bank.log_bf()
        assert j1 == j0
        np.testing.assert_allclose(lbf, lbf_want, rtol=1e-10, atol=1e-10)
        mean, var = bank.posterior()
        np.testing.assert_allclose(mean, mean_want, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(var, var_want, rtol=1e-10)
    if J * p_reject < 0.5:
        assert fast > 0                                      # the fast path was exercised


@pytest.mark.parametrize('z, info, tau', [(0.0, 1.0, 0.5), (3.0, 9.1, 0.6), (-12.0, 40.0, 0.3), (2.0, 0.05, 2.0)])
def test_the_onset_evidence_is_the_conjugate_marginal_likelihood(z, info, tau):
    """
    ``onset_evidence`` against numerical integration over b ~ N(0, tau^2) of z ~ N(b I, I) (a
    general information, not the window's I = n): the Bayes factor against b = 0, the
    posterior mean and variance.
    """
    from scipy import integrate, stats
    like = lambda b: stats.norm.pdf(z, info * b, math.sqrt(info)) * stats.norm.pdf(b, 0.0, tau)  # noqa: E731
    c = z / info if info > 1.0 else 0.0
    lo, hi = c - 14 * tau, c + 14 * tau
    m0 = integrate.quad(like, lo, hi, epsabs=1e-15, epsrel=1e-11, limit=200)[0]
    m1 = integrate.quad(lambda b: b * like(b), lo, hi, epsabs=1e-15, epsrel=1e-11, limit=200)[0] / m0
    m2 = integrate.quad(lambda b: b * b * like(b), lo, hi, epsabs=1e-15, epsrel=1e-11, limit=200)[0] / m0
    lbf, mean, var = faults.onset_evidence(z, info, tau)
    assert float(lbf) == pytest.approx(math.log(m0 / stats.norm.pdf(z, 0.0, math.sqrt(info))), abs=1e-8)
    assert float(mean) == pytest.approx(m1, abs=1e-9) and float(var) == pytest.approx(m2 - m1 * m1, rel=1e-7)


def _paper_a_rows():
    eng = FusionEngine(_cfg())
    return eng, eng.matched, eng.model.mast.T


def _by_hand(m, T, window, bank, prior, onset_prior):
    """The mixture's (term, total probability) by Bayes' rule written out (exact Bayes factors, no clip)."""
    total, n = window
    tau_s, tau_b, a = 2.0 * m.k[0], 2.0 * m.k[0] / m.a[0], m.a[0]
    ev = bank.evidence()
    logs, terms = [], []
    if n > 0:
        lw, mw, vw = faults.bias_evidence(total, n, tau_s)
        u = T @ m.response(0, n)
        logs.append(math.log(prior) + lw)
        terms.append((mw * mw + vw) / (a * a) * np.outer(u, u))
    slots = 0
    if ev is not None:
        z, I, j0 = ev
        slots = len(z)
        lbf, mean, var = faults.onset_evidence(z, I, tau_b)
        for idx in range(slots):
            u = T @ m.response(0, j0 + idx)
            logs.append(math.log(onset_prior) + float(lbf[idx]))
            terms.append(float(mean[idx] ** 2 + var[idx]) * np.outer(u, u))
    logs.append(math.log(1.0 - prior - onset_prior * slots))      # no bias
    top = max(logs)
    ws = np.exp(np.array(logs) - top)
    ws /= ws.sum()
    w = float(ws[:-1].sum())
    term = sum((wi * t for wi, t in zip(ws[:-1], terms)), np.zeros((6, 6)))
    return term, w


def _random_bank(m, rng, scale):
    bank = faults.OnsetBank(m.onset_info[0], 2.0 * m.k[0] / m.a[0])
    sig = np.sqrt(m.onset_info[0])
    steps = int(rng.integers(1, 400))
    for _ in range(steps):
        bank.step(rng.standard_normal(sig.size) * sig * scale, bool(rng.random() > 0.05))
    return bank


def test_the_early_exit_never_skips_a_total_probability_of_0_1_and_the_term_is_bayes_rule():
    """
    The upper bound before the weights (every onset at the best one's Bayes factor) is an upper
    bound: over random banks and windows near the threshold, a case left without a term has an
    exact total probability < 0.1, one with a term has the exact total (>= 0.1) and the exact
    mixture term, slot j along ``T U_j e_r``; the total is never below the window's alone.
    """
    eng, m, T = _paper_a_rows()
    rng = np.random.default_rng(11)
    entered = skipped = 0
    for case in range(300):
        bank = _random_bank(m, rng, float(rng.choice([1.0, 1.3, 1.6, 2.0])))
        n = int(rng.integers(0, 300))
        total = float(rng.normal(0.0, 1.0) * math.sqrt(max(n, 1)) * rng.choice([1.0, 1.5, 2.5, 3.5])) if n else 0.0
        term, w = faults._mixture_term(m, 0, (total, n), 1e-3, T, bank, 1e-5)
        want_term, want_w = _by_hand(m, T, (total, n), bank, 1e-3, 1e-5)
        if term is None:
            assert want_w < 0.1, case
            skipped += 1
        else:
            entered += 1
            assert w == pytest.approx(want_w, rel=1e-9) and w >= 0.1
            np.testing.assert_allclose(term, want_term, rtol=1e-8, atol=1e-12 * np.abs(want_term).max())
        if n:
            alone = faults.bias_weight(faults.bias_evidence(total, n, 2.0 * m.k[0])[0], 1e-3)
            assert want_w >= alone * (1 - 1e-12)
    assert entered >= 20 and skipped >= 20


def test_the_onset_outputs_row_j_is_the_response_after_j_fused_samples():
    """``onset_outputs`` row j is ``T U_j e_r`` (row 0: no response), the slot a bank's evidence names."""
    eng, m, T = _paper_a_rows()
    U = m.onset_outputs(0, T)
    assert np.all(U[0] == 0.0)
    for j in (1, 2, 3, 17, 255):
        np.testing.assert_allclose(U[j], T @ m.response(0, j), rtol=1e-12, atol=0)
    x = np.zeros(16)
    k_r = m.U[:, 0] - m.A @ m.U[:, 0]
    for j in range(1, 6):
        x = m.A @ x + k_r
        np.testing.assert_allclose(U[j], T @ x, rtol=1e-10, atol=1e-16)


# --------------------------------------------------------------------------------------------
# the engine


def test_no_onset_prior_or_no_fault_prior_builds_no_bank():
    """``fault_onset_prior`` 0, or ``fault_prior`` 0: no bank, no onset statistics (the window alone / nothing)."""
    for keys in ({'filter__fault_onset_prior': 0.0}, {'filter__fault_prior': 0.0}):
        eng = FusionEngine(_cfg(**keys))
        assert eng.onset_prior == 0.0 and eng.monitors['laser'].onsets == []
    eng = FusionEngine(_cfg())
    assert eng.onset_prior == 1e-5 and len(eng.monitors['laser'].onsets) == 1


def _clean_engine(seed: int, sets: int = 300, **keys):
    eng = FusionEngine(_cfg(**keys))
    rng = np.random.default_rng(seed)
    sig = np.sqrt(np.diag(eng.model.R))
    for k in range(sets):
        _feed(eng, k, eng.model.meas.z0 + sig * rng.standard_normal(9))
    return eng, rng, sig


def test_a_missing_marker_restarts_the_bank():
    """A set with a camera marker missing (the onset statistics are the complete set's) restarts the laser's bank."""
    eng, rng, sig = _clean_engine(0)
    bank = eng.monitors['laser'].onsets[0]
    assert bank.n == bank.z.size
    _feed(eng, 300, eng.model.meas.z0 + sig * rng.standard_normal(9), markers=(0, 2))
    _feed(eng, 301, eng.model.meas.z0 + sig * rng.standard_normal(9))   # (releases 300, then 301)
    assert bank.n == 2 and bank.first == 1


# regression test: failed on 646b79e (the review), fixed in the commit after it
def test_a_set_without_the_laser_restarts_the_bank():
    """
    docs/failure_behaviour.md: "a set with a component absent or a sensor excluded restarts the
    bank".  A set with the laser part absent (the camera fused alone: the state moved, the
    laser's onsets did not) must restart it as a missing marker does; on 646b79e the laser's
    monitor is not observed on that set and its bank carries on, its lags now wrong.
    """
    eng, rng, sig = _clean_engine(0)
    bank = eng.monitors['laser'].onsets[0]
    assert bank.n == bank.z.size
    _feed(eng, 300, eng.model.meas.z0 + sig * rng.standard_normal(9), laser=False)
    evs = _feed(eng, 301, eng.model.meas.z0 + sig * rng.standard_normal(9))
    assert [e.dof['laser'] for e in evs] == [0, 3]                      # set 300 was fused camera-only
    assert bank.n <= 2


def test_the_banks_restart_at_the_lasers_alarm_and_stay_empty_while_it_is_excluded():
    """A 10-sigma range bias: at the alarm the laser's bank restarts, stays empty while excluded, refills after re-admission."""
    eng = FusionEngine(_cfg())
    rng = np.random.default_rng(2)
    sig = np.sqrt(np.diag(eng.model.R))
    bank = eng.monitors['laser'].onsets[0]
    faulted_seen = readmitted = False
    for k in range(1000):
        z = eng.model.meas.z0 + sig * rng.standard_normal(9)
        if 300 <= k < 500:
            z[7] += 10 * RANGE_SIGMA
        _feed(eng, k, z)
        if 'laser' in eng.faults():
            faulted_seen = True
            assert bank.n == 0 and eng.monitors['laser']._onset_pending is None
            assert 'laser: y bias' not in eng.hypotheses
        elif faulted_seen:
            readmitted = True
    assert faulted_seen and readmitted and bank.n > 100


def test_the_lasers_bank_restarts_while_the_camera_is_excluded():
    """A camera bias excludes the camera: the laser's onset statistics (the complete set's) are off, its bank empty."""
    eng = FusionEngine(_cfg())
    rng = np.random.default_rng(4)
    sig = np.sqrt(np.diag(eng.model.R))
    bank = eng.monitors['laser'].onsets[0]
    seen = 0
    for k in range(450):
        z = eng.model.meas.z0 + sig * rng.standard_normal(9)
        if k >= 300:
            z[0] += 40.0 * sig[0]                 # a 40-sigma x1 bias
        _feed(eng, k, z)
        if 'camera' in eng.faults():
            seen += 1
            assert bank.n == 0
    assert seen > 10


def _outlier_run(size: float, seed: int, **keys):
    """Clean paper_a sets, one camera x1 outlier of ``size`` noise sigmas at set 350: the sets carrying a hypothesis, the outputs."""
    eng = FusionEngine(_cfg(**keys))
    rng = np.random.default_rng(seed)
    sig = np.sqrt(np.diag(eng.model.R))
    carried, outputs = [], []
    for k in range(500):
        z = eng.model.meas.z0 + sig * rng.standard_normal(9)
        if k == 350:
            z[0] += size * sig[0]
        for ev in _feed(eng, k, z):
            outputs.append(ev)
        if k >= 350 and eng.hypotheses:
            carried.append(k)
    return eng, carried, outputs


# regression test: failed on 646b79e (the review), fixed in the commit after it
@pytest.mark.parametrize('seed', [1, 2])
def test_a_gate_rejected_camera_outlier_makes_no_laser_bias_hypothesis(seed):
    """
    One 100-sigma outlier on a camera coordinate, rejected by the camera's gate (the laser fused):
    "an outlier the gate took out is not a bias".  With the window alone no set carries a
    hypothesis; with the onsets, on 646b79e, the laser's bank adds the camera outlier's whole
    projection (the fused flag is the laser's only, so nothing is clipped) and the published
    covariance carries a laser range bias hypothesis at probability 1 for ~200 sets (max element
    ~300 times the filter's own).  Asked: no more sets with a hypothesis than the window alone, + 2.
    """
    eng, carried, _ = _outlier_run(100.0, seed)
    assert eng.est.rejections['camera'] >= 1 and eng.est.rejections['laser'] == 0 and not eng.faults()
    _, carried_window, _ = _outlier_run(100.0, seed, filter__fault_onset_prior=0.0)
    assert len(carried) <= len(carried_window) + 2, (len(carried), len(carried_window))


# regression test: failed on 646b79e (the review), fixed in the commit after it
def test_every_published_covariance_is_finite_after_a_huge_rejected_camera_value():
    """
    A finite but absurd camera coordinate (1e153 noise sigmas; :mod:`messages` accepts any finite
    value), rejected by the gate: every output published is finite (the integrity check's
    promise).  On 646b79e the onset sum's square overflows, the weights are inf - inf = NaN, and
    255 outputs are published with a NaN covariance (the term is added after the integrity check).
    """
    _, _, outputs = _outlier_run(1e153, 1)
    published = [ev.output for ev in outputs if ev.output is not None]
    assert len(published) >= 450
    assert all(np.isfinite(o.error_cov).all() and math.isfinite(o.sigma_length_m) for o in published)


# regression test: failed on 646b79e (the review), fixed in the commit after it
def test_a_non_finite_onset_statistic_does_not_silence_the_window():
    """
    A bank that took a non-finite statistic (a NaN innovation the filter did not fuse) must not
    take the window hypothesis with it: the docstring's "the total never falls below the window's
    alone".  On 646b79e the NaN stays in the bank for 256 fused samples and ``_mixture_term``'s
    bound compares NaN: no term at all, the window's (here at probability ~1) included.
    """
    eng, m, T = _paper_a_rows()
    bank = faults.OnsetBank(m.onset_info[0], 2.0 * m.k[0] / m.a[0])
    rng = np.random.default_rng(5)
    sig = np.sqrt(m.onset_info[0])
    for _ in range(300):
        bank.step(rng.standard_normal(sig.size) * sig, True)
    d = rng.standard_normal(sig.size) * sig
    d[:5] = np.nan
    bank.step(d, False)
    for _ in range(10):
        bank.step(rng.standard_normal(sig.size) * sig, True)
    window = (60.0, 100)                                    # 6 sigma of steady evidence
    alone = faults.bias_weight(faults.bias_evidence(*window, 2.0 * m.k[0])[0], 1e-3)
    assert alone > 0.99
    term, weights = faults.bias_covariance(m, [window], 1e-3, T, [0], [bank], 1e-5)
    assert term is not None and np.isfinite(term).all() and weights['y bias'] >= alone * (1 - 1e-9)


# regression test: failed on 646b79e (the review), fixed in the commit after it
def test_the_window_and_the_onsets_are_weighed_by_the_same_rule_at_large_evidence():
    """
    Bayes' rule is invariant to a common factor, so nothing need be clipped once the largest log
    Bayes factor is subtracted; 646b79e clips the window's at 700 but not the onsets': with a
    window at log B 1000 and an onset at ~800 the window gets e^-100 of its weight and the term
    goes along the onset's response.  Asked: the exact mixture.
    """
    eng, m, T = _paper_a_rows()
    tau_b = 2.0 * m.k[0] / m.a[0]
    bank = faults.OnsetBank(m.onset_info[0], tau_b)
    bank.step(np.zeros(m.onset_info.shape[1]), True)
    bank.step(np.zeros(m.onset_info.shape[1]), True)               # slots 1, 2 in use
    _, I, _ = bank.evidence()
    d0 = 1.0 + I[0] * tau_b ** 2
    bank.z[1] = math.sqrt((800.0 + 0.5 * math.log(d0)) * 2.0 * d0) / tau_b    # slot 1 at log B = 800
    n = 2000
    tau_s = 2.0 * m.k[0]
    dn = 1.0 + n * tau_s ** 2
    total = math.sqrt((1000.0 + 0.5 * math.log(dn)) * 2.0 * dn) / tau_s       # window at log B = 1000
    assert faults.bias_evidence(total, n, tau_s)[0] == pytest.approx(1000.0, rel=1e-9)
    term, w = faults._mixture_term(m, 0, (total, n), 1e-3, T, bank, 1e-5)
    want_term, want_w = _by_hand(m, T, (total, n), bank, 1e-3, 1e-5)
    assert w == pytest.approx(want_w, rel=1e-9)
    np.testing.assert_allclose(term, want_term, rtol=1e-6, atol=1e-12 * np.abs(want_term).max())


def _outliers_in_half_the_frames(seed: int, **keys) -> int:
    """Clean paper_a sets, then random-sign 10-sigma outliers on a random camera coordinate in half the frames: the sets carrying a hypothesis."""
    eng = FusionEngine(_cfg(**keys))
    rng = np.random.default_rng(seed)
    sig = np.sqrt(np.diag(eng.model.R))
    on = 0
    for k in range(800):
        z = eng.model.meas.z0 + sig * rng.standard_normal(9)
        if k >= 300 and rng.random() < 0.5:
            z[int(rng.integers(0, 6))] += rng.choice([-1.0, 1.0]) * 10.0 * sig[0]
        _feed(eng, k, z)
        on += k >= 300 and bool(eng.hypotheses)
    assert eng.est.rejections['camera'] > 100 and not eng.faults()
    return on


# regression test: failed on 646b79e (the review), fixed in the commit after it
def test_camera_outliers_in_half_the_frames_make_no_laser_bias_hypothesis():
    """
    The failure_behaviour page's case 4b (10-sigma camera outliers in half the frames, the gate
    rejecting them, the laser clean): the laser's range bias hypothesis stays out of the published
    covariance as with the window alone (+ 1 % of the sets).  On 646b79e it is in at ~1/3 of the
    sets (each rejected camera part's innovation is taken whole as the laser's evidence); clipping
    those to 3 sigma still leaves ~6 %.
    """
    with_onsets = _outliers_in_half_the_frames(7)
    window = _outliers_in_half_the_frames(7, filter__fault_onset_prior=0.0)
    assert with_onsets <= window + 5, (with_onsets, window)
