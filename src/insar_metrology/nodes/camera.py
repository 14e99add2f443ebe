"""
``camera``: the target tracker imaging the three LED markers (paper A eq. 12).

Publishes ``camera/led1``, ``camera/led2``, ``camera/led3`` (``PointStamped``, frame ``att``):
the image point of each marker on the focal plane in ATT axes, ``(x_j, -f, y_j)`` [m], stamped
with the acquisition time.  A marker outside the field of view is not published (a missing
measurement).  Randomness: the ``camera`` stream of ``simulation.seed``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from geometry_msgs.msg import PointStamped

from insar_metrology.nodes.common import LED_TOPICS, run_node, sensor_qos
from insar_metrology.nodes.convert import FRAME_ATT, point_cdr
from insar_metrology.nodes.sensor_base import SensorNode

__all__ = ['CameraNode', 'main']


class CameraNode(SensorNode):
    sensor = 'camera'

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('camera', **kwargs)
        qos = sensor_qos(self.cfg, 'camera')                 # offers the estimator's deadline
        self.pubs = [self.create_publisher(PointStamped, t, qos) for t in LED_TOPICS]
        self.integrity.own_outputs(*self.pubs)
        self.f = self.cfg.camera.focal_length_m
        self.get_logger().info(f'scenario {self.cfg.name}: 3 markers at {self.cfg.camera.rate_hz} Hz, '
                               f'f = {self.f} m, seed {self.cfg.simulation.seed}')

    def publish_measurement(self, t_ns: int, z: np.ndarray, mask: np.ndarray) -> None:
        for j, pub in enumerate(self.pubs):
            if mask[2 * j]:
                pub.publish(point_cdr((z[2 * j], -self.f, z[2 * j + 1]), t_ns, FRAME_ATT))
                self.published += 1


def main(argv: list[str] | None = None) -> int:
    return run_node(CameraNode, 'camera', argv)


if __name__ == '__main__':
    raise SystemExit(main())
