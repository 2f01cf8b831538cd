"""The HANDS 2017 challenge data (BigHand2.2M, Yuan et al., CVPR 2017): reader, writer and joint map.

Layout of the training set::

    root/
      Training_Annotation.txt   one line per frame: the image name, then 21 joints x (x, y, z) in mm
      images/image_D00000001.png  640 x 480 single-channel 16-bit PNG, depth in mm, 0 = no depth

The joints are in the camera frame with x right, y down, z forward (the public loaders project them with
``u = cx + fx * x / z``, ``v = cy + fy * y / z``), so they are read as they are.  Joint order: wrist, the MCPs
of thumb, index, middle, ring, little, then thumb PIP, DIP, TIP, index PIP, DIP, TIP, middle ..., ring ...,
little ...; all 21 map onto ours by name.  Camera (Intel RealSense SR300): fx = 475.065948, fy = 475.065857,
centre (315.944855, 245.287079).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .depth_io import read_depth
from .msra14 import DatasetError
from .sequence import HandSequence, apply_joint_map, check_camera, stat_frames

__all__ = ["HANDS17_CAMERA", "HANDS17_JOINT_NAMES", "HANDS17_JOINT_MAP", "open_hands17", "write_hands17"]

HANDS17_CAMERA = dict(fx=475.065948, fy=475.065857, cx=315.944855, cy=245.287079, width=640, height=480)
_FINGERS = ("thumb", "index", "middle", "ring", "little")
HANDS17_JOINT_NAMES: tuple[str, ...] = ("wrist",) + tuple(f"{f}_mcp" for f in _FINGERS) + tuple(
    f"{f}_{p}" for f in _FINGERS for p in ("pip", "dip", "tip"))
HANDS17_JOINT_MAP: dict[str, tuple[int, ...]] = {n: (i,) for i, n in enumerate(HANDS17_JOINT_NAMES)}
ANNOTATION_FILE = "Training_Annotation.txt"
IMAGE_DIR = "images"


def read_hands17_annotation(path) -> tuple[list[str], np.ndarray]:
    """An annotation file -> (image names, ``(F, 21, 3)`` float64 mm as stored)."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="ascii").splitlines()
    except FileNotFoundError:
        raise DatasetError(f"{path}: annotation file not found") from None
    except UnicodeDecodeError as e:
        raise DatasetError(f"{path}: annotation file is not plain ASCII text ({e.reason} at byte {e.start})") \
            from None
    except OSError as e:  # a directory of that name, a plain file where a folder of the path should be, ...
        raise DatasetError(f"{path}: annotation file could not be read ({e.strerror})") from None
    names, rows = [], []
    for k, line in enumerate(lines, 1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != 64:
            raise DatasetError(f"{path}: line {k} has {len(tokens)} fields, expected an image name and 63 numbers "
                               f"(21 joints x x, y, z)")
        try:
            v = np.array([float(t) for t in tokens[1:]])
        except ValueError:
            raise DatasetError(f"{path}: line {k} holds a non-numeric value") from None
        if not np.isfinite(v).all():
            raise DatasetError(f"{path}: line {k} holds NaN or inf")
        names.append(tokens[0])
        rows.append(v.reshape(21, 3))
    if not rows:
        raise DatasetError(f"{path}: annotation file holds no frames")
    return names, np.stack(rows)


def open_hands17(root, annotation=None, images=None, camera=None) -> HandSequence:
    """Open HANDS 2017 frames: ``root`` holds ``Training_Annotation.txt`` (or pass ``annotation=``) and the
    images in ``images/`` (or pass ``images=``)."""
    root = Path(root)
    if not root.exists():
        raise DatasetError(f"{root}: HANDS 2017 folder not found")
    ann = Path(annotation) if annotation is not None else root / ANNOTATION_FILE
    names, raw = read_hands17_annotation(ann)
    img_dir = Path(images) if images is not None else root / IMAGE_DIR
    paths = [img_dir / n for n in names]
    stat_frames(paths, f"depth image (listed in {ann.name})")
    cam = check_camera(HANDS17_CAMERA if camera is None else camera, ann)
    jn, gt = apply_joint_map(raw, HANDS17_JOINT_MAP)
    return HandSequence("hands17", root, cam, jn, gt, paths, read_depth)


def write_hands17(root, depths, joints21) -> Path:
    """Write frames in the HANDS 2017 training layout; returns the annotation file.

    ``depths``: iterable of ``(480, 640)`` depth in mm, integers 0..65535 after rounding (0 = no depth);
    ``joints21``: ``(F, 21, 3)`` mm in the OpenCV frame in HANDS 2017's joint order."""
    import cv2

    root = Path(root)
    (root / IMAGE_DIR).mkdir(parents=True, exist_ok=True)
    ann = root / ANNOTATION_FILE
    j = np.asarray(joints21, dtype=np.float64)
    if j.ndim != 3 or j.shape[1:] != (21, 3) or not np.isfinite(j).all():
        raise DatasetError(f"{ann}: joints must be finite with shape (F, 21, 3), got {j.shape}")
    lines = []
    for n, d in enumerate(depths):
        if n >= len(j):
            raise DatasetError(f"{ann}: more depth frames than the {len(j)} joint frames")
        name = f"image_D{n + 1:08d}.png"
        d = np.rint(np.asarray(d))
        if d.shape != (480, 640) or not np.isfinite(d).all() or d.min() < 0 or d.max() > 65535:
            raise DatasetError(f"{root / IMAGE_DIR / name}: depth must be finite 0..65535 mm of shape (480, 640)")
        ok, buf = cv2.imencode(".png", d.astype(np.uint16))
        buf.tofile(root / IMAGE_DIR / name)
        lines.append(name + "\t" + " ".join("%.6f" % v for v in j[n].ravel()))
    if len(lines) != len(j):
        raise DatasetError(f"{ann}: got {len(lines)} depth frames but {len(j)} joint frames")
    ann.write_text("\n".join(lines) + "\n", encoding="ascii")
    return ann
