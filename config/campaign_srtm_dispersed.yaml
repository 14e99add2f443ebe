# SRTM-like mast, 1,000 dispersed cases (docs/campaign.md): the mast (modal frequencies and damping,
# length), the sensors (centroid and range noise), the installation (camera mounting angles,
# structural errors) and the filter's own frequency model (mismatch: 0.5 %; at 2 % the precise
# camera makes the filter overconfident, mean NEES ~10^3: diverged by divergence_nees_mean).  The 1-sigma values are
# assumptions of the order of SRTM's pre-flight uncertainties (Umland & Eisen 2001: modal
# frequencies known to a few per cent, damping to tens of per cent).
#   insar-metrology campaign run config/campaign_srtm_dispersed.yaml --out out/campaign_srtm
name: srtm_dispersed
scenario: srtm.yaml
cases: 1000
seed: 2000
runs_per_case: 1
chunk_size: 25
set:
  simulation.duration_s: 30.0
  simulation.settle_s: 10.0
divergence_nees_mean: 1000.0
dispersions:
  - {key: 'mast.frequencies_hz[0]', dist: normal, sigma: 0.03, relative: true}
  - {key: 'mast.frequencies_hz[1]', dist: normal, sigma: 0.03, relative: true}
  - {key: 'mast.frequencies_hz[2]', dist: normal, sigma: 0.03, relative: true}
  - {key: 'mast.damping[0]', dist: uniform, low: -0.3, high: 0.3, relative: true}
  - {key: 'mast.damping[1]', dist: uniform, low: -0.3, high: 0.3, relative: true}
  - {key: mast.length_m, dist: normal, sigma: 0.005, relative: true}
  - {key: camera.centroid_sigma_m, dist: truncnormal, sigma: 0.2, low: -0.5, high: 0.5, relative: true}
  - {key: laser.sigma_m, dist: truncnormal, sigma: 0.2, low: -0.5, high: 0.5, relative: true}
  - {key: 'geometry.rotvec_att_from_ics_rad[0]', dist: normal, sigma: 1.0e-4}
  - {key: 'geometry.rotvec_att_from_ics_rad[2]', dist: normal, sigma: 1.0e-4}
  - {key: structural.sigma_alpha_rad, dist: uniform, low: 0.0, high: 5.0e-6}
  - {key: filter.frequency_scale, dist: normal, sigma: 0.005}
retain:
  indices: [0]
  worst: {metric: length_rmse_mm, k: 5}
  percentile: {metric: length_rmse_mm, q: [50.0, 95.0]}
