# Compactness / generalization / specificity of models fitted to SFM samples, with and
# without 10% missing correspondences (needs the shared data)
name: model_quality
experiment: model_quality
model:
  shapes: 100
  components: 20
  ks: [1, 2, 5, 10, 20]
  missing_fraction: 0.1
  specificity_samples: 100
