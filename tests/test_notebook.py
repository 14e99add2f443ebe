"""
``examples/quickstart.ipynb`` executed end to end (nbclient, the venv's ``python3`` kernel) with a
shortened, seeded set of parameters injected after its ``parameters`` cell (papermill's convention,
done here with nbformat). The notebook writes ``summary.json`` to the output directory it is given;
the tests check facts from it and from the files: paper A's figures written and shown, the bag
recorded, its analysis equal to the live run's metrics to 1e-9, the budget Monte Carlo within its
sampling error of the linear budget. The kernel runs the same interpreter, the same package and the
same private ROS domain as this test process (tests/conftest.py).
"""

from __future__ import annotations

import ast
import json
import math
import os
import sys
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import pytest

import insar_metrology

if TYPE_CHECKING:
    from nbformat import NotebookNode

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / 'examples' / 'quickstart.ipynb'
PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'
DT_S = 0.05                     # paper_a's step (config/paper_a.yaml: simulation.dt_s)
# The shortened, seeded scenario: every parameter of the notebook's first cell (the test below
# checks that the names are exactly those). The graph keeps the tutorial's 30 s (about 1 s of wall
# time accelerated); the simulation (100 runs x 100 s) and the budget MC (1e6 samples) are cut.
PARAMS = dict(SCENARIO=str(ROOT / 'config' / 'paper_a.yaml'), SEED=7, SIM_RUNS=20, SIM_DURATION_S=30.0,
              GRAPH_DURATION_S=30.0, MC_SAMPLES=200_000)
K_SE = 4.0                      # MC vs linear budget: within 4 standard errors of the MC's std


def _nbformat() -> ModuleType:
    try:
        import nbformat
    except ImportError:         # the [test] extra has it: a missing one is a broken setup, not a skip
        pytest.fail("nbformat is not installed: pip install '.[test]'")
    return nbformat


def _parameters_cell(nb: NotebookNode) -> NotebookNode:
    tagged = [c for c in nb.cells if 'parameters' in c.metadata.get('tags', [])]
    assert len(tagged) == 1, 'the notebook needs exactly one cell tagged "parameters"'
    return tagged[0]


def test_notebook_committed_clean() -> None:
    """No outputs in git, one parameters cell first among the code cells, valid nbformat 4."""
    nbformat = _nbformat()
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == 'code']
    assert [c.outputs for c in code] == [[]] * len(code)
    assert [c.execution_count for c in code] == [None] * len(code)
    params = _parameters_cell(nb)
    assert code[0] is params
    names = {t.id for node in ast.parse(params.source).body for t in node.targets}
    assert names == set(PARAMS) | {'OUTPUT_DIR'}      # the test overrides every parameter
    assert nb.metadata.kernelspec.name == 'python3'


def _inject(nb: NotebookNode, params: dict) -> NotebookNode:
    """Insert a cell assigning ``params`` right after the parameters cell (papermill's convention)."""
    nbformat = _nbformat()
    src = '# Parameters injected by tests/test_notebook.py\n' + ''.join(f'{k} = {v!r}\n' for k, v in params.items())
    cell = nbformat.v4.new_code_cell(src, metadata={'tags': ['injected-parameters']})
    cell.id = 'injected-parameters'
    nb.cells.insert(nb.cells.index(_parameters_cell(nb)) + 1, cell)
    return nb


@pytest.fixture(scope='module')
def executed(tmp_path_factory):
    """The notebook executed in a fresh kernel: ``(executed notebook, summary.json, output dir)``."""
    pytest.importorskip('rclpy')                   # part 2 runs the ROS 2 graph
    nbformat = _nbformat()
    try:
        from nbclient import NotebookClient
    except ImportError:
        pytest.fail("nbclient is not installed: pip install '.[test]'")
    work = tmp_path_factory.mktemp('notebook')
    out = work / 'out'
    nb = _inject(nbformat.read(NOTEBOOK, as_version=4), {**PARAMS, 'OUTPUT_DIR': str(out)})
    # The kernel inherits this environment: the private ROS_DOMAIN_ID and localhost discovery of
    # tests/conftest.py; PYTHONPATH made absolute (the kernel's cwd is ``work``); the kernel spec
    # of this venv first (ipykernel installs ``python3`` into sys.prefix/share/jupyter; jupyter_client
    # runs a spec's ``python`` as sys.executable); IPython and Jupyter state under ``work``.
    env = dict(IPYTHONDIR=str(work / 'ipython'), JUPYTER_RUNTIME_DIR=str(work / 'runtime'),
               JUPYTER_PATH=str(Path(sys.prefix) / 'share' / 'jupyter'), JUPYTER_PLATFORM_DIRS='1',
               MPLBACKEND='Agg', PYTHONPATH=os.pathsep.join(
                   str(Path(p).resolve()) for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p))
    client = NotebookClient(nb, kernel_name='python3', timeout=300, startup_timeout=120,
                            extra_arguments=['--InteractiveShell.colors=nocolor'],   # plain tracebacks
                            resources={'metadata': {'path': str(work)}})
    with pytest.MonkeyPatch.context() as mp:
        for key, value in env.items():
            mp.setenv(key, value)
        client.execute()             # raises CellExecutionError naming the cell on any exception
    nbformat.write(nb, work / 'executed.ipynb')
    summary = json.loads((out / 'summary.json').read_text(encoding='utf-8'))
    return nb, summary, out


@pytest.mark.ros
def test_kernel_is_this_environment(executed):
    _, s, _ = executed
    assert s['python'] == sys.executable
    assert Path(s['package']).resolve() == Path(insar_metrology.__file__).resolve()
    assert s['ros_domain_id'] == os.environ['ROS_DOMAIN_ID']                  # tests/conftest.py's
    assert s['ros_discovery_range'] == 'LOCALHOST'
    assert s['parameters'] == {**PARAMS, 'OUTPUT_DIR': s['parameters']['OUTPUT_DIR']}


@pytest.mark.ros
def test_no_cell_raised(executed):
    nb, _, _ = executed
    code = [c for c in nb.cells if c.cell_type == 'code']
    assert all(c.execution_count for c in code)
    errors = [o for c in code for o in c.outputs if o.output_type == 'error']
    assert errors == []


@pytest.mark.ros
def test_simulation_and_paper_a_figures(executed):
    from insar_metrology.plots.simulation import PAPER_A_FIGURES

    nb, s, out = executed
    sim = s['simulation']
    assert (sim['runs'], sim['steps'], sim['seed']) == (20, round(30.0 / DT_S), 7)
    assert sim['scenario'] == 'paper_a' and math.isfinite(sim['length_rmse_mm'])
    assert [Path(p).name for p in s['figures']] == list(PAPER_A_FIGURES[:4])      # figs 3, 4, 5, 6
    for p in s['figures']:
        data = Path(p).read_bytes()
        assert Path(p).parent == out / 'simulation'
        assert data[:8] == PNG_SIGNATURE and len(data) > 5000, p
    # the figure cell showed the four figures inline
    cell = next(c for c in nb.cells if 'plot_simulation(' in c.source)
    assert sum('image/png' in o.get('data', {}) for o in cell.outputs) == 4


def _assert_same_metrics(live: dict, got: dict, tol: float = 1e-9) -> None:
    for key, want in live.items():
        have = got[key]
        if isinstance(want, float):
            assert math.isfinite(want), key
            assert have == pytest.approx(want, rel=tol, abs=tol), key
        elif isinstance(want, list) and want and all(isinstance(v, float) for v in want):
            assert have == pytest.approx(want, rel=tol, abs=tol), key
        else:
            assert have == want, key


@pytest.mark.ros
def test_graph_bag_and_analysis(executed):
    _, s, out = executed
    live, analysis = s['graph'], s['analysis']
    steps = round(30.0 / DT_S)
    assert (live['steps'], live['seed'], live['scenario']) == (steps, 7, 'paper_a')
    assert sum(s['graph_run']['drops'].values()) == 0 and not s['graph_run']['interrupted']
    bag = Path(s['bag'])
    assert bag == out / 'graph_bag' and (bag / 'metadata.yaml').is_file()
    assert analysis['messages']['/baseline'] == steps and analysis['messages']['/truth/outboard_pose'] == steps
    assert analysis['nis_source'] == 'recomputed by replay'
    _assert_same_metrics(live, analysis)
    assert analysis['vs_replay']['max_position_m'] <= 1e-9
    assert Path(analysis['report']).is_file()


@pytest.mark.ros
def test_budget_mc_within_sampling_error_of_linear(executed):
    _, s, out = executed
    b = s['budget']
    assert (b['mc']['samples'], b['mc']['seed'], b['rule']) == (200_000, 7, 'physical')
    assert b['linear']['rule'] == 'physical' and b['mc']['confidence'] == b['linear']['confidence'] == 1.6
    for what, unit in (('length', 'mm'), ('angle', 'arcsec')):
        mc, lin = b['mc'][f'{what}_k_sigma_{unit}'], b['linear'][f'{what}_k_sigma_{unit}']
        se = b[f'{what}_k_sigma_se_{unit}']
        assert 0 < se < 0.01 * lin, what                     # the standard error of 2e5 samples
        assert abs(mc - lin) <= K_SE * se, (what, mc, lin, se)
    assert Path(b['histogram']) == out / 'budget_mc.png'
    assert Path(b['histogram']).read_bytes()[:8] == PNG_SIGNATURE
