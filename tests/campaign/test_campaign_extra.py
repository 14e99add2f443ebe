"""
The ``campaign`` extra (dask[distributed], pyarrow) is imported by the campaign code only: the
core, the command line and the campaign spec work without it, and ``campaign run`` then says
which extra to install.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SRC = ROOT / 'src' / 'insar_metrology'
EXTRA = ('dask', 'distributed', 'pyarrow')

BLOCK = '''
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in {extra!r}:
            raise ImportError(f'blocked for the test: {{name}}')
sys.meta_path.insert(0, Block())
'''.format(extra=EXTRA)


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-c', BLOCK + code], capture_output=True, text=True, timeout=120,
                          env={'PYTHONPATH': str(ROOT / 'src'), 'PATH': '/usr/bin:/bin'})


def test_the_core_and_the_cli_import_without_the_extra():
    code = ('import importlib, pkgutil\n'
            'import insar_metrology.core as core\n'
            'for info in pkgutil.walk_packages(core.__path__, "insar_metrology.core."):\n'
            '    importlib.import_module(info.name)\n'
            'from insar_metrology.core.config import load_scenario\n'
            'from insar_metrology.core.simulation import simulate\n'
            f'r = simulate(load_scenario({str(ROOT / "config" / "paper_a.yaml")!r}), runs=2, duration_s=21.0)\n'
            'import insar_metrology.cli as cli\n'
            'cli.build_parser()\n'
            'from insar_metrology.campaign.spec import load_campaign\n'
            f'cs = load_campaign({str(ROOT / "config" / "campaign_paper_a_small.yaml")!r})\n'
            'bad = sorted(m for m in sys.modules if m.split(".")[0] in ' + repr(EXTRA) + ')\n'
            'print("OK", r.steps, cs.config.cases, bad)\n')
    r = _run(code)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ['OK', '420', '40', '[]']


def test_campaign_run_names_the_missing_extra(tmp_path):
    code = ('import insar_metrology.cli as cli\n'
            f'sys.exit(cli.main(["campaign", "run", {str(ROOT / "config" / "campaign_paper_a_small.yaml")!r}, '
            f'"--out", {str(tmp_path / "out")!r}]))\n')
    r = _run(code)
    assert r.returncode == 2
    assert r.stderr.startswith("insar-metrology: error: the campaign commands need the 'campaign' extra "
                               "(dask[distributed], pyarrow): pip install 'insar_metrology[campaign]'")
    assert not (tmp_path / 'out').exists()


def _imports(path: Path) -> set[str]:
    out = set()
    for n in ast.walk(ast.parse(path.read_text())):
        if isinstance(n, ast.Import):
            out.update(a.name.split('.')[0] for a in n.names)
        elif isinstance(n, ast.ImportFrom) and n.module and not n.level:
            out.add(n.module.split('.')[0])
    return out


def test_only_the_campaign_code_imports_the_extra():
    users = sorted(str(p.relative_to(SRC)) for p in SRC.rglob('*.py') if _imports(p) & set(EXTRA))
    assert users and all(u.startswith('campaign/') for u in users), users
