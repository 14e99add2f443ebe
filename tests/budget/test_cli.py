"""The budget commands, through a parser built as cli.py will build it."""

import json

from insar_metrology.budget.allocation import load_allocation
from budget_cli import run




def test_sensitivity_json(capsys):
    rc, out = run(['budget', 'sensitivity', '--json'], capsys)
    rows = json.loads(out.out)
    assert rc == 0 and len(rows) == 84
    assert set(rows[0]) == {'output', 'link', 'parameter', 'value', 'unit'}
    units = {r['unit'] for r in rows}
    assert units == {'um/um', 'um/arcsec', 'arcsec/um', 'arcsec/arcsec'}
    length_pos = [abs(r['value']) for r in rows if r['output'] == 'length' and r['unit'] == 'um/um']
    assert length_pos == sorted(length_pos, reverse=True)


def test_sensitivity_table_and_csv(capsys, tmp_path):
    rc, out = run(['budget', 'sensitivity', '--paper', '--csv', str(tmp_path / 's.csv'),
                   '--plot', str(tmp_path / 's.png')], capsys)
    assert rc == 0 and 'Table 3' in out.out and 'Table 4' in out.out
    assert len((tmp_path / 's.csv').read_text().splitlines()) == 85
    assert (tmp_path / 's.png').stat().st_size > 1000


def test_montecarlo_json_and_plot(capsys, tmp_path):
    rc, out = run(['budget', 'montecarlo', '--samples', '20000', '--seed', '4', '--json',
                   '--plot', str(tmp_path / 'h.png')], capsys)
    d = json.loads(out.out)
    assert rc == 0
    for key in ('length_k_sigma_mm', 'angle_k_sigma_arcsec', 'samples', 'confidence', 'seed', 'wall_s'):
        assert key in d
    assert d['samples'] == 20000 and d['seed'] == 4 and d['confidence'] == 1.6
    assert (tmp_path / 'h.png').exists()


def test_covariance_and_bad_allocation(capsys, tmp_path):
    rc, out = run(['budget', 'covariance', '--json'], capsys)
    assert rc == 0 and 'by_source' in json.loads(out.out)
    bad = tmp_path / 'bad.yaml'
    bad.write_text('links: {b1_t1: {measurement: {y_um: -1}}}\n')
    rc, out = run(['budget', 'montecarlo', '--allocation', str(bad), '--samples', '100'], capsys)
    assert rc == 2 and 'links.b1_t1.measurement.y_um' in out.err


def test_sweep(capsys, tmp_path):
    rc, out = run(['budget', 'sweep', '--axis', 'x', '--from', '-90', '--to', '90', '--step', '5',
                   '--plot', str(tmp_path / 'sw.png'), '--json'], capsys)
    d = json.loads(out.out)
    assert rc == 0 and len(d['angles_deg']) == 37 and 'angle S-B1 Jx' in d['extrema']
    assert (tmp_path / 'sw.png').exists()


def test_allocate_writes_file_montecarlo_accepts(capsys, tmp_path):
    path = tmp_path / 'alloc.yaml'
    rc, out = run(['budget', 'allocate', '--length-req-mm', '1', '--angle-req-arcsec', '2',
                   '--confidence', '1.6', '--out', str(path), '--verify-samples', '20000', '--json'], capsys)
    d = json.loads(out.out)
    assert rc == 0 and d['meets_requirement']
    load_allocation(path)
    rc, out = run(['budget', 'montecarlo', '--allocation', str(path), '--samples', '20000', '--json'], capsys)
    assert rc == 0 and json.loads(out.out)['length_k_sigma_mm'] <= 1.0


def test_bench_runs(capsys):
    rc, out = run(['bench', 'budget', '--samples', '20000', '--loop-samples', '50', '--json'], capsys)
    d = json.loads(out.out)
    assert rc == 0 and d['mc_samples_per_s'] > 0 and 'mc_speedup_over_loop' in d


def test_usage_errors_name_the_program_and_command(capsys):
    from insar_metrology.cli import main

    assert main(['budget', 'montecarlo', '--samples', '0']) == 2
    assert capsys.readouterr().err == ('insar-metrology budget montecarlo: error: --samples must '
                                       'be >= 2\n')
    rc, out = run(['budget', 'montecarlo', '--samples', '100', '--repeat', '1'], capsys)
    assert rc == 2 and out.err == 'insar-metrology budget montecarlo: error: --repeat must be >= 2\n'
    rc, out = run(['budget', 'allocate', '--length-req-mm', '1', '--angle-req-arcsec', '10',
                   '--iterate', '--verify-samples', '1'], capsys)
    assert rc == 2 and out.err == ('insar-metrology budget allocate: error: --verify-samples must '
                                   'be >= 2\n')


# -- budget covariance --measurement-from BAG (issue #16 phase 2) ----------------------------------
import pytest  # noqa: E402


@pytest.fixture(scope='module')
def dual_bag(tmp_path_factory):
    """A dual-side bag written with the project's bag writer from a seeded offline run (6 s)."""
    from pathlib import Path

    from insar_metrology.offline.dual import dual_setup, simulate_dual, write_dual_bag

    setup = dual_setup(Path(__file__).resolve().parents[2] / 'config' / 'dual_side_live.yaml')
    run = simulate_dual(setup, duration_s=6.0)
    return write_dual_bag(tmp_path_factory.mktemp('dual') / 'bag', run), setup, run


def test_covariance_measurement_from_a_bag(capsys, dual_bag):
    from insar_metrology.budget.chain import Chain
    from insar_metrology.budget.live import live_budget
    from insar_metrology.budget.montecarlo import linear_budget

    path, setup, dual = dual_bag
    rc, out = run(['budget', 'covariance', '--measurement-from', str(path), '--json'], capsys)
    d = json.loads(out.out)
    assert rc == 0
    k = len(dual.series['side1'][0]) - 1
    s1, s2, att = dual.series['side1'], dual.series['side2'], dual.series['attitude']
    ref = live_budget(setup.geometry, setup.placements, setup.static, setup.settings, s1[3][k], s2[3][k], att[2][-1],
                      at=((s1[1][k], s1[2][k]), (s2[1][k], s2[2][k]), att[1][-1])).summary()   # at the last triple
    for key in ('length_k_sigma_mm', 'angle_k_sigma_arcsec', 'margin_length_mm', 'margin_angle_arcsec', 'holds'):
        assert d[key] == ref[key]
    last = dual.outputs[-1]                        # what the combiner published for that triple
    assert d['length_k_sigma_mm'] == pytest.approx(1.6 * last.sigma_length_m * 1e3, rel=1e-9)
    # beside it, paper B's allocation: the linear budget of Table 5 (300 um / 50 arcsec, 3 sigma)
    lin = linear_budget(Chain(setup.geometry), setup.static, 1.6)
    assert d['allocation_length_k_sigma_mm'] == pytest.approx(lin.length_k_sigma_mm, rel=1e-9)
    assert d['allocation_angle_k_sigma_arcsec'] == pytest.approx(lin.angle_k_sigma_arcsec, rel=1e-9)
    assert d['allocation_measurement_3sigma_um_arcsec']['side1'] == pytest.approx([300.0] * 3 + [50.0] * 3)
    assert d['margin_length_mm'] == pytest.approx(1.0 - d['length_k_sigma_mm'])
    assert d['holds'] is False and d['margin_length_mm'] < 0 < d['margin_angle_arcsec']
    assert d['stamps_s'] == pytest.approx([6.0, 6.0, 6.0]) and d['posterior'] == 'last paired triple'
    assert d['dual_side_config'] == 'config/dual_side_live.yaml'
    rc, out = run(['budget', 'covariance', '--measurement-from', str(path)], capsys)
    assert rc == 0
    text = out.out
    assert f"baseline length error: {ref['length_k_sigma_mm']:.4f} mm (1.6 sigma)" in text
    assert f"allocation (paper B Table 5: 300 um / 50 arcsec, 3 sigma) {lin.length_k_sigma_mm:.4f} mm" in text
    assert ('requirement 1 mm / 2 arcsec at 1.6 sigma: does NOT hold; margin length '
            f"{ref['margin_length_mm']:+.4f} mm, angle {ref['margin_angle_arcsec']:+.4f} arcsec") in text


def test_covariance_measurement_from_errors_name_the_bag_and_topic(capsys, tmp_path, dual_bag):
    from insar_metrology.bag import SegmentedBagWriter

    with SegmentedBagWriter(tmp_path / 'empty'):
        pass
    rc, out = run(['budget', 'covariance', '--measurement-from', str(tmp_path / 'empty')], capsys)
    assert rc == 2
    assert out.err == (f'insar-metrology budget covariance: error: {tmp_path / "empty"}: no /side1/baseline messages '
                       'in the bag (the live budget needs /side1/baseline, /side2/baseline, /attitude/body; '
                       'topics: none)\n')
    rc, out = run(['budget', 'covariance', '--live-config', 'x.yaml'], capsys)
    assert rc == 2 and out.err == ('insar-metrology budget covariance: error: --live-config applies to '
                                   '--measurement-from only\n')


# -- a damaged bag, and --confidence on every path (adversarial report A1, C3) ----------------------
def _damage_dual_bag(bag, kind: str, rng) -> None:
    """Damage the (copied) dual bag as a crash, a bad disk or a bad copy leaves it."""
    import numpy as np

    seg = sorted(bag.glob('*.mcap'))[0]
    meta = bag / 'metadata.yaml'
    data = bytearray(seg.read_bytes())
    if kind == 'truncated':
        seg.write_bytes(bytes(data[:int(rng.integers(len(data) // 4, 3 * len(data) // 4))]))
    elif kind == 'zero-length':
        seg.write_bytes(b'')
    elif kind == 'missing':
        seg.unlink()
    elif kind == 'crc':
        from insar_metrology.bag.verify import verify_mcap_file

        chunk = verify_mcap_file(seg).chunks[0]
        at = chunk.offset + 60 + int(rng.integers(chunk.length - 60))
        data[at] ^= 1 << int(rng.integers(8))
        seg.write_bytes(bytes(data))
    elif kind == 'bad-yaml':
        meta.write_text('rosbag2_bagfile_information: {version: 9, [\n', encoding='utf-8')
    elif kind == 'empty-metadata':
        meta.write_bytes(b'')
    elif kind == 'binary-metadata':
        meta.write_bytes(bytes([0, 0xFF, 0xFE]) + bytes(np.asarray(rng.integers(0, 256, 64), dtype=np.uint8)))
    elif kind == 'truncated-metadata':
        meta.write_bytes(meta.read_bytes()[:1200])


DAMAGE_KINDS = ['truncated', 'zero-length', 'missing', 'crc', 'bad-yaml', 'empty-metadata',
                'binary-metadata', 'truncated-metadata']


@pytest.mark.parametrize('kind', DAMAGE_KINDS)
def test_covariance_measurement_from_a_damaged_bag_is_one_line_exit_2(capsys, tmp_path, dual_bag, kind):
    import hashlib
    import shutil

    import numpy as np

    from insar_metrology.bag.verify import verify_bag
    from insar_metrology.cli import main

    bag = tmp_path / 'bag'
    shutil.copytree(dual_bag[0], bag)
    _damage_dual_bag(bag, kind, np.random.default_rng([20261218, DAMAGE_KINDS.index(kind)]))
    before = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in bag.iterdir()}
    rc = main(['budget', 'covariance', '--measurement-from', str(bag)])
    out, err = capsys.readouterr()
    assert rc == 2 and out == '' and 'Traceback' not in err
    assert len(err.splitlines()) == 1
    tools = (f'`insar-metrology bag verify {bag}` lists the damage, `insar-metrology bag salvage {bag}` '
             'recovers what is readable\n')
    assert err.startswith(f'insar-metrology budget covariance: error: {bag}: damaged bag: ') and err.endswith(tools)
    if kind in ('bad-yaml', 'empty-metadata', 'binary-metadata'):
        assert f'{bag}/metadata.yaml: unreadable rosbag2 metadata: ' in err
    else:                                  # the first problem bag verify names (the check analyze makes)
        report = verify_bag(bag)
        more = len(report.all_problems()) - 1
        assert err == (f'insar-metrology budget covariance: error: {bag}: damaged bag: {report.first_problem()}'
                       f'{f" (and {more} more problem(s))" if more else ""}; {tools}')
    if kind == 'missing':
        assert err == (f'insar-metrology budget covariance: error: {bag}: damaged bag: {bag}/bag_0.mcap: listed in '
                       f'metadata.yaml but missing (and 1 more problem(s)); {tools}')
    if kind == 'empty-metadata':
        assert err == (f'insar-metrology budget covariance: error: {bag}: damaged bag: {bag}/metadata.yaml: '
                       f'unreadable rosbag2 metadata: the file is empty; {tools}')
    assert {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in bag.iterdir()} == before


def test_covariance_measurement_from_a_damaged_bag_as_a_real_process(tmp_path, dual_bag):
    import os
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    import numpy as np

    import insar_metrology

    src = Path(insar_metrology.__file__).resolve().parents[1]      # the package under test
    bag = tmp_path / 'bag'
    shutil.copytree(dual_bag[0], bag)
    _damage_dual_bag(bag, 'truncated', np.random.default_rng(20261219))
    proc = subprocess.run([sys.executable, '-m', 'insar_metrology.cli', 'budget', 'covariance',
                           '--measurement-from', str(bag)], capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, PYTHONPATH=str(src)))
    assert proc.returncode == 2 and 'Traceback' not in proc.stderr and proc.stdout == ''
    assert proc.stderr.startswith(f'insar-metrology budget covariance: error: {bag}: damaged bag: {bag}/bag_0.mcap: ')


@pytest.mark.parametrize('value', ['-1', '0', 'nan', 'inf', '-inf', '101', '1e9'])
def test_confidence_is_validated_on_every_path_naming_the_option(capsys, dual_bag, value):
    from insar_metrology.cli import main

    msg = f'--confidence must be a finite number > 0 and <= 100, got {float(value):g}'
    for argv in (['budget', 'covariance'], ['budget', 'covariance', '--json'],
                 ['budget', 'covariance', '--measurement-from', str(dual_bag[0])],
                 ['budget', 'covariance', '--measurement-from', str(dual_bag[0]), '--json'],
                 ['budget', 'montecarlo', '--samples', '100'],
                 ['budget', 'allocate', '--length-req-mm', '1', '--angle-req-arcsec', '2']):
        assert main([*argv, f'--confidence={value}']) == 2, argv
        out, err = capsys.readouterr()
        assert out == '' and err == f'insar-metrology {argv[0]} {argv[1]}: error: {msg}\n', argv
    rc, out = run(['budget', 'covariance', '--confidence', '100', '--measurement-from', str(dual_bag[0]),
                   '--json'], capsys)
    assert rc == 0 and json.loads(out.out)['k_sigma'] == 100.0
