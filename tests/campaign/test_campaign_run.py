"""
Campaigns on dask.distributed: the three-way determinism test (1 worker, 2 workers, another chunk
size), a worker killed mid-campaign, failed cases recorded, retention, ``campaign rerun`` bit for
bit, and refusal of a foreign or corrupt archive.  Real LocalClusters, 40 cases x 200 steps.
"""

from __future__ import annotations

import io
import os
import re
import signal
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('dask.distributed')
pytest.importorskip('pyarrow')

import pyarrow.parquet as pq  # noqa: E402

from insar_metrology.campaign.archive import read_cases, read_series  # noqa: E402
from insar_metrology.campaign.rerun import rerun_case  # noqa: E402
from insar_metrology.campaign.run import Progress, run_campaign, select_retained, start_client  # noqa: E402
from insar_metrology.campaign.spec import load_campaign  # noqa: E402
from insar_metrology.cli import main  # noqa: E402
from insar_metrology.core.configtools import ConfigError, dump_yaml, parse_yaml  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SMALL = ROOT / 'config' / 'campaign_paper_a_small.yaml'
VOLATILE = ('wall_s', 'host')


def write_spec(directory: Path) -> Path:
    """The small spec plus a laser sigma dispersion that fails some cases (a drawn sigma <= 0)."""
    data = parse_yaml(SMALL.read_text())
    data['scenario'] = str(ROOT / 'config' / 'paper_a.yaml')
    data['dispersions'].append({'key': 'camera.focal_length_m', 'dist': 'normal', 'sigma': 0.4})
    path = directory / 'spec.yaml'
    path.write_text(dump_yaml(data))
    return path


def assert_same_table(a, b) -> None:
    """Bit-identical columns (but the wall time and the host)."""
    assert a.column_names == b.column_names and a.num_rows == b.num_rows
    for name in a.column_names:
        if name in VOLATILE:
            continue
        x, y = a.column(name).to_pylist(), b.column(name).to_pylist()
        if a.schema.field(name).type.equals(b.schema.field(name).type) and name.startswith(('metric.', 'param.')):
            assert np.asarray(x, np.float64).tobytes() == np.asarray(y, np.float64).tobytes(), name
        else:
            assert x == y, name


@pytest.fixture(scope='module')
def spec_path(tmp_path_factory):
    return write_spec(tmp_path_factory.mktemp('spec'))


@pytest.fixture(scope='module')
def reference(spec_path, tmp_path_factory):
    """The campaign on one worker with the spec's chunk size: the reference archive."""
    out = tmp_path_factory.mktemp('one') / 'archive'
    cs = load_campaign(spec_path)
    res = run_campaign(cs, out, workers=1)
    assert (res.ok + res.failed, res.lost, res.interrupted) == (40, 0, False)
    return out, res


def test_three_ways_give_bit_identical_cases(spec_path, reference, tmp_path):
    """1 worker (chunks of 8), 2 workers (chunks of 8), 2 workers (chunks of 3): the same archive."""
    ref_out, ref = reference
    cs = load_campaign(spec_path)
    table_1 = read_cases(ref_out)
    assert table_1.column('index').to_pylist() == list(range(40))
    assert 0 < ref.failed < 20                              # some focal lengths were drawn <= 0
    for chunk in (None, 3):
        res = run_campaign(cs, tmp_path / f'two-{chunk}', workers=2, chunk_size=chunk)
        assert (res.ok, res.failed) == (ref.ok, ref.failed)
        assert_same_table(read_cases(tmp_path / f'two-{chunk}'), table_1)
    parts = sorted(p.name for p in (tmp_path / 'two-3' / 'cases.parquet').iterdir())
    assert len(parts) == 14 and parts[:2] == ['part-000000000.parquet', 'part-000000003.parquet']


def test_failed_cases_carry_their_reason_and_seed(reference):
    table = read_cases(reference[0])
    rows = [r for r in table.to_pylist() if r['status'] == 'failed']
    assert rows and all(r['param.camera.focal_length_m'] <= 0 for r in rows)
    ok = [r for r in table.to_pylist() if r['status'] == 'ok']
    assert all(r['param.camera.focal_length_m'] > 0 for r in ok)
    for r in rows:
        assert r['seed'] > 0 and np.isnan(r['metric.length_rmse_mm'])
        assert r['reason'].startswith(f"ConfigError: case {r['index']}: dispersions (camera.focal_length_m): "
                                      'camera.focal_length_m: value ')
    assert all(np.isfinite(r['metric.length_rmse_mm']) for r in ok)


def test_retained_cases_have_their_series(reference, spec_path):
    out, res = reference
    cs = load_campaign(spec_path)
    table = read_cases(out)
    ok = [r for r in table.to_pylist() if r['status'] == 'ok']
    worst = sorted(ok, key=lambda r: -r['metric.length_rmse_mm'])[:2]
    assert set(res.retained) >= {0, 3} | {r['index'] for r in worst} or 0 not in [r['index'] for r in ok]
    assert res.retained == select_retained(cs, table)
    for i in res.retained:
        s = read_series(out, i)
        assert s.num_rows == 201 and s.column('t').to_pylist()[-1] == pytest.approx(10.0)
    r = rerun_case(out, res.retained[0])
    x = read_series(out, res.retained[0]).column('x_filt_0').to_numpy()
    assert x.tobytes() == np.ascontiguousarray(r.result.x_filt[:, 0, 0]).tobytes()


def test_rerun_reproduces_cases_bit_for_bit(reference, capsys):
    out, _ = reference
    table = read_cases(out).to_pylist()
    failed = next(r['index'] for r in table if r['status'] == 'failed')
    for i in (0, 17, failed):
        r = rerun_case(out, i)
        assert r.identical, r.differences
    assert main(['campaign', 'rerun', str(out), '17']) == 0
    assert 'case 17 (seed ' in capsys.readouterr().out


def test_rerun_sees_a_changed_metric(reference, tmp_path):
    """Negative control: an archive whose metric was altered is reported different."""
    import shutil

    out = tmp_path / 'altered'
    shutil.copytree(reference[0], out)
    part = out / 'cases.parquet' / 'part-000000000.parquet'
    t = pq.read_table(part)
    col = t.column_names.index('metric.length_rmse_mm')
    v = t.column(col).to_numpy().copy()
    v[1] = np.nextafter(v[1], np.inf)
    t = t.set_column(col, 'metric.length_rmse_mm', [v])
    pq.write_table(t, part)
    r = rerun_case(out, 1)
    assert not r.identical and r.differences[0].startswith('metric.length_rmse_mm ')


class KillOneWorker(Progress):
    """Progress that SIGKILLs one busy worker process at the first finished chunk."""

    def __init__(self, client, total: int) -> None:
        super().__init__('kill', total, 0, stream=io.StringIO(), every_s=0.0)
        self.client, self.killed = client, None

    def update(self, ok: int, failed: int, final: bool = False) -> None:
        super().update(ok, failed, final)
        if self.killed is None:
            busy = {w: keys for w, keys in self.client.processing().items() if keys}
            addr = sorted(busy)[0]
            pid = self.client.run(os.getpid, workers=[addr])[addr]
            os.kill(pid, signal.SIGKILL)
            self.killed = (addr, pid, list(busy[addr]))


def test_a_killed_worker_costs_nothing(spec_path, reference, tmp_path):
    cs = load_campaign(spec_path)
    client, cluster = start_client(workers=2)
    try:
        progress = KillOneWorker(client, cs.config.cases)
        res = run_campaign(cs, tmp_path / 'killed', chunk_size=2, client=client, progress=progress)
        addr, pid, keys = progress.killed
        assert keys, 'the killed worker was running a chunk'
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    finally:
        client.close()
        cluster.close()
    assert (res.ok + res.failed, res.lost, res.interrupted) == (40, 0, False)
    assert_same_table(read_cases(tmp_path / 'killed'), read_cases(reference[0]))


def test_a_foreign_or_corrupt_archive_is_refused(spec_path, reference, tmp_path):
    import shutil

    out = tmp_path / 'copy'
    shutil.copytree(reference[0], out)
    before = {p: p.read_bytes() for p in out.rglob('*') if p.is_file()}
    other = tmp_path / 'other.yaml'
    data = parse_yaml(spec_path.read_text())
    data['seed'] = 16
    other.write_text(dump_yaml(data))
    with pytest.raises(ConfigError, match='^' + re.escape(f'{out / "campaign.yaml"}: spec_sha256: the archive '
                                                          'holds another campaign')):
        run_campaign(load_campaign(other), out, workers=1)
    part = out / 'cases.parquet' / 'part-000000008.parquet'
    part.write_bytes(part.read_bytes()[:100])                  # a truncated part
    before[part] = part.read_bytes()
    assert main(['campaign', 'run', str(spec_path), '--out', str(out)]) == 2
    with pytest.raises(ConfigError, match='^' + re.escape(f'{part}: unreadable archive part')):
        run_campaign(load_campaign(spec_path), out, workers=1)
    assert {p: p.read_bytes() for p in out.rglob('*') if p.is_file()} == before
    stray = tmp_path / 'stray'
    stray.mkdir()
    (stray / 'notes.txt').write_text('x')
    with pytest.raises(ConfigError, match=re.escape(f'{stray}: not empty and not a campaign archive')):
        run_campaign(load_campaign(spec_path), stray, workers=1)


def test_campaign_yaml_holds_spec_versions_and_hosts(reference):
    import socket

    meta = parse_yaml((reference[0] / 'campaign.yaml').read_text())
    assert meta['format'] == 1 and len(meta['spec_sha256']) == 64
    assert set(meta['versions']) >= {'python', 'insar_metrology', 'numpy', 'dask', 'distributed', 'pyarrow'}
    assert meta['hosts'] == [socket.gethostname()]
    assert meta['spec']['campaign']['cases'] == 40 and len(meta['spec']['dispersions']) == 5


def test_regression_recovers_a_known_linear_law():
    """OLS per 1 sigma against the generating law, its CI covering it; Spearman ranks the driver first."""
    from insar_metrology.campaign.report import regression, sensitivities

    rng = np.random.default_rng(3)
    X = rng.normal(size=(400, 3)) * [2.0, 0.5, 1.0]
    y = 3.0 * X[:, 0] - 4.0 * X[:, 1] + 0.1 * rng.normal(size=400)
    coef, half = regression(y, X)
    truth = np.array([3.0 * X[:, 0].std(ddof=1), -4.0 * X[:, 1].std(ddof=1), 0.0])
    assert np.all(np.abs(coef - truth) < half) and np.all(half < 0.05)
    beta = np.linalg.lstsq(np.column_stack([np.ones(400), X]), y, rcond=None)[0][1:]
    assert np.allclose(coef, beta * X.std(axis=0, ddof=1), rtol=1e-12)        # the same fit, unstandardised
    s = sensitivities(y, {'a': X[:, 0], 'b': X[:, 1], 'c': X[:, 2]})
    assert [r['param'] for r in s][:2] == ['a', 'b'] and s[1]['spearman_rho'] < -0.2 and s[2]['spearman_p'] > 1e-3


def test_report_writes_statistics_figures_and_failures(reference, tmp_path, capsys):
    import json
    import shutil

    out = tmp_path / 'rep'
    shutil.copytree(reference[0], out)
    assert main(['campaign', 'report', str(out), '--require', 'length_rmse_mm=1.0', '--json']) == 0
    rep = json.loads(capsys.readouterr().out)
    table = read_cases(out).to_pylist()
    ok = np.array([r['metric.length_rmse_mm'] for r in table if r['status'] == 'ok'])
    st = rep['stats']['length_rmse_mm']
    assert st['n'] == ok.size and st['mean'] == pytest.approx(ok.mean(), rel=1e-12)
    assert st['sigma'] == pytest.approx(ok.std(ddof=1), rel=1e-12)
    assert st['fraction_meeting'] == pytest.approx(np.mean(ok <= 1.0))
    assert st['mean_plus_1p6sigma'] == pytest.approx(ok.mean() + 1.6 * ok.std(ddof=1))
    assert [f['index'] for f in rep['failures']] == [r['index'] for r in table if r['status'] == 'failed']
    assert {r['param'] for r in rep['sensitivities']['length_rmse_mm']} == {
        'mast.frequencies_hz[0]', 'mast.damping[1]', 'laser.sigma_m', 'filter.frequency_scale',
        'camera.focal_length_m'}
    for f in rep['figures']:
        assert (out / 'report' / f).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    page = (out / 'report' / 'index.html').read_text()
    assert 'What drives the error' in page and all(f in page for f in rep['figures'])
    assert main(['campaign', 'report', str(out), '--require', 'speed=1']) == 2


def test_resuming_a_complete_archive_changes_nothing(spec_path, reference, tmp_path):
    import shutil

    out = tmp_path / 'done'
    shutil.copytree(reference[0], out)
    before = {p: p.read_bytes() for p in (out / 'cases.parquet').iterdir()}
    res = run_campaign(load_campaign(spec_path), out, workers=1, chunk_size=5)
    assert (res.resumed, res.ok, res.failed, res.lost) == (40, 0, 0, 0)
    assert {p: p.read_bytes() for p in (out / 'cases.parquet').iterdir()} == before


def test_rerun_writes_the_case_trace(reference, tmp_path, capsys):
    import json

    out, res = reference
    i = res.retained[0]
    trace = tmp_path / 'trace.parquet'
    assert main(['campaign', 'rerun', str(out), str(i), '--trace', str(trace), '--json']) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec['identical'] and rec['trace'] == str(trace)
    assert pq.read_table(trace).equals(read_series(out, i))


def test_scheduler_runs_the_same_command_on_an_existing_cluster(spec_path, reference, tmp_path, capsys):
    """--scheduler ADDRESS: a cluster started apart (its own scheduler and workers) gives the same archive."""
    import json
    import logging

    from dask.distributed import LocalCluster

    from insar_metrology.campaign.run import WORKER_ENV

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=':0',
                           silence_logs=logging.ERROR, env=dict(WORKER_ENV))
    try:
        rc = main(['campaign', 'run', str(spec_path), '--out', str(tmp_path / 'remote'),
                   '--scheduler', cluster.scheduler_address, '--json'])
        assert rc == 0
        outcome = json.loads(capsys.readouterr().out)
        assert outcome['ok'] + outcome['failed'] == 40
        assert len(cluster.scheduler_info['workers']) == 2               # the cluster is still up
    finally:
        cluster.close()
    assert_same_table(read_cases(tmp_path / 'remote'), read_cases(reference[0]))


def _edit_meta(out: Path, edit, resign: bool) -> None:
    from insar_metrology.campaign.spec import identity_digest

    meta = parse_yaml((out / 'campaign.yaml').read_text())
    edit(meta['spec'])
    if resign:
        meta['spec_sha256'] = identity_digest(meta['spec'])
    (out / 'campaign.yaml').write_text(dump_yaml(meta))


def test_an_edited_or_older_schema_archive_is_named(spec_path, reference, tmp_path):
    import shutil

    from insar_metrology.campaign.archive import load_archive_spec

    edited = tmp_path / 'edited'
    shutil.copytree(reference[0], edited)
    _edit_meta(edited, lambda s: s['campaign'].update(seed=99), resign=False)
    with pytest.raises(ConfigError, match=re.escape(f'{edited / "campaign.yaml"}: spec_sha256: ') + '.*the file was edited'):
        rerun_case(edited, 0)
    older = tmp_path / 'older'
    shutil.copytree(reference[0], older)
    _edit_meta(older, lambda s: s['base']['graph'].pop('max_pending_stamps'), resign=True)
    cs, meta = load_archive_spec(older)
    assert meta['schema_changes'] == ['+base.graph.max_pending_stamps']
    assert rerun_case(older, 2).identical                        # a key added at its default changes nothing here
    before = {p: p.read_bytes() for p in older.rglob('*') if p.is_file()}
    with pytest.raises(ConfigError, match=re.escape(f'{older / "campaign.yaml"}: spec: written by a version of the '
                                                    'package with another scenario schema '
                                                    '(+base.graph.max_pending_stamps)')):
        run_campaign(load_campaign(spec_path), older, workers=1)
    assert {p: p.read_bytes() for p in older.rglob('*') if p.is_file()} == before
