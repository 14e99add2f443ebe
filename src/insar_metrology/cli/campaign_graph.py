"""
``campaign rerun DIR CASE --graph [--bag BAG]``: one archived case through the ROS 2 graph.

The case's scenario (the campaign's base with the case's drawn dispersions and its seed,
:func:`~insar_metrology.campaign.spec.case_scenario`) is written as a scenario file and run by
:func:`~insar_metrology.graph.launch.run_graph` (the four nodes over DDS, accelerated), recording
the contract topics to ``BAG`` when given, so ``analyze`` and ``replay`` read it like any
recording.  The graph draws its own sensor noise from the case's seed (the nodes' generators, not
the batched simulation's), so its metrics are a second, independent run of the same dispersed
system, reported beside the archived ones; the bit-identical re-run is the core one.

The command lives in ``cli`` because the campaign engine does not import the graph (layering,
``tests/core/test_layering.py``): :func:`insar_metrology.campaign.cli.add_campaign_commands`
receives :func:`case_through_graph` from here.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from insar_metrology.core.config import ScenarioConfig
from insar_metrology.core.configtools import dump_yaml, to_mapping

__all__ = ['case_through_graph']


def case_through_graph(cfg: ScenarioConfig, bag: str | None = None) -> dict:
    """
    Run the case scenario ``cfg`` through the graph (recording to ``bag`` if given).

    :return: the ``run`` summary (:func:`insar_metrology.graph.cli.summary`) and ``bag``.
    """
    from insar_metrology.graph.cli import summary
    from insar_metrology.graph.launch import run_graph

    with tempfile.TemporaryDirectory(prefix='insar_case_') as tmp:
        path = Path(tmp) / f'{cfg.name}_case.yaml'
        path.write_text(dump_yaml(to_mapping(cfg)), encoding='utf-8')
        run = run_graph(str(path), bag=bag)
    out = summary(run)
    out['bag'] = bag
    return out
