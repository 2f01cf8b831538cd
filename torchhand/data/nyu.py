"""The NYU hand pose dataset (Tompson et al., TOG 2014): reader, writer and joint map.

Layout of a split folder (``train/`` or ``test/``)::

    depth_K_NNNNNNN.png   640 x 480 RGB PNG, depth in mm = G * 256 + B (R unused), 0 = no depth; K = kinect
                          1..3, NNNNNNN = frame number from 0000001
    joint_data.mat        joint_names (1, 36), joint_uvd and joint_xyz (3 kinects, F, 36, 3)

``joint_xyz`` is in mm with x right, **y up**, z forward (the public loaders project it with
``v = cy - fy * y / z``); this module negates y.  The 36 joints are, per finger (F1 little, F2 ring, F3 middle,
F4 index, TH thumb), six points from the tip down: ``KNU3_A`` (tip), ``KNU3_B`` (distal joint), ``KNU2_A``,
``KNU2_B`` (middle joint), ``KNU1_A``, ``KNU1_B`` (base joint), then ``PALM_1`` .. ``PALM_6`` (PALM_1 and
PALM_2 the two sides of the wrist).  The standard evaluation uses 14 of them: :data:`NYU_EVAL14`.
Camera: fx = 588.03, fy = 587.07, centre (320, 240), the values of the public NYU loaders.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .depth_io import decode_image
from .msra14 import DatasetError
from .sequence import HandSequence, apply_joint_map, check_camera, stat_frames

__all__ = ["NYU_CAMERA", "NYU_JOINT_NAMES", "NYU_JOINT_MAP", "NYU_EVAL14", "open_nyu", "read_nyu_depth",
           "write_nyu", "nyu_depth_filename"]

NYU_CAMERA = dict(fx=588.03, fy=587.07, cx=320.0, cy=240.0, width=640, height=480)
NYU_JOINT_NAMES: tuple[str, ...] = tuple(
    f"{f}_{k}" for f in ("F1", "F2", "F3", "F4", "TH")
    for k in ("KNU3_A", "KNU3_B", "KNU2_A", "KNU2_B", "KNU1_A", "KNU1_B")
) + tuple(f"PALM_{i}" for i in range(1, 7))
NYU_NUM_JOINTS = 36
NYU_EVAL14 = (0, 3, 6, 9, 12, 15, 18, 21, 24, 25, 27, 30, 31, 32)
JOINT_FILE = "joint_data.mat"

# Each of our fingers' tip/dip/pip/mcp is the finger's KNU3_A / KNU3_B / KNU2_B / KNU1_B.  The thumb follows
# the same chain: our thumb_dip (the interphalangeal joint) is TH_KNU3_B, thumb_pip TH_KNU2_B, thumb_mcp
# (the base of the thumb's chain) TH_KNU1_B.  Our wrist is the midpoint of the two wrist sides.
_FINGER_BASE = {"little": 0, "ring": 6, "middle": 12, "index": 18, "thumb": 24}
NYU_JOINT_MAP: dict[str, tuple[int, ...]] = {"wrist": (30, 31)}
for _f, _b in _FINGER_BASE.items():
    NYU_JOINT_MAP.update({f"{_f}_tip": (_b,), f"{_f}_dip": (_b + 1,), f"{_f}_pip": (_b + 3,),
                          f"{_f}_mcp": (_b + 5,)})


def nyu_depth_filename(index: int, kinect: int = 1) -> str:
    """File name of frame ``index`` (0-based) of ``kinect``, e.g. ``depth_1_0000001.png`` for index 0."""
    return f"depth_{kinect}_{index + 1:07d}.png"


def read_nyu_depth(path) -> np.ndarray:
    """One NYU depth PNG -> ``(480, 640)`` float32 mm (G * 256 + B; 0 = no depth)."""
    path = Path(path)
    img = decode_image(path)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        ch = 1 if img.ndim == 2 else img.shape[2]
        raise DatasetError(f"{path}: expected an 8-bit RGB PNG (depth = G * 256 + B), got {img.dtype} with "
                           f"{ch} channel(s)")
    # OpenCV decodes to BGR: channel 0 is blue, 1 green
    return (img[:, :, 1].astype(np.uint16) * 256 + img[:, :, 0]).astype(np.float32)


def _load_mat(path: Path) -> dict:
    import scipy.io

    if not path.is_file():
        raise DatasetError(f"{path}: joint file not found")
    try:
        return scipy.io.loadmat(path)
    except NotImplementedError as e:  # scipy reads MATLAB v4-v7.2; v7.3 is HDF5
        raise DatasetError(f"{path}: MATLAB v7.3 (HDF5) files are not supported; save it as -v7 ({e})") from None
    # scipy's reader raises whatever its step met on damaged bytes (MatReadError, ValueError, IndexError,
    # UnboundLocalError, ...): all of them mean this file is not a readable MATLAB file
    except Exception as e:
        raise DatasetError(f"{path}: could not be read as a MATLAB file ({type(e).__name__}: {e})") from None


def open_nyu(root, kinect: int = 1, joints: str = "all", camera=None) -> HandSequence:
    """Open one kinect's frames of an NYU split folder.

    Args:
        root: the folder holding ``joint_data.mat`` and the ``depth_K_*.png`` files.
        kinect: 1 (the frontal view the standard evaluation uses), 2 or 3.
        joints: ``"all"``: every joint of ours that the 36 give (all 21); ``"eval14"``: only those computed from
            the 14 standard evaluation joints (wrist, 5 tips, 4 PIPs, thumb pip and dip).
        camera: intrinsics instead of :data:`NYU_CAMERA`.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: NYU folder not found")
    if kinect not in (1, 2, 3):
        raise ValueError(f"kinect must be 1, 2 or 3, got {kinect!r}")
    if joints not in ("all", "eval14"):
        raise ValueError(f"joints must be 'all' or 'eval14', got {joints!r}")
    path = root / JOINT_FILE
    mat = _load_mat(path)
    if "joint_xyz" not in mat:
        raise DatasetError(f"{path}: has no joint_xyz (keys: {sorted(k for k in mat if not k.startswith('__'))})")
    xyz = np.asarray(mat["joint_xyz"])
    if xyz.ndim != 4 or xyz.shape[2:] != (NYU_NUM_JOINTS, 3) or xyz.shape[0] < kinect:
        raise DatasetError(f"{path}: joint_xyz must have shape (kinects, F, 36, 3) with kinect {kinect} present, "
                           f"got {xyz.shape}")
    raw = xyz[kinect - 1].astype(np.float64) * np.array([1.0, -1.0, 1.0])  # y up -> y down
    jmap = NYU_JOINT_MAP if joints == "all" else \
        {k: v for k, v in NYU_JOINT_MAP.items() if set(v) <= set(NYU_EVAL14)}
    names, gt = apply_joint_map(raw, jmap)
    paths = [root / nyu_depth_filename(i, kinect) for i in range(len(raw))]
    stat_frames(paths, f"depth image ({JOINT_FILE} lists {len(raw)} frames)")
    cam = check_camera(NYU_CAMERA if camera is None else camera, path)
    return HandSequence("nyu", root, cam, names, gt, paths, read_nyu_depth)


def write_nyu(root, depths, joints36, kinect: int = 1) -> Path:
    """Write frames as an NYU split folder (one kinect); returns the folder.

    ``depths``: iterable of ``(480, 640)`` depth in mm, integers 0..65535 after rounding (0 = no depth);
    ``joints36``: ``(F, 36, 3)`` mm in the OpenCV frame, NYU's joint order (``joint_xyz`` gets y up and
    ``joint_uvd`` the projection with :data:`NYU_CAMERA`)."""
    import cv2
    import scipy.io

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    j = np.asarray(joints36, dtype=np.float64)
    if j.ndim != 3 or j.shape[1:] != (NYU_NUM_JOINTS, 3) or not np.isfinite(j).all():
        raise DatasetError(f"{root}: joints must be finite with shape (F, 36, 3), got {j.shape}")
    n = 0
    for d in depths:
        d = np.asarray(d)
        path = root / nyu_depth_filename(n, kinect)
        if d.shape != (NYU_CAMERA["height"], NYU_CAMERA["width"]):
            raise DatasetError(f"{path}: depth must be 480 x 640, got {d.shape}")
        q = np.rint(d)
        if not np.isfinite(q).all() or q.min() < 0 or q.max() > 65535:
            raise DatasetError(f"{path}: depth must be finite, 0..65535 mm")
        q = q.astype(np.uint16)
        bgr = np.stack([(q & 255).astype(np.uint8), (q >> 8).astype(np.uint8), np.zeros_like(q, np.uint8)], -1)
        ok, buf = cv2.imencode(".png", bgr)
        buf.tofile(path)
        n += 1
    if n != len(j):
        raise DatasetError(f"{root}: got {n} depth frames but {len(j)} joint frames")
    c = NYU_CAMERA
    uvd = np.stack([c["fx"] * j[..., 0] / j[..., 2] + c["cx"], c["fy"] * j[..., 1] / j[..., 2] + c["cy"],
                    j[..., 2]], -1)
    names = np.empty((1, NYU_NUM_JOINTS), dtype=object)
    names[0, :] = NYU_JOINT_NAMES
    stack = np.zeros((kinect, len(j), NYU_NUM_JOINTS, 3))
    stack_uvd = stack.copy()
    stack[kinect - 1] = j * np.array([1.0, -1.0, 1.0])
    stack_uvd[kinect - 1] = uvd
    scipy.io.savemat(root / JOINT_FILE, {"joint_names": names, "joint_xyz": stack, "joint_uvd": stack_uvd})
    return root
