"""
Regressions of a review of the frozen-sensor test (core/faults.py, core/fusion.py), each
reproduced on the code it fixed (the reviewer's reproductions): a frozen camera with one marker
topic late every other frame; a re-initialisation while a sensor is frozen (the frozen camera was
fused into the new filter, its first output 8.5 sigma off with no fault); fault_frozen_* 1; both
sensors excluded (0 / 0 in the matched statistics); a chance repeat of a quantised laser
restarting every recovery test.  One simulated paper_a run fed through FusionEngine with edits.
"""

import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from insar_metrology.core.faults import FaultSettings, SensorMonitor
from insar_metrology.core.fusion import FusionEngine
from insar_metrology.core.health import HealthMonitor
from insar_metrology.core.config import load_scenario
from insar_metrology.core.configtools import replace_path
from insar_metrology.core.simulation import simulate
from insar_metrology.offline.faults import _T0_NS, feed_raw_step

CONFIG = Path(__file__).resolve().parents[2] / 'config'

def load(name='paper_a', **over):
    cfg = load_scenario(CONFIG / f'{name}.yaml')
    for k, v in over.items():
        cfg = replace_path(cfg, k.replace('__', '.'), v)
    return cfg

def sim(cfg, duration_s=30.0, seed=2):
    return simulate(cfg, runs=1, seed=seed, duration_s=duration_s, keep_runs=1)

def run(cfg, res, edit=None, eng=None):
    """edit(k, zc, mc, fc, zl, fl) may modify arrays in place at step k before feeding."""
    dt = cfg.simulation.dt_s
    zc, mc, fc = [a.copy() for a in res.raw_run0['camera']]
    zl, _, fl = [a.copy() for a in res.raw_run0['laser']]
    eng = eng or FusionEngine(cfg)
    T = res.fm.mast.T
    rec = []
    def record(evs):
        for ev in evs:
            k = int(round((ev.t_ns - _T0_NS) / (dt * 1e9)))
            d = dict(k=k, faults=dict(ev.faults), safe=ev.safe_reason, out=ev.output is not None,
                     unis=dict(eng.unisolated), dof=dict(ev.dof))
            if ev.output is not None:
                err = ev.output.error - T @ res.x_true[k, 0]
                C = ev.output.error_cov
                d['inside'] = bool(np.all(np.abs(err) <= 3.0 * np.sqrt(np.diag(C))))
                d['err'] = float(np.max(np.abs(err))); d['sig'] = float(np.sqrt(np.max(np.diag(C))))
            rec.append(d)
    for k in range(1, res.steps + 1):
        t_ns = _T0_NS + int(round(res.t[k] * 1e9))
        if edit: edit(k, zc, mc, fc, zl, fl)
        feed_raw_step(eng, (zc, mc, fc), (zl, fl), k, t_ns)
        record(eng.release(t_ns))
    record(eng.release(_T0_NS + int(round(res.t[-1] * 1e9)) + 10**9, flush=True))
    return eng, rec

def summary(rec, k0, k1):
    r = [d for d in rec if k0 <= d['k'] < k1 and d['out']]
    ins = [d['inside'] for d in r]
    return dict(n=len(r), inside=float(np.mean(ins)) if ins else math.nan,
                faulted=sum(bool(d['faults']) for d in r), safe=sum(bool(d['safe']) for d in rec if k0 <= d['k'] < k1))




def _engine_with_safe_at(cfg, n_at):
    class E(FusionEngine):
        n = 0
        def _fuse(self, mset):
            E.n += 1
            if E.n == n_at:
                self._safe_state()         # what an integrity failure does (_failed / coast)
            return super()._fuse(mset)
    return E(cfg)


def test_a_reinitialisation_while_a_sensor_is_frozen_never_fuses_it():
    """camera frozen from 10 s on; the engine re-initialises at 15 s.  SensorMonitor.clear() admits the
    frozen camera, _screen does not run before `initialised`, the lock-out guard widens the gate after
    10 rejections and the frozen camera is fused into the new filter: the first output after SAFE has
    no fault (the node goes SAFE -> OK) and is far outside its covariance."""
    cfg = load(); res = sim(cfg, 17.0)
    on = 200
    def frz(k, zc, mc, fc, zl, fl):
        if k >= on:
            zc[k] = zc[on - 1]; mc[k] = mc[on - 1]
    eng, rec = run(cfg, res, frz, eng=_engine_with_safe_at(cfg, 300))
    first = next(d for d in rec if d['k'] >= 300 and d['out'])
    # what the node's health would say for it (nodes/estimator.py _process -> _publish)
    h = HealthMonitor(cfg.graph.sensor_timeout_s, cfg.graph.coast_after_s)
    h.integrity_failed()
    for s in ('camera', 'laser'):
        h.faulted(s, first['faults'].get(s, ''))
    h.published()
    assert first['err'] / first['sig'] < 3.0, (first['k'], first['err'] / first['sig'])   # (was ~8.5)


def test_fault_frozen_camera_1_is_no_test():
    cfg = load(**{'filter.fault_frozen_camera': 1})         # range (0, 100000): 1 validates
    res = sim(cfg, 10.0)
    eng, rec = run(cfg, res)
    reasons = {r for d in rec for r in d['faults'].values()}
    assert not reasons, reasons          # (was 'camera: frozen: 1 identical ...')


def test_both_sensors_excluded_computes_no_matched_statistic():
    cfg = load(); res = sim(cfg, 14.0)
    on = 200
    def both(k, zc, mc, fc, zl, fl):
        if k >= on:
            zc[k] = zc[on - 1]; mc[k] = mc[on - 1]; zl[k] = zl[on - 1]
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter('always')
        eng, rec = run(cfg, res, both)
    assert all(m.faulted for m in eng.monitors.values())
    bad = [x for x in w if 'invalid value' in str(x.message)]
    assert not bad, (len(bad), str(bad[0].message), bad[0].filename, bad[0].lineno)   # (was: warnings)


def _recovery_samples(p_repeat, seed, window=100, limit=100000):
    """A faulted laser after its fault ends: clean gated samples, each a chance repeat with p_repeat."""
    rng = np.random.default_rng(seed)
    m = SensorMonitor('laser', FaultSettings(frozen_laser=10, recovery_window=window))
    m.faulted, m.reason = True, 'laser: cusum'
    for i in range(1, limit):
        e = rng.standard_normal(3) * 0.5
        if m.observe(e, None, True, repeat=bool(rng.random() < p_repeat)) == 'recovered':
            return i
    return limit


def test_a_chance_repeat_of_a_quantised_laser_does_not_restart_its_recovery():
    """config doc: a laser quantised at 1/10 sigma repeats with ~0.03 per pair (why 10, not 3).  Any
    single repeat restarts the recovery test, of every laser fault, not only a frozen one."""
    med = float(np.median([_recovery_samples(0.03, s) for s in range(200)]))
    assert med <= 1.5 * 100, med         # (was: warnings): median several hundred samples instead of ~100




def _run(freeze):
    cfg = load(); res = sim(cfg, 30.0)
    dt, T = cfg.simulation.dt_s, res.fm.mast.T
    zc, mc, fc = [a.copy() for a in res.raw_run0['camera']]
    zl, _, fl = [a.copy() for a in res.raw_run0['laser']]
    if freeze:
        for k in range(200, 400):
            zc[k] = zc[199]; mc[k] = mc[199]
    eng, rec, held = FusionEngine(cfg), [], {}
    for k in range(1, res.steps + 1):
        t = _T0_NS + int(round(res.t[k] * 1e9))
        for j in range(3):
            if fc[k] and mc[k, 2 * j]:
                if j == 2 and k % 2:                      # led3 of odd frames: two frames late
                    held[k + 2] = (t, zc[k, 4:6].copy()); continue
                eng.add_marker(j, t, zc[k, 2 * j:2 * j + 2], t)
        if fl[k]:
            eng.add_laser(t, zl[k], t)
        if k in held:
            ts, xy = held.pop(k); eng.add_marker(2, ts, xy, t)
        for ev in eng.release(t):
            kk = int(round((ev.t_ns - _T0_NS) / (dt * 1e9)))
            if ev.output is not None:
                err = ev.output.error - T @ res.x_true[kk, 0]
                rec.append((kk, bool(np.all(np.abs(err) <= 3 * np.sqrt(np.diag(ev.output.error_cov)))), dict(ev.faults)))
    return eng, rec


def test_late_marker_jitter_alone_is_harmless():
    eng, rec = _run(False)
    assert eng.refilters > 0 and not any(r[2] for r in rec)
    assert np.mean([r[1] for r in rec if 203 <= r[0] < 400]) > 0.97


def test_a_frozen_camera_with_one_late_marker_topic_is_excluded():
    eng, rec = _run(True)
    reasons = sorted({x for r in rec for x in r[2].values()})
    inside = np.mean([r[1] for r in rec if 203 <= r[0] < 400])
    assert any(x.startswith('camera: frozen') for x in reasons), reasons   # (was ['laser: cusum z+ ...'])
    assert inside > 0.9, inside  # (was 0.0)
