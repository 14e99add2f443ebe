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
