"""Kalman filter core: hand values, Joseph vs textbook, gating statistics, batched vs single,
RTS vs batch least squares, NEES/NIS consistency, steady-state Riccati."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.stats

from insar_metrology.core import kalman as kf
from insar_metrology.core.kalman import (
    BIAS, BIAS_ATT, BIAS_POS, MODE_AMPLITUDES, MODE_RATES, MODES, N_MODES, N_STATE,
    ChiSquareGate, LockoutGuard, chi2_band, is_spd, mode_amplitude, mode_rate, nees, nis,
    predict, predict_batch, riccati_step, rts_smooth, rts_smooth_batch, steady_state_covariance,
    symmetrise, update, update_batch, update_standard,
)

BATCH_TOL = 1e-12            # batched vs single-run agreement (relative to the value's scale)
BINOMIAL_SIGMAS = 4.0        # width of the binomial acceptance band of the gate test


# ---------------------------------------------------------------------------------------------
# test systems
# ---------------------------------------------------------------------------------------------
def oscillator_system(dt_s=0.1, f_hz=0.5, xi=0.05, q_rate=1e-3, q_bias=1e-5, r_m=0.05):
    """
    Damped oscillator (paper A eq. 10 form) plus a random-walk bias, seen as position + bias and
    as bias alone.  State [amplitude m, rate m/s, bias m]; returns Phi, Q, H, R, P0.
    """
    w = 2.0 * np.pi * f_hz
    F = np.array([[0.0, 1.0], [-w * w, -2.0 * xi * w]])
    Phi = scipy.linalg.block_diag(scipy.linalg.expm(F * dt_s), 1.0)
    Q = np.diag([1e-6, q_rate, q_bias])
    H = np.array([[1.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    R = np.diag([r_m**2, (2.0 * r_m)**2])
    P0 = np.diag([1.0, 1.0, 0.1])
    return Phi, Q, H, R, P0


def random_spd(rng, n, scale=1.0, floor=0.1):
    A = rng.standard_normal((n, n))
    return scale * (A @ A.T / n + floor * np.eye(n))


def simulate(rng, Phi, Q, H, R, P0, n_steps, n_runs):
    """Truth and measurements of N runs of the linear model; shapes (K, N, n) and (K, N, m)."""
    n, m = Phi.shape[0], H.shape[0]
    x = rng.multivariate_normal(np.zeros(n), P0, size=n_runs)
    xs, zs = np.empty((n_steps, n_runs, n)), np.empty((n_steps, n_runs, m))
    for k in range(n_steps):
        if k > 0:
            x = x @ Phi.T + rng.multivariate_normal(np.zeros(n), Q, size=n_runs)
        xs[k] = x
        zs[k] = x @ H.T + rng.multivariate_normal(np.zeros(m), R, size=n_runs)
    return xs, zs


def run_filter_batch(zs, Phi, Q, H, R, P0):
    """Batched filter from x0 = 0, P0; returns filtered and predicted (K, N, ...) arrays, NIS."""
    n_steps, n_runs, _ = zs.shape
    n = Phi.shape[0]
    X, P = np.zeros((n_runs, n)), np.broadcast_to(P0, (n_runs, n, n)).copy()
    out = {k: [] for k in ('xf', 'Pf', 'xp', 'Pp', 'nis')}
    for k in range(n_steps):
        if k > 0:
            X, P = predict_batch(X, P, Phi, Q)
        out['xp'].append(X)
        out['Pp'].append(P)
        X, P, nis_k, _, _ = update_batch(X, P, zs[k], H, R)
        out['xf'].append(X)
        out['Pf'].append(P)
        out['nis'].append(nis_k)
    return {k: np.array(v) for k, v in out.items()}


# ---------------------------------------------------------------------------------------------
# named state slices (paper A eq. 7)
# ---------------------------------------------------------------------------------------------
def test_state_slices_follow_paper_a_eq7():
    idx = np.arange(N_STATE)
    assert N_STATE == 16 and N_MODES == 5
    assert idx[BIAS_POS].tolist() == [0, 1, 2]
    assert idx[BIAS_ATT].tolist() == [3, 4, 5]
    assert idx[BIAS].tolist() == list(range(6))
    assert idx[MODES].tolist() == list(range(6, 16))
    assert [mode_amplitude(i) for i in range(N_MODES)] == [6, 8, 10, 12, 14] == idx[MODE_AMPLITUDES].tolist()
    assert [mode_rate(i) for i in range(N_MODES)] == [7, 9, 11, 13, 15] == idx[MODE_RATES].tolist()
    with pytest.raises(IndexError, match='mode index 5'):
        mode_amplitude(5)


# ---------------------------------------------------------------------------------------------
# single-run predict / update: hand values
# ---------------------------------------------------------------------------------------------
def test_predict_hand_values_with_control_increment():
    dt = 0.5
    Phi = np.array([[1.0, dt], [0.0, 1.0]])
    Q = np.diag([0.01, 0.04])
    x, P = predict(np.array([1.0, 2.0]), np.array([[1.0, 0.5], [0.5, 2.0]]), Phi, Q,
                   u=np.array([0.0, 0.3]))
    np.testing.assert_allclose(x, [2.0, 2.3], rtol=0, atol=1e-15)
    # P' = Phi P Phi^T + Q by hand: [[1 + 2*0.5*0.5 + 0.25*2 + 0.01, 0.5 + 0.5*2], [., 2 + 0.04]]
    np.testing.assert_allclose(P, [[2.01, 1.5], [1.5, 2.04]], rtol=0, atol=1e-15)
    assert np.array_equal(P, P.T)


def test_update_scalar_hand_values():
    # P = 4, R = 1: S = 5, K = 0.8, x = 1 + 0.8 (3 - 1) = 2.6, P = 0.2^2 4 + 0.8^2 1 = 0.8
    res = update(np.array([1.0]), np.array([[4.0]]), np.array([3.0]), np.eye(1), np.eye(1))
    assert res.accepted and res.dim == 1
    np.testing.assert_allclose(res.x, [2.6], atol=1e-15)
    np.testing.assert_allclose(res.P, [[0.8]], atol=1e-15)
    np.testing.assert_allclose(res.S, [[5.0]], atol=1e-15)
    np.testing.assert_allclose(res.innovation, [2.0], atol=1e-15)
    assert res.nis == pytest.approx(0.8, abs=1e-15)          # 2^2 / 5


def test_gate_rejection_returns_prior_unchanged():
    x, P = np.array([1.0, -1.0]), np.diag([1.0, 2.0])
    H, R = np.array([[1.0, 0.0]]), np.eye(1)
    res = update(x, P, np.array([11.0]), H, R, gate=ChiSquareGate(0.99))   # NIS = 100 / 2 = 50
    assert not res.accepted
    assert res.nis == pytest.approx(50.0)
    assert np.array_equal(res.x, x) and np.array_equal(res.P, P)
    assert update(x, P, np.array([11.0]), H, R, gate=60.0).accepted        # a plain threshold


def test_masked_update_equals_deleting_rows():
    rng = np.random.default_rng(11)
    n, m = 5, 4
    x, P = rng.standard_normal(n), random_spd(rng, n)
    H, R = rng.standard_normal((m, n)), random_spd(rng, m, 0.1)
    z = rng.standard_normal(m)
    mask = np.array([True, False, True, False])
    z_nan = np.where(mask, z, np.nan)
    res = update(x, P, z_nan, H, R, mask=mask)
    ref = update(x, P, z[[0, 2]], H[[0, 2]], R[np.ix_([0, 2], [0, 2])])
    assert res.dim == 2
    np.testing.assert_allclose(res.x, ref.x, rtol=0, atol=1e-14)
    np.testing.assert_allclose(res.P, ref.P, rtol=0, atol=1e-14)
    empty = update(x, P, z_nan, H, R, mask=np.zeros(m, bool))
    assert empty.accepted and empty.dim == 0 and np.array_equal(empty.x, x)


def test_update_reports_non_positive_definite_innovation_covariance():
    with pytest.raises(np.linalg.LinAlgError, match='not positive definite'):
        update(np.zeros(2), np.zeros((2, 2)), np.zeros(1), np.array([[1.0, 0.0]]), -np.eye(1))


# ---------------------------------------------------------------------------------------------
# Joseph form vs the textbook eq. (23)
# ---------------------------------------------------------------------------------------------
def test_joseph_equals_standard_form_when_well_conditioned():
    rng = np.random.default_rng(1)
    n, m = 6, 3
    x, P = rng.standard_normal(n), random_spd(rng, n)
    H, R = rng.standard_normal((m, n)), random_spd(rng, m, 0.5)
    z = rng.standard_normal(m)
    joseph, std = update(x, P, z, H, R), update_standard(x, P, z, H, R)
    assert np.max(np.abs(joseph.P - std.P)) <= 1e-10
    assert np.max(np.abs(joseph.x - std.x)) <= 1e-12
    # and the optimal-gain covariance equals the information form (P^-1 + H^T R^-1 H)^-1
    info = np.linalg.solve(np.linalg.solve(P, np.eye(n)) + H.T @ np.linalg.solve(R, H), np.eye(n))
    assert np.max(np.abs(joseph.P - info)) <= 1e-10


def test_joseph_stays_spd_where_standard_form_breaks_on_precise_measurement():
    # Large prior (1e4), tiny R (1e-14): the update removes 18 orders of magnitude of variance.
    # (I - K H) P then carries rounding of eps * 1e4 ~ 1e-12, far above the true posterior ~1e-14.
    rng = np.random.default_rng(3)
    n = 4
    P = random_spd(rng, n, scale=1e4)
    H = rng.standard_normal((n, n))
    R = 1e-14 * np.eye(n)
    x, z = np.zeros(n), rng.standard_normal(n)
    # reference from the information form, well conditioned here: P+ = (P^-1 + H^T R^-1 H)^-1
    P_ref = np.linalg.solve(np.linalg.solve(P, np.eye(n)) + H.T @ H / R[0, 0], np.eye(n))
    scale = np.max(np.abs(P_ref))
    std, joseph = update_standard(x, P, z, H, R), update(x, P, z, H, R)

    std_asym = np.max(np.abs(std.P - std.P.T)) / scale
    std_min_eig = np.linalg.eigvalsh(symmetrise(std.P))[0]
    assert std_asym > 1e-8                   # textbook form: relative asymmetry of order 1
    assert std_min_eig < 0.0                 # ... and indefinite
    assert not is_spd(std.P)

    assert is_spd(joseph.P)
    np.testing.assert_allclose(np.linalg.eigvalsh(joseph.P), np.linalg.eigvalsh(P_ref), rtol=1e-6)
    assert np.max(np.abs(joseph.P - P_ref)) / scale < 1e-6
    assert np.max(np.abs(std.P - P_ref)) / scale > 1.0


# ---------------------------------------------------------------------------------------------
# gating
# ---------------------------------------------------------------------------------------------
def test_chi_square_gate_thresholds():
    gate = ChiSquareGate(0.99)
    assert gate.threshold(1) == pytest.approx(6.634897, rel=1e-6)     # tabulated chi^2 quantiles
    assert gate.threshold(9) == pytest.approx(21.665994, rel=1e-6)
    assert gate.threshold(9) is gate.threshold(9)                      # cached
    assert gate.threshold(0) == np.inf
    assert gate.thresholds(np.array([0, 1, 9])).tolist() == [np.inf, gate.threshold(1), gate.threshold(9)]
    # a "3-sigma" threshold of 9 on a 9-D innovation rejects ~44 % of good data
    assert scipy.stats.chi2.sf(9.0, 9) == pytest.approx(0.437, abs=1e-3)
    with pytest.raises(ValueError, match='probability'):
        ChiSquareGate(1.0)


def _nominal_measurements(rng, n_samples, n, m):
    """Prior (x, P), model (H, R) and measurements from the true model: nu ~ N(0, S)."""
    P, H, R = random_spd(rng, n), rng.standard_normal((m, n)), random_spd(rng, m, 0.3)
    x = rng.standard_normal(n)
    x_true = rng.multivariate_normal(x, P, size=n_samples)
    Z = x_true @ H.T + rng.multivariate_normal(np.zeros(m), R, size=n_samples)
    return x, P, H, R, Z


def _assert_binomial(rejected, n_samples, p_reject):
    sigma = np.sqrt(n_samples * p_reject * (1.0 - p_reject))
    assert abs(rejected - n_samples * p_reject) <= BINOMIAL_SIGMAS * sigma, (rejected, n_samples * p_reject)
    assert scipy.stats.binomtest(int(rejected), n_samples, p_reject).pvalue > 1e-4


@pytest.mark.parametrize('m', [1, 4, 9])
def test_gate_rejection_rate_matches_one_minus_probability_batched(m):
    probability, n_samples = 0.95, 40_000
    rng = np.random.default_rng(100 + m)
    x, P, H, R, Z = _nominal_measurements(rng, n_samples, 10, m)
    X = np.broadcast_to(x, (n_samples, x.size))
    Pb = np.broadcast_to(P, (n_samples, *P.shape))
    res = update_batch(X, Pb, Z, H, R, gate_threshold=ChiSquareGate(probability))
    _assert_binomial(np.count_nonzero(~res.accepted), n_samples, 1.0 - probability)
    assert np.array_equal(res.accepted, res.nis <= scipy.stats.chi2.ppf(probability, m))


def test_gate_rejection_rate_single_run_update():
    probability, n_samples, n, m = 0.9, 10_000, 6, 3
    rng = np.random.default_rng(7)
    x, P, H, R, Z = _nominal_measurements(rng, n_samples, n, m)
    gate = ChiSquareGate(probability)
    rejected = sum(not update(x, P, z, H, R, gate=gate).accepted for z in Z)
    _assert_binomial(rejected, n_samples, 1.0 - probability)


# ---------------------------------------------------------------------------------------------
# lock-out guard
# ---------------------------------------------------------------------------------------------
def test_lockout_guard_widen_counts_consecutive_rejections_per_sensor():
    guard = LockoutGuard(count=3, action='widen', widen=10.0)
    base = 5.0
    assert [guard.record('camera', False) for _ in range(2)] == [None, None]
    assert guard.threshold('camera', base) == base
    assert guard.record('laser', False) is None                 # other sensors counted apart
    assert guard.record('camera', False) == 'widen'             # 3rd consecutive rejection
    assert guard.threshold('camera', base) == 50.0
    assert guard.threshold('laser', base) == base
    assert guard.record('camera', False) == 'widen'             # stays widened, not compounded
    assert guard.threshold('camera', base) == 50.0
    assert guard.record('camera', True) is None                 # acceptance resets
    assert guard.rejections('camera') == 0 and guard.threshold('camera', base) == base
    guard.record('camera', False), guard.record('camera', True), guard.record('camera', False)
    assert guard.rejections('camera') == 1                      # not consecutive: no lock-out


def test_lockout_guard_reinit_signals_every_count_rejections():
    guard = LockoutGuard(count=2, action='reinit')
    actions = [guard.record('camera', False) for _ in range(5)]
    assert actions == [None, 'reinit', None, 'reinit', None]
    assert guard.threshold('camera', 3.0) == 3.0
    with pytest.raises(ValueError, match='action'):
        LockoutGuard(2, action='ignore')


@pytest.mark.parametrize('action, P_init, q', [
    ('widen', 1e-2, 5e-3),      # P comparable to R: a 10x wider gate lets the step in
    ('reinit', 1e-6, 0.0),      # collapsed P, no process noise: only a reset to P0 helps
])
def test_lockout_guard_recovers_a_filter_locked_out_by_a_step(action, P_init, q):
    # The truth has stepped by 1 m (R: 0.1 m, 1 sigma); every NIS is > 40 against a gate of 6.6.
    gate = ChiSquareGate(0.99)
    H, R, Phi, Q = np.eye(1), np.array([[0.01]]), np.eye(1), np.array([[q]])
    P0 = np.eye(1)
    count, n_steps = 4, 20

    def run(guard, rng):
        x, P = np.zeros(1), np.array([[P_init]])
        accepted = []
        for _ in range(n_steps):
            x, P = predict(x, P, Phi, Q)
            z = np.array([1.0]) + 0.1 * rng.standard_normal(1)
            threshold = gate.threshold(1) if guard is None else guard.threshold('edm', gate.threshold(1))
            res = update(x, P, z, H, R, gate=threshold)
            x, P = res.x, res.P
            if guard is not None and guard.record('edm', res.accepted) == 'reinit':
                P = P0.copy()
            accepted.append(res.accepted)
        return x, accepted

    x_plain, acc_plain = run(None, np.random.default_rng(5))
    assert not any(acc_plain) and x_plain[0] == 0.0             # locked out for good
    x_guard, acc_guard = run(LockoutGuard(count, action=action, widen=10.0), np.random.default_rng(5))
    assert not any(acc_guard[:count])
    assert all(acc_guard[count:])                               # recovered and tracking
    assert abs(x_guard[0] - 1.0) < 0.1


def _reference_guard(count, action, widen, base, outcomes):
    """The lock-out rule written out for one run: (threshold used, reinit due) per outcome."""
    n, out = 0, []
    for accepted in outcomes:
        thr = base * widen if action == 'widen' and n >= count else base
        n = 0 if accepted else n + 1
        due = action == 'reinit' and n >= count
        if due:
            n = 0
        out.append((thr, due))
    return out


@pytest.mark.parametrize('action', ['widen', 'reinit'])
def test_lockout_guard_over_runs_equals_the_rule_run_by_run(action):
    rng = np.random.default_rng(17)
    runs, steps, count, base = 9, 200, 3, 4.0
    outcomes = rng.random((steps, runs)) < 0.45            # long rejection streaks happen
    guard = LockoutGuard(count, action=action, widen=7.0, runs=runs)
    got = []
    for acc in outcomes:
        thr = np.broadcast_to(guard.thresholds('camera', base), (runs,)).copy()
        due = guard.record_runs('camera', acc)
        got.append((thr, np.zeros(runs, bool) if due is None else due))
    for i in range(runs):
        ref = _reference_guard(count, action, 7.0, base, outcomes[:, i])
        assert [g[0][i] for g in got] == [r[0] for r in ref]
        assert [bool(g[1][i]) for g in got] == [r[1] for r in ref]
    assert any(g[1].any() for g in got) == (action == 'reinit')
    assert any((g[0] > base).any() for g in got) == (action == 'widen')
    assert guard.idle == (not np.any(guard.counts('camera')))
    with pytest.raises(ValueError, match='the one-run form, but the guard counts 9 runs'):
        guard.record('camera', True)


def test_update_blocks_equals_sequential_updates_and_gates_each_block():
    rng = np.random.default_rng(23)
    n, dims = 7, (4, 0, 3)
    x, P = rng.standard_normal(n), random_spd(rng, n)
    H = rng.standard_normal((7, n))
    R = scipy.linalg.block_diag(random_spd(rng, 4, 0.3), random_spd(rng, 3, 0.3))
    z = H @ x + rng.standard_normal(7)
    x1, P1, nis1, ok = kf.update_blocks(x, P, z - H @ x, H, R, dims, [np.inf] * 3)
    assert ok and len(nis1) == 3 and nis1[1] == 0.0
    a = update(x, P, z[:4], H[:4], R[:4, :4])
    b = update(a.x, a.P, z[4:], H[4:], R[4:, 4:])
    assert _rel_max(x1, b.x) <= BATCH_TOL and _rel_max(P1, b.P) <= BATCH_TOL
    assert nis1[0] == pytest.approx(a.nis, rel=1e-12) and nis1[2] == pytest.approx(b.nis, rel=1e-12)
    assert np.array_equal(P1, P1.T)
    # a block over its threshold: nothing changes (the prior itself is returned), NIS still told
    x2, P2, nis2, ok2 = kf.update_blocks(x, P, z - H @ x, H, R, dims, [np.inf, np.inf, 0.5 * b.nis])
    assert not ok2 and x2 is x and P2 is P and nis2 == pytest.approx(nis1, rel=1e-12)
    with pytest.raises(np.linalg.LinAlgError, match='innovation covariance S = H P H\\^T \\+ R is not positive definite'):
        kf.update_blocks(x, P, z - H @ x, H, -np.eye(7) * 1e3, (7,), [np.inf])


def test_compose_steps_equals_repeated_predictions():
    rng = np.random.default_rng(29)
    Phi = np.eye(5) + 0.1 * rng.standard_normal((5, 5))
    Q, P = random_spd(rng, 5, 0.01), random_spd(rng, 5)
    for n_steps in (1, 2, 7, 64):
        Phi_n, Q_n = kf.compose_steps(Phi, Q, n_steps)
        x_ref, P_ref = np.ones(5), P
        for _ in range(n_steps):
            x_ref, P_ref = predict(x_ref, P_ref, Phi, Q)
        assert _rel_max(Phi_n @ np.ones(5), x_ref) <= 1e-12
        assert _rel_max(Phi_n @ P @ Phi_n.T + Q_n, P_ref) <= 1e-12
    with pytest.raises(ValueError, match='number of steps must be an integer >= 1, got 0'):
        kf.compose_steps(Phi, Q, 0)


def test_cap_variances_on_a_stack_equals_one_by_one():
    rng = np.random.default_rng(31)
    stack = np.array([random_spd(rng, 6) for _ in range(4)])
    ceiling = np.full(6, 0.4)
    capped, hit = kf.cap_variances(stack, ceiling)
    assert hit
    for P, C in zip(stack, capped):
        one, one_hit = kf.cap_variances(P, ceiling)
        np.testing.assert_array_equal(C, one)
        assert np.all(np.diag(C) <= ceiling * (1 + 1e-12)) and is_spd(C)
    same, none = kf.cap_variances(stack, np.full(6, 1e9))
    assert same is stack and not none


# ---------------------------------------------------------------------------------------------
# batched filter equals the single-run filter
# ---------------------------------------------------------------------------------------------
def _rel_max(a, b):
    return np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1.0)


def test_predict_batch_equals_single():
    rng = np.random.default_rng(21)
    N, n = 7, 5
    X = rng.standard_normal((N, n))
    P = np.array([random_spd(rng, n) for _ in range(N)])
    Phi_shared, Phi_runs = rng.standard_normal((n, n)), rng.standard_normal((N, n, n))
    Q = random_spd(rng, n, 0.1)
    U = rng.standard_normal((N, n))
    for Phi in (Phi_shared, Phi_runs):
        Xb, Pb = predict_batch(X, P, Phi, Q, u=U)
        for i in range(N):
            x1, P1 = predict(X[i], P[i], Phi if Phi.ndim == 2 else Phi[i], Q, u=U[i])
            assert _rel_max(Xb[i], x1) <= BATCH_TOL and _rel_max(Pb[i], P1) <= BATCH_TOL


@pytest.mark.parametrize('per_run_h', [False, True])
def test_update_batch_equals_single_with_masks_and_gating(per_run_h):
    rng = np.random.default_rng(31 + per_run_h)
    N, n, m = 64, 6, 4
    X = rng.standard_normal((N, n))
    P = np.array([random_spd(rng, n) for _ in range(N)])
    H = rng.standard_normal((N, m, n)) if per_run_h else rng.standard_normal((m, n))
    R = random_spd(rng, m, 0.2)
    mask = rng.random((N, m)) < 0.6
    mask[0], mask[1] = True, False                   # a full and an empty run
    Z = np.einsum('kij,kj->ki', np.broadcast_to(H, (N, m, n)), X) + 2.0 * rng.standard_normal((N, m))
    Z[~mask] = np.nan                                # missing components are never read
    gate = ChiSquareGate(0.9)                        # tight: a good share of runs is rejected

    res = update_batch(X, P, Z, H, R, mask=mask, gate_threshold=gate)
    assert 0 < np.count_nonzero(~res.accepted) < N
    assert np.array_equal(res.dof, mask.sum(axis=1))
    for i in range(N):
        Hi = H[i] if per_run_h else H
        single = update(X[i], P[i], Z[i], Hi, R, gate=gate, mask=mask[i])
        assert single.accepted == res.accepted[i] and single.dim == res.dof[i]
        assert abs(single.nis - res.nis[i]) <= BATCH_TOL * max(single.nis, 1.0)
        assert _rel_max(res.X[i], single.x) <= BATCH_TOL
        assert _rel_max(res.P[i], single.P) <= BATCH_TOL
        # and the masked single update is the filter with the rows deleted
        ref = update(X[i], P[i], Z[i][mask[i]], Hi[mask[i]], R[np.ix_(mask[i], mask[i])], gate=gate)
        assert _rel_max(res.P[i], ref.P) <= BATCH_TOL


def test_update_batch_without_mask_and_with_per_run_threshold():
    rng = np.random.default_rng(41)
    N, n, m = 10, 3, 2
    X, P = rng.standard_normal((N, n)), np.array([random_spd(rng, n) for _ in range(N)])
    H, R = rng.standard_normal((m, n)), random_spd(rng, m)
    Z = rng.standard_normal((N, m))
    thresholds = np.linspace(0.0, 3.0, N)
    X1, P1, nis1, acc1, dof1 = update_batch(X, P, Z, H, R, gate_threshold=thresholds)
    for i in range(N):
        s = update(X[i], P[i], Z[i], H, R, gate=thresholds[i])
        assert s.accepted == acc1[i] and dof1[i] == m
        assert _rel_max(X1[i], s.x) <= BATCH_TOL and _rel_max(P1[i], s.P) <= BATCH_TOL
        assert abs(nis1[i] - nis(s.innovation, s.S)) <= BATCH_TOL * max(nis1[i], 1.0)


# ---------------------------------------------------------------------------------------------
# RTS smoother
# ---------------------------------------------------------------------------------------------
def test_rts_smoother_beats_the_filter_on_oscillator_plus_random_walk():
    Phi, Q, H, R, P0 = oscillator_system()
    rng = np.random.default_rng(51)
    n_steps, n_runs = 300, 4
    xs, zs = simulate(rng, Phi, Q, H, R, P0, n_steps, n_runs)
    f = run_filter_batch(zs, Phi, Q, H, R, P0)
    sm = rts_smooth_batch(f['xf'], f['Pf'], f['xp'], f['Pp'], Phi)
    rmse_filter = np.sqrt(np.mean((f['xf'] - xs) ** 2, axis=(0, 1)))
    rmse_smooth = np.sqrt(np.mean((sm.x - xs) ** 2, axis=(0, 1)))
    assert np.all(rmse_smooth < 0.8 * rmse_filter), (rmse_smooth, rmse_filter)
    # the smoothed covariance is never larger than the filtered one
    assert np.all(np.linalg.eigvalsh(f['Pf'] - sm.P) > -1e-12)
    # the batched smoother equals the single-run smoother, per run and with per-step Phis
    Phis = np.broadcast_to(Phi, (n_steps, *Phi.shape))
    for j in range(n_runs):
        one = rts_smooth(f['xf'][:, j], f['Pf'][:, j], f['xp'][:, j], f['Pp'][:, j], Phis)
        assert _rel_max(sm.x[:, j], one.x) <= BATCH_TOL and _rel_max(sm.P[:, j], one.P) <= BATCH_TOL


def test_rts_equals_batch_least_squares_information_form():
    """On a tiny problem the smoother equals the full batch weighted least-squares solution."""
    rng = np.random.default_rng(61)
    n, m, K = 2, 1, 6
    Phis = np.array([np.eye(n)] + [np.eye(n) + 0.3 * rng.standard_normal((n, n)) for _ in range(K - 1)])
    Q, R = random_spd(rng, n, 0.05), np.array([[0.2]])
    H = np.array([[1.0, 0.5]])
    m0, P0 = rng.standard_normal(n), random_spd(rng, n)
    zs = rng.standard_normal((K, m))

    # forward filter with the documented indexing: x_pred[k] from Phis[k] x_filt[k-1]
    x_pred, P_pred, x_filt, P_filt = [], [], [], []
    x, P = m0, P0
    for k in range(K):
        if k > 0:
            x, P = predict(x, P, Phis[k], Q)
        x_pred.append(x), P_pred.append(P)
        res = update(x, P, zs[k], H, R)
        x, P = res.x, res.P
        x_filt.append(x), P_filt.append(P)
    sm = rts_smooth(np.array(x_filt), np.array(P_filt), np.array(x_pred), np.array(P_pred), Phis)

    # batch least squares over the stacked state [x_0..x_{K-1}]: minimise
    # |x_0 - m0|^2_{P0^-1} + sum |x_k - Phi_k x_{k-1}|^2_{Q^-1} + sum |z_k - H x_k|^2_{R^-1}
    rows, weights, rhs = [], [], []
    A0 = np.zeros((n, n * K)); A0[:, :n] = np.eye(n)
    rows.append(A0), weights.append(P0), rhs.append(m0)
    for k in range(1, K):
        A = np.zeros((n, n * K))
        A[:, n * k:n * (k + 1)] = np.eye(n)
        A[:, n * (k - 1):n * k] = -Phis[k]
        rows.append(A), weights.append(Q), rhs.append(np.zeros(n))
    for k in range(K):
        A = np.zeros((m, n * K)); A[:, n * k:n * (k + 1)] = H
        rows.append(A), weights.append(R), rhs.append(zs[k])
    A = np.vstack(rows)
    W = scipy.linalg.block_diag(*[np.linalg.solve(Wi, np.eye(Wi.shape[0])) for Wi in weights])
    b = np.concatenate(rhs)
    info = A.T @ W @ A
    cov = np.linalg.solve(info, np.eye(n * K))
    mean = np.linalg.solve(info, A.T @ W @ b)
    for k in range(K):
        blk = slice(n * k, n * (k + 1))
        np.testing.assert_allclose(sm.P[k], cov[blk, blk], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(sm.x[k], mean[blk], rtol=1e-9, atol=1e-12)
    # the last smoothed step is the last filtered one, and the filter is not the smoother earlier
    assert np.array_equal(sm.P[-1], P_filt[-1])
    assert np.max(np.abs(sm.P[0] - P_filt[0])) > 1e-3


# ---------------------------------------------------------------------------------------------
# NEES / NIS helpers and consistency
# ---------------------------------------------------------------------------------------------
def test_nees_nis_chi2_band_helpers():
    rng = np.random.default_rng(71)
    P = np.array([random_spd(rng, 4) for _ in range(5)])
    e = rng.standard_normal((5, 4))
    ref = np.array([ei @ np.linalg.solve(Pi, ei) for ei, Pi in zip(e, P)])
    np.testing.assert_allclose(nees(e, P), ref, rtol=1e-12)
    assert nees(e[0], P[0]) == pytest.approx(ref[0], rel=1e-12)
    assert nis(np.array([2.0]), np.array([[5.0]])) == pytest.approx(0.8, rel=1e-15)
    lo, hi = chi2_band(1, 1, 0.95)                     # tabulated chi^2(1) 2.5 % and 97.5 %
    assert lo == pytest.approx(9.821e-4, rel=1e-3) and hi == pytest.approx(5.0239, rel=1e-4)
    lo, hi = chi2_band(3, 50)
    assert lo == pytest.approx(scipy.stats.chi2.ppf(0.025, 150) / 50) and 2.0 < lo < 3.0 < hi < 4.0
    assert is_spd(np.eye(2)) and not is_spd(np.diag([1.0, -1e-12]))
    assert not is_spd(np.array([[1.0, 0.1], [0.0, 1.0]]))
    assert is_spd(np.array([np.eye(2), -np.eye(2)])).tolist() == [True, False]


def _consistency_fractions(rng, filter_R_scale=1.0, n_runs=60, n_steps=150):
    Phi, Q, H, R, P0 = oscillator_system()
    xs, zs = simulate(rng, Phi, Q, H, R, P0, n_steps, n_runs)
    f = run_filter_batch(zs, Phi, Q, H, R * filter_R_scale, P0)
    n, m = Phi.shape[0], H.shape[0]
    anees = nees(f['xf'] - xs, f['Pf']).mean(axis=1)          # (K,) run-averaged
    anis = f['nis'].mean(axis=1)
    lo_e, hi_e = chi2_band(n, n_runs)
    lo_i, hi_i = chi2_band(m, n_runs)
    return (np.mean((anees >= lo_e) & (anees <= hi_e)), np.mean((anis >= lo_i) & (anis <= hi_i)),
            anees.mean(), anis.mean())


def test_nees_nis_consistency_monte_carlo():
    frac_nees, frac_nis, mean_nees, mean_nis = _consistency_fractions(np.random.default_rng(81))
    assert frac_nees >= 0.9 and frac_nis >= 0.9, (frac_nees, frac_nis)
    assert mean_nees == pytest.approx(3.0, rel=0.1) and mean_nis == pytest.approx(2.0, rel=0.1)
    # negative control: a filter that believes R is 4x too large is flagged as inconsistent
    frac_nees, frac_nis, _, mean_nis = _consistency_fractions(np.random.default_rng(81), 4.0)
    assert frac_nis < 0.1 and mean_nis < 1.0


# ---------------------------------------------------------------------------------------------
# steady-state Riccati
# ---------------------------------------------------------------------------------------------
def test_steady_state_covariance_equals_converged_riccati_iteration(monkeypatch):
    Phi, Q, H, R, P0 = oscillator_system()
    P = P0.copy()
    for _ in range(20_000):
        P_next = riccati_step(P, Phi, Q, H, R)
        if np.max(np.abs(P_next - P)) <= 1e-15 * np.max(np.abs(P)):
            break
        P = P_next
    ss = steady_state_covariance(Phi, Q, H, R)
    assert ss.method == 'dare'
    np.testing.assert_allclose(ss.P_prior, P_next, rtol=1e-9, atol=1e-15)
    res = update(np.zeros(3), ss.P_prior, np.zeros(2), H, R)
    np.testing.assert_allclose(ss.P_post, res.P, rtol=1e-12)
    np.testing.assert_allclose(predict(np.zeros(3), ss.P_post, Phi, Q)[1], ss.P_prior, rtol=1e-9)

    # fallback: the iteration gives the same answer when the DARE solver fails
    def fail(*args, **kwargs):
        raise np.linalg.LinAlgError('forced')
    monkeypatch.setattr(kf.scipy.linalg, 'solve_discrete_are', fail)
    it = steady_state_covariance(Phi, Q, H, R)
    assert it.method == 'iteration'
    np.testing.assert_allclose(it.P_prior, ss.P_prior, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(it.P_post, ss.P_post, rtol=1e-9, atol=1e-15)
