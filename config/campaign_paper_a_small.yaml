# A small campaign for tests and a quick look: paper A, 40 cases x 200 steps (10 s), dispersed
# modal frequencies and damping, sensor sigma and the filter's own frequency model (mismatch).
# `insar-metrology campaign run config/campaign_paper_a_small.yaml --out out/campaign_small`
name: paper_a_small
scenario: paper_a.yaml
cases: 40
seed: 15
runs_per_case: 1
chunk_size: 8
set:
  simulation.duration_s: 10.0
  simulation.settle_s: 5.0
dispersions:
  - {key: 'mast.frequencies_hz[0]', dist: normal, sigma: 0.05, relative: true}
  - {key: 'mast.damping[1]', dist: uniform, low: -0.5, high: 0.5, relative: true}
  - {key: laser.sigma_m, dist: truncnormal, sigma: 0.2, low: -0.5, high: 0.5, relative: true}
  - {key: filter.frequency_scale, dist: normal, sigma: 0.02}
retain:
  indices: [0, 3]
  worst: {metric: length_rmse_mm, k: 2}
  percentile: {metric: length_rmse_mm, q: [50.0]}
