"""Where the time of one tracked frame goes: torch.profiler over a few frames of the paper's
configuration (compiled optimizer), printed as the top functions/kernels by self CPU time, plus
the tracker's own per-stage timings.

    python benchmarks/profile_frame.py [--frames 10] [--eager] [--threads 1] [--top 25]
"""
from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import torch


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--eager", action="store_true", help="profile the eager optimizer instead (slow)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--kernels", action="store_true",
                   help="record every generated C++ kernel as a profiler event (inside the compiled frame)")
    a = p.parse_args(argv)
    if a.kernels:
        import os

        os.environ.setdefault("TORCHINDUCTOR_FORCE_DISABLE_CACHES", "1")  # recompile with the probes in
        import torch._inductor.config as ic

        ic.cpp.enable_kernel_profile = True
    torch.set_num_threads(a.threads)
    from torch.profiler import ProfilerActivity, profile

    from torchhand import Camera, Tracker, TrackerConfig
    from torchhand.synth import render_frame
    from torchhand.synth.motion import subject1_motion

    poses = torch.as_tensor(subject1_motion())
    depths = [render_frame(poses[i], scale=1.1, seed=i) for i in range(a.frames + 2)]
    cfg = replace(TrackerConfig.load("paper.yaml"), scale=1.1)
    cfg = replace(cfg, optim=replace(cfg.optim, compile=not a.eager))
    tracker = Tracker(cfg)
    tracker.reset(poses[0])
    cam = Camera.msra()
    for d in depths[:2]:  # warm-up: compile, caches
        tracker.step(d, cam)
    stages = []
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for d in depths[2:]:
            stages.append(tracker.step(d, cam).timings_ms)
    keys = ["preprocess", "detect", "init", "optimize", "rest", "total"]
    print(f"per-stage medians over {a.frames} frames (ms, under the profiler): " +
          ", ".join(f"{k} {np.median([s.get(k, 0.0) for s in stages]):.2f}" for k in keys))
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=a.top, max_name_column_width=60))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
