"""What the allocator buys: the paper's compiled tracker on glibc's malloc, on glibc with torchhand's tensor
cache, and on each installed alternative malloc (tcmalloc, jemalloc; torchhand/allocator.py), every variant
a fresh process, alternating rounds.

    python benchmarks/bench_allocator.py [--rounds 3] [--frames 30] [--markdown out.md]

Per process: the 30-frame synthetic subject-1 clip tracked three times (per-stage medians, the first frame
left out; the mean 6-joint error of the first pass) and the optimizer alone on one frame (median of 30
calls, and its best cost).  The table holds the medians over rounds; the results must be identical
across allocators (a malloc does not change a float), which the last column checks.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

_STAGES = ("preprocess", "detect", "init", "optimize", "total")


def _worker(clip_dir: str, frames: int) -> dict:
    import numpy as np
    import torch

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import bench_tracker as bt
    from dataclasses import replace

    from torchhand import Camera, HandModel, Optimizer, TrackerConfig, init_particles, observe
    from torchhand.allocator import allocation, speed_up_allocation, tensor_cache_stats
    from torchhand.cost import ObservationTensors
    from torchhand.tracker import wrist_cut_plane

    speed_up_allocation()  # the parent chose the preload and TORCHHAND_MALLOC; this never re-executes
    torch.set_num_threads(2)
    depths, joints, poses, _ = bt._clip(frames, clip_dir)
    base = replace(TrackerConfig.load("paper.yaml"), scale=1.1)
    cfg = replace(base, optim=replace(base.optim, compile=True))
    stages, errors, _, _ = bt._track(cfg, depths, joints, poses, cycles=3)
    model = HandModel(scale=1.1)
    theta = poses[0].float()
    obs = ObservationTensors.from_observation(observe(depths[0], Camera.msra(), generator=torch.Generator().manual_seed(0),
                                                      cut=wrist_cut_plane(model, theta, 15)))
    init = init_particles(model, theta, cfg.optim.num_particles, torch.Generator().manual_seed(0))
    optimizer_ms, _ = bt._opt_ms(model, cfg.optim, obs, theta, 30)
    r = Optimizer(model, cfg.optim)(obs, init, torch.Generator().manual_seed(1))  # _opt_ms's start and seed
    return {"allocator": allocation(), "cache_peak_mb": tensor_cache_stats()["peak_cached_bytes"] / 2**20,
            "stages_ms": bt._stage_medians(stages),
            "error_mm": float(np.mean(errors[:frames])), "optimizer_ms": optimizer_ms,
            "best_cost": float(r.best_cost)}


def _variants() -> list[tuple[str, str | None, str, str]]:
    """(name, library to preload or None, TORCHHAND_MALLOC, GLIBC_TUNABLES): glibc; glibc with the tensor
    cache alone (what ``use_tensor_cache()`` gives a running process); with glibc's thread cache enlarged
    too (what the commands run on without tcmalloc); then every installed candidate."""
    from torchhand.allocator import TCACHE_TUNABLE, installed

    return [("glibc", None, "system", ""), ("glibc + tensor cache", None, "cache", ""),
            ("glibc + tcache 256 + tensor cache", None, "cache", TCACHE_TUNABLE),
            *((stem, lib, "system", "") for stem, lib in installed())]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--markdown", default=None)
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)  # the clip directory, in a child process
    a = p.parse_args(argv)
    if a.worker:
        print(json.dumps(_worker(a.worker, a.frames)))
        return 0
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import bench_tracker as bt
    from tqdm import tqdm

    variants = _variants()
    _, _, _, clip_dir = bt._clip(a.frames)
    load0 = os.getloadavg()[0]
    runs: dict[str, list[dict]] = {name: [] for name, *_ in variants}
    with tqdm(total=a.rounds * len(variants), desc="processes") as bar:
        for _ in range(a.rounds):
            for name, lib, mode, tunables in variants:
                env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "GLIBC_TUNABLES")}
                env["TORCHHAND_MALLOC_REEXECUTED"] = "1"  # the child runs on exactly this environment
                env["TORCHHAND_MALLOC"] = mode
                if tunables:
                    env["GLIBC_TUNABLES"] = tunables
                if lib:
                    env["LD_PRELOAD"] = lib
                cmd = [sys.executable, __file__, "--worker", str(clip_dir), "--frames", str(a.frames)]
                res = subprocess.run(cmd, capture_output=True, text=True, env=env)
                if res.returncode:
                    raise RuntimeError(f"{name} worker failed:\n{res.stderr[-2000:]}")
                r = json.loads(res.stdout.strip().splitlines()[-1])
                if r["allocator"] != name:
                    raise RuntimeError(f"asked for {name}, the worker ran on {r['allocator']}")
                runs[name].append(r)
                bar.update()
    import torch

    ref = runs["glibc"][0]
    L = [f"bench_allocator: {os.cpu_count()} cores, torch {torch.__version__}, 2 threads, paper tracker compiled, "
         f"{a.frames}-frame clip x 3 passes per process, {a.rounds} rounds alternating; load average "
         f"{load0:.1f} at start, {os.getloadavg()[0]:.1f} at end", "",
         "| allocation | " + " | ".join(f"{s} (ms)" for s in _STAGES) + " | FPS | optimizer alone (ms) | "
         "results as glibc's |", "|---" * (len(_STAGES) + 4) + "|"]
    for name, *_ in variants:
        rs = runs[name]
        med = {s: statistics.median(r["stages_ms"][s] for r in rs) for s in _STAGES}
        same = all(r["error_mm"] == ref["error_mm"] and r["best_cost"] == ref["best_cost"] for r in rs)
        L.append(f"| {name} | " + " | ".join(f"{med[s]:.2f}" for s in _STAGES)
                 + f" | {1e3 / med['total']:.2f} | {statistics.median(r['optimizer_ms'] for r in rs):.2f} | "
                 + ("yes" if same else "NO") + " |")
    L += ["", "per round, total ms: " + "; ".join(
        f"{name} " + " / ".join(f"{r['stages_ms']['total']:.1f}" for r in runs[name]) for name, *_ in variants),
          f"mean 6-joint error {ref['error_mm']:.2f} mm, optimizer best cost {ref['best_cost']:.4f}; the tensor "
          f"cache held at most {max(r['cache_peak_mb'] for r in runs['glibc + tcache 256 + tensor cache']):.1f} MB"]
    text = "\n".join(L)
    print(text)
    if a.markdown:
        Path(a.markdown).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
