"""
``star_sensor``: the simulated body attitude ``R_OS`` (issue #16), the third input of the dual-side
combiner besides the two sides' estimates.

Publishes ``attitude/body`` (``sensor_msgs/Imu``, frame ``o``, root namespace) every
``1 / star_sensor.rate_hz`` of its clock: the orientation of the star-sensor frame S in the orbit
frame O, ``quat_from_dcm(R_OS)`` with ``R_OS = dcm_o_from_s`` (paper B), measured with white noise
(a small turn ``theta ~ N(0, sigma^2 I)`` of S about its own axes: ``dcm_s_from_o_meas =
dcm_from_rotvec(theta) dcm_s_from_o``), ``orientation_covariance = sigma^2 I``, and the rates and
accelerations marked not provided (``*_covariance[0] = -1``, REP-145).  Why ``Imu``: it is the
standard message for an orientation with its covariance and the way to say "no rates" (a
``PoseWithCovarianceStamped`` would claim a position; ``QuaternionStamped`` has no covariance);
``msgs_spec/topics.md``.

Schedule: sample k is stamped ``t0 + k / rate_hz`` (k = 1, 2, ...) and published once the clock
has reached it, every due sample in order (a clock that jumps over several periods gets them
all), so the samples and their random draws do not depend on the timer's jitter.  On sim time
(``use_sim_time: true``, the accelerated clock) ``t0 = 0``: the stamps are exact multiples of
the period, like the sides' truth; on the wall clock the timer's calls fall on the grid of the
period (:class:`~insar_metrology.nodes.common.GridTimer`, as the masts' do) and ``t0`` is the
first one, so the stamps are whole periods since the epoch, on the masts' grid.

Settings: the ``star_sensor.*`` parameters (:class:`~insar_metrology.core.config.StarSensorConfig`:
rate, noise, true attitude, seed); the node also declares the scenario parameters (so one
parameters file serves every node, and for ``graph.qos_depth`` and the graph-integrity settings).
Randomness: its own generator, ``default_rng([star_sensor.seed, STREAM])``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import Imu

from insar_metrology.core.config import StarSensorConfig
from insar_metrology.core.configtools import ConfigError, field_specs, from_mapping
from insar_metrology.core.frames import dcm_from_rotvec, quat_from_dcm
from insar_metrology.core.truth import STREAMS
from insar_metrology.nodes.common import BODY_TOPICS, GridTimer, on_grid, reliable_qos, run_node
from insar_metrology.nodes import cdr
from insar_metrology.nodes.integrity import NodeIntegrity
from insar_metrology.nodes.params import ParameterError, _descriptor, _nest, _ros_default, declare_scenario

__all__ = ['StarSensorNode', 'STREAM', 'FRAME_O', 'PREFIX', 'declare_star_sensor', 'main']

STREAM = 100                     # the generator's stream number (core.truth.STREAMS are the sides')
assert STREAM not in STREAMS.values()
FRAME_O = 'o'                    # the orbit frame: header.frame_id of attitude/body
PREFIX = 'star_sensor'           # parameter prefix of StarSensorConfig
_MAX_CATCH_UP = 10_000           # samples published at most in one call (a clock jump beyond: skipped)


def declare_star_sensor(node: Node) -> StarSensorConfig:
    """Declare the ``star_sensor.*`` parameters on ``node`` and return them validated (names the key)."""
    flat = {}
    for name, tp, default, meta in field_specs(StarSensorConfig):
        full = f'{PREFIX}.{name}'
        flat[name] = node.declare_parameter(full, _ros_default(tp, default), _descriptor(full, tp, meta)).value
    try:
        return from_mapping(StarSensorConfig, _nest(flat), source='parameter', prefix=PREFIX)
    except ConfigError as err:
        raise ParameterError(str(err)) from None


class StarSensorNode(Node):
    """The star sensor; see the module docstring."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('star_sensor', **kwargs)
        self.star = declare_star_sensor(self)           # before the scenario: its keys are known then
        self.cfg = declare_scenario(self)
        s = self.star
        self.dcm_s_from_o = dcm_from_rotvec(np.array(s.rotvec_s_from_o_rad))
        self.rng = np.random.default_rng([int(s.seed), STREAM])
        self.period_ns = int(round(1e9 / s.rate_hz))
        self.sim_time = bool(self.get_parameter('use_sim_time').value)
        self.t0_ns: int | None = 0 if self.sim_time else None
        self.k = 0                       # last sample published
        self.published = 0
        self.skipped = 0                 # samples skipped by a clock jump beyond _MAX_CATCH_UP
        self.last_stamp_ns = -1
        self.pub = self.create_publisher(Imu, BODY_TOPICS['attitude_body'], reliable_qos(self.cfg.graph.qos_depth))
        g = self.cfg.graph
        self.integrity = NodeIntegrity(self, relock_after_s=g.relock_after_s, hold_s=g.integrity_hold_s,
                                       poll_s=g.integrity_poll_s, outputs=(self.pub,))
        # after the orientation, the rest of the message's 37 float64 (nodes/cdr.py IMU): the
        # orientation covariance, then the rates and accelerations, not provided (REP-145: -1)
        not_provided = (0.0, 0.0, 0.0, -1.0) + (0.0,) * 8
        self._rest = tuple(float(v) for v in (s.sigma_rad ** 2 * np.eye(3)).ravel()) + not_provided * 2
        self.timer = (self.create_timer(1.0 / s.rate_hz, self._on_timer) if self.sim_time
                      else GridTimer(self, self.period_ns, self._on_timer))
        self.get_logger().info(f'scenario {self.cfg.name}: attitude at {s.rate_hz} Hz, sigma {s.sigma_rad:.3g} rad, '
                               f'{"sim" if self.sim_time else "wall"} clock, seed {s.seed}')

    def destroy_node(self) -> None:
        self.integrity.destroy()
        super().destroy_node()

    def sample(self) -> np.ndarray:
        """The next measured ``R_OS = dcm_o_from_s`` (one draw of the noise), (3, 3)."""
        theta = self.star.sigma_rad * self.rng.standard_normal(3)
        return (dcm_from_rotvec(theta) @ self.dcm_s_from_o).T

    def _on_timer(self) -> None:
        now = self.get_clock().now().nanoseconds
        if self.t0_ns is None:                        # wall clock: the schedule starts at this grid instant
            self.t0_ns = on_grid(now, self.period_ns) - self.period_ns
        due = (now - self.t0_ns) // self.period_ns
        if due - self.k > _MAX_CATCH_UP:
            self.skipped += due - self.k - _MAX_CATCH_UP
            self.k = due - _MAX_CATCH_UP
        for k in range(self.k + 1, due + 1):
            self._publish(self.t0_ns + k * self.period_ns, self.sample())
        self.k = max(self.k, due)

    def _publish(self, t_ns: int, r_os: np.ndarray) -> None:
        self.pub.publish(cdr.IMU.encode(t_ns, FRAME_O, (*(float(v) for v in quat_from_dcm(r_os)), *self._rest)))
        self.published += 1
        self.last_stamp_ns = t_ns


def main(argv: list[str] | None = None) -> int:
    return run_node(StarSensorNode, 'star_sensor', argv)


if __name__ == '__main__':
    raise SystemExit(main())
