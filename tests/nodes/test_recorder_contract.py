"""The recorder's `topics: [contract]` records exactly the topic contract, in its namespace."""

import pytest
import rclpy

from insar_metrology.bag import RecorderConfig
from insar_metrology.nodes.recorder import RecorderNode
from insar_metrology.nodes.topics import load_contract


@pytest.mark.ros
def test_contract_topics_resolved_in_namespace(tmp_path):
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = RecorderNode(RecorderConfig(topics=('contract',), output=str(tmp_path / 'bag')),
                            context=ctx, namespace='/left')
        try:
            expected = sorted(t['name'] if t['name'].startswith('/') else f"/left/{t['name']}"
                              for t in load_contract())
            assert sorted(node._wanted) == expected
            assert '/left/camera/led1' in expected and '/clock' in expected
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
