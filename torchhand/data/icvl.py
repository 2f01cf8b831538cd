"""The ICVL hand posture dataset (Tang et al., CVPR 2014): reader, writer and joint map.

Layout::

    root/
      labels.txt            (training; the test files are test_seq_1.txt, test_seq_2.txt)
      Depth/<seq>/image_NNNN.png   320 x 240 single-channel 16-bit PNG, depth in mm, 0 = no depth

Each label line is an image path relative to ``Depth/`` followed by 16 joints x (u, v, d): u, v in pixels
(v down), d in mm.  The joints: palm, then thumb, index, middle, ring, little, each root / mid / tip.  This
module back-projects (u, v, d) with the camera into the OpenCV frame.  Camera: fx = fy = 241.42, centre
(160, 120).

Joint map: a finger's root, mid and tip are our mcp, pip and tip (the label has no third finger joint).  The
palm point is not our wrist and the thumb's root and mid are not documented as particular joints, so of the
thumb only the tip is shared: 13 joints, no wrist.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .depth_io import read_depth
from .msra14 import DatasetError
from .sequence import HandSequence, apply_joint_map, check_camera, stat_frames

__all__ = ["ICVL_CAMERA", "ICVL_JOINT_NAMES", "ICVL_JOINT_MAP", "open_icvl", "write_icvl", "LABEL_FILES"]

ICVL_CAMERA = dict(fx=241.42, fy=241.42, cx=160.0, cy=120.0, width=320, height=240)
ICVL_JOINT_NAMES: tuple[str, ...] = ("palm",) + tuple(
    f"{f}_{p}" for f in ("thumb", "index", "middle", "ring", "little") for p in ("root", "mid", "tip"))
ICVL_NUM_JOINTS = 16
LABEL_FILES = ("labels.txt", "test_seq_1.txt", "test_seq_2.txt")
IMAGE_DIR = "Depth"

ICVL_JOINT_MAP: dict[str, tuple[int, ...]] = {"thumb_tip": (3,)}
for _k, _f in enumerate(("index", "middle", "ring", "little")):
    _b = 4 + 3 * _k
    ICVL_JOINT_MAP.update({f"{_f}_mcp": (_b,), f"{_f}_pip": (_b + 1,), f"{_f}_tip": (_b + 2,)})


def _uvd_to_xyz(uvd: np.ndarray, cam: dict) -> np.ndarray:
    d = uvd[..., 2]
    return np.stack([(uvd[..., 0] - cam["cx"]) * d / cam["fx"], (uvd[..., 1] - cam["cy"]) * d / cam["fy"], d], -1)


def _find_labels(root: Path, labels) -> Path:
    if labels is not None:
        p = Path(labels)
        return p if p.is_absolute() or p.exists() else root / p
    if root.is_file():
        return root
    for name in LABEL_FILES:
        if (root / name).is_file():
            return root / name
    raise DatasetError(f"{root}: no label file ({', '.join(LABEL_FILES)}); pass labels=")


def read_icvl_labels(path) -> tuple[list[str], np.ndarray]:
    """An ICVL label file -> (image paths as written, ``(F, 16, 3)`` float64 (u, v, d))."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="ascii").splitlines()
    except FileNotFoundError:
        raise DatasetError(f"{path}: label file not found") from None
    except UnicodeDecodeError as e:
        raise DatasetError(f"{path}: label file is not plain ASCII text ({e.reason} at byte {e.start})") from None
    except OSError as e:  # a directory of that name, a plain file where a folder of the path should be, ...
        raise DatasetError(f"{path}: label file could not be read ({e.strerror})") from None
    names, rows = [], []
    n_values = ICVL_NUM_JOINTS * 3
    for k, line in enumerate(lines, 1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != 1 + n_values:
            raise DatasetError(f"{path}: line {k} has {len(tokens)} fields, expected an image path and {n_values} "
                               f"numbers (16 joints x u, v, d)")
        try:
            v = np.array([float(t) for t in tokens[1:]])
        except ValueError:
            raise DatasetError(f"{path}: line {k} holds a non-numeric value") from None
        if not np.isfinite(v).all():
            raise DatasetError(f"{path}: line {k} holds NaN or inf")
        names.append(tokens[0])
        rows.append(v.reshape(ICVL_NUM_JOINTS, 3))
    if not rows:
        raise DatasetError(f"{path}: label file holds no frames")
    return names, np.stack(rows)


def open_icvl(root, labels=None, camera=None) -> HandSequence:
    """Open an ICVL label file and its images.

    Args:
        root: the folder holding the label file and ``Depth/`` (or the label file itself).
        labels: the label file (default: the first of ``labels.txt``, ``test_seq_1.txt``, ``test_seq_2.txt``
            found in ``root``); image paths are relative to ``Depth/`` beside it, else to its own folder.
        camera: intrinsics instead of :data:`ICVL_CAMERA`.
    """
    root = Path(root)
    if not root.exists():
        raise DatasetError(f"{root}: ICVL folder not found")
    lab = _find_labels(root, labels)
    names, uvd = read_icvl_labels(lab)
    cam = check_camera(ICVL_CAMERA if camera is None else camera, lab)
    base = lab.parent / IMAGE_DIR if (lab.parent / IMAGE_DIR).is_dir() else lab.parent
    paths = [base / n for n in names]
    stat_frames(paths, f"depth image (listed in {lab.name})")
    jn, gt = apply_joint_map(_uvd_to_xyz(uvd, cam), ICVL_JOINT_MAP)
    return HandSequence("icvl", lab, cam, jn, gt, paths, read_depth, name=lab.stem)


def write_icvl(root, depths, joints16, sequence: str = "seq", labels: str = "labels.txt") -> Path:
    """Write frames in the ICVL layout; returns the label file.

    ``depths``: iterable of ``(240, 320)`` depth in mm, integers 0..65535 after rounding (0 = no depth);
    ``joints16``: ``(F, 16, 3)`` mm in the OpenCV frame, ICVL's joint order (written as u, v, d)."""
    import cv2

    root = Path(root)
    img_dir = root / IMAGE_DIR / sequence
    img_dir.mkdir(parents=True, exist_ok=True)
    j = np.asarray(joints16, dtype=np.float64)
    lab = root / labels
    if j.ndim != 3 or j.shape[1:] != (ICVL_NUM_JOINTS, 3) or not np.isfinite(j).all():
        raise DatasetError(f"{lab}: joints must be finite with shape (F, 16, 3), got {j.shape}")
    c = ICVL_CAMERA
    uvd = np.stack([c["fx"] * j[..., 0] / j[..., 2] + c["cx"], c["fy"] * j[..., 1] / j[..., 2] + c["cy"],
                    j[..., 2]], -1)
    lines = []
    for n, d in enumerate(depths):
        if n >= len(j):
            raise DatasetError(f"{lab}: more depth frames than the {len(j)} joint frames")
        name = f"{sequence}/image_{n:04d}.png"
        d = np.rint(np.asarray(d))
        if d.shape != (c["height"], c["width"]) or not np.isfinite(d).all() or d.min() < 0 or d.max() > 65535:
            raise DatasetError(f"{img_dir / name}: depth must be finite 0..65535 mm of shape (240, 320)")
        ok, buf = cv2.imencode(".png", d.astype(np.uint16))
        buf.tofile(root / IMAGE_DIR / name)
        lines.append(name + " " + " ".join("%.4f" % v for v in uvd[n].ravel()))
    if len(lines) != len(j):
        raise DatasetError(f"{lab}: got {len(lines)} depth frames but {len(j)} joint frames")
    lab.write_text("\n".join(lines) + "\n", encoding="ascii")
    return lab
