"""
Shared glue of the simulated sensors: sample the true outboard pose at the sensor's rate and
publish what the sensor measures (:class:`insar_metrology.core.truth.SensorTruth`).

A real driver replaces a simulated sensor by publishing the same topic with the same frame and
units (``msgs_spec/topics.md``); the estimator never sees the truth.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node

from insar_metrology.core.config import sensor_decimation
from insar_metrology.core.geometry import Geometry
from insar_metrology.core.truth import SensorTruth, draw_structural, pose_error, stream
from insar_metrology.nodes.common import TOPICS, reliable_qos
from insar_metrology.nodes.convert import MeasurementError, cdr_to_pose
from insar_metrology.nodes.integrity import NodeIntegrity
from insar_metrology.nodes.params import declare_scenario


class SensorNode(Node):
    """Base of ``camera`` and ``laser_rangefinder``: ``sensor`` is 'camera' or 'laser'."""

    sensor = ''

    def __init__(self, name: str, **kwargs: Any) -> None:
        super().__init__(name, **kwargs)
        cfg = self.cfg = declare_scenario(self)
        geom = Geometry.from_config(cfg.geometry)
        # the structural errors are the same draw in both sensors (their own stream)
        self.truth = SensorTruth(cfg, draw_structural(cfg, geom, stream(cfg.simulation.seed, 'structural'), 1))
        self.rng = stream(cfg.simulation.seed, self.sensor)
        self.every = sensor_decimation(cfg)[self.sensor]
        self.received = 0
        self.published = 0
        self.rejected = 0
        self.qos = reliable_qos(cfg.graph.qos_depth)
        # graph integrity (nodes.integrity): the truth of the one mast locked onto (a second
        # graph's mast on the domain is not sampled); raw bytes, decoded by convert.cdr_to_pose
        g = cfg.graph
        self.integrity = NodeIntegrity(self, relock_after_s=g.relock_after_s, hold_s=g.integrity_hold_s,
                                       poll_s=g.integrity_poll_s)
        self.integrity.subscribe(PoseStamped, TOPICS['truth_pose'], self.qos, self._on_pose)

    def destroy_node(self) -> None:
        self.integrity.destroy()
        super().destroy_node()

    def _on_pose(self, data: bytes) -> None:
        try:
            t_ns, m, M = cdr_to_pose(data, 'truth pose')
        except MeasurementError as err:
            self.rejected += 1
            self.get_logger().warning(f'rejected truth pose: {err}')
            return
        self.received += 1
        if self.received % self.every:
            return
        e = pose_error(m[None], M[None], self.truth.geom)
        view = self.truth.view(m[None], M[None]) if self.truth.exact else None
        z, mask = self.truth.measure(self.sensor, e, view, self.rng)
        self.publish_measurement(t_ns, z[0], mask[0])

    def publish_measurement(self, t_ns: int, z: np.ndarray, mask: np.ndarray) -> None:
        raise NotImplementedError
