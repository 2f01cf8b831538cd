"""The real-time benchmark: the paper's tracker configuration on a synthetic subject-1 clip.

Prints (medians over frames after warm-up): end-to-end FPS (``step_fps``: wall clock per ``Tracker.step``, as
every command reports it) and the per-stage table next to the paper's
2 / 2 / 1 / 35 ms; eager vs torch.compile (optimizer and end to end) with the one-time compile cost;
1 vs 2 threads; wall-clock FPS of sequential vs pipelined tracking with the correspondences searched every
ICP step or once per generation (paper and fast presets); a particles x points scaling table with fitted growth exponents; peak resident memory
over a long run (in a fresh process that only tracks, and in this one); PSO (128) and ICP (40) at their equal-time budgets; and the accuracy check (mean
6-joint error eager vs compiled).  Writes JSON and a markdown table.

    torchhand bench [--smoke | --quick] [--frames 30] [--long 1000] [--no-compile] --json out.json --markdown out.md
    torchhand bench --contention [--settings auto,1,2,2:passive] [--rounds 3]   (torchhand/bench_load.py)
    torchhand bench --soak 10000

(``python benchmarks/bench_tracker.py`` in a clone, ``python -m torchhand.bench``: the same program.)
"""
from __future__ import annotations

import argparse
import atexit
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from torchhand.eval.metrics import step_fps
from torchhand.runtime import parse_threads

PAPER_MS = {"preprocess": 2.0, "detect": 2.0, "init": 1.0, "optimize": 35.0}
_COMPILED_PASSES = 3  # passes of the clip behind the compiled per-stage medians
# --smoke: every section of the program at toy size (a check that it runs, e.g. from an installed wheel;
# its numbers measure nothing): every optimizer call's size, and the scaling grid's corners
_SMOKE_OPTIM = {"generations": 1, "icp_steps": 2}
_SMOKE_GRID = [(8, 128), (8, 256), (32, 128), (32, 256)]


def _cpu() -> str:
    """The processor's model name and the vector instruction set PyTorch's kernels use, e.g. "Intel(R) Xeon(R)
    Processor, AVX512": this shared machine has changed between runs, and the speed changes with it."""
    import platform

    name = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            name = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), name)
    except OSError:
        pass
    return f"{name or 'unknown processor'}, {torch.backends.cpu.get_cpu_capability()}"


def _clip(frames: int, directory=None):
    """The synthetic subject-1 clip: (depths, joints, poses, its directory).  Rendered into a new temporary
    directory (removed when this process exits), or read from ``directory`` where an earlier call put it."""
    from torchhand.data.msra14 import open_subject
    from torchhand.synth.dataset import synthesize_subject

    if directory is None:
        d = Path(tempfile.mkdtemp(prefix="torchhand_bench_"))
        atexit.register(shutil.rmtree, d, True)
        synthesize_subject(d, "Subject1", frames=f"0:{frames}", scale=1.1, noise=True, seed=0, progress=False)
    else:
        d = Path(directory)
    sub = open_subject(d, "Subject1")
    poses = torch.as_tensor(np.load(d / "Subject1" / "poses.npy"))
    if len(sub) != frames:
        raise ValueError(f"{d} holds a {len(sub)}-frame clip, not {frames} frames")
    return [sub.depth(i) for i in range(len(sub))], sub.joints, poses, d


def _probe_frame(depth, theta, particles: int = 32):
    """An optimizer probe's inputs at the true pose ``theta`` (26,): (model, the Observation of ``depth``
    with the true pose's wrist cut, seed 0, particles (N, 26) around the true pose, seed 0)."""
    from torchhand import Camera, HandModel, init_particles, observe
    from torchhand.tracker import wrist_cut_plane

    model = HandModel(scale=1.1)
    obs = observe(depth, Camera.msra(), generator=torch.Generator().manual_seed(0),
                  cut=wrist_cut_plane(model, theta, 15))
    return model, obs, init_particles(model, theta, particles, torch.Generator().manual_seed(0))


def _rendered_frame(index: int = 0, particles: int = 32):
    """The optimizer probes' frame: subject 1's pose ``index`` rendered without the clip's sensor noise, seed 0
    (``_probe_frame``'s model, Observation and particles)."""
    from torchhand.synth import render_frame
    from torchhand.synth.motion import subject1_motion

    theta = torch.as_tensor(subject1_motion())[index].float()
    return _probe_frame(render_frame(theta, scale=1.1, seed=0), theta, particles)


def _track(cfg, depths, joints, poses, cycles: int = 1, rss: bool = False):
    """Track the clip ``cycles`` times (restarting from the ground truth each cycle): per-frame stage
    timings, errors (mm), the first frame's seconds, resident memory (MB, with ``rss``) and the wall-clock
    seconds of every ``step`` (``step_fps``'s input)."""
    import psutil

    from torchhand import Camera, Tracker
    from torchhand.eval.metrics import joint_error

    tracker = Tracker(cfg)
    cam = Camera.msra()
    stages, errors, rss_mb, walls = [], [], [], []
    first = None
    for c in range(cycles):
        tracker.reset(poses[0])
        for i, d in enumerate(depths):
            t0 = time.perf_counter()
            r = tracker.step(d, cam)
            walls.append(time.perf_counter() - t0)
            if first is None:
                first = walls[-1]
            stages.append(r.timings_ms)
            errors.append(float(joint_error(r.joints[None], torch.tensor(joints[i], dtype=torch.float32)[None])[0]))
            if rss:
                rss_mb.append(psutil.Process().memory_info().rss / 2**20)
    return stages, errors, first, rss_mb, walls


def _memory(cfg, depths, joints, poses, cycles: int, frames: int) -> dict:
    """Resident memory while tracking the clip ``cycles`` times: after the first clip, at the end, and
    this process's peak (MB)."""
    _, _, _, rss, _ = _track(cfg, depths, joints, poses, cycles=cycles, rss=True)
    return {"rss_mb_start": rss[min(len(rss) - 1, frames)], "rss_mb_end": rss[-1], "peak_rss_mb": _peak_rss_mb(),
            "rss_frames": len(rss)}


def _peak_rss_mb() -> float:
    """This process's peak resident memory (MB).  Linux's VmHWM, not getrusage's ru_maxrss: a process
    started by fork + exec inherits the parent's peak in ru_maxrss (the fork copies the parent's
    address space, whose high-water mark exec carries over), so a fresh process would report at least
    the benchmark's own peak."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _first_frame(cfg, depths, poses) -> dict:
    """A fresh process's start: seconds from building the tracker to its first tracked frame (the compile,
    or loading it from inductor's on-disk caches), the pose it gives, and the caches' counters."""
    from torch._dynamo.utils import counters

    from torchhand import Camera, Tracker

    t0 = time.perf_counter()
    tracker = Tracker(cfg)
    tracker.reset(poses[0])
    pose = tracker.step(depths[0], Camera.msra()).pose
    seconds = time.perf_counter() - t0
    caches = {k: v for group in ("aot_autograd", "inductor") for k, v in counters[group].items() if "cache" in k}
    return {"seconds": seconds, "pose": pose.tolist(), "caches": caches}


def _in_fresh_process(args: list, env: dict | None = None) -> dict:
    """This benchmark run again in a new process with ``args`` (one of the ``--*-only`` modes); its JSON line."""
    done = subprocess.run([sys.executable, "-m", "torchhand.bench", *args], env=env, capture_output=True, text=True,
                          check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def _fresh_starts(args: list) -> dict:
    """Two fresh processes on one new, empty inductor cache directory: the first compiles everything
    (what a user's first run does), the second loads what the first saved (every later run)."""
    with tempfile.TemporaryDirectory(prefix="torchhand_bench_cache_") as cache:
        env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=cache)
        cold, warm = (_in_fresh_process(args + ["--first-frame-only"], env) for _ in range(2))
    return {"cold_s": cold["seconds"], "warm_s": warm["seconds"], "same_pose": cold["pose"] == warm["pose"],
            "cold_caches": cold["caches"], "warm_caches": warm["caches"]}


def _throughput(cfg, depths, joints, poses, pipelined: bool, repeats: int = 3):
    """Wall-clock FPS over the whole clip (median of ``repeats`` passes after a warm-up pass) and the mean
    6-joint error of the last pass: the measure that counts for ``Tracker.track(pipelined=True)``, whose
    per-stage timings overlap."""
    from torchhand import Camera, Tracker
    from torchhand.eval.metrics import joint_error

    tracker, cam = Tracker(cfg), Camera.msra()
    fps = []
    for rep in range(repeats + 1):
        tracker.reset(poses[0])
        t0 = time.perf_counter()
        results = list(tracker.track(depths, cam, pipelined=pipelined))
        if rep:
            fps.append(len(depths) / (time.perf_counter() - t0))
    truth = torch.tensor(np.asarray(joints[: len(depths)]), dtype=torch.float32)
    err = joint_error(torch.stack([r.joints for r in results]), truth)
    return float(np.median(fps)), float(err.mean())


def _stage_medians(stages, skip: int = 1):
    s = stages[skip:] or stages
    keys = ["preprocess", "detect", "init", "optimize", "rest", "total"]
    return {k: float(np.median([x.get(k, 0.0) for x in s])) for k in keys}


def _opt_ms(model, optim_cfg, obs, theta, repeats: int) -> tuple[float, float]:
    """(median ms of one optimizer call after a first call, that first call's seconds: the compile)."""
    from torchhand import Optimizer, init_particles

    opt = Optimizer(model, optim_cfg)
    init = init_particles(model, theta, optim_cfg.num_particles, torch.Generator().manual_seed(0))
    t0 = time.perf_counter()
    opt(obs, init, torch.Generator().manual_seed(1))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        opt(obs, init, torch.Generator().manual_seed(1))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts) * 1e3), first


def _compare_configs(names: list, depths, joints, poses, passes: int) -> dict:
    """``--configs``: presets side by side, compiled, end to end on the clip.  The presets take turns pass by
    pass (a pass: the clip from the ground truth), so that a shared machine's slow phases fall on all of
    them alike.  Per preset: the first frame's seconds (compile, or load from inductor's disk cache), the
    per-stage medians over the passes after the first frame, FPS (``step_fps``: wall clock per step), the mean 6-joint
    error of the first pass, and resident memory after the first and the last pass (MB)."""
    import psutil

    from torchhand import Camera, Tracker, TrackerConfig
    from torchhand.eval.metrics import joint_error

    cam, truth = Camera.msra(), torch.tensor(np.asarray(joints[: len(depths)]), dtype=torch.float32)
    rows = {}
    for name in names:
        cfg = replace(TrackerConfig.load(name), scale=1.1)
        rows[name] = {"tracker": Tracker(replace(cfg, optim=replace(cfg.optim, compile=True))), "stages": [],
                      "rss_mb": [], "walls": []}
    for k in range(passes):
        for name, row in rows.items():
            tracker = row["tracker"]
            tracker.reset(poses[0])
            results = []
            for i, d in enumerate(depths):
                t0 = time.perf_counter()
                results.append(tracker.step(d, cam))
                row["walls"].append(time.perf_counter() - t0)
                if k == 0 and i == 0:
                    row["first_frame_s"] = row["walls"][-1]
                elif i > 0:
                    row["stages"].append(results[-1].timings_ms)
            if k == 0:
                row["error_mm"] = float(joint_error(torch.stack([r.joints for r in results]), truth).mean())
            row["rss_mb"].append(psutil.Process().memory_info().rss / 2**20)
    out = {}
    for name, row in rows.items():
        st = _stage_medians(row["stages"], skip=0)
        out[name] = {"fps": step_fps(row["walls"]), "stages_ms": st, "first_frame_s": row["first_frame_s"],
                     "error_mm": row["error_mm"], "rss_mb_first_pass": row["rss_mb"][0], "rss_mb_last_pass": row["rss_mb"][-1]}
    return out


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    if {"--contention", "--soak", "--worker"} & {x.split("=")[0] for x in args}:
        from torchhand.bench_load import main as load_main  # speed under load, long runs: their own program

        return load_main(args)
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true", help="short clip, short long-run, 2-generation scaling probes")
    p.add_argument("--smoke", action="store_true",
                   help="the smallest run, a check that the program works (with --no-compile: seconds, no compiler): "
                        "a 2-frame clip, every optimizer call 1 generation of 2 ICP steps, one variant, a 2x2 "
                        "scaling grid; its numbers measure nothing")
    p.add_argument("--frames", type=int, default=None, help="clip length (default 30, quick 6, smoke 2)")
    p.add_argument("--long", type=int, default=None, help="frames of the memory run (default 1000, quick 24, smoke 2)")
    p.add_argument("--threads", type=parse_threads, default=None,
                   help="intra-op threads (default: as the commands run, torchhand.runtime's choice)")
    p.add_argument("--no-compile", action="store_true")
    p.add_argument("--json", default=None)
    p.add_argument("--markdown", default=None)
    p.add_argument("--no-progress", dest="progress", action="store_false")
    p.add_argument("--memory-only", action="store_true",
                   help="only the memory run, in this process; prints its JSON (what the full run spawns)")
    p.add_argument("--first-frame-only", action="store_true",
                   help="only the first compiled frame, in this process; prints its JSON (what the full run spawns "
                        "twice on an empty inductor cache)")
    p.add_argument("--configs", default=None,
                   help="comma-separated presets (e.g. paper.yaml,default.yaml): only their end-to-end rows, "
                        "compiled, the presets taking turns pass by pass")
    p.add_argument("--passes", type=int, default=3, help="passes of the clip per preset with --configs")
    p.add_argument("--clip-dir", default=None,
                   help="read the clip from this directory instead of rendering it (the full run passes its own "
                        "to the --memory-only and --first-frame-only processes)")
    a = p.parse_args(argv)
    from torchhand import runtime
    from torchhand.allocator import allocation

    # run as a script, the allocation as the CLI sets it up (there main did it before parsing)
    a.threads = runtime.configure(threads=a.threads, allocation=argv is None).threads
    short = a.quick or a.smoke
    frames = a.frames or (2 if a.smoke else 6 if a.quick else 30)
    long_frames = a.long or (2 if a.smoke else 24 if a.quick else 1000)
    from tqdm import tqdm

    from torchhand import Camera, HandModel, OptimConfig, TrackerConfig, observe
    from torchhand.cost import ObservationTensors
    from torchhand.tracker import wrist_cut_plane

    depths, joints, poses, clip_dir = _clip(frames, a.clip_dir)
    if a.configs:
        names = [c.strip() for c in a.configs.split(",") if c.strip()]
        res = {"cpu": _cpu(), "torch": torch.__version__, "threads": a.threads, "frames": frames,
               "passes": a.passes, "loadavg_start": os.getloadavg(),
               "configs": _compare_configs(names, depths, joints, poses, a.passes), "loadavg_end": os.getloadavg()}
        print(f"{res['cpu']}, {a.threads} threads, {frames} frames x {a.passes} passes, load average "
              f"{res['loadavg_start'][0]:.1f} -> {res['loadavg_end'][0]:.1f}")
        print(f"{'preset':<16} {'FPS':>6} {'total':>7} {'optimize':>8} {'prep+det+init':>13} {'error mm':>8} "
              f"{'1st frame s':>11} {'RSS MB':>13}")
        for name, r in res["configs"].items():
            st = r["stages_ms"]
            print(f"{name:<16} {r['fps']:6.1f} {st['total']:7.1f} {st['optimize']:8.1f} "
                  f"{st['preprocess'] + st['detect'] + st['init']:13.1f} {r['error_mm']:8.2f} {r['first_frame_s']:11.1f} "
                  f"{r['rss_mb_first_pass']:6.0f}->{r['rss_mb_last_pass']:.0f}")
        if a.json:
            Path(a.json).write_text(json.dumps(res, indent=1))
        return 0
    base = replace(TrackerConfig.load("paper.yaml"), scale=1.1)
    base = replace(base, optim=replace(base.optim, compile=False))  # the eager reference; compiled below
    if a.smoke:
        base = replace(base, optim=replace(base.optim, **_SMOKE_OPTIM))
    if a.first_frame_only:
        print(json.dumps(_first_frame(replace(base, optim=replace(base.optim, compile=True)), depths, poses)))
        return 0
    if a.memory_only:
        mem_cfg = replace(base, optim=replace(base.optim, compile=not a.no_compile))
        print(json.dumps(_memory(mem_cfg, depths, joints, poses, max(1, long_frames // frames), frames)))
        return 0
    out = {"cores": os.cpu_count(), "cpu": _cpu(), "torch": torch.__version__, "threads": a.threads, "frames": frames,
           "allocator": allocation(),
           "config": "paper (ICP-PSO, 32 particles, 20 generations, m=10, k=4, 256 points, finger init)",
           "loadavg_start": os.getloadavg()}
    if a.smoke:
        out["smoke"] = True

    st_e, err_e, _, _, walls = _track(base, depths, joints, poses)
    out["stages_ms_eager"] = _stage_medians(st_e)
    out["fps_eager"] = step_fps(walls)
    out["error_eager_mm"] = float(np.mean(err_e))
    if not a.no_compile:
        comp_cfg = replace(base, optim=replace(base.optim, compile=True))
        # three passes of the clip (the error from the first, as the eager one): a compiled frame is short,
        # and a median over 90 frames rides out the shared machine's bursts better than one over 30
        st_c, err_c, first, _, walls = _track(comp_cfg, depths, joints, poses, cycles=_COMPILED_PASSES)
        out["stages_ms"] = _stage_medians(st_c)
        out["stage_passes"] = _COMPILED_PASSES
        out["fps"] = step_fps(walls)
        out["compile_first_frame_s"] = first
        out["error_compiled_mm"] = float(np.mean(err_c[: len(depths)]))
        out["accuracy_delta_mm"] = abs(out["error_compiled_mm"] - out["error_eager_mm"])
        out["compile_speedup"] = out["stages_ms_eager"]["optimize"] / out["stages_ms"]["optimize"]
        out["compile_speedup_end_to_end"] = out["fps"] / out["fps_eager"]
    else:
        out["stages_ms"], out["fps"], out["compile_speedup"] = out["stages_ms_eager"], out["fps_eager"], 1.0
    run_cfg = comp_cfg if not a.no_compile else base

    # 1 vs 2 threads, end to end on the same clip
    out["fps_by_threads"] = {}
    for n in (1, 2):
        torch.set_num_threads(n)
        _, _, _, _, walls = _track(run_cfg, depths[: max(3, frames // 2)], joints, poses)
        out["fps_by_threads"][n] = step_fps(walls)
    torch.set_num_threads(a.threads)

    # end to end, wall clock: sequential steps against the pipelined loop, with the paper's correspondence
    # search every ICP step and once per generation (OptimConfig.refresh_every)
    # (and configs/fast.yaml: 24 particles x 10 generations)
    # (and configs/realtime.yaml: the paper's settings with refresh_every 10 and 14 generations)
    out["variants"] = {}
    variants = [("paper", run_cfg, (1, 10))]
    for name, refreshes in (("fast.yaml", (1, 10)), ("realtime.yaml", (10,))):
        cfg = replace(TrackerConfig.load(name), scale=1.1)
        variants.append((name, replace(cfg, optim=replace(cfg.optim, compile=run_cfg.optim.compile)), refreshes))
    if a.smoke:
        variants = [(variants[0][0], variants[0][1], variants[0][2][:1])]
    for name, vbase, refreshes in variants:
        for refresh in refreshes:
            vcfg = replace(vbase, optim=replace(vbase.optim, refresh_every=refresh))
            for pipelined in (False, True):
                fps, err = _throughput(vcfg, depths, joints, poses, pipelined, repeats=1 if short else 3)
                out["variants"][f"{name}, refresh_every={refresh}, {'pipelined' if pipelined else 'step'}"] = {
                    "fps": fps, "error_mm": err}

    # optimizer-only costs on one observation: the scaling grid and the paper's equal-time baselines.
    # Full mode: compiled (the product's path; one static graph per shape, compile time excluded) at the
    # full 20 generations.  Quick mode: eager, 2 generations scaled to 20 (a smoke run of the table).
    model = HandModel(scale=1.1)
    cut = wrist_cut_plane(model, poses[0], base.wrist_cut_mm)
    probe = dict(_SMOKE_OPTIM) if a.smoke else {"generations": 2 if a.quick else 20}
    gens = probe["generations"]
    compiled = not (short or a.no_compile)
    out["scaling_mode"] = "compiled" if compiled else "eager"
    scaling, compile_s = {}, {}
    grid = _SMOKE_GRID if a.smoke else [(n, s) for n in (8, 16, 32, 64, 128) for s in (128, 256, 512, 1024)]
    for n, s in tqdm(grid, desc="scaling grid", disable=not a.progress):
        obs_s = ObservationTensors.from_observation(
            observe(depths[0], Camera.msra(), replace(base.observation, num_samples=s), torch.Generator().manual_seed(0), cut))
        ms, cs = _opt_ms(model, OptimConfig(particles=n, compile=compiled, **probe), obs_s, poses[0],
                         1 if short else 3)
        scaling[f"{n}x{s}"] = ms * 20 / gens
        compile_s[f"{n}x{s}"] = cs
    out["scaling_ms_per_frame"] = scaling
    out["scaling_first_call_s"] = compile_s

    def exponent(xs, ys):
        return float(np.polyfit(np.log(xs), np.log(ys), 1)[0])

    if not a.smoke:
        out["growth_exponent_particles_32_128"] = exponent([32, 64, 128], [scaling[f"{n}x256"] for n in (32, 64, 128)])
        out["growth_exponent_points_256_1024"] = exponent([256, 512, 1024], [scaling[f"32x{s}"] for s in (256, 512, 1024)])
    ot = ObservationTensors.from_observation(observe(depths[0], Camera.msra(), base.observation,
                                                     torch.Generator().manual_seed(0), cut))
    out["baselines_ms_per_frame"] = {}
    for m in ("icp-pso", "icp", "pso"):
        row = {"particles": OptimConfig(method=m).num_particles}
        for form in ("eager", "compiled"):
            if form == "compiled" and a.no_compile:
                continue
            ms, _ = _opt_ms(model, OptimConfig(method=m, compile=form == "compiled", **probe), ot, poses[0],
                            1 if short else 3)
            row[form] = ms * 20 / gens
        out["baselines_ms_per_frame"][m] = row

    # memory over a long run: in a fresh process that only tracks (what a user's tracker holds), and here,
    # where every variant above has been compiled too
    out.update(_memory(run_cfg, depths, joints, poses, max(1, long_frames // frames), frames))
    same_clip = ["--frames", str(frames), "--threads", str(a.threads), "--clip-dir", str(clip_dir)]
    same_clip += ["--smoke"] if a.smoke else []
    out["memory_fresh_process"] = _in_fresh_process(
        same_clip + ["--memory-only", "--long", str(long_frames)] + (["--no-compile"] if a.no_compile else []))
    if not (a.no_compile or short):
        out["compile_fresh_process"] = _fresh_starts(same_clip)

    out["loadavg_end"] = os.getloadavg()
    write_outputs(_markdown(out), out, a.json, a.markdown)
    return 0


def write_outputs(md: str, result: dict, json_path=None, markdown_path=None) -> None:
    """A benchmark's end: its markdown printed, and written with its JSON where the options ask."""
    print(md)
    if json_path:
        Path(json_path).write_text(json.dumps(result, indent=1))
    if markdown_path:
        Path(markdown_path).write_text(md)


def _markdown(o: dict) -> str:
    L = [f"torchhand tracker benchmark: {o['cores']} cores ({o.get('cpu', 'processor not recorded')}), torch {o['torch']}, {o['threads']} threads, "
         f"{o['frames']}-frame synthetic subject-1 clip, {o['config']}; load average {o['loadavg_start'][0]:.1f} "
         f"at start, {o['loadavg_end'][0]:.1f} at end (shared machine); allocation: {o.get('allocator', 'glibc')}", ""]
    if o.get("smoke"):
        L[-1:-1] = ["SMOKE RUN (1 generation of 2 ICP steps per optimizer call, one variant, a 2x2 scaling grid): it checks "
                    "that the benchmark runs and measures nothing"]
    L += [f"per-stage medians over the clip's frames (eager: one pass; compiled: {o.get('stage_passes', 1)} passes, "
          "the first frame left out)", ""]
    L += ["| stage | ours eager (ms) | ours compiled (ms) | paper (ms, 4 threads) |", "|---|---|---|---|"]
    for k in ("preprocess", "detect", "init", "optimize", "rest", "total"):
        L.append(f"| {k} | {o['stages_ms_eager'][k]:.2f} | {o['stages_ms'][k]:.2f} | {PAPER_MS.get(k, 40.0 if k == 'total' else float('nan')):.0f} |")
    L += ["", f"end-to-end FPS: compiled {o['fps']:.2f}, eager {o['fps_eager']:.2f} (paper 25); optimizer compile speed-up "
          f"{o['compile_speedup']:.2f}x, first compiled frame {o.get('compile_first_frame_s', float('nan')):.1f} s "
          "in this process",
          f"mean 6-joint error: eager {o['error_eager_mm']:.2f} mm, compiled {o.get('error_compiled_mm', float('nan')):.2f} mm "
          f"(|delta| {o.get('accuracy_delta_mm', 0):.2f} mm, limit 0.5)",
          "FPS by threads: " + ", ".join(f"{k}: {v:.2f}" for k, v in o["fps_by_threads"].items()), ""]
    if o.get("compile_fresh_process"):
        c = o["compile_fresh_process"]
        L[-1:-1] = [f"a fresh process's first tracked frame: {c['cold_s']:.1f} s on an empty inductor cache "
                    f"(compiling), {c['warm_s']:.1f} s from the cache the first one saved "
                    f"(same pose: {'yes' if c['same_pose'] else 'NO'})"]
    if o.get("variants"):
        L += ["end to end, wall clock over the clip (median of passes; `step`: Tracker.step per frame, "
              "`pipelined`: Tracker.track(pipelined=True), the next frame prepared while the optimizer runs; "
              "the error is one pass, and tracking is chaotic: see benchmarks/README.md):", "",
              "| variant | FPS | mean 6-joint error (mm) |", "|---|---|---|"]
        L += [f"| {k} | {v['fps']:.2f} | {v['error_mm']:.2f} |" for k, v in o["variants"].items()]
        L.append("")
    L += [f"optimizer ms per frame ({o['scaling_mode']}, 20 generations, m = 10, k = 4), particles x sampled points:", "",
          "| particles \\ points | 128 | 256 | 512 | 1024 |", "|---|---|---|---|---|"]
    for n in (8, 16, 32, 64, 128):
        cells = [o["scaling_ms_per_frame"].get(f"{n}x{s}") for s in (128, 256, 512, 1024)]
        if any(c is not None for c in cells):
            L.append(f"| {n} | " + " | ".join("-" if c is None else f"{c:.0f}" for c in cells) + " |")
    if "growth_exponent_particles_32_128" in o:
        L += [f"growth exponent (optimizer ms per frame, {o['scaling_mode']}): particles 32-128 "
              f"{o['growth_exponent_particles_32_128']:.2f}, points 256-1024 {o['growth_exponent_points_256_1024']:.2f} "
              "(1 = linear)"]
    L += ["",
          "| optimizer (20 generations) | particles | eager (ms/frame) | compiled (ms/frame) | compiled (ms/generation) |",
          "|---|---|---|---|---|"]
    for k, v in o["baselines_ms_per_frame"].items():
        c = v.get("compiled")
        L.append(f"| {k} | {v['particles']} | {v['eager']:.1f} | " + (f"{c:.1f} | {c / 20:.2f} |" if c else "- | - |"))
    mem = lambda m: (f"RSS {m['rss_mb_start']:.0f} MB after one clip, {m['rss_mb_end']:.0f} MB after "  # noqa: E731
                     f"{m['rss_frames']} frames, peak {m['peak_rss_mb']:.0f} MB")
    L += ["", f"memory, a fresh process that only tracks: {mem(o['memory_fresh_process'])}",
          f"memory, this process (every variant above compiled too): {mem(o)}"]
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
