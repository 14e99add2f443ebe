"""
Fault detection and isolation figures (issue #14): seeded runs of the estimator's fusion loop
(:class:`~insar_metrology.core.fusion.FusionEngine`, what the node and ``replay`` run) on a
simulated trajectory with a sensor bias injected, and the detectors' false-alarm rate on clean
whitened innovations in bulk.

Bias sizes are in units of the **innovation sigma** of the biased component (``sqrt(S_ii)``,
``S = H P^- H^T + R`` at the onset): what the detectors see.  For the laser of both scenarios it
is 1.0-1.6 times the noise sigma (1 mm); for paper A's camera 8.5 times its 1 um noise (the
predicted attitude dominates), for the srtm camera 1.04 times.  A ramp is in innovation sigma
per second from the onset.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from insar_metrology.core.config import ScenarioConfig
from insar_metrology.core.configtools import SubParsers
from insar_metrology.core.kalman import ChiSquareGate
from insar_metrology.core.driver import SENSOR_ROWS
from insar_metrology.core.faults import Cusum, FaultSettings
from insar_metrology.core.fusion import FusionEngine
from insar_metrology.core.simulation import simulate

__all__ = ['FaultRun', 'feed_raw_step', 'fault_run', 'false_alarm_rate', 'matched_false_alarms', 'AXES',
           'hypothesis_cost']

AXES = {'laser': {'lateral-x': 0, 'range': 1, 'lateral-z': 2}, 'camera': {'x1': 0, 'y1': 1}}
_T0_NS = 10**9                                   # stamp of step 0 (a zero stamp is refused)
_PERSIST_S = 30.0                                # how long a persistent bias is watched [s]


@dataclass
class FaultRun:
    """
    One seeded run with a bias on ``sensor`` component ``axis`` from ``onset_k`` to ``end_k``.

    :ivar sigma: the innovation sigma of the component at the onset [m].
    :ivar detect_k: first step flagged at or after the onset (None: never).
    :ivar readmit_k: first step after the end not flagged (None: never).
    :ivar false_flags: steps flagged before the onset.
    :ivar inside: per published step k, whether every component of the error ``[dm; mu]`` was
        inside its 3 sigma (dict k -> bool).
    :ivar nees6: per published step, the 6-dof NEES of ``[dm; mu]``.
    :ivar reasons: the fault reasons seen, in order (distinct).
    :ivar fused_while_flagged: sets in which ``sensor`` was flagged and still had a part fused
        (0: the exclusion holds; the lock-out guard never sees its data).
    :ivar unisolated: alarms not isolated to one sensor (both sensors; the sensor stays in).
    """

    sensor: str
    axis: int
    size: float
    ramp: float
    onset_k: int
    end_k: int
    sigma: float
    detect_k: int | None
    readmit_k: int | None
    false_flags: int
    inside: dict
    nees6: dict
    reasons: list
    fused_while_flagged: int = 0
    unisolated: int = 0

    @property
    def delay(self) -> int | None:
        """Detection delay [samples at the sensor's rate = steps at 20 Hz], None if not flagged."""
        return None if self.detect_k is None else self.detect_k - self.onset_k

    def inside_fraction(self, k0: int, k1: int) -> float:
        """Fraction of the published steps in ``[k0, k1)`` inside their 3 sigma (NaN if none)."""
        v = [ok for k, ok in self.inside.items() if k0 <= k < k1]
        return float(np.mean(v)) if v else math.nan


def _sigma_at(eng: FusionEngine, t: float, sensor: str, axis: int) -> float:
    """Innovation sigma of ``sensor``'s component ``axis`` against the prediction to ``t`` [m]."""
    X, Pg = eng.est.predicted(t)
    rows = SENSOR_ROWS[sensor]
    _, H = eng.model.linearise(sensor, X[0], eng.model.meas.z0[rows])
    S = H @ Pg[0] @ H.T + eng.model.R[rows, rows]
    return float(np.sqrt(S[axis, axis]))


def feed_raw_step(eng: FusionEngine, camera: tuple, laser: tuple, k: int, t_ns: int) -> None:
    """
    Step ``k`` of one run's raw measurements into ``eng``, stamped (and received) ``t_ns``:
    ``camera`` = ``(z (K+1, 6), mask (K+1, 6), fired (K+1,))``, ``laser`` = ``(z (K+1, 3), fired)``
    (a :class:`~insar_metrology.core.simulation.SimResult`'s ``raw_run0``; the markers present).
    """
    zc, mc, fc = camera
    zl, fl = laser
    if fc[k]:
        for j in range(3):
            if mc[k, 2 * j]:
                eng.add_marker(j, t_ns, zc[k, 2 * j:2 * j + 2], t_ns)
    if fl[k]:
        eng.add_laser(t_ns, zl[k], t_ns)


def fault_run(cfg: ScenarioConfig, sensor: str, axis: int, size: float, ramp: float = 0.0,
              onset_s: float = 20.0, end_s: float | None = None, duration_s: float = 60.0,
              seed: int = 0, frozen: bool = False) -> FaultRun:
    """
    Simulate one run (:func:`simulate`, one run, ``seed``), feed its raw measurements through a
    :class:`FusionEngine` one stamp at a time, with ``size + ramp (t - onset)`` innovation sigmas
    added to ``sensor``'s component ``axis`` on ``[onset_s, end_s)`` [s] (``end_s`` None: to
    the end), and record flags, re-admission and the error against the truth.  ``frozen``:
    instead, the sensor's raw measurement there is its last one before ``onset_s``, every
    component (a driver resending its last frame; ``axis``, ``size`` and ``ramp`` unused).
    """
    res = simulate(cfg, runs=1, seed=seed, duration_s=duration_s, keep_runs=1)
    dt = cfg.simulation.dt_s
    k_on, k_off = int(round(onset_s / dt)), res.steps + 1 if end_s is None else int(round(end_s / dt))
    zc, mc, fc = res.raw_run0['camera']
    zl, _, fl = res.raw_run0['laser']
    zc, zl = zc.copy(), zl.copy()
    eng = FusionEngine(cfg)
    T = res.fm.mast.T
    run = FaultRun(sensor, axis, size, ramp, k_on, k_off, math.nan, None, None, 0, {}, {}, [])

    def record(events: list) -> None:
        for ev in events:
            k = int(round((ev.t_ns - _T0_NS) / (dt * 1e9)))
            flagged = sensor in ev.faults
            for reason in ev.faults.values():
                if reason not in run.reasons:
                    run.reasons.append(reason)
            if flagged and k < k_on:
                run.false_flags += 1
            if flagged and k >= k_on and run.detect_k is None:
                run.detect_k = k
            if not flagged and k >= k_off and run.readmit_k is None and run.detect_k is not None:
                run.readmit_k = k
            run.fused_while_flagged += int(flagged and ev.dof[sensor] > 0)
            if ev.output is not None:
                err = ev.output.error - T @ res.x_true[k, 0]
                C = ev.output.error_cov
                run.inside[k] = bool(np.all(np.abs(err) <= 3.0 * np.sqrt(np.diag(C))))
                run.nees6[k] = float(err @ np.linalg.solve(C, err))

    for k in range(1, res.steps + 1):
        t_ns = _T0_NS + int(round(res.t[k] * 1e9))
        if k == k_on:
            run.sigma = _sigma_at(eng, (t_ns - eng.origin_ns) * 1e-9, sensor, axis)
        if k_on <= k < k_off:
            z = zc if sensor == 'camera' else zl
            if frozen:
                z[k] = z[k_on - 1]
            else:
                z[k, axis] += (size + ramp * (k - k_on) * dt) * run.sigma
        feed_raw_step(eng, (zc, mc, fc), (zl, fl), k, t_ns)
        record(eng.release(t_ns))
    record(eng.release(_T0_NS + int(round(res.t[-1] * 1e9)) + 10**9, flush=True))
    run.unisolated = sum(m.unisolated_alarms for m in eng.monitors.values())
    return run


def false_alarm_rate(settings: FaultSettings, dim: int, samples: int, gate_probability: float = 0.9999,
                     streams: int = 1000, seed: int = 0) -> dict:
    """
    The detectors' false alarms on ``samples`` clean whitened innovations (``N(0, I_dim)``, white)
    in total, over ``streams`` parallel sequences (restarted after each alarm): what the monitor
    does while admitted (samples outside the base gate skip the CUSUM and the window).

    :return: ``cusum`` and ``window`` alarm counts, ``samples``, and ``per_10h_20hz`` (alarms of
        either test per 720 000 samples), and ``siegmund`` the CUSUMs' predicted count.
    """
    from insar_metrology.core.faults import siegmund_arl

    rng = np.random.default_rng(seed)
    steps = -(-int(samples) // streams)
    cus = Cusum(dim, settings.k, settings.h, streams)
    gate = ChiSquareGate(gate_probability).threshold(dim)       # the estimator's own gate
    w_thr = chi2.isf(settings.window_pfa, settings.window * dim)
    ring = np.zeros((settings.window, streams))
    count = np.zeros(streams, dtype=int)             # samples in each stream's window
    n_cusum = n_window = 0
    for n in range(steps):
        e = rng.standard_normal((streams, dim))
        nis = np.einsum('ij,ij->i', e, e)
        ok = nis <= gate
        hit_c = cus.step(e, np.repeat(ok[:, None], dim, axis=1)).any(axis=1) & ok
        slot = n % settings.window
        ring[slot] = np.where(ok, nis, ring[slot])   # (a rejected sample keeps the slot: approx.)
        count = np.minimum(count + ok, settings.window)
        hit_w = ok & ~hit_c & (ring.sum(axis=0) > w_thr) & (count == settings.window)
        n_cusum += int(hit_c.sum())
        n_window += int(hit_w.sum())
        alarm = hit_c | hit_w
        if alarm.any():
            cus.reset(alarm)
            ring[:, alarm] = 0.0
            count[alarm] = 0
    total = steps * streams
    return {'samples': total, 'cusum': n_cusum, 'window': n_window,
            'per_10h_20hz': (n_cusum + n_window) * 720000.0 / total,
            'siegmund': total * 2 * dim / siegmund_arl(settings.k, settings.h)}


def matched_false_alarms(k: float, h: float, samples: int, streams: int = 1000, seed: int = 0) -> dict:
    """
    A matched test's false alarms (:class:`~insar_metrology.core.faults.MatchedRows`) on
    ``samples`` clean statistics in total: ``N(0, 1)`` and white under no fault (tested:
    ``tests/core/test_fault_isolation.py``), a two-sided CUSUM of drift ``k`` and threshold ``h``
    over ``streams`` parallel sequences, restarted after each alarm.

    :return: ``alarms``, ``samples``, ``per_10h_20hz``, ``siegmund`` (the predicted count).
    """
    from insar_metrology.core.faults import siegmund_arl

    rng = np.random.default_rng(seed)
    steps = -(-int(samples) // streams)
    cus = Cusum(1, k, h, streams)
    alarms = 0
    for _ in range(steps):
        hit = cus.step(rng.standard_normal((streams, 1)))[:, 0]
        if hit.any():
            alarms += int(hit.sum())
            cus.reset(hit)
    total = steps * streams
    return {'samples': total, 'alarms': alarms, 'per_10h_20hz': alarms * 720000.0 / total,
            'siegmund': total * 2 / siegmund_arl(k, h)}


def hypothesis_cost(cfg: ScenarioConfig, seeds: range, sensor: str = 'laser', axis: int = 1, size: float = 0.0,
                    onset_s: float = 10.0, end_s: float = 20.0, duration_s: float = 300.0) -> dict:
    """
    What the bias hypotheses in the published covariance (``core/faults.py``) do to its
    consistency: each seed run twice through :func:`fault_run`, with ``cfg`` and with
    ``filter.fault_prior`` 0 (the filter's own covariance; the same estimates), with a bias of
    ``size`` innovation sigma on ``sensor`` ``axis`` over ``[onset_s, end_s)`` [s] of 30 s runs, as
    :func:`fault_table`'s (``size`` 0: clean data over ``duration_s`` [s]).  Over the published steps after the first 100 (clean), or those of
    the fault before its detection (a bias): ``steps``, ``term_fraction`` (the steps whose covariance
    carries a term), ``inside`` / ``inside_own`` (every component of ``[dm; mu]`` inside its
    3 sigma), the 6-dof NEES's median, mean and fraction inside ``chi2_6(0.997)`` (``nees_*``), and
    the same on the steps with a term (``term_nees_median``, ``term_nees_inside``,
    ``term_own_nees_median``).  [1; NEES dimensionless]
    """
    from insar_metrology.core.configtools import replace_path

    own_cfg = replace_path(cfg, 'filter.fault_prior', 0.0)
    bound = float(ChiSquareGate(0.997).threshold(6))          # chi2.ppf(0.997, 6)
    pub, own, term, ins, ins_own = [], [], [], [], []
    for seed in seeds:
        if size:
            a, b = (fault_run(c, sensor, axis, size, 0.0, onset_s, end_s, 30.0, seed) for c in (cfg, own_cfg))
        else:
            a, b = (fault_run(c, sensor, axis, 0.0, 0.0, 1e9, 1e9 + 1.0, duration_s, seed) for c in (cfg, own_cfg))
        stop = a.end_k if a.detect_k is None else a.detect_k
        for k, v in a.nees6.items():
            if (size and a.onset_k <= k < stop) or (not size and k >= 100):
                pub.append(v)
                own.append(b.nees6[k])
                term.append(v != b.nees6[k])
                ins.append(a.inside[k])
                ins_own.append(b.inside[k])
    pub, own, term = np.array(pub), np.array(own), np.array(term, dtype=bool)
    out = {'steps': int(pub.size), 'term_fraction': float(term.mean()), 'inside': float(np.mean(ins)),
           'inside_own': float(np.mean(ins_own)), 'nees_median': float(np.median(pub)),
           'nees_mean': float(pub.mean()), 'nees_inside': float(np.mean(pub <= bound)),
           'own_nees_median': float(np.median(own)), 'own_nees_inside': float(np.mean(own <= bound))}
    if term.any():
        out.update(term_nees_median=float(np.median(pub[term])), term_nees_inside=float(np.mean(pub[term] <= bound)),
                   term_own_nees_median=float(np.median(own[term])),
                   term_own_nees_inside=float(np.mean(own[term] <= bound)))
    return out


def fault_table(cfg: ScenarioConfig, cases: list[tuple[str, int, float, float]], seeds: range,
                onset_s: float = 10.0, end_s: float = 20.0, duration_s: float = 30.0) -> list[dict]:
    """
    One row per case ``(sensor, axis, size, ramp)`` over the ``seeds``: the fraction flagged,
    the detection delay (mean and max) [samples], the fraction of steps inside 3 sigma during
    and after the fault (the worst run) and the re-admission delay after the end (max) [samples].
    """
    rows = []
    for sensor, axis, size, ramp in cases:
        runs = [fault_run(cfg, sensor, axis, size, ramp, onset_s, end_s, duration_s, seed) for seed in seeds]
        delays = [r.delay for r in runs if r.delay is not None]
        readmit = [r.readmit_k - r.end_k for r in runs if r.readmit_k is not None]
        rows.append({
            'scenario': cfg.name, 'sensor': sensor, 'axis': axis, 'size_sigma': size, 'ramp_sigma_per_s': ramp,
            'sigma_m': float(np.mean([r.sigma for r in runs])),
            'flagged': len(delays) / len(runs),
            'delay_mean': float(np.mean(delays)) if delays else math.nan,
            'delay_max': max(delays) if delays else math.nan,
            'inside_before_min': min(r.inside_fraction(0, r.onset_k) for r in runs),
            'inside_during_min': min(r.inside_fraction(r.onset_k, r.end_k) for r in runs),
            'inside_after_min': min(r.inside_fraction(r.end_k, 10**9) for r in runs),
            'readmit_max': max(readmit) if readmit else math.nan,
            'false_flags': sum(r.false_flags for r in runs),
            'fused_while_flagged': sum(r.fused_while_flagged for r in runs),
            'unisolated': sum(r.unisolated for r in runs),
        })
    return rows


def _print_cost(cost: dict, size: float, name: str) -> None:
    """``study faults``' lines of :func:`hypothesis_cost` (``cost``: ``clean`` / ``bias`` -> its dict)."""
    for what, v in cost.items():
        where = ('clean, 300 s per run, after the first 100 steps' if what == 'clean' else
                 f'a {size:g}-sigma {name} during the fault, before its detection')
        with_term = '' if 'term_nees_median' not in v else (
            f'; on the steps with a term: NEES6 median {v["term_nees_median"]:.2f} (own {v["term_own_nees_median"]:.2f}), '
            f'inside {v["term_nees_inside"]:.3f} (own {v["term_own_nees_inside"]:.3f})')
        print(f'bias hypotheses in the covariance ({where}; {v["steps"]} steps): a term on '
              f'{100 * v["term_fraction"]:.2f} %; in 3 sigma {v["inside"]:.4f} (own {v["inside_own"]:.4f}); '
              f'NEES6 median {v["nees_median"]:.3f} (own {v["own_nees_median"]:.3f}), mean {v["nees_mean"]:.3f}, '
              f'inside chi2_6(0.997) {v["nees_inside"]:.4f} (own {v["own_nees_inside"]:.4f})' + with_term)


def _study_faults(args: 'argparse.Namespace') -> int:
    """``study faults``: the detection figures and the false-alarm rate, as tables."""
    import json

    from insar_metrology.core.config import load_scenario
    from insar_metrology.core.configtools import ConfigError, replace_path

    # the arguments before any work (a bad --fa-hours used to fail after the whole table)
    if args.runs < 1:
        raise ConfigError(f'--runs: must be >= 1, got {args.runs}')
    if args.seed < 0:
        raise ConfigError(f'--seed: must be >= 0 (a numpy seed), got {args.seed}')
    if not (math.isfinite(args.fa_hours) and args.fa_hours > 0.0):
        raise ConfigError(f'--fa-hours: must be a finite number of hours > 0, got {args.fa_hours}')
    # (on by default; a scenario file may turn it off)
    cfg = replace_path(load_scenario(args.config), 'filter.fault_detection', True, source='study faults')
    seeds = range(args.seed, args.seed + args.runs)
    names = {'laser': ('x', 'y(range)', 'z'), 'camera': ('x1', 'y1', 'x2', 'y2', 'x3', 'y3')}
    cases = [(s, a, size, 0.0) for s, a in (('laser', 0), ('laser', 1), ('laser', 2), ('camera', 0), ('camera', 3))
             for size in (1.0, 2.0, 3.0, 5.0, 10.0)]
    cases += [(s, a, 0.0, ramp) for s, a in (('laser', 0), ('laser', 1), ('camera', 0)) for ramp in (0.5, 2.0)]
    rows = fault_table(cfg, cases, seeds)
    settings = FaultSettings.from_config(cfg.filter)
    fa = {s: false_alarm_rate(settings, len(names[s]), int(args.fa_hours * 72000), streams=2000, seed=args.seed)
          for s in ('laser', 'camera')}
    # the matched tests (the rows the filter absorbs): a persistent bias of the design size, and
    # their own false alarms
    matched = FusionEngine(cfg).matched
    persistent, fa_matched = [], {}
    for i, (row, sensor, name) in enumerate(zip(*(matched.rows, matched.sensors, matched.names) if matched else ((), (), ()))):
        axis = row - (6 if sensor == 'laser' else 0)
        runs = [fault_run(cfg, sensor, axis, settings.matched_sigma, onset_s=10.0, duration_s=10.0 + _PERSIST_S,
                          seed=seed) for seed in seeds]
        delays = [r.delay for r in runs if r.delay is not None]
        persistent.append({'sensor': sensor, 'test': name, 'size_sigma': settings.matched_sigma,
                           'k': matched.k[i], 'h': matched.h[i], 'runs': len(runs), 'flagged': len(delays),
                           'delays': delays, 'false_flags': sum(r.false_flags for r in runs),
                           'inside_after_detection_min': min((r.inside_fraction(r.detect_k, r.detect_k + 200)
                                                              for r in runs if r.detect_k is not None),
                                                             default=math.nan)})
        fa_matched[f'{sensor} {name}'] = matched_false_alarms(matched.k[i], matched.h[i],
                                                              int(args.fa_hours * 72000), streams=2000,
                                                              seed=args.seed)
    cost = {}
    if matched is not None and cfg.filter.fault_prior > 0.0:     # the bias hypotheses' share of the covariance
        i = 0
        axis = matched.rows[i] - (6 if matched.sensors[i] == 'laser' else 0)
        cost = {'clean': hypothesis_cost(cfg, seeds, duration_s=300.0),
                'bias': hypothesis_cost(cfg, seeds, matched.sensors[i], axis, settings.matched_sigma)}
    if args.json:
        print(json.dumps({'rows': rows, 'false_alarms': fa, 'matched_persistent': persistent,
                          'matched_false_alarms': fa_matched, 'hypothesis_cost': cost}, indent=1))
        return 0
    print(f'{cfg.name}: bias from 10 s to 20 s of 30 s, {args.runs} seeded runs per row; sizes in innovation sigma')
    print(f'{"sensor":7} {"axis":9} {"size":>5} {"ramp/s":>6} {"sigma":>9} {"flag":>5} {"delay":>6} {"max":>4} '
          f'{"in3s before":>11} {"during":>7} {"after":>6} {"readmit":>7} {"unisol":>6}')
    for r in rows:
        print(f'{r["sensor"]:7} {names[r["sensor"]][r["axis"]]:9} {r["size_sigma"]:5.1f} {r["ramp_sigma_per_s"]:6.1f} '
              f'{r["sigma_m"]:9.2e} {r["flagged"]:5.2f} {r["delay_mean"]:6.1f} {r["delay_max"]:4} '
              f'{r["inside_before_min"]:11.3f} {r["inside_during_min"]:7.3f} {r["inside_after_min"]:6.3f} '
              f'{r["readmit_max"]:7} {r["unisolated"]:6}')
    for s, v in fa.items():
        print(f'false alarms, {s}: {v["cusum"] + v["window"]} in {v["samples"] / 72000:.0f} h at 20 Hz '
              f'(cusum {v["cusum"]}, window {v["window"]}; Siegmund predicts {v["siegmund"]:.2f}): '
              f'{v["per_10h_20hz"]:.3f} per 10 h')
    for p in persistent:
        d = p['delays']
        print(f'matched test {p["sensor"]} {p["test"]} (k {p["k"]:.3f}, h {p["h"]:.1f}): a persistent '
              f'{p["size_sigma"]:g}-sigma bias from 10 s, {_PERSIST_S:g} s watched: flagged in {p["flagged"]} of '
              f'{p["runs"]} runs, delay mean {np.mean(d) if d else math.nan:.1f} max {max(d) if d else math.nan} '
              f'min {min(d) if d else math.nan} samples; false flags {p["false_flags"]}; in 3 sigma over the '
              f'200 steps after the detection (worst run) {p["inside_after_detection_min"]:.3f}')
    for name, v in fa_matched.items():
        print(f'false alarms, matched {name}: {v["alarms"]} in {v["samples"] / 72000:.0f} h at 20 Hz '
              f'(Siegmund predicts {v["siegmund"]:.2f}): {v["per_10h_20hz"]:.3f} per 10 h')
    _print_cost(cost, settings.matched_sigma, matched.names[0] if matched else '')
    return 0


def add_faults_command(ssub: 'SubParsers') -> None:
    """Register ``study faults`` on the ``study`` sub-parsers."""
    p = ssub.add_parser('faults', help='fault detection and isolation: delay vs bias size and ramp, '
                                       'false-alarm rate, error during and after a fault')
    p.add_argument('--config', required=True, help='scenario YAML (config/*.yaml)')
    p.add_argument('--runs', type=int, default=5, help='seeded runs per case (default 5)')
    p.add_argument('--seed', type=int, default=0, help='first seed (default 0)')
    p.add_argument('--fa-hours', type=float, default=100.0,
                   help='hours of clean 20 Hz whitened innovations per sensor for the false-alarm rate')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=_study_faults)
