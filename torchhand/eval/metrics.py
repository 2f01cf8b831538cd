"""The paper's accuracy metric (mean 3-D error over wrist + 5 fingertips, success = error < 10 mm) and the
one frame-rate definition every command reports (``step_fps``)."""
from __future__ import annotations

import math

import numpy as np
import torch

from ..model.layout import EVAL_JOINTS

SUCCESS_MM = 10.0


def joint_error(joints: torch.Tensor, truth: torch.Tensor, which=EVAL_JOINTS) -> torch.Tensor:
    """Mean Euclidean error over the evaluation joints. joints (..., 21, 3), truth (..., 21, 3) -> (...) mm."""
    idx = list(which)
    return (joints[..., idx, :] - truth[..., idx, :]).norm(dim=-1).mean(-1)


def summarize(errors_mm, threshold: float = SUCCESS_MM) -> dict:
    """Mean error, success rate (fraction < threshold) and a 95% normal confidence half-width of the mean."""
    e = np.asarray(errors_mm, dtype=np.float64).ravel()
    if e.size == 0:
        raise ValueError("no errors to summarise")
    ci = 1.96 * e.std(ddof=1) / math.sqrt(e.size) if e.size > 1 else float("nan")
    return {"mean_error_mm": float(e.mean()), "success_rate": float((e < threshold).mean()),
            "ci95_mm": float(ci), "n": int(e.size)}


def step_fps(step_seconds) -> float:
    """Frames per second as ``bench``, ``eval``, ``track`` and ``demo`` report it: 1 / the median wall-clock
    seconds of one ``Tracker.step`` call (reading the frame not included), over the frames after the first
    (the first one may compile or load the optimizer); a single frame counts as it is."""
    t = np.asarray(step_seconds, dtype=np.float64).ravel()
    if t.size == 0:
        raise ValueError("no step times to make a frame rate of")
    return float(1.0 / np.median(t[1:] if t.size > 1 else t))
