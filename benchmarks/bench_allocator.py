"""What the allocator buys: the paper's compiled tracker on glibc's malloc, on glibc with torchhand's tensor
cache, on glibc tuned with it, and on each installed alternative malloc (tcmalloc, jemalloc;
torchhand/allocator.py), every variant a fresh process, alternating rounds.

    python benchmarks/bench_allocator.py [--rounds 3] [--frames 30] [--markdown out.md]
    python benchmarks/bench_allocator.py --paired 60     # the tensor cache alone, paired in one process
    python benchmarks/bench_allocator.py --paired-processes 60  # glibc tuned or not, two processes in turn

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


def _paper_compiled():
    from dataclasses import replace

    from torchhand import TrackerConfig

    base = replace(TrackerConfig.load("paper.yaml"), scale=1.1)
    return replace(base, optim=replace(base.optim, compile=True))


def _first_frame(depths, poses, cfg):
    """(model, observation tensors, initial particles) of the clip's first frame, as torchhand.bench._opt_ms starts."""
    import torchhand.bench as bt
    from torchhand.cost import ObservationTensors

    model, obs, init = bt._probe_frame(depths[0], poses[0].float(), cfg.optim.num_particles)
    return model, ObservationTensors.from_observation(obs), init


def _worker(clip_dir: str, frames: int) -> dict:
    import numpy as np
    import torch

    import torchhand.bench as bt
    from torchhand import Optimizer
    from torchhand.allocator import allocation, speed_up_allocation, tensor_cache_stats

    speed_up_allocation()  # the parent chose the preload and TORCHHAND_MALLOC; this never re-executes
    torch.set_num_threads(2)
    depths, joints, poses, _ = bt._clip(frames, clip_dir)
    cfg = _paper_compiled()
    stages, errors, _, _ = bt._track(cfg, depths, joints, poses, cycles=3)
    model, obs, init = _first_frame(depths, poses, cfg)
    optimizer_ms, _ = bt._opt_ms(model, cfg.optim, obs, poses[0].float(), 30)
    r = Optimizer(model, cfg.optim)(obs, init, torch.Generator().manual_seed(1))  # _opt_ms's start and seed
    return {"allocator": allocation(), "cache_peak_mb": tensor_cache_stats()["peak_cached_bytes"] / 2**20,
            "stages_ms": bt._stage_medians(stages),
            "error_mm": float(np.mean(errors[:frames])), "optimizer_ms": optimizer_ms,
            "best_cost": float(r.best_cost)}


def _child_env(preload: dict[str, str], mode: str) -> dict[str, str]:
    """A child's environment: this one without its preload and tunables, then the variant's, and never a
    re-execution (the child runs on exactly this allocation)."""
    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "GLIBC_TUNABLES")}
    env.update(preload, TORCHHAND_MALLOC=mode, TORCHHAND_MALLOC_REEXECUTED="1")
    return env


def _variants() -> list[tuple[str, dict[str, str], str]]:
    """(name, preload environment, TORCHHAND_MALLOC): glibc, glibc with the tensor cache, glibc tuned with
    it (what the commands run on without tcmalloc), then every installed candidate."""
    from torchhand.allocator import GLIBC_TUNING, installed

    return [("glibc", {}, "system"), ("glibc + tensor cache", {}, "cache"),
            ("glibc tuned + tensor cache", {"GLIBC_TUNABLES": GLIBC_TUNING}, "tuned"),
            *((stem, {"LD_PRELOAD": lib}, "system") for stem, lib in installed())]


def _timed_optimizer():
    """A function timing one call of the paper's compiled optimizer on the clip's first frame, (seconds,
    best cost), after the first call (the compile)."""
    import time

    import torch

    import torchhand.bench as bt
    from torchhand import Optimizer

    torch.set_num_threads(2)
    depths, _, poses, _ = bt._clip(2)
    cfg = _paper_compiled()
    model, obs, init = _first_frame(depths, poses, cfg)
    opt = Optimizer(model, cfg.optim)

    def timed():
        t0 = time.perf_counter()
        r = opt(obs, init, torch.Generator().manual_seed(1))
        return time.perf_counter() - t0, float(r.best_cost)

    timed()
    return timed


def _table(title: str, names: list[str], rows: list[list[float]], costs: set) -> str:
    """The paired table: per variant the median ms, the median of per-pair ratios to the last variant."""
    med = [statistics.median(r[i] for r in rows) * 1e3 for i in range(len(names))]
    lines = [title, "", "| allocation | ms per frame (median) | median paired ratio | same best cost |",
             "|---|---|---|---|"]
    for i, name in enumerate(names):
        ratio = statistics.median(r[i] / r[-1] for r in rows)
        lines.append(f"| {name} | {med[i]:.2f} | {ratio:.3f} | {'yes' if len(costs) == 1 else 'NO'} |")
    return "\n".join(lines)


def _paired(pairs: int) -> str:
    """The optimizer on one frame, in this process, with the tensor cache and with c10's allocator in turn
    (cache, default, cache, ...; each timed call after an untimed one on the same allocator): the median of
    per-pair ratios, robust to the machine's minute-scale load changes that fresh processes see."""
    import torch
    from tqdm import tqdm

    from torchhand.allocator import loaded_allocator, stop_tensor_cache, use_tensor_cache

    if loaded_allocator() != "glibc":
        raise SystemExit(f"bench_allocator --paired: this process runs on {loaded_allocator()}; the tensor cache "
                         "is for glibc (unset LD_PRELOAD)")
    timed = _timed_optimizer()
    load0 = os.getloadavg()[0]
    rows, costs = [], set()
    for _ in tqdm(range(pairs), desc="pairs"):
        out = []
        for cache in (True, False):
            use_tensor_cache() if cache else stop_tensor_cache()
            timed()
            t, c = timed()
            out.append(t)
            costs.add(c)
        rows.append(out)
    stop_tensor_cache()
    return _table(f"bench_allocator --paired: {os.cpu_count()} cores, torch {torch.__version__}, 2 threads, glibc, "
                  f"load average {load0:.1f}; the paper's compiled optimizer on one frame, {pairs} alternating pairs",
                  ["tensor cache", "c10's default (posix_memalign)"], rows, costs)


def _serve() -> None:
    """A child of ``_paired_processes``: compiles, says so, then times one block of calls per line read."""
    from torchhand.allocator import allocation, speed_up_allocation

    speed_up_allocation()
    timed = _timed_optimizer()
    print(json.dumps({"allocator": allocation()}), flush=True)
    for line in sys.stdin:
        ts = [timed() for _ in range(int(line))]
        print(json.dumps({"s": statistics.median(t for t, _ in ts), "cost": ts[-1][1]}), flush=True)


def _paired_processes(blocks: int, calls: int = 3) -> str:
    """glibc tuned against glibc as it is, both with the tensor cache: glibc reads its tunables only at
    start, so the two are two processes, kept alive side by side and timed in turn, a block of ``calls``
    optimizer calls each, the order swapped every block (only one runs at a time)."""
    import torch
    from tqdm import tqdm

    by_name = {v[0]: v for v in _variants()}
    variants = [by_name["glibc tuned + tensor cache"], by_name["glibc + tensor cache"]]
    procs = []
    for name, preload, mode in variants:
        proc = subprocess.Popen([sys.executable, __file__, "--serve"], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True, env=_child_env(preload, mode))
        ran = json.loads(proc.stdout.readline())["allocator"]  # compiled: one process compiles at a time
        if ran != name:
            raise RuntimeError(f"asked for {name}, the child runs on {ran}")
        procs.append(proc)

    def block(proc):
        proc.stdin.write(f"{calls}\n")
        proc.stdin.flush()
        return json.loads(proc.stdout.readline())

    for proc in procs:
        block(proc)
    load0 = os.getloadavg()[0]
    rows, costs = [], set()
    for b in tqdm(range(blocks), desc="blocks"):
        order = range(len(procs)) if b % 2 == 0 else reversed(range(len(procs)))
        out = {i: block(procs[i]) for i in order}
        rows.append([out[i]["s"] for i in range(len(procs))])
        costs |= {o["cost"] for o in out.values()}
    for proc in procs:
        proc.stdin.close()
        proc.wait()
    return _table(f"bench_allocator --paired-processes: {os.cpu_count()} cores, torch {torch.__version__}, 2 "
                  f"threads, load average {load0:.1f}; the paper's compiled optimizer on one frame, {blocks} "
                  f"blocks of {calls} calls per process, alternating", [n for n, *_ in variants], rows, costs)


def _rounds(rounds: int, frames: int) -> str:
    """Every variant a fresh process, ``rounds`` alternating rounds: the table of medians over rounds."""
    import torchhand.bench as bt
    from tqdm import tqdm

    variants = _variants()
    _, _, _, clip_dir = bt._clip(frames)
    load0 = os.getloadavg()[0]
    runs: dict[str, list[dict]] = {name: [] for name, *_ in variants}
    with tqdm(total=rounds * len(variants), desc="processes") as bar:
        for _ in range(rounds):
            for name, preload, mode in variants:
                cmd = [sys.executable, __file__, "--worker", str(clip_dir), "--frames", str(frames)]
                res = subprocess.run(cmd, capture_output=True, text=True, env=_child_env(preload, mode))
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
         f"{frames}-frame clip x 3 passes per process, {rounds} rounds alternating; load average "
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
          f"cache held at most {max(r['cache_peak_mb'] for n in runs if 'cache' in n for r in runs[n]):.1f} MB"]
    return "\n".join(L)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--markdown", default=None)
    p.add_argument("--paired", type=int, default=0, metavar="PAIRS",
                   help="instead: the tensor cache against c10's allocator in this process, PAIRS alternating calls")
    p.add_argument("--paired-processes", type=int, default=0, metavar="BLOCKS",
                   help="instead: glibc tuned against glibc, both with the tensor cache, two processes timed in "
                        "turn, BLOCKS blocks")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)  # the clip directory, in a child process
    p.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)  # a --paired-processes child
    a = p.parse_args(argv)
    if a.worker:
        print(json.dumps(_worker(a.worker, a.frames)))
        return 0
    if a.serve:
        _serve()
        return 0
    if a.paired:
        text = _paired(a.paired)
    elif a.paired_processes:
        text = _paired_processes(a.paired_processes)
    else:
        text = _rounds(a.rounds, a.frames)
    print(text)
    if a.markdown:
        Path(a.markdown).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
