"""
FusionEngine on its own (no DDS): the same sets fused as a directly driven BaselineEstimator,
nothing before the first accepted update, the integrity check and its re-initialisation,
coasting that leaves the filter untouched, and the ceilings it derives from the scenario.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from insar_metrology.core.config import load_scenario
from insar_metrology.core.configtools import replace_path
from insar_metrology.core.estimator import BaselineEstimator
from insar_metrology.core.fusion import FusionEngine, positive_definite, variance_ceilings
from insar_metrology.core.resources import config_path
from insar_metrology.core.state import BIAS_ATT, BIAS_POS, MODES

T0 = 5_000_000_000                   # first stamp [ns]


@pytest.fixture(scope='module')
def cfg():
    return load_scenario(config_path('paper_a.yaml'))


def _stream(engine: FusionEngine, n: int, seed: int = 3):
    """n steps of nominal measurements plus the filter's own measurement noise (seeded)."""
    fm = engine.model
    rng = np.random.default_rng(seed)
    z = fm.meas.z0 + np.sqrt(np.diag(fm.R)) * rng.standard_normal((n, fm.meas.z0.size))
    return [(T0 + k * engine.dt_ns, z[k, :6].reshape(3, 2), z[k, 6:]) for k in range(n)]


def _feed(engine: FusionEngine, t_ns: int, xy: np.ndarray, v: np.ndarray) -> list:
    for j in range(3):
        engine.add_marker(j, t_ns, xy[j], t_ns)
    engine.add_laser(t_ns, v, t_ns)
    return engine.release(t_ns)


def test_the_engine_fuses_what_a_directly_driven_estimator_fuses(cfg):
    """
    Two implementations that must agree: engine (assembler, origin, order) and the filter (the
    filter's own covariance: no bias hypotheses, ``filter.fault_prior`` 0; with them,
    tests/core/test_bias_hypothesis.py).
    """
    eng = FusionEngine(replace_path(cfg, 'filter.fault_prior', 0.0))
    est = BaselineEstimator(eng.model, var_ceiling=variance_ceilings(cfg, eng.model.P0))
    origin = T0 - eng.dt_ns
    for t_ns, xy, v in _stream(eng, 60):
        (ev,) = _feed(eng, t_ns, xy, v)
        t = (t_ns - origin) * 1e-9
        est.update_set(t, (xy, np.ones(3, dtype=bool)), v)      # one set: camera, then laser
        ref = est.output()
        assert ev.t_ns == t_ns and ev.output is not None and ev.safe_reason == ''
        np.testing.assert_allclose(ev.output.m, ref.m, rtol=0, atol=1e-15)
        np.testing.assert_allclose(ev.output.error_cov, ref.error_cov, rtol=1e-15, atol=0)
    assert eng.est.updates == est.updates and eng.last_fused_ns == T0 + 59 * eng.dt_ns


def test_nis_and_dof_of_a_set_add_camera_and_laser(cfg):
    eng = FusionEngine(cfg)
    (ev,) = _feed(eng, *_stream(eng, 1)[0])
    assert ev.dof == {'camera': 6, 'laser': 3}
    total, dof = ev.nis_total
    assert dof == 9 and math.isclose(total, ev.nis['camera'] + ev.nis['laser'])


def test_nothing_is_output_before_the_first_accepted_update(cfg):
    """A set whose every update is gated out gives no estimate; the next good one does."""
    eng = FusionEngine(cfg)
    (t_ns, xy, v), (t2, xy2, v2) = _stream(eng, 2)
    (ev,) = _feed(eng, t_ns, xy + 1.0, v + 100.0)        # metres off: both gated out
    assert not ev.accepted and ev.output is None and not eng.initialised
    (ev2,) = _feed(eng, t2, xy2, v2)
    assert ev2.accepted and ev2.output is not None and eng.initialised


def test_a_corrupt_state_is_never_output_and_the_filter_reinitialises(cfg):
    eng = FusionEngine(cfg)
    s = _stream(eng, 10)
    for item in s[:5]:
        _feed(eng, *item)
    updates_before = dict(eng.est.updates)
    eng.est.x[0] = np.nan                                # corrupted from outside
    (ev,) = _feed(eng, *s[5])
    assert ev.output is None and ev.safe_reason != '' and eng.safe_entries == 1
    assert not eng.initialised and eng.origin_ns is None
    assert np.all(np.isfinite(eng.est.x)) and np.array_equal(eng.est.P, eng.model.P0)
    assert eng.est.updates['camera'] >= updates_before['camera']           # life counters kept
    (ev,) = _feed(eng, *s[6])                            # re-initialised from the next set
    assert ev.output is not None and eng.initialised and eng.origin_ns == s[6][0] - eng.dt_ns


def test_coasting_predicts_without_touching_the_filter(cfg):
    a, b = FusionEngine(cfg), FusionEngine(cfg)
    s = _stream(a, 20)
    assert a.coast(T0) is None                           # before the first accepted update
    for item in s[:10]:
        _feed(a, *item)
        _feed(b, *item)
    last = s[9][0]
    assert a.coast(last) is None                         # not after the last fused stamp
    ev = a.coast(last + 4 * a.dt_ns)
    fused = b.est.output()
    assert ev.t_ns == last + 4 * a.dt_ns and ev.output is not None and a.coasted == 1
    # the position error grows with the bias random walk (the attitude rows carry the modes,
    # whose variance oscillates over a few steps)
    assert np.all(np.diag(ev.output.error_cov)[:3] > np.diag(fused.error_cov)[:3])
    assert ev.output.sigma_length_m > fused.sigma_length_m
    for item in s[10:]:                                  # the coasted engine fuses as the other
        (ea,) = _feed(a, *item)
        (eb,) = _feed(b, *item)
        np.testing.assert_array_equal(ea.output.m, eb.output.m)
        np.testing.assert_array_equal(ea.output.error_cov, eb.output.error_cov)


def test_ceilings_come_from_the_scenario_and_never_cut_the_prior(cfg):
    f = cfg.filter
    c = variance_ceilings(cfg, np.zeros((16, 16)))
    assert np.all(c[BIAS_POS] == f.max_position_var_m2) and np.all(c[BIAS_ATT] == f.max_attitude_var_rad2)
    assert np.all(c[MODES] == f.max_modal_var)
    big = np.diag(np.full(16, 10.0 * max(f.max_position_var_m2, f.max_attitude_var_rad2, f.max_modal_var)))
    np.testing.assert_array_equal(variance_ceilings(cfg, big), np.diag(big))
    small = replace_path(cfg, 'filter.max_position_var_m2', 1e-12)
    eng = FusionEngine(small)
    assert np.all(eng.var_ceiling[BIAS_POS] == np.maximum(1e-12, np.diag(eng.model.P0)[BIAS_POS]))


@pytest.mark.parametrize('name, C, ok', [
    ('spd', np.diag([1.0, 2.0, 3.0]), True),
    ('nan', np.diag([1.0, np.nan, 3.0]), False),
    ('inf', np.diag([1.0, np.inf, 3.0]), False),
    ('asymmetric', np.array([[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), False),
    ('indefinite', np.diag([1.0, -1e-3, 3.0]), False),
    ('singular', np.diag([1.0, 0.0, 3.0]), False),
])
def test_positive_definite(name, C, ok):
    assert bool(positive_definite(C)) is ok, name
