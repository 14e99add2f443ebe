"""
Out-of-sequence measurements (#14 item 3): a part that arrives after its stamp was fused, within
``filter.max_lag_s``, is fused exactly by re-filtering from before its stamp, so shuffled
arrivals give the in-order filter; older parts are refused with :class:`TooLate` and counted;
the history stays bounded.
"""

from __future__ import annotations

import numpy as np
import pytest

from insar_metrology.core.assembler import PartRejected, TooLate
from insar_metrology.core.config import load_scenario
from insar_metrology.core.configtools import replace_path
from insar_metrology.core.fusion import FusionEngine
from insar_metrology.core.resources import config_path

T0 = 5_000_000_000                   # first stamp [ns]
MS = 1_000_000


@pytest.fixture(scope='module')
def cfg():
    c = load_scenario(config_path('paper_a.yaml'))
    # a guard that re-initialises after 3 rejections: its state must be restored by a re-filter
    c = replace_path(c, 'filter.lockout_count', 3)
    c = replace_path(c, 'filter.lockout_action', 'reinit')
    # fault detection off: its rejection-run test would flag the 5 cm laser run (one sign) at the
    # third rejection, before the guard re-initialises, and a late part is not screened (so the
    # shuffled and in-order runs would see different exclusions); this file tests the re-filter
    return replace_path(c, 'filter.fault_detection', False)


def _parts(engine: FusionEngine, n: int, seed: int) -> list[tuple]:
    """
    ``(stamp_ns, kind, j, value)`` of ``n`` stamps (kind 'marker' with its index ``j`` or
    'laser'): nominal measurements with the filter's own noise; laser samples 40..43 are 5 cm
    off (gated out: the lock-out guard re-initialises P at the third).
    """
    fm = engine.model
    rng = np.random.default_rng(seed)
    z = fm.meas.z0 + np.sqrt(np.diag(fm.R)) * rng.standard_normal((n, fm.meas.z0.size))
    z[40:44, 6:] += 0.05
    out = []
    for k in range(n):
        t_ns = T0 + k * engine.dt_ns
        out += [(t_ns, 'marker', j, z[k, 2 * j:2 * j + 2]) for j in range(3)]
        out.append((t_ns, 'laser', 3, z[k, 6:]))
    return out


def _add(engine: FusionEngine, part: tuple, now_ns: int) -> None:
    t_ns, kind, j, value = part
    if kind == 'marker':
        engine.add_marker(j, t_ns, value, now_ns)
    else:
        engine.add_laser(t_ns, value, now_ns)


def _in_order(engine: FusionEngine, parts: list[tuple]) -> None:
    """Feed the parts in stamp order, each arriving at its stamp."""
    for p in parts:
        _add(engine, p, p[0])
        engine.release(p[0])


def _run(engine: FusionEngine, parts: list[tuple], delays_ns: np.ndarray) -> dict:
    """Feed the parts in arrival order (stamp + delay); stamp -> the last event of that stamp."""
    arrival = np.array([p[0] for p in parts]) + delays_ns
    last = {}
    for i in np.argsort(arrival, kind='stable'):
        _add(engine, parts[i], int(arrival[i]))
        for ev in engine.release(int(arrival[i]), include_refiltered=True):
            last[ev.t_ns] = ev
    for ev in engine.release(int(arrival.max()) + 10**9, flush=True, include_refiltered=True):
        last[ev.t_ns] = ev
    return last


def _delays(n_parts: int, seed: int, late_fraction: float) -> np.ndarray:
    """0-20 ms for most parts; ``late_fraction`` of them 150-900 ms late (within the 1 s lag)."""
    rng = np.random.default_rng(seed)
    d = rng.uniform(0, 20 * MS, n_parts)
    late = rng.random(n_parts) < late_fraction
    d[late] = rng.uniform(150 * MS, 900 * MS, int(late.sum()))
    return d.astype(np.int64)


def test_shuffled_late_parts_give_the_in_order_filter(cfg):
    """Two implementations that must agree: in order, and 15 % of the parts up to 0.9 s late."""
    ref, eng = FusionEngine(cfg), FusionEngine(cfg)
    parts = _parts(ref, 120, seed=11)
    in_order = _run(ref, parts, np.zeros(len(parts), dtype=np.int64))
    shuffled = _run(eng, parts, _delays(len(parts), seed=12, late_fraction=0.15))
    # the regimes occurred: late parts re-filtered, the guard re-initialised P, nothing refused
    assert eng.assembler.late_parts['camera'] > 20 and eng.assembler.late_parts['laser'] > 5
    assert eng.refilters > 20 and eng.refiltered_sets > eng.refilters
    assert ref.refilters == 0 and ref.est.reinits >= 1
    assert eng.too_late == {'camera': 0, 'laser': 0}
    assert sorted(in_order) == sorted(shuffled) and len(in_order) == 120
    for t_ns, a in in_order.items():
        b = shuffled[t_ns]
        assert b.output is not None and a.output is not None
        np.testing.assert_allclose(b.output.error, a.output.error, rtol=0, atol=1e-9)
        np.testing.assert_allclose(b.output.error_cov, a.output.error_cov, rtol=1e-9, atol=0)
    np.testing.assert_allclose(eng.est.x, ref.est.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(eng.est.P, ref.est.P, rtol=1e-12, atol=0)
    # the counters are restored by each re-filter: nothing counted twice
    assert eng.est.updates == ref.est.updates and eng.est.rejections == ref.est.rejections
    assert eng.est.reinits == ref.est.reinits


def test_a_whole_set_that_arrives_late_is_inserted_between_fused_sets(cfg):
    ref, eng = FusionEngine(cfg), FusionEngine(cfg)
    parts = _parts(ref, 30, seed=13)
    delays = np.zeros(len(parts), dtype=np.int64)
    delays[4 * 10:4 * 11] = 500 * MS                   # every part of stamp 10, 0.5 s late
    a, b = _run(ref, parts, np.zeros(len(parts), dtype=np.int64)), _run(eng, parts, delays)
    assert eng.refilters >= 1 and eng.assembler.late_parts == {'camera': 3, 'laser': 1}
    np.testing.assert_allclose(eng.est.x, ref.est.x, rtol=0, atol=1e-12)
    assert sorted(a) == sorted(b)


def test_a_part_older_than_the_lag_is_refused_and_counted_and_changes_nothing(cfg):
    eng = FusionEngine(cfg)
    parts = _parts(eng, 40, seed=14)
    _in_order(eng, parts)
    x, P = eng.est.x.copy(), eng.est.P.copy()
    old = parts[0]                                     # stamp 0, 39 steps = 1.95 s before the last
    with pytest.raises(TooLate, match=r'^marker 1: stamp 5000000000 ns is 1\.950000 s before the last fused '
                                      r'stamp 6950000000 ns \(more than the lag filter\.max_lag_s 1\.0 s: '
                                      r'too late to be fused\)$'):
        _add(eng, old, parts[-1][0] + 10 * MS)
    assert eng.too_late == {'camera': 1, 'laser': 0}
    assert eng.release(parts[-1][0] + 20 * MS, include_refiltered=True) == []
    np.testing.assert_array_equal(eng.est.x, x)
    np.testing.assert_array_equal(eng.est.P, P)


def test_a_late_duplicate_is_refused(cfg):
    eng = FusionEngine(cfg)
    parts = _parts(eng, 10, seed=15)
    _in_order(eng, parts)
    with pytest.raises(PartRejected, match=r'^laser: duplicate stamp 5150000000 ns$'):
        eng.add_laser(T0 + 3 * eng.dt_ns, np.zeros(3), parts[-1][0])
    assert eng.refilters == 0


def test_with_no_lag_every_late_part_is_refused_as_before(cfg):
    eng = FusionEngine(replace_path(cfg, 'filter.max_lag_s', 0.0))
    parts = _parts(eng, 10, seed=16)
    _in_order(eng, parts)
    with pytest.raises(TooLate, match=r'^marker 2: stamp 5400000000 ns is not after the last fused stamp '
                                      r'5450000000 ns \(out of order or duplicate\)$'):
        eng.add_marker(1, T0 + 8 * eng.dt_ns, np.zeros(2), parts[-1][0])
    assert eng._history == [] and eng.too_late['camera'] == 1


def test_a_late_part_before_a_reinitialisation_is_refused(cfg):
    """After the filter re-initialised (safe state), its history starts again: older parts are too late."""
    eng = FusionEngine(cfg)
    parts = _parts(eng, 20, seed=17)
    _in_order(eng, parts[:40])                          # stamps 0..9
    eng._safe_state()
    for p in parts[40:]:
        if p[1] == 'laser' or p[0] > T0 + 10 * eng.dt_ns:
            _add(eng, p, p[0])
            eng.release(p[0])
    with pytest.raises(TooLate, match=r"before the filter's history"):
        eng.add_marker(0, T0 + 5 * eng.dt_ns, np.zeros(2), parts[-1][0])
    # a part inside the new history is still fused late: stamp 10's markers
    for j in range(3):
        eng.add_marker(j, T0 + 10 * eng.dt_ns, parts[40 + j][3], parts[-1][0])
    assert [e.refiltered for e in eng.release(parts[-1][0], include_refiltered=True)][:1] == [True]
    assert eng.too_late['camera'] == 1


def test_the_history_is_bounded_by_the_lag(cfg):
    eng = FusionEngine(replace_path(cfg, 'filter.max_lag_s', 0.5))
    parts = _parts(eng, 400, seed=18)
    _in_order(eng, parts)
    assert 10 <= len(eng._history) <= 11               # 0.5 s of 0.05 s sets
    assert len(eng.assembler.topic_stamps['laser']) <= 13
