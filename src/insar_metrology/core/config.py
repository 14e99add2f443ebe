"""
Scenario configuration of the metrology simulation and the estimator (paper A).

Every default lives here, once.  YAML files in ``config/`` mirror these dataclasses and are
validated against them by :func:`load_scenario`; the ROS nodes declare their parameters from the
same fields (:func:`insar_metrology.core.configtools.field_specs`).

Units are SI throughout: m, rad, s, Hz; variances in m^2 and rad^2.  Rotation vectors follow
:mod:`insar_metrology.core.frames` (``dcm_b_from_a = dcm_from_rotvec(rotvec_b_from_a)``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from insar_metrology.core.configtools import ConfigError, from_mapping, load_yaml_mapping, spec

if TYPE_CHECKING:
    import numpy as np

Vec3 = tuple[float, float, float]

__all__ = ['GeometryConfig', 'StructuralConfig', 'MastConfig', 'CameraConfig', 'LaserConfig',
           'InitialConfig', 'FilterConfig', 'SimulationConfig', 'GraphConfig', 'ScenarioConfig', 'load_scenario',
           'allowed_inflight_steps', 'sensor_decimation', 'ConfigError',
           'StarSensorConfig', 'CombinerConfig', 'DualSideLiveConfig', 'DualSideScenario', 'is_dual_side_live',
           'load_dual_side_live', 'SIDE_NAME_CHARS', 'STATIC_STREAM', 'static_rng']

_POS = dict(unit='m', length=3)
_ANG = dict(unit='rad', length=3, range=(-3.15, 3.15))


@dataclass(frozen=True)
class GeometryConfig:
    """
    Nominal metrology geometry (paper A, fig. 2): what the estimator believes.

    The nominal baseline ``m``/``M`` is the outboard antenna pose in ICS; the camera view
    ``l``/``L`` is derived from it by inverting eqs (1)-(2).
    """

    m_ics_m: Vec3 = spec((0.0, 60.0, 0.0), **_POS,
                         doc='nominal baseline m: ICS origin -> OCS origin, ICS axes')
    rotvec_ocs_from_ics_rad: Vec3 = spec((0.0, 0.0, 0.0), **_ANG,
                                         doc='nominal baseline attitude M (ICS -> OCS)')
    a_ics_m: Vec3 = spec((0.0, 0.4, 0.3), **_POS,
                         doc='a: ICS origin -> camera (ATT) origin, ICS axes')
    rotvec_att_from_ics_rad: Vec3 = spec((0.0, 0.0, 0.0), **_ANG,
                                         doc='camera mounting A (ICS -> ATT); ATT y is the optical axis')
    d_ocs_m: Vec3 = spec((0.0, -0.5, 0.3), **_POS,
                         doc='d: OCS origin -> LED plate origin, OCS axes')
    rotvec_led_from_ocs_rad: Vec3 = spec((0.0, 0.0, 0.0), **_ANG,
                                         doc='LED plate mounting D (OCS -> LED)')
    q_att_m: Vec3 = spec((0.15, 0.0, 0.0), **_POS,
                         doc='q: camera origin -> laser (EDM) origin, ATT axes')
    u_led_m: Vec3 = spec((0.3, 0.0, -0.1), **_POS,
                         doc='u: LED origin -> corner cube (OCC) origin, LED axes')
    markers_led_m: tuple[float, ...] = spec(
        (-0.5, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, -0.4, 0.5), unit='m', length=9,
        doc='three T-shaped LED markers in LED axes, flat [x1, y1, z1, x2, y2, z2, x3, y3, z3] '
            '(ROS parameters have no nested arrays); the stem marker stands off the plate')


@dataclass(frozen=True)
class StructuralConfig:
    """
    Static structural errors ``[da, alpha, dd, delta]`` of eq. (3): part of the truth, drawn once
    per run (zero-mean normal, 1 sigma per axis), unknown to the estimator.
    """

    sigma_a_m: float = spec(0.0, unit='m', range=(0.0, 1.0), doc='camera position error da')
    sigma_alpha_rad: float = spec(0.0, unit='rad', range=(0.0, 0.1), doc='camera mounting error alpha')
    sigma_d_m: float = spec(0.0, unit='m', range=(0.0, 1.0), doc='LED plate position error dd')
    sigma_delta_rad: float = spec(0.0, unit='rad', range=(0.0, 0.1), doc='LED plate mounting error delta')


@dataclass(frozen=True)
class MastConfig:
    """Mast flexible dynamics (paper A eqs 7-11) and its process noise."""

    length_m: float = spec(60.0, unit='m', range=(0.1, 1000.0),
                           doc='cantilever length for the mode shapes (root at a_root_ics_m, along ICS +y)')
    root_ics_m: Vec3 = spec((0.0, 0.0, 0.0), **_POS, doc='mast root in ICS')
    frequencies_hz: tuple[float, ...] = spec((0.096, 0.127, 0.188, 0.845, 0.851), unit='Hz', length=5,
                                             range=(0.0, 100.0), lo_open=True,
                                             doc='natural frequencies f_i of the five modes '
                                                 '(1st roll, 1st yaw, 2nd roll, 2nd yaw, torsion)')
    damping: tuple[float, ...] = spec((0.146, 0.176, 0.105, 0.061, 0.010), unit='1', length=5,
                                      range=(0.0, 0.999), doc='damping ratios xi_i')
    noise_spec: str = spec('per_step', choices=('per_step', 'continuous'),
                           doc="'per_step': thermal_var/modal_var are the covariance added in one "
                               "nominal step dt_s (paper A); 'continuous': they are white-noise "
                               'spectral densities [unit^2/s], discretised exactly (Van Loan)')
    thermal_var: tuple[float, ...] = spec((1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4), length=6,
                                          range=(0.0, 1.0), unit='m^2, rad^2 (per step or per s)',
                                          doc='Thr: bias random walk of x_p, y_p, z_p, x_a, y_a, z_a')
    modal_var: tuple[float, ...] = spec((0.0, 1e-4) * 5, length=10, range=(0.0, 1.0),
                                        unit='m^2 or rad^2, (m/s)^2 or (rad/s)^2 (per step or per s)',
                                        doc='rho: (amplitude, rate) noise of each mode, in mode order')
    impulse_period_s: float = spec(0.0, unit='s', range=(0.0, 1e6),
                                   doc='thruster impulses u_k every this many s (0: none)')
    impulse_rate: tuple[float, ...] = spec((0.0,) * 5, length=5, range=(-1.0, 1.0),
                                           unit='m/s or rad/s',
                                           doc='modal-rate jump of each mode per impulse (Psi u_k)')
    nonlinear_roll_mode: bool = spec(False, doc='truth only: SRTM-like nonlinear 1st roll mode '
                                                '(amplitude-dependent frequency, Coulomb-like '
                                                'near-linear decay envelope)')
    nonlinear_stiffening: float = spec(0.0, unit='1/m^2', range=(0.0, 1e6),
                                       doc='cubic stiffening of the nonlinear roll mode: '
                                           'omega^2 (1 + k a^2)')
    nonlinear_friction: float = spec(0.0, unit='m/s^2', range=(0.0, 10.0),
                                     doc='Coulomb friction deceleration of the nonlinear roll mode')


@dataclass(frozen=True)
class CameraConfig:
    """Target-tracker camera imaging the three LED markers (paper A eq. 12)."""

    rate_hz: float = spec(20.0, unit='Hz', range=(0.0, 10000.0), lo_open=True, doc='frame rate')
    focal_length_m: float = spec(1.0, unit='m', range=(0.0, 100.0), lo_open=True, doc='focal length f')
    centroid_sigma_m: float = spec(1e-3, unit='m', range=(0.0, 1.0), lo_open=True,
                                   doc='centroid noise on the focal plane, 1 sigma per axis')
    fov_half_angle_rad: float = spec(0.1, unit='rad', range=(0.0, 1.5), lo_open=True,
                                     doc='half-angle of the (circular) field of view about ATT +y')
    frame_id: str = spec('att', doc='frame of the published centroids')


@dataclass(frozen=True)
class LaserConfig:
    """Laser rangefinder (EDM) measuring the corner cube vector v (paper A eq. 6)."""

    rate_hz: float = spec(20.0, unit='Hz', range=(0.0, 10000.0), lo_open=True, doc='sample rate')
    sigma_m: float = spec(1e-3, unit='m', range=(0.0, 1.0), lo_open=True,
                          doc='white noise of v, 1 sigma per axis')
    frame_id: str = spec('att', doc='frame of the published reflector point (ATT axes, eq. 6)')


@dataclass(frozen=True)
class InitialConfig:
    """Initial state and covariance (paper A section 5.1)."""

    bias_pos_var_m2: float = spec(1e-5, unit='m^2', range=(0.0, 1e4), lo_open=True,
                                  doc='P0 of x_p, y_p, z_p')
    bias_pos_axis_weights: Vec3 = spec((1.0, 1.0, 1.0), unit='1', length=3, range=(0.0, 1e6),
                                       doc='per-axis factors on bias_pos_var_m2 (x, y, z), e.g. a '
                                           'static bending prior that is small along the mast')
    bias_att_var_rad2: float = spec(1e-4, unit='rad^2', range=(0.0, 10.0), lo_open=True,
                                    doc='P0 of x_a, y_a, z_a')
    modal_var: float = spec(1e-4, unit='m^2, (m/s)^2, rad^2, (rad/s)^2', range=(0.0, 1e4), lo_open=True,
                            doc='P0 of each modal amplitude and rate')
    truth_from_prior: bool = spec(True, doc='draw the true initial state from N(0, P0) '
                                            '(False: the true initial state is 0, as in paper A)')


@dataclass(frozen=True)
class FilterConfig:
    """Estimator settings."""

    kind: str = spec('kf', choices=('kf', 'ekf'),
                     doc="'kf': paper A's fixed H at the nominal geometry; 'ekf': relinearise at the "
                         'current estimate')
    gate_probability: float = spec(0.9999, unit='1', range=(0.5, 1.0), hi_open=True,
                                   doc='innovation gate: chi^2 quantile of this probability')
    gate_enabled: bool = spec(True, doc='reject innovations outside the chi^2 gate')
    lockout_count: int = spec(10, unit='1', range=(1, 100000),
                              doc='consecutive rejections of one sensor before the lock-out guard acts')
    lockout_action: str = spec('widen', choices=('widen', 'reinit'),
                               doc="'widen': accept the next innovation with the gate widened by "
                                   "lockout_widen; 'reinit': reset the covariance to P0")
    lockout_widen: float = spec(10.0, unit='1', range=(1.0, 1e6), doc='gate widening factor on lock-out')
    process_noise_scale: float = spec(1.0, unit='1', range=(0.0, 1e6), lo_open=True,
                                      doc='filter-side inflation of Q (model-mismatch studies)')
    frequency_scale: float = spec(1.0, unit='1', range=(0.1, 10.0),
                                  doc="filter's modal frequencies = truth * this (mismatch studies)")
    damping_scale: float = spec(1.0, unit='1', range=(0.0, 10.0),
                                doc="filter's damping ratios = truth * this (mismatch studies)")
    # covariance ceilings, applied after every prediction (BaselineEstimator.predict_to): a state
    # whose variance exceeds its ceiling has its row and column of P scaled by
    # sqrt(ceiling / variance), so P stays symmetric positive definite and keeps its correlation
    # coefficients.  A ceiling below the state's P0 is raised to P0 (the prior is never cut).
    max_position_var_m2: float = spec(1.0, unit='m^2', range=(0.0, 1e8), lo_open=True,
                                      doc='covariance ceiling of the position bias x_p, y_p, z_p')
    max_attitude_var_rad2: float = spec(1.0, unit='rad^2', range=(0.0, 1e4), lo_open=True,
                                        doc='covariance ceiling of the attitude bias x_a, y_a, z_a '
                                            '(1 rad^2: beyond it the small-angle model is void)')
    max_modal_var: float = spec(1.0, unit='m^2, (m/s)^2, rad^2, (rad/s)^2', range=(0.0, 1e8),
                                lo_open=True,
                                doc='covariance ceiling of every modal amplitude and rate')
    # fault detection and isolation per sensor (core/faults.py): tests on each sensor's whitened
    # innovation against the prediction; a flagged sensor is excluded until its recovery test passes
    fault_detection: bool = spec(True, doc='run the per-sensor fault tests (CUSUM, windowed NIS, '
                                           'rejection run) and exclude a faulted sensor (with no fault '
                                           'the estimates are those without it; docs/failure_behaviour.md)')
    fault_cusum_k: float = spec(1.0, unit='innovation sigma', range=(0.0, 10.0),
                                doc="drift k of Page's two-sided CUSUM on each whitened component "
                                    '(tuned to a step of 2k)')
    fault_cusum_h: float = spec(8.6, unit='innovation sigma', range=(0.0, 1000.0), lo_open=True,
                                doc='CUSUM threshold h; 8.6 with k = 1: Siegmund ARL0 1.5e8 samples per '
                                    'statistic, < 1 false alarm per 10 h at 20 Hz over the 18 statistics')
    fault_window: int = spec(20, unit='samples', range=(1, 100000),
                             doc='windowed NIS test: number of a sensor\'s last samples summed')
    fault_window_pfa: float = spec(1e-12, unit='1', range=(0.0, 0.5), lo_open=True,
                                   doc='windowed NIS test: chi^2 tail probability of its threshold')
    fault_rollback_window: int = spec(256, unit='measurement sets', range=(0, 100000),
                                      doc='at a fault, the filter is rolled back to the estimated onset, at '
                                          'most this many sets back, and they are fused again without '
                                          'the faulted sensor (0: no roll-back); 256 at 20 Hz: 12.8 s, '
                                          'beyond the matched test\'s delay for a 3-sigma range bias on paper A '
                                          '(83-215 samples)')
    max_lag_s: float = spec(1.0, unit='s', range=(0.0, 60.0),
                            doc='out-of-sequence measurements: a part arriving after its stamp was '
                                'fused, at most this long before the last fused stamp, is fused '
                                'exactly (the filter re-filters from before it); older parts are '
                                'refused and counted (0: every late part is refused)')
    fault_frozen_camera: int = spec(3, unit='samples', range=(0, 100000),
                                    doc='frozen-sensor test: a camera whose raw measurement (every marker) is '
                                        'the same, bit for bit, for this many samples in a row (a driver '
                                        'resending its last frame; noise never repeats) is excluded, whatever '
                                        'the laser (no isolation test: the evidence is certain), the sets since '
                                        'the first of them fused again without it; repeats also restart its '
                                        'recovery test (0 or 1: no test).  Six coordinates: with a quantum of a '
                                        'tenth of the noise sigma, a repeat of all six has probability ~5e-10')
    fault_frozen_laser: int = spec(10, unit='samples', range=(0, 100000),
                                   doc='frozen-sensor test of the laser, as fault_frozen_camera: more samples, '
                                       'as a point from one quantised range repeats far more often (a '
                                       'quantum of a tenth of its sigma: ~0.03 per pair of samples)')
    fault_recovery_window: int = spec(100, unit='samples', range=(1, 10000000),
                                      doc='a faulted sensor is re-admitted after this many consecutive '
                                          'samples inside the gate with no CUSUM / windowed-NIS alarm')
    fault_matched_sigma: float = spec(3.0, unit='innovation sigma', range=(0.0, 100.0),
                                      doc='matched tests (core/faults.py): a CUSUM on the steady innovation '
                                          'signature of a bias on every measurement row the component CUSUMs '
                                          'cannot see at this bias (the filter absorbs it: paper A\'s range), '
                                          'tuned to it (0: no matched tests)')
    fault_prior: float = spec(1e-3, unit='1', range=(0.0, 0.5),
                              doc='prior probability of a bias on a matched test\'s row: the published '
                                  'covariance adds that bias hypothesis weighted by its posterior '
                                  'probability (core/faults.py, "The bias hypothesis in the covariance"; '
                                  '0: the filter\'s own covariance only)')
    fault_onset_prior: float = spec(1e-5, unit='1 per sample', range=(0.0, 1e-3),
                                    doc='prior probability that a bias on a matched test\'s row begins at a '
                                        'given sample: the onset hypotheses over the last 256 fused samples, '
                                        'whose evidence is the bias\'s whole time-varying innovation signature '
                                        '(its transient too), join the bias hypothesis in the published '
                                        'covariance (core/faults.py, "The bias hypothesis in the covariance"; '
                                        '0: the window hypothesis only; with fault_prior 0, none)')
    fault_isolation_pfa: float = spec(1e-3, unit='1', range=(0.0, 0.5), lo_open=True,
                                      doc='isolation: an alarm on one sensor is not isolated (the sensor '
                                          'stays in, unisolated alarm) if the other sensor\'s NIS over its '
                                          'last fault_recovery_window samples before the onset exceeds chi^2 at '
                                          'this tail probability')


@dataclass(frozen=True)
class SimulationConfig:
    """Closed-loop simulation settings."""

    duration_s: float = spec(100.0, unit='s', range=(0.0, 1e7), lo_open=True, doc='simulated time')
    dt_s: float = spec(0.05, unit='s', range=(0.0, 100.0), lo_open=True,
                       doc='sample period of the truth and the nominal filter step')
    measurement_model: str = spec('linear', choices=('linear', 'exact'),
                                  doc="'linear': Z = H X + U (paper A's simulation); 'exact': the "
                                      'truth runs the nonlinear geometry and sensors')
    seed: int = spec(0, unit='1', range=(0, 2**63 - 1), doc='seed of every random generator')
    settle_s: float = spec(20.0, unit='s', range=(0.0, 1e7),
                           doc='metrics are computed on t >= settle_s')


@dataclass(frozen=True)
class GraphConfig:
    """How the ROS 2 node graph runs (nodes only; the core simulation ignores it)."""

    clock: str = spec('accelerated', choices=('accelerated', 'realtime'),
                      doc="'accelerated': mast_dynamics drives /clock as fast as the graph follows "
                          "(nodes use sim time); 'realtime': wall timers at the configured rates")
    max_inflight_steps: int = spec(0, unit='1', range=(0, 100000),
                                   doc='accelerated flow control: mast_dynamics waits until the '
                                       'estimator is at most this many steps behind (0: off)')
    flow_stall_s: float = spec(0.25, unit='s', range=(0.0, 1e6), lo_open=True,
                               doc='accelerated flow control: when no estimate has come for this long '
                                   '(wall time), mast_dynamics steps anyway, so that a dead sensor '
                                   'cannot stop simulated time (the estimator then fuses without it)')
    accel_max_factor: float = spec(0.0, unit='1', range=(0.0, 1e6),
                                   doc='accelerated: cap on the real-time factor (0: unlimited)')
    qos_depth: int = spec(1000, unit='1', range=(1, 1000000), doc='reliable keep-last depth of every topic')
    max_wait_s: float = spec(0.1, unit='s', range=(0.0, 100.0),
                             doc='estimator: longest wait (ROS clock) for the rest of a measurement '
                                 'set before it is fused as it is')
    future_skew_s: float = spec(1.0, unit='s', range=(0.0, 1e6),
                                doc='estimator on a sim clock (clock accelerated): a stamp further than this '
                                    'ahead of its clock is rejected (a bag player may publish /clock more '
                                    'slowly than the data)')
    future_skew_realtime_s: float = spec(0.05, unit='s', range=(0.0, 1e6),
                                         doc='estimator on the system clock (clock realtime): a stamp further '
                                             'than this ahead of its clock is rejected: no acquisition time of a '
                                             'sensor synchronised to it (NTP, PTP: milliseconds); a driver whose '
                                             'clock runs ahead is refused, named, and its sensor goes stale')
    sensor_timeout_s: float = spec(0.25, unit='s', range=(0.0, 1e6), lo_open=True,
                                   doc='estimator: a sensor silent for longer is reported stale (DEGRADED)')
    coast_after_s: float = spec(0.5, unit='s', range=(0.0, 1e6), lo_open=True,
                                doc='estimator: when no measurement set has been fused for longer (ROS '
                                    'clock), publish the prediction to now, stamped now, at the '
                                    'nominal sample rate (state COASTING)')
    deadline_periods: float = spec(2.5, unit='sample periods', range=(0.0, 1e6),
                                   doc='QoS deadline of the sensor topics, in sample periods of the '
                                       'sensor, wall time (0: none); requested by the estimator and '
                                       'offered by the sensors (nodes.common.sensor_qos)')
    min_sample_spacing: float = spec(0.5, unit='sample periods', range=(0.0, 1.0),
                                     doc='estimator: a part stamped closer than this to the previous '
                                         'accepted part of its topic is dropped as an overrun (caps '
                                         'the fused rate of a babbling sensor; 0: off)')
    max_pending_stamps: int = spec(100, unit='1', range=(1, 1000000),
                                   doc='estimator: most stamps waiting for the rest of their set; '
                                       'beyond it the oldest is fused as it is (counted)')
    relock_after_s: float = spec(1.0, unit='s', range=(0.0, 1e6), lo_open=True,
                                 doc='graph integrity: a node locked onto one publisher of an input '
                                     'takes another once the locked one has delivered nothing for '
                                     'this long (node clock; a killed sensor the graph still lists)')
    integrity_hold_s: float = spec(2.0, unit='s', range=(0.0, 1e6),
                                   doc='graph integrity: an input stays flagged (DEGRADED) this long '
                                       'after a sample of a publisher other than the locked one')
    integrity_poll_s: float = spec(0.5, unit='s', range=(0.0, 1e6), lo_open=True,
                                   doc='graph integrity: period of the publisher and node-name '
                                       'listing of every node (wall time)')


@dataclass(frozen=True)
class ScenarioConfig:
    """A whole scenario: one YAML file in ``config/``."""

    name: str = spec('default', doc='scenario name, written into every output')
    geometry: GeometryConfig = spec(GeometryConfig())
    structural: StructuralConfig = spec(StructuralConfig())
    mast: MastConfig = spec(MastConfig())
    camera: CameraConfig = spec(CameraConfig())
    laser: LaserConfig = spec(LaserConfig())
    initial: InitialConfig = spec(InitialConfig())
    filter: FilterConfig = spec(FilterConfig())
    simulation: SimulationConfig = spec(SimulationConfig())
    graph: GraphConfig = spec(GraphConfig())

    def __post_init__(self) -> None:
        if self.simulation.settle_s >= self.simulation.duration_s:
            raise ConfigError(f'simulation.settle_s: {self.simulation.settle_s} must be below '
                              f'simulation.duration_s {self.simulation.duration_s}')
        g, dt = self.graph, self.simulation.dt_s
        if g.clock == 'accelerated' and g.max_inflight_steps * dt > g.max_wait_s * (1 + 1e-9):
            # /clock leads the oldest waiting set by up to max_inflight_steps steps: beyond
            # max_wait_s the estimator would fuse sets before their last parts arrive
            raise ConfigError(
                f'graph.max_inflight_steps: {g.max_inflight_steps} steps of simulation.dt_s {dt} s '
                f'let /clock run {g.max_inflight_steps * dt:g} s ahead of a waiting measurement set, '
                f'more than graph.max_wait_s {g.max_wait_s} s (sets would be fused incomplete); '
                f'use at most {allowed_inflight_steps(self)} steps')


def allowed_inflight_steps(cfg: 'ScenarioConfig') -> int:
    """
    The largest accelerated flow-control window [steps] that the estimator's set assembly allows:
    ``floor(graph.max_wait_s / simulation.dt_s)``, at least 1.
    """
    return max(1, int(cfg.graph.max_wait_s / cfg.simulation.dt_s + 1e-9))


def sensor_decimation(cfg: 'ScenarioConfig') -> dict[str, int]:
    """
    Every how many simulation steps each sensor samples: ``round(1 / (rate_hz * dt_s))``, at least 1
    (``{'camera': n, 'laser': n}``; 1 = every step).  The one rule for the simulation, the sensor
    nodes and the estimator's set assembly.
    """
    dt = cfg.simulation.dt_s
    return {'camera': max(1, int(round(1.0 / (cfg.camera.rate_hz * dt)))),
            'laser': max(1, int(round(1.0 / (cfg.laser.rate_hz * dt))))}


def load_scenario(path: str | Path) -> ScenarioConfig:
    """
    Load and validate ``config/<scenario>.yaml``; errors name the file and the key.

    Two layouts are accepted: a plain mapping of the :class:`ScenarioConfig` keys, or a ROS 2
    parameters file (``--ros-args --params-file``) whose ``/**:`` block and per-node blocks each
    hold ``ros__parameters`` with those keys.  The blocks are merged (``/**`` first); a key given
    two different values by two blocks is an error.
    """
    data = load_yaml_mapping(path)
    kind = _other_kind(data)
    if kind:
        raise ConfigError(f'{path}: {kind}, not a scenario file')
    return from_mapping(ScenarioConfig, ros_params_to_mapping(data, str(path)), source=str(path))


#: top-level keys of a dual-side file that no scenario has (:func:`is_dual_side_live`)
_DUAL_SIDE_ONLY = ('sides', 'star_sensor', 'combiner')


def _other_kind(data: dict) -> str:
    """What else a mapping read as a scenario is, by its top-level keys: '' for a scenario (or unknown)."""
    if any(k in data for k in _DUAL_SIDE_ONLY):
        return 'a dual-side file (top-level ' + ', '.join(k for k in _DUAL_SIDE_ONLY if k in data) + \
            '; `insar-metrology run --config` runs it)'
    if 'scenario' in data and ('dispersions' in data or 'cases' in data):
        return 'a campaign spec (top-level scenario and cases/dispersions; `insar-metrology campaign run` runs it)'
    return ''


def ros_params_to_mapping(data: dict, source: str) -> dict:
    """Merge the ``ros__parameters`` blocks of a ROS 2 parameters file into one nested mapping."""
    blocks = [(k, v) for k, v in data.items() if isinstance(v, dict) and 'ros__parameters' in v]
    if not blocks:
        return data
    if len(blocks) != len(data):
        extra = [k for k in data if k not in dict(blocks)]
        raise ConfigError(f'{source}: {extra[0]}: expected a node block with ros__parameters')
    blocks.sort(key=lambda kv: kv[0] != '/**')
    merged: dict = {}

    def merge(dst: dict, src: dict, prefix: str, node: str) -> None:
        if not isinstance(src, dict):
            raise ConfigError(f'{source}: {node}.ros__parameters{prefix}: expected a mapping')
        for key, value in src.items():
            dotted = f'{prefix}.{key}' if prefix else str(key)
            if isinstance(value, dict):
                if key in dst and not isinstance(dst[key], dict):
                    raise ConfigError(f'{source}: {dotted}: given as a value and as a mapping')
                merge(dst.setdefault(key, {}), value, dotted, node)
            elif key in dst and dst[key] != value:
                raise ConfigError(f'{source}: {dotted}: {node} sets {value!r}, an earlier block '
                                  f'{dst[key]!r}')
            else:
                dst[key] = value

    for node, block in blocks:
        extra = [k for k in block if k != 'ros__parameters']
        if extra:
            raise ConfigError(f'{source}: {node}.{extra[0]}: unknown key (allowed: ros__parameters)')
        merge(merged, block['ros__parameters'] or {}, '', node)
    return merged


# ---------------------------------------------------------------------------------------------
# The live dual-side graph (issue #16): two sides, each a whole ScenarioConfig under its own ROS
# namespace, the star sensor and the combiner's settings.  The side scenarios are the files above;
# what is new is here, once.

_ARCSEC = 4.84813681109536e-06          # [rad] one arcsecond


@dataclass(frozen=True)
class StarSensorConfig:
    """
    The simulated star sensor (``star_sensor`` node): the body attitude ``R_OS`` with white noise.

    ROS parameters ``star_sensor.*`` of the node; in a dual-side file the ``star_sensor:`` block
    (``seed`` and ``rotvec_s_from_o_rad`` are not set there: they come from the file's ``seed`` and
    from the geometry file's ``s_in_o``).
    """

    rate_hz: float = spec(10.0, unit='Hz', range=(0.0, 10000.0), lo_open=True,
                          doc='attitude samples per second (sim time on the accelerated clock)')
    sigma_rad: float = spec(_ARCSEC, unit='rad', range=(0.0, 0.1),
                            doc='attitude noise, 1 sigma per axis: a small turn of S about its own axes '
                                '(isotropic, so the same in O axes)')
    rotvec_s_from_o_rad: Vec3 = spec((0.0, 0.0, 0.0), **_ANG,
                                     doc='true body attitude: dcm_s_from_o = dcm_from_rotvec(this), so '
                                         "paper B's R_OS = dcm_o_from_s is its transpose (the dual-side "
                                         "launcher sets it from the geometry file's s_in_o)")
    seed: int = spec(0, unit='1', range=(0, 2**63 - 1), doc='seed of the attitude noise')


@dataclass(frozen=True)
class CombinerConfig:
    """
    The dual-side combiner's settings (issue #16: the ``baseline_combiner`` node and
    ``budget.live``, whose ``CombinerSettings`` adds the allocation rule; the defaults are here only).
    """

    pair_tolerance_s: float = spec(0.025, unit='s', range=(0.0, 10.0),
                                   doc='two side estimates (and the attitude) are paired only when '
                                       'their stamps differ by at most this')
    stale_after_s: float = spec(0.25, unit='s', range=(0.0, 1e6), lo_open=True,
                                doc='a side (or the attitude) with no new estimate for this long (ROS '
                                    'clock) is stale: DEGRADED naming it')
    requirement_length_m: float = spec(1e-3, unit='m', range=(0.0, 1.0), lo_open=True,
                                       doc='requirement on the baseline length L, at k_sigma')
    requirement_angle_rad: float = spec(2.0 * _ARCSEC, unit='rad', range=(0.0, 0.1), lo_open=True,
                                        doc='requirement on the baseline angle J, at k_sigma (2 arcsec)')
    k_sigma: float = spec(1.6, unit='1', range=(0.0, 100.0), lo_open=True,
                          doc='the requirement holds when k_sigma sigma <= the requirement')
    history_s: float = spec(1.0, unit='s', range=(0.0, 1e6), lo_open=True,
                            doc='samples kept per stream for pairing, behind its newest (>= pair_tolerance_s)')


@dataclass(frozen=True)
class DualSideLiveConfig:
    """
    The typed top level of a dual-side file (``config/dual_side_live.yaml``); its ``sides:`` block
    is read by :func:`load_dual_side_live` (each side: a scenario file and overrides).
    """

    name: str = spec('dual_side_live', doc='scenario name, written into every output')
    seed: int = spec(0, unit='1', range=(0, 2**62),
                     doc='run seed: side i (1, 2, ... in file order) runs simulation.seed = seed + i, '
                         'the star sensor star_sensor.seed = seed, the static errors of the truth '
                         'static_rng(seed) = default_rng(SeedSequence([seed, 16]))')
    geometry: str = spec('dual_side.yaml',
                         doc="paper B's dual-side geometry file (budget.geometry.load_dual_side), "
                             'relative to this file; its s_in_o is the star sensor\'s true attitude')
    star_sensor: StarSensorConfig = spec(StarSensorConfig())
    combiner: CombinerConfig = spec(CombinerConfig())


#: the second word of the static-error draw's seed sequence, ``SeedSequence([seed, STATIC_STREAM])``
#: (16: issue #16's number)
STATIC_STREAM = 16


def static_rng(seed: int) -> np.random.Generator:
    """
    The generator of a dual-side run's static errors (``budget.live.draw_static(composer,
    static_rng(seed))``: the S-B installation, T-A' calibration, A'-A deformation and B-T link
    errors, drawn once per run, in the truth only): ``numpy.random.default_rng(SeedSequence([seed,
    STATIC_STREAM]))`` with ``seed`` the dual-side file's run seed (:attr:`DualSideLiveConfig.seed`).
    The one rule of the live run report (``graph.dual``) and the offline run / ``analyze``
    (``offline.dual``).
    """
    import numpy as np

    return np.random.default_rng(np.random.SeedSequence([int(seed), STATIC_STREAM]))


#: characters of a side name (it is the side's ROS namespace: ``side1`` -> ``/side1``)
SIDE_NAME_CHARS = frozenset('abcdefghijklmnopqrstuvwxyz0123456789_')
#: what every side must share (one clock drives them all)
_SHARED = (('simulation', 'dt_s'), ('simulation', 'duration_s'), ('graph', 'clock'))


@dataclass(frozen=True)
class DualSideScenario:
    """A loaded dual-side file: its typed top level and each side's whole scenario, in file order."""

    config: DualSideLiveConfig
    sides: tuple[tuple[str, ScenarioConfig], ...]
    geometry_path: str
    source: str = ''

    @property
    def side_names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.sides)

    def side(self, name: str) -> ScenarioConfig:
        """The scenario of side ``name``."""
        return dict(self.sides)[name]


def is_dual_side_live(path: str | Path) -> bool:
    """
    Whether ``path`` is a dual-side file rather than a scenario: any of its top-level keys
    ``sides``, ``star_sensor``, ``combiner`` (a malformed ``sides:`` is then reported as such by
    :func:`load_dual_side_live`, not as an unknown scenario key).
    """
    data = load_yaml_mapping(path)
    return any(k in data for k in _DUAL_SIDE_ONLY)


def _merge(dst: dict, src: dict) -> dict:
    for key, value in src.items():
        if isinstance(value, dict) and isinstance(dst.get(key), dict):
            _merge(dst[key], value)
        else:
            dst[key] = value
    return dst


def _side_mapping(path: Path, name: str, block: object) -> dict:
    """The mapping of side ``name``: its ``include`` file (scenario or ROS parameters file) + overrides."""
    source = f'{path}: sides.{name}'
    if not isinstance(block, dict):
        raise ConfigError(f'{source}: expected a mapping with include and scenario overrides')
    block = dict(block)
    include = block.pop('include', None)
    if not isinstance(include, str) or not include:
        raise ConfigError(f'{source}.include: expected the scenario file of the side (relative to {path.name})')
    if isinstance(block.get('simulation'), dict) and 'seed' in block['simulation']:
        raise ConfigError(f'{source}.simulation.seed: derived from the file\'s seed (side i: seed + i); '
                          'set seed at the top level')
    inc = (path.parent / include).resolve()
    return _merge(ros_params_to_mapping(load_yaml_mapping(inc), str(inc)), block)


def load_dual_side_live(path: str | Path, overrides: dict | None = None) -> DualSideScenario:
    """
    Load and validate a dual-side file; errors name the file and the key.

    Layout: the :class:`DualSideLiveConfig` keys, and ``sides:``, a mapping side name ->
    ``{include: <scenario file, relative to this one>, <ScenarioConfig keys>...}``: the side is the
    included scenario with those keys replaced (a deep merge).  Side i (1-based, file order) runs
    ``simulation.seed = seed + i``.  All sides must share ``simulation.dt_s``,
    ``simulation.duration_s`` and ``graph.clock`` (one clock drives the graph).

    :param overrides: dotted keys, typed values, applied before validation: ``seed``,
        ``star_sensor.*``, ``combiner.*`` ... to the top level; ``<side>.<key>`` to one side; any other
        scenario key (``simulation.duration_s``) to every side.
    """
    path = Path(path)
    data = load_yaml_mapping(path)
    if not isinstance(data, dict) or not isinstance(data.get('sides'), dict) or not data['sides']:
        raise ConfigError(f'{path}: sides: expected a mapping of at least one side')
    data = dict(data)
    sides_raw = data.pop('sides')
    for block in ('star_sensor',):
        for key in ('seed', 'rotvec_s_from_o_rad'):
            if isinstance(data.get(block), dict) and key in data[block]:
                raise ConfigError(f'{path}: {block}.{key}: not set here (seed: the file\'s seed; the '
                                  "attitude: the geometry file's s_in_o)")
    sides = {}
    for name, block in sides_raw.items():
        if not isinstance(name, str) or not name or not set(name) <= SIDE_NAME_CHARS or name[0].isdigit():
            raise ConfigError(f'{path}: sides.{name}: a side name is its ROS namespace: lower-case '
                              'letters, digits and _, not starting with a digit')
        sides[name] = _side_mapping(path, name, block)
    top_keys = {f for f in DualSideLiveConfig.__dataclass_fields__}
    for key, value in (overrides or {}).items():
        head, _, rest = key.partition('.')
        targets = ([data] if head in top_keys else [sides[head]] if head in sides and rest
                   else list(sides.values()))
        dotted = rest if head in sides and rest else key
        for target in targets:
            *parts, last = dotted.split('.')
            d = target
            for part in parts:
                if not isinstance(d.get(part, {}), dict):
                    raise ConfigError(f'{path} (overrides): {key}: unknown key')
                d = d.setdefault(part, {})
            d[last] = value
    top = from_mapping(DualSideLiveConfig, data, source=str(path))
    cfgs = []
    for i, (name, mapping) in enumerate(sides.items(), start=1):
        mapping.setdefault('simulation', {})['seed'] = top.seed + i
        cfgs.append((name, from_mapping(ScenarioConfig, mapping, source=f'{path}: sides.{name}')))
    first_name, first = cfgs[0]
    for name, cfg in cfgs[1:]:
        for group, key in _SHARED:
            a, b = getattr(getattr(first, group), key), getattr(getattr(cfg, group), key)
            if a != b:
                raise ConfigError(f'{path}: sides.{name}.{group}.{key}: {b!r}, side {first_name} has {a!r} '
                                  '(one clock drives every side: they must agree)')
    geometry = (path.parent / top.geometry).resolve()
    if not geometry.is_file():
        raise ConfigError(f'{path}: geometry: {top.geometry}: no such file (relative to {path.parent})')
    return DualSideScenario(config=top, sides=tuple(cfgs), geometry_path=str(geometry), source=str(path))
