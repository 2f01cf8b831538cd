"""Acquisition from scratch: a frame with no prior pose, finger detection + Eq. 5 + the optimizer.

    result = run_acquisition(TrackerConfig.load("paper.yaml"), AcquisitionConfig(per_class=40))
    print(markdown_table(result))

Frames: ``sample_pose_classes`` poses (open, pointing, pinch, fist-like, palm turned by +-90 degrees, random
rotation and distance) rendered by ``render_scene`` with the LibHand mesh, the wristband gap, the forearm and
sensor noise on the SR305 camera (640x480), so today's segmentation separates the hand and what is measured
is detection and acquisition.  For every frame the tracker is reset to no pose and stepped on the same
frame up to ``steps`` times; the frame is acquired when the 6-joint error (wrist + 5 tips, the paper's
metric) falls to ``success_mm`` or less within those steps.

Finger detection is scored on the first step's detections (from no pose): a detection is correct when its
tip is within ``tip_mm`` (3-D) of a true fingertip not already matched (greedy, in detection order);
precision = correct / detections, recall = extended fingers matched / extended fingers (the fingers the
pose class holds extended; a fist has none, so its recall is undefined).
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from ..detect.fingers import block_size, detect_fingers
from ..model.layout import FINGERS, TIP_JOINTS
from ..sensing.camera import Camera
from ..sensing.observation import observe
from ..synth.poses import POSE_CLASSES, PoseClassConfig, extended_fingers, sample_pose_classes
from ..synth.scene import SceneConfig, render_scene
from ..tracker import Tracker, TrackerConfig
from .metrics import joint_error


@dataclass
class AcquisitionConfig:
    """per_class: frames per pose class.  steps: tracker steps on the same frame from no pose (0: finger
    detection alone, no acquisition).
    success_mm: acquired when the 6-joint error is at most this.  tip_mm: a detected tip within this of a
    true fingertip (3-D) is correct.  scale: the hand's global scale, rendered and given to the tracker.
    noise: the scene's sensor noise model.  seed: poses and noise."""

    per_class: int = 40
    classes: tuple[str, ...] = POSE_CLASSES
    steps: int = 3
    success_mm: float = 20.0
    tip_mm: float = 15.0
    scale: float = 1.0
    noise: bool = True
    seed: int = 0
    poses: PoseClassConfig = field(default_factory=PoseClassConfig)


def match_tips(tips: list[np.ndarray], truth: np.ndarray, tip_mm: float) -> list[int]:
    """Greedy one-to-one matching: for each detected tip (3,) in order, the index (FINGERS order) of the
    nearest true tip of ``truth`` (5, 3) if it is within ``tip_mm`` and not taken, else -1."""
    taken: set[int] = set()
    out = []
    for t in tips:
        e = np.linalg.norm(truth - np.asarray(t, np.float64), axis=1)
        i = int(e.argmin())
        if e[i] <= tip_mm and i not in taken:
            taken.add(i)
            out.append(i)
        else:
            out.append(-1)
    return out


def acquire_frame(tracker: Tracker, depth, camera: Camera, truth: torch.Tensor, steps: int, success_mm: float):
    """Reset ``tracker`` to no pose and step it on ``depth`` up to ``steps`` times, stopping once the
    6-joint error against ``truth`` (21, 3) is at most ``success_mm``.  Returns (errors (one per step
    taken, nan where there is no pose), statuses, the first step's FrameResult)."""
    tracker.reset(None)
    errors, statuses, first = [], [], None
    for _ in range(steps):
        r = tracker.step(depth, camera)
        if first is None:
            first = r
        statuses.append(r.status)
        e = float(joint_error(r.joints.detach().double(), truth.double())) if torch.isfinite(r.joints).all() \
            else float("nan")
        errors.append(e)
        if e <= success_mm:
            break
    return errors, statuses, first


def run_acquisition(tracker_config: TrackerConfig, config: AcquisitionConfig | None = None,
                    camera: Camera | None = None, progress=None) -> dict:
    """Measure acquisition and finger detection (module docstring).  ``progress(i, n, record)`` is called
    after each frame.  Returns {"frames": per-frame records, "classes": per-class summaries, "all": the
    summary over every frame, "config": the settings}."""
    cfg = config or AcquisitionConfig()
    if cfg.steps < 0 or cfg.per_class < 1:
        raise ValueError(f"steps must be >= 0 and per_class >= 1, got {cfg.steps} and {cfg.per_class}")
    cam = camera or Camera.sr305()
    from dataclasses import replace

    tcfg = replace(tracker_config, scale=cfg.scale)
    tracker = Tracker(tcfg)
    model = tracker.model
    thetas, labels = sample_pose_classes(model, cam, cfg.per_class, cfg.seed, cfg.poses, cfg.classes)
    scene = SceneConfig() if cfg.noise else SceneConfig.clean()
    records = []
    with torch.no_grad():
        truths = model.joints(thetas)
    for i, (theta, name) in enumerate(zip(thetas, labels)):
        # the noise of a frame depends on its class and rank only (as its pose): a run of some classes
        # measures the same frames as a run of all
        noise_seed = np.random.default_rng([cfg.seed, POSE_CLASSES.index(name), i // len(cfg.classes), 1])
        depth = render_scene(theta, cfg.scale, camera=cam, config=scene, seed=noise_seed).depth
        truth = truths[i]
        t0 = time.perf_counter()
        if cfg.steps > 0:
            errors, statuses, first = acquire_frame(tracker, depth, cam, truth, cfg.steps, cfg.success_mm)
            obs, fingers = first.observation, first.fingers
        else:  # detection alone, on the observation a tracker without a pose makes
            errors, statuses = [], []
            obs = observe(depth, cam, tcfg.observation, torch.Generator().manual_seed(tcfg.seed))
            fingers = detect_fingers(obs, tracker.config.fingers) if not obs.empty else []
        seconds = time.perf_counter() - t0
        tips = truth[list(TIP_JOINTS)].double().numpy()
        matched = match_tips([f.tip for f in fingers], tips, cfg.tip_mm)
        ext = [FINGERS.index(f) for f in extended_fingers(name)]
        k = block_size(obs, tracker.config.fingers) if obs is not None and not obs.empty else 0
        acquired = [j + 1 for j, e in enumerate(errors) if e <= cfg.success_mm]
        rec = {"frame": i, "class": name, "distance_mm": float(truth[:, 2].mean()), "block_size": k,
               "detections": len(matched), "correct": sum(m >= 0 for m in matched),
               "extended": len(ext), "extended_found": len(set(ext) & set(matched)),
               "kinds": [f.kind for f in fingers], "errors_mm": errors, "statuses": statuses,
               "acquired_at": acquired[0] if acquired else None, "seconds": seconds}
        records.append(rec)
        if progress is not None:
            progress(i, len(thetas), rec)
    classes = {c: summarize_records([r for r in records if r["class"] == c], cfg.steps) for c in cfg.classes}
    return {"frames": records, "classes": classes, "all": summarize_records(records, cfg.steps),
            "config": {**asdict(cfg), "camera": asdict(cam), "tracker_optim": asdict(tcfg.optim)}}


def combine(results: list[dict]) -> dict:
    """One result from several ``run_acquisition`` results over different classes (same other settings),
    as a run of all their classes would give (each class's frames do not depend on the others)."""
    if not results:
        raise ValueError("nothing to combine")
    steps = {r["config"]["steps"] for r in results}
    if len(steps) != 1:
        raise ValueError(f"results with different step counts: {sorted(steps)}")
    records = [rec for r in results for rec in r["frames"]]
    classes = [c for c in POSE_CLASSES if any(rec["class"] == c for rec in records)]
    n = steps.pop()
    return {"frames": records,
            "classes": {c: summarize_records([x for x in records if x["class"] == c], n) for c in classes},
            "all": summarize_records(records, n), "config": {**results[0]["config"], "classes": classes}}


def summarize_records(records: list[dict], steps: int) -> dict:
    """Acquired fractions after 1..steps steps, detection recall/precision, median error after the last
    step taken, over ``records`` (from ``run_acquisition``)."""
    n = len(records)
    if n == 0:
        raise ValueError("no frames to summarise")
    after = [sum(r["acquired_at"] is not None and r["acquired_at"] <= s for r in records) / n
             for s in range(1, steps + 1)]
    ext = sum(r["extended"] for r in records)
    det = sum(r["detections"] for r in records)
    last = np.array([r["errors_mm"][-1] if r["errors_mm"] else np.nan for r in records], np.float64)
    return {"n": n, "acquired_after_step": after, "acquired": after[-1] if after else float("nan"),
            "recall": sum(r["extended_found"] for r in records) / ext if ext else float("nan"),
            "precision": sum(r["correct"] for r in records) / det if det else float("nan"),
            "detections_per_frame": det / n,
            "median_final_error_mm": float(np.nanmedian(last)) if np.isfinite(last).any() else float("nan"),
            "no_pose": int(np.isnan(last).sum())}


def markdown_table(result: dict) -> str:
    """The per-class table of ``run_acquisition``'s result."""
    steps = len(result["all"]["acquired_after_step"])
    acq = [f"acquired <= {s} step{'s' * (s > 1)}" for s in range(1, steps + 1)] + ["median error (mm)", "no pose"]
    head = ["class", "frames"] + (acq if steps else []) + ["finger recall", "finger precision", "detections / frame"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def fmt(x, pct=False):
        if x != x:  # nan
            return "-"
        return f"{100 * x:.0f}%" if pct else f"{x:.2f}"

    rows = list(result["classes"].items()) + [("all", result["all"])]
    for name, s in rows:
        acq = [fmt(a, True) for a in s["acquired_after_step"]] + [
            "-" if s["median_final_error_mm"] != s["median_final_error_mm"] else f"{s['median_final_error_mm']:.1f}",
            str(s["no_pose"])]
        cells = [name, str(s["n"])] + (acq if steps else []) + [fmt(s["recall"]), fmt(s["precision"]),
                                                                 f"{s['detections_per_frame']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
