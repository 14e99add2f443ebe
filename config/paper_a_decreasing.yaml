# Paper A (Wang, Wang, Yang 2010), section 5.1, values as printed, under the reading that the
# search of `insar-metrology study reading` ranks first among the readings whose Fig. 4 x error visibly decreases (docs/reproduction.md; issue #12).
# Written by `insar-metrology study reading --write ...`; do not edit by hand.
#
# This file is both a scenario (`insar-metrology simulate|run --config FILE`) and a ROS 2
# parameters file (`ros2 run insar_metrology <node> --ros-args --params-file FILE`): the `/**`
# block is read by every node, the `estimator` block by the estimator only.  The linear model
# `Z = H X + U` (eq. 16) is what the paper simulated; the exact sensors work under this reading
# too (`--set simulation.measurement_model=exact`).
#
# Reading (the paper prints no units; SI inside):
#   P0  = diag(1e-5 I3, 1e-4 I3, 1e-4 I10): positions in mm^2, attitudes in rad^2,
#         modal states with prefix 1 (bending m, m/s; torsion rad, rad/s)
#   Thr = diag(1e-6 I3, 1e-4 I3): positions m^2, attitudes arcsec^2, per step
#   rho = diag(0, 1e-4, ...): modal rates with prefix micro, per step
#   R   = diag(1e-6 I6, 1e-6 I3): camera in (mm)^2 on the focal plane, f = 0.5 m
#         (the paper gives no focal length: the one free choice); laser in m^2
#   omega in Hz ("of the order of 0.1 Hz"), w_i = 2 pi f_i.
# Rank 61 of 109350 readings (covariance recursion over the paper's 100 s; figures: 3 sigma at
# t = 100 s, largest component): x 0.204 mm (paper ~0.2), length 2.35 mm (~2),
# mu 5.76 arcsec (~3); sigma_x falls by x3.53 from the first update
# and settles (10 %) at 6.35 s; score max|ln ratio| = 0.653.
# 1 sigma at t = 100 s: dm = 0.068, 0.782, 0.068 mm (ICS x, y, z),
# mu = 1.71, 0.811, 1.92 arcsec (OCS x, y, z)
# (the three figures NOT within a factor 1.5; Fig. 4's decrease
# visible: no match).
# No reading of the 109350 matches all three figures within a factor 1.5
# with Fig. 4's decrease visible, under any of the 4 target readings.
# Closest with the decrease visible (rank 61 of the family): P0 mm,rad,1 | Thr m,arcsec /step | rho micro | cam mm f0.5 | laser m:
#   x 0.204 mm, length 2.35 mm, mu 5.76 arcsec (score 0.653).
/**:
  ros__parameters:
    name: paper_a_decreasing
    simulation:
      duration_s: 100.0        # "simulation time 100 s"
      dt_s: 0.05               # "sampling period 0.05 s"
      measurement_model: linear
      seed: 2010
      settle_s: 20.0
    mast:
      length_m: 60.0
      frequencies_hz: [0.096, 0.127, 0.188, 0.845, 0.851]
      damping: [0.146, 0.176, 0.105, 0.061, 0.01]
      noise_spec: per_step
      thermal_var: [1.0e-6, 1.0e-6, 1.0e-6, 2.35044305390979e-15, 2.35044305390979e-15, 2.35044305390979e-15]   # Thr = diag(1e-6 I3, 1e-4 I3)
      modal_var: [0.0, 1.0e-16, 0.0, 1.0e-16, 0.0, 1.0e-16, 0.0, 1.0e-16, 0.0, 1.0e-16]   # rho
    camera:
      rate_hz: 20.0
      focal_length_m: 0.5
      centroid_sigma_m: 1.0e-6   # R camera entries 1e-6 mm^2
      fov_half_angle_rad: 0.1
    laser:
      rate_hz: 20.0
      sigma_m: 0.001             # R laser entries 1e-6 m^2
    initial:
      bias_pos_var_m2: 1.0e-11   # P0 = diag(1e-5 I3, 1e-4 I3, 1e-4 I10)
      bias_att_var_rad2: 0.0001
      modal_var: 0.0001
      truth_from_prior: true   # the estimate starts at X0 = 0 as in the paper; the truth ~ N(0, P0)
/**/estimator:               # any namespace (/side1/estimator too): rcl's wildcard
  ros__parameters:
    filter:
      kind: kf
