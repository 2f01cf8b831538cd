"""The paper's tracking protocol (Table 2, Fig. 7): first frame from ground truth, then tracking."""
from __future__ import annotations

import sys
import time
from dataclasses import asdict, replace

import numpy as np
import torch

from ..allocator import loaded_allocator
from ..data.datasets import open_msra14
from ..data.msra14 import open_subject
from ..data.sequence import HandSequence
from ..model.hand import HandModel
from ..model.ik import fit_pose, palm_pose
from ..model.layout import EVAL_JOINTS, JOINT_NAMES, NUM_DOF, NUM_JOINTS
from ..sensing.camera import Camera
from ..synth.dataset import parse_frames
from ..tracker import Tracker, TrackerConfig
from .metrics import joint_error, step_fps, summarize

PALM_JOINTS = ("wrist", "index_mcp", "middle_mcp", "ring_mcp", "little_mcp")


def pose_from_joints(model: HandModel, joints: np.ndarray, init: torch.Tensor | None = None) -> torch.Tensor:
    """The model pose (26,) whose joints best match ``joints`` (21, 3) (IK within the joint limits): how the
    protocol's "first frame from ground truth" works on datasets that store joints only."""
    import copy

    md = copy.deepcopy(model).double()
    start = palm_pose(joints, md)
    if init is not None:  # warm-start the fingers; the palm comes from a rigid fit of this frame
        start[6:] = init.double()[6:]
    # a copy: datasets hand out their ground truth read-only, which torch cannot wrap without a warning
    theta, _ = fit_pose(md, torch.tensor(joints, dtype=torch.float64), start, iters=40)
    return theta.float()


def _tracker(scale: float, method: str, finger_init: bool, config: TrackerConfig | None) -> Tracker:
    """A Tracker for ``method`` at hand scale ``scale`` on top of ``config`` (default TrackerConfig())."""
    base = config or TrackerConfig()
    if method == "forth":
        cfg = replace(base, scale=scale, finger_init=finger_init, baseline="forth")
    else:
        optim = replace(base.optim, method=method, particles=None if method != base.optim.method else base.optim.particles)
        cfg = replace(base, scale=scale, finger_init=finger_init, optim=optim, baseline=None)
    return Tracker(cfg)


def _subject_tracker(data_dir, subject, scale, method: str, finger_init: bool, config: TrackerConfig | None):
    """The protocols' set-up: (subject, its scale, a Tracker for ``method`` at that scale, the camera)."""
    sub = open_subject(data_dir, subject, scale)
    s = sub.scale if scale is None else scale
    if s is None:
        raise ValueError(f"{sub.name}: unknown subject scale; pass --scale")
    return sub, s, _tracker(s, method, finger_init, config), Camera(**sub.camera_params)


def scale_from_joints(seq: HandSequence, frames: int = 50) -> float:
    """The hand-model scale that matches a sequence's palm: the ratio of the summed pairwise distances of the
    shared rigid palm joints (wrist and the four finger MCPs) over its first ``frames`` frames (median) to the
    model's at scale 1.  ValueError when fewer than three of those joints are shared."""
    palm = [n for n in PALM_JOINTS if n in seq.joint_names]
    if len(palm) < 3:
        raise ValueError(f"{seq.path}: {seq.dataset} shares {len(palm)} of the palm joints {list(PALM_JOINTS)}, "
                         "too few to estimate the hand scale; pass --scale")
    cols = [seq.joint_names.index(n) for n in palm]
    ours = HandModel(scale=1.0).joints(torch.zeros(1, NUM_DOF))[0, [JOINT_NAMES.index(n) for n in palm]]
    ours = ours.double().numpy()

    def spread(p):  # p (..., K, 3) -> (...) summed pairwise distances
        return np.linalg.norm(p[..., :, None, :] - p[..., None, :, :], axis=-1).sum((-1, -2))

    return float(np.median(spread(seq.joints[:frames][:, cols])) / spread(ours))


def track_sequence(seq: HandSequence, scale: float | None = None, method: str = "icp-pso", finger_init: bool = True,
                   frames: str | None = None, config: TrackerConfig | None = None, progress: bool = True,
                   on_frame=None, init: str = "truth") -> dict:
    """Track a labelled sequence of any dataset (``torchhand.data.open_dataset``) and score it.

    The first frame starts from the ground truth (``init="truth"``: the IK pose of its joints) when the dataset
    shares all 21 joints, else from scratch (finger detection), as ``init="scratch"`` always does.  The metric is
    the paper's (mean 3-D error over wrist + 5 tips, success = under 10 mm) on the ones of those joints the
    dataset shares (``metric_joints``); ``per_joint_error_mm`` is the mean error of every shared joint.
    ``scale``: the hand-model scale; None takes the dataset's published one, else :func:`scale_from_joints`;
    "auto" estimates it from the first frames' depth (``optim/scale.py``, no ground truth).
    ``on_frame(i, depth, camera, result, tracker)`` is called after every frame.  Returns the JSON-ready result.
    """
    if init not in ("truth", "scratch"):
        raise ValueError(f"init must be 'truth' or 'scratch', got {init!r}")
    s = scale if scale is not None else seq.scale if seq.scale is not None else scale_from_joints(seq)
    tracker = _tracker(s, method, finger_init, config)
    cam = Camera(**seq.camera)
    sel = parse_frames(frames, len(seq))
    estimate = None
    if tracker.scale_pending:  # before the first frame's truth is used: the estimate sees depth only
        estimate = tracker.calibrate_scale([seq.depth(i) for i in sel[: tracker.config.scale_estimate.frames]], cam)
        s = tracker.model.scale
        if progress:
            print(f"{seq.name}: estimated hand scale {s:.3f}", file=sys.stderr)
    shared = list(seq.joint_indices)
    metric = [j for j in EVAL_JOINTS if j in shared]
    if not metric:
        raise ValueError(f"{seq.path}: {seq.dataset} shares none of the metric's joints (wrist + 5 tips)")
    full = seq.joints21()
    truth = torch.tensor(full[list(sel)], dtype=torch.float32)
    if init == "truth" and len(shared) == NUM_JOINTS:
        tracker.reset(pose_from_joints(tracker.model, full[sel[0]]))
        how = f"ground truth (IK onto frame {sel[0]}'s joints)"
    else:
        tracker.reset(None)
        how = "from scratch (finger detection)" + (
            "" if init == "scratch" else f": {seq.dataset} lacks {NUM_JOINTS - len(shared)} of our joints for the IK")
    errors, per_joint, statuses, times = [], [], [], []
    it = bar = sel
    if progress:
        from tqdm import tqdm

        it = bar = tqdm(sel, desc=f"track {seq.name} {method}{'*' if finger_init else ''}", unit="frame")
    for k, i in enumerate(it):
        depth = seq.depth(i)
        t0 = time.perf_counter()
        r = tracker.step(depth, cam)
        times.append(time.perf_counter() - t0)
        if on_frame is not None:
            on_frame(i, depth, cam, r, tracker)
        errors.append(float(joint_error(r.joints[None], truth[k][None], which=metric)[0]))
        per_joint.append((r.joints[shared] - truth[k][shared]).norm(dim=-1).tolist())
        statuses.append(r.status)
        if progress:
            bar.set_postfix(err=f"{errors[-1]:.1f}mm", fps=f"{step_fps(times):.1f}")
    summary = summarize(errors)
    return {
        "dataset": seq.dataset, "subject": seq.name, "path": str(seq.path), "scale": s, "method": method,
        "finger_init": finger_init, "init": how, "frames": [sel.start, sel.stop, sel.step],
        **({"scale_estimate": asdict(estimate)} if estimate is not None else {}),
        "metric_joints": [JOINT_NAMES[j] for j in metric], "mean_error_mm": summary["mean_error_mm"],
        "success_rate": summary["success_rate"], "ci95_mm": summary["ci95_mm"],
        "per_joint_error_mm": dict(zip(seq.joint_names, np.mean(per_joint, axis=0).tolist())),
        "fps": step_fps(times), "per_frame_error_mm": errors, "status": statuses,
        "num_threads": torch.get_num_threads(), "malloc": loaded_allocator(),
    }


def run_tracking(data_dir, subject: str | None = "Subject1", scale: float | None = None, method: str = "icp-pso",
                 finger_init: bool = True, frames: str | None = None, config: TrackerConfig | None = None,
                 progress: bool = True, on_frame=None) -> dict:
    """Track an MSRA-2014 subject (:func:`track_sequence`, the first frame from the ground truth); returns the
    JSON-ready result (mean_error_mm, success_rate, fps, per_frame_error_mm, statuses, ...).
    ``on_frame(i, depth, camera, result, tracker)`` is called after every frame (e.g. to draw overlays)."""
    seq = open_msra14(data_dir, subject, None if scale == "auto" else scale)
    if seq.scale is None and scale != "auto":
        raise ValueError(f"{seq.name}: unknown subject scale; pass --scale")
    return track_sequence(seq, scale if scale == "auto" else seq.scale, method, finger_init, frames, config, progress, on_frame)


def run_tracking_seeds(data_dir, seeds, subject: str | None = "Subject1", scale: float | None = None,
                       method: str = "icp-pso", finger_init: bool = True, frames: str | None = None,
                       config: TrackerConfig | None = None, progress: bool = True, workers: int = 1,
                       address: str | None = None) -> dict:
    """``run_tracking`` once per tracker seed (the seed drives the particles and the point sampling);
    ``workers``/``address``: the runs as Ray tasks (:func:`torchhand.eval.sweep.run_all`).

    A tracker is chaotic: one lost frame changes every later one, so two seeds of the same configuration
    differ by several mm over 200 frames (docs/results.md).  Comparing configurations needs several seeds.
    Returns the same keys as ``run_tracking`` with the error averaged over seeds (per frame and overall)
    plus ``seeds``, ``seed_mean_error_mm`` (one mean per seed), ``seed_sd_mm`` and ``runs``.
    """
    seeds = [int(x) for x in seeds]
    if not seeds:
        raise ValueError("give at least one seed")
    base = config or TrackerConfig()
    from .sweep import run_all

    runs = run_all([dict(data_dir=data_dir, subject=subject, scale=scale, method=method, finger_init=finger_init,
                         frames=frames, config=replace(base, seed=sd)) for sd in seeds], workers, address, progress)
    per_frame = np.mean([r["per_frame_error_mm"] for r in runs], axis=0)
    means = [r["mean_error_mm"] for r in runs]
    out = {k: v for k, v in runs[0].items() if k not in ("per_frame_error_mm", "status", "ci95_mm",
                                                       "per_joint_error_mm")}
    out.update({
        "mean_error_mm": float(np.mean(means)), "success_rate": float(np.mean([r["success_rate"] for r in runs])),
        "fps": float(np.median([r["fps"] for r in runs])), "per_frame_error_mm": per_frame.tolist(),
        "seeds": seeds, "seed_mean_error_mm": means,
        "seed_sd_mm": float(np.std(means, ddof=1)) if len(means) > 1 else float("nan"), "runs": runs,
    })
    return out


def run_one_frame(data_dir, subject: str | None = "Subject1", scale: float | None = None, method: str = "icp-pso",
                  finger_init: bool = True, frames: str | None = None, config: TrackerConfig | None = None,
                  progress: bool = True) -> dict:
    """Every frame tracked once from the ground truth of the frame before it (the previous selected frame:
    with ``A:B:STEP``, STEP frames of motion), and once from its own.

    Tracking runs are chaotic (one bad frame changes every later one: seeds of one configuration differ by
    several mm over 200 frames), so comparing two configurations by ``run_tracking`` needs many seeds.
    This protocol has no memory: ``per_frame_error_mm`` / ``mean_error_mm`` / ``success_rate`` measure how
    well one frame of motion is followed from a correct start (the capture basin), ``floor_error_mm``
    where the optimizer settles when started at the truth itself (the model's and the cost's bias).  Same
    keys as ``run_tracking`` plus ``protocol``, ``floor_error_mm`` and ``per_frame_floor_mm``; the
    first selected frame has no predecessor and is skipped.
    """
    sub, s, tracker, cam = _subject_tracker(data_dir, subject, scale, method, finger_init, config)
    sel = list(parse_frames(frames, len(sub)))
    if len(sel) < 2:
        raise ValueError("the one-frame protocol needs at least two frames")
    truth = torch.tensor(sub.joints[sel], dtype=torch.float32)
    starts = [pose_from_joints(tracker.model, sub.joints[sel[0]])]
    errors, floor, times = [], [], []
    it = range(1, len(sel))
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"one-frame {sub.name} {method}{'*' if finger_init else ''}", unit="frame")
    for k in it:
        starts.append(pose_from_joints(tracker.model, sub.joints[sel[k]], init=starts[-1]))
        depth = sub.depth(sel[k])
        for start, out in ((starts[-2], errors), (starts[-1], floor)):
            tracker.reset(start)
            t0 = time.perf_counter()
            r = tracker.step(depth, cam)
            times.append(time.perf_counter() - t0)
            out.append(float(joint_error(r.joints[None], truth[k][None])[0]))
    summary = summarize(errors)
    return {
        "subject": sub.name, "scale": s, "method": method, "finger_init": finger_init, "protocol": "one-frame",
        "frames": [sel[0], sel[-1] + 1], "mean_error_mm": summary["mean_error_mm"],
        "success_rate": summary["success_rate"], "ci95_mm": summary["ci95_mm"],
        "floor_error_mm": float(np.mean(floor)), "fps": step_fps(times),
        "per_frame_error_mm": errors, "per_frame_floor_mm": floor, "num_threads": torch.get_num_threads(),
        "malloc": loaded_allocator(),
    }
