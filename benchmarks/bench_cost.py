"""Medians of the hot-path pieces, eager and torch.compile'd: FK alone, one cost evaluation, cost +
derivative (the ICP step's forward-mode jvp, and an autograd backward for comparison), one whole ICP
step, N = 32 particles x 256 points x 48 spheres; plus preprocessing (``observe``) of one 320x240 frame
(paper: 2 ms) with both backends.

    python benchmarks/bench_cost.py [--repeats 200] [--threads 1] [--json out.json]

Two forms are timed: the public API (``HandModel.__call__``, ``Cost``: particles first, what user code
calls) and the optimizer's hot path (``fk_channels`` / ``residual_terms_t``: pure tensor functions,
particles last, compiled with the optimizer's inductor options).  Compiled rows are steady-state medians;
the one-time compile is listed separately.  The machine is shared: the load average is printed with
the table, and rows are timed interleaved so that load changes hit all of them alike.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch


def _interleaved(fns: dict, repeats: int, warmup: int = 5) -> dict:
    """name -> zero-arg callable; all timed round-robin. Returns name -> median ms."""
    for f in fns.values():
        for _ in range(warmup):
            f()
    ts = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            ts[k].append(time.perf_counter() - t0)
    return {k: float(np.median(v) * 1e3) for k, v in ts.items()}


def _compile(fn, options=None):
    """torch.compile ``fn`` (static shapes, one graph); returns (compiled fn, its first-call seconds)."""
    return torch.compile(fn, dynamic=False, fullgraph=True, options=options)


def _frame(seed: int = 0):
    """A synthetic subject-1 frame (LibHand mesh render with sensor noise) and its pose."""
    from torchhand.synth import render_frame
    from torchhand.synth.motion import subject1_motion

    theta = torch.as_tensor(subject1_motion())[seed]
    return render_frame(theta, scale=1.1, seed=seed), theta


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=200)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    from torchhand import Camera, Cost, HandModel, ObservationConfig, observe
    from torchhand.cost import ObservationTensors, residual_terms_t
    from torchhand.model.hand import fk_channels
    from torchhand.optim import icp_pso
    from torchhand.optim.icp import gauss_newton_step_t
    from torchhand.optim.particles import init_particles

    model = HandModel(scale=1.1)
    depth, theta = _frame(0)
    cam = Camera.msra()
    obs = observe(depth, cam, generator=torch.Generator().manual_seed(0))
    ot = ObservationTensors.from_observation(obs)
    cost = Cost(model, ot)
    x = init_particles(model, theta, 32, torch.Generator().manual_seed(0))  # (32, 26)
    param = torch.randint(26, (32,), generator=torch.Generator().manual_seed(1))
    tangent = torch.nn.functional.one_hot(param, 26).float()

    # the optimizer's constants and layout
    opt = icp_pso.Optimizer(model, icp_pso.OptimConfig())
    const = opt.const
    fr = icp_pso._Frame.of(ot, torch.float32)
    xt = x.T.contiguous()
    tangent_t = tangent.T.contiguous()
    scale = model.scale
    options = dict(icp_pso._OPTIONS)

    def api_fk(t):
        return model(t)

    def api_cost(t):
        return cost(t).total

    def api_jvp(t):
        return torch.func.jvp(cost.residuals, (t,), (tangent,))

    def api_backward(t):
        t = t.detach().requires_grad_(True)
        return torch.autograd.grad(cost(t).total.sum(), t)[0]

    def res_t(t):
        c, _ = fk_channels(t, const.fk, scale)
        return residual_terms_t(c, const.radii, fr.points_t, fr.depth, fr.dist_mm, fr.intrinsics, const.sqrt_w,
                                const.pairs)

    def hot_fk(t):
        return fk_channels(t, const.fk, scale)

    def hot_cost(t):
        return sum((r * r).sum(0) for r in res_t(t))

    def hot_jvp(t):
        return torch.func.jvp(res_t, (t,), (tangent_t,))

    def hot_step(t):
        return gauss_newton_step_t(res_t, t, param, const.max_step, const.lower, const.upper)

    rows = [("FK", api_fk, hot_fk), ("one cost evaluation", api_cost, hot_cost),
            ("cost + jvp (dr/dtheta_j, the ICP step's derivative)", api_jvp, hot_jvp),
            ("cost + autograd backward (full gradient)", api_backward, None),
            ("one ICP step (jvp, 1-D Gauss-Newton, clamp)", None, hot_step)]
    fns, compile_s = {}, {}
    for name, api, hot in rows:
        for form, f, arg, opts in (("api", api, x, None), ("hot", hot, xt, options)):
            if f is None:
                continue
            fns[(name, form, "eager")] = (lambda f=f, arg=arg: f(arg))
            if form == "api" and f is api_backward:
                continue  # autograd.grad inside torch.compile breaks the graph; eager only
            fc = _compile(f, opts)
            t0 = time.perf_counter()
            fc(arg)
            compile_s[(name, form)] = time.perf_counter() - t0
            fns[(name, form, "compiled")] = (lambda fc=fc, arg=arg: fc(arg))
    load = os.getloadavg()
    med = _interleaved(fns, a.repeats)
    pre = {b: _interleaved({b: lambda b=b: observe(depth, cam, ObservationConfig(backend=b),
                                                   torch.Generator().manual_seed(0))}, max(20, a.repeats // 4))[b]
           for b in ("kornia", "opencv")}

    out = {"cores": os.cpu_count(), "torch": torch.__version__, "threads": torch.get_num_threads(),
           "loadavg": load, "repeats": a.repeats, "rows": [], "preprocess_ms": pre}
    print(f"bench_cost: {os.cpu_count()} cores, torch {torch.__version__}, {torch.get_num_threads()} thread(s), "
          f"load average {load[0]:.2f}, medians of {a.repeats} interleaved calls, N=32, 256 points, 48 spheres")
    print("| piece | form | eager (ms) | compiled (ms) | speed-up | compile (s) |")
    print("|---|---|---|---|---|---|")
    for name, api, hot in rows:
        for form in ("api", "hot"):
            e = med.get((name, form, "eager"))
            if e is None:
                continue
            c = med.get((name, form, "compiled"))
            cs = compile_s.get((name, form))
            label = "public API (N, ...)" if form == "api" else "hot path (particles last)"
            print(f"| {name} | {label} | {e:.3f} | " + (f"{c:.3f} | {e / c:.1f}x | {cs:.1f} |" if c else "- | - | - |"))
            out["rows"].append({"piece": name, "form": form, "eager_ms": e, "compiled_ms": c, "compile_s": cs})
    for b, ms in pre.items():
        print(f"| preprocessing, one 320x240 frame (observe, {b}) | - | {ms:.2f} | - | - | - |")
    print("(paper: 2 ms preprocessing; the ICP step must cost ~0.15 ms for 25 FPS at 220 evaluations per frame)")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
