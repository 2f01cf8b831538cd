"""What each optimizer-side optimisation buys, measured in one run: the compiled ICP-PSO frame
(32 particles x 20 generations x 10 steps, k = 4, 256 points) with one option taken away at a time,
against eager.  Each variant compiles its own graph (30-60 s each); medians over repeats after that.

    python benchmarks/ablate_optimizer.py [--repeats 15] [--threads 2] [--markdown out.md]

Variants: the shipped configuration (generations and steps as nested scans: the graph holds one
generation's code); without inductor's C++ wrapper; with inductor's bounds check on every gathered
element; eager; correspondences refreshed every 2 or 10 ICP steps instead of every step; the subset ICP
step (with and without the refresh) for comparison; ``cpp.min_chunk_size`` 65536 (the ICP step's small
loops serial, as ``omp single`` blocks), every loop serial, and on AVX-512 machines 512-bit vectors
instead of 256-bit ones.  ``--unrolled`` adds the 20 generations unrolled in the graph (a scan over the
steps only): its compile takes more than 8 minutes on two cores, which is why the generations are a
scan too.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--markdown", default=None)
    p.add_argument("--unrolled", action="store_true",
                   help="also the 20 generations unrolled in one graph (its compile ran > 8 min here)")
    p.add_argument("--only", nargs="*", default=None,
                   help="run the shipped variant and those whose name contains one of these words")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    from torchhand import OptimConfig, Optimizer
    from torchhand.bench import _rendered_frame
    from torchhand.cost import ObservationTensors
    from torchhand.optim import icp_pso

    model, obs, init = _rendered_frame(0, 32)
    ot = ObservationTensors.from_observation(obs)
    shipped = (dict(icp_pso._OPTIONS), icp_pso._LOOP)
    # (name, inductor options, loop, compiled, OptimConfig settings)
    variants = [
        ("shipped: one compiled call per frame, C++ wrapper, no per-gather bounds check", shipped[0], "scan", True, {}),
        ("without the C++ wrapper", {**shipped[0], "cpp_wrapper": False}, "scan", True, {}),
        ("with per-gather bounds checks", {**shipped[0], "assert_indirect_indexing": True}, "scan", True, {}),
        ("eager", shipped[0], "python", False, {}),
        # inductor parallelises a loop only above cpp.min_chunk_size elements per thread
        ("only the large loops parallel (cpp.min_chunk_size 65536 instead of 512)",
         {**shipped[0], "cpp.min_chunk_size": 65536}, "scan", True, {}),
        ("every loop serial (cpp.min_chunk_size 2^30)",
         {**shipped[0], "cpp.min_chunk_size": 2 ** 30}, "scan", True, {}),
        *([("512-bit vectors (inductor's default simdlen on AVX-512 instead of 256)",
            {k: v for k, v in shipped[0].items() if k != "cpp.simdlen"}, "scan", True, {})]
          if "cpp.simdlen" in shipped[0] else []),
        ("correspondences refreshed every 2 ICP steps", shipped[0], "scan", True, {"refresh_every": 2}),
        ("correspondences refreshed once per generation (every 10 steps)", shipped[0], "scan", True,
         {"refresh_every": 10}),
        ("the subset ICP step, 3 parameters per step", shipped[0], "scan", True, {"subset_size": 3}),
        ("the subset step, correspondences refreshed every 2 steps", shipped[0], "scan", True,
         {"subset_size": 3, "refresh_every": 2}),
    ]
    if a.only:
        variants = [variants[0]] + [v for v in variants[1:] if any(w in v[0] for w in a.only)]
    if a.unrolled:
        variants.insert(3, ("generations unrolled in the graph (scan over the steps only)", shipped[0], "scan-steps",
                            True, {}))
    rows = []
    for name, options, loop, comp, settings in variants:
        icp_pso._OPTIONS.clear()
        icp_pso._OPTIONS.update(options)
        icp_pso._LOOP = loop
        icp_pso._COMPILED.clear()
        torch._dynamo.reset()
        opt = Optimizer(model, OptimConfig(compile=comp, **settings))
        t0 = time.perf_counter()
        first = opt(ot, init, torch.Generator().manual_seed(1))
        first_s = time.perf_counter() - t0
        ts = []
        for _ in range(a.repeats if comp else max(3, a.repeats // 5)):
            t0 = time.perf_counter()
            opt(ot, init, torch.Generator().manual_seed(1))
            ts.append(time.perf_counter() - t0)
        rows.append((name, float(np.median(ts) * 1e3), first_s, float(first.best_cost)))
        print(f"{name}: {rows[-1][1]:.1f} ms/frame (first call {first_s:.1f} s)", flush=True)
    icp_pso._OPTIONS.clear()
    icp_pso._OPTIONS.update(shipped[0])
    icp_pso._LOOP = shipped[1]
    base = rows[0][1]
    md = [f"ablate_optimizer: {os.cpu_count()} cores, torch {torch.__version__}, {a.threads} threads, load average "
          f"{os.getloadavg()[0]:.1f}; ICP-PSO 32 x 20 x 10, k = 4, 256 points; medians", "",
          "| variant | ms per frame | vs shipped | first call (s) | best cost |", "|---|---|---|---|---|"]
    md += [f"| {n} | {ms:.1f} | {ms / base:.2f}x | {fs:.1f} | {c:.1f} |" for n, ms, fs, c in rows]
    text = "\n".join(md) + "\n"
    print(text)
    if a.markdown:
        Path(a.markdown).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
