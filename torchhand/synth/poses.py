"""Hand poses by class, for measuring detection and acquisition on the kinds of pose a user makes.

    thetas, labels = sample_pose_classes(model, camera, per_class=40, seed=0)   # (200, 26), 200 names

Each class fixes the finger joint angles (radians, within the model's limits) up to a uniform jitter,
and which fingers are extended (those a finger detector should find).  The global rotation is the class's
base orientation (the hand upright, palm towards the camera, fingers up) turned by a random rotation, and
the hand is placed at a random distance with every joint inside the image.

==============  =======================================================================================
class           fingers
==============  =======================================================================================
open            all five extended and spread, the thumb out in the palm plane
pointing        the index extended, the others curled into the palm, the thumb over them
pinch           thumb and index tips together (an "OK" sign), middle, ring and little extended
fist            all curled, the thumb across the curled fingers
palm_turned     open, turned by +-90 degrees about the hand's long axis (seen edge-on, fingers in a row)
==============  =======================================================================================
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..model.hand import HandModel
from ..model.layout import FINGERS, NUM_DOF, finger_slice

POSE_CLASSES = ("open", "pointing", "pinch", "fist", "palm_turned")

# (mcp_abd, mcp_flex, pip, dip) per finger and class; the abductions spread the open fingers apart
_SPREAD = {"index": 0.25, "middle": 0.05, "ring": -0.12, "little": -0.35}
_STRAIGHT = (0.05, 0.05, 0.05)
_CURLED = (1.3, 1.5, 1.0)
_THUMB_OUT = (-0.45, 0.1, 0.1, 0.1)  # abduction < 0 brings the thumb into the palm plane
_THUMB_OVER = (0.3, 0.6, 0.8, 0.4)
_EXTENDED = {"open": FINGERS, "pointing": ("index",), "pinch": ("middle", "ring", "little"), "fist": (),
             "palm_turned": FINGERS}


@dataclass
class PoseClassConfig:
    """Sampling ranges.

    distance_mm: uniform range of the hand's depth (the mean depth of its 21 joints).
    finger_jitter_rad: uniform +- jitter added to every finger angle of the class's template.
    rotation_rad: uniform +- rotation about each camera axis applied after the class's base orientation.
    margin_px: every joint projects at least this far inside the image (the hand is fully in view).
    forearm_recedes: keep only rotations whose forearm direction (the palm's +y axis, wrist side) points
        away from the camera, as for a hand held out in front of the body; the other half puts the
        forearm nearer than the hand, where segmentation by the nearest component takes the arm.
    """

    distance_mm: tuple[float, float] = (300.0, 700.0)
    finger_jitter_rad: float = 0.1
    rotation_rad: float = 0.35
    margin_px: float = 20.0
    forearm_recedes: bool = True


def extended_fingers(name: str) -> tuple[str, ...]:
    """The fingers a class holds extended (FINGERS names)."""
    _check(name)
    return _EXTENDED[name]


def _check(name: str) -> None:
    if name not in POSE_CLASSES:
        raise ValueError(f"unknown pose class {name!r}; expected one of {POSE_CLASSES}")


def _template(name: str) -> np.ndarray:
    """(26,) finger angles of a class (global DOFs zero)."""
    th = np.zeros(NUM_DOF)
    for f in FINGERS[:4]:
        s = finger_slice(f)
        if name in ("open", "palm_turned") or (name == "pointing" and f == "index") or (
                name == "pinch" and f != "index"):
            th[s] = (_SPREAD[f],) + _STRAIGHT
        elif name == "pinch":  # the index bends to meet the thumb
            th[s] = (0.1, 0.55, 0.65, 0.3)
        else:
            th[s] = (0.5 * _SPREAD[f],) + _CURLED
    thumb = finger_slice("thumb")
    if name in ("open", "palm_turned"):
        th[thumb] = _THUMB_OUT
    elif name == "pinch":
        th[thumb] = (0.35, 0.45, 0.45, 0.3)
    else:
        th[thumb] = _THUMB_OVER
    return th


def _rotation_matrix_xyz(a: float, b: float, c: float) -> np.ndarray:
    """R = Rx(a) Ry(b) Rz(c), the model's intrinsic X-Y-Z Euler convention."""
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return rx @ ry @ rz


def _euler_xyz(R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of ``_rotation_matrix_xyz`` (b in [-pi/2, pi/2])."""
    b = math.asin(max(-1.0, min(1.0, R[0, 2])))
    a = math.atan2(-R[1, 2], R[2, 2])
    c = math.atan2(-R[0, 1], R[0, 0])
    return a, b, c


def class_pose(name: str, model: HandModel, camera, rng: np.random.Generator,
               config: PoseClassConfig | None = None) -> torch.Tensor:
    """One pose (26,) float32 of class ``name``, drawn with ``rng`` (numpy Generator); every joint of
    ``model`` (at its scale) projects into ``camera``'s image, ``config.margin_px`` inside its border.

    Raises ValueError if the hand cannot be fitted into the image at the drawn distance.
    """
    _check(name)
    cfg = config or PoseClassConfig()
    th = _template(name)
    th[6:] += rng.uniform(-cfg.finger_jitter_rad, cfg.finger_jitter_rad, NUM_DOF - 6)
    base = np.eye(3)
    if name == "palm_turned":
        base = _rotation_matrix_xyz(0.0, float(rng.choice([-1.0, 1.0])) * math.pi / 2, 0.0)
    for _ in range(100):
        R = _rotation_matrix_xyz(*rng.uniform(-cfg.rotation_rad, cfg.rotation_rad, 3)) @ base
        if not cfg.forearm_recedes or R[2, 1] >= 0:
            break
    else:
        raise ValueError(f"rotation_rad {cfg.rotation_rad} gives no rotation with a receding forearm")
    th[3:6] = _euler_xyz(R)  # turned about the camera's axes
    theta = model.clamp(torch.as_tensor(th, dtype=torch.float32))
    with torch.no_grad():
        joints = model.joints(theta[None])[0].double().numpy()  # translation 0: joints relative to the wrist
    z = float(rng.uniform(*cfg.distance_mm))
    rel = joints - joints.mean(0)
    # the pixel box the hand's centre may take: every joint's projection must stay inside the margin
    zj = z + rel[:, 2]
    if (zj <= 1.0).any():
        raise ValueError(f"the hand does not fit in front of the camera at {z:.0f} mm")
    # a centre (X, Y) at depth z puts joint j at u = fx (X + x_j) / z_j + cx: bounds on X from each joint
    x_lo = ((cfg.margin_px - camera.cx) * zj / camera.fx - rel[:, 0]).max()
    x_hi = ((camera.width - 1 - cfg.margin_px - camera.cx) * zj / camera.fx - rel[:, 0]).min()
    y_lo = ((cfg.margin_px - camera.cy) * zj / camera.fy - rel[:, 1]).max()
    y_hi = ((camera.height - 1 - cfg.margin_px - camera.cy) * zj / camera.fy - rel[:, 1]).min()
    if x_lo > x_hi or y_lo > y_hi:
        raise ValueError(f"a {name} hand does not fit in the image at {z:.0f} mm")
    centre = np.array([rng.uniform(x_lo, x_hi), rng.uniform(y_lo, y_hi), z])
    theta = theta.clone()
    theta[:3] = torch.as_tensor(centre - joints.mean(0), dtype=torch.float32)
    return theta


def sample_pose_classes(model: HandModel, camera, per_class: int, seed: int = 0,
                        config: PoseClassConfig | None = None, classes=POSE_CLASSES,
                        ) -> tuple[torch.Tensor, list[str]]:
    """``per_class`` poses of each class, classes interleaved (open, pointing, ..., open, ...).

    Returns thetas (len(classes) * per_class, 26) float32 and the class name of each.  Each class draws
    from its own numpy Generator, seeded by (seed, the class's index in POSE_CLASSES), so a class's poses
    do not depend on which other classes are drawn.  A draw that does not fit in the image (a near hand
    turned so it spans more than the view) is drawn again, at most 20 times.
    """
    if per_class < 0:
        raise ValueError(f"per_class must be >= 0, got {per_class}")
    for c in classes:
        _check(c)
    rngs = {c: np.random.default_rng([seed, POSE_CLASSES.index(c)]) for c in classes}
    thetas, labels = [], []
    for _ in range(per_class):
        for c in classes:
            for attempt in range(20):
                try:
                    thetas.append(class_pose(c, model, camera, rngs[c], config))
                    break
                except ValueError:
                    if attempt == 19:
                        raise
            labels.append(c)
    out = torch.stack(thetas) if thetas else torch.zeros(0, NUM_DOF)
    return out, labels
