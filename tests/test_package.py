"""
Package-wide standards, read from the source: every function fits in a reader's head (at most
80 lines), every public function is annotated, and the package ships ``py.typed`` (PEP 561).
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / 'src' / 'insar_metrology'
MAX_LINES = 80


def _functions():
    for p in sorted(SRC.rglob('*.py')):
        tree = ast.parse(p.read_text(), str(p))
        for n in ast.walk(tree):
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)):
                yield p.relative_to(SRC).as_posix(), n


def _public_api():
    """Module-level public functions and the public methods of public classes."""
    for p in sorted(SRC.rglob('*.py')):
        tree = ast.parse(p.read_text(), str(p))
        for n in tree.body:
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)):
                yield p, '', n
            elif isinstance(n, ast.ClassDef) and not n.name.startswith('_'):
                for m in n.body:
                    if isinstance(m, (ast.FunctionDef, ast.AsyncFunctionDef)):
                        yield p, n.name + '.', m


def test_every_function_is_at_most_80_lines():
    long = {f'{path}:{fn.name}': fn.end_lineno - fn.lineno + 1 for path, fn in _functions()
            if fn.end_lineno - fn.lineno + 1 > MAX_LINES}
    assert long == {}


def test_every_public_function_is_annotated():
    missing = []
    for path, where, fn in _public_api():
        if fn.name.startswith('_') and fn.name not in ('__init__', '__call__'):
            continue
        a = fn.args
        params = a.posonlyargs + a.args + a.kwonlyargs + [x for x in (a.vararg, a.kwarg) if x]
        bare = [x.arg for x in params if x.annotation is None and x.arg not in ('self', 'cls')]
        if bare or (fn.returns is None and fn.name != '__init__'):
            missing.append(f'{path.relative_to(SRC)}:{fn.lineno} {where}{fn.name} {bare}'
                           + (' (return)' if fn.returns is None and fn.name != '__init__' else ''))
    assert missing == []


def test_the_check_sees_a_bare_function(tmp_path):
    """Negative control for the annotation walk."""
    tree = ast.parse('def f(x, y: int):\n    return x\n')
    fn = tree.body[0]
    assert [x.arg for x in fn.args.args if x.annotation is None] == ['x'] and fn.returns is None


def test_package_ships_py_typed():
    assert (SRC / 'py.typed').is_file()
    setup = (SRC.parents[1] / 'setup.py').read_text()
    assert "package_data={PACKAGE: ['py.typed']}" in setup


def test_test_modules_have_unique_basenames():
    """pytest imports test modules by basename (no packages under tests/): two alike break collection."""
    tests = SRC.parents[1] / 'tests'
    names: dict[str, list[str]] = {}
    for p in tests.rglob('*.py'):
        if p.name != 'conftest.py':
            names.setdefault(p.name, []).append(str(p.relative_to(tests)))
    assert {k: v for k, v in names.items() if len(v) > 1} == {}
