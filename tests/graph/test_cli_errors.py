"""
Bad input at the command line (the standards: a one-line error naming the option, file or key, a
non-zero exit, no traceback, nothing written): ``run --bag`` on an existing or uncreatable path,
config files that are not text, empty, or of another kind, ``study faults`` arguments, ``bench
graph``'s mode options; and the note of a multi-side file without the combiner.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from insar_metrology.cli import main

ROOT = Path(__file__).resolve().parents[2]


def _error(capsys, *argv: str) -> str:
    """Run the tool in this process: exit 2 and one line on stderr, no traceback; that line."""
    rc = main(list(argv))
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2, (rc, err)
    assert len(err) == 1 and 'Traceback' not in err[0], err
    return err[0]


@pytest.mark.parametrize('config', ['paper_a.yaml', 'dual_side_live.yaml'])
def test_run_refuses_an_existing_bag_before_anything_runs(tmp_path, config):
    """``run --bag`` of an existing directory (with a file in it) or an uncreatable path: exit 2, the
    recorder's reason named under --bag, no traceback, and the directory as it was."""
    old = tmp_path / 'old'
    old.mkdir()
    (old / 'keep.txt').write_text('mine\n', encoding='utf-8')
    env = dict(os.environ, PYTHONPATH=str(ROOT / 'src'))
    for bag, reason in ((old, f'output: {old} exists already; a bag is never overwritten'),
                        (old / 'keep.txt' / 'sub', f'output: cannot create bag directory {old / "keep.txt" / "sub"}')):
        proc = subprocess.run([sys.executable, '-m', 'insar_metrology.cli', 'run', '--config',
                               str(ROOT / 'config' / config), '--duration', '30', '--bag', str(bag)],
                              capture_output=True, text=True, timeout=120, env=env)
        assert proc.returncode == 2, proc.stderr[-2000:]
        assert 'Traceback' not in proc.stderr
        assert f'insar-metrology run: error: --bag: {reason}' in proc.stderr
    assert sorted(p.name for p in old.iterdir()) == ['keep.txt']
    assert (old / 'keep.txt').read_text(encoding='utf-8') == 'mine\n'


def test_config_files_that_are_not_scenarios_are_named(capsys, tmp_path):
    """Not UTF-8, empty or comments only, a dual-side file or a campaign spec where a scenario is
    read: the file and what it is; a dual-side file with a bad ``sides`` names ``sides``."""
    binary = tmp_path / 'binary.yaml'
    binary.write_bytes(b'\x00\xff\xfe')
    empty = tmp_path / 'empty.yaml'
    empty.write_text('', encoding='utf-8')
    comments = tmp_path / 'comments.yaml'
    comments.write_text('# nothing here\n', encoding='utf-8')
    assert _error(capsys, 'study', 'faults', '--config', str(binary)) == \
        f'insar-metrology: error: {binary}: not a text (UTF-8) file: byte 0xff at offset 1'
    for path in (empty, comments):
        assert _error(capsys, 'simulate', '--config', str(path), '--runs', '2') == \
            (f'insar-metrology: error: {path}: no settings (the file is empty or holds only comments; '
             'write {} for every default)')
    dual, campaign = ROOT / 'config' / 'dual_side_live.yaml', ROOT / 'config' / 'campaign_srtm_dispersed.yaml'
    assert _error(capsys, 'study', 'faults', '--config', str(dual)) == (
        f'insar-metrology: error: {dual}: a dual-side file (top-level sides, star_sensor, combiner; '
        '`insar-metrology run --config` runs it), not a scenario file')
    assert _error(capsys, 'simulate', '--config', str(campaign)) == (
        f'insar-metrology: error: {campaign}: a campaign spec (top-level scenario and cases/dispersions; '
        '`insar-metrology campaign run` runs it), not a scenario file')
    for name, text in (('no_sides', 'name: x\ncombiner: {}\n'), ('sides_list', 'name: x\nsides: [a, b]\n')):
        path = tmp_path / f'{name}.yaml'
        path.write_text(text, encoding='utf-8')
        assert _error(capsys, 'run', '--config', str(path)) == \
            f'insar-metrology: error: {path}: sides: expected a mapping of at least one side'


@pytest.mark.parametrize('args, message', [
    (('--runs', '0'), '--runs: must be >= 1, got 0'),
    (('--runs', '-2'), '--runs: must be >= 1, got -2'),
    (('--seed', '-1'), '--seed: must be >= 0 (a numpy seed), got -1'),
    (('--fa-hours', '0'), '--fa-hours: must be a finite number of hours > 0, got 0.0'),
    (('--fa-hours', '-1'), '--fa-hours: must be a finite number of hours > 0, got -1.0'),
    (('--fa-hours', 'nan'), '--fa-hours: must be a finite number of hours > 0, got nan'),
    (('--fa-hours', 'inf'), '--fa-hours: must be a finite number of hours > 0, got inf'),
])
def test_study_faults_refuses_its_arguments_before_any_work(capsys, args, message):
    assert _error(capsys, 'study', 'faults', '--config', str(ROOT / 'config' / 'paper_a.yaml'), *args) == \
        f'insar-metrology: error: {message}'


@pytest.mark.parametrize('args, message', [
    (('--dual', '--dual-repeats', '0'), '--dual-repeats: must be >= 1, got 0'),
    (('--dual', '--dual-repeats', '-1'), '--dual-repeats: must be >= 1, got -1'),
    (('--dual-floor',), '--dual-floor: only with --dual'),
    (('--dual-repeats', '3', '--dual-floor'), '--dual-repeats, --dual-floor: only with --dual'),
    (('--view-repeats', '2'), '--view-repeats: only with --view'),
    (('--view', '--view-repeats', '0'), '--view-repeats: must be >= 1, got 0'),
])
def test_bench_graph_refuses_mode_options_out_of_their_mode(capsys, args, message):
    """Refused at once (no benchmark of a minute with the option ignored, no NaN figures)."""
    assert _error(capsys, 'bench', 'graph', *args) == f'insar-metrology: error: {message}'


@pytest.mark.ros
def test_a_multi_side_file_of_one_side_says_there_is_no_combiner(tmp_path):
    """A dual-side file of one side runs that side, and says that no combiner ran (exactly two sides)."""
    for name in ('dual_side_live.yaml', 'paper_a.yaml', 'dual_side.yaml', 'budget_paper_b.yaml'):
        shutil.copy(ROOT / 'config' / name, tmp_path / name)
    text = (tmp_path / 'dual_side_live.yaml').read_text(encoding='utf-8')
    start, end = text.index('  side2:'), text.index('star_sensor:')
    one = tmp_path / 'one_side.yaml'
    one.write_text(text[:start] + text[end:], encoding='utf-8')
    env = dict(os.environ, PYTHONPATH=str(ROOT / 'src'))
    proc = subprocess.run([sys.executable, '-m', 'insar_metrology.cli', 'run', '--config', str(one),
                           '--duration', '6'], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert ('insar-metrology run: note: 1 side(s), so no baseline_combiner (it combines exactly two sides): '
            'no dual-side baseline') in proc.stderr
