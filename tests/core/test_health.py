"""The estimator's health state machine (core.health) on a fake clock: every transition, no DDS."""

import pytest

from insar_metrology.core.health import (STATE_COASTING, STATE_DEGRADED, STATE_INIT, STATE_OK, STATE_SAFE,
                                         HealthMonitor)

S = 1_000_000_000          # one second [ns]
ALL = (0, 1, 2)            # the expected markers


def _ok(t=1 * S) -> HealthMonitor:
    """A monitor that has published once at ``t`` with both sensors fresh."""
    h = HealthMonitor(sensor_timeout_s=0.25, coast_after_s=0.5)
    for topic in ('led1', 'led2', 'led3', 'laser'):
        h.arrived(topic, t)
    h.accepted('camera', t)
    h.accepted('laser', t)
    h.published()
    assert not h.update(t, True, t, ALL) and h.state == STATE_OK
    return h


def test_initialising_holds_until_the_first_estimate():
    h = HealthMonitor(0.25, 0.5)
    assert h.state == STATE_INIT
    assert not h.update(10 * S, False, -1, ALL)          # silence does not leave INITIALISING
    assert h.state == STATE_INIT
    h.published()
    assert h.state == STATE_OK


def test_a_stale_sensor_by_stamp_age_degrades_and_recovers():
    h = _ok()
    t = 1 * S + int(0.2 * S)
    h.arrived('laser', t)
    h.accepted('laser', t)
    h.arrived('led1', t)                                     # camera messages arrive but none accepted
    assert not h.update(t, True, t, ALL) and h.state == STATE_OK          # camera 0.2 s old: fresh
    t2 = 1 * S + int(0.3 * S)
    h.accepted('laser', t2)
    h.arrived('laser', t2)
    assert h.update(t2, True, t2, ALL) and h.state == STATE_DEGRADED      # camera 0.3 s old > 0.25 s
    assert h.stale_sensors(t2, ALL) == {'camera': 'timeout'}
    assert h.sensor_ages_s(t2)['camera'] == pytest.approx(0.3)
    h.accepted('camera', t2)
    assert h.update(t2, True, t2, ALL) and h.state == STATE_OK


def test_a_silent_topic_degrades_by_its_arrival_age_until_a_message_arrives():
    """The deadline contract, read from the clock: no middleware event is involved."""
    h = HealthMonitor(sensor_timeout_s=0.25, coast_after_s=0.5, silence_s={'camera': 0.125, 'laser': 0.125})
    for topic in ('led1', 'led2', 'led3', 'laser'):
        h.arrived(topic, 1 * S)
    h.accepted('camera', 1 * S)
    h.accepted('laser', 1 * S)
    h.published()
    t = 1 * S + int(0.1 * S)
    for topic in ('led3', 'laser'):                           # led1, led2 go quiet
        h.arrived(topic, t)
    t2 = 1 * S + int(0.2 * S)                                 # 0.2 s: past 0.125 s, before 0.25 s
    assert h.silent_topics(t2) == {'led1', 'led2'}
    assert h.stale_sensors(t2, ALL) == {}                     # one expected marker still heard
    assert h.stale_sensors(t2, (0, 1)) == {'camera': 'silent'}   # only the expected markers count
    t3 = 1 * S + int(0.24 * S)                                # led3 and the laser quiet too
    assert h.stale_sensors(t3, ALL) == {'camera': 'silent', 'laser': 'silent'}
    assert h.update(t3, True, 1 * S, ALL) and h.state == STATE_DEGRADED
    assert h.stale_events == {'camera': 1, 'laser': 1}
    assert not h.update(t3, True, 1 * S, ALL) and h.stale_events == {'camera': 1, 'laser': 1}  # still the same
    for topic in ('led1', 'led2', 'led3', 'laser'):
        h.arrived(topic, t3)
    assert h.update(t3, True, 1 * S, ALL) and h.state == STATE_OK
    h.update(t3 + int(0.13 * S), True, 1 * S, ALL)                      # silent again: a second event
    assert h.state == STATE_DEGRADED and h.stale_events == {'camera': 2, 'laser': 2}
    assert h.stale_sensors(1 * S + int(0.3 * S), ALL) == {'camera': 'timeout', 'laser': 'timeout'}


def test_no_silence_limit_without_a_deadline():
    """Sim time (no deadline): only the stamp age counts, however long the arrival gap."""
    h = _ok()
    t = 1 * S + int(0.2 * S)
    h.accepted('camera', t)
    h.accepted('laser', t)
    assert h.silent_topics(t + 10 * S) == set()
    assert h.stale_sensors(t, ALL) == {}


def test_silence_coasts_and_a_message_ends_it():
    h = _ok()
    t = 1 * S + int(0.6 * S)                                  # 0.6 s: no set fused, no message
    assert h.coasting(t, True, 1 * S)
    assert h.update(t, True, 1 * S, ALL) and h.state == STATE_COASTING
    assert not h.coasting(t, False, 1 * S)                    # never before the first update
    h.arrived('laser', t)                                     # a message: no longer silent
    assert h.update(t, True, 1 * S, ALL) and h.state == STATE_DEGRADED   # but its stamps are old


def test_safe_holds_until_the_next_published_estimate():
    h = _ok()
    h.integrity_failed()
    assert h.state == STATE_SAFE
    assert not h.update(1 * S, True, 1 * S, ALL) and h.state == STATE_SAFE   # fresh sensors do not end SAFE
    h.published()
    assert h.state == STATE_OK


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match='sensor_timeout_s and coast_after_s must be > 0'):
        HealthMonitor(0.0, 0.5)
    with pytest.raises(ValueError, match=r"^silence_s: sensor -> limit >= 0 \[s\] for \('camera', 'laser'\), "
                                         r"got \{'camera': -1.0\}$"):
        HealthMonitor(0.25, 0.5, silence_s={'camera': -1.0})
    with pytest.raises(ValueError, match=r'^silence_s: '):
        HealthMonitor(0.25, 0.5, silence_s={'radar': 1.0})


def test_a_sensor_never_heard_from_is_stale_but_not_a_stale_event():
    """At start-up the laser has not delivered yet: DEGRADED (honest), but no event is counted."""
    h = HealthMonitor(0.25, 0.5)
    h.arrived('led1', 1 * S)
    h.accepted('camera', 1 * S)
    h.published()
    assert h.update(1 * S, True, 1 * S, ALL) and h.state == STATE_DEGRADED
    assert h.stale_sensors(1 * S, ALL) == {'laser': 'timeout'} and h.stale_events == {'camera': 0, 'laser': 0}
    h.accepted('laser', 1 * S)
    assert h.update(1 * S, True, 1 * S, ALL) and h.state == STATE_OK
    assert h.update(1 * S + int(0.3 * S), True, 1 * S, ALL)                 # both go quiet
    assert h.stale_events == {'camera': 1, 'laser': 1}


def test_an_unisolated_fault_alarm_or_an_integrity_finding_degrades_until_cleared():
    """A state that says OK must be true: alarms the engine could not isolate are DEGRADED too."""
    for set_reason in ('unisolated_alarms', 'integrity_flagged'):
        h = _ok()
        getattr(h, set_reason)('laser: cusum y+ (unisolated: camera NIS inconsistent)')
        assert h.update(1 * S, True, 1 * S, ALL) and h.state == STATE_DEGRADED
        getattr(h, set_reason)('')
        assert h.update(1 * S, True, 1 * S, ALL) and h.state == STATE_OK
