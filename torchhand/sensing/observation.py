"""From a raw depth frame to the paper's observation (Sec. 2, "Input").

Segmentation (``ObservationConfig.segmentation``): "geometric" (the default) finds the hand by shape and
size in mm and cuts the forearm at the wrist from geometry alone (``segment.py``: no wristband, body,
forearm and nearer objects in view); "gap" keeps the connected component nearest to the camera, as the
paper, whose users wear a black wristband whose depth gap cuts the forearm off.  A median filter and (in
gap mode) a morphological opening then clean the mask.  The hand pixels are back-projected to a point
cloud, 256 of them are sampled, and the silhouette's distance transform (pixels, converted to mm with
the mean hand depth) serves the depth/silhouette term of the cost.

Everything after the connected-component step works on the hand's bounding box plus a margin, so the
filters and the distance transform cost the same whatever the image size.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import kornia
import numpy as np
import torch

from . import _kernels
from .camera import Camera
from .segment import SegmentConfig, segment_hand


class DepthInputError(ValueError):
    """The frame is not a usable depth image (wrong shape, dtype or type)."""


@dataclass
class ObservationConfig:
    """Segmentation and sampling settings (paper values where it gives them).

    band_mm: depth range kept behind the nearest hand pixel before the connected-component step; a hand
        seen end-on spans ~200 mm, the wristband gap then separates the forearm.
    near_quantile_px: the nearest depth is the depth of this many-th nearest pixel, which ignores a few
        flying pixels in front of the hand.
    min_area_px: components smaller than this are noise (at 320x240 a hand covers thousands of pixels).
    median_kernel, open_kernel: median filter and morphological opening sizes (paper: "median filter and
        morphological opening", sizes not given; the opening applies in gap mode only, see observe).
    margin_px: crop margin around the hand's bounding box for the distance map; sphere centres projecting
        beyond it get the distance to the crop plus the crop edge's value.
    num_samples: points sampled per frame (paper: 256).
    segmentation: "geometric" (no wristband: ``segment.segment_hand``, settings in ``segment``) or "gap"
        (the paper's nearest connected component within ``band_mm``, for wristband data such as MSRA-2014).
        With a tracker's wrist plane (``observe(cut=...)``), "gap" drops the far side before segmenting;
        "geometric" segments first and then drops the plane's far side from the hand, unless that would
        remove more than ``max_cut_fraction`` of it (then the last pose, not the geometry, is wrong).
    backend: "opencv" (default) or "kornia" (the reference: median filter, opening and distance transform
        as torch ops; tests/test_sensing.py asserts both give the same observation).  OpenCV is the
        default because the whole frame takes 2.0 vs 11.1 ms with kornia (benchmarks/bench_cost.py):
        kornia's distance transform alone costs ~2.7 ms on a hand crop and its median filter ~1 ms,
        against the paper's 2 ms for all preprocessing.
    """

    band_mm: float = 200.0
    near_quantile_px: int = 10
    min_area_px: int = 60
    median_kernel: int = 3
    open_kernel: int = 3
    margin_px: int = 24
    num_samples: int = 256
    backend: str = "opencv"
    segmentation: str = "geometric"
    segment: SegmentConfig = field(default_factory=SegmentConfig)
    max_cut_fraction: float = 0.4


@dataclass
class Observation:
    """One preprocessed frame.

    depth: (H, W) hand depth in mm, 0 outside the hand.  mask: (H, W) bool.
    points: (P, 3) back-projected hand pixels, mm.  sampled: (S, 3) the points used by the cost.
    crop: (u0, v0, u1, v1) the hand's box plus margin (u1, v1 exclusive).
    dist_mm: (H, W) distance of every pixel to the silhouette in mm (0 inside); exact inside the box,
    beyond it the distance to the box plus the box edge's value (an upper bound; such pixels are far
    from the hand anyway).  mean_depth: mm.  empty: no hand found (reason says why).
    """

    camera: Camera
    depth: torch.Tensor
    mask: torch.Tensor
    points: torch.Tensor
    sampled: torch.Tensor
    crop: tuple[int, int, int, int]
    dist_mm: torch.Tensor
    mean_depth: float
    empty: bool = False
    reason: str = ""
    timings_ms: dict = field(default_factory=dict)

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @classmethod
    def empty_frame(cls, camera: Camera, reason: str) -> "Observation":
        z = torch.zeros(camera.height, camera.width)
        return cls(camera, z, z.bool(), torch.zeros(0, 3), torch.zeros(0, 3), (0, 0, 1, 1), z.clone(), 0.0, True, reason)

    def intrinsics(self) -> torch.Tensor:
        """(4,) fx, fy, cx, cy as a tensor (for compiled cost functions)."""
        c = self.camera
        return torch.tensor([c.fx, c.fy, c.cx, c.cy], dtype=torch.float32)


def as_depth_array(depth, camera: Camera) -> np.ndarray:
    """Validate a depth frame and return float32 (H, W) mm with every unusable value set to 0.

    Accepts numpy arrays or torch tensors of a real numeric dtype; NaN, inf, zeros and negative values
    all count as missing depth.
    """
    if isinstance(depth, torch.Tensor):
        depth = depth.detach().cpu()
        if depth.is_floating_point() and depth.dtype not in (torch.float16, torch.float32, torch.float64):
            depth = depth.float()  # bfloat16 and the float8 types have no numpy dtype
        try:
            depth = depth.numpy()
        except TypeError as e:  # a tensor dtype numpy lacks (quantized, complex32, ...)
            raise DepthInputError(f"depth must be a real numeric array (mm), got tensor dtype {depth.dtype}") from e
    if not isinstance(depth, np.ndarray):
        raise DepthInputError(f"depth must be a numpy array or torch tensor, got {type(depth).__name__}")
    if depth.dtype == bool or not (np.issubdtype(depth.dtype, np.floating) or np.issubdtype(depth.dtype, np.integer)):
        raise DepthInputError(f"depth must be a real numeric array (mm), got dtype {depth.dtype}")
    if depth.ndim == 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2:
        raise DepthInputError(f"depth must be a single (H, W) image, got shape {depth.shape}")
    if depth.shape != (camera.height, camera.width):
        raise DepthInputError(
            f"depth frame is {depth.shape[1]}x{depth.shape[0]} but the camera is {camera.width}x{camera.height}; "
            "pass the matching camera"
        )
    if depth.dtype in _COMPILED_DTYPES:  # one compiled pass (the array form below: 5 frame passes)
        return _kernels.usable_depth(depth)
    d = depth.astype(np.float32, copy=True)
    d[~((d >= 0) & (d < np.inf))] = 0.0  # NaN, inf and negative values in two passes
    return d


# the depth dtypes as_depth_array converts in one compiled pass (numba compiles one kernel per dtype)
_COMPILED_DTYPES = tuple(np.dtype(t) for t in (np.float32, np.float64, np.uint16, np.int16, np.int32, np.uint8))


def _nearest_component(d: np.ndarray, cfg: ObservationConfig) -> tuple[np.ndarray | None, str | tuple]:
    """The component (8-connected) holding the nearest pixels, as the paper: (mask, its bounding box
    (u0, v0, u1, v1) exclusive), or (None, reason).  Opening the mask before
    labelling would cut thin wristband bridges but also cuts fingers off at thin joints (measured: a
    whole ring finger lost in 6 of 30 open-hand sphere renders), so the tracker instead cuts the forearm
    with a plane across the wrist of its last pose (``observe(cut=...)``)."""
    vals = _kernels.positive_values(d)
    n_valid = vals.size
    if n_valid < cfg.min_area_px:
        return None, "no depth in the frame" if n_valid == 0 else f"only {n_valid} pixels have depth"
    k = min(cfg.near_quantile_px, vals.size - 1)
    near = float(np.partition(vals, k)[k])
    # the band and its bounding box in one compiled pass; only the box is labelled (components cannot
    # leave it): ~2x less work on a typical frame.  The bound in float32, as numpy compared with it
    band, r0, r1, c0, c1 = _kernels.depth_band(d, np.float32(near + cfg.band_mm))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(band[r0:r1, c0:c1], connectivity=8)
    # the hand is the component holding the nearest pixels, among those big enough to be a hand
    nearest = _kernels.label_minima(labels, d[r0:r1, c0:c1], n)
    best, best_depth = -1, np.inf
    for i in range(1, n):
        if stats[i, cv2.CC_STAT_AREA] < cfg.min_area_px:
            continue
        dmin = float(nearest[i])
        if dmin < best_depth:
            best, best_depth = i, dmin
    if best < 0:
        return None, "no connected region large enough to be a hand"
    comp = np.zeros(d.shape, bool)
    comp[r0:r1, c0:c1] = labels == best
    x, y, w, h = (int(stats[best, c]) for c in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
    return comp, (int(c0) + x, int(r0) + y, int(c0) + x + w, int(r0) + y + h)


def _geometric_component(d: np.ndarray, camera: Camera, cfg: ObservationConfig, cut):
    """(mask (H, W) bool, box (u0, v0, u1, v1)) of ``segment_hand``, refined by the tracker's wrist plane
    ``cut`` when it keeps most of the hand; (None, reason) when there is no hand."""
    region = segment_hand(d, camera, cfg.segment)
    if isinstance(region, str):
        return None, region
    comp = region.mask
    if cut is not None:
        refined = comp & (_apply_cut(np.where(comp, d, 0).astype(np.float32), camera, *cut) > 0)
        n0 = int(comp.sum())
        if refined.sum() >= (1.0 - cfg.max_cut_fraction) * n0 and refined.sum() >= cfg.min_area_px:
            comp = refined
    vs, us = np.nonzero(comp)
    if len(vs) < cfg.min_area_px:
        return None, f"only {len(vs)} hand pixels"
    return comp, (int(us.min()), int(vs.min()), int(us.max()) + 1, int(vs.max()) + 1)


def _clean(depth: torch.Tensor, mask: torch.Tensor, cfg: ObservationConfig):
    """Median-filter the depth and open the mask, on the crop. depth, mask: (h, w)."""
    if cfg.backend == "opencv":
        d = depth.numpy()
        if cfg.median_kernel > 1:
            d = cv2.medianBlur(d, cfg.median_kernel) if cfg.median_kernel <= 5 else d
        m = mask.numpy().astype(np.uint8)
        if cfg.open_kernel > 1:
            m = cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((cfg.open_kernel,) * 2, np.uint8))
        return torch.from_numpy(np.ascontiguousarray(d)), torch.from_numpy(m.astype(bool))
    d = depth[None, None]
    if cfg.median_kernel > 1:
        d = kornia.filters.median_blur(d, cfg.median_kernel)
    m = mask[None, None].float()
    if cfg.open_kernel > 1:
        m = kornia.morphology.opening(m, torch.ones(cfg.open_kernel, cfg.open_kernel))
    return d[0, 0], m[0, 0] > 0.5


def _distance_px(mask: torch.Tensor, cfg: ObservationConfig) -> torch.Tensor:
    """Euclidean distance (px) of every pixel to the nearest mask pixel. mask: (h, w) bool."""
    if cfg.backend == "opencv":
        # the exact transform, compiled (_kernels.distance_to_mask): bitwise OpenCV's DIST_MASK_PRECISE
        # of ~mask with its squared distances snapped to integers (which also made OpenCV's
        # multi-threaded result deterministic).  Alone, in a loop over one crop, it is slower (426 vs
        # 264 us on 162 x 171); inside observe, with the full-frame pass below, the frame is faster
        # (1.13 vs 1.19 ms, two alternating runs over the clip): OpenCV's two threads wake for each call
        return torch.from_numpy(_kernels.distance_to_mask(mask.numpy()))
    return kornia.contrib.distance_transform(mask[None, None].float())[0, 0]


def _apply_cut(d: np.ndarray, camera: Camera, normal, point) -> np.ndarray:
    """Zero the pixels whose back-projected point lies on the normal's side of the plane.

    The point of pixel (u, v) is z * r(u, v) with r = ((u - cx) / fx, (v - cy) / fy, 1), so the test
    (z r - p0) . n > 0 is z * (a_u + b_v + n_z) > p0 . n with a_u, b_v per column and row: one pass
    over the image instead of gathering and back-projecting every valid pixel (0.7 -> 0.1 ms), in place
    (``d`` is observe's own copy) and compiled: numpy's three float64 temporaries of the frame cost more
    (226 -> 28 us).  Missing pixels are 0 either way."""
    n = np.asarray(normal, dtype=np.float32).astype(np.float64)
    p0 = np.asarray(point, dtype=np.float32).astype(np.float64)
    h, w = d.shape
    a = (np.arange(w) - camera.cx) / camera.fx * n[0]
    b = (np.arange(h) - camera.cy) / camera.fy * n[1] + n[2]
    return _kernels.apply_cut(d, a, b, float(p0 @ n))


def _full_frame_distance(dist_crop: torch.Tensor, box, camera: Camera, mm_per_px: float) -> torch.Tensor:
    """Extend a crop's distance map (px) to the whole image, in mm: outside the box, the distance to the
    nearest box pixel plus that pixel's value.  Keeps every cost lookup on one fixed-size map.

    One compiled pass (``_kernels.full_frame_distance``, the float32 operations of the array form it
    replaced: edge value + sqrt(dv^2 + du^2), times mm per pixel): the array form made five whole-frame
    passes, and torch's two-thread versions of them stall for a scheduler quantum when the other core
    is busy (the optimizer's, in pipelined tracking)."""
    u0, v0, u1, v1 = box
    crop = np.ascontiguousarray(dist_crop.numpy(), dtype=np.float32)
    return torch.from_numpy(_kernels.full_frame_distance(crop, u0, v0, u1, v1, camera.height, camera.width,
                                                         float(mm_per_px)))


def observe(depth, camera: Camera | None = None, config: ObservationConfig | None = None,
            generator: torch.Generator | None = None, cut: tuple | None = None) -> Observation:
    """Build the observation of one depth frame.

    depth: (H, W) mm (numpy or torch, any real dtype).  cut: optional (normal (3,), point (3,)) in the
    camera frame; pixels whose 3-D point lies on the normal's side of the plane are dropped before
    segmentation.  The tracker passes the plane across the wrist of its last pose, which separates the
    forearm where the wristband gap alone is too thin to see.  Returns an Observation; a frame without a hand
    returns ``Observation.empty_frame`` (``obs.empty`` is True) instead of raising.  Raises
    DepthInputError for input that is not a depth image at all.
    """
    import time

    camera = camera or Camera.msra()
    cfg = config or ObservationConfig()
    t0 = time.perf_counter()
    d = as_depth_array(depth, camera)
    if cfg.segmentation == "gap":
        if cut is not None:
            d = _apply_cut(d, camera, *cut)
        comp, box = _nearest_component(d, cfg)
        if comp is None:
            return Observation.empty_frame(camera, box)
    elif cfg.segmentation == "geometric":
        comp, box = _geometric_component(d, camera, cfg, cut)
        if comp is None:
            return Observation.empty_frame(camera, box)
    else:
        raise ValueError(f"ObservationConfig.segmentation must be 'geometric' or 'gap', got {cfg.segmentation!r}")
    m = cfg.margin_px
    u0, v0 = max(box[0] - m, 0), max(box[1] - m, 0)
    u1, v1 = min(box[2] + m, camera.width), min(box[3] + m, camera.height)
    crop_d = torch.from_numpy(np.ascontiguousarray(d[v0:v1, u0:u1] * comp[v0:v1, u0:u1]))
    crop_m = torch.from_numpy(np.ascontiguousarray(comp[v0:v1, u0:u1]))
    # the geometric mask is already clean (isolated pixels and thin bridges fail its depth-step and
    # depth-range tests); an opening on it only erodes the hand's rim (1 % of its pixels on the
    # camera-like scenes, precision unchanged), so only the gap mode's mask is opened, as in the paper
    crop_d, crop_m = _clean(crop_d, crop_m, cfg if cfg.segmentation == "gap" else replace(cfg, open_kernel=1))
    # the hand's pixels and their points in one compiled pass (bitwise the torch ops it replaced:
    # mask & depth > 0, nonzero, gather, Camera.backproject; ~0.15 ms of small torch calls)
    crop_m, crop_d, points, z = _kernels.hand_pixels(
        np.ascontiguousarray(crop_d.numpy()), np.ascontiguousarray(crop_m.numpy()), u0, v0,
        camera.cx, camera.cy, camera.fx, camera.fy)
    n_hand = len(z)
    if n_hand < cfg.min_area_px:
        return Observation.empty_frame(camera, f"hand region vanished after filtering ({n_hand} px)")
    t1 = time.perf_counter()
    crop_m, points = torch.from_numpy(crop_m), torch.from_numpy(points)
    mean_depth = float(torch.from_numpy(z).mean())  # torch's reduction, as before
    if generator is None:
        generator = torch.Generator().manual_seed(0)
    if points.shape[0] >= cfg.num_samples:
        idx = torch.randperm(points.shape[0], generator=generator)[: cfg.num_samples]
    else:  # small hand: sample with replacement so that the cost always sees num_samples points
        idx = torch.randint(points.shape[0], (cfg.num_samples,), generator=generator)
    sampled = points[idx]
    dist_mm = _full_frame_distance(_distance_px(crop_m, cfg), (u0, v0, u1, v1), camera, mean_depth / camera.fx)
    t2 = time.perf_counter()
    full = np.zeros((camera.height, camera.width), np.float32)
    full[v0:v1, u0:u1] = crop_d
    full_d = torch.from_numpy(full)
    return Observation(camera, full_d, torch.from_numpy(full > 0), points, sampled, (u0, v0, u1, v1), dist_mm,
                       mean_depth, timings_ms={"segment": (t1 - t0) * 1e3, "points_and_distance": (t2 - t1) * 1e3})
