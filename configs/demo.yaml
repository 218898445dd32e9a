name: demo
experiment: demo
demo:
  scans: 20
  resolution: 320
  face_resolution: 96
