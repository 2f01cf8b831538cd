"""``torchhand`` command line: demo, synth, eval, track, bench."""
from __future__ import annotations

import argparse
import itertools
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple


def _add_bool(p, name: str, default: bool, help: str):
    p.add_argument(f"--{name}", dest=name.replace("-", "_"), action=argparse.BooleanOptionalAction, default=default, help=help)


_COMPILE_HELP = ("torch.compile the optimizer: ~60-100 s the first time on a machine, ~10 s in later processes, "
                 "which load it from inductor's on-disk cache (default: as the preset says; the presets "
                 "compile, --no-compile runs eagerly, ~75x slower)")


def _threads(n):
    """--threads: the process's thread count (``torchhand.runtime``; main set up the allocation already)."""
    from .runtime import configure

    configure(threads=n, allocation=False)


def _thread_setting(text: str):
    """--threads: a positive integer or 'adaptive' (``runtime.parse_threads``)."""
    from .runtime import parse_threads

    try:
        return parse_threads(text, "--threads")
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _add_threads(p) -> None:
    p.add_argument("--threads", type=_thread_setting, default=None,
                   help="intra-op threads: a count, or adaptive (all cores while the machine is otherwise idle, one "
                        "fewer per core other processes keep busy); default TORCHHAND_THREADS, else adaptive "
                        "(docs/performance.md)")


def _scale(text: str):
    """--scale: a positive number or 'auto'."""
    if text == "auto":
        return text
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a positive number or 'auto', got {text!r}") from None
    if not (v > 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"a positive number or 'auto', got {text!r}")
    return v


def _int_list(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"expected comma-separated integers, got {text!r}") from None


def _seed_list(text: str) -> list[int]:
    """--seeds: comma-separated integers, or A:B for A, A+1, ..., B-1."""
    if ":" in text:
        try:
            a, b = (int(x) for x in text.split(":"))
        except ValueError:
            raise ValueError(f"--seeds: expected A:B or comma-separated integers, got {text!r}") from None
        if b <= a:
            raise ValueError(f"--seeds {text}: empty range")
        return list(range(a, b))
    return _int_list(text)


def _workers(a) -> dict:
    """--workers / --ray-address as run_all's keywords (run_all refuses workers < 1)."""
    return dict(workers=a.workers, address=a.ray_address)


def _add_workers(p) -> None:
    p.add_argument("--workers", type=int, default=1,
                   help="run the independent runs as this many Ray tasks at once, one thread each (a local Ray "
                        "instance; pip install 'torchhand[ray]'); the numbers equal a serial run at --threads 1")
    p.add_argument("--ray-address", default=None,
                   help="submit the runs to this existing Ray cluster (e.g. ray://head:10001, or auto) "
                        "instead of a local instance (docs/sweeps.md)")


def cmd_demo(a) -> int:
    """Render a short clip of the paper's subject-1 motion with the LibHand mesh, track it, report."""
    from .eval.tracking import run_tracking
    from .synth.dataset import synthesize_subject
    from .viz.plots import plot_errors

    _threads(a.threads)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    data = out / "data"
    if not (data / "Subject1" / "joint.txt").exists() or a.rerender:
        print(f"rendering {a.frames} frames of MSRA subject-1 motion (LibHand mesh, sensor noise) into {data}")
        synthesize_subject(data, "Subject1", frames=f"0:{a.frames}", scale=1.1, noise=True, seed=0)
    config = _tracker_config(a, "default.yaml")
    r = run_tracking(data, "Subject1", 1.1, "icp-pso", True, None, config=config,
                     on_frame=_overlay_writer(out / "overlay", max(1, a.frames // 8)))
    plot_errors({"ICP-PSO*": r["per_frame_error_mm"]}, out / "errors.png", "demo: per-frame error (wrist + 5 tips)")
    (out / "result.json").write_text(json.dumps(r, indent=1))
    print(f"\nmean error {r['mean_error_mm']:.2f} mm (paper, subject 1 real depth: 8.6 mm), "
          f"success {100 * r['success_rate']:.1f}% (< 10 mm), {r['fps']:.1f} FPS, threads {r['num_threads']}, malloc {r['malloc']}")
    print(f"wrote {out / 'errors.png'}, {out / 'overlay'}/, {out / 'result.json'}")
    return 0


def _tracker_config(a, preset: str = "paper.yaml"):
    """The --config preset, else ``preset``: the evaluations reproduce the paper's tracker by default,
    demo and track run the default preset (configs/default.yaml, what TrackerConfig() holds)."""
    from .tracker import TrackerConfig

    cfg = TrackerConfig.load(a.config) if getattr(a, "config", None) else TrackerConfig.load(preset)
    if getattr(a, "compile", None) is not None:  # the flag overrides the preset (presets compile)
        from dataclasses import replace

        cfg = replace(cfg, optim=replace(cfg.optim, compile=a.compile), forth=replace(cfg.forth, compile=a.compile))
    if getattr(a, "segmentation", None) is not None:  # the flag overrides the preset's segmentation
        from dataclasses import replace

        cfg = replace(cfg, observation=replace(cfg.observation, segmentation=a.segmentation))
    if cfg.optim.compile:  # otherwise the first frame's progress bar stands still for a minute, unexplained
        print("torchhand: the first frame compiles the optimizer (~60-100 s the first time on a machine, ~10 s "
              "once inductor's on-disk cache holds it)", file=sys.stderr)
    return cfg


def _overlay_writer(out_dir: Path, every: int):
    """A run_tracking ``on_frame`` callback that saves every ``every``-th frame's overlay as PNG."""
    import cv2

    from .viz.plots import overlay

    out_dir.mkdir(parents=True, exist_ok=True)

    def on_frame(i, depth, camera, result, tracker):
        if i % every == 0 and torch_finite(result.pose):
            c, _ = tracker.model(result.pose[None])
            img = overlay(depth, camera, c[0].detach(), tracker.model.radii, result.joints.detach(), result.fingers)
            cv2.imwrite(str(out_dir / f"{i:06d}.png"), img)

    return on_frame


def cmd_synth(a) -> int:
    from .synth.dataset import synthesize_subject

    folder = synthesize_subject(a.out_dir, a.subject, a.frames, a.scale, a.noise, a.seed, a.source, a.num_random,
                                renderer=a.renderer, scene=a.scene, camera=a.camera, noise_model=a.noise_model,
                                body=a.body, table=a.table, near_object=a.near_object, hand_depth=a.hand_depth,
                                shape_seed=a.shape_seed)
    print(f"wrote {folder}")
    return 0


def cmd_eval_single(a) -> int:
    from .eval.single_frame import markdown_table, particle_sweep, run_single_frame
    from .viz.plots import plot_convergence, plot_particles

    _threads(a.threads)
    methods = [m.strip() for m in a.methods.split(",") if m.strip()]
    cut = None if a.wrist_cut_mm < 0 else a.wrist_cut_mm
    r = run_single_frame(a.data_dir, a.subject, a.frames, methods, a.generations, a.inits, a.seed, compile=a.compile,
                         wrist_cut_mm=cut, subset_size=a.subset_size, elitist=a.elitist,
                         refresh_every=a.refresh_every)
    table = markdown_table(r)
    print(table)
    if a.plots:
        d = Path(a.plots)
        d.mkdir(parents=True, exist_ok=True)
        plot_convergence(r, d / "fig5_convergence.png")
        if a.sweep:
            sw = particle_sweep(a.data_dir, a.subject, a.frames, generations=a.generations, seed=a.seed)
            r["particle_sweep"] = sw
            plot_particles(sw, d / "fig6_particles.png")
        (d / "table1.md").write_text(table)
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=1))
    return 0


def cmd_eval_msra14(a) -> int:
    from .eval.tracking import run_tracking
    from .viz.plots import plot_errors

    _threads(a.threads)
    star = "*" if a.finger_init else ""
    if (a.workers > 1 or a.ray_address) and not a.seeds:
        raise ValueError("--workers/--ray-address spread the runs of --seeds; give --seeds")
    if a.protocol == "one-frame":
        if a.seeds or a.method == "forth":
            raise ValueError("--protocol one-frame takes neither --seeds (it has no memory to be chaotic) "
                             "nor --method forth")
        from .eval.tracking import run_one_frame

        r = run_one_frame(a.data_dir, a.subject, a.scale, a.method, a.finger_init, a.frames, config=_tracker_config(a))
        print(f"{r['subject']} {a.method}{star}, one frame from the previous truth: mean error "
              f"{r['mean_error_mm']:.2f} mm, success {100 * r['success_rate']:.1f}%; "
              f"started at the truth: {r['floor_error_mm']:.2f} mm")
    elif a.seeds:
        from .eval.tracking import run_tracking_seeds

        r = run_tracking_seeds(a.data_dir, _seed_list(a.seeds), a.subject, a.scale, a.method, a.finger_init, a.frames,
                               config=_tracker_config(a), **_workers(a))
        print(f"{r['subject']} {a.method}{star}, seeds {r['seeds']}: mean error per seed "
              + ", ".join(f"{e:.2f}" for e in r["seed_mean_error_mm"]) + f" mm (sd {r['seed_sd_mm']:.2f})")
    else:
        r = run_tracking(a.data_dir, a.subject, a.scale, a.method, a.finger_init, a.frames, config=_tracker_config(a))
    print(f"{r['subject']} {a.method}{star}: mean error {r['mean_error_mm']:.2f} mm, success {100 * r['success_rate']:.1f}%,"
          f" {r['fps']:.1f} FPS")
    if a.plot:
        plot_errors({f"{a.method}{star}": r["per_frame_error_mm"]}, a.plot, f"{r['subject']} per-frame error (Fig. 7)")
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=1))
    return 0


def cmd_eval_dataset(a) -> int:
    """Track one sequence of a public dataset and report the paper's metric on the joints it shares with ours."""
    from .data.datasets import open_dataset
    from .eval.tracking import track_sequence
    from .viz.plots import plot_errors

    _threads(a.threads)
    options = {"nyu": lambda: dict(kinect=a.kinect), "icvl": lambda: dict(labels=a.labels),
               "msra15": lambda: dict(subject=a.subject, gesture=a.gesture),
               "hands17": lambda: dict(annotation=a.annotation, images=a.images)}[a.what]()
    seq = open_dataset(a.what, a.data_dir, **options)
    r = track_sequence(seq, a.scale, a.method, a.finger_init, a.frames, config=_tracker_config(a, "default.yaml"),
                       init="scratch" if a.from_scratch else "truth")
    star = "*" if a.finger_init else ""
    n = len(r["per_frame_error_mm"])
    print(f"{a.what} {r['subject']} {a.method}{star}, {n} frames, first frame {r['init']}, scale {r['scale']:.3f}")
    print(f"metric over {len(r['metric_joints'])} joints ({', '.join(r['metric_joints'])}): mean error "
          f"{r['mean_error_mm']:.2f} mm, success {100 * r['success_rate']:.1f}% (< 10 mm), {r['fps']:.1f} FPS")
    print("per joint (mm): " + ", ".join(f"{k} {v:.1f}" for k, v in r["per_joint_error_mm"].items()))
    if a.plot:
        plot_errors({f"{a.method}{star}": r["per_frame_error_mm"]}, a.plot, f"{a.what} {r['subject']} per-frame error")
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=1))
    return 0


def cmd_eval_table2(a) -> int:
    from .eval.table2 import markdown_table, run_table2
    from .viz.plots import plot_errors

    _threads(a.threads)
    methods = [m.strip() for m in a.methods.split(",") if m.strip()]
    runs = run_table2(a.data_dir, a.subject, a.scale, a.frames, methods, config=_tracker_config(a), **_workers(a))
    table = markdown_table(runs)
    print(table)
    if a.plot:
        plot_errors({k: r["per_frame_error_mm"] for k, r in runs.items()}, a.plot, "per-frame error (Fig. 7)")
    if a.json:
        Path(a.json).write_text(json.dumps({"rows": runs, "markdown": table}, indent=1))
    return 0


def cmd_eval_acquisition(a) -> int:
    from dataclasses import replace

    from .eval.acquisition import AcquisitionConfig, combine, markdown_table, run_acquisition

    if a.combine:
        r = combine([json.loads(Path(p).read_text()) for p in a.combine])
        print(markdown_table(r))
        if a.json:
            Path(a.json).write_text(json.dumps({**r, "markdown": markdown_table(r)}, indent=1))
        return 0
    _threads(a.threads)
    cfg = _tracker_config(a)
    if a.finger_px is not None or a.downsample is not None:
        fingers = cfg.fingers
        if a.finger_px is not None:
            fingers = replace(fingers, finger_px=a.finger_px)
        cfg = replace(cfg, fingers=replace(fingers, downsample=a.downsample))
    classes = tuple(c.strip() for c in a.classes.split(",") if c.strip()) if a.classes else AcquisitionConfig.classes
    acq = AcquisitionConfig(per_class=a.per_class, classes=classes, steps=a.steps, scale=a.scale, noise=a.noise,
                            seed=a.seed)

    def progress(i, n, rec):
        e = rec["errors_mm"][-1] if rec["errors_mm"] else float("nan")
        print(f"[{i + 1}/{n}] {rec['class']:<11} {rec['distance_mm']:4.0f} mm k={rec['block_size']} fingers "
              f"{rec['correct']}/{rec['detections']} (extended {rec['extended_found']}/{rec['extended']}) "
              f"error {e:6.1f} mm after {len(rec['errors_mm'])} step(s), {rec['seconds']:.2f} s", file=sys.stderr)

    r = run_acquisition(cfg, acq, progress=progress)
    table = markdown_table(r)
    print(table)
    if a.json:
        Path(a.json).write_text(json.dumps({**r, "markdown": table}, indent=1))
    return 0


class _Input(NamedTuple):
    """``torchhand track``'s frames. ``frames`` yields ``(depth (H, W) mm, extra JSONL fields, arrival)``
    from frame ``start`` on; arrival is the ``time.perf_counter()`` of a live frame's arrival, else None.
    ``count``: the input's frames, None for a RealSense stream (a live camera has no end, a recording's
    length is known once played). ``source``: what to close (the RealSense stream or the live reader) or
    None. ``run``: what identifies the input in the run record (``_run_record``)."""

    frames: Iterator
    count: int | None
    camera: object
    source: object
    run: dict


def _track_input(a, start: int = 0) -> _Input:
    """The frames of ``a.input`` (or the live camera) from frame ``start`` on (``_Input``). A live camera
    and ``--real-time`` are read through ``NewestFrame``: every frame read is the newest delivered, and
    the extra fields count the ones dropped before it."""
    from .data.depth_io import read_depth_sequence
    from .data.realsense import RECORDING_SUFFIXES, is_recording, open_realsense
    from .sensing.camera import Camera

    if a.input is None and a.camera != "realsense":
        raise ValueError("give an INPUT to track, or --camera realsense for a connected RealSense camera")
    if a.real_time and not (a.input is None or is_recording(a.input)):
        raise ValueError(f"{a.input}: --real-time plays a {' / '.join(RECORDING_SUFFIXES)} recording at its "
                         "recorded pace; folders and stacks are tracked frame by frame")
    if a.input is None or is_recording(a.input):
        src = open_realsense(a.input, depth_unit_mm=a.depth_unit, real_time=a.real_time)
        cam = src.camera
        if a.camera not in (None, "realsense"):
            try:
                cam = Camera.parse(a.camera, src.camera.width, src.camera.height)
                if (cam.width, cam.height) != (src.camera.width, src.camera.height):
                    raise SystemExit(f"camera {a.camera} is {cam.width}x{cam.height} but the frames are "
                                     f"{src.camera.width}x{src.camera.height}")
            except BaseException:
                src.close()
                raise
        print(f"{src.source}: {cam.width}x{cam.height}, fx {cam.fx:.2f} fy {cam.fy:.2f} cx {cam.cx:.2f} "
              f"cy {cam.cy:.2f} px, {src.depth_unit_mm:.6g} mm per count", file=sys.stderr)
        run = {"input": "realsense camera" if a.input is None else str(Path(a.input).resolve()), "frames": None,
               "camera": _camera_record(cam), "depth_unit_mm": src.depth_unit_mm}
        extra = lambda f: {"source_frame": f.number, "timestamp_ms": round(f.timestamp_ms, 3)}  # noqa: E731
        if src.real_time:
            from .data.live import NewestFrame

            live = NewestFrame(src)
            frames = ((f.frame.depth, {**extra(f.frame), "dropped": f.dropped}, f.arrived) for f in live)
            return _Input(frames, None, cam, live, run)
        frames = itertools.islice(((f.depth, extra(f), None) for f in src), start, None)
        return _Input(frames, None, cam, src, run)
    if a.camera == "realsense":
        raise ValueError(f"{a.input}: --camera realsense reads a connected camera (no INPUT) or a "
                         f"{' / '.join(RECORDING_SUFFIXES)} recording")
    seq = read_depth_sequence(a.input, depth_unit_mm=a.depth_unit)
    if len(seq) == 0:
        raise SystemExit(f"{a.input}: no frames")
    h, w = seq[0].shape
    cam = input_camera(a.input, a.camera, w, h)
    if (cam.width, cam.height) != (w, h):
        raise SystemExit(f"camera {a.camera} is {cam.width}x{cam.height} but the frames are {w}x{h}")
    run = {"input": str(Path(a.input).resolve()), "frames": len(seq), "camera": _camera_record(cam),
           "depth_unit_mm": a.depth_unit}
    return _Input(((seq[i], {}, None) for i in range(start, len(seq))), len(seq), cam, None, run)


def _camera_record(cam) -> list:
    return [cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height]


def _calibrate_scale(tracker, frames, cam, source):
    """``--scale auto``: estimate the scale from the first frames (printed), then track every frame from
    the first: returns the frames again, those read for the estimate first."""
    import itertools

    k = tracker.config.scale_estimate.frames
    head = list(itertools.islice(frames, k))
    print(f"torchhand: estimating the hand scale from the first {len(head)} frames", file=sys.stderr)
    try:
        est = tracker.calibrate_scale([d for d, *_ in head], cam,
                                      progress=lambda r, x: print(f"  round {r + 1}: {x:.3f}", file=sys.stderr))
    except ValueError as e:
        raise SystemExit(f"{source or 'camera'}: {e}; pass --scale") from None
    print(f"torchhand: hand scale {tracker.model.scale:.3f} (from frames {est.frames_used[-1]})", file=sys.stderr)
    return itertools.chain(head, frames)


class _Interrupted(KeyboardInterrupt):
    """A second SIGINT or SIGTERM while ``track`` finishes its frame: stop at once (``signum``: which)."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


class _StopOnInterrupt:
    """Within the block the first Ctrl-C (SIGINT) or SIGTERM sets ``stop`` (``signal``: which) and lets the
    current frame finish; a second one of either raises ``_Interrupted`` at once. Outside the main thread
    (no signal handlers there) both behave as usual."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.stop = False
        self.signal: int | None = None

    def _first(self, signum, frame):
        self.stop, self.signal = True, signum
        for s in self.SIGNALS:
            signal.signal(s, self._second)

    def _second(self, signum, frame):
        raise _Interrupted(signum)

    @property
    def reason(self) -> str:
        return "Ctrl-C" if self.signal == signal.SIGINT else signal.Signals(self.signal).name

    def __enter__(self):
        self._old = {}
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._first) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc):
        for s, handler in self._old.items():
            signal.signal(s, handler)


class _JsonLines:
    """``track --out``: each line reaches the file in one write call, unbuffered, so a run that stops,
    crashes or is killed leaves whole lines of every frame tracked (a kill in mid-write can at worst cut
    the last line short, which ``--resume`` drops). ``-`` writes to stdout."""

    def __init__(self, path: str, append: bool = False):
        self._fd = None
        if path != "-":
            self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | (os.O_APPEND if append else os.O_TRUNC), 0o644)

    def write(self, record: dict) -> None:
        text = json.dumps(record) + "\n"
        if self._fd is None:
            sys.stdout.write(text)
            sys.stdout.flush()
            return
        data = text.encode()
        while data:  # one call; a regular file writes less only when the disk is full or a quota is hit
            data = data[os.write(self._fd, data):]

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


# JSONL fields that differ between two runs of the same frames: a resumed run's lines equal an
# uninterrupted run's in every other field
TIMING_FIELDS = ("timings_ms", "latency_ms")


def _resume_lines(path) -> tuple[list[dict], int]:
    """The frames an interrupted ``track --out`` file holds and the byte length of its whole lines. A last
    line without its newline was cut short in mid-write (or its newline was): it is dropped, and tracked
    again. Anything else that is not a frame line of ``track`` (in order from frame 0) is refused."""
    data = Path(path).read_bytes()
    end = data.rfind(b"\n") + 1
    lines = []
    for k, raw in enumerate(data[:end].split(b"\n")[:-1]):
        try:
            line = json.loads(raw)
        except ValueError:
            line = None
        if not isinstance(line, dict) or line.get("frame") != k or "state" not in line:
            raise ValueError(f"{path}: line {k + 1} is not frame {k} of a `torchhand track` output; cannot --resume")
        lines.append(line)
    return lines, end


def _differences(old, new, prefix: str = "") -> list[str]:
    """The dotted keys whose values differ between two JSON values."""
    if isinstance(old, dict) and isinstance(new, dict):
        return [d for k in sorted(set(old) | set(new))
                for d in _differences(old.get(k), new.get(k), f"{prefix}.{k}" if prefix else k)]
    return [] if old == new else [prefix or "value"]


def _run_record(inp: _Input, cfg, a) -> dict:
    """What the output of a run depends on, written into its first line and compared by --resume: the
    input, its camera and depth unit, the tracker config (scale and seed included), --reset-every and
    the torchhand version. Not --overlay or --rerun, which do not change the poses, nor --threads (a
    different count can change the last bits of a sum; resume with the same one for identical lines)."""
    from dataclasses import asdict

    from . import __version__

    run = {"torchhand": __version__, **inp.run, "reset_every": a.reset_every, "config": asdict(cfg)}
    return json.loads(json.dumps(run))  # tuples as lists: what reading it back gives


def cmd_track(a) -> int:
    from .data.realsense import RealSenseError
    from .viz.rerun_log import RerunMissing

    try:
        return _track(a)
    except (RealSenseError, RerunMissing) as e:  # no camera, no pyrealsense2, a stalled stream; no rerun-sdk
        print(f"torchhand: error: {e}", file=sys.stderr)
        return 2
    except _Interrupted as e:  # the shell's convention for a process ended by a signal: 128 + its number
        name = "Ctrl-C" if e.signum == signal.SIGINT else signal.Signals(e.signum).name
        print(f"torchhand: interrupted by a second {name}; every frame tracked before it is in {a.out}",
              file=sys.stderr)
        return 128 + e.signum


def _track(a) -> int:
    import cv2
    import numpy as np
    from tqdm import tqdm

    from .data.live import NewestFrame
    from .eval.fit_quality import fit_quality
    from .eval.metrics import step_fps
    from .tracker import Tracker, TrackerState
    from .viz.plots import overlay

    if a.reset_every is not None and a.reset_every < 1:
        raise ValueError(f"--reset-every must be >= 1 (frames), got {a.reset_every}")
    kept, end = [], 0  # --resume: the frames OUT holds, and the bytes of their lines
    if a.resume:
        if a.out == "-" or a.input is None or a.real_time:
            raise ValueError("--resume continues tracking a recorded INPUT into an --out file (not stdout, "
                             "not a live camera or --real-time)")
        if a.rerun or (a.overlay or "").endswith(".mp4"):
            raise ValueError("--resume appends to --out: it cannot continue a --rerun recording or an .mp4 "
                             "overlay (an overlay folder is continued)")
        if Path(a.out).is_file():
            kept, end = _resume_lines(a.out)
    _threads(a.threads)
    inp = _track_input(a, start=len(kept))
    frames, count, cam, source = inp.frames, inp.count, inp.camera, inp.source
    w, h = cam.width, cam.height
    from dataclasses import replace

    out, writer, rlog = None, None, None
    times, statuses, n, dropped = [], {}, 0, 0
    try:
        # --segmentation defaults to geometric here: a depth sequence from a camera has no wristband gap
        cfg = replace(_tracker_config(a, "default.yaml"), scale=a.scale)
        tracker = Tracker(cfg)
        run = _run_record(inp, cfg, a)
        if kept:
            if not isinstance(kept[0].get("run"), dict):
                raise ValueError(f"{a.out}: its first line has no run record (written by an older torchhand); "
                                 "cannot --resume")
            diff = _differences(kept[0]["run"], run)
            if diff:
                raise ValueError(f"{a.out} was written by another run ({', '.join(diff)} differ): --resume "
                                 "continues the same command; without --resume, track starts over")
            # the state after OUT's last frame: the tracker goes on as if it had never stopped
            tracker.restore(TrackerState.from_json(kept[-1]["state"]))
            cut = Path(a.out).stat().st_size > end
            print(f"torchhand: resuming {a.out} after its frame {len(kept) - 1}"
                  + (" (its last line, cut short, dropped)" if cut else ""), file=sys.stderr)
        if a.rerun:
            from .viz.rerun_log import RerunLog

            rlog = RerunLog(a.rerun, cam, tracker.model.sphere_names)
        if tracker.scale_pending:
            frames = _calibrate_scale(tracker, frames, cam, a.input)
        if kept:
            os.truncate(a.out, end)
        out = _JsonLines(a.out, append=bool(kept))
        odir = None
        if a.overlay:
            if a.overlay.endswith(".mp4"):
                writer = cv2.VideoWriter(a.overlay, cv2.VideoWriter_fourcc(*"mp4v"), 10, (w * 2, h * 2))
            else:
                odir = Path(a.overlay)
                odir.mkdir(parents=True, exist_ok=True)
        bar = tqdm(total=count, initial=len(kept), desc="track", unit="frame")
        with _StopOnInterrupt() as interrupt:
            for i, (depth, extra, arrived) in enumerate(frames, len(kept)):
                if a.reset_every is not None and i % a.reset_every == 0:
                    tracker.reset(None)  # forget the pose: this frame starts from finger detection alone
                t0 = time.perf_counter()
                r = tracker.step(depth, cam)
                t1 = time.perf_counter()
                times.append(t1 - t0)
                statuses[r.status] = statuses.get(r.status, 0) + 1
                line = r.to_json(i)
                line.update(extra)
                if arrived is not None:  # a live frame: from its arrival to its result
                    line["latency_ms"] = round((t1 - arrived) * 1e3, 3)
                line.update(fit_quality(tracker.model, r.pose, r.observation))
                line["fingers"] = [{"kind": f.kind, "confidence": round(float(f.confidence), 3),
                                    "tip": [round(float(x), 2) for x in f.tip]} for f in r.fingers]
                line["state"] = tracker.state().to_json()  # exact: what --resume restores
                if i == 0:
                    line["run"] = run
                out.write(line)
                n += 1
                postfix = dict(fps=f"{step_fps(times):.1f}", status=r.status)
                if "dropped" in extra:  # live: frames that arrived while the tracker worked, never tracked
                    dropped += extra["dropped"]
                    postfix["dropped"] = dropped
                bar.update(1)
                bar.set_postfix(**postfix)
                c = None
                if writer is not None or odir is not None or rlog is not None:
                    c, _ = tracker.model(r.pose[None]) if torch_finite(r.pose) else (None, None)
                if rlog is not None:
                    rlog.frame(i, depth, r, c[0] if c is not None else None, tracker.model.radii, line)
                if writer is not None or odir is not None:
                    img = overlay(depth, cam, c[0].detach() if c is not None else np.zeros((0, 3)),
                                  tracker.model.radii, r.joints.detach(), r.fingers)
                    if writer is not None:
                        writer.write(img)
                    else:
                        cv2.imwrite(str(odir / f"{i:06d}.png"), img)
                if interrupt.stop:
                    break
        bar.close()
    finally:
        if source is not None:
            source.close()
        if writer is not None:
            writer.release()
        if rlog is not None:
            rlog.close()
        if out is not None:
            out.close()
    from .allocator import allocation

    if n == 0 and kept and not interrupt.stop:
        print(f"torchhand: {a.out} already holds every frame ({len(kept)})", file=sys.stderr)
        return 0
    if n == 0 and not interrupt.stop:
        raise SystemExit(f"{a.input}: no frames")
    fps = f"{step_fps(times):.1f} FPS (median step after the first)" if times else "no FPS"
    stopped = f", stopped by {interrupt.reason}" if interrupt.stop else ""
    if isinstance(source, NewestFrame):  # those replaced after the last frame tracked included
        stopped += f", {source.dropped} of {source.received} dropped (live: the newest frame is tracked)"
    frames_text = f"{n} more frames (resumed after frame {len(kept) - 1})" if kept else f"{n} frames"
    print(f"{frames_text}{stopped}, {fps}, statuses {statuses}, allocation {allocation()}", file=sys.stderr)
    return 0


def input_camera(source, spec: str | None, width: int, height: int):
    """The camera of ``torchhand track``'s input: ``spec`` when given, else the folder's camera.json (a
    synthetic subject says which camera rendered it), else MSRA's."""
    from .data.msra14 import CAMERA_FILE, read_camera
    from .sensing.camera import Camera

    if spec is None:
        folder = Path(source)
        spec = read_camera(folder) if folder.is_dir() and (folder / CAMERA_FILE).is_file() else "msra"
    return Camera.parse(spec, width, height)


def torch_finite(t) -> bool:
    import torch

    return bool(torch.isfinite(t).all())


def cmd_bench(a) -> int:
    from .bench import main as bench_main

    return bench_main(a.rest) or 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="torchhand", description="Real-time 26-DOF hand tracking from depth (Qian et al., CVPR 2014)")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="render a bundled clip (LibHand mesh, MSRA subject-1 motion), track it, report")
    d.add_argument("--out", default="out/demo")
    d.add_argument("--frames", type=int, default=40)
    d.add_argument("--rerender", action="store_true")
    d.add_argument("--config", default=None, help="tracker preset YAML (default configs/default.yaml)")
    _add_bool(d, "compile", None, _COMPILE_HELP)
    _add_threads(d)
    d.set_defaults(func=cmd_demo)

    s = sub.add_parser("synth", help="write synthetic data")
    ss = s.add_subparsers(dest="what", required=True)
    m = ss.add_parser("msra14", help="a synthetic subject in the MSRA-2014 format")
    m.add_argument("out_dir")
    m.add_argument("--subject", default="Subject1")
    m.add_argument("--frames", default="0:200")
    m.add_argument("--scale", type=float, default=1.1)
    _add_bool(m, "noise", True, "sensor noise model")
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--source", choices=["msra14", "random"], default="msra14", help="subject-1 motion or sampled poses")
    m.add_argument("--num-random", type=int, default=200)
    m.add_argument("--renderer", choices=["mesh", "spheres"], default="mesh",
                   help="LibHand polygon mesh (default), or the 48-sphere model itself (hand only, noise-free: "
                        "the cost's exact global minimum, to separate optimizer from model error)")
    m.add_argument("--scene", choices=["wristband", "camera"], default="wristband",
                   help="wristband: the paper's set-up (band gap, short forearm, MSRA camera); camera: what a "
                        "real sensor sees (arm joined to the hand and running to the border, body behind, "
                        "640x480, sensor noise; writes camera.json)")
    m.add_argument("--camera", default=None, help="msra, sr305, primesense or fx,fy,cx,cy (camera scene: sr305)")
    m.add_argument("--noise-model", default="structured-light",
                   help="camera scene's noise preset: structured-light (the camera's: sr305 measured, else "
                        "PrimeSense-like), sr305, primesense, time-of-flight")
    _add_bool(m, "body", True, "camera scene: torso and head 100-400 mm behind the hand")
    _add_bool(m, "table", False, "camera scene: a table top below the hand")
    _add_bool(m, "near-object", False, "camera scene: an object nearer than the hand elsewhere in the image")
    m.add_argument("--hand-depth", type=float, default=None,
                   help="move the sequence along the camera rays to this mean wrist depth, mm (SR305 frames: 470-690)")
    m.add_argument("--shape-seed", type=int, default=None,
                   help="render a hand that is not the model's: bone lengths +-10 %%, finger/palm thickness "
                        "+-15 %% sampled from this seed (joint.txt holds that skeleton's joints)")
    m.set_defaults(func=cmd_synth)

    e = sub.add_parser("eval", help="the paper's experiments")
    es = e.add_subparsers(dest="what", required=True)
    sf = es.add_parser("single-frame", help="Table 1 / Fig. 5 / Fig. 6")
    sf.add_argument("data_dir")
    sf.add_argument("--subject", default="Subject1")
    sf.add_argument("--frames", default=None)
    sf.add_argument("--methods", default="pso,icp,icp-pso-k1,icp-pso-k2,icp-pso-k4")
    sf.add_argument("--generations", type=int, default=20)
    sf.add_argument("--inits", type=int, default=10, help="initial poses per level and frame")
    sf.add_argument("--seed", type=int, default=0)
    sf.add_argument("--json", default=None)
    sf.add_argument("--plots", default=None, help="directory for fig5/fig6 PNGs and table1.md")
    sf.add_argument("--sweep", action="store_true", help="also run the particle-count sweep (Fig. 6)")
    _add_bool(sf, "compile", True, "torch.compile the optimizers (eager is ~75x slower)")
    sf.add_argument("--wrist-cut-mm", type=float, default=15.0,
                    help="drop depth this far past the ground-truth wrist (the forearm side); negative keeps it")
    sf.add_argument("--subset-size", type=int, default=1, help="parameters per ICP step (1 = the paper's)")
    sf.add_argument("--elitist", action="store_true",
                    help="ICP-PSO keeps each cluster's best out of the PSO move (not in the paper)")
    sf.add_argument("--refresh-every", type=int, default=1,
                    help="ICP steps per point-to-sphere correspondence search (1 = every step)")
    _add_threads(sf)
    sf.set_defaults(func=cmd_eval_single)
    tr = es.add_parser("msra14", help="Table 2 / Fig. 7 tracking on an MSRA-format subject")
    tr.add_argument("data_dir")
    tr.add_argument("--subject", default="Subject1")
    tr.add_argument("--scale", type=_scale, default=None, help="hand scale (default: the subject's), or auto")
    tr.add_argument("--method", choices=["icp-pso", "icp", "pso", "forth"], default="icp-pso")
    _add_bool(tr, "finger-init", True, "finger-based initialization (the * rows)")
    tr.add_argument("--frames", default=None)
    tr.add_argument("--seeds", default=None,
                    help="tracker seeds, comma-separated or A:B: run once per seed and average (tracking is chaotic)")
    tr.add_argument("--protocol", choices=["track", "one-frame"], default="track",
                    help="track: the paper's (first frame from ground truth, then tracking); one-frame: every "
                         "frame from the previous frame's ground truth, no memory, so no chaos between runs")
    tr.add_argument("--json", default=None)
    tr.add_argument("--plot", default=None)
    tr.add_argument("--config", default=None)
    tr.add_argument("--segmentation", choices=["geometric", "gap"], default=None,
                    help="override the preset's segmentation: gap = the paper's wristband gap (MSRA-style data), "
                         "geometric = no wristband (the hand found by shape, the forearm cut at the wrist)")
    _add_bool(tr, "compile", None, _COMPILE_HELP)
    _add_threads(tr)
    _add_workers(tr)
    tr.set_defaults(func=cmd_eval_msra14)

    for name, title in (("nyu", "NYU (Tompson et al. 2014)"), ("icvl", "ICVL (Tang et al. 2014)"),
                        ("msra15", "MSRA-2015 (Sun et al. 2015)"), ("hands17", "HANDS 2017 / BigHand2.2M")):
        dp = es.add_parser(name, help=f"track a {title} sequence; the paper's metric on the joints it shares "
                                      "with ours (docs/datasets.md)")
        dp.add_argument("data_dir", help={"nyu": "split folder with joint_data.mat and depth_K_*.png",
                                          "icvl": "folder with the label file and Depth/ (or the label file)",
                                          "msra15": "gesture folder (P0/1), or the root with --subject/--gesture",
                                          "hands17": "folder with Training_Annotation.txt and images/"}[name])
        if name == "nyu":
            dp.add_argument("--kinect", type=int, default=1, choices=[1, 2, 3])
        elif name == "icvl":
            dp.add_argument("--labels", default=None, help="label file (default labels.txt or test_seq_N.txt)")
        elif name == "msra15":
            dp.add_argument("--subject", default=None, help="P0..P8 (with --gesture, under the dataset root)")
            dp.add_argument("--gesture", default=None, help="1..9, I, IP, L, MP, RP, T, TIP, Y")
        else:
            dp.add_argument("--annotation", default=None, help="annotation file (default Training_Annotation.txt)")
            dp.add_argument("--images", default=None, help="image folder (default images/)")
        dp.add_argument("--frames", default=None, help="A:B or A:B:STEP (default all)")
        dp.add_argument("--scale", type=_scale, default=None,
                        help="hand-model scale (default: from the ground truth's palm size), or auto: from the depth")
        dp.add_argument("--method", choices=["icp-pso", "icp", "pso", "forth"], default="icp-pso")
        _add_bool(dp, "finger-init", True, "finger-based initialization")
        dp.add_argument("--from-scratch", action="store_true",
                        help="start the first frame from finger detection, not from the ground truth")
        dp.add_argument("--json", default=None)
        dp.add_argument("--plot", default=None)
        dp.add_argument("--config", default=None, help="tracker preset YAML (default configs/default.yaml)")
        dp.add_argument("--segmentation", choices=["geometric", "gap"], default=None,
                        help="override the preset's segmentation (default.yaml: geometric, no wristband)")
        _add_bool(dp, "compile", None, _COMPILE_HELP)
        _add_threads(dp)
        dp.set_defaults(func=cmd_eval_dataset)

    t2 = es.add_parser("table2", help="Table 2: pso, icp, icp-pso with and without finger init on one subject")
    t2.add_argument("data_dir")
    t2.add_argument("--subject", default="Subject1")
    t2.add_argument("--scale", type=float, default=None)
    t2.add_argument("--frames", default=None)
    t2.add_argument("--methods", default="pso,icp,icp-pso", help="any of pso,icp,icp-pso,forth")
    t2.add_argument("--json", default=None)
    t2.add_argument("--plot", default=None, help="per-frame error curves of every row (Fig. 7)")
    t2.add_argument("--config", default=None)
    _add_bool(t2, "compile", None, _COMPILE_HELP)
    _add_threads(t2)
    _add_workers(t2)
    t2.set_defaults(func=cmd_eval_table2)

    ac = es.add_parser("acquisition", help="acquisition from scratch and finger detection by pose class on "
                                          "640x480 renders (SR305 camera, wristband gap)")
    ac.add_argument("--per-class", type=int, default=40, help="frames per pose class (5 classes)")
    ac.add_argument("--classes", default=None,
                    help="comma-separated subset of open,pointing,pinch,fist,palm_turned (a class's frames are the "
                         "same whichever others run: runs of disjoint subsets can be --combine'd)")
    ac.add_argument("--combine", nargs="+", default=None, metavar="JSON",
                    help="print the table of earlier runs' --json files (disjoint classes) instead of running")
    ac.add_argument("--steps", type=int, default=3,
                    help="tracker steps on the same frame from no pose (0: finger detection alone)")
    ac.add_argument("--scale", type=float, default=1.0)
    _add_bool(ac, "noise", True, "sensor noise model")
    ac.add_argument("--seed", type=int, default=0)
    ac.add_argument("--finger-px", type=float, default=None,
                    help="finger detection's working resolution: the reference finger's width in pixels")
    ac.add_argument("--downsample", type=int, default=None, help="a fixed block size for finger detection instead")
    ac.add_argument("--json", default=None)
    ac.add_argument("--config", default=None)
    _add_bool(ac, "compile", None, _COMPILE_HELP)
    _add_threads(ac)
    ac.set_defaults(func=cmd_eval_acquisition)

    t = sub.add_parser("track", help="track a depth sequence, a RealSense recording or a RealSense camera")
    t.add_argument("input", nargs="?", default=None,
                   help="MSRA subject folder, folder of 16-bit PNGs, .npy/.npz stack, or a RealSense .bag/.db3 "
                        "recording; none with --camera realsense: the connected camera, live, its newest frame "
                        "tracked each time. Ctrl-C or SIGTERM stops after the current frame (exit 0), a "
                        "second one at once (exit 130 / 143)")
    t.add_argument("--camera", default=None,
                   help="msra, sr305, primesense, fx,fy,cx,cy or realsense (default: a RealSense recording's "
                        "own, else the folder's camera.json, else msra)")
    t.add_argument("--depth-unit", type=float, default=None,
                   help="mm per PNG count (SR305: 0.124987); RealSense: the device's or recording's unless given")
    t.add_argument("--scale", type=_scale, default=1.0,
                   help="hand scale (1.0: LibHand's hand), or auto: estimated from the first frames")
    t.add_argument("--out", default="poses.jsonl",
                   help="one JSON line per frame, each written whole as the frame is tracked (- for stdout)")
    t.add_argument("--resume", action="store_true",
                   help="continue an interrupted run of the same command: keep OUT's frames (a last line cut "
                        "short is dropped), restore the tracker as it was after the last one, append the rest; "
                        "the lines equal an uninterrupted run's but for timings_ms; refused when OUT was "
                        "written with another input, camera, config, scale or --reset-every")
    t.add_argument("--real-time", action="store_true",
                   help="play a RealSense recording at its recorded pace, as the live camera delivered it: "
                        "frames that arrive while the tracker works are dropped (counted in each line's "
                        "dropped), as with a live camera")
    t.add_argument("--overlay", default=None, help="directory of PNGs or a .mp4 file")
    t.add_argument("--rerun", default=None, metavar="PATH",
                   help="also write a Rerun recording (.rrd: depth, hand points, spheres, skeleton and costs "
                        "per frame; open with `rerun PATH`); needs pip install \"torchhand[rerun]\"")
    t.add_argument("--reset-every", type=int, default=None, metavar="N",
                   help="forget the pose every N frames (1: every frame alone, from finger detection)")
    t.add_argument("--config", default=None)
    t.add_argument("--segmentation", choices=["geometric", "gap"], default="geometric",
                   help="geometric (default): the hand found by shape and size, the forearm cut at the wrist, "
                        "no wristband needed; gap: the paper's nearest connected component (wristband data)")
    _add_bool(t, "compile", None, _COMPILE_HELP)
    _add_threads(t)
    t.set_defaults(func=cmd_track)

    b = sub.add_parser("bench", help="the real-time benchmark (torchhand/bench.py); args pass through")
    b.add_argument("rest", nargs=argparse.REMAINDER)
    b.set_defaults(func=cmd_bench)
    return p


# Commands that track: run as a program (not called with argv), they re-execute once on tcmalloc when it
# is installed, else on glibc tuned, and install the tensor cache on glibc (torchhand/allocator.py: the
# compiled optimizer ~13-15% faster either way, the results unchanged).
_TRACKING_COMMANDS = ("demo", "track", "eval", "bench")


def main(argv=None) -> int:
    if argv is None and sys.argv[1:2] and sys.argv[1] in _TRACKING_COMMANDS and not {"-h", "--help"} & set(sys.argv):
        from .allocator import speed_up_allocation

        speed_up_allocation()
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["bench"] and argv[1:2] not in (["-h"], ["--help"]):
        # argparse.REMAINDER in a subparser refuses a leading "--option": hand the rest over directly
        return cmd_bench(argparse.Namespace(rest=argv[1:]))
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (FileNotFoundError, ValueError) as e:
        print(f"torchhand: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
