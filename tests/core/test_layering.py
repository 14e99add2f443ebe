"""
The layout is the architecture: every module lives in a subpackage (beyond the ``cli`` entry
point and ``metrics``), and every import between subpackages runs one way, down the layers.

The import graph is read statically from every module's AST, including the imports inside
functions (the lazy ones), so an arrow the wrong way fails here even if no test executes it.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from graphlib import CycleError, TopologicalSorter
from pathlib import Path

import pytest

PKG = 'insar_metrology'
SRC = Path(__file__).resolve().parents[2] / 'src' / PKG

#: What each part of the package may import (besides itself).  Arrows run one way:
#: cli -> (graph, offline, bench) -> (plots) -> (nodes) -> (bag, budget, metrics, view) -> core.
#: ``view`` (the live Foxglove view, no ROS) sits on core: the visualizer node and ``replay --view`` use it.
ALLOWED = {
    'core': set(),
    'bag': {'core'},
    'budget': {'core'},
    'metrics': {'core'},
    'view': {'core'},
    # nodes -> budget: the baseline_combiner node is thin glue over budget.live.Combiner (paper B's
    # chain, ROS-free; issue #16)
    'nodes': {'core', 'bag', 'budget', 'view'},
    'plots': {'core', 'budget'},
    # graph -> budget: the dual-side launcher reads paper B's geometry file (budget.geometry, its one
    # home) for the star sensor's true attitude s_in_o (issue #16)
    'graph': {'core', 'bag', 'budget', 'nodes', 'metrics', 'view'},
    'offline': {'core', 'bag', 'budget', 'nodes', 'metrics', 'plots', 'view'},
    'bench': {'core', 'budget', 'nodes', 'graph', 'view'},
    'campaign': {'core', 'metrics', 'budget', 'plots'},
    'cli': {'core', 'bag', 'budget', 'metrics', 'nodes', 'plots', 'graph', 'offline', 'bench', 'view', 'campaign'},
}
#: The only modules directly under the package (besides ``__init__``).
LOOSE = {'metrics'}
ROS = {'rclpy', 'geometry_msgs', 'std_msgs', 'builtin_interfaces', 'rosidl_runtime_py',
       'diagnostic_msgs', 'rosgraph_msgs', 'rcl_interfaces', 'sensor_msgs'}
#: The parts that never import ROS, not even lazily.
ROS_FREE = ('core', 'budget', 'bag', 'metrics', 'plots', 'offline', 'view', 'campaign')


def _modules() -> dict[str, Path]:
    out = {}
    for p in sorted(SRC.rglob('*.py')):
        parts = p.relative_to(SRC).with_suffix('').parts
        if parts[-1] == '__init__':
            parts = parts[:-1]
        out['.'.join((PKG,) + parts)] = p
    return out


def _imports(mod: str, path: Path) -> set[str]:
    """Every module ``mod`` imports, absolute, including function-level imports."""
    is_pkg = path.name == '__init__.py'
    base = mod.split('.') if is_pkg else mod.split('.')[:-1]
    out = set()
    for n in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(n, ast.Import):
            out.update(a.name for a in n.names)
        elif isinstance(n, ast.ImportFrom):
            if n.level:
                b = base[: len(base) - (n.level - 1)]
                target = '.'.join(b + ([n.module] if n.module else []))
            else:
                target = n.module
            out.add(target)
            out.update(f'{target}.{a.name}' for a in n.names)   # `from pkg import module`
    return out


def _part(mod: str) -> str | None:
    parts = mod.split('.')
    return parts[1] if parts[0] == PKG and len(parts) > 1 else None


def _arrows() -> set[tuple[str, str, str]]:
    mods = _modules()
    arrows = set()
    for mod, path in mods.items():
        src = _part(mod)
        for target in _imports(mod, path):
            dst = _part(target)
            if dst is not None and dst != src and (target in mods or dst in ALLOWED):
                arrows.add((src, dst, f'{mod} -> {target}'))
    return arrows


def test_every_module_is_in_a_declared_part():
    parts = {_part(m) for m in _modules() if _part(m)}
    assert parts == set(ALLOWED) | LOOSE
    loose = {_part(m) for m, p in _modules().items() if _part(m) and p.parent == SRC}
    assert loose == LOOSE


def test_every_subpackage_says_what_it_is_for():
    for part in sorted(set(ALLOWED) - LOOSE):
        doc = ast.get_docstring(ast.parse((SRC / part / '__init__.py').read_text()))
        assert doc, f'{part}/__init__.py has no docstring'
        assert doc.split('\n')[0].strip(), f'{part}/__init__.py: no one-line purpose'


def test_the_layers_are_acyclic():
    try:
        order = list(TopologicalSorter({k: v for k, v in ALLOWED.items()}).static_order())
    except CycleError as err:       # pragma: no cover - the table above is the contract
        pytest.fail(f'the allowed arrows have a cycle: {err}')
    assert order.index('core') == 0 and order[-1] == 'cli'


def test_no_arrow_runs_the_wrong_way():
    wrong = sorted(why for src, dst, why in _arrows() if dst not in ALLOWED.get(src, set()))
    assert wrong == []


def test_the_check_sees_a_wrong_arrow():
    """Negative control: the static walk finds a lazy import inside a function."""
    code = 'def f():\n    from insar_metrology.graph.launch import run_graph\n'
    tmp = SRC.parent / '_probe_layering.py'
    try:
        tmp.write_text(code)
        assert 'insar_metrology.graph.launch' in _imports('insar_metrology.core._probe', tmp)
    finally:
        tmp.unlink()


@pytest.mark.parametrize('part', ROS_FREE)
def test_part_imports_no_ros_even_lazily(part):
    mods = _modules()
    bad = sorted(f'{m} -> {t}' for m, p in mods.items() if _part(m) == part
                 for t in _imports(m, p) if t.split('.')[0] in ROS)
    assert bad == []


def _modules_after_import(module: str) -> set[str]:
    code = (f'import sys, importlib, pkgutil; import {module} as m\n'
            'for info in pkgutil.walk_packages(m.__path__, m.__name__ + "."):\n'
            '    importlib.import_module(info.name)\n'
            'print("\\n".join(sys.modules))')
    out = subprocess.run([sys.executable, '-c', code], check=True, capture_output=True, text=True)
    return set(out.stdout.split())


def test_core_imports_no_ros_at_run_time():
    mods = _modules_after_import('insar_metrology.core')
    assert 'insar_metrology.core.frames' in mods
    assert sorted(m for m in mods if m.split('.')[0] in ROS) == []


def test_budget_imports_no_ros_at_run_time():
    mods = _modules_after_import('insar_metrology.budget')
    assert 'insar_metrology.budget.chain' in mods
    assert sorted(m for m in mods if m.split('.')[0] in ROS) == []
