"""The paper's single-frame protocol (Table 1, Fig. 5, Fig. 6).

For each frame: the ground-truth pose (IK onto the frame's joints), 10 initial poses per difficulty
level made by perturbing it until the 6-joint mean error falls in [15, 25], [25, 35] or [35, 45] mm;
every method starts from the same initial poses with the same seeds; E = mean final error, S = share
of runs under 10 mm.
"""
from __future__ import annotations

import numpy as np
import torch

from ..cost import CostConfig, ObservationTensors
from ..data.msra14 import open_subject
from ..model.hand import HandModel
from ..optim.icp_pso import OptimConfig, Optimizer
from ..optim.particles import init_particles
from ..sensing.camera import Camera
from ..sensing.observation import observe
from ..synth.dataset import parse_frames
from ..tracker import wrist_cut_plane
from .metrics import joint_error, summarize
from .perturb import LEVELS, perturb_to_level
from .tracking import pose_from_joints

METHODS = ("pso", "icp", "icp-pso-k1", "icp-pso-k2", "icp-pso-k4")
LEVEL_NAMES = tuple(f"{int(a)}-{int(b)}" for a, b in LEVELS)

# Table 1 of the paper, synthetic depth: (E_syn mm, S_syn) per level.
PAPER_SYN = {
    "pso": [(6.97, 0.828), (11.17, 0.562), (16.89, 0.376)],
    "icp": [(7.50, 0.794), (11.66, 0.481), (17.41, 0.281)],
    "icp-pso-k1": [(4.35, 0.956), (6.62, 0.848), (11.35, 0.682)],
    "icp-pso-k2": [(4.12, 0.970), (5.77, 0.884), (10.11, 0.723)],
    "icp-pso-k4": [(3.97, 0.978), (5.51, 0.896), (9.15, 0.760)],
}


def run_single_frame(data_dir, subject: str | None = "Subject1", frames: str | None = None,
                     methods=METHODS, generations: int = 20, inits_per_level: int = 10, seed: int = 0,
                     particles: dict | None = None, compile: bool = False, progress: bool = True,
                     cost_config: CostConfig | None = None, wrist_cut_mm: float | None = 15.0,
                     subset_size: int = 1, elitist: bool = False, refresh_every: int = 1) -> dict:
    """Run Table 1 on an MSRA-format subject. Returns {"results": {method: {level: summary}},
    "traces": {method: {"cost": (G,), "error_mm": (G,)}} (mean over level-1 runs, for Fig. 5), ...}.

    wrist_cut_mm: drop depth beyond a plane this far past the ground-truth wrist (what the tracker does
    from its last pose, ``wrist_cut_plane``).  The paper's synthetic frames hold the hand alone; ours
    also render a forearm behind a wristband, and depth bridging the band pulls the palm spheres toward
    the arm.  None keeps the forearm side in.  subset_size: parameters per ICP step (OptimConfig).
    elitist: the ICP-PSO methods keep each cluster's best out of the PSO move (``OptimConfig.elitist``; the
    PSO and ICP baselines stay the paper's).  refresh_every: ICP steps per correspondence search
    (``OptimConfig.refresh_every``)."""
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    sub = open_subject(data_dir, subject)
    scale = sub.scale or 1.0
    model = HandModel(scale=scale)
    cam = Camera(**sub.camera_params)
    sel = parse_frames(frames, len(sub))
    opts = {m: Optimizer(model, OptimConfig.named(m, generations=generations, compile=compile, subset_size=subset_size,
                                                  particles=(particles or {}).get(m),
                                                  elitist=elitist and m.startswith("icp-pso"),
                                                  refresh_every=refresh_every),
                         cost_config) for m in methods}
    errors = {m: {lv: [] for lv in LEVEL_NAMES} for m in methods}
    traces = {m: {"cost": [], "error_mm": []} for m in methods}
    it = sel
    if progress:
        from tqdm import tqdm

        it = tqdm(sel, desc=f"single-frame {sub.name}", unit="frame")
    prev = None
    for i in it:
        truth = torch.tensor(sub.joints[i], dtype=torch.float32)[None]
        gt_pose = pose_from_joints(model, sub.joints[i], prev)
        prev = gt_pose.double()
        cut = None if wrist_cut_mm is None else wrist_cut_plane(model, gt_pose, wrist_cut_mm)
        obs = ObservationTensors.from_observation(
            observe(sub.depth(i), cam, generator=torch.Generator().manual_seed(seed * 100003 + i), cut=cut))
        g = torch.Generator().manual_seed(seed * 7919 + i)
        for lv, (lo, hi) in zip(LEVEL_NAMES, LEVELS):
            inits = perturb_to_level(model, gt_pose, lo, hi, inits_per_level, g)
            for r, start in enumerate(inits):
                run_seed = seed * 1_000_003 + i * 1009 + r
                for m, opt in opts.items():
                    gen = torch.Generator().manual_seed(run_seed)
                    particles_ = init_particles(model, start, opt.config.num_particles, gen)
                    res = opt(obs, particles_, gen)
                    errors[m][lv].append(float(joint_error(model.joints(res.best[None]), truth)[0]))
                    if lv == LEVEL_NAMES[0]:
                        traces[m]["cost"].append(res.trace_cost.numpy())
                        traces[m]["error_mm"].append(joint_error(model.joints(res.trace_pose), truth).numpy())
    results = {m: {lv: summarize(errors[m][lv]) for lv in LEVEL_NAMES} for m in methods}
    return {
        "subject": sub.name, "frames": [sel.start, sel.stop, sel.step], "generations": generations,
        "inits_per_level": inits_per_level, "seed": seed, "wrist_cut_mm": wrist_cut_mm, "subset_size": subset_size,
        "elitist": elitist, "refresh_every": refresh_every,
        "results": results,
        "particles": {m: opts[m].config.num_particles for m in methods},
        "traces": {m: {k: np.mean(v, 0).tolist() for k, v in t.items()} for m, t in traces.items()},
        "paper_syn": {m: PAPER_SYN[m] for m in methods},
    }


def particle_sweep(data_dir, subject: str | None = "Subject1", frames: str | None = None, methods=("pso", "icp", "icp-pso-k4"),
                   counts=(8, 16, 32, 64, 128), generations: int = 20, inits_per_level: int = 3, seed: int = 0,
                   progress: bool = True) -> dict:
    """Fig. 6: mean error at level 15-25 against the number of particles. -> {method: {count: mean_mm}}."""
    out = {}
    for m in methods:
        out[m] = {}
        for n in counts:
            r = run_single_frame(data_dir, subject, frames, (m,), generations, inits_per_level, seed,
                                 particles={m: n}, progress=progress)
            out[m][n] = r["results"][m][LEVEL_NAMES[0]]["mean_error_mm"]
    return out


def markdown_table(result: dict) -> str:
    """Table 1 layout: per level, E and S of every method, ours with its 95% CI beside the paper's."""
    methods = list(result["results"])
    head = "| E_init | metric | " + " | ".join(methods) + " |\n|---|---|" + "---|" * len(methods) + "\n"
    rows = []
    for li, lv in enumerate(LEVEL_NAMES):
        e = " | ".join(f"{result['results'][m][lv]['mean_error_mm']:.2f} ± {result['results'][m][lv]['ci95_mm']:.2f}"
                       for m in methods)
        ep = " | ".join(f"{PAPER_SYN[m][li][0]:.2f}" for m in methods)
        s = " | ".join(f"{100 * result['results'][m][lv]['success_rate']:.1f}%" for m in methods)
        sp = " | ".join(f"{100 * PAPER_SYN[m][li][1]:.1f}%" for m in methods)
        rows += [f"| {lv} | E ours (mm) | {e} |", f"| {lv} | E_syn paper | {ep} |",
                 f"| {lv} | S ours | {s} |", f"| {lv} | S_syn paper | {sp} |"]
    return head + "\n".join(rows) + "\n"
