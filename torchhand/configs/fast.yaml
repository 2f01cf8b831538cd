# A faster preset: half the generations and 24 particles.  It trades speed for accuracy on fast
# motion (docs/results.md).
scale: 1.0
camera: msra
spheres: null     # the rest-pose sphere table (configs/hand/spheres.yaml)
finger_init: true
init_from_last: false
init_fraction: 0.25
observation:
  segmentation: gap   # MSRA-style wristband renders: the paper's nearest component (torchhand track: --segmentation)
  num_samples: 256
  backend: opencv   # the default; same operations as kornia, 2.0 vs 11.1 ms per 320x240 frame
optim:
  method: icp-pso
  particles: 24
  generations: 10
  icp_steps: 10
  clusters: 4
  compile: true    # one compiled call per frame (~60-100 s to compile once per machine, then ~10 s to load from inductor's on-disk cache); false runs eagerly, ~75x slower
