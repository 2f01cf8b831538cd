# The default preset (TrackerConfig(), `torchhand track`, `torchhand demo`): ICP-PSO* whose ICP steps are
# Levenberg-Marquardt steps on all 26 parameters (optim.step: lm; docs/optimizer.md), 2 per generation,
# 5 generations, with accurate.yaml's three other changes (elitist, init_from_last, spheres_visible.yaml).
# Synthetic subject 1 at scale 1.1, all 200 frames (Table 2's ICP-PSO*), seeds 0-9: 8.89 +- 0.28 mm (95%),
# success 73.5% (accurate.yaml 9.90 mm over twenty seeds, paper.yaml 20.7 over thirty).  Its frame took
# 0.91x the paper.yaml frame's time with two threads and 1.52x with one, on a loaded machine (docs/optimizer.md).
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
