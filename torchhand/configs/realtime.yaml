# The paper's tracker cut to a 25 FPS budget on two CPU cores: everything as paper.yaml except two
# settings the speed needs:
# - the point-to-sphere correspondences are searched once per generation instead of at every ICP step
#   (refresh_every: 10; the paper does not say how often), which removes 9 of every 11 nearest-sphere
#   tables, about half of the optimizer's time;
# - 14 generations instead of 20.
# It follows one frame of motion as well as paper.yaml, but over a long sequence it tracks worse on
# average (docs/results.md).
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
  generations: 14
  icp_steps: 10
  clusters: 4
  refresh_every: 10
  compile: true    # one compiled call per frame (~60-100 s to compile once per machine, then ~10 s to load from inductor's on-disk cache); false runs eagerly, ~75x slower
