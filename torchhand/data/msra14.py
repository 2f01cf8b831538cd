"""Reading and writing the MSRA-2014 hand tracking dataset (Qian et al., CVPR 2014) in its published layout.

Layout of a dataset root::

    root/
      Subject1/
        000000_depth.bin   320 x 240 float32 little-endian, mm, row-major (u fastest), no header, 0 = no depth
        000001_depth.bin
        ...
        joint.txt          first line the frame count F, then F lines of 63 floats (21 joints x xyz, mm)
      Subject2/ ...

Synthetic subjects from other cameras add (torchhand's extension of the layout; MSRA's own data has neither):

        camera.json        {"fx", "fy", "cx", "cy", "width", "height"}: the intrinsics, and the size of
                           every ``.bin`` (width x height float32); absent = the MSRA camera, 320 x 240
        000000_handmask.png  8-bit PNG, 255 where the hand is the visible surface with depth, else 0

``joint.txt`` uses the dataset's own axes (x right, y up, z = -depth). Everything returned from this module is
in torchhand's internal frame (OpenCV camera axes: x right, y down, z forward, mm); the conversion happens only
here, at the file boundary, via :func:`torchhand.data.convention.msra_to_opencv`. The joint order (wrist; index,
middle, ring, little as mcp, pip, dip, tip; thumb mcp, pip, dip, tip) is the same in the file and in torchhand.

Malformed input raises :class:`DatasetError` (a ``ValueError``) whose message starts with the offending path, so
a bad frame is never silently reshaped into garbage.
"""
from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .convention import msra_to_opencv, opencv_to_msra

__all__ = [
    "DatasetError",
    "MSRA14Subject",
    "open_subject",
    "write_subject",
    "read_joints",
    "write_joints",
    "read_depth_bin",
    "write_depth_bin",
    "depth_filename",
    "MSRA14_WIDTH",
    "MSRA14_HEIGHT",
    "MSRA14_FOCAL",
    "MSRA14_CAMERA",
    "MSRA14_SUBJECT_SCALES",
    "JOINT_FILE",
    "NUM_JOINTS",
    "CAMERA_FILE",
    "read_camera",
    "write_camera",
    "hand_mask_filename",
]

MSRA14_WIDTH = 320
MSRA14_HEIGHT = 240
MSRA14_FOCAL = 241.42
# Published intrinsics: fx = fy, principal point at the image centre.
MSRA14_CAMERA = dict(fx=MSRA14_FOCAL, fy=MSRA14_FOCAL, cx=160.0, cy=120.0, width=MSRA14_WIDTH, height=MSRA14_HEIGHT)
# Global hand-model scale per subject, from the dataset readme.
MSRA14_SUBJECT_SCALES = {
    "Subject1": 1.1,
    "Subject2": 1.0,
    "Subject3": 0.9,
    "Subject4": 0.95,
    "Subject5": 1.1,
    "Subject6": 1.0,
}
NUM_JOINTS = 21
JOINT_FILE = "joint.txt"
CAMERA_FILE = "camera.json"
_DEPTH_FMT = "%06d_depth.bin"
_MASK_FMT = "%06d_handmask.png"
_CAMERA_KEYS = ("fx", "fy", "cx", "cy", "width", "height")
_DEPTH_DTYPE = np.dtype("<f4")  # the files are little-endian whatever the host is
_SUBJECT_RE = re.compile(r"^Subject\d+$")


class DatasetError(ValueError):
    """A dataset file or folder is missing or does not match the expected format. The message names the path."""


def _err(path, msg: str) -> DatasetError:
    return DatasetError(f"{path}: {msg}")


def depth_filename(index: int) -> str:
    """File name of frame ``index`` inside a subject folder, e.g. ``000004_depth.bin``."""
    return _DEPTH_FMT % index


def hand_mask_filename(index: int) -> str:
    """File name of frame ``index``'s hand mask, e.g. ``000004_handmask.png``."""
    return _MASK_FMT % index


# ------------------------------------------------------------------------------------------------------ camera


def read_camera(folder) -> dict:
    """The intrinsics of a subject folder: its ``camera.json``, else the MSRA camera (320 x 240).

    Returns ``dict(fx, fy, cx, cy, width, height)`` (floats, ints for the size).  A camera.json that is not
    JSON (or not a file), lacks a key, has an unknown one, a value that is not a finite number, a
    non-positive focal length or size raises DatasetError."""
    import json

    path = Path(folder) / CAMERA_FILE
    if not path.exists():
        return dict(MSRA14_CAMERA)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise _err(path, f"is not valid JSON ({e})") from None
    except OSError as e:  # a directory of that name: taking the MSRA camera instead would misread every frame
        raise _err(path, f"could not be read ({e.strerror})") from None
    if not isinstance(data, dict) or set(data) != set(_CAMERA_KEYS):
        got = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise _err(path, f"must hold exactly the keys {list(_CAMERA_KEYS)}, got {got}")
    if any(isinstance(data[k], bool) for k in _CAMERA_KEYS):  # float(true) would be 1.0
        raise _err(path, "values must be numbers, not true / false")
    try:
        cam = {k: float(data[k]) for k in _CAMERA_KEYS[:4]}
        cam.update(width=int(data["width"]), height=int(data["height"]))
    except (TypeError, ValueError, OverflowError):
        raise _err(path, "values must be numbers") from None
    if data["width"] != cam["width"] or data["height"] != cam["height"]:
        raise _err(path, "width and height must be integers")
    if not all(math.isfinite(cam[k]) for k in _CAMERA_KEYS[:4]) or min(cam["fx"], cam["fy"]) <= 0 \
            or min(cam["width"], cam["height"]) <= 0:
        raise _err(path, f"focal lengths and size must be positive and finite, got {cam}")
    return cam


def write_camera(folder, camera) -> Path:
    """Write ``camera`` (a dict with fx, fy, cx, cy, width, height, or an object with those attributes) as
    ``folder/camera.json``; returns the path."""
    import json

    get = camera.__getitem__ if isinstance(camera, dict) else lambda k: getattr(camera, k)
    cam = {k: float(get(k)) for k in _CAMERA_KEYS[:4]}
    cam.update(width=int(get("width")), height=int(get("height")))
    path = Path(folder) / CAMERA_FILE
    path.write_text(json.dumps(cam, indent=1) + "\n", encoding="utf-8")
    read_camera(folder)  # refuse to leave a file that our own reader rejects
    return path


# --------------------------------------------------------------------------------------------------- depth .bin


def read_depth_bin(path, width: int = MSRA14_WIDTH, height: int = MSRA14_HEIGHT) -> np.ndarray:
    """Read one MSRA-2014 depth frame.

    Returns ``(height, width)`` float32 depth in mm, 0 = no depth: the values stored in the file, with NaN,
    inf and negative values (which the format cannot mean) read as 0.  :func:`write_depth_bin` refuses those,
    so what it wrote reads back bit for bit.

    Raises :class:`DatasetError` if the file is missing or its size is not ``width * height * 4`` bytes.
    """
    from .depth_io import clean_depth  # deferred: depth_io imports this module

    path = Path(path)
    expected = width * height * _DEPTH_DTYPE.itemsize
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise _err(path, "depth file not found") from None
    except OSError as e:  # e.g. a plain file where a folder of the path should be
        raise _err(path, f"depth file could not be read ({e.strerror})") from None
    if not path.is_file():
        raise _err(path, "is not a file")
    if size != expected:
        # A truncated download would otherwise be reshaped into a shifted, meaningless image.
        raise _err(
            path,
            f"depth file has {size} bytes, expected {expected} ({width}x{height} float32, no header)"
            + (" - truncated?" if size < expected else ""),
        )
    data = np.fromfile(path, dtype=_DEPTH_DTYPE, count=width * height)
    if data.size != width * height:  # file changed between stat and read
        raise _err(path, f"read {data.size} values, expected {width * height}")
    return clean_depth(data.reshape(height, width))


def write_depth_bin(path, depth, width: int = MSRA14_WIDTH, height: int = MSRA14_HEIGHT) -> None:
    """Write one depth frame in the MSRA-2014 ``.bin`` format.

    ``depth``: ``(height, width)`` array in mm (any real dtype; stored as little-endian float32), 0 = no depth.
    NaN, inf or negative values are refused because the format has no way to mark them and readers in other
    projects would take them at face value.
    """
    path = Path(path)
    arr = np.asarray(depth)
    if arr.shape != (height, width):
        raise _err(path, f"depth must have shape ({height}, {width}), got {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise _err(path, f"depth must be a real numeric array, got dtype {arr.dtype}")
    arr = arr.astype(_DEPTH_DTYPE, copy=False)
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise _err(path, "depth contains NaN, inf or negative values; use 0 for missing depth")
    np.ascontiguousarray(arr).tofile(path)


# ------------------------------------------------------------------------------------------------------ joints


def read_joints(path) -> np.ndarray:
    """Read an MSRA-2014 ``joint.txt``.

    Returns ``(F, 21, 3)`` float64 joint positions in mm in the OpenCV camera frame (the file's y and z are
    negated). Accepts LF or CRLF line ends (the original files use CRLF) and trailing blank lines.

    Raises :class:`DatasetError` if the file is missing, the first line is not a frame count, the count disagrees
    with the number of lines, or a line does not hold exactly 63 finite numbers.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="ascii", errors="strict")
    except FileNotFoundError:
        raise _err(path, "joint file not found") from None
    except UnicodeDecodeError as e:
        raise _err(path, f"joint file is not plain ASCII text ({e.reason} at byte {e.start})") from None
    except OSError as e:  # a directory of that name, a plain file where a folder of the path should be, ...
        raise _err(path, f"joint file could not be read ({e.strerror})") from None
    lines = text.rstrip().splitlines()
    if not lines:
        raise _err(path, "joint file is empty; expected the frame count on the first line")
    try:
        count = int(lines[0].strip())
    except ValueError:
        raise _err(path, f"line 1 should be the frame count, got {lines[0][:40]!r}") from None
    if count < 0:
        raise _err(path, f"negative frame count {count}")
    rows = lines[1:]
    if len(rows) != count:
        raise _err(path, f"header says {count} frames but {len(rows)} joint lines follow")
    n_values = NUM_JOINTS * 3
    out = np.empty((count, n_values), dtype=np.float64)
    for k, line in enumerate(rows):
        tokens = line.split()
        lineno = k + 2  # 1-based, after the header
        if len(tokens) != n_values:
            raise _err(path, f"line {lineno} has {len(tokens)} values, expected {n_values} (21 joints x 3)")
        try:
            out[k] = [float(t) for t in tokens]
        except ValueError:
            raise _err(path, f"line {lineno} holds a non-numeric value") from None
        if not np.all(np.isfinite(out[k])):
            raise _err(path, f"line {lineno} holds NaN or inf")
    return msra_to_opencv(out.reshape(count, NUM_JOINTS, 3))


def write_joints(path, joints_opencv) -> None:
    """Write ``joints_opencv`` ``(F, 21, 3)`` (mm, OpenCV frame) as an MSRA-2014 ``joint.txt``.

    The file gets the dataset's axes (y and z negated), the frame count on the first line and one line of 63
    space-separated values per frame. Six decimals keep the text exact to 1e-6 mm, far below any sensor noise.
    """
    path = Path(path)
    j = np.asarray(joints_opencv, dtype=np.float64)
    if j.ndim != 3 or j.shape[1:] != (NUM_JOINTS, 3):
        raise _err(path, f"joints must have shape (F, {NUM_JOINTS}, 3), got {j.shape}")
    if not np.all(np.isfinite(j)):
        raise _err(path, "joints contain NaN or inf")
    flat = opencv_to_msra(j).reshape(len(j), NUM_JOINTS * 3)
    parts = [f"{len(flat)}\n"]
    parts.extend(" ".join("%.6f" % v for v in row) + "\n" for row in flat)
    path.write_text("".join(parts), encoding="ascii")


# ----------------------------------------------------------------------------------------------------- subjects


@dataclass
class MSRA14Subject:
    """One subject folder of MSRA-2014, depth loaded lazily.

    Attributes:
        path: the subject folder.
        name: subject name, e.g. ``"Subject1"`` (used to look up the scale).
        joints: ``(F, 21, 3)`` float64 ground truth in mm, OpenCV frame (read-only); ``joints[i]`` is frame i.
        frames: frame indices ``[0, ..., F-1]``; frame i lives in ``depth_paths[i]``.
        depth_paths: the ``%06d_depth.bin`` file of every frame.
        scale: global hand-model scale of this subject (None if unknown and not given).
        camera_params: ``dict(fx, fy, cx, cy, width, height)``: the folder's ``camera.json``, else the
            published MSRA intrinsics.

    ``len(s)`` is F, ``s.depth(i)`` the ``(height, width)`` float32 depth in mm, ``s[i]`` the pair
    ``(depth(i), joints[i])`` and iterating yields those pairs in order; ``s.hand_mask(i)`` the
    synthetic hand mask (``has_hand_masks`` says whether the folder holds them).
    """

    path: Path
    name: str
    joints: np.ndarray
    frames: list[int]
    depth_paths: list[Path]
    scale: float | None
    camera_params: dict = field(default_factory=lambda: dict(MSRA14_CAMERA))

    def __len__(self) -> int:
        return len(self.frames)

    def depth(self, i: int) -> np.ndarray:
        """Depth of frame ``i``: ``(height, width)`` float32, mm, 0 = no depth (:func:`read_depth_bin`)."""
        return read_depth_bin(self.depth_paths[i], self.camera_params["width"], self.camera_params["height"])

    @property
    def has_hand_masks(self) -> bool:
        return (self.path / hand_mask_filename(0)).is_file() if len(self) else False

    def hand_mask(self, i: int) -> np.ndarray:
        """Frame ``i``'s hand mask, ``(height, width)`` bool (synthetic subjects only)."""
        from .depth_io import decode_image

        path = self.path / hand_mask_filename(self.frames[i])
        if not path.is_file():
            raise _err(path, "hand mask not found (only synthetic subjects written with masks have them)")
        m = decode_image(path)
        shape = (self.camera_params["height"], self.camera_params["width"])
        if m.ndim != 2 or m.shape != shape:
            raise _err(path, f"expected a single-channel {shape[1]}x{shape[0]} mask image")
        return m > 0

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return self.depth(i), self.joints[i]

    def __iter__(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        for i in range(len(self)):
            yield self[i]


def _resolve_subject_dir(root: Path, subject: str | None) -> tuple[Path, str]:
    """Find the subject folder given either the dataset root or the subject folder itself."""
    if not root.exists():
        raise _err(root, "dataset path not found")
    if not root.is_dir():
        raise _err(root, "dataset path is not a folder")
    name = subject if subject is not None else "Subject1"
    candidate = root / name
    if candidate.is_dir():
        return candidate, name
    if (root / JOINT_FILE).is_file():
        # root is a subject folder. Its own name wins for the scale unless the caller named one explicitly;
        # an explicit name that contradicts a SubjectN folder name is almost certainly a mistake.
        if subject is None:
            return root, root.name
        if _SUBJECT_RE.match(root.name) and root.name != subject:
            raise _err(root, f"is the folder of {root.name}, but subject={subject!r} was requested")
        return root, subject
    present = sorted(p.name for p in root.iterdir() if p.is_dir() and _SUBJECT_RE.match(p.name))
    hint = f" (present: {', '.join(present)})" if present else f" and it has no {JOINT_FILE} either"
    raise _err(candidate, f"subject folder not found{hint}")


def open_subject(root, subject: str | None = None, scale: float | None = None) -> MSRA14Subject:
    """Open one MSRA-2014 subject.

    Args:
        root: the dataset root (holding ``SubjectN/``) or a subject folder itself.
        subject: folder name under ``root``. ``None`` means ``"Subject1"`` under a dataset root, or the folder's
            own name when ``root`` is a subject folder.
        scale: hand-model scale; ``None`` takes the published value for Subject1..6 (1.1, 1.0, 0.9, 0.95, 1.1,
            1.0), or None for other names.

    Reads ``joint.txt`` and checks that every frame's depth file exists and has the right size (a stat per
    frame, no pixel data is read). Raises :class:`DatasetError` naming the file on any problem.
    """
    sub_dir, name = _resolve_subject_dir(Path(root), subject)
    joints = read_joints(sub_dir / JOINT_FILE)
    joints.setflags(write=False)  # shared by all callers; a stray in-place edit would corrupt the ground truth
    frames = list(range(len(joints)))
    depth_paths = [sub_dir / depth_filename(i) for i in frames]
    camera = read_camera(sub_dir)
    w, h = camera["width"], camera["height"]
    expected = w * h * _DEPTH_DTYPE.itemsize
    for p in depth_paths:
        try:
            size = os.stat(p).st_size
        except FileNotFoundError:
            raise _err(p, f"depth frame missing ({JOINT_FILE} lists {len(frames)} frames)") from None
        if size != expected:
            # say where the size comes from: a lost camera.json shows up here, as frames of the wrong size
            src = CAMERA_FILE if (sub_dir / CAMERA_FILE).exists() else f"the MSRA camera: no {CAMERA_FILE}"
            raise _err(p, f"depth file has {size} bytes, expected {expected} ({w}x{h} float32 as in {src}, "
                          "no header)")
    if scale is None:
        scale = MSRA14_SUBJECT_SCALES.get(name)
    elif not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number, got {scale!r}")
    return MSRA14Subject(
        path=sub_dir,
        name=name,
        joints=joints,
        frames=frames,
        depth_paths=depth_paths,
        scale=None if scale is None else float(scale),
        camera_params=camera,
    )


def write_subject(root, subject: str, depths: Iterable, joints, overwrite: bool = False, camera=None) -> Path:
    """Write a subject folder ``root/subject`` in the MSRA-2014 layout; returns the folder.

    Args:
        depths: iterable of ``(height, width)`` depth frames in mm (0 = no depth), or of pairs ``(depth,
            hand_mask)`` with a bool mask of the same shape (written as ``%06d_handmask.png``); consumed one
            frame at a time so a caller can stream frames from a renderer, e.g. through ``tqdm``.
        camera: None (the MSRA camera, 320 x 240, no camera.json) or a dict / object with fx, fy, cx, cy,
            width, height: written as ``camera.json``, and the frames must have its size.
        joints: ``(F, 21, 3)`` mm, OpenCV frame; F must equal the number of depth frames.
        overwrite: allow replacing an existing subject (its old depth files and joint file are removed first, so
            no stale frames from a longer earlier run are left behind).

    ``joint.txt`` is written last, so an interrupted write leaves a folder that :func:`open_subject` refuses.
    """
    sub_dir = Path(root) / subject
    joints = np.asarray(joints, dtype=np.float64)
    joint_path = sub_dir / JOINT_FILE
    if joints.ndim != 3 or joints.shape[1:] != (NUM_JOINTS, 3):
        raise _err(joint_path, f"joints must have shape (F, {NUM_JOINTS}, 3), got {joints.shape}")
    if sub_dir.exists():
        old = sorted(sub_dir.glob("*_depth.bin")) + sorted(sub_dir.glob("*_handmask.png")) + \
            [p for p in (joint_path, sub_dir / CAMERA_FILE) if p.exists()]
        if old and not overwrite:
            raise _err(sub_dir, "subject folder already holds data; pass overwrite=True to replace it")
        for p in old:
            p.unlink()
    sub_dir.mkdir(parents=True, exist_ok=True)
    if camera is not None:
        write_camera(sub_dir, camera)
    cam = read_camera(sub_dir)
    w, h = cam["width"], cam["height"]
    n = 0
    for item in depths:
        if n >= len(joints):
            raise _err(sub_dir, f"more depth frames than the {len(joints)} joint frames")
        depth, mask = item if isinstance(item, tuple) else (item, None)
        write_depth_bin(sub_dir / depth_filename(n), depth, w, h)
        if mask is not None:
            import cv2

            mask = np.asarray(mask)
            if mask.shape != (h, w) or mask.dtype != np.bool_:
                raise _err(sub_dir / hand_mask_filename(n), f"hand mask must be a ({h}, {w}) bool array, got "
                           f"{mask.dtype} {mask.shape}")
            ok, buf = cv2.imencode(".png", mask.astype(np.uint8) * 255)
            buf.tofile(sub_dir / hand_mask_filename(n))
        n += 1
    if n != len(joints):
        raise _err(sub_dir, f"got {n} depth frames but {len(joints)} joint frames")
    write_joints(joint_path, joints)
    return sub_dir
