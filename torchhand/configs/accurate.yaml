# A more accurate, slower preset; none of its four changes is in the paper: the subset ICP step (3
# random parameters per step, a damped 3x3 Gauss-Newton solve) instead of the single parameter, elitist
# ICP-PSO (each cluster's best skips the PSO move), finger-based seeds whose undetected fingers keep the
# last pose's angles instead of a curl (init_from_last), and the sphere table fitted also to the
# visible skin of the articulated mesh (spheres_visible.yaml).  Measured on the synthetic subject-1
# sequence (README, Results; Table 2 ICP-PSO*, scale 1.1): 9.64 mm over twenty seeds (9.98 over the
# first ten), against 10.70 mm (ten seeds) with the rest-pose table, 11.7 mm (five) without
# init_from_last either, 14.8 mm with the subset step alone and 23.1 mm with paper.yaml, at ~6 vs ~13 FPS.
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
