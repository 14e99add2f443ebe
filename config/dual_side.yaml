# Paper B dual-side geometry (Bao et al. 2024, eqs 1-4): the nominal chain of each side,
#   O -> S -> B_i -> T_i -> A'_i -> A_i        (i = 1: +Y arm, i = 2: -Y arm)
# Mirrors insar_metrology.budget.geometry.DualSideConfig (the defaults there are these values; a
# test checks that they are identical).
#
# Every link: translation_m = child origin in PARENT axes [m] (the paper's T_{parent child}; Table 2:
# "T_SB: 在 S 系下表示的 B 到 S 系的平移矢量", the B-to-S translation expressed in S); angles_xyz_deg =
# child install angles [deg], intrinsic x-y-z, i.e. the paper's R_{parent child} = R_x R_y R_z;
# dcm_child_from_parent = C(az e_z) C(ay e_y) C(ax e_x) with C = core.frames.dcm_from_rotvec.
# reference_yaw_deg (default 0) turns the mounting reference about the parent z axis first.
# translation_error_axes (parent | child) and rotation_error_axes (child | parent | euler): the axes
# in which the link's error DOFs are expressed; euler = the errors perturb the install angles.
#
# Where the numbers come from (docs/budget.md, "Geometry"; issue #12 item 4): the paper gives no
# coordinates, only the 84 sensitivity magnitudes of Tables 3-4 "测量天线臂在 120 m 距离下" (arm at
# 120 m) with "基线测量系统到星本体系三轴角度真值均为 1°" (B-to-S three-axis angles all 1 deg).
# `insar-metrology budget fit --refit --out FILE` fitted every number below except the held ones
# (S-B install angles 1 deg; S at the O origin with zero roll and yaw; no reference yaws), and the six
# conventions (the same on both sides), to ln(|model|/paper) with a soft_l1 loss (f_scale 0.3), the
# 22 entries the paper's text singles out (budget/fit.py ANCHORS) weighted 10x, inside the bounds of
# budget/fit.py parameters(): B-T |Y| 55-65 m (the 120 m arm), T_SB within 3 m, T-A' within 2 m,
# A'-A within 0.5 m, frame tilts within 10 deg (antenna look tilt within 60 deg), S pitch within 5 deg.
# Fitted conventions: translation errors in parent axes (Table 2: T_XY expressed in X), rotation
# errors as errors of the install angles of R = R_x R_y R_z (`euler`, the paper's section-3
# small-angle form).  Rounded to 1e-5 m / 1e-5 deg.  RMS ln-ratio over the 83 nonzero entries
# 0.3623 (84 with the 0.00000 entry read as < 0.5e-5: 0.3601); the hand-derived geometry: 0.8414.
# Result: L = 124.948 m, J = 0.0263 deg.

s_in_o:                      # O -> S: star-sensor reference in the orbit frame; fitted pitch (held: roll, yaw, origin)
  translation_m: [0.0, 0.0, 0.0]
  angles_xyz_deg: [0.0, 1.15126, 0.0]

side1:                       # +Y arm
  s_b:                      # S -> B: measurement device on the body; install angles held at the paper's 1 deg
    translation_m: [0.99869, 0.55942, -0.01238]
    angles_xyz_deg: [1.0, 1.0, 1.0]
    translation_error_axes: parent
    rotation_error_axes: euler
  b_t:                      # B -> T: the arm, what the laser/vision system measures (fitted)
    translation_m: [-1.27705, 61.94183, -3.64022]
    angles_xyz_deg: [-2.12037, -2.68978, -3.12009]
    translation_error_axes: parent
    rotation_error_axes: euler
  t_ap:                     # T -> A': ground-calibrated target to antenna centre, tilted antenna (fitted)
    translation_m: [0.50425, -0.81839, -0.24486]
    angles_xyz_deg: [-33.09052, 0.4716, 1.24773]
    translation_error_axes: parent
    rotation_error_axes: euler
  ap_a:                      # A' -> A: antenna centre offset, translation only (fitted)
    translation_m: [0.00052, 0.1121, -0.06086]

side2:                       # -Y arm
  s_b:                      # S -> B: measurement device on the body; install angles held at the paper's 1 deg
    translation_m: [0.0, -0.485, 0.0]
    angles_xyz_deg: [1.0, 1.0, 1.0]
    translation_error_axes: parent
    rotation_error_axes: euler
  b_t:                      # B -> T: the arm, what the laser/vision system measures (fitted)
    translation_m: [-2.36808, -62.15121, -1.20955]
    angles_xyz_deg: [-0.58371, -3.89819, -1.35696]
    translation_error_axes: parent
    rotation_error_axes: euler
  t_ap:                     # T -> A': ground-calibrated target to antenna centre, tilted antenna (fitted)
    translation_m: [-0.50418, -0.67763, -0.54242]
    angles_xyz_deg: [-45.57174, 1.67914, 0.13177]
    translation_error_axes: parent
    rotation_error_axes: euler
  ap_a:                      # A' -> A: antenna centre offset, translation only (fitted)
    translation_m: [0.00251, 0.13511, 0.01217]
