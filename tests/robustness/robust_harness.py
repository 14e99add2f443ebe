"""
Test rig of the robustness tests: a real :class:`~insar_metrology.nodes.estimator.EstimatorNode`
fed over real DDS (one process, one ``SingleThreadedExecutor``) by a test publisher that plays a
seeded truth trajectory of paper A (``mast_dynamics`` + sensors, through the core truth models the
sensor nodes use) or whatever bad input a test wants, and drives ``/clock`` (the estimator runs on
sim time unless ``sim_time=False``).  A monitor on the same test node records every ``baseline``
and ``diagnostics`` message the estimator publishes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from insar_metrology.core.config import ScenarioConfig, load_scenario
from insar_metrology.core.configtools import replace_path
from insar_metrology.core.estimator import initial_covariance
from insar_metrology.core.frames import dcm_from_rotvec, rotvec_from_dcm
from insar_metrology.core.geometry import Geometry
from insar_metrology.core.mast import MastModel
from insar_metrology.core.truth import MastTruth, SensorTruth, draw_structural, stream

REPO = Path(__file__).resolve().parents[2]
# the SI-literal reading of paper A: large random walks and a broad prior (see its header)
PAPER_A = REPO / 'config' / 'paper_a_literal.yaml'
T0_NS = 1_000_000_000            # stamp of step 0 (stamps must be > 0)


def scenario(overrides: dict | None = None) -> ScenarioConfig:
    """Paper A read literally (``config/paper_a_literal.yaml``, estimator block included) with dotted-key overrides."""
    cfg = load_scenario(PAPER_A)
    for key, value in (overrides or {}).items():
        cfg = replace_path(cfg, key, value)
    return cfg


@dataclass
class Trajectory:
    """
    A seeded truth and its measurements, steps 0..K (step 0 has no measurement).

    :ivar t_ns: stamps (K+1,) [ns]; :ivar e: true ``[dm (ICS, m); mu (OCS, rad)]`` (K+1, 6);
    :ivar zc: camera focal-plane coordinates (K+1, 6) [m]; :ivar zl: laser vector (K+1, 3) [m].
    """

    cfg: ScenarioConfig
    t_ns: np.ndarray
    e: np.ndarray
    zc: np.ndarray
    zl: np.ndarray

    def pose(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """True ``(m, M)`` at step ``k``."""
        geom = Geometry.from_config(self.cfg.geometry)
        return geom.m + self.e[k, :3], dcm_from_rotvec(self.e[k, 3:]) @ geom.M

    def step_of(self, t_ns: int) -> int:
        return int(round((t_ns - T0_NS) / (self.cfg.simulation.dt_s * 1e9)))


def trajectory(cfg: ScenarioConfig, steps: int, seed: int) -> Trajectory:
    """``steps`` steps of paper A's truth and linear-model measurements, streams of ``seed``."""
    geom = Geometry.from_config(cfg.geometry)
    dt = cfg.simulation.dt_s
    mast = MastModel.from_config(cfg.mast, dt, geom.m, geom.M)
    truth = MastTruth(cfg, mast)
    rng = stream(seed, 'truth')
    X = truth.initial(rng, 1, initial_covariance(cfg))
    sens = SensorTruth(cfg, draw_structural(cfg, geom, stream(seed, 'structural'), 1))
    rc, rl = stream(seed, 'camera'), stream(seed, 'laser')
    e = np.zeros((steps + 1, 6))
    zc = np.zeros((steps + 1, 6))
    zl = np.zeros((steps + 1, 3))
    e[0] = X[0] @ mast.T.T
    for k in range(1, steps + 1):
        X = truth.step(X, k, rng)
        e[k] = X[0] @ mast.T.T
        zc[k] = sens.measure('camera', e[k][None], None, rc)[0][0]
        zl[k] = sens.measure('laser', e[k][None], None, rl)[0][0]
    t_ns = T0_NS + np.arange(steps + 1, dtype=np.int64) * int(round(dt * 1e9))
    return Trajectory(cfg, t_ns, e, zc, zl)


def pose_error(m_hat, M_hat, m, M, M0=None) -> np.ndarray:
    """
    Estimate minus truth in the published covariance's coordinates ``[dm; theta_ics]`` (ICS),
    ``theta_ics = M_hat^T mu``.  With the nominal attitude ``M0`` the attitude error is the
    filter's own (linear, paper A) ``mu_hat - mu`` with ``mu = rotvec(M M0^T)``; without it, the
    rotation between the two attitudes (the same to first order; paper A's random walk reaches
    0.3 rad in a long camera outage, where the two differ by the second-order BCH term).
    """
    if M0 is None:
        return np.concatenate([m_hat - m, -rotvec_from_dcm(M_hat.T @ M)])
    mu_hat, mu = rotvec_from_dcm(M_hat @ M0.T), rotvec_from_dcm(M @ M0.T)
    return np.concatenate([m_hat - m, M_hat.T @ (mu_hat - mu)])


def within_3_sigma(e: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Per-component ``|e_i| <= 3 sqrt(C_ii)`` (the absolute error, not a signed one)."""
    return np.abs(e) <= 3.0 * np.sqrt(np.diag(C))


class Rig:
    """
    :param params: ROS parameter overrides for every node (``{'graph.deadline_periods': 2.5}``).
    :param sim_time: run the estimator on ``/clock`` driven by the rig (else on the wall clock).
    :param executor: ``'single'`` or ``'events'`` (:func:`insar_metrology.graph.launch.make_executor`).
    """

    def __init__(self, params: dict | None = None, sim_time: bool = True, executor: str = 'single') -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PointStamped, PoseWithCovarianceStamped
        from rclpy.node import Node
        from rclpy.parameter import Parameter
        from rosgraph_msgs.msg import Clock

        from insar_metrology.nodes.common import TOPICS, reliable_qos, sensor_qos
        from insar_metrology.nodes.convert import msg_to_baseline

        self._PointStamped, self._Clock = PointStamped, Clock
        args = ['--ros-args', '--params-file', str(PAPER_A)]
        for key, value in (params or {}).items():
            text = str(value).lower() if isinstance(value, bool) else repr(value)
            args += ['-p', f'{key}:={text}']
        self.context = rclpy.Context()
        rclpy.init(args=args, context=self.context,
                   signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self.sim_time = sim_time
        self._sim = [Parameter('use_sim_time', Parameter.Type.BOOL, True)] if sim_time else []
        from insar_metrology.graph.launch import make_executor
        self.executor = make_executor(executor, self.context)
        self.nodes = []
        self.est = None
        self.start_estimator()
        self.cfg = self.est.cfg
        self.feed = Node('robust_feed', context=self.context, parameter_overrides=[])
        self.nodes.append(self.feed)
        self.executor.add_node(self.feed)
        self.led_pubs = []
        self.start_camera()
        self.laser_pub = self.feed.create_publisher(PointStamped, TOPICS['laser'], sensor_qos(self.cfg, 'laser'))
        self.clock_pub = self.feed.create_publisher(Clock, '/clock', 10)
        self.baseline = []            # (stamp_ns, m, M, cov6) of every received estimate
        self.diagnostics = []         # values dict of every received diagnostics message
        qos = reliable_qos(self.cfg.graph.qos_depth)
        self.feed.create_subscription(
            PoseWithCovarianceStamped, TOPICS['baseline'],
            lambda msg: self.baseline.append(msg_to_baseline(msg)), qos)
        self.feed.create_subscription(
            DiagnosticArray, TOPICS['diagnostics'],
            lambda msg: self.diagnostics.extend({kv.key: kv.value for kv in st.values} for st in msg.status),
            qos)
        self.sent = {'camera': 0, 'laser': 0}
        self.f = self.cfg.camera.focal_length_m
        self._msg = PointStamped()
        self.now_ns = 0
        self.wait_matched()

    # ------------------------------------------------------------------ nodes
    def start_estimator(self):
        """Create (or re-create, after :meth:`stop_estimator`) the estimator node."""
        from insar_metrology.nodes.estimator import EstimatorNode

        self.est = EstimatorNode(context=self.context, parameter_overrides=list(self._sim))
        self.nodes.append(self.est)
        self.executor.add_node(self.est)
        self.sent = {'camera': 0, 'laser': 0}
        return self.est

    def start_camera(self) -> None:
        """Create (or re-create, after :meth:`stop_camera`) the camera's three publishers."""
        from geometry_msgs.msg import PointStamped

        from insar_metrology.nodes.common import LED_TOPICS, sensor_qos

        self.led_pubs = [self.feed.create_publisher(PointStamped, t, sensor_qos(self.cfg, 'camera'))
                         for t in LED_TOPICS]

    def stop_camera(self) -> None:
        """The camera goes away: its publishers are destroyed (DDS unmatches them)."""
        for pub in self.led_pubs:
            self.feed.destroy_publisher(pub)
        self.led_pubs = []

    def stop_estimator(self) -> None:
        self.executor.remove_node(self.est)
        self.nodes.remove(self.est)
        self.est.destroy_node()
        self.est = None

    def wait_matched(self, timeout_s: float = 10.0) -> None:
        """Until every feed publisher and the monitor see the estimator (DDS discovery)."""
        pubs = [*self.led_pubs, self.laser_pub]
        ok = self.spin_until(lambda: all(p.get_subscription_count() >= 1 for p in pubs)
                             and self.est.pub.get_subscription_count() >= 1
                             and self.est.diag_pub.get_subscription_count() >= 1, timeout_s)
        assert ok, 'DDS discovery between the rig and the estimator did not complete'
        if self.sim_time:                       # the estimator must hear /clock too
            assert self.spin_until(lambda: self.clock_pub.get_subscription_count() >= 1, timeout_s)

    def close(self) -> None:
        import rclpy
        for n in self.nodes:
            try:
                n.destroy_node()
            except Exception:  # noqa: BLE001
                pass
        self.executor.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown(context=self.context)

    # ------------------------------------------------------------------ spinning
    def spin_until(self, condition, timeout_s: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if condition():
                return True
            self.executor.spin_once(timeout_sec=0.005)
        return condition()

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.005)

    def settle(self, timeout_s: float = 5.0) -> None:
        """Spin until the estimator has received every sensor message sent so far."""
        ok = self.spin_until(lambda: self.est.received['camera'] >= self.sent['camera']
                             and self.est.received['laser'] >= self.sent['laser']
                             and (not self.sim_time or self.est._now_ns() >= self.now_ns), timeout_s)
        assert ok, f'estimator did not receive everything: sent {self.sent}, got {dict(self.est.received)}'
        for _ in range(3):                       # timers due at this clock
            self.executor.spin_once(timeout_sec=0.0)

    # ------------------------------------------------------------------ publishing
    def clock(self, t_ns: int) -> None:
        from insar_metrology.nodes.convert import time_msg
        self.now_ns = int(t_ns)
        self.clock_pub.publish(self._Clock(clock=time_msg(int(t_ns))))

    def send_point(self, sensor: str, j: int, t_ns: int, xyz, frame_id: str | None = None,
                   sec_nanosec: tuple[int, int] | None = None) -> None:
        """Publish one raw ``PointStamped`` on ``camera/led{j+1}`` or ``laser/reflector``."""
        msg = self._msg
        if sec_nanosec is None:
            msg.header.stamp.sec, msg.header.stamp.nanosec = int(t_ns) // 10**9, int(t_ns) % 10**9
        else:
            msg.header.stamp.sec, msg.header.stamp.nanosec = sec_nanosec
        msg.header.frame_id = (('att' if sensor == 'camera' else 'edm') if frame_id is None else frame_id)
        msg.point.x, msg.point.y, msg.point.z = (float(v) for v in xyz)
        (self.led_pubs[j] if sensor == 'camera' else self.laser_pub).publish(msg)
        self.sent[sensor] += 1

    def send_camera(self, t_ns: int, z6, markers=(0, 1, 2)) -> None:
        for j in markers:
            self.send_point('camera', j, t_ns, (z6[2 * j], -self.f, z6[2 * j + 1]))

    def send_laser(self, t_ns: int, v) -> None:
        self.send_point('laser', 0, t_ns, v)

    def step(self, traj: Trajectory, k: int, camera: bool = True, laser: bool = True,
             zc=None, zl=None, settle: bool = True) -> None:
        """Clock to step ``k`` and that step's measurements (or ``zc`` / ``zl`` instead)."""
        t = int(traj.t_ns[k])
        if self.sim_time:
            self.clock(t)
        if camera:
            self.send_camera(t, traj.zc[k] if zc is None else zc)
        if laser:
            self.send_laser(t, traj.zl[k] if zl is None else zl)
        if settle:
            self.settle()

    def run(self, traj: Trajectory, steps, **kwargs) -> None:
        for k in steps:
            self.step(traj, k, **kwargs)

    # ------------------------------------------------------------------ reading
    def values(self) -> dict:
        return self.est.diagnostics_values()

    def states_seen(self) -> list[str]:
        """Every distinct state of the received diagnostics, in order."""
        out = []
        for d in self.diagnostics:
            if not out or out[-1] != d['state']:
                out.append(d['state'])
        return out

    def last_state(self) -> str:
        """The state of the last received diagnostics message ('' before the first)."""
        return self.diagnostics[-1]['state'] if self.diagnostics else ''

    def all_finite(self) -> bool:
        return all(np.all(np.isfinite(m)) and np.all(np.isfinite(M)) and np.all(np.isfinite(C))
                   for _, m, M, C in self.baseline)
