"""MeasurementAssembler on its own: sets by stamp, release order, waits, rejections, load bounds."""

import numpy as np
import pytest

from insar_metrology.core.assembler import MeasurementAssembler, Overrun, PartRejected

DT = 50_000_000                     # 0.05 s [ns]
T0 = 1_000_000_000
WAIT = 100_000_000                  # max_wait 0.1 s


def _asm(**kw) -> MeasurementAssembler:
    return MeasurementAssembler(DT, {'camera': 1, 'laser': 1}, WAIT, 10 * DT,
                                part_names=('led one', 'led two', 'led three', 'the laser'), **kw)


def _full(a, t, now):
    for j in range(3):
        a.add_marker(j, t, (1e-3 * j, -1e-3 * j), now)
    a.add_laser(t, (0.1, 60.0, 0.2), now)


def test_a_set_is_released_when_complete_and_not_before():
    a = _asm()
    for j in range(3):
        a.add_marker(j, T0, (0.0, 0.0), T0)
    assert a.release(T0) == []                           # the laser part is still expected
    a.add_laser(T0, (0.1, 60.0, 0.2), T0)
    (s,) = a.release(T0)
    assert s.t_ns == T0 and set(s.markers) == {0, 1, 2}
    np.testing.assert_array_equal(s.laser, [0.1, 60.0, 0.2])


def test_sets_come_out_in_stamp_order_with_topics_interleaved():
    """Each topic arrives in order, the topics in any order among themselves."""
    a = _asm()
    t1, t2 = T0, T0 + DT
    for t in (t1, t2):                                   # the camera runs a frame ahead
        for j in range(3):
            a.add_marker(j, t, (0.0, 0.0), t2)
    assert a.release(t2) == []                           # the laser is awaited for both
    a.add_laser(t1, (0.0, 60.0, 0.0), t2)
    a.add_laser(t2, (0.0, 60.0, 0.0), t2)
    assert [s.t_ns for s in a.release(t2)] == [t1, t2]
    with pytest.raises(PartRejected, match=r'^the laser: stamp .* is not after the last fused stamp'):
        a.add_laser(t1, (0.0, 60.0, 0.0), t2)


def test_an_incomplete_set_is_released_after_max_wait():
    a = _asm()
    a.add_laser(T0, (0.0, 60.0, 0.0), T0)
    assert a.release(T0 + WAIT) == []                    # exactly max_wait: still waiting
    (s,) = a.release(T0 + WAIT + 1)
    assert s.markers == {} and s.laser is not None


def test_late_duplicate_and_future_parts_are_rejected_by_name():
    a = _asm()
    _full(a, T0, T0)
    a.release(T0)
    with pytest.raises(PartRejected, match=r'^the laser: stamp 1000000000 ns is not after the last fused stamp'):
        a.add_laser(T0, (0.0, 60.0, 0.0), T0 + DT)
    a.add_marker(1, T0 + DT, (0.0, 0.0), T0 + DT)
    with pytest.raises(PartRejected, match=r'^led two: duplicate stamp'):
        a.add_marker(1, T0 + DT, (0.0, 0.0), T0 + DT)
    with pytest.raises(PartRejected, match=r'^led three: '):
        a.add_marker(2, T0 + 20 * DT, (0.0, 0.0), T0 + DT)      # 19 periods ahead of the clock


def test_a_babbling_sensor_is_an_overrun_and_pending_stamps_are_bounded():
    a = _asm(min_spacing=0.5, max_pending=3)
    a.add_laser(T0, (0.0, 60.0, 0.0), T0)
    with pytest.raises(Overrun):
        a.add_laser(T0 + DT // 4, (0.0, 60.0, 0.0), T0)       # a quarter period later
    for k in range(1, 6):                                    # laser only: the camera is awaited
        a.add_laser(T0 + k * DT, (0.0, 60.0, 0.0), T0)
    out = a.release(T0)
    assert len(a.pending) == 3 and a.overflows == len(out) == 3


def test_part_names_must_be_four():
    with pytest.raises(ValueError, match='part_names: 4 names'):
        MeasurementAssembler(DT, {'camera': 1, 'laser': 1}, WAIT, DT, part_names=('a', 'b'))


def test_interleaved_marker_topics_do_not_release_a_frame_early():
    """Marker 1's next frame arriving before markers 2 and 3 of this one (their topics are separate
    queues) does not complete the frame; the camera two frames ahead does (a marker out of view)."""
    a = _asm()
    _full(a, T0, T0)
    a.release(T0)
    t1, t2, t3 = T0 + DT, T0 + 2 * DT, T0 + 3 * DT
    a.add_laser(t1, (0.1, 60.0, 0.2), t1)
    a.add_marker(0, t1, (0.0, 0.0), t1)
    a.add_marker(0, t2, (0.0, 0.0), t1)                 # marker 1 of the next frame first
    assert a.release(t1) == []                          # markers 2, 3 of t1 still to come
    a.add_marker(1, t1, (0.0, 0.0), t1)
    a.add_marker(2, t1, (0.0, 0.0), t1)
    (s,) = a.release(t1)
    assert s.t_ns == t1 and set(s.markers) == {0, 1, 2}
    # marker 3 out of view from t2 on: the camera two frames ahead completes t2 without it
    a.add_marker(1, t2, (0.0, 0.0), t2)
    a.add_laser(t2, (0.1, 60.0, 0.2), t2)
    assert a.release(t2) == []
    a.add_marker(0, t3 + DT, (0.0, 0.0), t2)
    (s,) = a.release(t2)
    assert s.t_ns == t2 and set(s.markers) == {0, 1}
