"""
Refusals of the campaign commands (bad output paths, a failed case's outputs, ``--out`` a file,
a non-finite ``--require``): a one-line error naming the option, exit 2, and nothing in the
archive changed or added, no temporary file left anywhere.  A real 4-case campaign (3 s each,
one local worker) whose case 2 fails (its focal length is drawn negative).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

pytest.importorskip('dask.distributed')
pytest.importorskip('pyarrow')

import pyarrow.parquet as pq  # noqa: E402

from insar_metrology.campaign.archive import atomic_write, read_cases, read_series, write_new  # noqa: E402
from insar_metrology.campaign.run import run_campaign  # noqa: E402
from insar_metrology.campaign.spec import load_campaign  # noqa: E402
from insar_metrology.cli import main  # noqa: E402

FAILED = 2
FAILED_REASON = ('ConfigError: case 2: dispersions (camera.focal_length_m): camera.focal_length_m: value '
                 '-0.0479257629886225 is out of range (0.0, 100.0] (at _check_number, line 124)')


@pytest.fixture(scope='module')
def tiny(tmp_path_factory, small_spec):
    """The spec and the archive of 4 cases of the small paper_a campaign, 3 s each; case 2 fails."""
    d = tmp_path_factory.mktemp('refusals')
    spec = small_spec(d, 4, 3.0, ({'key': 'camera.focal_length_m', 'dist': 'normal', 'sigma': 0.6},))
    out = d / 'archive'
    res = run_campaign(load_campaign(spec), out, workers=1)
    assert (res.ok, res.failed, res.lost) == (3, 1, 0)
    row = next(r for r in read_cases(out).to_pylist() if r['index'] == FAILED)
    assert (row['status'], row['reason']) == ('failed', FAILED_REASON)
    return spec, out


def _snapshot(directory: Path) -> dict:
    return {p.relative_to(directory): (p.read_bytes() if p.is_file() else None) for p in directory.rglob('*')}


def _err(capsys) -> str:
    err = capsys.readouterr().err
    assert 'Traceback' not in err and err.count('\n') == 1, err
    return err.strip()


def _no_tmp(*dirs: Path) -> None:
    for d in dirs:
        stray = [p for p in d.rglob('*') if p.name.endswith('.tmp')]
        assert not stray, stray


def test_rerun_outputs_never_overwrite_nor_enter_the_archive(tiny, tmp_path, capsys):
    _, out = tiny
    (tmp_path / 'old.parquet').write_bytes(b'precious')
    (tmp_path / 'afile').write_bytes(b'precious')
    before = _snapshot(out)
    P = 'insar-metrology: error: campaign rerun: '
    cases = [
        (['--trace', str(out / 'campaign.yaml')],
         f"--trace {out / 'campaign.yaml'}: exists (a file is never overwritten)"),
        (['--trace', str(out / 'cases.parquet')],
         f"--trace {out / 'cases.parquet'}: exists (a file is never overwritten)"),
        (['--trace', str(out / 'series' / 'x.parquet')],
         f"--trace {out / 'series' / 'x.parquet'}: inside the archive {out} (nothing is written into an archive)"),
        (['--trace', str(tmp_path / 'old.parquet')],
         f"--trace {tmp_path / 'old.parquet'}: exists (a file is never overwritten)"),
        (['--plots', str(out / 'plots')],
         f"--plots {out / 'plots'}: inside the archive {out} (nothing is written into an archive)"),
        (['--plots', str(out)], f'--plots {out}: exists (a directory is never overwritten)'),
        (['--plots', str(tmp_path / 'afile')],
         f"--plots {tmp_path / 'afile'}: exists (a directory is never overwritten)"),
        (['--plots', str(tmp_path)], f'--plots {tmp_path}: exists (a directory is never overwritten)'),
        (['--graph', '--bag', str(out / 'bag')],
         f"--bag {out / 'bag'}: inside the archive {out} (nothing is written into an archive)"),
    ]
    for extra, message in cases:
        assert main(['campaign', 'rerun', str(out), '0', *extra]) == 2, extra
        assert _err(capsys) == P + message
    assert _snapshot(out) == before
    assert (tmp_path / 'old.parquet').read_bytes() == b'precious' == (tmp_path / 'afile').read_bytes()
    _no_tmp(out, tmp_path)


def test_rerun_output_without_a_writable_parent_is_named(tiny, tmp_path, capsys):
    _, out = tiny
    (tmp_path / 'afile').write_bytes(b'x')
    before = _snapshot(out)
    P = 'insar-metrology: error: campaign rerun: '
    for extra, message in [
        (['--trace', str(tmp_path / 'nodir' / 'x.parquet')],
         f"--trace {tmp_path / 'nodir' / 'x.parquet'}: {tmp_path / 'nodir'} is not an existing directory"),
        (['--plots', str(tmp_path / 'afile' / 'sub')],
         f"--plots {tmp_path / 'afile' / 'sub'}: {tmp_path / 'afile'} is not an existing directory"),
        (['--graph', '--bag', str(tmp_path / 'nodir' / 'bag')],
         f"--bag {tmp_path / 'nodir' / 'bag'}: {tmp_path / 'nodir'} is not an existing directory"),
    ]:
        assert main(['campaign', 'rerun', str(out), '0', *extra]) == 2, extra
        assert _err(capsys) == P + message
    # a parent where no file can be created (even by root): refused after the re-run, nothing left
    for option in ('--trace', '--plots'):
        assert main(['campaign', 'rerun', str(out), '0', option, '/proc/insar_case0']) == 2
        assert re.fullmatch(re.escape(f'{P}{option} /proc/insar_case0: cannot write (') + r'[^)\n]+'
                            + re.escape('); nothing was written'), _err(capsys))
    assert not Path('/proc/insar_case0').exists()
    assert _snapshot(out) == before and sorted(p.name for p in tmp_path.iterdir()) == ['afile']


def test_rerun_writes_new_outputs_whole(tiny, tmp_path, capsys):
    _, out = tiny
    before = _snapshot(out)
    trace, plots = tmp_path / 'case0.parquet', tmp_path / 'case0_plots'
    assert main(['campaign', 'rerun', str(out), '0', '--trace', str(trace), '--plots', str(plots)]) == 0
    assert 'case 0 (seed ' in capsys.readouterr().out
    assert pq.read_table(trace).equals(read_series(out, 0))
    assert sorted(p.name for p in plots.iterdir()) == [
        'fig3_x_error_before.png', 'fig4_x_error_after.png', 'fig5_length_error.png', 'fig6_pointing_error.png',
        'length_angle_error.png', 'nees_nis.png']
    assert sorted(p.name for p in tmp_path.iterdir()) == ['case0.parquet', 'case0_plots']
    assert _snapshot(out) == before
    # a second time: refused, the first outputs untouched
    first = trace.read_bytes()
    assert main(['campaign', 'rerun', str(out), '0', '--trace', str(trace)]) == 2
    assert _err(capsys) == (f'insar-metrology: error: campaign rerun: --trace {trace}: exists '
                            '(a file is never overwritten)')
    assert trace.read_bytes() == first


def test_rerun_of_a_failed_case_says_its_outputs_are_not_written(tiny, tmp_path, capsys):
    _, out = tiny
    before = _snapshot(out)
    trace, plots, bag = tmp_path / 't.parquet', tmp_path / 'p', tmp_path / 'bag'
    P = f'insar-metrology: error: campaign rerun: case {FAILED} failed in the archive ({FAILED_REASON}): '
    S = ' not written (only an ok case has them; re-run it without them to check it bit for bit)'
    for extra, named in [(['--plots', str(plots)], '--plots'),
                         (['--trace', str(trace), '--plots', str(plots)], '--trace, --plots'),
                         (['--graph'], '--graph'),
                         (['--trace', str(trace), '--graph', '--bag', str(bag)], '--trace, --graph, --bag')]:
        assert main(['campaign', 'rerun', str(out), str(FAILED), *extra]) == 2, extra
        assert _err(capsys) == P + named + S
    assert list(tmp_path.iterdir()) == [] and _snapshot(out) == before
    assert main(['campaign', 'rerun', str(out), str(FAILED)]) == 0       # without outputs: the bit-for-bit check
    assert f'case {FAILED} (seed ' in capsys.readouterr().out


def test_rerun_help_documents_the_exit_status(capsys):
    with pytest.raises(SystemExit):
        main(['campaign', 'rerun', '--help'])
    text = ' '.join(capsys.readouterr().out.split())
    assert 'exit status: 0 bit-identical to the archive; 1 it differs' in text
    assert '--trace/--plots/--graph/--bag of a case that failed in the archive' in text


def test_run_out_a_regular_file_is_refused(tiny, tmp_path, capsys):
    spec, _ = tiny
    f = tmp_path / 'afile'
    f.write_bytes(b'not an archive')
    assert main(['campaign', 'run', str(spec), '--out', str(f), '--workers', '1']) == 2
    assert _err(capsys) == (f'insar-metrology: error: --out {f}: not a directory (an archive is a directory); '
                            'nothing was changed')
    assert f.read_bytes() == b'not an archive' and sorted(p.name for p in tmp_path.iterdir()) == ['afile']


@pytest.mark.parametrize('value', ['nan', 'NaN', 'inf', '-inf', '1e999'])
def test_report_require_must_be_finite(tiny, value, capsys):
    _, out = tiny
    before = _snapshot(out)
    assert main(['campaign', 'report', str(out), '--require', f'length_rmse_mm={value}']) == 2
    assert _err(capsys) == (f"insar-metrology: error: --require 'length_rmse_mm={value}': "
                            'VALUE must be a finite number')
    assert _snapshot(out) == before                                     # no report/ written


def test_a_failing_write_leaves_no_temporary_file(tmp_path):
    """atomic_write (the archive's) and write_new (rerun's outputs): a writer that fails part-way."""
    def failing(tmp):
        Path(tmp).write_bytes(b'half')
        raise OSError(28, 'No space left on device')

    target = tmp_path / 'part.parquet'
    target.write_bytes(b'archived')
    with pytest.raises(OSError, match='No space left'):
        atomic_write(target, failing)
    assert target.read_bytes() == b'archived' and sorted(p.name for p in tmp_path.iterdir()) == ['part.parquet']
    with pytest.raises(OSError, match='No space left'):
        write_new(tmp_path / 'new.parquet', failing)
    with pytest.raises(OSError, match='No space left'):
        write_new(tmp_path / 'new_dir', lambda d: failing(Path(d) / 'fig.png'), directory=True)
    with pytest.raises(FileExistsError):
        write_new(target, lambda tmp: Path(tmp).write_bytes(b'new'))
    assert target.read_bytes() == b'archived' and sorted(p.name for p in tmp_path.iterdir()) == ['part.parquet']


def test_a_resume_removes_stale_temporaries_everywhere_in_the_archive(tiny, tmp_path):
    """A killed write's ``*.tmp`` (campaign.yaml's, a part's, a series') goes on resume; the rest is kept."""
    import shutil

    spec, ref = tiny
    out = tmp_path / 'archive'
    shutil.copytree(ref, out)
    before = _snapshot(out)
    for stale in ('campaign.yaml.tmp', 'cases.parquet.tmp', 'cases.parquet/part-000000004.parquet.tmp',
                  'series/case-000000001.parquet.tmp'):
        (out / stale).write_bytes(b'half')
    res = run_campaign(load_campaign(spec), out, workers=1)
    assert (res.resumed, res.ok, res.failed, res.lost) == (4, 0, 0, 0)
    after = _snapshot(out)
    assert {k: v for k, v in after.items() if k != Path('campaign.yaml')} == \
        {k: v for k, v in before.items() if k != Path('campaign.yaml')}
    _no_tmp(out)
