"""
The view's scene builder (``insar_metrology.view.scene``, no ROS, no Foxglove): the covariance
ellipsoid against hand-made covariances, the frame trees against eqs (1)-(2), the plot messages
against values computed by hand, and where foxglove-sdk may be imported.
"""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from insar_metrology.core.config import load_scenario
from insar_metrology.core.configtools import replace_path
from insar_metrology.core.frames import ARCSEC, dcm_from_quat, dcm_from_rotvec, quat_from_dcm
from insar_metrology.core.geometry import Geometry, baseline_attitude, baseline_vector
from insar_metrology.core.health import STATES
from insar_metrology.core.truth import SensorTruth, draw_structural, stream
from insar_metrology.view.config import ViewConfig
from insar_metrology.view.scene import (CHANNELS, LINKS, Chain, ViewModel, chain_transforms, covariance_ellipsoid,
                                        diagnostics_message, estimate_errors, frame_id, nis_message)

REPO = Path(__file__).resolve().parents[2]
SRC = REPO / 'src' / 'insar_metrology'
PAPER_A = REPO / 'config' / 'paper_a.yaml'


def _compose(transforms, child: str) -> tuple[np.ndarray, np.ndarray]:
    """``(origin, dcm_root_from_child)`` of ``child`` by walking its parents up to the root."""
    by_child = {t.child: t for t in transforms}
    p, R = np.zeros(3), np.eye(3)
    while child in by_child:
        t = by_child[child]
        Rt = dcm_from_quat(np.array(t.rotation))          # dcm_parent_from_child
        p, R = Rt @ p + np.array(t.translation), Rt @ R
        child = t.parent
    assert child == 'ics'
    return p, R


# ------------------------------------------------------------------------- the ellipsoid
def test_a_diagonal_covariance_gives_axis_aligned_sizes():
    k = 1000.0
    e = covariance_ellipsoid(np.array([0.0, 60.0, 0.0]), np.diag([1e-6, 4e-6, 9e-6]), k)
    assert e.size == pytest.approx([2.0, 4.0, 6.0], rel=1e-12)       # 2 k sigma, sigma = 1, 2, 3 mm
    assert e.sigma == pytest.approx([1e-3, 2e-3, 3e-3], rel=1e-12)
    assert np.allclose(np.abs(e.axes), np.eye(3), atol=0)
    assert np.linalg.det(e.axes) == pytest.approx(1.0)
    assert abs(e.rotation[3]) == pytest.approx(1.0)                  # the identity rotation
    assert list(e.center) == [0.0, 60.0, 0.0]


def test_a_rotated_covariance_gives_the_rotation_back():
    R = dcm_from_rotvec(np.array([0.3, -0.5, 0.9]))                  # columns: the principal axes
    sigma = np.array([1e-4, 2e-4, 3e-4])
    C = R @ np.diag(sigma ** 2) @ R.T
    e = covariance_ellipsoid(np.zeros(3), C, 500.0)
    assert e.sigma == pytest.approx(sigma, rel=1e-9)
    assert e.size == pytest.approx(2 * 500.0 * sigma, rel=1e-9)
    for i in range(3):                                              # each axis is +-R's column i
        assert abs(float(e.axes[:, i] @ R[:, i])) == pytest.approx(1.0, abs=1e-12)
    # the primitive's orientation (what Foxglove gets) is that proper rotation
    V = dcm_from_quat(np.array(e.rotation))
    assert np.allclose(V, e.axes, atol=1e-12)
    assert np.linalg.det(V) == pytest.approx(1.0, abs=1e-12)
    assert np.allclose(V @ np.diag((e.size / (2 * e.k)) ** 2) @ V.T, C, atol=1e-20, rtol=1e-10)


def test_the_axes_are_a_proper_rotation_and_rebuild_any_covariance():
    rng = np.random.default_rng(17)
    dets = set()
    for _ in range(200):
        B = rng.standard_normal((3, 3)) * 1e-3
        C = B @ B.T
        dets.add(round(float(np.linalg.det(np.linalg.eigh(C)[1]))))
        e = covariance_ellipsoid(np.zeros(3), C, 1000.0)
        assert np.linalg.det(e.axes) == pytest.approx(1.0, abs=1e-12)
        V = dcm_from_quat(np.array(e.rotation))
        assert np.allclose(V @ np.diag(e.sigma ** 2) @ V.T, C, atol=1e-18, rtol=1e-9)
    assert dets == {-1, 1}           # numpy's eigh gives both handednesses: the fix is exercised


def test_the_ellipsoid_refuses_bad_input():
    with pytest.raises(ValueError, match='expected a finite 3 x 3 covariance, got shape \\(2, 2\\)'):
        covariance_ellipsoid(np.zeros(3), np.eye(2), 1.0)
    with pytest.raises(ValueError, match='k must be > 0'):
        covariance_ellipsoid(np.zeros(3), np.eye(3), 0.0)
    bad = np.eye(3)
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match='finite'):
        covariance_ellipsoid(np.zeros(3), bad, 1.0)


# ------------------------------------------------------------------------- the frames
@pytest.fixture(scope='module')
def bent_cfg():
    """paper_a with structural errors, so that the true chain differs from the nominal one."""
    cfg = load_scenario(PAPER_A)
    for key, value in (('structural.sigma_a_m', 0.01), ('structural.sigma_alpha_rad', 1e-3),
                       ('structural.sigma_d_m', 0.02), ('structural.sigma_delta_rad', 2e-3)):
        cfg = replace_path(cfg, key, value)
    return cfg


def test_the_true_chain_is_the_sensors_structural_draw(bent_cfg):
    geom = Geometry.from_config(bent_cfg.geometry)
    st = SensorTruth(bent_cfg, draw_structural(bent_cfg, geom, stream(bent_cfg.simulation.seed, 'structural'), 1))
    truth, nominal = Chain.truth(bent_cfg), Chain.nominal(geom)
    assert np.array_equal(truth.a, st.a[0]) and np.array_equal(truth.D, st.D[0])
    assert np.linalg.norm(truth.a - nominal.a) > 1e-3               # the draw is not zero here
    assert np.array_equal(Chain.truth(load_scenario(PAPER_A)).a, nominal.a)   # paper_a has none


@pytest.mark.parametrize('tree', ['estimate', 'truth'])
def test_the_chain_closes_on_the_baseline(bent_cfg, tree):
    """ics -> att -> led -> ocs_chain composes to (m, M^T), the direct ics -> ocs (eqs 1-2)."""
    chain = Chain.truth(bent_cfg) if tree == 'truth' else Chain.nominal(Geometry.from_config(bent_cfg.geometry))
    m = np.array([0.02, 60.01, -0.03])
    M = dcm_from_rotvec(np.array([1e-3, -2e-3, 5e-4]))
    tfs = chain_transforms(tree, chain, m, M)
    assert [(t.parent, t.child) for t in tfs] == [
        ('ics', f'{tree}/att'), (f'{tree}/att', f'{tree}/edm'), (f'{tree}/att', f'{tree}/led'),
        (f'{tree}/led', f'{tree}/occ'), (f'{tree}/led', f'{tree}/ocs_chain'), ('ics', f'{tree}/ocs')]
    p_direct, R_direct = _compose(tfs, f'{tree}/ocs')
    assert list(p_direct) == list(m)
    assert np.allclose(R_direct, M.T, atol=1e-15)
    p_chain, R_chain = _compose(tfs, f'{tree}/ocs_chain')
    assert np.allclose(p_chain, m, atol=1e-12)
    assert np.allclose(R_chain, M.T, atol=1e-14)
    # the camera frame is (a, A): the LED frame is what eqs (1)-(2) close with
    by = {t.child: t for t in tfs}
    assert by[f'{tree}/att'].translation == tuple(chain.a)
    l = np.array(by[f'{tree}/led'].translation)
    L = dcm_from_quat(np.array(by[f'{tree}/led'].rotation)).T
    assert np.allclose(baseline_vector(chain.a, chain.A, l, L, chain.D, chain.d), m, atol=1e-12)
    assert np.allclose(baseline_attitude(chain.A, L, chain.D), M, atol=1e-14)
    # EDM at q in ATT axes, OCC at u in LED axes, both unrotated
    assert by[f'{tree}/edm'].translation == tuple(chain.q) and by[f'{tree}/edm'].rotation == (0, 0, 0, 1)
    assert by[f'{tree}/occ'].translation == tuple(chain.u)


def test_frame_names_are_checked():
    assert frame_id('truth', 'led') == 'truth/led'
    assert set(LINKS) == {'att', 'edm', 'led', 'occ', 'ocs_chain', 'ocs'}
    with pytest.raises(ValueError, match="view frame tree 'true'"):
        frame_id('true', 'led')
    with pytest.raises(ValueError, match="view frame 'mt'"):
        frame_id('truth', 'mt')


# ------------------------------------------------------------------------- the plots
def test_errors_against_hand_values():
    m = np.array([0.0, 60.0, 0.0])
    M = dcm_from_rotvec(np.array([0.0, 0.0, 1e-3]))
    dm = np.array([1e-4, -2e-4, 3e-4])
    mu = np.array([2.0, -1.0, 0.5]) * ARCSEC
    M_hat = dcm_from_rotvec(mu) @ M                   # M_hat M^T = R(mu_hat - mu)
    cov = np.zeros((6, 6))
    cov[:3, :3] = np.diag([1e-8, 4e-8, 9e-8])         # sigma 0.1, 0.2, 0.3 mm
    cov[3:, 3:] = M_hat.T @ np.diag(np.array([1.0, 2.0, 3.0]) ** 2 * ARCSEC ** 2) @ M_hat   # theta_ics = M^T mu
    out = estimate_errors(25_050_000_000, m + dm, M_hat, cov, m, M)
    assert out['timestamp'] == {'sec': 25, 'nsec': 50_000_000} and out['stamp_ns'] == 25_050_000_000
    assert [out['position_error_mm'][a] for a in 'xyz'] == pytest.approx([0.1, -0.2, 0.3], rel=1e-9)
    assert [out['position_3sigma_mm'][a] for a in 'xyz'] == pytest.approx([0.3, 0.6, 0.9], rel=1e-12)
    assert [out['position_minus_3sigma_mm'][a] for a in 'xyz'] == pytest.approx([-0.3, -0.6, -0.9], rel=1e-12)
    # |m + dm| - |m| along a baseline on y: dm_y to first order, exactly by hand
    assert out['length_error_mm'] == pytest.approx((np.linalg.norm(m + dm) - 60.0) * 1e3, rel=1e-9)
    assert out['length_3sigma_mm'] == pytest.approx(0.6, rel=1e-6)          # C_L ~ (0, 1, 0)
    assert [out['pointing_error_arcsec'][a] for a in 'xyz'] == pytest.approx([2.0, -1.0, 0.5], rel=1e-9)
    assert [out['pointing_3sigma_arcsec'][a] for a in 'xyz'] == pytest.approx([3.0, 6.0, 9.0], rel=1e-9)


def test_nis_band_is_the_two_sided_chi2_quantile():
    msg = nis_message(1_000_000_000, 10.5, 9)
    assert (msg['band_low'], msg['band_high']) == pytest.approx((2.7004, 19.0228), abs=1e-4)   # tabulated chi^2(9)
    assert (msg['band_low'], msg['band_high']) == pytest.approx(
        (scipy.stats.chi2.ppf(0.025, 9), scipy.stats.chi2.ppf(0.975, 9)), rel=1e-12)
    assert msg['in_band'] is True and msg['nis'] == 10.5 and msg['dof'] == 9 and msg['probability'] == 0.95
    assert nis_message(1, 25.0, 9)['in_band'] is False
    assert nis_message(1, 0.0, 0) is None and nis_message(1, float('nan'), 9) is None


def test_diagnostics_values_become_numbers():
    msg = diagnostics_message(5_000_000_000, {'state': 'DEGRADED', 'updates_camera': '12', 'nis_laser': 'nan',
                                               'age_estimate_s': 'inf', 'age_laser_s': '0.05',
                                               'stale': 'camera:timeout', 'fused_sets': '1:2.0:9'})
    assert msg['state'] == 'DEGRADED' and msg['state_code'] == STATES.index('DEGRADED')
    assert msg['values'] == {'updates_camera': 12, 'nis_laser': None, 'age_estimate_s': None, 'age_laser_s': 0.05,
                             'stale': 'camera:timeout'}
    assert diagnostics_message(1, {})['state_code'] == -1


# ------------------------------------------------------------------------- the update
def test_an_update_draws_the_estimate_and_the_truth_of_its_stamp(bent_cfg):
    model = ViewModel(bent_cfg, ViewConfig(ellipsoid_k=250.0))
    geom = Geometry.from_config(bent_cfg.geometry)
    t = 3_000_000_000
    cov = np.diag([1e-8, 4e-8, 9e-8, 1e-10, 1e-10, 1e-10])
    m_hat = geom.m + np.array([1e-4, 0.0, -1e-4])
    f = bent_cfg.camera.focal_length_m
    markers = [np.array([1e-3, -f, 2e-3]), None, np.array([0.0, -f, -1e-3])]
    update = model.update((t, m_hat, geom.M, cov), (t, geom.m, geom.M), markers, np.array([0.1, 60.0, 0.2]))
    ids = [e.id for e in update.entities]
    assert ids == ['covariance', 'estimate/markers', 'camera/fov', 'inboard_antenna', 'camera/lines_of_sight',
                   'laser/vector', 'truth/markers', 'truth/error', 'mast']
    cov_entity = update.entities[0]
    sphere = cov_entity.primitives[0]
    assert cov_entity.frame_id == 'ics' and sphere.kind == 'sphere' and sphere.position == tuple(m_hat)
    assert sphere.size == pytest.approx((0.05, 0.1, 0.15), rel=1e-12)       # 2 k sigma, k = 250
    assert dict(cov_entity.metadata)['k'] == '250'
    assert 'k = 250' in cov_entity.primitives[1].text
    truth_point = update.entities[ids.index('truth/error')].primitives[0].position
    assert truth_point == pytest.approx(tuple(m_hat + 250.0 * (geom.m - m_hat)), abs=1e-12)
    sight = update.entities[ids.index('camera/lines_of_sight')].primitives[0].points
    assert len(sight) == 4                                  # two visible markers, origin -> point each
    assert np.allclose(np.cross(sight[1], -markers[0]), 0.0, atol=1e-9)     # along -p (the image is inverted)
    assert {t.child for t in update.transforms} == {frame_id(tr, k) for tr in ('truth', 'estimate') for k in LINKS}
    assert update.errors['stamp_ns'] == t
    # what does not move is built once: the same primitives each update (the server converts them once)
    again = model.update((t + 1, m_hat, geom.M, cov), (t + 1, geom.m, geom.M), markers, None)
    same = {e.id: e.primitives for e in again.entities}
    for e in update.entities:
        if e.id in ('estimate/markers', 'truth/markers', 'camera/fov', 'inboard_antenna'):
            assert same[e.id] is e.primitives
    alone = model.update((t, m_hat, geom.M, cov))
    assert alone.errors is None and 'truth/markers' not in [e.id for e in alone.entities]
    with pytest.raises(ValueError, match='truth stamp 2 ns is not the estimate stamp 3000000000 ns'):
        model.update((t, m_hat, geom.M, cov), (2, geom.m, geom.M))


def test_channel_names_are_unique_and_under_view():
    assert len(set(CHANNELS.values())) == len(CHANNELS)
    assert all(name.startswith('/view/') for name in CHANNELS.values())


def test_foxglove_is_imported_only_by_the_view_server():
    """``foxglove-sdk`` is an extra: one module imports it, and only the commands that serve a view reach it."""
    users = []
    for path in sorted(SRC.rglob('*.py')):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ''] if isinstance(node, ast.ImportFrom) and not node.level else [])
            if any(n.split('.')[0] == 'foxglove' for n in names):
                users.append(str(path.relative_to(SRC)))
    assert sorted(set(users)) == ['view/server.py']


def test_quaternions_follow_the_project_convention():
    """The frames' rotations are quat_from_dcm(dcm_parent_from_child), w >= 0 (README, Rotations)."""
    M = dcm_from_rotvec(np.array([0.1, 0.2, -0.3]))
    tfs = chain_transforms('estimate', Chain.nominal(Geometry.from_config(load_scenario(PAPER_A).geometry)),
                           np.array([0.0, 60.0, 0.0]), M)
    ocs = next(t for t in tfs if t.child == 'estimate/ocs')
    assert ocs.rotation == pytest.approx(tuple(quat_from_dcm(M.T)), abs=0)
    assert ocs.rotation[3] >= 0 and math.isclose(sum(v * v for v in ocs.rotation), 1.0)


def test_the_view_options_of_run_and_replay():
    import argparse

    from insar_metrology.core.configtools import ConfigError
    from insar_metrology.view.config import DEFAULT_PORT, add_view_arguments, view_config

    p = argparse.ArgumentParser()
    add_view_arguments(p)
    assert view_config(p.parse_args([])) is None
    assert view_config(p.parse_args(['--view'])) == ViewConfig(port=DEFAULT_PORT) and DEFAULT_PORT == 8765
    assert view_config(p.parse_args(['--view-port', '0'])) == ViewConfig(port=0)          # implies --view
    assert view_config(p.parse_args(['--view-mcap', 'a.mcap'])) == ViewConfig(mcap='a.mcap')
    with pytest.raises(ConfigError, match='--view-port/--view-mcap: port: value 70000 is out of range'):
        view_config(p.parse_args(['--view-port', '70000']))
