"""The MSRA hand gesture dataset (Sun et al., CVPR 2015, "MSRA-2015"): reader, writer and joint map.

Layout::

    root/P0 .. P8/<gesture>/     gestures 1-9, I, IP, L, MP, RP, T, TIP, Y
        000000_depth.bin  six 32-bit little-endian integers img_width, img_height, left, top, right, bottom,
                          then (right - left) x (bottom - top) float32 depth in mm of the crop [left, right) x
                          [top, bottom), row-major; the image outside the crop has no depth
        joint.txt         the frame count, then one line of 21 joints x (x, y, z) mm per frame

``joint.txt`` has MSRA-2014's axes (x right, y up, z = -depth: the public loaders negate z and project with
``v = cy - fy * y / z``) and MSRA-2014's joint order (wrist; index, middle, ring, little as mcp, pip, dip, tip;
thumb mcp, pip, dip, tip), which is ours: all 21 joints are shared.  It is read with the MSRA-2014 reader.
Camera: fx = fy = 241.42, centre (160, 120), 320 x 240.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..model.layout import JOINT_NAMES
from .depth_io import clean_depth
from .msra14 import JOINT_FILE, DatasetError, read_joints, write_joints
from .sequence import HandSequence, check_camera

__all__ = ["MSRA15_CAMERA", "MSRA15_JOINT_MAP", "MSRA15_GESTURES", "open_msra15", "read_msra15_bin",
           "write_msra15_bin", "write_msra15"]

MSRA15_CAMERA = dict(fx=241.42, fy=241.42, cx=160.0, cy=120.0, width=320, height=240)
MSRA15_JOINT_MAP: dict[str, tuple[int, ...]] = {n: (i,) for i, n in enumerate(JOINT_NAMES)}
MSRA15_GESTURES = ("1", "2", "3", "4", "5", "6", "7", "8", "9", "I", "IP", "L", "MP", "RP", "T", "TIP", "Y")
_HEADER = np.dtype("<i4")
_DEPTH = np.dtype("<f4")


def _bin_name(i: int) -> str:
    return f"{i:06d}_depth.bin"


def read_msra15_bin(path, width: int = 320, height: int = 240) -> np.ndarray:
    """One MSRA-2015 ``.bin`` -> ``(height, width)`` float32 mm, 0 outside the stored crop.

    NaN, inf and negative values (no depth the format can mean) are read as 0.  Raises DatasetError if the file
    is missing, shorter than its header, its image size is not ``width x height``, the crop lies outside the
    image, or the byte count disagrees with the crop."""
    path = Path(path)
    try:
        size = os.stat(path).st_size
    except FileNotFoundError:
        raise DatasetError(f"{path}: depth file not found") from None
    except OSError as e:  # e.g. a plain file where a folder of the path should be
        raise DatasetError(f"{path}: depth file could not be read ({e.strerror})") from None
    if not path.is_file():
        raise DatasetError(f"{path}: is not a file")
    if size < 6 * _HEADER.itemsize:
        raise DatasetError(f"{path}: {size} bytes, shorter than the 24-byte header - truncated?")
    raw = np.fromfile(path, dtype=np.uint8)
    w, h, left, top, right, bottom = (int(v) for v in raw[:24].view(_HEADER))
    if (w, h) != (width, height):
        raise DatasetError(f"{path}: header says a {w}x{h} image, expected {width}x{height}")
    if not (0 <= left <= right <= w and 0 <= top <= bottom <= h):
        raise DatasetError(f"{path}: crop left={left} top={top} right={right} bottom={bottom} is not inside the "
                           f"{w}x{h} image")
    n = (right - left) * (bottom - top)
    expected = 24 + n * _DEPTH.itemsize
    if size != expected:
        raise DatasetError(f"{path}: {size} bytes, expected {expected} (header + {right - left}x{bottom - top} "
                           f"float32 crop)" + (" - truncated?" if size < expected else ""))
    out = np.zeros((h, w), np.float32)
    out[top:bottom, left:right] = clean_depth(raw[24:].view(_DEPTH).reshape(bottom - top, right - left))
    return out


def write_msra15_bin(path, depth) -> None:
    """Write ``depth (240, 320)`` mm (0 = no depth) as an MSRA-2015 ``.bin``: the bounding box of the pixels
    with depth (an empty crop when there are none)."""
    path = Path(path)
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim != 2 or not np.isfinite(d).all() or (d < 0).any():
        raise DatasetError(f"{path}: depth must be a finite, non-negative (H, W) image, got shape {d.shape}")
    h, w = d.shape
    rows, cols = np.flatnonzero(d.any(1)), np.flatnonzero(d.any(0))
    if rows.size:
        top, bottom, left, right = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    else:
        top = bottom = left = right = 0
    header = np.array([w, h, left, top, right, bottom], dtype=_HEADER)
    with open(path, "wb") as f:
        f.write(header.tobytes())
        f.write(np.ascontiguousarray(d[top:bottom, left:right], dtype=_DEPTH).tobytes())


def _gesture_dir(root: Path, subject, gesture) -> Path:
    if not root.is_dir():
        raise DatasetError(f"{root}: MSRA-2015 folder not found")
    if (root / JOINT_FILE).is_file() and subject is None and gesture is None:
        return root
    if subject is None or gesture is None:
        raise DatasetError(f"{root}: has no {JOINT_FILE}; give the subject (P0..P8) and the gesture "
                           f"({', '.join(MSRA15_GESTURES)}) or open a gesture folder")
    folder = root / str(subject) / str(gesture)
    if not folder.is_dir():
        raise DatasetError(f"{folder}: gesture folder not found")
    return folder


def open_msra15(root, subject: str | None = None, gesture: str | None = None, camera=None) -> HandSequence:
    """Open one gesture sequence: ``root`` is the gesture folder itself, or the dataset root with ``subject``
    (``"P0"``..``"P8"``) and ``gesture`` (``"1"``, ..., ``"Y"``)."""
    folder = _gesture_dir(Path(root), subject, gesture)
    joints = read_joints(folder / JOINT_FILE)
    cam = check_camera(MSRA15_CAMERA if camera is None else camera, folder)
    paths = [folder / _bin_name(i) for i in range(len(joints))]
    for p in paths:
        if not p.is_file():
            raise DatasetError(f"{p}: depth frame missing ({JOINT_FILE} lists {len(paths)} frames)")

    def load(p):
        return read_msra15_bin(p, cam["width"], cam["height"])

    return HandSequence("msra15", folder, cam, JOINT_NAMES, joints.copy(), paths, load,
                        name=f"{folder.parent.name}/{folder.name}")


def write_msra15(folder, depths, joints21) -> Path:
    """Write a gesture folder: ``depths`` an iterable of ``(240, 320)`` mm, ``joints21 (F, 21, 3)`` mm in the
    OpenCV frame.  ``joint.txt`` is written last, so an interrupted write leaves a folder the reader refuses."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    n = 0
    for d in depths:
        write_msra15_bin(folder / _bin_name(n), d)
        n += 1
    if n != len(joints21):
        raise DatasetError(f"{folder}: got {n} depth frames but {len(joints21)} joint frames")
    write_joints(folder / JOINT_FILE, joints21)
    return folder
