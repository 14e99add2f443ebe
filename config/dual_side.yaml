# Paper B dual-side geometry (Bao et al. 2024, eqs 1-4): the nominal chain of each side,
#   O -> S -> B_i -> T_i -> A'_i -> A_i        (i = 1: +Y arm, i = 2: -Y arm)
# Mirrors insar_metrology.budget.geometry.DualSideConfig (the defaults there are these values).
#
# Every link: translation_m = child origin in PARENT axes [m] (the paper's T_{parent child});
# angles_xyz_deg = child install angles [deg], intrinsic x-y-z, i.e. the paper's
# R_{parent child} = R_x R_y R_z; dcm_child_from_parent = C(az e_z) C(ay e_y) C(ax e_x)
# with C = core.frames.dcm_from_rotvec.  reference_yaw_deg (default 0) turns the mounting
# reference about the parent z axis before the install angles.
#
# How these numbers were derived (docs/budget.md, "Geometry"): the paper gives no coordinates, so
# the structure was read back from its Tables 3-4 (magnitudes), one table entry per unknown:
#   - L = 124.89 m:  angle/Z-position sensitivity = 1/L = 0.001653 arcsec/um  ->  L = 124.8 m;
#   - B->A lever along Y of 61.13 m (side 1) and 62.75 m (side 2):  S-B Jx angle sensitivity =
#     |lever_y| / L = 0.4896 / 0.5026 arcsec/arcsec;
#   - B->A lever along Z (-3.92 m, -1.83 m) and along X (-0.72 m, -2.93 m) in B axes: the S-B Jx
#     (13.96 / 14.05 um/arcsec) and S-B Jz (11.15 / 6.34 um/arcsec) length sensitivities, with
#     the 1 deg install angles of B turning the baseline direction by 1 deg in B;
#   - T->A lever (0.5, 0.58, 0.32) m and (0.5, -0.42, 0.67) m: the B-T Jx, Jy, Jz entries of both tables;
#   - antenna tilt A' in T of 34.45 deg / -32.54 deg about x: the A'-A Y/Z entries (cos, sin);
#   - A' -> A offset (0, -/+0.039, -0.176) m: the T-A' Jx entries (0.81 um/arcsec, 0.00054 "/");
#   - S pitched 0.98 deg in O: the S-B Jz angle entries (0.0169 / 0.0174 arcsec/arcsec);
#   - B1 offset 1.03 m along X from B2: the S-B X length entry 0.0083 (baseline 1.04 m along X).
# Result: L = 124.891 m, J = 0.0287 deg.

s_in_o:                      # O -> S: star-sensor reference in the orbit frame
  translation_m: [0.0, 0.0, 0.0]
  angles_xyz_deg: [0.0, 0.98, 0.0]

side1:                       # +Y arm
  s_b:                       # S -> B1: measurement device on the body, install angles 1 deg
    translation_m: [1.03, 0.485, 0.0]
    angles_xyz_deg: [1.0, 1.0, 1.0]
  b_t:                       # B1 -> T1: what the laser/vision system measures
    translation_m: [-1.222, 60.55, -4.236]
    angles_xyz_deg: [0.0, 0.0, 0.0]
  t_ap:                      # T1 -> A1': ground-calibrated target to antenna centre (tilted antenna)
    translation_m: [0.5, 0.5126, 0.4872]
    angles_xyz_deg: [34.45, 0.0, 0.0]
  ap_a:                      # A1' -> A1: antenna centre offset (translation only)
    translation_m: [0.0, -0.039, -0.176]

side2:                       # -Y arm
  s_b:
    translation_m: [0.0, -0.485, 0.0]
    angles_xyz_deg: [1.0, 1.0, 1.0]
  b_t:
    translation_m: [-3.43, -62.33, -2.504]
    angles_xyz_deg: [0.0, 0.0, 0.0]
  t_ap:
    translation_m: [0.5, -0.3582, 0.8393]
    angles_xyz_deg: [-32.54, 0.0, 0.0]
  ap_a:
    translation_m: [0.0, 0.039, -0.176]
