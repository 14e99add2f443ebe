"""
Late measurements over real DDS (#14 item 3): the estimator node, fed a trajectory whose every
fifth laser sample arrives six steps (0.3 s) late, ends in the same filter state as the fusion
engine fed the same data in order; nothing is refused, and a sample older than
``filter.max_lag_s`` is refused and counted.
"""

from __future__ import annotations

import numpy as np
import pytest

from robust_harness import trajectory

STEPS, EVERY, LATE = 60, 5, 6


def _reference(cfg, traj, f: float) -> np.ndarray:
    """The fusion engine alone, the same parts in stamp order (converted as the node converts them)."""
    from insar_metrology.core.fusion import FusionEngine
    from insar_metrology.nodes.common import LED_TOPICS
    from insar_metrology.nodes.convert import image_point

    eng = FusionEngine(cfg)
    for k in range(STEPS):
        t = int(traj.t_ns[k])
        for j in range(3):
            p = np.array([traj.zc[k][2 * j], -f, traj.zc[k][2 * j + 1]])
            eng.add_marker(j, t, image_point(p, f, LED_TOPICS[j]), t)
        eng.add_laser(t, np.asarray(traj.zl[k], dtype=float), t)
        eng.release(t)
    eng.release(int(traj.t_ns[STEPS - 1]) + 10**9, flush=True)
    return eng.est.x.copy(), eng.est.P.copy()


def test_late_laser_samples_over_dds_give_the_in_order_filter(rig):
    r = rig()
    traj = trajectory(r.cfg, STEPS + 2, seed=141)
    held = []
    for k in range(STEPS):
        r.step(traj, k, laser=k % EVERY != 0 or k == 0)
        if k % EVERY == 0 and k:
            held.append(k)
        while held and held[0] + LATE <= k:             # a held sample, LATE steps after its stamp
            j = held.pop(0)
            r.send_laser(int(traj.t_ns[j]), traj.zl[j])
            r.settle()
    for j in held:
        r.send_laser(int(traj.t_ns[j]), traj.zl[j])
    r.settle()
    r.clock(int(traj.t_ns[STEPS + 1]))                  # past max_wait: the last set is released
    last = int(traj.t_ns[STEPS - 1])
    assert r.spin_until(lambda: r.est.engine.last_fused_ns == last and not r.est.engine.assembler.pending, 10.0)
    v = r.values()
    n_late = len(range(EVERY, STEPS, EVERY))
    assert v['late_laser'] == n_late and v['refilters'] >= n_late - 1, v
    assert v['too_late_laser'] == 0 and v['invalid_laser'] == 0 and v['callback_errors'] == 0, v
    x, P = _reference(r.cfg, traj, r.f)
    np.testing.assert_allclose(r.est.engine.est.x, x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(r.est.engine.est.P, P, rtol=1e-9, atol=0)
    # a sample older than the lag (1 s = 20 steps) is refused, counted, and changes nothing
    before = r.est.engine.est.x.copy()
    r.send_laser(int(traj.t_ns[STEPS - 30]) + 1, traj.zl[STEPS - 30])
    r.settle()
    assert r.values()['too_late_laser'] == 1
    np.testing.assert_array_equal(r.est.engine.est.x, before)


@pytest.mark.parametrize('lag', [0.0])
def test_with_no_lag_a_late_sample_is_refused_over_dds(rig, lag):
    r = rig(params={'filter.max_lag_s': lag})
    traj = trajectory(r.cfg, 12, seed=142)
    r.run(traj, range(0, 10), laser=True)
    r.run(traj, range(10, 11), laser=False)
    r.step(traj, 11)
    r.send_laser(int(traj.t_ns[10]), traj.zl[10])         # after stamp 10 was fused without it
    r.settle()
    v = r.values()
    assert v['too_late_laser'] == 1 and v['late_laser'] == 0 and v['refilters'] == 0, v
