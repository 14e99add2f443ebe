"""Mast dynamics (10): exact discretisation, free decay, process noise, mode shapes."""

import numpy as np
import pytest
from scipy import stats
from scipy.integrate import quad_vec

from insar_metrology.core.config import MastConfig
from insar_metrology.core.mast import (MastModel, cantilever_tip_slope, continuous_F, mode_matrix,
                                       noise_factor, van_loan)

FREQ = (0.096, 0.127, 0.188, 0.845, 0.851)
DAMP = (0.146, 0.176, 0.105, 0.061, 0.010)


def _analytic_decay(t, f, xi, x0, v0):
    """Underdamped oscillator x'' + 2 xi w x' + w^2 x = 0, by hand."""
    w = 2 * np.pi * f
    wd = w * np.sqrt(1 - xi**2)
    a = x0
    b = (v0 + xi * w * x0) / wd
    env = np.exp(-xi * w * t)
    x = env * (a * np.cos(wd * t) + b * np.sin(wd * t))
    v = env * ((-xi * w) * (a * np.cos(wd * t) + b * np.sin(wd * t))
               + wd * (-a * np.sin(wd * t) + b * np.cos(wd * t)))
    return x, v


@pytest.mark.parametrize('mode', range(5))
def test_free_decay_matches_analytic_oscillation(mode):
    model = MastModel.from_config(MastConfig(), 0.05, np.array([0, 60.0, 0]), np.eye(3))
    Phi, _ = model.discretise(0.05)
    X = np.zeros(16)
    X[6 + 2 * mode] = 0.01        # 1 cm tip deflection
    X[7 + 2 * mode] = -0.002
    worst = 0.0
    for k in range(1, 2001):
        X = Phi @ X
        if k % 50 == 0:
            x, v = _analytic_decay(k * 0.05, FREQ[mode], DAMP[mode], 0.01, -0.002)
            worst = max(worst, abs(X[6 + 2 * mode] - x), abs(X[7 + 2 * mode] - v))
    assert worst <= 1e-9
    others = np.delete(X, [6 + 2 * mode, 7 + 2 * mode])
    assert np.all(others == 0.0)


def test_transition_composes_for_irregular_steps():
    model = MastModel.from_config(MastConfig(), 0.05, np.array([0, 60.0, 0]), np.eye(3))
    P1, _ = model.discretise(0.013)
    P2, _ = model.discretise(0.037)
    P3, _ = model.discretise(0.05)
    np.testing.assert_allclose(P2 @ P1, P3, atol=1e-13)
    P0, Q0 = model.discretise(0.0)
    np.testing.assert_allclose(P0, np.eye(16), atol=0)
    assert np.all(Q0 == 0)


def test_van_loan_against_quadrature():
    F = continuous_F(FREQ, DAMP)
    Qc = np.diag(np.arange(1, 17) * 1e-3)
    dt = 0.7
    from scipy.linalg import expm
    ref, _ = quad_vec(lambda s: expm(F * s) @ Qc @ expm(F * s).T, 0.0, dt, epsabs=1e-14, epsrel=1e-12)
    Phi, Qd = van_loan(F, Qc, dt)
    np.testing.assert_allclose(Phi, expm(F * dt), atol=1e-13)
    np.testing.assert_allclose(Qd, ref, atol=1e-12)


@pytest.mark.parametrize('noise_spec', ['per_step', 'continuous'])
def test_simulated_steps_have_covariance_Q(noise_spec):
    """Sample covariance of 1e5 one-step increments w = X_{k+1} - Phi X_k against Q."""
    cfg = MastConfig(noise_spec=noise_spec)
    model = MastModel.from_config(cfg, 0.05, np.array([0, 60.0, 0]), np.eye(3))
    Phi, Q = model.discretise(0.05)
    rng = np.random.default_rng(7)
    n = 100_000
    G = noise_factor(Q)
    W = rng.standard_normal((n, 16)) @ G.T
    Sw = W.T @ W / n
    # Element-wise standard error of a sample covariance: sqrt((Q_ii Q_jj + Q_ij^2) / n); 5 sigma.
    d = np.diag(Q)
    se = np.sqrt((np.outer(d, d) + Q**2) / n)
    assert np.all(np.abs(Sw - Q) <= 5 * se + 1e-300)
    # and the whole matrix: n * trace-normalised statistic is chi^2 with the nonzero dimension
    nz = d > 0
    assert np.all(np.diag(Sw)[~nz] == 0)
    z = np.linalg.solve(np.linalg.cholesky(Q[np.ix_(nz, nz)]), W[:, nz].T)
    chi = np.sum(z**2)
    dof = n * nz.sum()
    assert stats.chi2.ppf(0.0005, dof) < chi < stats.chi2.ppf(0.9995, dof)


def _fem_cantilever_tip_slopes(n_el=60, length=1.0):
    """Independent reference: Hermite-cubic finite elements of a uniform cantilever (EI = rhoA = 1)."""
    from scipy.linalg import eigh
    h = length / n_el
    k = np.array([[12, 6 * h, -12, 6 * h], [6 * h, 4 * h * h, -6 * h, 2 * h * h],
                  [-12, -6 * h, 12, -6 * h], [6 * h, 2 * h * h, -6 * h, 4 * h * h]]) / h**3
    m = np.array([[156, 22 * h, 54, -13 * h], [22 * h, 4 * h * h, 13 * h, -3 * h * h],
                  [54, 13 * h, 156, -22 * h], [-13 * h, -3 * h * h, -22 * h, 4 * h * h]]) * h / 420
    n = 2 * (n_el + 1)
    K = np.zeros((n, n))
    M = np.zeros((n, n))
    for e in range(n_el):
        idx = slice(2 * e, 2 * e + 4)
        K[idx, idx] += k
        M[idx, idx] += m
    w2, vec = eigh(K[2:, 2:], M[2:, 2:])          # clamp deflection and slope at the root
    return [vec[-1, i] / vec[-2, i] for i in range(2)], np.sqrt(w2[:2])


def test_cantilever_tip_slopes_against_finite_elements():
    slopes, omegas = _fem_cantilever_tip_slopes()
    # the FEM frequencies confirm the beta*L roots (omega = (beta L)^2 for EI = rhoA = L = 1)
    np.testing.assert_allclose(omegas, [1.8751040687**2, 4.6940911330**2], rtol=1e-6)
    assert cantilever_tip_slope(1, 1.0) == pytest.approx(slopes[0], rel=1e-6)
    assert cantilever_tip_slope(2, 1.0) == pytest.approx(slopes[1], rel=1e-6)
    assert cantilever_tip_slope(1, 60.0) == pytest.approx(slopes[0] / 60, rel=1e-6)


def test_mode_matrix_with_antenna_offset():
    cfg = MastConfig(length_m=60.0)
    # OCS 1 m beyond the tip along y and 0.5 m along z
    C = mode_matrix(cfg, np.array([0.0, 61.0, 0.5]), np.eye(3))
    k1 = cantilever_tip_slope(1, 60.0)
    # 1st roll: tip +z by 1, turn +k1 about x; r = (0, 1, 0.5): theta x r = (0, -0.5 k1, k1)
    np.testing.assert_allclose(C[:, 0], [0, -0.5 * k1, 1 + k1, k1, 0, 0], atol=1e-15)
    # torsion: turn 1 rad about y: y x r = (0.5, 0, 0)
    np.testing.assert_allclose(C[:, 4], [0.5, 0, 0, 0, 1, 0], atol=1e-15)


@pytest.mark.parametrize('noise_spec', ['per_step', 'continuous'])
def test_blockwise_discretisation_equals_full_expm_and_van_loan(noise_spec):
    from scipy.linalg import expm
    cfg = MastConfig(noise_spec=noise_spec)
    model = MastModel.from_config(cfg, 0.05, np.array([0, 60.0, 0]), np.eye(3))
    Qc = np.diag(model.noise)
    for dt in (1e-9, 0.0123, 0.05, 0.0500007, 3.7, 100.0):
        Phi, Q = model.discretise(dt)
        np.testing.assert_allclose(Phi, expm(model.F_full * dt), rtol=1e-12, atol=1e-13)
        if noise_spec == 'continuous':
            ref = van_loan(model.F_full, Qc, dt)[1]
            # off-diagonal terms of a 1 ns step are pure rounding in both: compare to the scale
            np.testing.assert_allclose(Q, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())
        else:
            np.testing.assert_allclose(Q, Qc * dt / 0.05, rtol=1e-15)
