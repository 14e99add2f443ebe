# A physically realistic single mast, SRTM-like (Shuttle Radar Topography Mission, 2000).
# Sources: Duren et al. 1998 (SPIE, metrology of SRTM), Umland & Eisen 2001 (on-orbit structural
# dynamics), Farr et al. 2007 (Rev. Geophys.): a 60 m ADAM mast; an ASTROS target tracker imaging
# 3 LED targets on the outboard antenna (centroid requirement 0.8 arcsec, 1 sigma) and an electronic
# distance meter ranging to a corner cube. Figures without a stated source are our assumptions.
# Scenario file and ROS 2 parameters file at once (see config/paper_a.yaml).
/**:
  ros__parameters:
    name: srtm
    simulation:
      duration_s: 100.0
      dt_s: 0.05
      measurement_model: exact
      seed: 2000
      settle_s: 20.0
    geometry:
      m_ics_m: [0.0, 60.0, 0.0]
      a_ics_m: [0.0, 0.4, 0.3]
      d_ocs_m: [0.0, -0.5, 0.3]
      markers_led_m: [-0.5, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, -0.4, 0.5]   # assumed T layout, ~1 m span
    mast:
      length_m: 60.0                                   # ADAM mast, 60 m (Farr et al. 2007)
      frequencies_hz: [0.096, 0.127, 0.188, 0.845, 0.851]   # paper A's values, from the SRTM references
      damping: [0.146, 0.176, 0.105, 0.061, 0.010]
      noise_spec: continuous
      # thermal drift: 0.1 mm/sqrt(s) position and 2 arcsec/sqrt(s) attitude random walks (assumed)
      thermal_var: [1.0e-8, 1.0e-8, 1.0e-8, 1.0e-10, 1.0e-10, 1.0e-10]
      # modal excitation: rate noise density per mode (assumed; excites mm-level tip motion)
      modal_var: [0.0, 1.0e-8, 0.0, 1.0e-8, 0.0, 1.0e-8, 0.0, 1.0e-8, 0.0, 1.0e-10]
    camera:
      rate_hz: 20.0
      focal_length_m: 0.5                              # assumed
      centroid_sigma_m: 1.94e-6                        # 0.8 arcsec (3.88e-6 rad) x f = 0.5 m (Duren 1998)
      fov_half_angle_rad: 0.05
    laser:
      rate_hz: 20.0
      sigma_m: 1.0e-3                                  # EDM range-class accuracy, 1 mm (assumed)
    initial:
      bias_pos_var_m2: 1.0e-6
      bias_att_var_rad2: 1.0e-8
      modal_var: 1.0e-6
      truth_from_prior: true
/**/estimator:               # any namespace (/side1/estimator too): rcl's wildcard
  ros__parameters:
    filter:
      kind: ekf
