# Written by `insar-metrology budget allocate`: inverted: length 1.0 mm, angle 2.0 arcsec at 1.6 sigma, equal contribution, margin 0.95, source measurement.
# Linear prediction: 0.6437 mm, 1.2672 arcsec at 1.6 sigma. 3-sigma values, units in the key names.
description: 'inverted: length 1.0 mm, angle 2.0 arcsec at 1.6 sigma, equal contribution, margin 0.95, source measurement'
links:
  b1_t1:
    calibration: {x_um: 50.0, y_um: 50.0, z_um: 50.0, ax_arcsec: 5.0, ay_arcsec: 5.0, az_arcsec: 5.0}
    measurement: {x_um: 1000.0000000000001, y_um: 513.8116549532043, z_um: 621.3427263341079, ax_arcsec: 223.1293961377487,
      ay_arcsec: 250.8199422988965, az_arcsec: 218.57356481246038}
    thermal: {x_um: 100.0, y_um: 30.0, z_um: 100.0, ax_arcsec: 3.0, ay_arcsec: 10.0, az_arcsec: 3.0}
    drift: {x_um: 5.0, y_um: 10.0, z_um: 0.0, ax_arcsec: 0.0, ay_arcsec: 0.0, az_arcsec: 0.0}
  b2_t2:
    calibration: {x_um: 50.0, y_um: 50.0, z_um: 50.0, ax_arcsec: 5.0, ay_arcsec: 5.0, az_arcsec: 5.0}
    measurement: {x_um: 1000.0000000000001, y_um: 513.8116549532043, z_um: 621.3427263341079, ax_arcsec: 159.8630244746808,
      ay_arcsec: 245.0670001652934, az_arcsec: 207.41962185413146}
    thermal: {x_um: 100.0, y_um: 30.0, z_um: 100.0, ax_arcsec: 3.0, ay_arcsec: 10.0, az_arcsec: 3.0}
    drift: {x_um: 5.0, y_um: 10.0, z_um: 0.0, ax_arcsec: 0.0, ay_arcsec: 0.0, az_arcsec: 0.0}
