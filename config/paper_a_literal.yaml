# Paper A (Wang, Wang, Yang 2010), section 5.1, values as printed, read literally in SI: the
# hand-chosen reading of config/paper_a.yaml before issue #12 (rank 25564 of the 109350 readings of
# `insar-metrology study reading`: its pointing error mu is ~80 times the paper's 3 arcsec, see
# docs/reproduction.md).  config/paper_a.yaml is now the reading the search ranks first.
#
# Kept as a named alternative because it is the stress case of the printed numbers: a position
# random walk of 1 mm and an attitude random walk of 0.01 rad per step, a broad prior (3 mm,
# 0.01 rad, 1 cm), so covariances grow visibly whenever a sensor is silent and a re-initialised
# filter finds the state inside its prior.  The robustness suite (tests/robustness) runs on it.
#
# This file is both a scenario (`insar-metrology simulate|run --config config/paper_a.yaml`) and a
# ROS 2 parameters file (`ros2 run insar_metrology <node> --ros-args --params-file ...`): the
# `/**` block is read by every node, the `estimator` block by the estimator only.
#
# Unit reading (the paper prints no units). Everything is SI except where said:
#   P0, Thr, rho : m^2 for positions, rad^2 for angles, (m/s)^2 / (rad/s)^2 for modal rates,
#                  per 0.05 s step (a discrete-time filter, so Q is per step: noise_spec per_step).
#   omega        : Hz ("of the order of 0.1 Hz"), so w_i = 2 pi f_i in F_i.
#   R            : laser entries 1e-6 m^2 (1 mm, 1 sigma, per axis); camera entries 1e-6 mm^2 on the
#                  focal plane, i.e. 1 um (1e-6 m) centroid noise, with f = 0.5 m (our choice: the
#                  paper gives no focal length).  Read in m^2 the camera entries would be 1 mm on
#                  the focal plane, and the x error would settle near 13 mm instead of the paper's
#                  0.2 mm; this reading gives 0.24 mm (see README, "Paper A unit reading").
# The attitude bias random walk of 1e-4 rad^2 per step (0.01 rad per step) is what the paper
# prints; an exact camera would lose its targets, so this scenario runs the linear model Z = H X + U
# exactly as the paper simulated it.
/**:
  ros__parameters:
    name: paper_a_literal
    simulation:
      duration_s: 100.0        # "simulation time 100 s"
      dt_s: 0.05               # "sampling period 0.05 s"
      measurement_model: linear
      seed: 2010
      settle_s: 20.0
    mast:
      length_m: 60.0
      frequencies_hz: [0.096, 0.127, 0.188, 0.845, 0.851]
      damping: [0.146, 0.176, 0.105, 0.061, 0.010]
      noise_spec: per_step
      thermal_var: [1.0e-6, 1.0e-6, 1.0e-6, 1.0e-4, 1.0e-4, 1.0e-4]       # Thr = diag(1e-6 I3, 1e-4 I3)
      modal_var: [0.0, 1.0e-4, 0.0, 1.0e-4, 0.0, 1.0e-4, 0.0, 1.0e-4, 0.0, 1.0e-4]  # rho = diag(0, 1e-4, ...)
    camera:
      rate_hz: 20.0
      focal_length_m: 0.5
      centroid_sigma_m: 1.0e-6  # R camera entries 1e-6, read in mm^2
      fov_half_angle_rad: 0.1
    laser:
      rate_hz: 20.0
      sigma_m: 1.0e-3           # R laser entries 1e-6 m^2
    initial:
      bias_pos_var_m2: 1.0e-5   # P0 = diag(1e-5 I3, 1e-4 I3, 1e-4 I10)
      bias_att_var_rad2: 1.0e-4
      modal_var: 1.0e-4
      truth_from_prior: true    # the estimate starts at X0 = 0 as in the paper; the truth ~ N(0, P0)
/**/estimator:               # any namespace (/side1/estimator too): rcl's wildcard
  ros__parameters:
    filter:
      kind: kf
