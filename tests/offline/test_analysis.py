"""
``analyze``: the metrics of a recorded bag equal those ``run`` computes live, its figures and
report are written, and bad input fails with a message naming the path or the topic.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.ros

pytest.importorskip('rclpy')

from insar_metrology.offline.analysis import (  # noqa: E402
    PLOT_FILES,
    REPORT_FILE,
    add_analysis_commands,
    analyze_bag,
    diagnostics_nis,
)
from insar_metrology.bag import SegmentedBagWriter, TypeResolver, read_messages  # noqa: E402
from insar_metrology.bag.layout import TopicSpec, read_metadata  # noqa: E402
from insar_metrology.metrics import graph_metrics  # noqa: E402
from insar_metrology.offline.replay import RecordingError, load_recording, recorded_config, replay  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / 'config' / 'paper_a.yaml'
PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'


@pytest.fixture(scope='module')
def recorded(recorded_paper_a):
    """The session's live recorded run (tests/conftest.py): ``(GraphRun, bag path)``."""
    return recorded_paper_a


@pytest.fixture(scope='module')
def analysed(recorded, tmp_path_factory):
    _, bag = recorded
    out = tmp_path_factory.mktemp('analysis_out')
    return analyze_bag(bag, out), out


def _parser():
    parser = argparse.ArgumentParser(prog='insar-metrology')
    add_analysis_commands(parser.add_subparsers(dest='command', required=True))
    return parser


def copy_bag(src: Path, dst: Path, drop: set[str]) -> Path:
    """A copy of the bag ``src`` without the topics ``drop`` (same custom_data)."""
    info = read_metadata(src)
    custom = {k: v for k, v in (info.get('custom_data') or {}).items()
              if k not in ('insar_metrology.state', 'insar_metrology.dropped')}
    resolver, handles = TypeResolver(), {}
    with SegmentedBagWriter(dst, custom_data=custom) as writer:
        for m in read_messages(src):
            if m.topic in drop:
                continue
            if m.topic not in handles:
                definition, _ = resolver.resolve(m.msgtype)
                handles[m.topic] = writer.add_topic(TopicSpec(m.topic, m.msgtype, definition.msgdef,
                                                              definition.rihs01))
            writer.write(handles[m.topic], m.stamp_ns, m.data)
    return dst


def _assert_same_metrics(live: dict, got: dict, tol: float = 1e-9) -> None:
    for key, want in live.items():
        have = got[key]
        if isinstance(want, float):
            assert math.isfinite(want), key
            assert have == pytest.approx(want, rel=tol, abs=tol), key
        elif isinstance(want, list) and want and all(isinstance(v, float) for v in want):
            assert all(math.isfinite(v) for v in want), key
            assert have == pytest.approx(want, rel=tol, abs=tol), key
        else:
            assert have == want, key


def test_analysis_metrics_equal_live(recorded, analysed):
    run, _ = recorded
    live = graph_metrics(run)
    m, _ = analysed
    # the bag holds everything the live run published (else the comparison is meaningless)
    assert m['messages']['/baseline'] == 500 and m['messages']['/truth/outboard_pose'] == 500
    assert m['nis_source'] == 'recomputed by replay'
    assert m['steps'] == 500 and m['seed'] == 2010
    _assert_same_metrics(live, m)
    assert m['vs_replay']['max_position_m'] <= 1e-9


def test_analysis_writes_plots_and_report(analysed):
    m, out = analysed
    assert [Path(p).name for p in m['plots']] == list(PLOT_FILES)
    for name in PLOT_FILES:
        data = (out / name).read_bytes()
        assert data[:8] == PNG_SIGNATURE and len(data) > 5000, name
    page = (out / REPORT_FILE).read_text(encoding='utf-8')
    assert m['report'] == str(out / REPORT_FILE)
    assert page.startswith('<!DOCTYPE html>')
    for name in PLOT_FILES:
        assert f'src="{name}"' in page
    for key in ('length_rmse_mm', 'pointing_rmse_arcsec', 'nees_fraction_in_band',
                'nis_fraction_in_band'):
        assert f'<th>{key}</th><td>{m[key]:.6g}</td>' in page
    assert 'seed <b>2010</b>' in page and '<th>seed</th><td>2010</td>' in page
    assert 'process_noise_scale' in page and 'paper_a' in page       # the stored scenario


def test_analyze_cli_json(recorded, analysed, tmp_path, capsys):
    _, bag = recorded
    args = _parser().parse_args(['analyze', str(bag), '--out', str(tmp_path), '--json'])
    assert args.func(args) == 0
    got = json.loads(capsys.readouterr().out)
    m, _ = analysed
    assert got['length_rmse_mm'] == m['length_rmse_mm'] and got['seed'] == 2010
    assert (tmp_path / REPORT_FILE).exists()
    args = _parser().parse_args(['analyze', str(bag), '--out', str(tmp_path)])
    assert args.func(args) == 0
    text = capsys.readouterr().out
    assert f"length RMSE        {m['length_rmse_mm']:.4f} mm" in text


def test_diagnostics_nis_agrees_with_replay(recorded):
    _, bag = recorded
    rec = load_recording(bag)
    diag = diagnostics_nis(rec.diagnostics)
    assert len(diag) >= 20                                   # 1 Hz over 25 s
    replayed = replay(rec, recorded_config(rec)).nis
    for t, (v, d) in diag.items():
        assert replayed[t][1] == d
        assert replayed[t][0] == pytest.approx(v, rel=1e-12)


def test_analysis_falls_back_to_diagnostics_nis(recorded, tmp_path):
    run, bag = recorded
    sensors = {'/camera/led1', '/camera/led2', '/camera/led3', '/laser/reflector'}
    thin = copy_bag(bag, tmp_path / 'thin', sensors)
    m = analyze_bag(thin, plots=False)
    assert m['nis_source'] == 'from the 1 Hz diagnostics'
    live = graph_metrics(run)
    for key in ('length_rmse_mm', 'pointing_rmse_arcsec', 'nees_fraction_in_band'):
        assert m[key] == pytest.approx(live[key], rel=1e-9)
    assert 0.0 <= m['nis_fraction_in_band'] <= 1.0
    assert np.isfinite(m['nis_fraction_in_band'])


def test_analyze_not_a_bag(tmp_path, capsys):
    (tmp_path / 'notes.txt').write_text('not a bag')
    args = _parser().parse_args(['analyze', str(tmp_path)])
    assert args.func(args) == 2
    err = capsys.readouterr().err
    assert f'{tmp_path}: not a rosbag2 bag (no metadata.yaml' in err
    assert 'Traceback' not in err
    args = _parser().parse_args(['analyze', str(tmp_path / 'missing')])
    assert args.func(args) == 2
    assert f'{tmp_path / "missing"}: not a directory' in capsys.readouterr().err


def test_analyze_bag_without_baseline(recorded, tmp_path, capsys):
    _, bag = recorded
    nobase = copy_bag(bag, tmp_path / 'nobase', {'/baseline'})
    args = _parser().parse_args(['analyze', str(nobase)])
    assert args.func(args) == 2
    err = capsys.readouterr().err
    assert str(nobase) in err and 'no /baseline topic' in err and 'Traceback' not in err
    notruth = copy_bag(bag, tmp_path / 'notruth', {'/truth/outboard_pose'})
    with pytest.raises(RecordingError, match='/truth/outboard_pose'):
        analyze_bag(notruth, plots=False)
