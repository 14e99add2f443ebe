"""One home per concept: names that several modules need are defined once and imported elsewhere."""

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[2] / 'src' / 'insar_metrology'


def _module_level_definitions(name: str) -> list[str]:
    """Files (relative to the package) that assign ``name`` at module level."""
    out = []
    for path in sorted(SRC.rglob('*.py')):
        tree = ast.parse(path.read_text(encoding='utf-8'), filename=str(path))
        for node in tree.body:
            targets = (node.targets if isinstance(node, ast.Assign)
                       else [node.target] if isinstance(node, ast.AnnAssign) else [])
            if any(isinstance(t, ast.Name) and t.id == name for t in targets):
                out.append(str(path.relative_to(SRC)))
    return out


@pytest.mark.parametrize('name', ['N_STATE', 'N_MODES', 'N_BIAS', 'BIAS_POS', 'BIAS_ATT', 'MODE_AMPLITUDES',
                                  'MODE_RATES'])
def test_the_state_layout_has_one_home(name):
    assert _module_level_definitions(name) == ['core/state.py']


def test_the_state_layout_is_paper_a_eq7():
    from insar_metrology.core import state
    import numpy as np

    idx = np.arange(state.N_STATE)
    assert state.N_STATE == 16
    assert list(idx[state.BIAS_POS]) == [0, 1, 2] and list(idx[state.BIAS_ATT]) == [3, 4, 5]
    assert list(idx[state.MODE_AMPLITUDES]) == [6, 8, 10, 12, 14]
    assert list(idx[state.MODE_RATES]) == [7, 9, 11, 13, 15]
    assert [state.mode_block(i) for i in (0, 4)] == [slice(6, 8), slice(14, 16)]
    with pytest.raises(IndexError, match='mode index 5 outside 0..4'):
        state.mode_amplitude(5)


def test_chi2_bands_are_computed_in_one_module():
    """Every chi^2 quantile of the package comes from core/kalman.py (chi2_band, chi2_band_total, the gate)."""
    users = []
    for path in sorted(SRC.rglob('*.py')):
        tree = ast.parse(path.read_text(encoding='utf-8'))
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and node.attr == 'ppf' and isinstance(node.value, ast.Attribute)
                    and node.value.attr == 'chi2') or (isinstance(node, ast.Attribute) and node.attr == 'ppf'
                                                      and isinstance(node.value, ast.Name) and node.value.id == 'chi2'):
                users.append(str(path.relative_to(SRC)))
    assert sorted(set(users)) == ['core/kalman.py']


def test_chi2_band_total_equals_chi2_band_and_marks_empty_steps():
    import numpy as np
    from insar_metrology.core.kalman import chi2_band, chi2_band_total

    lo, hi = chi2_band_total(np.array([0, 16 * 30, 9]), 30, 0.95)
    assert np.isnan(lo[0]) and np.isnan(hi[0])
    assert (lo[1], hi[1]) == pytest.approx(chi2_band(16, 30, 0.95))
    assert (lo[2] * 30, hi[2] * 30) == pytest.approx((2.7004, 19.0228), abs=1e-4)   # chi^2(9) 2.5 / 97.5 % tabulated


def test_the_cli_registers_every_sub_command():
    """An explicit registry: every sub-command is there (a module that fails to import fails the build)."""
    import argparse

    from insar_metrology.cli import build_parser

    def choices(parser):
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))  # test-only introspection
        return sub.choices

    top = choices(build_parser())
    assert set(top) == {'simulate', 'bench', 'budget', 'bag', 'run', 'study', 'analyze', 'replay', 'campaign'}
    assert set(choices(top['bench'])) == {'filter', 'graph', 'budget', 'campaign'}
    assert {'reading', 'mismatch', 'nonlinear'} <= set(choices(top['study']))
    assert {'sensitivity', 'fit', 'sweep', 'montecarlo', 'covariance', 'allocate'} <= set(choices(top['budget']))


def _docstring_nodes(tree) -> set[int]:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                out.add(id(first.value))
    return out


def test_topic_names_come_from_the_contract_only():
    """No topic name is written in the code: it comes from msgs_spec/topics.yaml (nodes.topics).
    Checked for the names with a path ('camera/led1', ...; 'baseline' and 'diagnostics' are words
    the code also uses otherwise); docstrings may name topics."""
    import yaml

    contract = yaml.safe_load((SRC.parents[1] / 'msgs_spec' / 'topics.yaml').read_text(encoding='utf-8'))
    names = [t['name'] for t in contract['topics'] if '/' in t['name'].strip('/')]
    assert len(names) == 5
    import os

    prefixes = sorted(set(names) | {os.path.commonprefix([n for n in names if n.startswith('camera/')])})
    assert 'camera/led' in prefixes
    found = []
    for path in sorted(SRC.rglob('*.py')):
        tree = ast.parse(path.read_text(encoding='utf-8'))
        docs = _docstring_nodes(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
                if any(p in node.value for p in prefixes):
                    found.append(f'{path.relative_to(SRC)}:{node.lineno}: {node.value!r}')
    assert not found, '\n'.join(found)


def test_the_nodes_use_the_contract_names():
    from insar_metrology.nodes.topics import load_contract, topic_names

    names = topic_names()
    assert names['laser'] == 'laser/reflector' and names['led3'] == 'camera/led3'
    assert sorted(names.values()) == sorted(t['name'] for t in load_contract())


def _function_definitions(name: str) -> list[str]:
    """Files (relative to the package) that define a module-level function ``name``."""
    return [str(p.relative_to(SRC)) for p in sorted(SRC.rglob('*.py'))
            if any(isinstance(n, ast.FunctionDef) and n.name == name
                   for n in ast.parse(p.read_text(encoding='utf-8')).body)]


def test_the_static_draw_seed_has_one_home():
    """The dual-side static errors' seed rule (issue #16): core/config.py, beside the file's ``seed``."""
    from insar_metrology.core.config import STATIC_STREAM, static_rng
    import numpy as np

    assert _module_level_definitions('STATIC_STREAM') == ['core/config.py']
    assert _function_definitions('static_rng') == ['core/config.py'] and STATIC_STREAM == 16
    ref = np.random.default_rng(np.random.SeedSequence([2016, 16])).standard_normal(4)
    assert np.array_equal(static_rng(2016).standard_normal(4), ref)


#: keys only the dual-side figures carry (issue #16): built in metrics.dual_figures and nowhere else
DUAL_FIGURE_KEYS = ('length_k_sigma_empirical_mm', 'angle_k_sigma_empirical_arcsec', 'requirement_holds',
                    'inside_3sigma_fraction_length', 'inside_3sigma_fraction_angle')


def test_the_dual_side_figures_are_computed_in_one_function():
    """A figure key is *made* (a dict literal's key or a ``dict(key=...)`` keyword) in metrics.py only;
    elsewhere it is read (``d['key']``)."""
    makers = set()
    for path in sorted(SRC.rglob('*.py')):
        for node in ast.walk(ast.parse(path.read_text(encoding='utf-8'))):
            keys = []
            if isinstance(node, ast.Dict):
                keys = [k.value for k in node.keys if isinstance(k, ast.Constant)]
            elif isinstance(node, ast.Call):
                keys = [kw.arg for kw in node.keywords]
            elif isinstance(node, ast.Assign):          # out['key'] = ...
                keys = [t.slice.value for t in node.targets
                        if isinstance(t, ast.Subscript) and isinstance(t.slice, ast.Constant)]
            if set(keys) & set(DUAL_FIGURE_KEYS):
                makers.add(str(path.relative_to(SRC)))
    assert makers == {'metrics.py'}
