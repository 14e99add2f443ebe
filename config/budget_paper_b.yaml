# Paper B Table 5 error allocation (B1-T1), applied to both B-T links (B1-T1 and B2-T2).
# Values are 3-sigma, as printed; units are in the key names (um: translation in the parent B axes,
# arcsec: rotation of the target frame T in its own axes).  The paper lists only part of its
# allocation ("only part of the results are listed"), so every other link is zero here.
# Sources: calibration = ground calibration residual (systematic); measurement, thermal
# (force/thermal deformation) and drift (long-term drift) are random; all independent normal.
description: paper B Table 5 on both B-T links (3-sigma), other links zero
links:
  b1_t1:
    calibration: {x_um: 50, y_um: 50, z_um: 50, ax_arcsec: 5, ay_arcsec: 5, az_arcsec: 5}
    measurement: {x_um: 300, y_um: 300, z_um: 300, ax_arcsec: 50, ay_arcsec: 50, az_arcsec: 50}
    thermal: {x_um: 100, y_um: 30, z_um: 100, ax_arcsec: 3, ay_arcsec: 10, az_arcsec: 3}
    drift: {x_um: 5, y_um: 10, z_um: 0, ax_arcsec: 0, ay_arcsec: 0, az_arcsec: 0}
  b2_t2:
    calibration: {x_um: 50, y_um: 50, z_um: 50, ax_arcsec: 5, ay_arcsec: 5, az_arcsec: 5}
    measurement: {x_um: 300, y_um: 300, z_um: 300, ax_arcsec: 50, ay_arcsec: 50, az_arcsec: 50}
    thermal: {x_um: 100, y_um: 30, z_um: 100, ax_arcsec: 3, ay_arcsec: 10, az_arcsec: 3}
    drift: {x_um: 5, y_um: 10, z_um: 0, ax_arcsec: 0, ay_arcsec: 0, az_arcsec: 0}
