"""
The cross-case batched simulation (core/batch.py): a case in a batch is bit for bit the case
alone (whatever the other cases, their order or number), the per-case model matrices are really
per case, and scenarios of another structure are refused by it and sorted apart by batch_groups
(the campaign's chunk falls back to one call each).
"""

from pathlib import Path

import numpy as np
import pytest

from insar_metrology.core.batch import batch_groups, batchable, simulate_cases, structure_key
from insar_metrology.core.config import load_scenario
from insar_metrology.core.configtools import replace_path
from insar_metrology.core.simulation import simulate

CONFIG = Path(__file__).resolve().parents[2] / 'config'
ARRAYS = ('x_true', 'x_filt', 'nees', 'nis', 'nis_dof', 'P_diag', 'kept_P', 'kept_x_pred', 'kept_P_pred',
          'crlb', 'structural')


def _case(i: int, **extra):
    """paper_a with case i's own frequencies, sigmas, focal length (H), filter model and gate."""
    cfg = replace_path(load_scenario(CONFIG / 'paper_a.yaml'), 'simulation.settle_s', 1.0)
    values = {'mast.frequencies_hz': (0.096 * (1 + 0.05 * i), 0.127, 0.188, 0.845, 0.851),
              'laser.sigma_m': 1e-3 * (1 + 0.2 * i), 'camera.focal_length_m': 0.5 + 0.05 * i,
              'filter.frequency_scale': 1.0 + 0.01 * i, 'filter.gate_probability': 0.6 + 0.05 * i,
              'filter.lockout_count': 2, 'filter.max_position_var_m2': 1e-6,
              'structural.sigma_a_m': 1e-4, **extra}
    for key, value in values.items():
        cfg = replace_path(cfg, key, value)
    return cfg


def assert_identical(a, b) -> None:
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape and x.tobytes() == y.tobytes(), name
    for s in a.accepted:
        np.testing.assert_array_equal(a.accepted[s], b.accepted[s])
    same = {k: v for k, v in a.metrics.items() if k != 'wall_s'}
    assert same == {k: v for k, v in b.metrics.items() if k != 'wall_s'}


@pytest.fixture(scope='module')
def batch():
    cfgs = [_case(i) for i in range(4)]
    seeds = [101, 102, 103, 104]
    return cfgs, seeds, simulate_cases(cfgs, runs=5, seeds=seeds, duration_s=6.0, keep_runs=2)


def test_a_case_in_a_batch_is_the_case_alone_bit_for_bit(batch):
    cfgs, seeds, results = batch
    # the tight gates split the covariance groups and the lock-out guard acts (the per-run path)
    assert all(sum(int((~r.accepted[s]).sum()) for s in r.accepted) > 10 for r in results)
    for cfg, seed, r in zip(cfgs, seeds, results):
        alone = simulate(cfg, runs=5, seed=seed, duration_s=6.0, keep_runs=2)
        assert_identical(r, alone)
    # another composition, order and batch size: the same cases
    again = simulate_cases([cfgs[3], cfgs[1]], runs=5, seeds=[seeds[3], seeds[1]], duration_s=6.0, keep_runs=2)
    assert_identical(again[0], results[3])
    assert_identical(again[1], results[1])
    # without the smoother's predictions (a campaign chunk): everything else the same
    bare = simulate_cases(cfgs[:2], runs=5, seeds=seeds[:2], duration_s=6.0, keep_runs=2, predictions=False)
    assert bare[0].kept_P_pred.shape == (121, 0, 16, 16) and bare[0].kept_x_pred.shape == (121, 0, 16)
    for name in ('kept_x_pred', 'kept_P_pred'):
        setattr(bare[1], name, getattr(results[1], name))
    assert_identical(bare[1], results[1])


def test_the_model_matrices_are_per_case(batch):
    cfgs, _, results = batch
    Phi = [r.fm.discretise(0.05)[0] for r in results]
    H = [r.fm.meas.H0 for r in results]
    R = [r.fm.R for r in results]
    for i in range(1, 4):
        assert not np.allclose(Phi[0], Phi[i]) and not np.allclose(H[0], H[i]) and not np.allclose(R[0], R[i])
    # one seed, two frequencies: the truths part, and each follows its own case's model
    a, b = simulate_cases([cfgs[0], cfgs[2]], runs=2, seeds=[7, 7], duration_s=3.0, keep_runs=1)
    assert np.array_equal(a.structural, b.structural) and np.array_equal(a.x_true[0], b.x_true[0])
    assert not np.allclose(a.x_true[-1], b.x_true[-1])
    # the filter's steady covariance is its own case's Riccati one (R, H, Phi, Q of that case)
    assert not np.allclose(a.kept_P[-1], b.kept_P[-1])
    assert_identical(a, simulate(cfgs[0], runs=2, seed=7, duration_s=3.0, keep_runs=1))


def test_other_structures_are_refused_and_sorted_apart():
    base = _case(0)
    rates = replace_path(base, 'camera.rate_hz', 10.0)               # another sensor decimation
    ekf = replace_path(base, 'filter.kind', 'ekf')
    exact = replace_path(base, 'simulation.measurement_model', 'exact')
    assert batchable(base) and batchable(rates) and not batchable(ekf) and not batchable(exact)
    assert structure_key(base) == structure_key(_case(3)) != structure_key(rates)
    assert batch_groups([base, rates, _case(1), ekf, exact, _case(2)]) == [[0, 2, 5], [1], [3], [4]]
    with pytest.raises(ValueError, match='differ in structure'):
        simulate_cases([base, rates], runs=1, duration_s=1.0)
    with pytest.raises(ValueError, match='differ in structure'):
        simulate_cases([ekf], runs=1, duration_s=1.0)
    # the non-batchable ones still run through simulate (the per-case path)
    r = simulate(ekf, runs=2, seed=3, duration_s=1.0, keep_runs=1)
    assert r.x_filt.shape == (21, 2, 16) and np.isfinite(r.metrics['nees_mean'])


def test_a_chunk_with_a_structure_changing_dispersion_falls_back_per_structure():
    """A dispersed sensor rate changes the decimation: those cases batch apart, each still alone-equal."""
    from insar_metrology.campaign.case import run_case, run_chunk
    from insar_metrology.campaign.spec import spec_from_mapping
    data = {'name': 't', 'scenario': 'paper_a.yaml', 'cases': 6, 'seed': 3, 'runs_per_case': 2,
            'set': {'simulation.duration_s': 2.0, 'simulation.settle_s': 1.0},
            'dispersions': [{'key': 'camera.rate_hz', 'dist': 'uniform', 'low': -12.0, 'high': 0.0},
                            {'key': 'mast.damping[0]', 'dist': 'normal', 'sigma': 0.1, 'relative': True}]}
    cs = spec_from_mapping(data, '<test>', CONFIG)
    rows = run_chunk(cs, [4, 0, 5, 1, 2, 3])
    assert [r['index'] for r in rows] == [4, 0, 5, 1, 2, 3]
    rates = {r['params']['camera.rate_hz'] for r in rows}
    assert len(rates) == 6 and all(r['status'] == 'ok' for r in rows)
    for row in rows:
        alone, _ = run_case(cs, row['index'])
        assert alone['metrics'] == row['metrics'] and alone['seed'] == row['seed']


def test_many_runs_per_case_block_loop_is_the_case_alone_and_the_step_loop(monkeypatch):
    """
    With >= 8 runs per case the loop goes by blocks of steps (truth noise, measurements, variances
    and NEES per block): a case in a batch is still the case alone bit for bit, with split
    groups and the lock-out guard acting, and the block loop agrees with the step-by-step loop
    (the same filter) to rounding.
    """
    from insar_metrology.core import batch as core_batch
    cfgs = [_case(i) for i in (0, 2, 3)]
    seeds = [201, 202, 203]
    runs, duration = 12, 6.2                              # 124 steps: blocks of 16, the last one short
    assert core_batch._block_steps(runs, 124) == 16
    results = simulate_cases(cfgs, runs=runs, seeds=seeds, duration_s=duration, keep_runs=2)
    assert all(sum(int((~r.accepted[s]).sum()) for s in r.accepted) > 10 for r in results)
    for cfg, seed, r in zip(cfgs, seeds, results):
        assert_identical(r, simulate(cfg, runs=runs, seed=seed, duration_s=duration, keep_runs=2))
    again = simulate_cases(cfgs[::-1], runs=runs, seeds=seeds[::-1], duration_s=duration, keep_runs=2)
    for a, b in zip(again, results[::-1]):
        assert_identical(a, b)
    monkeypatch.setattr(core_batch, '_block_steps', lambda N, K: 1)
    steps = simulate_cases(cfgs, runs=runs, seeds=seeds, duration_s=duration, keep_runs=2)
    for a, b in zip(results, steps):
        for s in a.accepted:
            np.testing.assert_array_equal(a.accepted[s], b.accepted[s])
        for name in ('x_true', 'x_filt', 'P_diag', 'kept_P', 'kept_x_pred', 'kept_P_pred', 'nees', 'nis'):
            x, y = getattr(a, name), getattr(b, name)
            assert np.abs(x - y).max() <= 1e-12 * np.abs(y).max(), name


def test_the_stacked_update_is_the_sequential_one(monkeypatch):
    """
    The sensors of a step go through one stacked update per group (the sequential NIS from its
    Cholesky factor; the rejected runs redone sensor by sensor); forced one sensor at a time
    (the path of a cross-sensor R) the same filter comes out, to rounding, with the same gate
    decisions, under tight gates with splits and the lock-out guard (widen and re-init).
    """
    from insar_metrology.core import batch as core_batch
    init = core_batch._Pattern.__init__

    def sequential(self, *args):
        init(self, *args)
        self.joint = len(self.sensors) == 1

    for action in ('widen', 'reinit'):
        cfgs = [_case(i, **{'filter.lockout_action': action}) for i in (0, 3)]
        seeds = [301, 302]
        stacked = simulate_cases(cfgs, runs=12, seeds=seeds, duration_s=6.0, keep_runs=2)
        with monkeypatch.context() as mp:
            mp.setattr(core_batch._Pattern, '__init__', sequential)
            one_by_one = simulate_cases(cfgs, runs=12, seeds=seeds, duration_s=6.0, keep_runs=2)
        for a, b in zip(stacked, one_by_one):
            assert sum(int((~a.accepted[s]).sum()) for s in a.accepted) > 10
            for s in a.accepted:
                np.testing.assert_array_equal(a.accepted[s], b.accepted[s])
            for name in ('x_filt', 'P_diag', 'kept_P', 'nees', 'nis'):
                x, y = getattr(a, name), getattr(b, name)
                assert np.abs(x - y).max() <= 1e-12 * np.abs(y).max(), name


def _reference_metrics(r) -> dict:
    """A few metrics straight from the full records (every run, every settled step), as means."""
    settled = r.t >= r.cfg.simulation.settle_s
    settled[0] = False
    T = r.fm.mast.T
    err = (r.x_filt[settled] - r.x_true[settled]) @ T.T                        # (k, N, 6)
    dm_est, dm_ref = r.x_filt[settled] @ T[:3].T, r.x_true[settled] @ T[:3].T
    length = lambda dm: np.linalg.norm(r.fm.geom.m + dm, axis=-1)  # noqa: E731
    return {'length_rmse_mm': float(np.sqrt(np.mean((length(dm_est) - length(dm_ref)) ** 2))) * 1e3,
            'position_rmse_mm_xyz': np.sqrt(np.mean(err[..., :3] ** 2, axis=(0, 1))) * 1e3,
            'nees_mean': float(r.nees[1:].mean()),
            'nis_mean_per_dof': float(r.nis[1:].sum() / r.nis_dof[1:].sum()),
            'rejected': {s: int((~a[1:]).sum()) for s, a in r.accepted.items()}}


@pytest.mark.parametrize('scenario', ['paper_a.yaml', 'srtm.yaml'])
def test_metrics_without_every_runs_records_are_the_full_records_metrics(scenario):
    """
    ``records=False`` never records every run's states: the metrics are reduced block by block of
    steps as the loop goes, and equal bit for bit those of the full records (the same blocks),
    which agree with means taken straight over the records to 1e-12; the kept runs' series are
    the full records' first runs; under tight gates (rejections, split groups) and the lock-out
    guard re-initialising filters.  Both loops: blocks of steps (>= 8 runs) and step by step.
    srtm (exact sensors, EKF: not batchable) with its model made linear and ``kf`` for the batch;
    as it is, ``simulate`` cuts its full records (the metrics the same).
    """
    from insar_metrology.core.batch import _block_steps
    base = replace_path(load_scenario(CONFIG / scenario), 'simulation.settle_s', 2.0)
    if not batchable(base):
        a = simulate(base, runs=3, seed=5, duration_s=4.0, keep_runs=2)
        b = simulate(base, runs=3, seed=5, duration_s=4.0, keep_runs=2, records=False)
        assert {k: v for k, v in a.metrics.items() if k != 'wall_s'} == \
               {k: v for k, v in b.metrics.items() if k != 'wall_s'}
        assert b.x_filt.shape == (81, 2, 16) and a.x_filt[:, :2].tobytes() == b.x_filt.tobytes()
        base = replace_path(replace_path(base, 'simulation.measurement_model', 'linear'), 'filter.kind', 'kf')
        assert batchable(base)
    cfgs = []
    for i in (0, 2):
        cfg = base
        for key, value in {'filter.gate_probability': 0.6 + 0.05 * i, 'filter.lockout_count': 2,
                           'filter.lockout_action': 'reinit', 'laser.sigma_m': 1e-3 * (1 + 0.2 * i)}.items():
            cfg = replace_path(cfg, key, value)
        cfgs.append(cfg)
    for runs, duration in ((40, 6.2), (5, 4.0)):
        assert (_block_steps(runs, int(round(duration / base.simulation.dt_s))) > 1) == (runs >= 8)
        full = simulate_cases(cfgs, runs=runs, seeds=[11, 12], duration_s=duration, keep_runs=3)
        lean = simulate_cases(cfgs, runs=runs, seeds=[11, 12], duration_s=duration, keep_runs=3, records=False)
        for a, b in zip(full, lean):
            assert sum(a.metrics['rejected'].values()) > 10
            P0 = np.diag(a.fm.P0)
            assert np.any(np.all(a.P_diag[1:] == P0, axis=-1))              # a filter re-initialised to P0
            assert {k: v for k, v in a.metrics.items() if k != 'wall_s'} == \
                   {k: v for k, v in b.metrics.items() if k != 'wall_s'}
            ref = _reference_metrics(a)
            for key in ('length_rmse_mm', 'nees_mean', 'nis_mean_per_dof'):
                assert abs(b.metrics[key] - ref[key]) <= 1e-12 * abs(ref[key]), key
            np.testing.assert_allclose(b.metrics['position_rmse_mm_xyz'], ref['position_rmse_mm_xyz'],
                                       rtol=1e-12, atol=0)
            assert b.metrics['rejected'] == ref['rejected']
            for name in ('x_true', 'x_filt', 'nees', 'nis', 'nis_dof', 'P_diag'):
                x, y = getattr(a, name)[:, :3], getattr(b, name)
                assert y.shape == x.shape and x.tobytes() == y.tobytes(), name
            for s in a.accepted:
                np.testing.assert_array_equal(a.accepted[s][:, :3], b.accepted[s])
            for name in ('kept_P', 'kept_x_pred', 'kept_P_pred', 'crlb', 'structural'):
                assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name


def test_the_split_runs_nees_is_taken_block_by_block(monkeypatch):
    """
    The NEES of the runs a rejection split off their case's main group is taken at each block's
    flush, so nothing of a block outlives it (the loop used to keep every split run's covariance
    of every step to the end: 2.5 GB at 1000 runs x 2000 steps of paper_a, now 195 MB); each
    run's NEES is its error against its own covariance, written out here by a linear solve.
    """
    from insar_metrology.core import batch as core_batch
    flush = core_batch._Record.flush
    held = []

    def watched(self, grp):
        held.append(len(self._minor))
        flush(self, grp)
        assert self._minor == []                 # nothing of the block kept past its flush

    monkeypatch.setattr(core_batch._Record, 'flush', watched)
    runs = 12
    cfgs = [_case(i) for i in (0, 3)]
    results = simulate_cases(cfgs, runs=runs, seeds=[401, 402], duration_s=6.0, keep_runs=runs)
    assert sum(held) > 100                       # split runs in many blocks (the tight gates)
    for r in results:
        e = r.x_true - r.x_filt                  # (K+1, N, 16); kept_P: every run's covariance
        ref = np.einsum('kni,kni->kn', e, np.linalg.solve(r.kept_P, e[..., None])[..., 0])
        assert np.abs(r.nees - ref).max() <= 1e-8 * ref.max()
        split = r.kept_P != r.kept_P[:, :1]      # (a run whose covariance is not run 0's)
        assert split.any()
