# Written by `insar-metrology budget allocate`: inverted: length 1.0 mm, angle 2.0 arcsec at 1.6 sigma, equal contribution, margin 0.95, source measurement.
# Linear prediction: 0.6293 mm, 1.2889 arcsec at 1.6 sigma. 3-sigma values, units in the key names.
description: 'inverted: length 1.0 mm, angle 2.0 arcsec at 1.6 sigma, equal contribution, margin 0.95, source measurement'
links:
  b1_t1:
    calibration: {x_um: 50.0, y_um: 50.0, z_um: 50.0, ax_arcsec: 5.0, ay_arcsec: 5.0, az_arcsec: 5.0}
    measurement: {x_um: 1000.0000000000001, y_um: 513.7925404244847, z_um: 621.6836815356668, ax_arcsec: 162.24588223566414,
      ay_arcsec: 276.6055618806691, az_arcsec: 220.9175948906335}
    thermal: {x_um: 100.0, y_um: 30.0, z_um: 100.0, ax_arcsec: 3.0, ay_arcsec: 10.0, az_arcsec: 3.0}
    drift: {x_um: 5.0, y_um: 10.0, z_um: 0.0, ax_arcsec: 0.0, ay_arcsec: 0.0, az_arcsec: 0.0}
  b2_t2:
    calibration: {x_um: 50.0, y_um: 50.0, z_um: 50.0, ax_arcsec: 5.0, ay_arcsec: 5.0, az_arcsec: 5.0}
    measurement: {x_um: 1000.0000000000001, y_um: 513.7925404244847, z_um: 621.6836815356668, ax_arcsec: 158.70458332174852,
      ay_arcsec: 258.61372326458354, az_arcsec: 211.24765932843408}
    thermal: {x_um: 100.0, y_um: 30.0, z_um: 100.0, ax_arcsec: 3.0, ay_arcsec: 10.0, az_arcsec: 3.0}
    drift: {x_um: 5.0, y_um: 10.0, z_um: 0.0, ax_arcsec: 0.0, ay_arcsec: 0.0, az_arcsec: 0.0}
