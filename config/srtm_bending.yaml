# KF vs EKF under a large static thermal bending of the mast (docs/studies.md, `study nonlinear`).
# The srtm scenario (exact nonlinear measurement model), with two changes:
#   * the camera field of view is widened to 0.2 rad half-angle so the three markers stay in view
#     up to ~2 m of tip deflection (2 m / 60 m = 0.033 rad of line-of-sight shift plus the plate
#     tilt): the study is about the linearisation of H, not about losing targets;
#   * the bending prior below is the study's default amplitude A = 5 cm; `study nonlinear` sweeps A
#     by overriding initial.bias_pos_var_m2 = A^2 and initial.bias_att_var_rad2 = (2 A / L)^2
#     (uniform curvature of a cantilever of length L = 60 m: tip slope = 2 x deflection / L).
# Scenario file and ROS 2 parameters file at once (see config/paper_a.yaml).
# The truth's static bending is drawn from this prior (truth_from_prior), and the thermal random
# walk on top of it is srtm's (0.1 mm/sqrt(s), 2 arcsec/sqrt(s)).
/**:
  ros__parameters:
    name: srtm_bending
    simulation:
      duration_s: 40.0
      dt_s: 0.05
      measurement_model: exact
      seed: 2000
      settle_s: 20.0
    geometry:
      m_ics_m: [0.0, 60.0, 0.0]
      a_ics_m: [0.0, 0.4, 0.3]
      d_ocs_m: [0.0, -0.5, 0.3]
      markers_led_m: [-0.5, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, -0.4, 0.5]
    mast:
      length_m: 60.0
      frequencies_hz: [0.096, 0.127, 0.188, 0.845, 0.851]
      damping: [0.146, 0.176, 0.105, 0.061, 0.010]
      noise_spec: continuous
      thermal_var: [1.0e-8, 1.0e-8, 1.0e-8, 1.0e-10, 1.0e-10, 1.0e-10]
      modal_var: [0.0, 1.0e-8, 0.0, 1.0e-8, 0.0, 1.0e-8, 0.0, 1.0e-8, 0.0, 1.0e-10]
    camera:
      rate_hz: 20.0
      focal_length_m: 0.5
      centroid_sigma_m: 1.94e-6          # 0.8 arcsec x f = 0.5 m, as srtm
      fov_half_angle_rad: 0.2            # widened (srtm: 0.05), see above
    laser:
      rate_hz: 20.0
      sigma_m: 1.0e-3
    initial:
      bias_pos_var_m2: 2.5e-3            # A = 5 cm tip deflection, 1 sigma
      bias_att_var_rad2: 2.778e-6        # (2 A / L)^2 = (1.667e-3 rad)^2
      modal_var: 1.0e-6
      truth_from_prior: true
/**/estimator:               # any namespace (/side1/estimator too): rcl's wildcard
  ros__parameters:
    filter:
      kind: ekf
