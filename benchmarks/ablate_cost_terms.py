"""What each part of the cost costs inside the compiled ICP-PSO frame, by paired probes.

    python benchmarks/ablate_cost_terms.py [--pairs 60] [--threads 2] [--only WORD ...] [--markdown out.md]

A probe is the shipped frame (32 particles x 20 generations x 10 ICP steps, k = 4, 256 points) compiled
with one function of ``torchhand.cost`` replaced, or with one inductor option changed.  Most probes give
wrong answers on purpose (no square root, no silhouette term, ...): they bound what that part can cost,
they are not candidates.  Unlike ``ablate_optimizer.py`` (one variant after the other) the probe and the
shipped frame live in one process and their calls alternate, probe, shipped, probe, ...: on this
shared machine the same variant's median moves by 10+ ms between runs a minute apart, and alternation
puts both sides of a pair in the same minute.  The table gives both medians and the median of the
per-pair ratios (probe / shipped); 1 - ratio is the part's share of the frame.

How a probe is compiled: dynamo keeps one cache per code object, guarded on the globals it read, so
each probe gets a copy of the frame function's code object of its own, and its calls run with its
replacement in place (the guards then match its entry; the shipped calls run with the originals).
"""
from __future__ import annotations

import argparse
import os
import statistics
import time
import types
from pathlib import Path

import torch

from torchhand.cost import nearest_sphere_t as _shipped_table

# --- the probes' replacements of torchhand.cost functions (timing bounds, not candidates) -------------

def _table_without_sqrt(points_t, centers_t, radii):
    """The nearest-sphere table with squared distances (a scaled d^2 instead of sqrt(d^2)): what the
    square root costs.  Picks wrong spheres."""
    k = centers_t.shape[1]
    c = centers_t.detach()
    px, py, pz = (points_t[i][:, None, None] for i in range(3))
    d2 = (px - c[0]) ** 2 + (py - c[1]) ** 2 + (pz - c[2]) ** 2
    dist = (d2 * 0.01 - radii[:, None]).abs()
    slot = torch.arange(k, dtype=torch.int32, device=dist.device)[:, None]
    key = (((dist * 1024.0).to(torch.int32) << 6) | slot).amin(1)
    return (key & 63).clamp(max=k - 1).long()


def _no_table(points_t, centers_t, radii):
    """Fixed correspondences (point s -> sphere s mod 48), no table: the table plus the point term's
    gathers (the fixed index is the same for every particle, so its lookups are contiguous loads)."""
    s, n = points_t.shape[1], centers_t.shape[2]
    return (torch.arange(s, device=points_t.device)[:, None] % centers_t.shape[1]).expand(s, n)


def _shared_correspondences(points_t, centers_t, radii):
    """The full table, but every particle then uses the same sphere per point (the largest index over
    particles): the point term's per-particle gathers become contiguous loads."""
    idx = _shipped_table(points_t, centers_t, radii)
    return idx.amax(1, keepdim=True).expand_as(idx)


def _no_silhouette(centers_t, depth, dist_mm, intrinsics):
    return centers_t[2] * 0


def _no_collision(centers_t, radii, pairs):
    return centers_t[2, :1] * 0


# (name, {cost function name: replacement}, inductor options)
PROBES = [
    ("nearest-sphere table without its square root", {"nearest_sphere_t": _table_without_sqrt}, {}),
    ("no table: fixed correspondences (table + point-term gathers)", {"nearest_sphere_t": _no_table}, {}),
    ("one sphere per point for all particles (point-term gathers -> loads)",
     {"nearest_sphere_t": _shared_correspondences}, {}),
    ("no silhouette term", {"silhouette_residuals_t": _no_silhouette}, {}),
    ("no collision term", {"collision_residuals_t": _no_collision}, {}),
    ("inductor -ffp-contract=fast (multiply-adds fused; a real candidate)", {},
     {"cpp.enable_floating_point_contract_flag": "fast"}),
    ("inductor's default realize_reads_threshold 4 (shipped: 8)", {}, {"realize_reads_threshold": 4}),
]


def _frame(model, cfg, replacements: dict, options: dict, tag: str):
    """The compiled frame function whose calls run with ``replacements`` in ``torchhand.cost``."""
    import torchhand.cost as cost
    from torchhand.optim import icp_pso

    f = icp_pso._make_frame(model.scale, cfg, "scan")
    f = types.FunctionType(f.__code__.replace(co_name=f"run_{tag}"), f.__globals__, f"run_{tag}",
                           f.__defaults__, f.__closure__)
    shipped_options = dict(icp_pso._OPTIONS)
    icp_pso._OPTIONS.update(options)
    try:
        compiled = icp_pso._compile(f)  # torch.compile copies the options now
    finally:
        icp_pso._OPTIONS.clear()
        icp_pso._OPTIONS.update(shipped_options)
    originals = {name: getattr(cost, name) for name in replacements}

    def call(*args):
        for name, fn in replacements.items():
            setattr(cost, name, fn)
        try:
            return compiled(*args)
        finally:
            for name, fn in originals.items():
                setattr(cost, name, fn)

    return call


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pairs", type=int, default=60, help="alternating probe/shipped calls per probe")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--only", nargs="*", default=None, help="probes whose name contains one of these words")
    p.add_argument("--markdown", default=None)
    a = p.parse_args(argv)
    from torchhand.allocator import allocation, speed_up_allocation

    if argv is None:  # as the tracker benchmark: on tcmalloc when installed, else the tensor cache
        speed_up_allocation()
    torch.set_num_threads(a.threads)
    from tqdm import tqdm

    from torchhand import OptimConfig, Optimizer
    from torchhand.bench import _rendered_frame
    from torchhand.cost import ObservationTensors

    probes = [pr for pr in PROBES if not a.only or any(w in pr[0] for w in a.only)]
    if not probes:
        p.error(f"no probe matches {a.only}; probes: {[pr[0] for pr in PROBES]}")
    cfg = OptimConfig(compile=True)
    model, obs, init = _rendered_frame(0, cfg.num_particles)
    opt = Optimizer(model, cfg)
    ot = ObservationTensors.from_observation(obs)

    def args():  # the shipped optimizer's inputs, fresh each call (a frame function may not alias them)
        return opt._frame_inputs(ot, init, torch.Generator().manual_seed(1))

    t0 = time.perf_counter()
    shipped = _frame(model, cfg, {}, {}, "shipped")
    ref = shipped(*args())[1]
    print(f"shipped frame compiled in {time.perf_counter() - t0:.0f} s; best cost {float(ref[-1]):.4f}", flush=True)
    rows = []
    for i, (name, replacements, options) in enumerate(probes):
        probe = _frame(model, cfg, replacements, options, f"probe{i}")
        out = probe(*args())[1]
        ta, tb = [], []
        for _ in tqdm(range(a.pairs), desc=name[:40], leave=False):
            for fn, ts in ((probe, ta), (shipped, tb)):
                inputs = args()
                t0 = time.perf_counter()
                fn(*inputs)
                ts.append((time.perf_counter() - t0) * 1e3)
        ratio = statistics.median(x / y for x, y in zip(ta, tb))
        rows.append((name, statistics.median(ta), statistics.median(tb), ratio, torch.equal(out, ref)))
        print(f"{name}: {rows[-1][1]:.2f} vs {rows[-1][2]:.2f} ms, ratio {ratio:.3f}", flush=True)
    md = [f"ablate_cost_terms: {os.cpu_count()} cores, torch {torch.__version__}, {a.threads} threads, allocation "
          f"{allocation()}, load average {os.getloadavg()[0]:.1f}; ICP-PSO 32 x 20 x 10, k = 4, 256 points; "
          f"{a.pairs} alternating pairs per probe", "",
          "| probe | probe (ms) | shipped, same pairs (ms) | median paired ratio | share of the frame | same result |",
          "|---|---|---|---|---|---|"]
    md += [f"| {n} | {pa:.2f} | {pb:.2f} | {r:.3f} | {1 - r:.0%} | {'yes' if same else 'no'} |"
           for n, pa, pb, r, same in rows]
    text = "\n".join(md) + "\n"
    print(text)
    if a.markdown:
        Path(a.markdown).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
