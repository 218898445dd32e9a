# Reconstruct held-out SFM faces from partial scans with fit_scan (needs the shared data).
# Two models from the same 100 simulated training scans: the full pipeline (clean, correspond
# with refinement, PCA with missing data) and ground-truth correspondences; each held-out face
# is scanned (100k vertices), cut, and reconstructed; then the real scan james, half cut away.
name: partial_reconstruction
experiment: partial_reconstruction
partial:
  faces: 10
  train_scans: 100
  train_resolution: 256
  test_resolution: 512
  frontal_resolution: 200
  subdivision_levels: 1
  components: 60
  cuts: [complete, left_half, right_half, lower_face, blobs, frontal]
  noise_std: 0.3            # fit_scan's and the oracle's, ground-truth model (see torchmorph/config.py)
  pipeline_noise_std: 3.0   # the pipeline model's
  max_iter: 30
  james: true
  james_noise_std: 4.0
