"""The presets' optimizer time per frame, relative to paper.yaml's, measured in alternation.

    python benchmarks/bench_presets.py [--rounds 30] [--threads 1] [--json docs/results/presets-speed.json]

Every preset's compiled optimizer runs on the same observation (subject 1's frame 0 rendered at scale 1.1,
particles around its true pose), one call of each per round, the presets in turn, so that a shared
machine's changing load falls on all of them alike; the ratio column is the median over rounds of each
preset's time over paper.yaml's in the same round.  The optimizer is most of a frame (docs/performance.md);
the stages before it are the same for every preset.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace

import numpy as np
import torch

from torchhand.bench import _cpu as cpu_name

PRESETS = ("paper", "default", "realtime", "fast", "accurate")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rounds", type=int, default=30)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    if a.rounds < 1:
        raise SystemExit("--rounds must be at least 1")
    torch.set_num_threads(a.threads)
    from torchhand import Camera, ObservationTensors, TrackerConfig, init_particles, observe
    from torchhand.synth import render_frame
    from torchhand.synth.motion import subject1_motion
    from torchhand.tracker import Tracker, wrist_cut_plane

    theta = torch.as_tensor(subject1_motion())[0].float()
    depth = render_frame(theta, scale=1.1, seed=0)
    runs = {}
    for name in PRESETS:
        cfg = TrackerConfig.load(f"{name}.yaml")
        tracker = Tracker(replace(cfg, scale=1.1))  # the preset's sphere table, cost and optimizer
        model, opt = tracker.model, tracker.optimizer
        obs = ObservationTensors.from_observation(observe(depth, Camera.parse(cfg.camera), cfg.observation,
                                                          generator=torch.Generator().manual_seed(0),
                                                          cut=wrist_cut_plane(model, theta, 15)))
        init = init_particles(model, theta, opt.config.num_particles, torch.Generator().manual_seed(0))
        t0 = time.perf_counter()
        best = opt(obs, init, torch.Generator().manual_seed(1)).best_cost
        runs[name] = {"call": (opt, obs, init), "first_s": time.perf_counter() - t0, "best_cost": float(best),
                      "ms": []}
    load0 = os.getloadavg()[0]
    for _ in range(a.rounds):
        for r in runs.values():
            opt, obs, init = r["call"]
            t0 = time.perf_counter()
            opt(obs, init, torch.Generator().manual_seed(1))
            r["ms"].append((time.perf_counter() - t0) * 1e3)
    paper = np.asarray(runs["paper"]["ms"])
    out = {"rounds": a.rounds, "threads": a.threads, "cpu": cpu_name(), "torch": torch.__version__,
           "load_average": [load0, os.getloadavg()[0]], "presets": {}}
    for name, r in runs.items():
        ms = np.asarray(r["ms"])
        out["presets"][name] = {"median_ms": float(np.median(ms)), "ratio_to_paper": float(np.median(ms / paper)),
                                "first_call_s": r["first_s"], "best_cost": r["best_cost"]}
    print(f"bench_presets: {out['cpu']}, torch {out['torch']}, {a.threads} thread(s), {a.rounds} alternating rounds, "
          f"load average {load0:.1f} -> {out['load_average'][1]:.1f}\n")
    print("| preset | optimizer ms per frame (median) | ratio to paper.yaml (median of rounds) |\n|---|---|---|")
    for name, v in out["presets"].items():
        print(f"| {name}.yaml | {v['median_ms']:.1f} | {v['ratio_to_paper']:.2f} |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
