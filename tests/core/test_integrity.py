"""
Graph integrity rules (core.integrity, no ROS): lock-on, re-lock, pinning, the flags and their
reasons, output watches, name clashes, and counters that cannot go negative.
"""

from __future__ import annotations

import numpy as np
import pytest

from insar_metrology.core.health import STATE_DEGRADED, STATE_OK, HealthMonitor
from insar_metrology.core.integrity import (Endpoint, InputLock, IntegrityMonitor, OutputWatch, Tally,
                                            full_name, node_clashes, shortfall)

S = 1_000_000_000
CAM = Endpoint(b'\x01' * 16, 'camera', '/')
INJ = Endpoint(b'\x02' * 16, 'injector', '/')
CAM2 = Endpoint(b'\x03' * 16, 'camera', '/')        # the camera restarted: a new publisher


def _lock(**kw) -> InputLock:
    return InputLock('/camera/led1', 'camera', relock_after_ns=kw.pop('relock', S), hold_ns=kw.pop('hold', 2 * S))


def test_the_first_publisher_is_locked_onto_and_another_is_never_fused():
    lock = _lock()
    lock.observe([CAM])
    assert lock.admit(CAM.gid, 0) and lock.locked == CAM.gid
    lock.observe([CAM, INJ])
    for k in range(1, 100):                           # interleaved, both at the full rate
        assert not lock.admit(INJ.gid, k * S // 20)
        assert lock.admit(CAM.gid, k * S // 20)
    assert lock.counts['admitted'] == 100 and lock.counts['foreign'] == 99 and lock.counts['relocks'] == 0
    why = lock.reason(5 * S)
    assert 'injector' in why and INJ.gid.hex() in why and CAM.gid.hex() in why


def test_the_contract_publisher_is_preferred_when_an_injector_speaks_first():
    lock = _lock()
    lock.observe([INJ, CAM])
    assert not lock.admit(INJ.gid, 0)                 # 'camera' is listed: the injector is not locked onto
    assert lock.admit(CAM.gid, 1)
    assert lock.locked == CAM.gid


def test_a_topic_not_published_yet_is_flagged_only_if_its_first_sample_is_ambiguous():
    """
    A marker out of the field of view from the start: its one listed publisher has sent nothing
    yet and is the one its first sample would lock; two publishers, or an injector beside the
    contract's, are flagged before any sample (regression: the one publisher was 'other than the
    one fused (none yet)', and the estimator DEGRADED for as long as the marker was unseen).
    """
    lock = _lock()
    lock.observe([CAM])
    assert lock.others(0) == [] and lock.reason(0) == ''
    lock.observe([CAM, INJ])                          # the contract's publisher and an injector
    assert lock.others(0) == [INJ]
    assert lock.reason(0) == ('/camera/led1: 1 publisher(s) other than the one fused (none yet): '
                              f'{INJ.label()} (0 samples not fused)')
    lock.observe([CAM, CAM2])                         # two with the contract's name: either could lock
    assert lock.others(0) == [CAM, CAM2]
    free = InputLock('/camera/led1')                  # no contract name: one is clean, two are not
    free.observe([INJ])
    assert free.others(0) == []
    free.observe([INJ, CAM])
    assert len(free.others(0)) == 2


def test_a_publisher_of_another_type_is_flagged_by_its_type_and_never_a_candidate():
    """
    A driver publishing ``Vector3Stamped`` on the laser's topic: DDS delivers none of it, so it is
    no candidate for the lock and no 'other publisher' of the fused stream; it is flagged by its
    type beside the contract's (regression: it read '1 publisher(s) other than the one fused
    (none yet)', the type never named).
    """
    point, vector = 'geometry_msgs/msg/PointStamped', 'geometry_msgs/msg/Vector3Stamped'
    laser = Endpoint(b'\x04' * 16, 'laser_rangefinder', '/', point)
    wrong = Endpoint(b'\x05' * 16, 'driver', '/', vector)
    lock = InputLock('/laser/reflector', 'laser_rangefinder', expected_type=point)
    lock.observe([wrong])
    assert lock.others(0) == [] and lock.mistyped == [wrong]
    assert lock.reason(0) == ('/laser/reflector: 1 publisher(s) of type geometry_msgs/msg/Vector3Stamped, not '
                              f'geometry_msgs/msg/PointStamped (no sample of it arrives): {wrong.label()}')
    lock.observe([wrong, laser])
    assert lock.admit(laser.gid, 0) and lock.others(0) == []
    assert lock.reason(0).startswith('/laser/reflector: 1 publisher(s) of type geometry_msgs/msg/Vector3Stamped')
    lock.observe([laser])
    assert lock.reason(0) == '' and lock.mistyped == []
    untyped = InputLock('/laser/reflector', 'laser_rangefinder')      # no expected type: any
    untyped.observe([wrong])
    assert untyped.mistyped == [] and untyped.reason(0) == ''


def test_a_sensor_restarted_while_its_marker_is_out_of_view_is_not_flagged():
    """
    Review: after a camera restart (the locked publisher gone from the graph, the new one listed)
    with the marker out of view, the one new publisher read 'other than the one fused' until the
    marker came back (the estimator DEGRADED); the next sample would lock it, so it is no other.
    """
    lock = _lock()
    lock.observe([CAM])
    assert lock.admit(CAM.gid, 0)
    lock.observe([CAM2])                              # restarted: CAM gone, CAM2 listed, nothing sent
    assert lock.others(10 * S) == [] and lock.reason(10 * S) == ''
    lock.observe([CAM2, INJ])                         # and an injector beside it: that one is flagged
    assert lock.others(10 * S) == [INJ]


def test_a_restarted_sensor_is_locked_onto_again():
    lock = _lock()
    lock.observe([CAM])
    assert lock.admit(CAM.gid, 0)
    lock.observe([CAM2])                              # old publisher gone, a new one in its place
    assert lock.admit(CAM2.gid, S // 10)              # at once: no silence needed
    assert lock.locked == CAM2.gid and lock.counts['relocks'] == 1
    assert lock.reason(S // 10) == ''                 # a clean graph: not flagged
    assert not lock.admit(CAM.gid, S // 5)            # the old GID is foreign now


def test_a_killed_sensor_still_listed_is_replaced_after_its_silence_only():
    lock = _lock(relock=S)
    lock.observe([CAM])
    assert lock.admit(CAM.gid, 0)
    lock.observe([CAM, CAM2])                         # the dead one is listed until its lease expires
    assert not lock.admit(CAM2.gid, S // 2)           # within relock_after: foreign
    assert lock.admit(CAM2.gid, S + S // 2)           # silent for longer: re-locked
    assert lock.retired == {CAM.gid}
    assert lock.reason(5 * S) == ''                   # the retired one is not reported while silent
    assert not lock.admit(CAM.gid, 5 * S)             # ... and foreign if it speaks again
    assert 'camera' in lock.reason(5 * S)
    lock.observe([CAM2])
    assert lock.retired == set()


def test_an_injector_cannot_take_over_while_the_sensor_delivers():
    lock = _lock(relock=S)
    lock.observe([CAM, INJ])
    t = 0
    for k in range(2000):                             # 100 s at 20 Hz
        t = k * S // 20
        assert lock.admit(CAM.gid, t)
        assert not lock.admit(INJ.gid, t + 1)
    assert lock.locked == CAM.gid and lock.counts['relocks'] == 0


def test_a_pinned_lock_fuses_only_its_publisher_whatever_the_graph_says():
    lock = _lock(relock=S)
    lock.pin(CAM.gid)
    lock.observe([INJ])                               # even with the pinned one not listed
    assert not lock.admit(INJ.gid, 10 * S)
    assert lock.admit(CAM.gid, 100 * S)
    assert not lock.admit(INJ.gid, 200 * S)           # nor after any silence
    assert lock.locked == CAM.gid


def test_the_flag_holds_after_the_last_foreign_sample_then_clears():
    lock = _lock(hold=2 * S)
    lock.observe([CAM])
    lock.admit(CAM.gid, 0)
    lock.admit(INJ.gid, S)                            # never listed: named by its GID
    assert INJ.gid.hex() in lock.reason(2 * S)
    assert lock.reason(3 * S + 1) == ''
    lock.observe([CAM, INJ])                          # listed: flagged as long as it is
    assert 'injector' in lock.reason(100 * S)


def test_output_watch_reports_the_publishers_that_are_not_the_nodes_own():
    own = Endpoint(b'\x0a' * 16, 'estimator', '/')
    other = Endpoint(b'\x0b' * 16, 'estimator', '/')
    w = OutputWatch('/baseline')
    w.own.add(own.gid)
    w.observe([own])
    assert w.reason() == ''
    w.observe([own, other])
    assert w.others() == [other] and other.gid.hex() in w.reason() and '/estimator' in w.reason()


def test_name_clashes_and_the_monitor_history():
    assert node_clashes('/estimator', ['/estimator', '/camera']) == 0
    assert node_clashes('/estimator', ['/estimator', '/estimator', '/left/estimator']) == 1
    assert full_name('estimator', '/left') == '/left/estimator' and full_name('camera') == '/camera'
    mon = IntegrityMonitor('/estimator', {'/camera/led1': 'camera'}, ['/baseline'])
    mon.observe({'/camera/led1': [CAM]}, ['/estimator'])
    assert mon.admit('/camera/led1', CAM.gid, 0) and mon.reasons(0) == []
    mon.observe({'/camera/led1': [CAM], '/baseline': [Endpoint(b'\x0b' * 16, 'estimator')]},
                ['/estimator', '/estimator'])
    now = mon.reasons(0)
    assert len(now) == 2 and mon.clashes == 1 and mon.clash_events == 1
    mon.observe({'/camera/led1': [CAM]}, ['/estimator'])
    assert mon.reasons(0) == [] and len(mon.history) == 2   # what was seen is kept for the summary


def test_counters_cannot_go_negative():
    t = Tally('a')
    t.add('a', 3)
    with pytest.raises(ValueError, match='only go up'):
        t.add('a', -1)
    assert t['a'] == 3
    rng = np.random.default_rng(14)
    for published, received in rng.integers(0, 1000, size=(500, 2)):
        d = shortfall(published, received)
        assert d >= 0 and d == (published - received if published >= received else 0)
    # a lock's counters under any sequence of samples
    lock = _lock(relock=S // 4)
    gids = [CAM.gid, INJ.gid, CAM2.gid]
    t_ns = 0
    for k in rng.integers(0, 3, size=2000):
        t_ns += int(rng.integers(0, S // 5))
        if rng.random() < 0.05:
            lock.observe([Endpoint(g) for g in gids if rng.random() < 0.7])
        lock.admit(gids[k], t_ns)
        assert all(v >= 0 for v in lock.counts.as_dict().values())
    c = lock.counts
    assert c['admitted'] + c['foreign'] == 2000 and sum(lock.foreign_by_gid.values()) == c['foreign']


def test_an_integrity_flag_makes_the_health_degraded_until_cleared():
    h = HealthMonitor(1.0, 5.0)
    h.accepted('camera', 0)
    h.accepted('laser', 0)
    h.published()
    assert not h.update(S // 10, True, S // 10, [0, 1, 2]) and h.state == STATE_OK
    h.integrity_flagged('/camera/led1: 1 publisher(s) other than the one fused ...')
    assert h.update(S // 5, True, S // 5, [0, 1, 2]) and h.state == STATE_DEGRADED
    h.integrity_flagged('')
    assert h.update(S // 4, True, S // 4, [0, 1, 2]) and h.state == STATE_OK
