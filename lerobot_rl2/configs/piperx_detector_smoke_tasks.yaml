# PiperX tasks for smoke runs of the detector pipeline (rl2-collect-rollouts -> rl2-train-detector) with a random
# tiny base: the object starts on the container for some seeds and beside it for others, so rollouts include
# both outcomes and the outcome is visible in the images from the first step.
cube_on_towel_or_not:
  instruction: put the red cube on the towel
  object: {shape: box, size: [0.015, 0.015, 0.015], rgba: [0.85, 0.1, 0.1, 1.0]}
  container: towel
  container_rgba: [0.3, 0.6, 0.9, 1.0]
  object_xy: [[0.26, 0.30], [-0.14, 0.04]]
  container_xy: [[0.27, 0.29], [-0.14, -0.12]]
carrot_on_plate_or_not:
  instruction: put the carrot on the plate
  object: {shape: capsule, size: [0.012, 0.03], rgba: [0.95, 0.5, 0.1, 1.0], mass: 0.03}
  container: plate
  container_rgba: [0.95, 0.95, 0.95, 1.0]
  object_xy: [[0.26, 0.30], [-0.14, 0.04]]
  container_xy: [[0.27, 0.29], [-0.14, -0.12]]
