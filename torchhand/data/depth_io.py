"""Depth images from files, whatever the source: 16-bit PNG, ``.npy``, ``.npz`` and MSRA-2014 ``.bin``.

Every reader returns float32 depth in **millimetres**, ``(H, W)`` per frame, with **0 meaning "no depth"**.
Sensor and renderer outputs mark missing pixels in different ways, so values that are NaN, +-inf or negative are
all turned into 0 here; downstream code only ever has to test ``depth > 0``.

Units: integer sources (PNG, integer arrays) are multiplied by ``depth_unit_mm``, the size of one raw step in mm.
``None`` (the default) means 1.0, i.e. the values are already mm (MSRA ``.bin``, Kinect/most RealSense PNGs,
float arrays from our synthesizer). Intel SR300/SR305 PNGs need ``depth_unit_mm=0.124987``.

Errors (missing file, wrong dtype or number of dimensions, empty folder, ...) raise
:class:`torchhand.data.msra14.DatasetError` with the path in the message.
"""
from __future__ import annotations

import math
import re
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from .msra14 import JOINT_FILE, DatasetError, open_subject, read_camera, read_depth_bin

__all__ = ["read_depth", "read_depth_sequence", "DepthSequence", "clean_depth", "natural_key", "decode_image"]

_IMAGE_EXTS = (".png", ".bin")


def _err(path, msg: str) -> DatasetError:
    return DatasetError(f"{path}: {msg}")


def _unit(depth_unit_mm) -> float:
    if depth_unit_mm is None:
        return 1.0
    u = float(depth_unit_mm)
    if not (math.isfinite(u) and u > 0):
        raise ValueError(f"depth_unit_mm must be a positive number, got {depth_unit_mm!r}")
    return u


def clean_depth(depth, depth_unit_mm: float = 1.0) -> np.ndarray:
    """Scale raw depth to float32 mm and zero the invalid pixels (NaN, inf, negative). Same shape as input."""
    d = np.asarray(depth).astype(np.float32, copy=True)
    if depth_unit_mm != 1.0:
        d *= np.float32(depth_unit_mm)
    # `~(d >= 0)` is also true for NaN, which a plain `d < 0` test would let through.
    d[~(d >= 0) | ~np.isfinite(d)] = 0.0
    return d


def _check_numeric(path, arr: np.ndarray) -> None:
    # bool / complex / object / string arrays are never depth; a silent cast would hide a wrong file or key.
    if arr.dtype == np.bool_ or not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise _err(path, f"depth must be an integer or float array, got dtype {arr.dtype}")


def _require_file(path: Path) -> None:
    if not path.exists():
        raise _err(path, "file not found")
    if not path.is_file():
        raise _err(path, "is not a file")


def decode_image(path) -> np.ndarray:
    """The image in file ``path`` as OpenCV decodes it (any depth and channels), or DatasetError naming it."""
    import cv2  # deferred: the rest of torchhand.data works without OpenCV's import cost

    path = Path(path)
    _require_file(path)
    # imdecode instead of imread: imread returns None for unreadable files *and* for non-ASCII paths on some
    # platforms, with no reason given.  An empty buffer is not passed: imdecode asserts on it (a cv2.error
    # that names no file).
    buf = np.fromfile(path, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if img is None:
        raise _err(path, "could not be decoded as an image")
    return img


def _read_png(path: Path) -> np.ndarray:
    img = decode_image(path)
    if img.dtype != np.uint16 or img.ndim != 2:
        channels = 1 if img.ndim == 2 else img.shape[2]
        raise _err(path, f"expected a single-channel 16-bit depth PNG, got {img.dtype} with {channels} channel(s)")
    return img


def _load_array(path: Path, key: str | None, mmap: bool = False) -> np.ndarray:
    """The array inside a ``.npy`` or the ``key`` (or only) array of a ``.npz``."""
    _require_file(path)
    npy = path.suffix.lower() == ".npy"
    try:
        # np.load goes by the content, not the name: a .npz renamed .npy would come back as an archive
        loaded = np.load(path, mmap_mode="r" if mmap and npy else None, allow_pickle=False)
        archive = isinstance(loaded, np.lib.npyio.NpzFile)
        if archive and npy:
            loaded.close()
            raise _err(path, "holds a .npz archive, not a .npy array; rename it .npz")
        if not archive and not npy:
            raise _err(path, "holds a single .npy array, not a .npz archive; rename it .npy")
        if npy:
            arr = loaded
        else:
            with loaded as z:
                names = list(z.files)
                if key is None:
                    if len(names) != 1:
                        raise _err(path, f"holds {len(names)} arrays {names}; pass key= to choose one")
                    key = names[0]
                elif key not in names:
                    raise _err(path, f"has no array {key!r} (present: {names})")
                arr = z[key]
    except DatasetError:
        raise
    # numpy's parsers raise whatever their step met on malformed bytes (ValueError, EOFError, SyntaxError and
    # tokenize.TokenError from a damaged header, zipfile.BadZipFile, zlib.error, MemoryError for a header
    # claiming a huge array, ...): all of them mean this file is not a usable array
    except Exception as e:
        raise _err(path, f"could not be loaded as a numpy array ({type(e).__name__}: {e})") from None
    _check_numeric(path, arr)
    if arr.size == 0:
        raise _err(path, f"holds no pixels (shape {arr.shape})")
    return arr


def read_depth(path, depth_unit_mm: float | None = None, key: str | None = None,
               bin_size: tuple[int, int] | None = None) -> np.ndarray:
    """Read one depth frame: ``(H, W)`` float32, mm, 0 = no depth (NaN/inf/negative values become 0).

    Args:
        path: ``.png`` (16-bit single channel), ``.npy``, ``.npz`` or MSRA-2014 ``.bin`` (320 x 240).
        depth_unit_mm: mm per raw unit; ``None`` = 1.0. Applied to every format (for ``.bin`` and float arrays
            leave it at 1.0).
        key: array name inside a ``.npz``; optional when the archive holds a single array.
        bin_size: ``(width, height)`` of a ``.bin``; None = the ``camera.json`` beside it, else 320 x 240.

    A stack ``(F, H, W)`` is refused here; use :func:`read_depth_sequence` for it.
    """
    path = Path(path)
    unit = _unit(depth_unit_mm)
    ext = path.suffix.lower()
    if ext == ".png":
        raw = _read_png(path)
    elif ext == ".bin":
        if bin_size is None:
            cam = read_camera(path.parent)
            bin_size = (cam["width"], cam["height"])
        raw = read_depth_bin(path, *bin_size)
    elif ext in (".npy", ".npz"):
        raw = _load_array(path, key)
        if raw.ndim != 2:
            hint = "; use read_depth_sequence for a stack of frames" if raw.ndim == 3 else ""
            raise _err(path, f"expected a 2-D (H, W) depth array, got shape {raw.shape}{hint}")
    else:
        raise _err(path, f"unsupported depth file type {ext!r} (expected .png, .npy, .npz or .bin)")
    return clean_depth(raw, unit)


def natural_key(name: str) -> tuple:
    """Sort key comparing digit runs as numbers, so ``depth_9.png`` comes before ``depth_10.png``."""
    return tuple(int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name))


class DepthSequence(Sequence):
    """Lazy sequence of depth frames; ``seq[i]`` is ``(H, W)`` float32 mm, cleaned as in :func:`read_depth`.

    Built by :func:`read_depth_sequence`. ``len(seq)`` is known without reading any pixels, so it can drive a
    progress bar. ``paths`` lists the per-frame files (empty for an array stack). All frames must share one
    shape; a frame of a different size raises :class:`DatasetError` when it is read.
    """

    def __init__(self, source: Path, paths: list[Path] | None = None, stack: np.ndarray | None = None,
                 depth_unit_mm: float = 1.0):
        self.source = source
        self.paths = list(paths) if paths is not None else []
        self._stack = stack
        self._unit = depth_unit_mm
        self._shape: tuple[int, int] | None = None

    def __len__(self) -> int:
        return len(self._stack) if self._stack is not None else len(self.paths)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        if self._stack is not None:
            return clean_depth(self._stack[i], self._unit)
        path = self.paths[i]
        frame = read_depth(path, self._unit)
        if self._shape is None:
            self._shape = frame.shape
        elif frame.shape != self._shape:
            raise _err(path, f"frame shape {frame.shape} differs from the sequence's {self._shape}")
        return frame

    def __iter__(self) -> Iterator[np.ndarray]:
        for i in range(len(self)):
            yield self[i]

    def __repr__(self) -> str:
        return f"DepthSequence({str(self.source)!r}, {len(self)} frames)"


def read_depth_sequence(path, depth_unit_mm: float | None = None, key: str | None = None) -> DepthSequence:
    """Depth frames from a folder or a stack file, as a lazy :class:`DepthSequence` of ``(H, W)`` float32 mm.

    ``path`` may be:

    - an MSRA-2014 subject folder (holding ``joint.txt``): its frames in order, validated by
      :func:`torchhand.data.msra14.open_subject`;
    - a folder of ``.png`` (or ``.bin``) files, ordered naturally by the numbers in their names
      (``frame_2.png`` before ``frame_10.png``); mixing both types is refused;
    - a ``.npy`` / ``.npz`` holding ``(F, H, W)`` (or a single ``(H, W)`` frame); ``.npy`` is memory-mapped;
    - a single ``.png`` / ``.bin`` file (a one-frame sequence).

    ``depth_unit_mm`` and ``key`` are as in :func:`read_depth`.
    """
    path = Path(path)
    unit = _unit(depth_unit_mm)
    if not path.exists():
        raise _err(path, "not found")
    if path.is_dir():
        if (path / JOINT_FILE).is_file():
            return DepthSequence(path, paths=open_subject(path).depth_paths, depth_unit_mm=unit)
        files = [p for p in path.iterdir() if p.is_file() and p.suffix.lower() in _IMAGE_EXTS]
        kinds = {p.suffix.lower() for p in files}
        if not files:
            if any(p.is_dir() and (p / JOINT_FILE).is_file() for p in path.iterdir()):
                raise _err(path, "looks like a dataset root; pass one subject folder")
            raise _err(path, "folder holds no depth images (.png or .bin)")
        if len(kinds) > 1:
            raise _err(path, f"folder mixes depth file types {sorted(kinds)}; keep one type per folder")
        files.sort(key=lambda p: natural_key(p.name))
        return DepthSequence(path, paths=files, depth_unit_mm=unit)
    ext = path.suffix.lower()
    if ext in (".npy", ".npz"):
        arr = _load_array(path, key, mmap=True)
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3:
            raise _err(path, f"expected an (F, H, W) depth stack or one (H, W) frame, got shape {arr.shape}")
        if len(arr) == 0:
            raise _err(path, "depth stack holds no frames")
        return DepthSequence(path, stack=arr, depth_unit_mm=unit)
    if ext in _IMAGE_EXTS:
        return DepthSequence(path, paths=[path], depth_unit_mm=unit)
    raise _err(path, f"unsupported depth source type {ext!r}")
