"""
The frozen-sensor test (filter.fault_frozen_camera / _laser, core/faults.py SensorMonitor, core/fusion.py):
a sensor whose raw measurement repeats bit for bit (a driver resending its last frame) is excluded
by name, whatever the other sensor, and the estimate stays inside its 3 sigma; no flag on clean data.
"""

from pathlib import Path

import pytest

from insar_metrology.core.config import load_scenario
from insar_metrology.core.configtools import replace_path
from insar_metrology.core.faults import FaultSettings, SensorMonitor
from insar_metrology.offline.faults import fault_run

CONFIG = Path(__file__).resolve().parents[2] / 'config'
N = {'camera': 3, 'laser': 10}                    # filter.fault_frozen_camera / _laser (defaults) [samples]


@pytest.mark.parametrize('name, sensor', [('paper_a', 'camera'), ('paper_a', 'laser'), ('srtm', 'camera')])
def test_a_frozen_sensor_is_excluded_by_name_and_the_estimate_stays_inside(name, sensor):
    """
    Regression (paper_a, camera frozen): the filter followed the frozen camera (1 mm-per-step
    walk, 1 um centroid noise), the laser's CUSUM alarmed and the laser was excluded, the error
    reached 20 mm against a published 0.07 mm sigma.  Now the N-th identical measurement
    excludes the frozen sensor, the roll-back takes its N samples out, and after the freeze the
    recovery test re-admits it.
    """
    cfg = load_scenario(CONFIG / f'{name}.yaml')
    n = N[sensor]
    assert getattr(cfg.filter, f'fault_frozen_{sensor}') == n
    r = fault_run(cfg, sensor, 0, 0.0, onset_s=10.0, end_s=20.0, duration_s=30.0, seed=2, frozen=True)
    assert r.false_flags == 0
    assert r.reasons[0] == f'{sensor}: frozen: {n} identical measurements in a row', r.reasons
    assert all(x.startswith(f'{sensor}: ') for x in r.reasons), r.reasons   # never the other sensor
    assert r.delay == n - 2                       # the last sample before the onset is the first of them
    assert r.fused_while_flagged == 0
    before = r.inside_fraction(0, r.onset_k)
    # (the estimates published before the detection are not recalled: the n - 1 of the delay)
    during, after = r.inside_fraction(r.onset_k + n - 1, r.end_k), r.inside_fraction(r.end_k, 10**9)
    assert during >= min(0.97, before - 0.02) and after >= min(0.97, before - 0.02), (before, during, after)
    assert r.readmit_k is not None and r.readmit_k - r.end_k + 1 <= cfg.filter.fault_recovery_window + 2


def test_the_frozen_test_is_off_at_zero_and_clean_data_never_repeats():
    cfg = replace_path(load_scenario(CONFIG / 'paper_a.yaml'), 'filter.fault_frozen_camera', 0)
    r = fault_run(cfg, 'camera', 0, 0.0, onset_s=10.0, end_s=20.0, duration_s=30.0, seed=2, frozen=True)
    assert not any('frozen' in x for x in r.reasons), r.reasons
    clean = fault_run(load_scenario(CONFIG / 'paper_a.yaml'), 'camera', 0, 0.0, onset_s=10.0, end_s=10.0,
                      duration_s=30.0, seed=2)
    assert clean.reasons == [] and clean.false_flags == 0


def test_the_monitor_counts_repeats_in_a_row_and_only_a_frozen_run_restarts_recovery():
    m = SensorMonitor('laser', FaultSettings(frozen_laser=4, frozen_camera=2, recovery_window=3))
    e = [0.1, -0.2, 0.3]
    assert [m.observe(e, None, True, repeat=r) for r in (False, True, True, False, True, True)] == [''] * 6
    assert m.observe(e, None, True, repeat=True) == 'fault'        # the 4th identical in a row
    assert m.certain and m.reason == 'laser: frozen: 4 identical measurements in a row'
    assert m.rollback_samples == 3                                 # the repeats (the first is the last real one)
    # still frozen: no recovery; then a chance repeat (a quantised sensor) is no clean sample but
    # does not restart the count (review: one repeat per ~30 samples kept recovery at ~437 samples)
    assert [m.observe(e, None, True, repeat=r) for r in (True, False, True, False)] == [''] * 4
    assert m.observe(e, None, True, repeat=False) == 'recovered'   # the 3rd clean, distinct sample
    assert not m.faulted and m.reason == ''


@pytest.mark.parametrize('n', [0, 1])
def test_fewer_than_two_samples_mean_no_test(n):
    """Review: fault_frozen_laser 1 excluded a clean laser for good ('frozen: 1 identical ...')."""
    m = SensorMonitor('laser', FaultSettings(frozen_laser=n))
    assert all(m.observe([0.1, 0.2, 0.3], None, True, repeat=r) == '' for r in (False, True, True, True))
    assert not m.faulted
