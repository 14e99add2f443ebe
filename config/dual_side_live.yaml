# Paper B in the loop (issue #16): the live dual-side graph.  `insar-metrology run --config FILE`.
#
# Two sides, each paper A's mast, camera, laser and estimator (the existing nodes, unchanged) under
# its own ROS namespace (/side1, /side2), the star sensor, and (phase 2) the baseline combiner, in
# one process.  Not a ROS 2 parameters file: each side's nodes get their side's scenario as typed
# parameters from the launcher (graph/launch.py); started one by one (`ros2 run ... -r __ns:=/side1`)
# they take the side's scenario file as --params-file (msgs_spec/topics.md, "Dual-side graph").
#
# Layout (validated by core.config.load_dual_side_live; the defaults are core.config's
# DualSideLiveConfig, StarSensorConfig and CombinerConfig):
#   sides.<name>.include   the side's scenario file, relative to this file (a scenario or a ROS 2
#                          parameters file); the side's other keys replace the included ones
#                          (a deep merge). The name is the namespace.  Included, not copied:
#                          paper_a.yaml stays the one home of paper A's values.
#   seed                   side i (1-based, file order) runs simulation.seed = seed + i, so the
#                          two sides' truths and noises are independent; the star sensor's noise
#                          is seeded with seed.  `run --seed N` replaces it.
#   geometry               paper B's dual-side geometry (fitted in #8, budget.geometry); its s_in_o
#                          is the star sensor's true attitude R_OS.
#   star_sensor            rate and noise of the body attitude (topic attitude/body).
#   combiner               the combiner's settings (phase 2: baseline_combiner, budget.live).
# All sides must share simulation.dt_s, simulation.duration_s and graph.clock: one clock drives
# the graph (accelerated: the launcher's sim_clock, see msgs_spec/topics.md "Dual-side graph").
name: dual_side_live
seed: 2016
geometry: dual_side.yaml
sides:
  side1:                       # +Y arm
    include: paper_a.yaml
    name: paper_a_side1
    simulation:
      settle_s: 5.0            # metrics from 5 s (paper_a's 20 s would leave a 10 s run without figures)
  side2:                       # -Y arm
    include: paper_a.yaml
    name: paper_a_side2
    simulation:
      settle_s: 5.0
star_sensor:
  rate_hz: 10.0
  sigma_rad: 4.84813681109536e-06      # 1 arcsec, 1 sigma per axis
combiner:
  pair_tolerance_s: 0.025              # half a sample period of the 20 Hz sides
  stale_after_s: 0.25                  # graph.sensor_timeout_s of the sides
  requirement_length_m: 1.0e-3         # 1 mm ...
  requirement_angle_rad: 9.69627362219072e-06    # ... and 2 arcsec ...
  k_sigma: 1.6                         # ... at 1.6 sigma
