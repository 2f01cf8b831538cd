"""The tracker's speed under load and over long runs: ``torchhand bench --contention`` and ``--soak N``.

``--contention``: each process setting (threads, OpenMP wait policy) runs in its own worker process (a wait
policy takes effect only when OpenMP starts), warmed up once; then in alternating rounds every worker
tracks the clip alone, beside one busy CPU-bound competitor process and beside two, which this program
starts and stops itself.  A round's ratio is FPS with competitors / FPS alone in that round, so the shared
machine's slow phases fall on both sides of it.

``--soak N``: N frames of the subject-1 motion looped, each loop with fresh sensor noise (the loop's jump
from the last pose back to the first is a sudden pose change once per loop): resident memory after the
first 500 frames, non-finite poses, the median and p99 step time.

FPS is ``step_fps`` everywhere: 1 / median wall-clock seconds per ``Tracker.step``, frames after the first.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from torchhand.runtime import parse_threads

BUSY = "while True: pass"  # the competitor: one CPU-bound process, as another application would be
SOAK_FLAT_FROM = 500  # frames: memory is compared from here on (the caches and pools are full by then)


def _competitors(n: int) -> list:
    procs = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(n)]
    time.sleep(0.3 if n else 0.0)  # the scheduler sees them busy before the pass starts
    return procs


def _stop(procs) -> None:
    for p in procs:
        p.kill()
    for p in procs:
        p.wait()


def parse_setting(text: str) -> dict:
    """A process setting: ``auto`` (what ``torchhand.runtime.configure`` chooses, as the commands run),
    ``adaptive`` (its ``ThreadGovernor``), or ``THREADS`` / ``THREADS:WAIT`` with WAIT one of OpenMP's
    ``active`` / ``passive``."""
    if text in ("auto", "adaptive"):
        return {"name": text, "threads": None if text == "auto" else text, "wait": None}
    threads, _, wait = text.partition(":")
    try:
        n = int(threads)
    except ValueError:
        raise ValueError(f"setting {text!r}: expected auto, THREADS or THREADS:active|passive") from None
    if n < 1 or wait not in ("", "active", "passive"):
        raise ValueError(f"setting {text!r}: expected auto, THREADS or THREADS:active|passive")
    return {"name": text, "threads": n, "wait": wait or None}


class _Worker:
    """A tracker in its own process, commanded over its stdin: one JSON line of step times per pass."""

    def __init__(self, setting: dict, config: str, clip_dir: str, frames: int):
        env = dict(os.environ)
        if setting["wait"]:
            env["OMP_WAIT_POLICY"] = setting["wait"].upper()
        cmd = [sys.executable, "-m", "torchhand.bench_load", "--worker", "--config", config, "--clip-dir", clip_dir,
               "--frames", str(frames)] + (["--threads", str(setting["threads"])] if setting["threads"] else [])
        self.setting = setting
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
        self.info = self._read()  # after its warm-up pass

    def _read(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"bench worker {self.setting['name']} exited with {self.proc.wait()}")
        return json.loads(line)

    def run_pass(self) -> dict:
        """One pass of the clip: {"fps", "threads_used": the thread counts its frames ran at}."""
        self.proc.stdin.write("pass\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            self.proc.wait(timeout=30)


def _worker_main(a) -> int:
    """``--worker``: configure the process as the setting says, warm up, then one pass per ``pass`` line."""
    from torchhand import runtime

    rt = runtime.configure(threads=a.threads)  # may re-execute this process (allocation); stdin/out survive it
    import torch

    from torchhand import Camera, Tracker, TrackerConfig
    from torchhand.eval.metrics import step_fps

    from .bench import _clip

    depths, _, poses, _ = _clip(a.frames, a.clip_dir)
    cfg = replace(TrackerConfig.load(a.config), scale=1.1)
    tracker, cam = Tracker(cfg), Camera.msra()

    def one_pass() -> dict:
        tracker.reset(poses[0])
        walls, used = [], set()
        for d in depths:
            t0 = time.perf_counter()
            tracker.step(d, cam)  # adaptive: Tracker.step ticks the governor, its first frame compiles for each count
            walls.append(time.perf_counter() - t0)
            used.add(torch.get_num_threads())
        return {"fps": step_fps(walls), "threads_used": sorted(used)}

    one_pass()
    print(json.dumps({"threads": "adaptive" if rt.adaptive else torch.get_num_threads(),
                      "wait": os.environ.get("OMP_WAIT_POLICY", "default"), "runtime": rt.describe()}), flush=True)
    for line in sys.stdin:
        if line.strip() == "pass":
            print(json.dumps(one_pass()), flush=True)
    return 0


def contention(settings: list[str], config: str, clip_dir: str, frames: int, rounds: int,
               competitors=(1, 2), progress: bool = True) -> dict:
    """Every setting's FPS alone and beside 1 and 2 busy processes, in ``rounds`` alternating rounds (the
    settings' order rotates from round to round); per setting and competitor count the rounds' ratios
    (FPS beside them / FPS alone in the same round) and their median."""
    parsed = [parse_setting(s) for s in settings]
    workers = []
    try:
        for s in parsed:
            if progress:
                print(f"contention: warming up {s['name']}", file=sys.stderr)
            workers.append(_Worker(s, config, clip_dir, frames))
        rows = {w.setting["name"]: {"threads": w.info["threads"], "wait": w.info["wait"], "runtime": w.info["runtime"],
                                    "alone": [], **{f"busy{k}": [] for k in competitors},
                                    "threads_used": {"alone": [], **{f"busy{k}": [] for k in competitors}}}
                for w in workers}
        for r in range(rounds):
            for w in workers[r % len(workers):] + workers[: r % len(workers)]:
                row = rows[w.setting["name"]]
                for k in (0, *competitors):
                    procs = _competitors(k)
                    try:
                        p = w.run_pass()
                    finally:
                        _stop(procs)
                    row["alone" if k == 0 else f"busy{k}"].append(p["fps"])
                    row["threads_used"]["alone" if k == 0 else f"busy{k}"].append(p["threads_used"])
                if progress:
                    print(f"  round {r + 1} {w.setting['name']}: alone {row['alone'][-1]:.1f} FPS, "
                          + ", ".join(f"{k} busy {row[f'busy{k}'][-1]:.1f}" for k in competitors), file=sys.stderr)
    finally:
        for w in workers:
            w.close()
    for row in rows.values():
        row["alone_median"] = statistics.median(row["alone"])
        for k in competitors:
            ratios = [b / a for a, b in zip(row["alone"], row[f"busy{k}"])]
            row[f"ratio{k}"] = ratios
            row[f"ratio{k}_median"] = statistics.median(ratios)
            row[f"busy{k}_median"] = statistics.median(row[f"busy{k}"])
    return {"config": config, "frames": frames, "rounds": rounds, "competitors": list(competitors), "settings": rows}


def contention_markdown(res: dict, cpu: str) -> str:
    ks = res["competitors"]
    head = "| setting | threads | OpenMP wait | threads used (alone; " + "; ".join(f"{k} busy" for k in ks) + \
        ") | alone FPS | " + " | ".join(f"{k} busy FPS | {k} busy / alone per round | median" for k in ks) + " |"
    lines = [f"speed under contention: {res['config']}, {res['frames']}-frame subject-1 clip, {res['rounds']} "
             f"alternating rounds, {cpu}, {os.cpu_count()} cores; FPS = 1 / median step (frames after the first)",
             "", head, "|" + "---|" * (5 + 3 * len(ks))]

    def used(passes) -> str:
        return ",".join(str(n) for n in sorted({n for p in passes for n in p}))

    for name, r in res["settings"].items():
        tu = r["threads_used"]
        cells = [name, str(r["threads"]), r["wait"], "; ".join(used(tu[k]) for k in ("alone", *(f"busy{k}" for k in ks))),
                 f"{r['alone_median']:.1f}"]
        for k in ks:
            cells += [f"{r[f'busy{k}_median']:.1f}", " ".join(f"{x:.2f}" for x in r[f"ratio{k}"]),
                      f"**{r[f'ratio{k}_median']:.2f}**"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def soak(config: str, frames: int, clip_frames: int = 200, data_dir=None, progress: bool = True) -> dict:
    """Track ``frames`` frames of the clip looped, fresh sensor noise each loop (``apply_noise``, seed = the
    frame's number), from the ground truth once at the start; per frame the step's wall-clock seconds,
    resident memory and whether the pose is finite."""
    import psutil
    import torch

    from torchhand import Camera, Tracker, TrackerConfig
    from torchhand.data.msra14 import open_subject
    from torchhand.eval.metrics import joint_error, step_fps
    from torchhand.synth.noise import apply_noise

    if data_dir is None:
        import atexit
        import shutil
        import tempfile

        from torchhand.synth.dataset import synthesize_subject

        data_dir = tempfile.mkdtemp(prefix="torchhand_soak_")
        atexit.register(shutil.rmtree, data_dir, True)

        synthesize_subject(data_dir, "Subject1", frames=f"0:{clip_frames}", scale=1.1, noise=False, seed=0,
                           progress=False)
        clean = True
    else:
        clean = False
    sub = open_subject(data_dir, "Subject1")
    depths = [sub.depth(i) for i in range(len(sub))]
    truth = torch.tensor(np.asarray(sub.joints), dtype=torch.float32)
    poses = torch.as_tensor(np.load(Path(data_dir) / "Subject1" / "poses.npy"))
    cfg = replace(TrackerConfig.load(config), scale=1.1)
    tracker, cam = Tracker(cfg), Camera.msra()
    tracker.reset(poses[0])
    proc = psutil.Process()
    walls, rss, errors, statuses, nonfinite = [], [], [], {}, 0
    it = range(frames)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="soak", unit="frame", mininterval=2.0)
    for i in it:
        k = i % len(depths)
        d = apply_noise(depths[k], seed=i) if clean else depths[k]
        t0 = time.perf_counter()
        r = tracker.step(d, cam)
        walls.append(time.perf_counter() - t0)
        rss.append(proc.memory_info().rss / 2**20)
        statuses[r.status] = statuses.get(r.status, 0) + 1
        if not bool(torch.isfinite(r.pose).all()) or not bool(torch.isfinite(r.joints).all()):
            nonfinite += 1
        errors.append(float(joint_error(r.joints[None], truth[k][None])[0]))
    w = np.asarray(walls[1:] or walls)
    base = SOAK_FLAT_FROM if frames > SOAK_FLAT_FROM else 0
    after = np.asarray(rss[base:])
    return {"config": config, "frames": frames, "clip_frames": len(depths), "noisy_loops": clean,
            "fps": step_fps(walls), "median_ms": float(np.median(w) * 1e3), "p99_ms": float(np.percentile(w, 99) * 1e3),
            "max_ms": float(w.max() * 1e3), "p99_over_median": float(np.percentile(w, 99) / np.median(w)),
            "rss_mb_first": rss[0], "rss_mb_at_flat_from": float(after[0]), "rss_mb_max_after": float(after.max()),
            "rss_mb_end": rss[-1], "rss_growth_after": float(after.max() / after[0] - 1.0), "flat_from": base,
            "nonfinite_poses": nonfinite, "statuses": statuses, "mean_error_mm": float(np.mean(errors)),
            "success_rate": float(np.mean(np.asarray(errors) < 10.0)),
            "rss_mb_every_500": [float(x) for x in rss[::500]]}


def soak_markdown(s: dict, cpu: str) -> str:
    return "\n".join([
        f"soak: {s['config']}, {s['frames']} frames (the {s['clip_frames']}-frame subject-1 clip looped"
        f"{', fresh sensor noise each loop' if s['noisy_loops'] else ''}), {cpu}, {os.cpu_count()} cores", "",
        "| frames | FPS | median ms | p99 ms | p99 / median | max ms | RSS MB at start | at frame "
        f"{s['flat_from']} | max after | end | growth after frame {s['flat_from']} | non-finite poses | statuses "
        "| mean error mm | success |",
        "|" + "---|" * 15,
        f"| {s['frames']} | {s['fps']:.1f} | {s['median_ms']:.1f} | {s['p99_ms']:.1f} | {s['p99_over_median']:.2f} | "
        f"{s['max_ms']:.0f} | {s['rss_mb_first']:.0f} | {s['rss_mb_at_flat_from']:.0f} | {s['rss_mb_max_after']:.0f} | "
        f"{s['rss_mb_end']:.0f} | {100 * s['rss_growth_after']:.1f} % | {s['nonfinite_poses']} | {s['statuses']} | "
        f"{s['mean_error_mm']:.2f} | {100 * s['success_rate']:.1f} % |", ""])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="torchhand bench --contention | --soak N", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--contention", action="store_true")
    p.add_argument("--soak", type=int, default=None, metavar="N", help="frames of the soak run (e.g. 10000)")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--config", default="default.yaml")
    p.add_argument("--settings", default="auto,1,2,2:passive",
                   help="comma-separated process settings: auto (the commands' choice), THREADS or THREADS:active|passive")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--competitors", default="1,2", help="comma-separated counts of busy processes beside a pass")
    p.add_argument("--frames", type=int, default=40, help="clip length of a contention pass")
    p.add_argument("--threads", type=parse_threads, default=None, help="a count or adaptive (default: auto)")
    p.add_argument("--clip-dir", default=None)
    p.add_argument("--soak-data", default=None,
                   help="an MSRA-layout folder to loop as it is (e.g. camera-like renders) instead of the subject-1 clip")
    p.add_argument("--json", default=None)
    p.add_argument("--markdown", default=None)
    p.add_argument("--no-progress", dest="progress", action="store_false")
    a = p.parse_args(argv)
    if a.worker:
        return _worker_main(a)
    if a.contention == (a.soak is not None):
        p.error("give one of --contention and --soak N")
    if a.rounds < 1 or a.frames < 2 or (a.soak is not None and a.soak < 2):
        p.error("--rounds >= 1, --frames >= 2 and --soak >= 2")
    try:
        ks = tuple(int(k) for k in a.competitors.split(",") if k.strip())
    except ValueError:
        p.error(f"--competitors: comma-separated positive integers, got {a.competitors!r}")
    if any(k < 1 for k in ks):
        p.error(f"--competitors: comma-separated positive integers, got {a.competitors!r}")
    from torchhand import runtime

    from .bench import _clip, _cpu, write_outputs

    if a.contention:
        clip_dir = a.clip_dir or str(_clip(a.frames)[3])
        res = contention([s.strip() for s in a.settings.split(",") if s.strip()], a.config, clip_dir, a.frames,
                         a.rounds, competitors=ks, progress=a.progress)
        res["cpu"] = _cpu()
        md = contention_markdown(res, res["cpu"])
    else:
        rt = runtime.configure(threads=a.threads)
        res = soak(a.config, a.soak, data_dir=a.soak_data, progress=a.progress)
        res["cpu"], res["runtime"] = _cpu(), rt.describe()
        md = soak_markdown(res, res["cpu"]) + f"process: {rt.describe()}\n"
    write_outputs(md, res, a.json, a.markdown)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
