"""
A mode option without its mode is refused, one line, exit 2, nothing run or written (README, the
careless-user pass: as ``bench graph --dual-floor`` without ``--dual``): ``budget fit``'s
``--starts``, ``--seed``, ``--anchor-weight`` without ``--refit``; ``budget allocate``'s
``--rule``, ``--adjust``, ``--tol``, ``--max-iter`` without ``--iterate``.  Given with their mode
they are used; not given, they take the defaults of the function the mode calls (their one home).
"""

from __future__ import annotations

import functools
import json
from types import SimpleNamespace

import pytest

from insar_metrology.budget import fit as F
from insar_metrology.cli import main


def _refused(capsys, *argv: str) -> str:
    """Run the tool in this process: exit 2, nothing on stdout, one line on stderr; that line."""
    rc = main(list(argv))
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert rc == 2 and out == '', (rc, out, err)
    assert len(lines) == 1 and 'Traceback' not in err, err
    return lines[0]


@pytest.mark.parametrize('args, names', [
    (('--starts', '3'), '--starts'),
    (('--seed', '3'), '--seed'),
    (('--anchor-weight', '2'), '--anchor-weight'),
    (('--starts', '5', '--seed', '1', '--anchor-weight', '2'), '--starts, --seed, --anchor-weight'),
    (('--seed', '0'), '--seed'),                        # the default value, given: refused too
])
def test_fit_refit_options_without_refit_are_refused(capsys, tmp_path, args, names):
    out = tmp_path / 'fitted.yaml'
    assert _refused(capsys, 'budget', 'fit', *args, '--out', str(out)) == \
        f'insar-metrology budget fit: error: {names}: only with --refit'
    assert not out.exists()


@pytest.mark.parametrize('args, names', [
    (('--adjust', 'measurement'), '--adjust'),
    (('--tol', '0.05'), '--tol'),
    (('--max-iter', '3'), '--max-iter'),
    (('--rule', 'paper'), '--rule'),
    (('--rule', 'physical'), '--rule'),                 # the default value, given: refused too
    (('--rule', 'paper', '--adjust', 'measurement', '--tol', '0.05', '--max-iter', '3'),
     '--rule, --adjust, --tol, --max-iter'),
])
def test_allocate_iterate_options_without_iterate_are_refused(capsys, tmp_path, args, names):
    out = tmp_path / 'alloc.yaml'
    assert _refused(capsys, 'budget', 'allocate', '--length-req-mm', '1', '--angle-req-arcsec', '2',
                    *args, '--out', str(out)) == \
        f'insar-metrology budget allocate: error: {names}: only with --iterate'
    assert not out.exists()


@pytest.fixture
def fake_fit(monkeypatch):
    """``budget.fit.fit`` replaced (its signature kept: the options' defaults are read from it) by
    one that records its arguments and returns the hand-derived geometry at once."""
    calls: list[dict] = []
    real = F.fit

    @functools.wraps(real)
    def fake(**kwargs):
        calls.append({k: v for k, v in kwargs.items() if k != 'progress'})
        return SimpleNamespace(config=F.HAND_DERIVED, after=F.score(F.HAND_DERIVED), wall_s=0.0)

    monkeypatch.setattr(F, 'fit', fake)
    return calls


def test_fit_refit_options_with_refit_are_used_and_default_to_fits(capsys, fake_fit):
    import inspect

    defaults = {k: p.default for k, p in inspect.signature(F.fit).parameters.items()}
    assert main(['budget', 'fit', '--refit', '--json']) == 0
    note = json.loads(capsys.readouterr().out)['note']
    assert fake_fit[-1] == {'starts': defaults['starts'], 'seed': defaults['seed'],
                            'anchor_weight': defaults['anchor_weight']} == \
        {'starts': 3, 'seed': 0, 'anchor_weight': F.ANCHOR_WEIGHT}
    assert f"{defaults['starts']} random starts (seed {defaults['seed']})" in note
    assert main(['budget', 'fit', '--refit', '--starts', '5', '--seed', '7', '--anchor-weight', '2', '--json']) == 0
    note = json.loads(capsys.readouterr().out)['note']
    assert fake_fit[-1] == {'starts': 5, 'seed': 7, 'anchor_weight': 2.0}
    assert '5 random starts (seed 7), anchor weight 2' in note


def test_allocate_iterate_options_with_iterate_are_used_and_default_to_the_loops(capsys, tmp_path):
    assert main(['budget', 'allocate', '--length-req-mm', '1', '--angle-req-arcsec', '2', '--iterate',
                 '--verify-samples', '20000', '--out', str(tmp_path / 'a.yaml'), '--json']) == 0
    d = json.loads(capsys.readouterr().out)
    assert (d['rule'], d['adjusted_sources'], d['tol']) == ('physical', ['measurement'], 0.02)
    assert main(['budget', 'allocate', '--length-req-mm', '1', '--angle-req-arcsec', '2', '--iterate',
                 '--adjust', 'measurement', '--tol', '0.05', '--max-iter', '30', '--rule', 'paper',
                 '--verify-samples', '20000', '--out', str(tmp_path / 'b.yaml'), '--json']) == 0
    d = json.loads(capsys.readouterr().out)
    assert (d['rule'], d['adjusted_sources'], d['tol']) == ('paper', ['measurement'], 0.05)


@pytest.mark.parametrize('args, names', [
    (('--view-speed', '5'), '--view-speed'),
    (('--view-wait', '3'), '--view-wait'),
    (('--view-speed', '1', '--view-wait', '30'), '--view-speed, --view-wait'),   # the defaults, given
])
def test_replay_view_options_without_a_view_are_refused(capsys, tmp_path, args, names):
    """Refused before the bag is read (here there is none: that would be the error otherwise)."""
    assert _refused(capsys, 'replay', str(tmp_path / 'no_bag'), *args) == \
        f'insar-metrology replay: error: {names}: only with --view'


def test_replay_view_options_with_a_view_are_used_and_default_to_run_replays(capsys, tmp_path, monkeypatch):
    """Given with a view (--view, or --view-mcap that implies it): passed on; not given: not passed,
    so run_replay's defaults (their one home, which --help shows) apply."""
    from insar_metrology.offline import replay as R

    calls: list[dict] = []

    @functools.wraps(R.run_replay)                 # (its signature: the parser reads the defaults there)
    def fake(*args, **kwargs):
        calls.append(kwargs)
        return {}

    monkeypatch.setattr(R, 'run_replay', fake)
    monkeypatch.setattr(R, 'format_replay', lambda m: 'replayed')
    bag = str(tmp_path / 'bag')
    for argv, expected in ((['--view'], {}),
                           (['--view', '--view-speed', '5', '--view-wait', '3'], {'view_speed': 5.0, 'view_wait_s': 3.0}),
                           (['--view-mcap', str(tmp_path / 'v.mcap'), '--view-speed', '0'], {'view_speed': 0.0})):
        assert main(['replay', bag, '--namespace', 'mast', *argv]) == 0
        assert capsys.readouterr().out == 'replayed\n'
        assert {k: v for k, v in calls[-1].items() if k != 'view'} == expected
        assert calls[-1]['view'] is not None
    with pytest.raises(SystemExit):
        main(['replay', '--help'])
    text = ' '.join(capsys.readouterr().out.split())
    assert 'real time (default 1; 0:' in text and 'before playing (default 30)' in text
