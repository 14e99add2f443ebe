"""
Fixtures of the robustness tests (issue #7): a private DDS domain and localhost-only discovery,
set at import, i.e. before any test module calls ``rclpy.init``:

- ``ROS_DOMAIN_ID = 1 + pid % 101``: concurrent test runs on one machine do not see each other
  (the same number as ``tests/nodes/conftest.py`` and ``tests/offline/test_replay.py`` compute);
- ``ROS_AUTOMATIC_DISCOVERY_RANGE = LOCALHOST``: no discovery traffic leaves the machine.

The test rig (an ``EstimatorNode`` fed by a test publisher over real DDS) is in
``robust_harness.py``; the ``rig`` fixture builds one and always tears it down.
"""

from __future__ import annotations

import os
import sys

import pytest

DOMAIN_ID = 1 + os.getpid() % 101
os.environ['ROS_DOMAIN_ID'] = str(DOMAIN_ID)
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
if not os.environ.get('AMENT_PREFIX_PATH'):
    os.environ['AMENT_PREFIX_PATH'] = sys.prefix


@pytest.fixture
def rig():
    """``rig(**kwargs)`` -> :class:`robust_harness.Rig`; every rig made is closed at teardown."""
    pytest.importorskip('rclpy')
    from robust_harness import Rig

    made = []

    def make(**kwargs):
        r = Rig(**kwargs)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()
