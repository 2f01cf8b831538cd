"""One labelled depth sequence of any dataset, in torchhand's units and axes, and joint maps onto our 21 joints.

Every reader in :mod:`torchhand.data` returns a :class:`HandSequence`: depth frames as ``(H, W)`` float32 mm
(0 = no depth), the camera intrinsics, and the ground-truth joints that the dataset shares with our 21 MSRA
joints (``torchhand.model.layout.JOINT_NAMES``), in the OpenCV camera frame (x right, y down, z forward, mm),
with their names.

A joint map says which of a dataset's joints is which of ours: ``{our_name: (dataset_index, ...)}``.  One index
is the same anatomical point; several are averaged (NYU marks the two sides of the wrist, whose midpoint is our
wrist).  Our joints absent from a map are not in the dataset.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..model.layout import JOINT_NAMES
from .msra14 import DatasetError

__all__ = ["HandSequence", "JointMap", "apply_joint_map", "expand_joints", "check_camera"]

JointMap = Mapping[str, tuple[int, ...]]

_CAMERA_KEYS = ("fx", "fy", "cx", "cy", "width", "height")


def _check_map(jmap: JointMap, num: int) -> list[str]:
    names = [n for n in JOINT_NAMES if n in jmap]  # our order, whatever the map's
    unknown = set(jmap) - set(JOINT_NAMES)
    if unknown:
        raise ValueError(f"joint map names joints we do not have: {sorted(unknown)}")
    for n in names:
        idx = jmap[n]
        if not idx or any(not 0 <= i < num for i in idx):
            raise ValueError(f"joint map entry {n}: {idx} is not a non-empty tuple of indices below {num}")
    return names


def apply_joint_map(raw: np.ndarray, jmap: JointMap) -> tuple[tuple[str, ...], np.ndarray]:
    """A dataset's joints ``raw (F, K, 3)`` -> (our names of the shared joints in our order, ``(F, J, 3)``)."""
    raw = np.asarray(raw, dtype=np.float64)
    if raw.ndim != 3 or raw.shape[2] != 3:
        raise ValueError(f"joints must have shape (F, K, 3), got {raw.shape}")
    names = _check_map(jmap, raw.shape[1])
    out = np.stack([raw[:, list(jmap[n])].mean(1) for n in names], axis=1) if names else \
        np.zeros((len(raw), 0, 3))
    return tuple(names), out


def expand_joints(joints21: np.ndarray, jmap: JointMap, num: int) -> np.ndarray:
    """Our joints ``(F, 21, 3)`` written into a dataset's layout of ``num`` joints: ``(F, num, 3)``.

    Every index of a map entry gets our joint (so an averaged entry averages back to it); indices no entry
    names are NaN, for the caller to fill.  The inverse of :func:`apply_joint_map` on the shared joints."""
    j = np.asarray(joints21, dtype=np.float64)
    if j.ndim != 3 or j.shape[1:] != (len(JOINT_NAMES), 3):
        raise ValueError(f"joints must have shape (F, {len(JOINT_NAMES)}, 3), got {j.shape}")
    out = np.full((len(j), num, 3), np.nan)
    for n in _check_map(jmap, num):
        out[:, list(jmap[n])] = j[:, [JOINT_NAMES.index(n)]]
    return out


def check_camera(camera, path) -> dict:
    """``camera`` (dict with fx, fy, cx, cy, width, height, or an object with those attributes) as a plain dict;
    DatasetError naming ``path`` when a value is missing or not positive."""
    get = camera.__getitem__ if isinstance(camera, Mapping) else lambda k: getattr(camera, k)
    try:
        cam = {k: float(get(k)) for k in _CAMERA_KEYS[:4]}
        cam.update(width=int(get("width")), height=int(get("height")))
    except (KeyError, AttributeError, TypeError, ValueError) as e:
        raise DatasetError(f"{path}: camera needs numeric {list(_CAMERA_KEYS)} ({e})") from None
    if not (np.isfinite([cam[k] for k in _CAMERA_KEYS[:4]]).all() and cam["fx"] > 0 and cam["fy"] > 0
            and cam["width"] > 0 and cam["height"] > 0):
        raise DatasetError(f"{path}: camera focal lengths and size must be positive and finite, got {cam}")
    return cam


@dataclass
class HandSequence:
    """A labelled depth sequence, depth loaded lazily.

    Attributes:
        dataset: the reader's name (``nyu``, ``icvl``, ``msra15``, ``hands17``, ``msra14``).
        path: the folder (or label file) it was opened from.
        camera: ``dict(fx, fy, cx, cy, width, height)``; every frame is ``(height, width)``.
        joint_names: our names of the joints the dataset shares with ours, in our order (``JOINT_NAMES``).
        joints: ``(F, J, 3)`` float64 ground truth in mm, OpenCV camera frame, read-only; ``J = len(joint_names)``.
        depth_paths: the file of every frame.
        load_depth: reads one of ``depth_paths`` into ``(height, width)`` float32 mm.
        scale: the subject's hand-model scale when the dataset publishes one, else None.
        name: the sequence's name for reports (the folder or label file, or the subject).

    ``len(s)`` is F, ``s.depth(i)`` frame i's ``(height, width)`` float32 depth in mm (0 = no depth),
    ``s[i]`` the pair ``(depth(i), joints[i])``; iterating yields those pairs in order.
    """

    dataset: str
    path: Path
    camera: dict
    joint_names: tuple[str, ...]
    joints: np.ndarray
    depth_paths: list[Path]
    load_depth: Callable[[Path], np.ndarray]
    scale: float | None = None
    name: str = ""

    def __post_init__(self):
        j = self.joints
        if j.ndim != 3 or j.shape[1:] != (len(self.joint_names), 3) or len(j) != len(self.depth_paths):
            raise DatasetError(f"{self.path}: {len(self.depth_paths)} frames and joints of shape {j.shape} for "
                               f"{len(self.joint_names)} joint names do not match")
        if not np.isfinite(j).all():
            bad = int(np.argwhere(~np.isfinite(j))[0, 0])
            raise DatasetError(f"{self.path}: ground truth of frame {bad} holds NaN or inf")
        if not self.name:
            self.name = Path(self.path).name
        j.setflags(write=False)  # shared by all callers; a stray in-place edit would corrupt the ground truth

    def __len__(self) -> int:
        return len(self.depth_paths)

    def depth(self, i: int) -> np.ndarray:
        """Frame ``i``: ``(height, width)`` float32 depth in mm, 0 = no depth."""
        d = self.load_depth(self.depth_paths[i])
        shape = (self.camera["height"], self.camera["width"])
        if d.shape != shape:
            raise DatasetError(f"{self.depth_paths[i]}: depth is {d.shape[1]}x{d.shape[0]}, the camera "
                               f"{shape[1]}x{shape[0]}")
        return d

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return self.depth(i), self.joints[i]

    def __iter__(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        for i in range(len(self)):
            yield self[i]

    @property
    def joint_indices(self) -> tuple[int, ...]:
        """Indices of ``joint_names`` in our 21 joints."""
        return tuple(JOINT_NAMES.index(n) for n in self.joint_names)

    def joints21(self) -> np.ndarray:
        """``(F, 21, 3)`` ground truth in our layout, NaN for the joints the dataset does not have."""
        out = np.full((len(self), len(JOINT_NAMES), 3), np.nan)
        out[:, list(self.joint_indices)] = self.joints
        return out


def stat_frames(paths: list[Path], what: str) -> None:
    """DatasetError naming the first of ``paths`` that is missing (a stat per frame, no pixel data read)."""
    for p in paths:
        if not p.is_file():
            raise DatasetError(f"{p}: {what} not found")
