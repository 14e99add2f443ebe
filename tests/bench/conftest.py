"""
Fixtures of the benchmark tests: ``tests/conftest.py`` already gives the run a private DDS domain
and localhost-only discovery; this adds the ``ament`` prefix (as ``tests/nodes/conftest.py``) and
a minimal ``ros`` fixture (the scenario paths; skipped without rclpy).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

if not os.environ.get('AMENT_PREFIX_PATH'):
    os.environ['AMENT_PREFIX_PATH'] = sys.prefix

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope='session')
def ros():
    """``ros.paper_a``: the scenario file (the test is skipped where rclpy is missing)."""
    pytest.importorskip('rclpy')
    return SimpleNamespace(repo=REPO, paper_a=REPO / 'config' / 'paper_a.yaml')
