# Ground-truth correspondence benchmark on simulated SFM scans (needs the shared data)
name: sfm_correspondence
experiment: correspondence_benchmark
correspondence:
  scans: 40
  resolution: 512
  methods: [paper, surface, refined]
  relative_threshold: 0.02
  subdivision_levels: 2
