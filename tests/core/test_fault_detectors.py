"""
The fault detectors (core/faults.py) on synthetic whitened innovations of known statistics:
run lengths against Siegmund's approximation, the false-alarm rate of the shipped thresholds
over 100 h of 20 Hz data per sensor, steps and ramps detected, the rejection-run test, the
recovery test, random-sign outliers left to the gate.  Every RNG is seeded.
"""

import math

import numpy as np
import pytest
from scipy.stats import chi2

from insar_metrology.core.config import FilterConfig
from insar_metrology.core.kalman import ChiSquareGate
from insar_metrology.core import faults
from insar_metrology.core.faults import (Cusum, FaultSettings, SensorMonitor, WindowedNis, cusum_threshold,
                                         ramp_onset, siegmund_arl, whiten)
from insar_metrology.offline.faults import false_alarm_rate

SETTINGS = FaultSettings.from_config(FilterConfig())
GATE = {d: ChiSquareGate(0.9999).threshold(d) for d in (3, 6)}      # the default per-sample gate


def _first_alarms(k: float, h: float, delta: float, streams: int, seed: int, max_steps: int = 20000) -> np.ndarray:
    """Run length to the first alarm of one-component two-sided CUSUMs on N(delta, 1), per stream."""
    rng = np.random.default_rng(seed)
    cus = Cusum(1, k, h, streams)
    first = np.full(streams, -1)
    for n in range(1, max_steps + 1):
        hit = cus.step(delta + rng.standard_normal((streams, 1)))[:, 0] & (first < 0)
        first[hit] = n
        if (first > 0).all():
            break
    assert (first > 0).all()
    return first


def test_siegmund_formula_reference_values():
    # ARL0 = (exp(2kb) - 2kb - 1) / (2k^2), b = h + 1.166: k = 0.5, h = 4 -> b = 5.166
    assert siegmund_arl(0.5, 4.0) == pytest.approx((math.exp(5.166) - 5.166 - 1) / 0.5, rel=1e-12)
    assert siegmund_arl(0.5, 4.0, 0.5) == pytest.approx(5.166 ** 2, rel=1e-12)       # D = 0: b^2
    assert siegmund_arl(1.0, 8.6, 3.0) == pytest.approx((math.exp(-4 * 9.766) + 4 * 9.766 - 1) / 8, rel=1e-12)
    # the shipped default: 18 one-sided statistics (camera 12, laser 6), 1 alarm per 10 h at 20 Hz
    # with a margin of 10: h = 8.52 for k = 1, rounded up to 8.6
    h = cusum_threshold(1.0, 720000 * 10, statistics=18)
    assert h == pytest.approx(8.52, abs=0.01) and SETTINGS.h >= h
    assert siegmund_arl(1.0, SETTINGS.h) > 18 * 720000 * 10


@pytest.mark.parametrize('k, h, delta', [(0.5, 4.0, 0.0), (1.0, 3.0, 0.0), (1.0, 8.6, 3.0), (0.5, 5.0, 2.0)])
def test_measured_run_lengths_agree_with_siegmund(k, h, delta):
    """Two-sided: 1 / ARL = 1 / ARL(+) + 1 / ARL(-), each side by Siegmund; mean within 10 %."""
    predicted = 1.0 / (1.0 / siegmund_arl(k, h, delta) + 1.0 / siegmund_arl(k, h, -delta))
    runs = _first_alarms(k, h, delta, streams=4000, seed=int(10 * k + h + delta))
    se = runs.std() / math.sqrt(runs.size)
    # (Siegmund's approximation is within ~8 % at h = 3, better at larger h)
    assert abs(runs.mean() - predicted) <= max(0.10 * predicted, 4 * se), (runs.mean(), predicted)


def test_false_alarm_rate_of_the_defaults_on_100_hours_per_sensor():
    """Clean N(0, I) at the defaults, 100 h at 20 Hz for each sensor: goal <= 1 alarm per 10 h."""
    total, predicted, samples = 0, 0.0, 100 * 720000 // 10
    for dim, seed in ((3, 1), (6, 2)):
        fa = false_alarm_rate(SETTINGS, dim, samples, streams=2000, seed=seed)
        assert fa['samples'] >= samples
        total += fa['cusum'] + fa['window']
        predicted += fa['siegmund']
    # Siegmund predicts 0.86 CUSUM alarms over the 2 x 100 h (camera 0.57, laser 0.29): 0.09 per
    # 10 h of both sensors; the goal allows 10 over these 100 h of both sensors
    assert predicted < 1.0
    assert total <= 5, total


def test_windowed_nis_false_alarm_rate_matches_chi2_at_a_loose_level():
    """Non-overlapping windows of N(0, I_3): the alarm fraction is the chi^2 tail probability."""
    rng = np.random.default_rng(3)
    pfa, window, windows = 0.01, 20, 20000
    alarms = 0
    for _ in range(windows):
        w = WindowedNis(window, pfa)
        for e in rng.standard_normal((window, 3)):
            hit = w.step(float(e @ e), 3)
        alarms += hit
    se = math.sqrt(pfa * (1 - pfa) / windows)
    assert abs(alarms / windows - pfa) <= 4 * se, alarms / windows
    assert w.threshold(60) == pytest.approx(chi2.isf(pfa, 60), rel=1e-12)


def _monitor_delay(sensor: str, component: int, step: float, ramp: float, seed: int, limit: int = 400) -> tuple[int, str]:
    """
    Samples from the onset to the fault (0: the onset sample itself) and the reason; -1 if not
    flagged.  Also checks the lock-out guard's side: the run of consecutive gate rejections
    never reaches the guard's count before the sample that is flagged.
    """
    rng = np.random.default_rng(seed)
    dim = 3 if sensor == 'laser' else 6
    mon = SensorMonitor(sensor, SETTINGS)
    for _ in range(200):                                    # clean samples first
        e = rng.standard_normal(dim)
        assert mon.observe(e, None, e @ e <= GATE[dim]) == ''
    rejections = 0
    for n in range(limit):
        e = rng.standard_normal(dim)
        e[component] += step + ramp * n
        gated = e @ e <= GATE[dim]
        if mon.observe(e, None, gated) == 'fault':
            return n, mon.reason
        rejections = 0 if gated else rejections + 1
        assert rejections < SETTINGS.run_length, 'the guard would act on unflagged data'
    return -1, mon.reason


@pytest.mark.parametrize('sensor, component', [('laser', 0), ('laser', 1), ('laser', 2), ('camera', 0), ('camera', 5)])
@pytest.mark.parametrize('size', [3.0, 4.0, 5.0, 6.0, 10.0])
def test_steps_of_3_to_10_sigma_are_flagged_before_the_lockout_guard_acts(sensor, component, size):
    """
    Every step >= 3 sigma on any component is flagged within 15 samples (0.75 s at 20 Hz), and
    never after a run of gate rejections long enough for the lock-out guard to act: by the CUSUM
    while the gate lets samples in (delay ~ Siegmund's), by the rejection run when it does not.
    """
    delays = []
    for seed in range(40):
        n, reason = _monitor_delay(sensor, component, size, 0.0, seed)
        assert 0 <= n <= 15, (seed, n)
        assert reason.startswith(f'{sensor}: '), reason
        delays.append(n + 1)                                  # samples including the onset one
    if size == 3.0:                                          # the gate admits most: the CUSUM's delay
        predicted = siegmund_arl(SETTINGS.k, SETTINGS.h, size)
        assert np.mean(delays) <= predicted + 1.5, (np.mean(delays), predicted)
    if size == 10.0:                                         # every sample rejected: the rejection run
        assert set(delays) == {SETTINGS.run_length}


@pytest.mark.parametrize('rate', [0.05, 0.2, 1.0])
def test_ramps_are_flagged_as_the_cusum_predicts(rate):
    """
    A ramp of ``rate`` sigma per sample: the CUSUM crosses h near sum_n (rate n - k) = h; once
    the ramp is past the gate (~5 sigma) the rejection run flags it within the guard's count.
    """
    n_pred = next(n for n in range(1, 10000) if sum(max(rate * i - SETTINGS.k, 0.0) for i in range(n)) > SETTINGS.h)
    bound = max(1.5 * n_pred + 5, 5.0 / rate + SETTINGS.run_length)
    for seed in range(20):
        n, reason = _monitor_delay('laser', 1, 0.0, rate, seed, limit=2000)
        assert 0 <= n <= bound, (n, n_pred, reason)


def test_a_cusum_alarm_names_the_sensor_the_test_and_the_component():
    n, reason = _monitor_delay('laser', 1, 3.0, 0.0, seed=5)
    assert n >= 0 and reason.startswith('laser: cusum y+ (g = ') and reason.endswith(' > h = 8.6)'), reason
    n, reason = _monitor_delay('camera', 3, -3.0, 0.0, seed=5)
    assert n >= 0 and reason.startswith('camera: cusum y2- (g = '), reason


def test_rejection_run_fires_at_the_lockout_count_on_a_consistent_sign():
    mon = SensorMonitor('laser', SETTINGS)
    e = np.array([0.3, 8.0, -0.2])                           # rejected by the gate every time
    events = [mon.observe(e * (1 + 0.01 * i), None, False) for i in range(SETTINGS.run_length)]
    assert events == [''] * (SETTINGS.run_length - 1) + ['fault']
    assert mon.reason == 'laser: rejection run: 10 gate rejections in a row, x+ throughout'
    # random signs in every component (outliers): no fault however long the run
    mon = SensorMonitor('laser', SETTINGS)
    for i in range(50):
        s = np.array([1.0, -1.0, 1.0]) * (-1) ** i
        assert mon.observe(10.0 * s, None, False) == ''


def test_random_sign_outliers_at_50_percent_are_left_to_the_gate():
    """10-sigma outliers of random sign on every component, half the samples: no fault."""
    rng = np.random.default_rng(404)
    for sensor, dim in (('laser', 3), ('camera', 6)):
        mon = SensorMonitor(sensor, SETTINGS)
        for _ in range(20000):
            e = rng.standard_normal(dim)
            if rng.random() < 0.5:
                e += 10.0 * rng.choice([-1.0, 1.0], dim)
            assert mon.observe(e, None, e @ e <= GATE[dim]) == ''


def test_recovery_after_the_recovery_window_of_clean_samples_and_not_before():
    rng = np.random.default_rng(8)
    mon = SensorMonitor('laser', SETTINGS)
    bias = np.array([0.0, 4.0, 0.0])
    events = [mon.observe(rng.standard_normal(3) + bias, None, True) for _ in range(30)]
    assert 'fault' in events and mon.faulted
    for _ in range(1000):                                     # the bias goes on: never re-admitted
        e = rng.standard_normal(3) + bias
        assert mon.observe(e, None, e @ e <= GATE[3]) == ''
    for _ in range(SETTINGS.run_length):                      # (a rejection run: the count restarts)
        assert mon.observe(bias * 3, None, False) == ""
    assert mon.faulted and mon.recoveries == 0
    events = []
    for _ in range(SETTINGS.recovery_window):                 # the fault ends
        e = rng.standard_normal(3)
        events.append(mon.observe(e, None, e @ e <= GATE[3]))
    assert events == [''] * (SETTINGS.recovery_window - 1) + ['recovered']
    assert not mon.faulted and mon.reason == '' and mon.recoveries == 1 and mon.alarms == 1


def test_recovery_counts_the_samples_inside_the_gate_and_a_rejection_run_restarts_it():
    mon = SensorMonitor('laser', SETTINGS)
    big = np.array([0.0, 9.0, 0.0])
    for _ in range(SETTINGS.run_length):
        mon.observe(big, None, False)
    assert mon.faulted
    for i in range(SETTINGS.recovery_window - 1):
        assert mon.observe(np.zeros(3), None, True) == ''
        assert mon.observe(big * (-1) ** i, None, False) == ''   # random-sign outliers: not counted
    for _ in range(SETTINGS.run_length):                          # a consistent rejection run: restart
        assert mon.observe(big, None, False) == ''
    for i in range(SETTINGS.recovery_window - 1):
        assert mon.observe(np.zeros(3), None, True) == ''
    assert mon.observe(np.zeros(3), None, True) == 'recovered'
    assert mon.alarms == 1 and mon.recoveries == 1


def test_absent_components_hold_their_statistics():
    cus = Cusum(2, 0.5, 4.0)
    cus.step(np.array([2.0, 2.0]))
    cus.step(np.array([9.0, 9.0]), present=np.array([True, False]))
    np.testing.assert_array_equal(cus.pos, [[1.5 + 8.5, 1.5]])
    np.testing.assert_array_equal(cus.neg, [[0.0, 0.0]])


def test_whiten_is_the_inverse_cholesky_factor():
    rng = np.random.default_rng(1)
    for m in (1, 3, 6):
        A = rng.standard_normal((m, m))
        S = A @ A.T + m * np.eye(m)
        nu = rng.standard_normal(m)
        e = whiten(nu, S)
        np.testing.assert_allclose(np.linalg.cholesky(S) @ e, nu, rtol=1e-12, atol=1e-12)
        assert e @ e == pytest.approx(nu @ np.linalg.solve(S, nu), rel=1e-12)      # the NIS


def test_settings_and_inputs_are_checked():
    with pytest.raises(ValueError, match='sensor must be one of'):
        SensorMonitor('radar', SETTINGS)
    with pytest.raises(ValueError, match='Cusum needs'):
        Cusum(3, 1.0, 0.0)
    with pytest.raises(ValueError, match='WindowedNis needs'):
        WindowedNis(0, 1e-3)


def test_consistent_before_needs_half_a_recovery_window_of_consistent_samples_before_the_time():
    """The isolation test: the last recovery_window gated samples before t, against chi^2."""
    rng = np.random.default_rng(21)
    clean, inflated = SensorMonitor('laser', SETTINGS), SensorMonitor('laser', SETTINGS)
    n = SETTINGS.recovery_window
    for i in range(2 * n):
        e = rng.standard_normal(3)
        clean.observe(e, None, True, t=float(i))
        inflated.observe(1.5 * e if i < n else e, None, True, t=float(i))   # 2.25x variance, then clean
    assert clean.consistent_before(2.0 * n, SETTINGS.isolation_pfa)
    assert not clean.consistent_before(n / 2 - 1.0, SETTINGS.isolation_pfa)   # too few samples before
    assert not inflated.consistent_before(float(n), SETTINGS.isolation_pfa)   # before n: inflated
    # gate-rejected samples are not evidence either way
    mon = SensorMonitor('laser', SETTINGS)
    for i in range(n):
        mon.observe(np.array([0.0, 30.0, 0.0]) * (-1) ** i, None, False, t=float(i))
    assert not mon.consistent_before(float(n), SETTINGS.isolation_pfa)


def test_consistent_before_counts_gate_rejections_against_the_binomial_of_clean_data():
    """
    More gate rejections in the window than clean data gives at the isolation pfa (binomial,
    100 samples at the 0.9999 gate's 1e-4: P(>= 2) = 4.9e-5 <= 1e-3 < P(>= 1) = 0.01, so at
    most 1) and the sensor is not shown consistent: a bias the gate rejects for a few samples
    and the filter then absorbs shows first in the other sensor's innovations (paper A's range
    at 10 sigma, seed 5: the camera was blamed before this rule).
    """
    from scipy.stats import binom
    assert SETTINGS.gate_pfa == pytest.approx(1e-4)
    assert binom.sf(1, 100, 1e-4) <= SETTINGS.isolation_pfa < binom.sf(0, 100, 1e-4)
    rng = np.random.default_rng(22)
    n = SETTINGS.recovery_window
    for rejected, ok in ((0, True), (1, True), (2, False), (5, False)):
        mon = SensorMonitor('laser', SETTINGS)
        for i in range(n + rejected):
            gated = i < n
            mon.observe(rng.standard_normal(3) if gated else np.array([0.0, 9.0, 0.0]), None, gated, t=float(i))
        assert mon.consistent_before(float(n + rejected), SETTINGS.isolation_pfa) is ok, rejected
    no_gate = SensorMonitor('laser', FaultSettings.from_config(FilterConfig(gate_enabled=False)))
    assert no_gate.settings.gate_pfa == 0.0 and no_gate._rejections_allowed(1e-3) == 0


def test_hold_keeps_the_sensor_in_as_suspect_until_its_recovery_test_passes():
    rng = np.random.default_rng(9)
    mon = SensorMonitor('laser', SETTINGS)
    bias = np.array([0.0, 4.0, 0.0])
    events = [mon.observe(rng.standard_normal(3) + bias, None, True) for _ in range(30)]
    assert 'fault' in events and mon.faulted
    reason = mon.hold()
    assert reason.startswith('laser: cusum y+') and mon.suspect == reason
    assert not mon.faulted and mon.reason == '' and mon.alarms == 0 and mon.unisolated_alarms == 1
    events = []
    for _ in range(SETTINGS.recovery_window):
        e = rng.standard_normal(3)
        events.append(mon.observe(e, None, e @ e <= GATE[3]))
    assert events[-1] == 'cleared' and 'fault' not in events and mon.suspect == ''
    assert events.count('cleared') == 1 and mon.recoveries == 0


# ---------------------------------------------------------------------------------------------- ramp onset
def _glr_brute(x):
    """ramp_onset written out: every onset j back, the step and ramp GLRs from their definitions."""
    n = len(x)
    step, ramp = [], []
    for j in range(1, n + 1):
        seg = [(m + 1, v) for m, v in enumerate(x[n - j:]) if v is not None]
        s = sum(v for _, v in seg)
        a = sum(w * v for w, v in seg)
        step.append(s * s / len(seg) if seg and s > 0 else 0.0)
        ramp.append(a * a / sum(w * w for w, _ in seg) if seg and a > 0 else 0.0)
    j_step = int(np.argmax(step)) + 1 if max(step) > 0 else 0
    j_ramp = int(np.argmax(ramp)) + 1 if max(ramp) > max(step) else 0
    return j_step, j_ramp


def test_ramp_onset_reference_values():
    """Noiseless: a ramp from zero 30 samples back is placed there; a step 30 back is a step."""
    assert ramp_onset([0.0] * 10 + [0.1 * i for i in range(1, 31)])[1] == 30
    assert ramp_onset([0.0] * 10 + [3.0] * 30) == (30, 0)
    assert ramp_onset([-1.0] * 5) == (0, 0)                 # nothing on the alarm's side
    assert ramp_onset([]) == (0, 0)


def test_ramp_onset_equals_the_glrs_written_out():
    """The one-pass sums against the definitions, with skipped (None) samples, 200 seeded series."""
    rng = np.random.default_rng(11)
    for _ in range(200):
        n = int(rng.integers(1, 60))
        x = rng.standard_normal(n) + np.where(np.arange(n) > n // 2, rng.uniform(0, 0.3) * np.arange(n), 0.0)
        x = [None if rng.random() < 0.15 else float(v) for v in x]
        got, want = ramp_onset(x), _glr_brute(x)
        assert got[1] == want[1] and (want[0] == 0 or got[0] == want[0]), (x, got, want)


def _onset_ratio(step, ramp, seed):
    """An alarm's onset estimate over the true samples since the change (laser y, 200 clean first)."""
    rng = np.random.default_rng(seed)
    mon = SensorMonitor('laser', SETTINGS)
    for _ in range(200):
        e = rng.standard_normal(3)
        mon.observe(e, None, e @ e <= GATE[3])
    for n in range(5000):
        e = rng.standard_normal(3)
        e[1] += step + ramp * n
        if mon.observe(e, None, e @ e <= GATE[3]) == 'fault':
            assert mon.rollback_samples >= mon.onset_samples
            return mon.rollback_samples / (n + 1)
    raise AssertionError('not flagged')


@pytest.mark.parametrize('rate', [0.01, 0.05, 0.2])
def test_a_ramp_alarm_places_its_onset_near_the_ramp_start(rate, monkeypatch):
    """
    The CUSUM's last zero is late for a ramp (its mean crosses k only later): the onset moves
    back to the ramp's.  Median over 40 seeds of onset / true samples since the start >= 0.75
    (measured 0.85-0.93), where the CUSUM's age alone gives <= 0.6 (measured 0.21-0.60).
    """
    ratios = [_onset_ratio(0.0, rate, seed) for seed in range(40)]
    assert np.median(ratios) >= 0.75, np.median(ratios)
    monkeypatch.setattr(faults, 'ramp_onset', lambda x: (0, 0))
    ages = [_onset_ratio(0.0, rate, seed) for seed in range(40)]
    assert np.median(ages) <= 0.65, np.median(ages)


def test_a_step_alarm_keeps_its_onset_at_the_step():
    """Steps of 3 sigma: the onset is the CUSUM's (median ratio 1, never ahead of it)."""
    ratios = [_onset_ratio(3.0, 0.0, seed) for seed in range(40)]
    assert 0.9 <= np.median(ratios) <= 1.1 and min(ratios) >= 0.5, ratios
