"""
nodes.common.GridTimer: the calls fall on the grid of the period even when the executor begins
spinning after the first grid instant (an overdue one-shot: rcl runs it at once, off the grid).
"""

from __future__ import annotations

import statistics
import time

PERIOD_NS = 50_000_000


def test_a_one_shot_overdue_when_spinning_begins_waits_for_the_next_grid_instant(ros):
    """
    Regression: the periodic timer started wherever the overdue one-shot ran, so every call
    (and every stamp rounded to the grid) lagged by the spin's start, 14-46 ms in four
    real-time runs of the graph.  Spinning begins half a period past a grid instant: the calls
    fall on the grid (median phase well under a fifth of the period, against half of it).
    """
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from insar_metrology.nodes.common import GridTimer

    ctx = ros.init_context()
    node = Node('grid_probe', context=ctx)
    calls = []
    try:
        timer = GridTimer(node, PERIOD_NS, lambda: calls.append(node.get_clock().now().nanoseconds))
        now = node.get_clock().now().nanoseconds
        time.sleep((PERIOD_NS + PERIOD_NS // 2 - now % PERIOD_NS) * 1e-9)   # past the first instant, mid-period
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        assert ros.spin_until(executor, lambda: len(calls) >= 21, 10.0), len(calls)
        phases = [t % PERIOD_NS for t in calls[1:21]]
        assert timer.retries >= 1
        assert statistics.median(phases) < PERIOD_NS // 5, [p * 1e-6 for p in phases]
        assert len({round(t / PERIOD_NS) for t in calls[:21]}) == 21      # one call per grid instant
    finally:
        node.destroy_node()
        ctx.try_shutdown()
