# The paper's tracker (Qian et al., CVPR 2014, Sec. 3-5): ICP-PSO, 32 particles, 20 generations,
# m = 10 partial ICP steps per generation, k = 4 swarms, 256 sampled points, perturbation std
# 5 deg / 15 mm, 1/4 of the particles from finger-based initialization.
scale: 1.0
camera: msra
spheres: null     # the rest-pose sphere table (configs/hand/spheres.yaml)
finger_init: true
init_from_last: false
init_fraction: 0.25
observation:
  segmentation: gap   # MSRA-style wristband renders: the paper's nearest component (torchhand track: --segmentation)
  num_samples: 256
optim:
  method: icp-pso
  particles: 32
  generations: 20
  icp_steps: 10
  clusters: 4
  compile: true    # one compiled call per frame (~60-100 s to compile once per machine, then ~10 s to load from inductor's on-disk cache); false runs eagerly, ~75x slower
