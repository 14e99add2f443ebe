# The topic contract of insar_metrology: every topic of the node graph.
# Machine-readable; tests/nodes/test_graph.py checks the live graph against it, both ways.
# Names are relative (a second mast runs under another namespace, e.g. /left, /right); /clock is
# global. `key` is the name the code uses for the topic (nodes.topics.topic_names: the one home of
# the topic names). Units are SI. QoS: reliable, volatile, keep-last `graph.qos_depth` (default 1000).
# Three lists: `topics`, one side's graph (relative names: in the dual-side graph each side runs
# them under its namespace, /side1/..., /side2/...); `body_topics`, the spacecraft body's, one per
# graph in the root namespace; `dual_side_topics`, what the dual-side launcher adds on the
# accelerated clock (topics.md, "Dual-side graph").  `dual_side_subscribers` (on a side's topic): the
# root-namespace nodes of the dual-side graph that also subscribe it under each side's namespace
# (sim_clock on the accelerated clock only; baseline_combiner).
version: 1
topics:
  - name: truth/outboard_pose
    key: truth_pose
    type: geometry_msgs/msg/PoseStamped
    publisher: mast_dynamics
    subscribers: [camera, laser_rangefinder]
    frame_id: ics
    units: {position: m, orientation: "unit quaternion (x, y, z, w)"}
    rate: simulation.dt_s (20 Hz)
    qos: {reliability: reliable, durability: volatile, history: keep_last, depth: graph.qos_depth}
    description: >-
      Truth: the outboard antenna pose in ICS. position = baseline vector m (ICS origin -> OCS
      origin, ICS axes); orientation = orientation of OCS in ICS (quaternion of M^T). The
      estimator never subscribes to it.
  - name: camera/led1
    key: led1
    type: geometry_msgs/msg/PointStamped
    publisher: camera
    subscribers: [estimator]
    frame_id: att
    units: {point: m}
    rate: camera.rate_hz (20 Hz)
    qos: {reliability: reliable, durability: volatile, history: keep_last, depth: graph.qos_depth,
          deadline: graph.deadline_periods / camera.rate_hz (graph.clock realtime; none if accelerated)}
    description: >-
      Image of LED marker 1 on the focal plane, in ATT axes: (x_1, -f, y_1) with
      [x, y] = -f [l_x / l_y, l_z / l_y] (paper A eq. 12). Not published when the marker is
      outside the field of view.
  - name: camera/led2
    key: led2
    type: geometry_msgs/msg/PointStamped
    publisher: camera
    subscribers: [estimator]
    frame_id: att
    units: {point: m}
    rate: camera.rate_hz (20 Hz)
    qos: {reliability: reliable, durability: volatile, history: keep_last, depth: graph.qos_depth,
          deadline: graph.deadline_periods / camera.rate_hz (graph.clock realtime; none if accelerated)}
    description: Image of LED marker 2 (as camera/led1).
  - name: camera/led3
    key: led3
    type: geometry_msgs/msg/PointStamped
    publisher: camera
    subscribers: [estimator]
    frame_id: att
    units: {point: m}
    rate: camera.rate_hz (20 Hz)
    qos: {reliability: reliable, durability: volatile, history: keep_last, depth: graph.qos_depth,
          deadline: graph.deadline_periods / camera.rate_hz (graph.clock realtime; none if accelerated)}
    description: Image of LED marker 3, the stem of the T (as camera/led1).
  - name: laser/reflector
    key: laser
    type: geometry_msgs/msg/PointStamped
    publisher: laser_rangefinder
    subscribers: [estimator]
    frame_id: edm
    units: {point: m}
    rate: laser.rate_hz (20 Hz)
    qos: {reliability: reliable, durability: volatile, history: keep_last, depth: graph.qos_depth,
          deadline: graph.deadline_periods / laser.rate_hz (graph.clock realtime; none if accelerated)}
    description: >-
      Corner-cube vector v from the EDM emitter to the OCC origin (paper A eq. 6); frame edm has
      its origin at the emitter and axes parallel to ATT.
  - name: baseline
    key: baseline
    type: geometry_msgs/msg/PoseWithCovarianceStamped
    publisher: estimator
    subscribers: [mast_dynamics]
    frame_id: ics
    units: {position: m, orientation: unit quaternion, covariance: "m^2, m rad, rad^2"}
    rate: one per fused measurement set (20 Hz)
    qos: {reliability: reliable, durability: volatile, history: keep_last, depth: graph.qos_depth}
    dual_side_subscribers: [sim_clock, baseline_combiner]
    description: >-
      The estimated baseline: position = m_hat, orientation = orientation of OCS in ICS (M_hat),
      covariance = 6 x 6 row-major in REP-103 order (x, y, z, rot x, rot y, rot z), the rotation
      being a small turn of OCS in ICS axes. Stamp = acquisition time of the fused measurements.
      mast_dynamics subscribes only for accelerated-clock flow control.
  - name: diagnostics
    key: diagnostics
    type: diagnostic_msgs/msg/DiagnosticArray
    publisher: estimator
    subscribers: []
    dual_side_subscribers: [baseline_combiner]
    frame_id: ''
    units: {}
    rate: with every estimate
    qos: {reliability: reliable, durability: volatile, history: keep_last, depth: graph.qos_depth}
    description: >-
      Estimator health: state (INITIALISING, OK, DEGRADED, SAFE), update / gate-rejection /
      invalid-message counts per sensor, last NIS and its dof per sensor, sensor ages [s],
      re-initialisations, safe-state entries, callback errors.
  - name: /clock
    key: clock
    type: rosgraph_msgs/msg/Clock
    publisher: mast_dynamics
    subscribers: [estimator]
    frame_id: ''
    units: {clock: s}
    rate: simulation.dt_s, accelerated clock only
    qos: {reliability: reliable, durability: volatile, history: keep_last, depth: 10}
    clock: accelerated
    description: >-
      Simulated time, driven by mast_dynamics when graph.clock is accelerated. Only the estimator
      needs it (use_sim_time: true); the sensors stamp their data with the truth's stamp.
body_topics:
  - name: attitude/body
    key: attitude_body
    type: sensor_msgs/msg/Imu
    publisher: star_sensor
    subscribers: [baseline_combiner]
    frame_id: o
    units: {orientation: "unit quaternion (x, y, z, w)", orientation_covariance: "rad^2"}
    rate: star_sensor.rate_hz (10 Hz)
    qos: {reliability: reliable, durability: volatile, history: keep_last, depth: graph.qos_depth}
    description: >-
      The body attitude measured by the star sensor: orientation = orientation of the star-sensor
      frame S in the orbit frame O (paper B's R_OS = dcm_o_from_s; quaternion quat_from_dcm(R_OS)),
      with its noise; orientation_covariance = sigma^2 I (row major, rad^2; isotropic, so the same
      about the O and the S axes); angular_velocity_covariance[0] = -1 and
      linear_acceleration_covariance[0] = -1: not provided (REP-145, sensor_msgs/Imu), their
      values zero. header.frame_id = o names the reference frame of the orientation (the only
      data of the message). Stamp = sample time, k / star_sensor.rate_hz on the accelerated clock.
  - name: dual/baseline
    key: dual_baseline
    type: geometry_msgs/msg/PoseWithCovarianceStamped
    publisher: baseline_combiner
    subscribers: []
    frame_id: o
    units: {position: m, orientation: "unit quaternion (identity)", covariance: "m^2 (position block only)"}
    rate: one per paired side1/side2/attitude triple (10 Hz with the 10 Hz star sensor and 20 Hz sides)
    qos: {reliability: reliable, durability: volatile, history: keep_last, depth: graph.qos_depth}
    description: >-
      The dual-side baseline of paper B (issue #16): position = T_A1A2 = T_OA1 - T_OA2 in O axes [m]
      (eqs 1-2), composed from /side1/baseline, /side2/baseline and attitude/body (budget.live.Combiner);
      orientation = identity (0, 0, 0, 1): the baseline is a vector, nothing is estimated about a
      rotation; covariance = 6 x 6 row-major, [0:3, 0:3] the combined position covariance [m^2] (both
      estimators' covariances through the chain's Jacobians, the attitude's, and the static terms of
      the allocation without its B-T measurement column), every other entry 0 (rotation not
      estimated). L = |position| and J = atan(z / hypot(x, y)) (eqs 3-4), their sigma and margins in
      dual/diagnostics. Stamp = the side-1 stamp of the triple; the three stamps lie within
      combiner.pair_tolerance_s. Nothing is published while a side or the attitude is stale.
  - name: dual/diagnostics
    key: dual_diagnostics
    type: diagnostic_msgs/msg/DiagnosticArray
    publisher: baseline_combiner
    subscribers: []
    frame_id: ''
    units: {length_m: m, angle_rad: rad, stamps: ns}
    rate: at every change of state and every combiner.diagnostics_period_s (0.5 s) of the combiner's time (diagnostic_updater style; each output's sigma_L, sigma_J are those of its dual/baseline 3 x 3)
    qos: {reliability: reliable, durability: volatile, history: keep_last, depth: graph.qos_depth}
    description: >-
      One status, name baseline_combiner, level 0 OK (INITIALISING, OK), 1 WARN (DEGRADED, COASTING),
      2 ERROR (SAFE), message = the state; values: state, reason (e.g. 'side1 stale', 'attitude
      stale'), length_m, sigma_length_m, margin_length_m (requirement - k_sigma sigma), angle_rad,
      sigma_angle_rad, margin_angle_rad, k_sigma, requirement_length_m, requirement_angle_rad,
      pair_tolerance_s, stamp_side1_ns, stamp_side2_ns, stamp_attitude_ns (the last output's
      triple; -1 before), published, received_* and rejected_* per input, not_paired_side* (estimates
      of a COASTING or SAFE side estimator, not paired), rejected, callback_errors, and the graph
      integrity values. header.stamp = the last output's stamp (the combiner's time before the
      first). The combiner's time: its node clock, or on the accelerated clock the newest stamp of
      its accepted inputs (combiner.clock stamps).
dual_side_topics:
  - name: clock
    key: side_clock
    type: rosgraph_msgs/msg/Clock
    publisher: mast_dynamics
    subscribers: [sim_clock]
    frame_id: ''
    units: {clock: s}
    rate: simulation.dt_s, accelerated clock only
    qos: {reliability: reliable, durability: volatile, history: keep_last, depth: 10}
    clock: accelerated
    description: >-
      Per side (/side1/clock, ...): the side's mast_dynamics' /clock, remapped by the dual-side
      launcher (-r /clock:=clock) so that only sim_clock drives /clock. The time of the side's
      last truth sample.
  - name: flow
    key: flow
    type: geometry_msgs/msg/PoseWithCovarianceStamped
    publisher: sim_clock
    subscribers: [mast_dynamics]
    frame_id: ics
    units: {position: m, orientation: unit quaternion, covariance: "m^2, m rad, rad^2"}
    rate: one per estimate of the side (20 Hz), accelerated clock only
    qos: {reliability: reliable, durability: volatile, history: keep_last, depth: graph.qos_depth}
    description: >-
      Per side (/side1/flow, ...): the side's own baseline messages, unchanged, forwarded by
      sim_clock once every side's estimator has published up to their stamp (a side silent for
      graph.flow_stall_s of wall time is not waited for). The side's mast_dynamics takes it as its
      flow-control input (-r baseline:=flow), so each mast waits for both sides' estimators.
  - name: /clock
    key: clock
    type: rosgraph_msgs/msg/Clock
    publisher: sim_clock
    subscribers: [estimator, star_sensor]
    frame_id: ''
    units: {clock: s}
    rate: with every step of the side furthest ahead, accelerated clock only
    qos: {reliability: reliable, durability: volatile, history: keep_last, depth: 10}
    clock: accelerated
    description: >-
      The one clock of the dual-side graph: sim_clock publishes the latest of the sides' clocks
      (no side's data are stamped ahead of it), and the flow control keeps the sides within
      graph.max_inflight_steps of the slowest estimator (the launcher's window: one step below
      what graph.max_wait_s allows, for the relay's hop).
