"""Paper A geometry: exact relations (1), (2), (6) and first-order maps (3)-(5) by finite differences."""

import numpy as np
import pytest

from insar_metrology.core.config import GeometryConfig
from insar_metrology.core.frames import dcm_from_rotvec, rotvec_from_dcm
from insar_metrology.core.geometry import (Geometry, baseline_attitude, baseline_vector, camera_view,
                                           error_map_full, laser_vector)

# A deliberately general geometry (no axis aligned) so that no block is accidentally trivial.
GENERAL = GeometryConfig(
    m_ics_m=(0.7, 59.3, -0.4), rotvec_ocs_from_ics_rad=(0.02, -0.03, 0.05),
    a_ics_m=(0.1, 0.5, 0.3), rotvec_att_from_ics_rad=(0.04, 0.01, -0.02),
    d_ocs_m=(0.2, -0.5, 0.3), rotvec_led_from_ocs_rad=(-0.03, 0.06, 0.02),
)


@pytest.fixture
def geom():
    return Geometry.from_config(GENERAL)


def test_camera_view_inverts_eqs_1_and_2(geom):
    np.testing.assert_allclose(baseline_vector(geom.a, geom.A, geom.l, geom.L, geom.D, geom.d), geom.m,
                               atol=1e-13)
    np.testing.assert_allclose(baseline_attitude(geom.A, geom.L, geom.D), geom.M, atol=1e-15)


def test_nominal_view_by_hand():
    g = Geometry.from_config(GeometryConfig())
    # All frames aligned: l = m - a + d = (0, 60, 0) - (0, 0.4, 0.3) + (0, -0.5, 0.3)
    np.testing.assert_allclose(g.l, [0.0, 59.1, 0.0], atol=1e-14)
    np.testing.assert_allclose(g.L, np.eye(3), atol=1e-15)
    # v = -q + l + u = -(0.15, 0, 0) + (0, 59.1, 0) + (0.3, 0, -0.1)
    np.testing.assert_allclose(laser_vector(g.q, g.l, g.L, g.u), [0.15, 59.1, -0.1], atol=1e-14)


def _exact_errors(geom, da, alpha, dl, lam, dd, delta):
    """[dm; mu] of the exactly perturbed geometry, with mu from M' = dcm_from_rotvec(mu) M."""
    A = dcm_from_rotvec(alpha) @ geom.A
    L = dcm_from_rotvec(lam) @ geom.L
    D = dcm_from_rotvec(delta) @ geom.D
    m = baseline_vector(geom.a + da, A, geom.l + dl, L, D, geom.d + dd)
    M = baseline_attitude(A, L, D)
    return np.concatenate([m - geom.m, rotvec_from_dcm(M @ geom.M.T)])


@pytest.mark.parametrize('source', ['da', 'alpha', 'dl', 'lambda', 'dd', 'delta'])
def test_error_maps_3_4_against_finite_differences(geom, source):
    blocks = error_map_full(geom.a, geom.A, geom.l, geom.L, geom.D, geom.d)
    names = ['da', 'alpha', 'dl', 'lambda', 'dd', 'delta']
    h = 1e-6
    fd = np.zeros((6, 3))
    for i in range(3):
        args = [np.zeros(3) for _ in names]
        args[names.index(source)][i] = h
        plus = _exact_errors(geom, *args)
        args[names.index(source)][i] = -h
        minus = _exact_errors(geom, *args)
        fd[:, i] = (plus - minus) / (2 * h)
    scale = np.abs(fd).max()
    assert np.abs(blocks[source] - fd).max() <= 1e-6 * scale


def test_S_and_S_inv(geom):
    S, Si = geom.S, geom.S_inv
    np.testing.assert_allclose(S @ Si, np.eye(6), atol=1e-12)
    blocks = error_map_full(geom.a, geom.A, geom.l, geom.L, geom.D, geom.d)
    np.testing.assert_allclose(S, np.hstack([blocks['dl'], blocks['lambda']]), atol=1e-15)


def test_perturbed_geometry_keeps_the_antenna_pose(geom):
    p = geom.perturbed([1e-3, 0, 0], [0, 2e-4, 0], [0, 0, 1e-3], [1e-4, 0, 0])
    np.testing.assert_allclose(baseline_vector(p.a, p.A, p.l, p.L, p.D, p.d), geom.m, atol=1e-12)
    l, L = camera_view(geom.m, geom.M, p.a, p.A, p.d, p.D)
    np.testing.assert_allclose(l, p.l, atol=1e-14)
    assert np.abs(p.l - geom.l).max() > 1e-4
