"""
``campaign run`` as a process: SIGKILL mid-campaign leaves a readable archive of whole parts,
SIGINT stops cleanly keeping what is done, and the same command resumes to the same cases as an
uninterrupted run.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('dask.distributed')
pytest.importorskip('pyarrow')

import pyarrow.parquet as pq  # noqa: E402

from insar_metrology.campaign.archive import read_cases  # noqa: E402
from insar_metrology.campaign.run import run_campaign  # noqa: E402
from insar_metrology.campaign.spec import load_campaign  # noqa: E402
from insar_metrology.core.configtools import dump_yaml, parse_yaml  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SMALL = ROOT / 'config' / 'campaign_paper_a_small.yaml'


def _spec(directory: Path) -> Path:
    data = parse_yaml(SMALL.read_text())
    data['scenario'] = str(ROOT / 'config' / 'paper_a.yaml')
    data['set']['simulation.duration_s'] = 20.0                  # 400 steps: a run lasts long enough to stop
    path = directory / 'spec.yaml'
    path.write_text(dump_yaml(data))
    return path


def _env() -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT / 'src'), OPENBLAS_NUM_THREADS='1')
    return env


def _start(spec: Path, out: Path) -> subprocess.Popen:
    cmd = [sys.executable, '-m', 'insar_metrology.cli', 'campaign', 'run', str(spec), '--out', str(out),
           '--workers', '2', '--chunk-size', '2']
    return subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _wait_parts(proc: subprocess.Popen, out: Path, n: int, timeout_s: float = 120.0) -> int:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        parts = list((out / 'cases.parquet').glob('part-*.parquet')) if (out / 'cases.parquet').exists() else []
        if len(parts) >= n:
            return len(parts)
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    raise AssertionError(f'no {n} parts in {timeout_s} s')


def _same(a, b) -> None:
    assert a.num_rows == b.num_rows
    for name in a.column_names:
        if name not in ('wall_s', 'host'):
            x, y = a.column(name).to_pylist(), b.column(name).to_pylist()
            if name.startswith('metric.'):
                assert np.asarray(x, float).tobytes() == np.asarray(y, float).tobytes(), name
            else:
                assert x == y, name


@pytest.fixture(scope='module')
def spec_and_reference(tmp_path_factory):
    d = tmp_path_factory.mktemp('faults')
    spec = _spec(d)
    res = run_campaign(load_campaign(spec), d / 'ref', workers=2)
    assert res.ok + res.failed == 40
    return spec, read_cases(d / 'ref')


def _resume(spec: Path, out: Path) -> subprocess.CompletedProcess:
    cmd = [sys.executable, '-m', 'insar_metrology.cli', 'campaign', 'run', str(spec), '--out', str(out),
           '--workers', '2', '--json']
    return subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=300)


def test_sigkill_leaves_whole_parts_and_the_run_resumes(spec_and_reference, tmp_path):
    spec, ref = spec_and_reference
    out = tmp_path / 'archive'
    proc = _start(spec, out)
    try:
        _wait_parts(proc, out, 3)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)               # the command and its worker processes
        proc.communicate(timeout=30)
    parts = sorted((out / 'cases.parquet').glob('part-*.parquet'))
    for p in parts:                                        # every part is whole and readable
        assert pq.read_table(p).num_rows in (1, 2)
    done = read_cases(out).num_rows
    assert 6 <= done < 40
    r = _resume(spec, out)
    assert r.returncode == 0, r.stderr
    outcome = __import__('json').loads(r.stdout)
    assert outcome['resumed'] == done and outcome['ok'] + outcome['failed'] == 40 - done
    _same(read_cases(out), ref)


def test_sigint_keeps_what_is_done_and_the_run_resumes(spec_and_reference, tmp_path):
    spec, ref = spec_and_reference
    out = tmp_path / 'archive'
    proc = _start(spec, out)
    try:
        _wait_parts(proc, out, 3)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == 130, stderr
    assert 'interrupted (run the same command to resume)' in stdout
    done = read_cases(out).num_rows
    assert 6 <= done < 40
    r = _resume(spec, out)
    assert r.returncode == 0, r.stderr
    assert __import__('json').loads(r.stdout)['resumed'] == done
    _same(read_cases(out), ref)
    last = [line for line in r.stderr.splitlines() if line.startswith('{')][-1]
    assert __import__('json').loads(last)['done'] == 40
