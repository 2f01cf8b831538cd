# A more accurate, slower preset; none of its four changes is in the paper: the subset ICP step (3
# random parameters per step, a damped 3x3 Gauss-Newton solve) instead of the single parameter, elitist
# ICP-PSO (each cluster's best skips the PSO move), finger-based seeds whose undetected fingers keep the
# last pose's angles instead of a curl (init_from_last), and the sphere table fitted also to the
# visible skin of the articulated mesh (spheres_visible.yaml).  Each of the four lowers the tracking
# error on the synthetic subject-1 sequence; together they cost 2-3x the optimizer's time per frame.
# Accuracy and speed: docs/results.md, docs/performance.md.
scale: 1.0
camera: msra
spheres: spheres_visible.yaml
finger_init: true
init_from_last: true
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
  subset_size: 3
  elitist: true
  compile: true    # one compiled call per frame (~60-100 s to compile once per machine, then ~10 s to load from inductor's on-disk cache); false runs eagerly, ~75x slower
