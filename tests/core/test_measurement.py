"""Camera (12)-(14), laser (6)/(15) and H = G S^-1 T (17)-(18) against the exact model."""

import numpy as np
import pytest

from insar_metrology.core.config import GeometryConfig, MastConfig
from insar_metrology.core.geometry import Geometry
from insar_metrology.core.mast import mode_matrix, state_map
from insar_metrology.core.measurement import (Camera, Laser, MeasurementModel, camera_jacobian,
                                              in_field_of_view, laser_jacobian, marker_points, project)
from insar_metrology.core.frames import dcm_from_rotvec

GENERAL = GeometryConfig(
    m_ics_m=(0.7, 59.3, -0.4), rotvec_ocs_from_ics_rad=(0.02, -0.03, 0.05),
    a_ics_m=(0.1, 0.5, 0.3), rotvec_att_from_ics_rad=(0.04, 0.01, -0.02),
    d_ocs_m=(0.2, -0.5, 0.3), rotvec_led_from_ocs_rad=(-0.03, 0.06, 0.02),
)
F = 0.5


@pytest.fixture(params=['nominal', 'general'])
def model(request):
    geom = Geometry.from_config(GeometryConfig() if request.param == 'nominal' else GENERAL)
    T = state_map(mode_matrix(MastConfig(), geom.m, geom.M))
    return MeasurementModel(geom, T, F)


def _fd(fun, x, h):
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h
        cols.append((fun(x + e) - fun(x - e)) / (2 * h))
    return np.stack(cols, axis=-1)


def _rel(a, b):
    return np.abs(a - b).max() / np.abs(b).max()


def test_projection_by_hand():
    # A point 2 m right (x), 50 m ahead (y), 1 m up (z) of the lens, f = 0.5 m:
    # x = -0.5 * 2/50 = -0.02 m, y = -0.5 * 1/50 = -0.01 m (eq. 12).
    np.testing.assert_allclose(project(np.array([2.0, 50.0, 1.0]), 0.5), [-0.02, -0.01], atol=1e-16)


def test_field_of_view_gives_missing_measurement():
    cam = Camera(f=F, sigma_m=1e-6, half_angle_rad=0.05)
    l = np.array([0.0, 60.0, 0.0])
    L = np.eye(3)
    markers = np.array([[-0.5, 0, 0], [0.5, 0, 0], [4.0, 0, 0]])   # marker 3: 3.8 deg off axis
    xy, vis = cam.measure(l, L, markers, np.random.default_rng(1))
    assert vis.tolist() == [True, True, False]
    assert np.all(np.isnan(xy[2])) and np.all(np.isfinite(xy[:2]))
    assert not in_field_of_view(np.array([0.0, -60.0, 0.0]), 0.5)    # behind the lens


def test_camera_jacobian_K_against_finite_differences(model):
    g = model.geom

    def images(dl_lam):
        l = g.l + dl_lam[:3]
        L = dcm_from_rotvec(dl_lam[3:]) @ g.L                       # (I - lambda x) L, exactly
        return project(marker_points(l, L, g.markers), F).ravel()

    fd = _fd(images, np.zeros(6), 1e-6)
    K = camera_jacobian(g.l, g.L, g.markers, F)
    assert _rel(K, fd) <= 1e-6
    assert np.linalg.matrix_rank(K) == 6 and np.linalg.cond(K) < 1e6   # (14): K non-singular


def test_laser_jacobian_15_against_finite_differences(model):
    g = model.geom

    def v(dl_lam):
        L = dcm_from_rotvec(dl_lam[3:]) @ g.L
        return -g.q + g.l + dl_lam[:3] + L.T @ g.u

    assert _rel(laser_jacobian(g.L, g.u), _fd(v, np.zeros(6), 1e-6)) <= 1e-6


def test_H_against_finite_differences_of_exact_model(model):
    assert _rel(model.H, _fd(model.h, np.zeros(16), 1e-7)) <= 1e-6


def test_ekf_jacobian_away_from_nominal(model):
    X = np.random.default_rng(3).normal(0.0, 0.03, 16)
    assert _rel(model.jacobian(X), _fd(model.h, X, 1e-7)) <= 1e-6


def test_HX_residual_is_second_order(model):
    X = np.random.default_rng(4).normal(0.0, 1.0, 16)
    res = []
    for eps in (1e-3, 1e-4, 1e-5):
        res.append(np.abs(model.h(eps * X) - model.z0 - model.H @ (eps * X)).max())
    # halving... a factor 10 in eps gives a factor ~100 in the residual
    assert 50 < res[0] / res[1] < 200 and 50 < res[1] / res[2] < 200


def test_sensor_noise_statistics():
    rng = np.random.default_rng(5)
    g = Geometry.from_config(GeometryConfig())
    n = 20000
    v = Laser(sigma_m=1e-3).measure(np.tile(g.l, (n, 1)), np.tile(g.L, (n, 1, 1)), g, rng)
    ref = -g.q + g.l + g.u
    std = (v - ref).std(axis=0)
    # sample std of n normals: relative standard error 1/sqrt(2n) = 0.5 %; allow 4 sigma
    np.testing.assert_allclose(std, 1e-3, rtol=4 / np.sqrt(2 * n))
