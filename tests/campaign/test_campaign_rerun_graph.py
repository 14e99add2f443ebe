"""
``campaign rerun DIR CASE --graph --bag BAG`` (#15 item 6): an archived case through the real
ROS 2 graph (four nodes over DDS) with its drawn dispersions and seed, recorded to a rosbag2
directory that ``bag verify`` accepts and whose stored scenario is the case's; the core re-run
beside it stays bit-identical to the archive.
"""

from __future__ import annotations

import json

import pytest

pytest.importorskip('dask.distributed')
pytest.importorskip('pyarrow')
pytest.importorskip('rclpy')

from insar_metrology.campaign.archive import read_cases  # noqa: E402
from insar_metrology.campaign.run import run_campaign  # noqa: E402
from insar_metrology.campaign.spec import load_campaign  # noqa: E402
from insar_metrology.cli import main  # noqa: E402
from insar_metrology.offline.replay import load_recording, recorded_config  # noqa: E402



@pytest.fixture(scope='module')
def archive(tmp_path_factory, small_spec):
    """3 cases of the small paper_a campaign, 4 s each, on one local worker."""
    d = tmp_path_factory.mktemp('rerun_graph')
    spec = small_spec(d, 3, 4.0)
    out = d / 'archive'
    res = run_campaign(load_campaign(spec), out, workers=1)
    assert (res.ok, res.failed, res.lost) == (3, 0, 0)
    return out


def test_rerun_through_the_graph_records_the_case(archive, tmp_path, capfd):     # fd capture: faulthandler needs a fileno
    bag = tmp_path / 'case1_bag'
    assert main(['campaign', 'rerun', str(archive), '1', '--graph', '--bag', str(bag), '--json']) == 0
    rec = json.loads(capfd.readouterr().out)
    assert rec['identical'] and rec['graph']['bag'] == str(bag)
    g = rec['graph']
    assert g['final_state'] == 'OK'
    assert 0.0 < g['length_rmse_mm'] < 10 * rec['metrics']['length_rmse_mm'] + 1.0
    assert main(['bag', 'verify', str(bag)]) == 0
    # the recording holds the case's scenario: its seed and its drawn dispersions
    cfg = recorded_config(load_recording(bag))
    row = next(r for r in read_cases(archive).to_pylist() if r['index'] == 1)
    assert cfg.simulation.seed == row['seed']
    assert cfg.mast.frequencies_hz[0] == row['param.mast.frequencies_hz[0]']
    assert cfg.laser.sigma_m == row['param.laser.sigma_m']
    assert cfg.filter.frequency_scale == row['param.filter.frequency_scale']


def test_rerun_bag_needs_graph_and_never_overwrites(archive, tmp_path, capsys):
    assert main(['campaign', 'rerun', str(archive), '0', '--bag', str(tmp_path / 'b')]) == 2
    assert ("campaign rerun: --bag needs --graph (a bag records the graph's topics; the core re-run has "
            "none)") in capsys.readouterr().err
    (tmp_path / 'exists').mkdir()
    assert main(['campaign', 'rerun', str(archive), '0', '--graph', '--bag', str(tmp_path / 'exists')]) == 2
    assert f"--bag {tmp_path / 'exists'}: exists (a recording is never overwritten)" in capsys.readouterr().err
