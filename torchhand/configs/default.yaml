# The default preset (TrackerConfig(), `torchhand track`, `torchhand demo`): ICP-PSO* whose ICP steps are
# Levenberg-Marquardt steps on all 26 parameters (optim.step: lm; docs/optimizer.md), 2 per generation,
# 5 generations, with accurate.yaml's three other changes (elitist, init_from_last, spheres_visible.yaml),
# and the wristband-free segmentation (ObservationConfig's default) so that it serves a real camera.
# Accuracy and speed against the other presets: docs/results.md, docs/optimizer.md.
scale: 1.0
camera: msra
spheres: spheres_visible.yaml
finger_init: true
init_from_last: true
init_fraction: 0.25
observation:
  num_samples: 256
optim:
  method: icp-pso
  step: lm
  particles: 32
  generations: 5
  icp_steps: 2
  clusters: 4
  elitist: true
  compile: true    # one compiled LM step, score and generation's end, called a few times a frame; false runs eagerly
