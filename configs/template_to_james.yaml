# The real pair: the menpo3d template corresponded onto james with 23 iBUG control points,
# scored on the other 45 landmarks (needs the shared data)
name: template_to_james
experiment: registration
registration:
  control_landmarks: []    # empty: the 23-point set torchmorph.data.IBUG_CONTROL_23
  refine: true
