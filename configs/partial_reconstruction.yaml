# Reconstruct held-out SFM faces from partial scans with fit_scan (needs the shared data)
name: partial_reconstruction
experiment: partial_reconstruction
partial:
  faces: 10
  components: 30
  cuts: [left_half, right_half, lower_face]
  noise_std: 0.5
  max_iter: 20
