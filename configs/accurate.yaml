# A more accurate, slower preset: the subset ICP step (3 random parameters per step, a damped 3x3
# Gauss-Newton solve) instead of the paper's single parameter, and elitist ICP-PSO (each cluster's best
# skips the PSO move; not in the paper); otherwise paper.yaml.  Measured on the synthetic subject-1
# sequence (README, Results; Table 2 ICP-PSO*, scale 1.1, three seeds): 11.7 mm against 14.8 mm with the
# subset step alone and 23.1 mm (four seeds) with paper.yaml, at ~7 vs ~13 FPS.
scale: 1.0
camera: msra
finger_init: true
init_fraction: 0.25
observation:
  num_samples: 256
optim:
  method: icp-pso
  particles: 32
  generations: 20
  icp_steps: 10
  clusters: 4
  subset_size: 3
  elitist: true
  compile: true    # one compiled call per frame (~30 s to compile once); false runs eagerly, ~75x slower
