"""
``mast_dynamics``: the true mast (paper A eqs 7-11) and the outboard antenna pose.

Publishes ``truth/outboard_pose`` (``PoseStamped``, frame ``ics``) every ``simulation.dt_s`` of
simulated time.  With ``graph.clock: accelerated`` it also drives ``/clock`` (every node then
runs on sim time, ``use_sim_time: true``) and steps as fast as the graph follows
(``graph.max_inflight_steps`` > 0: it waits until the estimator's output is at most that many
steps behind, or until no estimate has come for ``graph.flow_stall_s`` of wall time, so that a
dead sensor cannot stop the simulation); with ``realtime`` it steps on a wall timer whose
calls, and the stamps, fall on the grid of ``dt_s`` (multiples since the epoch:
:class:`~insar_metrology.nodes.common.GridTimer`, so that every sampler of a graph samples at the
same instants), and a
second timer half a period after it computes the next sample ahead (the tick then only stamps
and publishes: the truth's own computation is not part of the sensors' latency).  It stops
publishing after ``simulation.duration_s``.  Randomness: the ``truth`` stream of
``simulation.seed``.
"""

from __future__ import annotations

import struct
import time
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped, PoseStamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg

from insar_metrology.core.estimator import initial_covariance
from insar_metrology.core.frames import dcm_from_rotvec
from insar_metrology.core.geometry import Geometry
from insar_metrology.core.mast import MastModel
from insar_metrology.core.truth import MastTruth, stream
from insar_metrology.nodes.common import TOPICS, GridTimer, on_grid, reliable_qos, run_node
from insar_metrology.nodes.convert import pose_cdr, time_msg
from insar_metrology.nodes.integrity import NodeIntegrity
from insar_metrology.nodes.params import declare_scenario

__all__ = ['MastDynamicsNode', 'main']


class MastDynamicsNode(Node):
    """The truth of one mast; see the module docstring."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('mast_dynamics', **kwargs)
        cfg = self.cfg = declare_scenario(self)
        self.geom = Geometry.from_config(cfg.geometry)
        mast = MastModel.from_config(cfg.mast, cfg.simulation.dt_s, self.geom.m, self.geom.M)
        self.truth = MastTruth(cfg, mast)
        self.T = mast.T
        self.rng = stream(cfg.simulation.seed, 'truth')
        self.X = self.truth.initial(self.rng, 1, initial_covariance(cfg))
        self.k = 0
        self.steps = int(round(cfg.simulation.duration_s / cfg.simulation.dt_s))
        self.dt_ns = int(round(cfg.simulation.dt_s * 1e9))
        self.accelerated = cfg.graph.clock == 'accelerated'
        self.published = 0
        self.skipped = 0                 # real time: samples skipped by late timer calls
        self.computed_ahead = 0          # real time: samples published as _prepare computed them
        self.received_estimates = 0      # from the estimator locked onto (core.integrity)
        self.uncaused_estimates = 0      # of which stamped after the last pose published: not used
        self.done = False
        self.last_stamp_ns = -1          # stamp of the last published pose (no history is kept)
        qos = reliable_qos(cfg.graph.qos_depth)
        self.pub = self.create_publisher(PoseStamped, TOPICS['truth_pose'], qos)
        self.estimate_stamp_ns = -1
        self.blocked = False
        self.stalled_steps = 0           # steps taken by the flow_stall_s escape
        self._progress_s = time.monotonic()  # wall time of the last estimate or step
        self._last_tick_s = self._progress_s    # wall time of the last tick (a process stall restarts the clock)
        g = cfg.graph
        self.integrity = NodeIntegrity(self, relock_after_s=g.relock_after_s, hold_s=g.integrity_hold_s,
                                       poll_s=g.integrity_poll_s, outputs=(self.pub,))
        if self.accelerated:
            self.t0_ns = 0
            self.clock_pub = self.create_publisher(ClockMsg, '/clock', 10)
            self.clock_pub.publish(ClockMsg(clock=time_msg(0)))
            self.integrity.own_outputs(self.clock_pub)
            if cfg.graph.max_inflight_steps > 0:
                # raw: only the stamp is needed (CDR: 4-byte encapsulation, then int32 sec and
                # uint32 nanosec of header.stamp), so the message is not deserialised; only the
                # estimator locked onto is heard (a foreign publisher on baseline is not)
                self.integrity.subscribe(PoseWithCovarianceStamped, TOPICS['baseline'], qos, self._on_estimate)
            period = (cfg.simulation.dt_s / cfg.graph.accel_max_factor
                      if cfg.graph.accel_max_factor > 0 else 2e-4)
            # a steady (wall) clock: this node is the one that advances sim time
            self._stall_gap_s = max(0.5 * cfg.graph.flow_stall_s, 2.0 * period)
            self.timer = self.create_timer(period, self._tick, clock=Clock(clock_type=ClockType.STEADY_TIME))
        else:
            self.t0_ns = None           # set at the first tick
            self.last_ns = None
            self.timer = GridTimer(self, self.dt_ns, self._tick)     # on the grid of dt: as every sampler
            self._phase_timer = None    # arms the _prepare timer half a period after the ticks
        # real time: the next sample (k + 1, at the next stamp of the schedule) computed ahead
        self._ready: tuple | None = None
        self.get_logger().info(
            f'scenario {cfg.name}: {self.steps} steps of {cfg.simulation.dt_s} s, clock '
            f'{cfg.graph.clock}, seed {cfg.simulation.seed}')

    def _tick_end(self) -> None:
        if not self.done:
            self.done = True
            self.get_logger().info(f'finished: {self.published} poses published'
                                   + (f' ({self.skipped} samples skipped by late timer calls)'
                                      if self.skipped else ''))

    def _scheduled_sample(self) -> tuple[int, int]:
        """
        Real time: ``(stamp, steps)`` of this timer call.  The pose is sampled at the instant the
        timer was due (its acquisition time, like a sensor on a hardware trigger): rcl timers keep
        their schedule (no drift) and skip the periods they miss, so consecutive samples are whole
        periods apart and the truth steps by exactly that many nominal steps; a late call's
        delay counts in the latency from the stamp.
        """
        now = self.get_clock().now().nanoseconds
        until = self.timer.time_until_next_call()
        t_ns = now if until is None else now + until - self.dt_ns
        t_ns = on_grid(t_ns, self.dt_ns)  # the timer's calls lag the grid by the one-shot's latency
        if t_ns > now:                    # never a stamp ahead of the clock
            t_ns -= self.dt_ns
        if self.last_ns is None:
            self.t0_ns = self.last_ns = t_ns - self.dt_ns
        n = int(round((t_ns - self.last_ns) / self.dt_ns))
        if n <= 0:                        # a call within the same period: nothing is due
            return t_ns, 0
        t_ns = self.last_ns + n * self.dt_ns
        self.last_ns = t_ns
        return t_ns, n

    def destroy_node(self) -> None:
        self.integrity.destroy()
        super().destroy_node()

    def _on_estimate(self, data: bytes) -> None:
        """
        Flow control: an estimate of the estimator locked onto.  Only a stamp this node has
        published (at most the last one) moves the flow on: an estimate it did not cause (stamped
        ahead of the truth) is counted in ``uncaused_estimates`` and ignored.
        """
        self.received_estimates += 1
        order = '<' if data[1] == 1 else '>'            # CDR_LE / CDR_BE encapsulation
        sec, nanosec = struct.unpack_from(order + 'iI', data, 4)
        t_ns = sec * 1_000_000_000 + nanosec
        if t_ns > self.last_stamp_ns:
            self.uncaused_estimates += 1
            return
        self.estimate_stamp_ns = max(self.estimate_stamp_ns, t_ns)
        self._progress_s = time.monotonic()
        if self.blocked:                 # flow control: step now rather than at the next tick
            self._tick()

    def _pose(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The outboard pose ``(m, M)`` of the mast state X (1, 16) (eq. 8)."""
        e = X[0] @ self.T.T                                 # [dm; mu] = T X
        return self.geom.m + e[:3], dcm_from_rotvec(e[3:]) @ self.geom.M

    def _arm_prepare(self) -> None:
        """One-shot, half a period after the first tick: start the periodic :meth:`_prepare`."""
        self.destroy_timer(self._phase_timer)
        self.create_timer(self.cfg.simulation.dt_s, self._prepare)
        self._prepare()

    def _prepare(self) -> None:
        """
        Real time, half a period after each tick: step the truth to the next sample and encode
        its pose for the next stamp of the schedule, so that the tick only stamps and publishes
        (the truth's own computation is not the sensors' latency; it is the same computation,
        with the same random draws in the same order, as in the tick).
        """
        k = self.k + 1
        if k > self.steps or (self._ready is not None and self._ready[0] == k):
            return
        X = self.truth.step(self.X, k, self.rng)
        m, M = self._pose(X)
        t_ns = self.last_ns + self.dt_ns
        self._ready = (k, X, m, M, t_ns, pose_cdr(m, M, t_ns))

    def _tick(self) -> None:
        if self.k >= self.steps:
            return self._tick_end()
        if self.accelerated and self.cfg.graph.max_inflight_steps > 0 and self.k > 0:
            behind = (self.t0_ns + self.k * self.dt_ns - self.estimate_stamp_ns) // self.dt_ns
            self.blocked = behind > self.cfg.graph.max_inflight_steps
            now = time.monotonic()
            if now - self._last_tick_s > self._stall_gap_s:
                # this process did not run for a while (descheduled, a long callback): the other
                # nodes had no chance either, so the stall clock starts again
                self._progress_s = max(self._progress_s, now)
            self._last_tick_s = now
            if self.blocked:
                if now - self._progress_s <= self.cfg.graph.flow_stall_s:
                    return
                self.stalled_steps += 1          # no estimate for flow_stall_s: step anyway
                if self.stalled_steps == 1:
                    self.get_logger().warning(
                        f'no estimate for {self.cfg.graph.flow_stall_s} s: stepping without flow '
                        'control until estimates come again (a sensor or the estimator is down)')
            self._progress_s = time.monotonic()
        if self.accelerated:
            t_ns = self.t0_ns + (self.k + 1) * self.dt_ns
            n = 1
        else:
            t_ns, n = self._scheduled_sample()
            if n == 0:
                return
            if self.k + n > self.steps:   # the run ends at duration_s: no sample beyond it
                return self._tick_end()
            if self._phase_timer is None:
                self._phase_timer = self.create_timer(0.5 * self.cfg.simulation.dt_s, self._arm_prepare)
        steps = n
        ready, self._ready = self._ready, None
        if ready is not None and ready[0] == self.k + 1:      # step k + 1, computed ahead by _prepare
            _, self.X, m, M, t_ready, data = ready
            self.k += 1
            steps -= 1
            self.computed_ahead += steps == 0 and t_ready == t_ns
        else:
            t_ready = data = None
        for _ in range(steps):           # steps not computed ahead (n > 1: periods the timer missed)
            self.k += 1
            self.X = self.truth.step(self.X, self.k, self.rng)
        if steps:
            m, M = self._pose(self.X)
        if steps or t_ready != t_ns:
            data = pose_cdr(m, M, t_ns)
        self.skipped += n - 1
        if self.accelerated:
            self.clock_pub.publish(ClockMsg(clock=time_msg(t_ns)))
        self.pub.publish(data)
        self.published += 1
        self.last_stamp_ns = t_ns


def main(argv: list[str] | None = None) -> int:
    return run_node(MastDynamicsNode, 'mast_dynamics', argv)


if __name__ == '__main__':
    raise SystemExit(main())
