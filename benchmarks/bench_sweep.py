"""Wall-clock of one evaluation sweep, serial against Ray workers (torchhand eval msra14 --seeds ... --workers N).

    python benchmarks/bench_sweep.py DATA_DIR [--seeds 0:4] [--frames 0:200] [--config default.yaml] [--workers 2]

DATA_DIR: an MSRA-format folder (``torchhand synth msra14 DATA_DIR``).  Each row is the CLI in a fresh process
(start-up, Ray's start, every worker's first trace included), timed end to end: serially at one thread,
serially at all cores, and as Ray tasks on 1..``--workers`` one-thread workers.  Inductor's cache is warmed
by one untimed run first, so no row pays the kernels' compilation (what a user's second sweep sees).  The
mean errors of the one-thread rows must agree to the bit; the table says whether they do.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

from torchhand.bench import _cpu


def _run(args: list, out: str) -> tuple[float, dict]:
    t0 = time.perf_counter()
    cli = os.path.join(os.path.dirname(sys.executable), "torchhand")
    subprocess.run([cli, "eval", "msra14", *args, "--json", out], check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    seconds = time.perf_counter() - t0
    with open(out) as f:
        return seconds, json.load(f)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data_dir")
    p.add_argument("--seeds", default="0:4")
    p.add_argument("--frames", default="0:200")
    p.add_argument("--config", default="default.yaml")
    p.add_argument("--workers", type=int, default=2)
    a = p.parse_args(argv)
    base = [a.data_dir, "--config", a.config, "--frames", a.frames, "--seeds", a.seeds]
    cores = os.cpu_count()
    rows = [("serial, 1 thread", ["--threads", "1"]), (f"serial, {cores} threads", ["--threads", str(cores)])]
    rows += [(f"Ray, {w} worker{'s' * (w > 1)} x 1 thread", ["--workers", str(w)]) for w in range(1, a.workers + 1)]
    with tempfile.TemporaryDirectory() as tmp:
        _run(base[:3] + ["--frames", "0:2", "--threads", "1"], os.path.join(tmp, "warm.json"))
        results = [(name, *_run(base + extra, os.path.join(tmp, f"{i}.json"))) for i, (name, extra) in enumerate(rows)]
    ref = results[0][2]["seed_mean_error_mm"]
    n_seeds = len(ref)
    print(f"{_cpu()}, {cores} cores; {a.config}, frames {a.frames}, seeds {a.seeds} ({n_seeds} runs)\n")
    print("| how | wall-clock (s) | speed-up vs serial 1 thread | mean error (mm) | per-seed means equal to serial 1 thread |")
    print("|---|---|---|---|---|")
    for name, sec, r in results:
        same = "yes" if r["seed_mean_error_mm"] == ref else "no"
        print(f"| {name} | {sec:.1f} | {results[0][1] / sec:.2f} | {r['mean_error_mm']:.2f} | {same} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
