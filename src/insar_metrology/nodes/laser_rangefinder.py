"""
``laser_rangefinder``: the EDM ranging to the corner cube (paper A eq. 6).

Publishes ``laser/reflector`` (``PointStamped``, frame ``edm``: EDM origin, axes parallel to ATT):
the vector ``v`` from the emitter to the corner cube [m], stamped with the acquisition time.
Randomness: the ``laser`` stream of ``simulation.seed``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from geometry_msgs.msg import PointStamped

from insar_metrology.nodes.common import TOPICS, run_node, sensor_qos
from insar_metrology.nodes.convert import FRAME_EDM, point_cdr
from insar_metrology.nodes.sensor_base import SensorNode

__all__ = ['LaserRangefinderNode', 'main']


class LaserRangefinderNode(SensorNode):
    sensor = 'laser'

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('laser_rangefinder', **kwargs)
        self.pub = self.create_publisher(PointStamped, TOPICS['laser'], sensor_qos(self.cfg, 'laser'))
        self.integrity.own_outputs(self.pub)
        self.get_logger().info(f'scenario {self.cfg.name}: laser at {self.cfg.laser.rate_hz} Hz, '
                               f'seed {self.cfg.simulation.seed}')

    def publish_measurement(self, t_ns: int, z: np.ndarray, mask: np.ndarray) -> None:
        self.pub.publish(point_cdr(z.tolist(), t_ns, FRAME_EDM))
        self.published += 1


def main(argv: list[str] | None = None) -> int:
    return run_node(LaserRangefinderNode, 'laser_rangefinder', argv)


if __name__ == '__main__':
    raise SystemExit(main())
