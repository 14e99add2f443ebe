"""Rotation convention (core/frames.py) against scipy.spatial.transform.Rotation."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from insar_metrology.core import frames


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)


def test_skew_is_cross_product(rng):
    a, b = rng.normal(size=(2, 3))
    np.testing.assert_allclose(frames.skew(a) @ b, np.cross(a, b), atol=1e-15)
    # paper A: a1 x a2 = a1^x a2 = -a2^x a1
    np.testing.assert_allclose(frames.skew(a) @ b, -frames.skew(b) @ a, atol=1e-15)
    np.testing.assert_allclose(frames.unskew(frames.skew(a)), a, atol=1e-15)


def test_dcm_from_rotvec_is_transpose_of_scipy_active_matrix(rng):
    theta = rng.normal(size=(50, 3))
    expected = np.swapaxes(Rotation.from_rotvec(theta).as_matrix(), -1, -2)
    np.testing.assert_allclose(frames.dcm_from_rotvec(theta), expected, atol=1e-14)


def test_dcm_of_frame_turned_90deg_about_z_maps_components():
    # Frame b is frame a turned +90 deg about z: a's x axis is b's -y axis.
    C = frames.dcm_from_rotvec([0.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(C @ [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(C @ [0.0, 1.0, 0.0], [1.0, 0.0, 0.0], atol=1e-15)


def test_small_rotation_is_first_order_of_exact(rng):
    theta = rng.normal(size=3)
    for eps in (1e-3, 1e-4):
        err = np.abs(frames.dcm_from_rotvec(eps * theta) - frames.small_rotation(eps * theta)).max()
        assert err < np.dot(theta, theta) * eps**2       # residual is second order
        assert err > 0.1 * np.dot(theta, theta) * eps**2 / 2


def test_tiny_angles_are_exact_to_machine_precision():
    theta = np.array([1e-9, -2e-9, 3e-9])
    np.testing.assert_allclose(frames.dcm_from_rotvec(theta),
                               Rotation.from_rotvec(theta).as_matrix().T, atol=1e-17)


def test_quaternion_matches_scipy_scalar_last(rng):
    R = Rotation.from_rotvec(rng.normal(size=(40, 3)))
    q = R.as_quat()                                       # scalar last (x, y, z, w)
    q[q[:, 3] < 0] *= -1
    np.testing.assert_allclose(frames.dcm_from_quat(q), R.as_matrix(), atol=1e-14)
    np.testing.assert_allclose(frames.quat_from_dcm(R.as_matrix()), q, atol=1e-13)


def test_quaternion_round_trip_near_pi():
    for axis in np.eye(3):
        M = Rotation.from_rotvec(np.pi * 0.999999 * axis).as_matrix()
        np.testing.assert_allclose(frames.dcm_from_quat(frames.quat_from_dcm(M)), M, atol=1e-12)


def test_rotvec_round_trip(rng):
    theta = rng.normal(size=(30, 3))
    theta *= (np.pi * 0.95 / np.maximum(np.linalg.norm(theta, axis=1), np.pi))[:, None]
    np.testing.assert_allclose(frames.rotvec_from_dcm(frames.dcm_from_rotvec(theta)), theta, atol=1e-12)


def test_is_dcm(rng):
    assert frames.is_dcm(frames.dcm_from_rotvec(rng.normal(size=3)))
    assert not frames.is_dcm(np.diag([1.0, 1.0, -1.0]))
    assert not frames.is_dcm(frames.small_rotation([0.01, 0.0, 0.0]))


def test_right_jacobian_by_finite_differences(rng):
    theta = rng.normal(size=3) * 0.7
    J = frames.right_jacobian(theta)
    C = frames.dcm_from_rotvec(theta)
    h = 1e-6
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        dC = (frames.dcm_from_rotvec(theta + e) - frames.dcm_from_rotvec(theta - e)) / (2 * h)
        # dC = -[J e_i x] C  =>  -dC C^T is skew with vector J e_i
        np.testing.assert_allclose(frames.unskew(-dC @ C.T), J[:, i], atol=1e-9)


def test_single_rotation_fast_paths_match_scipy(rng):
    for scale in (3.0, 1.0, 1e-3, 1e-5, 1e-9, 0.0):
        theta = rng.normal(size=3) * scale
        ref = Rotation.from_rotvec(theta).as_matrix()
        np.testing.assert_allclose(frames.dcm_from_rotvec(theta), ref.T, atol=2e-16 * 4)
        np.testing.assert_allclose(frames.dcm_from_rotvec(theta[None])[0], ref.T, atol=2e-16 * 4)
        q = Rotation.from_rotvec(theta).as_quat()
        np.testing.assert_allclose(frames.dcm_from_quat(q), ref, atol=1e-15)
        back = frames.rotvec_from_dcm(ref.T[None])[0]            # angle in [0, pi]
        assert np.linalg.norm(back) <= np.pi + 1e-12
        np.testing.assert_allclose(frames.dcm_from_rotvec(back), ref.T, atol=1e-12)
        if np.linalg.norm(theta) < np.pi:
            np.testing.assert_allclose(back, theta, atol=1e-12)
