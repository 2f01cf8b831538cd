"""Finger detection on the hand's depth map (Qian et al. 2014, Sec. 4), with OpenCV, numpy and scipy.

Two detectors run on the hand region at a working resolution picked from the hand's size in pixels
(``block_size``): the depth is block-averaged so that the reference finger is ~5 pixels wide, as at the
paper's 160x120 (its camera at half resolution, f = 120.7 px, sees a 14.6 mm finger at 350 mm as 5.0
px).  320x240 frames of a hand at 300-450 mm are halved, as in the paper; a 640x480 SR305 frame is
divided by 4 at 350 mm and by 2 at 650 mm.  The thresholds still counted in pixels (the 5x5 local-minimum
window of the Z detector, the 3x3 guard round XY segments, the half-filled-block rule) then cover the
same millimetres at every distance and camera:

* XY fingers (roughly parallel to the image plane).  The first extremal point is the maximum of the
  mask's distance transform (the palm centre: the pixel deepest inside the silhouette, which unlike the
  centroid cannot fall between spread fingers).  A geodesic distance map over the mask is grown from it;
  the farthest pixel becomes the next extremal point and the map is updated incrementally
  (``min(G, geodesic from the new point)``).  From every extremal point a segment grows over its own
  geodesic map while its cross-section stays finger-wide; the segment is a finger if its length, width
  and aspect ratio (mm, through the camera and the pixel depths) are close to the model's index finger.
  Six rounds: the wrist and up to five fingers.
* Z fingers (pointing at the camera).  Depth local minima are tip candidates; a flood fill from each one
  (cv2.floodFill, fixed range) keeps the pixels less than a phalanx deeper than the tip; the candidate is
  a finger if a small circle at the tip is mostly filled and, in the ring between that circle and one
  three times larger, the densest 60-degree sector holds most of the ring's filled pixels (the finger's
  body leaves the tip in one direction, a bump on the palm spreads all round; integral histogram over
  angle).  A Z fill that grows into an XY segment is dropped.

Geodesic distances are exact shortest paths on the 8-connected pixel graph of the mask
(Dijkstra, ~0.1 ms for the ~1200 hand pixels at 160x120; ``_geodesic``), with edge lengths in mm
at the pixels' depth.  ``FingerConfig.geodesic = "surface"`` uses 3-D edge lengths and cuts edges at
depth jumps instead (measured trade-off in FingerConfig).

Everything works on the hand's crop (``Observation.crop``), so the cost does not grow with the image.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import cv2
import numpy as np
import torch

from ..model.layout import FINGERS
from ..sensing.camera import Camera
from ._geodesic_kernel import block_depth as _block_depth
from ._geodesic_kernel import claim as _claim
from ._geodesic_kernel import dijkstra as _dijkstra
from ._geodesic_kernel import first_wide as _first_wide
from ._geodesic_kernel import mask_graph as _mask_graph
from ._geodesic_kernel import near_axis as _near_axis
from ._geodesic_kernel import segment_extent as _segment_extent
from ._geodesic_kernel import segment_pixels as _segment_pixels
from ._geodesic_kernel import separated as _separated
from ._geodesic_kernel import split_hand as _split_hand

# Index finger of ``HandModel(scale=1.0)``: MCP->tip length at theta = 0 and twice the mean radius of its
# six spheres (spheres refitted to the LibHand mesh).  ``FingerConfig.from_model`` measures them on any
# model and scale; a test keeps these defaults within 10% of the shipped model.
_INDEX_LENGTH_MM = 68.0
_INDEX_WIDTH_MM = 14.6


@dataclass
class FingerConfig:
    """Finger detection thresholds.  Lengths and widths are relative to the reference finger (the model's
    index finger: L = ``finger_length_mm``, W = ``finger_width_mm``), so one setting serves every hand
    scale.  "Measured" below means on sphere-model renders (``render_spheres`` + ``observe``, 320x240,
    300-450 mm): open hands, random poses (``sample_poses``), fists with a pointing index, two fingers
    curled; the numbers are in tests/test_detect.py and the module's issue note.

    Reference, resolution, metric:
        finger_length_mm, finger_width_mm: the model's index finger (MCP->tip, 2 x mean sphere radius).
        finger_px: the working resolution: the integer block size k closest to making the reference
            finger this many pixels wide at the hand's mean depth, k = round(W f / (z finger_px)), k >= 1
            (``block_size``).  5.0 is the paper's 160x120 at 350 mm, and keeps k = 2 (the paper's halving)
            for 320x240 frames of a hand at 300-450 mm, where every threshold here was measured; rounding
            leaves the finger 1 +- 0.5 / k times this width (k >= 2).  A low-resolution pixel holds depth if at
            least half of its block does (keeps the silhouette where it was).
        downsample: a fixed block size instead (None: from ``finger_px``).
        geodesic: "mask" (the paper: shortest paths over the binary mask, edges in mm at the pixels'
            depth) or "surface" (3-D edge lengths, edges cut at depth jumps > ``depth_jump_mm``).
            "surface" separates a thumb lying over the palm (open hands: thumb recall 0.97 against
            0.90), but it also cuts curled fingers off the palm and takes them for fingers (fist with a
            pointing index: 44 wrong detections in 20 frames against 0; random poses: precision 0.79
            against 0.94), and it finds the pointing finger as an XY finger.  "mask" is the default.
        depth_jump_mm: "surface" only.  A surface tilted by 75 degrees changes by ~11 mm per 160x120
            pixel at 350 mm; a finger in front of the palm stands >= 15 mm proud of it.

    XY fingers:
        xy_rounds: extremal points after the palm centre (paper: 6 = wrist + 5 fingers).  The rounds
            also stop once 5 fingers are accepted.
        min_protrusion: stop once the farthest pixel is geodesically closer than this x L to the
            structure found so far: nothing finger-long is left.
        band: the cross-section width at geodesic distance r is the area between r - band L and r,
            divided by band L.  0.12 (9 mm) spans ~3 pixels at 160x120: enough to average out the
            8-neighbour metric's octagonal fronts, short enough to react within a phalanx.
        stop_width: growth stops where that width exceeds this x W: the front reached the palm or a
            neighbouring finger (two fingers side by side are 2 W).  The thumb's fleshy base stops it too
            (the thumb's segment is then its two distal phalanges, ~0.35 L).
        max_grow: growth stops at this x L at the latest; a segment still thin there is rejected.
        length_range, width_range, min_aspect: acceptance of a segment (length = its 3-D extent along its
            axis, width = area / geodesic length past the tip cap).  Measured on 460 segments: correct
            fingers have length 0.45-1.05 L and width 0.84-1.13 W (5th-95th percentile), aspect
            (length / width) >= 2.1 except thumbs (down to 1.35); wrong ones (knuckles of curled fingers,
            webs, the wrist) are wider (median 1.44 W) and stubbier (median aspect 1.4).  (0.3, 1.6) L,
            (0.5, 1.25) W and aspect >= 1.6 keep open-hand precision at 1.0 and thumb recall at 0.93
            while removing 2/3 of the wrong ones on random poses.
        min_confidence: and the confidence (geometric mean of the length and width scores, 1 at the
            reference falling to 0 at the range ends, and aspect / reference aspect) must reach this.
            Measured: correct XY fingers 0.46-0.95 (5th-90th percentile), wrong ones median 0.33; 0.4
            drops 10 of 463 correct and 18 of 25 wrong detections.
        tip_window_mm: the tip is the mean of the segment points within this geodesic distance of the
            extremal pixel (one pixel alone is noisy; 6 mm stays on the fingertip's cap).
        tip_along, tip_back: that mean lies on the visible surface, short of and in front of the tip
            joint (the end of the finger's axis).  The tip is moved by r (a0 + a1 s) along the finger and
            r (b0 + b1 min(s, 0)) away from the camera (perpendicular to the finger), with r = W / 2 and
            s = cos(finger direction, viewing ray) (s > 0: pointing away from the camera).  Least-squares
            fit on 146 fingers (hand tilted by up to 0.6 rad, 320 and 420 mm): mean tip error 8.3 mm ->
            2.3 mm.  Fitted to the sphere model's rounded tips; refit if the tips change shape.
        max_overlap: a segment sharing more than this fraction of its pixels with accepted fingers is a
            finger reached a second time (from its base end); a smaller overlap is a neighbour's leak
            and is just left to the finger that has it.
        axis_trim: segment pixels farther than this x W from the segment's principal axis are dropped:
            where two fingers touch, the growth front leaks into the neighbour before the cross-section
            doubles (a finger's own pixels lie within 0.5 W of its axis).

    Z fingers:
        z_attempts: local minima tried per frame, nearest first (paper: ~5).
        z_min_separation: candidates closer than this x W (3-D) to a tried one are skipped; the sphere
            fronts of one finger make several minima.
        z_depth_range_mm: the fill keeps pixels at most this much deeper than the tip ("until depth
            exceeds the phalanx top"): about a distal + half a middle phalanx, shallower than the
            ~50 mm between a pointing fingertip and the palm behind it.
        z_circle: radius of the tip circle, x W / 2 (in pixels at the tip's depth).  Measured 0.7-1.2:
            smaller circles let the tip's own rim into the ring (16 -> 1 of 20 pointing fingers found at
            0.7), larger ones are no longer filled by the thinner fingertip.
        z_circle_fill: fraction of the circle that must be filled: the tip is a solid blob.  The
            fingertip is thinner than W (distal spheres ~0.7 W / 2), so 0.6.
        z_sector_frac: the densest 60-degree sector of the ring must hold more than this fraction of the
            ring's filled pixels.  The paper says 90%; at 160x120 the finger's own width subtends more
            than 60 degrees near the inner circle: pointing fingers measure 0.75-0.92, bumps on the palm
            0.25-0.45, hence 0.7.
        z_ring_min: a ring holding fewer filled pixels than this x the circle's pixels shows no finger body
            (the finger points straight at the camera and hides it); the sector test is then skipped.
            An end-on or slightly tilted finger leaves a halo of its thicker proximal phalanges (0-0.7 of
            the circle's pixels), the palm round a bump fills the ring (> 3).
        z_max_area: the fill may cover at most this x L W; more is a palm-sized surface.
    """

    finger_length_mm: float = _INDEX_LENGTH_MM
    finger_width_mm: float = _INDEX_WIDTH_MM
    finger_px: float = 5.0
    downsample: int | None = None
    geodesic: str = "mask"
    depth_jump_mm: float = 15.0
    xy_rounds: int = 6
    min_protrusion: float = 0.3
    band: float = 0.12
    stop_width: float = 1.7
    max_grow: float = 1.7
    length_range: tuple[float, float] = (0.3, 1.6)
    width_range: tuple[float, float] = (0.5, 1.25)
    min_aspect: float = 1.6
    min_confidence: float = 0.4
    tip_window_mm: float = 6.0
    tip_along: tuple[float, float] = (0.58, 0.74)
    tip_back: tuple[float, float] = (0.53, 0.11)
    max_overlap: float = 0.5
    axis_trim: float = 0.8
    z_attempts: int = 5
    z_min_separation: float = 1.0
    z_depth_range_mm: float = 30.0
    z_circle: float = 1.0
    z_circle_fill: float = 0.6
    z_sector_frac: float = 0.7
    z_ring_min: float = 0.8
    z_max_area: float = 1.0

    @classmethod
    def from_model(cls, model, **overrides) -> "FingerConfig":
        """The defaults with the reference finger measured on ``model`` (a HandModel at its scale)."""
        length, width = reference_finger(model)
        return cls(finger_length_mm=length, finger_width_mm=width, **overrides)


def reference_finger(model, finger: str = "index") -> tuple[float, float]:
    """(length, width) mm of one finger of ``model`` at theta = 0: MCP->tip distance, 2 x mean radius."""
    i = FINGERS.index(finger)
    theta = torch.zeros(1, 26, dtype=model.limits.dtype)
    joints = model.joints(theta)[0]
    length = float((joints[4 * i + 4] - joints[4 * i + 1]).norm())
    names = [k for k, n in enumerate(model.sphere_names) if n.startswith(finger + "_")]
    width = 2.0 * float(model.radii[names].mean())
    return length, width


def block_size(obs, config: "FingerConfig | None" = None) -> int:
    """The block size k (>= 1) of finger detection's working resolution on ``obs`` (an Observation):
    ``config.downsample`` if set, else the k that makes the reference finger ``finger_px`` pixels wide at
    the hand's mean depth (see FingerConfig)."""
    cfg = config or FingerConfig()
    if cfg.downsample is not None:
        k = int(cfg.downsample)
        if k < 1:
            raise ValueError(f"downsample must be a block size >= 1, got {cfg.downsample}")
        return k
    if not cfg.finger_px > 0:
        raise ValueError(f"finger_px must be positive, got {cfg.finger_px}")
    z = float(obs.mean_depth)
    if not (z > 0 and math.isfinite(z)):
        raise ValueError(f"the observation's mean depth must be positive, got {z}")
    f = math.sqrt(obs.camera.fx * obs.camera.fy)
    return max(1, int(round(cfg.finger_width_mm * f / (z * cfg.finger_px))))


@dataclass
class Finger:
    """One detected finger.

    tip: (3,) mm, camera frame.  direction: (3,) unit, from the finger's base towards its tip.
    pixels: (K, 2) int (u, v) full-resolution pixels of the segment.  length_mm, width_mm: measured size.
    confidence: [0, 1], how finger-like the measurements are.  kind: 'xy' (silhouette finger) or 'z'
    (pointing at the camera).
    """

    tip: np.ndarray
    direction: np.ndarray
    pixels: np.ndarray
    length_mm: float
    width_mm: float
    confidence: float
    kind: str


@dataclass
class FingerDetection:
    """Output of ``detect_fingers``: the fingers (the object behaves as ``list[Finger]``) and what is left
    of the hand without them.

    palm_mask: (H, W) bool full-resolution hand mask minus the finger segments.  palm_points: (M, 3) mm,
    its back-projected pixels (what the palm orientation is fitted to).  extremal: (E, 2) int (u, v)
    full-resolution pixels of the palm centre and the XY extremal points, in order.
    timings_ms: per-stage wall time.
    """

    fingers: list[Finger]
    palm_mask: np.ndarray
    palm_points: np.ndarray
    extremal: np.ndarray
    timings_ms: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.fingers)

    def __iter__(self):
        return iter(self.fingers)

    def __getitem__(self, i):
        return self.fingers[i]


# --- low-resolution view of the hand -------------------------------------------------------------------
@dataclass
class _Grid:
    """The hand crop at low resolution. depth (h, w) mm (0 outside), mask (h, w) bool, points (h, w, 3),
    origin (ou, ov) of the crop in low-resolution image pixels, k the block size, full-resolution crop
    origin (fu, fv)."""

    depth: np.ndarray
    mask: np.ndarray
    points: np.ndarray
    camera: Camera
    origin: tuple[int, int]
    k: int
    full_origin: tuple[int, int]
    full_mask: np.ndarray  # (h*k, w*k) full-resolution mask of the same crop


def _downsample(depth: np.ndarray, camera: Camera, crop, k: int) -> _Grid:
    """Block-average the hand's depth over k x k blocks of the crop (aligned to multiples of k)."""
    u0, v0, u1, v1 = crop
    # a "hand" a few mm from the camera (garbage depth, or metres passed as mm) asks for blocks larger than
    # its crop, and a 0 x 0 grid would stop cv2.resize: one block over the whole crop then
    k = max(1, min(k, u1 - u0, v1 - v0))
    u0, v0 = u0 - u0 % k, v0 - v0 % k
    u1 = min(u1 + (-u1) % k, camera.width - camera.width % k)
    v1 = min(v1 + (-v1) % k, camera.height - camera.height % k)
    d = np.ascontiguousarray(depth[v0:v1, u0:u1], dtype=np.float32)
    h, w = d.shape[0] // k, d.shape[1] // k
    full_mask = d > 0
    # INTER_AREA with an integer factor is the exact block mean
    total = cv2.resize(d, (w, h), interpolation=cv2.INTER_AREA)
    frac = cv2.resize(full_mask.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    cam = camera.scaled(1.0 / k)
    ou, ov = u0 // k, v0 // k
    f32 = np.float32
    mask, z, pts = _block_depth(total, frac, f32(ou - cam.cx), f32(ov - cam.cy), f32(cam.fx), f32(cam.fy))
    return _Grid(z, mask, pts, cam, (ou, ov), k, (u0, v0), full_mask)


_NO_PIXELS = np.zeros((0, 2), np.int64)  # a finger's pixels until the palm split fills them in
_NO_PIXELS.flags.writeable = False
_STEPS = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)])  # (dv, du)


class _CSR(NamedTuple):
    """A directed graph in compressed sparse rows: node i's edges go to indices[indptr[i]:indptr[i+1]]
    with lengths data[...] (as ``scipy.sparse.csr_matrix((data, indices, indptr))`` would hold them)."""

    indptr: np.ndarray  # (n + 1,) int32
    indices: np.ndarray  # (E,) int32
    data: np.ndarray  # (E,) float64


def _graph(grid: _Grid, surface: bool, jump_mm: float, compiled: bool = True):
    """8-connected pixel graph of the mask, edge lengths in mm (3-D if ``surface``, else in the image
    plane).  Returns (CSR arrays (``_CSR``: n nodes), node index (h, w) with -1 off the mask, flat pixel
    ids (n,)).

    Built row by row as CSR directly (every node lists its 8 neighbours in a fixed order): int32
    indices, float64 lengths, as the compiled Dijkstra reads them.  No scipy matrix: its constructor's
    checks cost ~50 us per frame and nothing here needs one.  ``compiled``: the mask metric's graph from
    ``_geodesic_kernel.mask_graph`` (bitwise this function's array form, which a test holds it to; 250
    -> 64 us); the surface metric is always the array form.
    """
    m = grid.mask
    h, w = m.shape
    step = np.hypot(_STEPS[:, 0], _STEPS[:, 1]) / (2.0 * grid.camera.fx)  # mm per unit depth, mask metric
    if compiled and not surface:
        indptr, indices, data, ids, flat = _mask_graph(m, np.ascontiguousarray(grid.depth), _STEPS, step)
        return _CSR(indptr, indices, data), ids, flat
    ids = np.full((h + 2, w + 2), -1, dtype=np.int32)
    flat = np.flatnonzero(m)
    n = flat.size
    # flat indices into the padded grid: one take per neighbour array instead of 2-D fancy indexing
    fp = flat + (flat // w) * 2 + (w + 3)  # (v + 1) (w + 2) + (u + 1)
    ids.flat[fp] = np.arange(n, dtype=np.int32)
    nbr = fp[:, None] + (_STEPS[:, 0] * (w + 2) + _STEPS[:, 1])  # (n, 8)
    nb = ids.ravel().take(nbr)
    ok = nb >= 0
    zp = np.pad(grid.depth, 1).ravel()
    z = zp.take(fp)[:, None]
    zn = zp.take(nbr)
    if surface:
        ok &= np.abs(zn - z) <= jump_mm
        pp = np.pad(grid.points, ((1, 1), (1, 1), (0, 0))).reshape(-1, 3)
        wt = np.linalg.norm(pp[nbr] - pp[fp][:, None], axis=-1)
    else:  # the pixel step in mm at the pair's depth (the paper's mask geodesic)
        wt = step * (z + zn)
    data = wt[ok].astype(np.float64) + 1e-3  # no zero-length edges (scipy's csgraph, used first, dropped them)
    indptr = np.zeros(n + 1, dtype=np.int32)
    np.cumsum(ok.sum(1), out=indptr[1:])
    return _CSR(indptr, np.ascontiguousarray(nb[ok]), data), ids[1:-1, 1:-1], flat


def _geodesic(g: _CSR, src: int, limit: float = np.inf) -> np.ndarray:
    """(n,) geodesic distance (mm) from node ``src``; inf beyond ``limit`` or off its component.

    scipy's ``dijkstra`` results, bitwise, from a compiled search (``_geodesic_kernel``): scipy's call
    costs ~22 us before any work, and most of the detector's searches are short (limit 50 mm: 28 vs 7 us).
    """
    return _dijkstra(g.indptr, g.indices, g.data, int(src), float(limit))


def _mean0(a: np.ndarray) -> np.ndarray:
    """``a.mean(0)`` of a float32 (K, 3) array, bitwise (numpy sums in float32 and divides by the count in
    float64), without ``mean``'s ~2 us of Python per call (a dozen calls per frame)."""
    return (np.add.reduce(a, 0).astype(np.float64) / a.shape[0]).astype(a.dtype)


try:  # numpy's own eigh kernel: ``np.linalg.eigh`` is this gufunc (float64) behind ~4 us of checks
    from numpy.linalg._umath_linalg import eigh_lo as _eigh_lo
except ImportError:  # pragma: no cover - a numpy without the private module
    _eigh_lo = None


def _pca_direction(q: np.ndarray, towards: np.ndarray) -> np.ndarray:
    """Principal axis of centred points q (K, 3) float32, signed to point along ``towards`` (3,)."""
    C = q.T @ q
    if _eigh_lo is not None and C.dtype == np.float32:
        # a column view of the float32 matrix, as ``eigh`` returns it: BLAS rounds the products below
        # differently for a strided vector than for a contiguous one (tried: one tip moved by an ulp)
        d = _eigh_lo(C, signature="d->dd")[1].astype(np.float32)[:, -1]
    else:
        d = np.linalg.eigh(C)[1][:, -1]
    return d if d @ towards >= 0 else -d


def _score(x: float, lo: float, hi: float) -> float:
    """1 at the reference (x = 1), falling log-linearly to 0 at the acceptance bound on x's side."""
    bound = hi if x >= 1 else lo
    if bound == 1 or x <= 0:
        return 1.0 if x > 0 else 0.0
    return min(max(1.0 - abs(math.log(x)) / abs(math.log(bound)), 0.0), 1.0)


def _tip_joint(surface_tip: np.ndarray, direction: np.ndarray, cfg: FingerConfig) -> np.ndarray:
    """Move the visible fingertip (3,) to the tip joint (end of the finger's axis); see FingerConfig."""
    r = 0.5 * cfg.finger_width_mm
    v = surface_tip / max(np.linalg.norm(surface_tip), 1e-9)
    s = float(v @ direction)
    back = v - s * direction
    nb = np.linalg.norm(back)
    back = back / nb if nb > 1e-6 else np.zeros(3)
    along = r * (cfg.tip_along[0] + cfg.tip_along[1] * s)
    away = max(r * (cfg.tip_back[0] + cfg.tip_back[1] * min(s, 0.0)), 0.0)
    return surface_tip + along * direction + away * back


# --- XY fingers -------------------------------------------------------------------------------------------
def _growth_reach(cfg: FingerConfig) -> float:
    """The farthest geodesic distance (mm) ``_grow_segment`` reads."""
    return (cfg.max_grow + cfg.band) * cfg.finger_length_mm + 1.0


def _grow_segment(gk: np.ndarray, area: np.ndarray, cfg: FingerConfig, known: float = np.inf):
    """Grow a segment from a tip over its geodesic map gk (n,) mm; area (n,) mm^2 per pixel.

    Returns (cut, stopped): the segment is gk < cut (mm); stopped is False if it stayed thin up to the
    growth limit (then it is no finger).  ``known``: gk is exact below this distance and inf beyond (a
    Dijkstra run with that limit); returns None when the answer depends on distances beyond it.
    """
    L, W = cfg.finger_length_mm, cfg.finger_width_mm
    step = 1.0  # mm per bin
    band = max(cfg.band * L, 2 * step)
    nb = int(math.ceil((cfg.max_grow * L + band) / step)) + 1
    nband = int(round(band / step))
    # the first window [r - band, r] wider than stop_width (compiled: _geodesic_kernel.first_wide); it
    # counts the pixels with gk < r step: exact while r step <= known
    r = _first_wide(gk, area, step, nb, nband, cfg.stop_width * W)
    end = r * step if r >= 0 else nb * step
    if end > known:
        return None
    if r < 0:
        return cfg.max_grow * L, False
    # the window [r - band, r] first turns too wide shortly after its front end passes the base
    return float(end - 0.3 * band), True


def _detect_xy(grid: _Grid, cfg: FingerConfig, g, ids, flat):
    """XY fingers. Returns (fingers as (Finger, low-res segment) pairs, extremal low-res pixels (E, 2))."""
    L, W = cfg.finger_length_mm, cfg.finger_width_mm
    surface = cfg.geodesic == "surface"
    h, w = grid.mask.shape
    pts = grid.points.reshape(-1, 3)[flat]  # (n, 3)
    z = pts[:, 2]
    area = (z / grid.camera.fx) * (z / grid.camera.fy)  # mm^2 seen by each pixel
    # palm centre: deepest pixel inside the silhouette (padding keeps crop borders from counting as edges)
    m8 = np.zeros((h + 2, w + 2), np.uint8)
    m8[1:-1, 1:-1] = grid.mask
    dt = cv2.distanceTransform(m8, cv2.DIST_L2, 3)[1:-1, 1:-1]
    c = int(ids.flat[int(np.argmax(dt))])
    G = _geodesic(g, c)
    G[~np.isfinite(G)] = -1.0  # off the centre's component (cut off by depth jumps): never a tip
    extremal = [c]
    taken = np.zeros(flat.size, dtype=bool)  # nodes of accepted fingers
    out = []
    trim2 = np.float32((cfg.axis_trim * W) ** 2)  # numpy compared the float32 values with it in float32
    for _ in range(cfg.xy_rounds):
        p = int(np.argmax(G))
        if G[p] < cfg.min_protrusion * L or len(out) == 5:
            break
        extremal.append(p)
        # beyond max(G) = G[p] a new source cannot lower G, so the map is searched that far first (40%
        # of a full search on a typical hand); the growth reads up to _growth_reach, and the search is
        # extended only when the segment has not stopped within G[p]
        known = float(G[p]) + 1.0
        gk = _geodesic(g, p, limit=known)
        np.minimum(G, gk, out=G)
        if taken[p]:
            continue
        grown = _grow_segment(gk, area, cfg, known)
        if grown is None:
            gk = _geodesic(g, p, limit=max(known, _growth_reach(cfg)))
            grown = _grow_segment(gk, area, cfg)
        cut, stopped = grown
        if not stopped:
            continue
        # the segment gk < cut; pixels an earlier finger claimed stay with it (its front may have leaked
        # into this finger)
        dropped, idx, tip_px = _segment_pixels(gk, cut, taken, cfg.max_overlap, cfg.tip_window_mm)
        if dropped:
            continue
        sp = pts[idx]
        mu = _mean0(sp)
        off = sp - mu
        direction = _pca_direction(off, pts[p] - mu)
        # a front that leaked sideways into a touching neighbour leaves a blob off the finger's axis
        keep, every = _near_axis(off, off @ direction, trim2)
        if not every:
            idx, sp = idx[keep], sp[keep]
            if idx.size < 4:
                continue
            mu = _mean0(sp)
            direction = _pca_direction(sp - mu, pts[p] - mu)
        # the rounded tip (below cap) is narrower than the finger
        length, cap, wide = _segment_extent(gk, idx, area, 0.5 * W)
        width = float(wide.sum()) / max(length - cap, 1e-6)
        # areas are projected, so under the surface metric a finger tilted out of the image plane by t
        # looks cos(t) narrower; under the mask metric it looks cos(t) shorter, and its 3-D extent
        # along the axis is the length (dividing by cos(t) instead would stretch a knuckle's stub)
        if surface:
            width /= max(float(np.hypot(direction[0], direction[1])), 0.5)
        else:
            proj = sp @ direction
            length = float(proj.max() - proj.min())
        aspect = length / max(width, 1e-6)
        lr, wr = length / L, width / W
        if not (cfg.length_range[0] <= lr <= cfg.length_range[1] and cfg.width_range[0] <= wr <= cfg.width_range[1]
                and aspect >= cfg.min_aspect):
            continue
        conf = (_score(lr, *cfg.length_range) * _score(wr, *cfg.width_range)
                * min(1.0, aspect / (L / W))) ** (1.0 / 3.0)
        if conf < cfg.min_confidence:
            continue
        tip = _tip_joint(_mean0(pts[tip_px]), direction, cfg)
        mask = _claim(taken, idx, flat, h * w)
        out.append((Finger(tip.astype(np.float64), direction.astype(np.float64), _NO_PIXELS,
                           length, width, float(conf), "xy"), mask.reshape(h, w)))
    ex = np.array([[flat[e] % w, flat[e] // w] for e in extremal], dtype=np.int64).reshape(-1, 2)
    return out, ex


# --- Z fingers --------------------------------------------------------------------------------------------
_SECTORS = 36  # 10-degree bins: a 60-degree sector is 6 consecutive bins


def _densest_sector_fraction(dx: np.ndarray, dy: np.ndarray) -> float:
    """Fraction of the points (offsets dx, dy) in the densest 60-degree sector; 1 for no points.

    Integral histogram over angle: one cumulative sum of a wrapped 36-bin histogram gives every
    sector's count by a difference.
    """
    if dx.size == 0:
        return 1.0
    b = ((np.arctan2(dy, dx) + np.pi) * (_SECTORS / (2 * np.pi))).astype(np.int64) % _SECTORS
    hist = np.bincount(b, minlength=_SECTORS)
    cum = np.concatenate([[0], np.cumsum(np.concatenate([hist, hist[:5]]))])
    best = (cum[6:6 + _SECTORS] - cum[:_SECTORS]).max()
    return float(best) / dx.size


def _detect_z(grid: _Grid, cfg: FingerConfig, taken: np.ndarray):
    """Z fingers. taken: (h, w) bool pixels of XY segments. Returns (Finger, low-res fill) pairs."""
    L, W = cfg.finger_length_mm, cfg.finger_width_mm
    h, w = grid.mask.shape
    far = np.float32(1e5)
    d = np.where(grid.mask, grid.depth, far).astype(np.float32)
    local_min = grid.mask & (d <= cv2.erode(d, np.ones((5, 5), np.uint8)))
    near_taken = cv2.dilate(taken.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    cand = np.flatnonzero(local_min & ~near_taken)
    cand = cand[np.argsort(d.flat[cand], kind="stable")]
    # the tips tried: from the deepest candidate on, each one far enough from those tried before (which
    # does not depend on what their fills find), up to z_attempts; compiled, with the loop it replaced
    # as the fallback where float rounding could decide
    sep = cfg.z_min_separation * W
    flat_pts = grid.points.reshape(-1, 3)
    order, ambiguous = _separated(flat_pts[cand], sep, cfg.z_attempts)
    if ambiguous:
        tried: list[np.ndarray] = []
        order = []
        for i, flat_i in enumerate(cand):
            if len(tried) >= cfg.z_attempts:
                break
            if not any(np.linalg.norm(flat_pts[flat_i] - q) < sep for q in tried):
                tried.append(flat_pts[flat_i])
                order.append(i)
    out = []
    for flat_i in cand[order]:
        v, u = divmod(int(flat_i), w)
        p = grid.points[v, u]
        fill = np.zeros((h + 2, w + 2), np.uint8)
        cv2.floodFill(d, fill, (u, v), 0, loDiff=float(far), upDiff=cfg.z_depth_range_mm,
                      flags=4 | cv2.FLOODFILL_FIXED_RANGE | cv2.FLOODFILL_MASK_ONLY | (1 << 8))
        region = fill[1:-1, 1:-1] > 0
        if (region & taken).any():  # grew into an XY finger: that finger was already found
            continue
        rv, ru = np.nonzero(region)
        rp = grid.points[rv, ru]
        area = float(((rp[:, 2] / grid.camera.fx) * (rp[:, 2] / grid.camera.fy)).sum())
        if area > cfg.z_max_area * L * W:
            continue
        rc = cfg.z_circle * 0.5 * W * grid.camera.fx / float(p[2])  # px
        ri = int(rc) + 1
        yy, xx = np.mgrid[max(v - ri, 0):min(v + ri + 1, h), max(u - ri, 0):min(u + ri + 1, w)]
        inside = (xx - u) ** 2 + (yy - v) ** 2 <= rc * rc
        fill_frac = float(region[yy[inside], xx[inside]].mean()) if inside.any() else 0.0
        if fill_frac < cfg.z_circle_fill:
            continue
        r2 = (ru - u) ** 2 + (rv - v) ** 2
        ring = (r2 > rc * rc) & (r2 <= 9 * rc * rc)
        if ring.sum() < cfg.z_ring_min * inside.sum():
            sector = 1.0  # seen end-on: only a thin halo of the thicker phalanges shows round the tip
        else:
            sector = _densest_sector_fraction((ru - u)[ring].astype(np.float64), (rv - v)[ring].astype(np.float64))
        if sector <= cfg.z_sector_frac:
            continue
        tip = p.astype(np.float64)
        axis = tip - rp.mean(0)
        n = np.linalg.norm(axis)
        direction = axis / n if n > 1e-6 else np.array([0.0, 0.0, -1.0])
        proj = (rp - tip) @ direction
        lateral = rp[:, :2] - rp[:, :2].mean(0)
        ev = np.linalg.eigvalsh(lateral.T @ lateral / max(len(rp), 1)) if len(rp) > 2 else np.zeros(2)
        width = 4.0 * math.sqrt(max(ev[0], 0.0))  # a disc of radius r has sigma r/2 along any axis
        conf = (min(1.0, fill_frac) * min(1.0, (sector - cfg.z_sector_frac) / (1 - cfg.z_sector_frac) + 0.5)) ** 0.5
        out.append((Finger(tip, direction, _NO_PIXELS, float(proj.max() - proj.min()), width,
                           float(np.clip(conf, 0, 1)), "z"), region))
        taken = taken | region
        near_taken = near_taken | region
    return out


# --- public entry point -----------------------------------------------------------------------------------
def _empty(obs) -> FingerDetection:
    h, w = obs.camera.height, obs.camera.width
    return FingerDetection([], np.zeros((h, w), bool), np.zeros((0, 3)), np.zeros((0, 2), np.int64))


def detect_fingers(obs, config: FingerConfig | None = None) -> FingerDetection:
    """Detect XY and Z fingers on an Observation (``torchhand.sensing.observation.observe``).

    Returns a FingerDetection: iterate it (or ``.fingers``) for the list of Finger, XY fingers first;
    ``.palm_mask`` (H, W) / ``.palm_points`` (M, 3) are the hand without the finger segments.
    """
    cfg = config or FingerConfig()
    t0 = time.perf_counter()
    if getattr(obs, "empty", False):
        return _empty(obs)
    # numpy view of the depth: a torch reduction here costs more than the whole detection when the
    # intra-op thread pool is contended
    depth = obs.depth.numpy() if isinstance(obs.depth, torch.Tensor) else np.asarray(obs.depth, np.float32)
    grid = _downsample(depth, obs.camera, obs.crop, block_size(obs, cfg))
    if grid.mask.sum() < 8:
        return _empty(obs)
    g, ids, flat = _graph(grid, cfg.geodesic == "surface", cfg.depth_jump_mm)
    t1 = time.perf_counter()
    xy, extremal = _detect_xy(grid, cfg, g, ids, flat)
    t2 = time.perf_counter()
    taken = np.zeros_like(grid.mask)
    for _, seg in xy:
        taken |= seg
    z = _detect_z(grid, cfg, taken)
    t3 = time.perf_counter()
    # one low-resolution label image for all segments (finger k is label k + 1), read once at the crop's
    # hand pixels: one pass over the crop instead of one per finger (row-major order either way), ...
    fingers = [f for f, _ in xy + z]
    k = grid.k
    label = np.zeros(grid.mask.shape, np.int8)
    for i, (_, seg) in enumerate(xy + z):
        label[seg] = i + 1
    # and the palm, the hand minus every finger's blocks: one compiled pass (_geodesic_kernel.split_hand,
    # bitwise the array form it replaced: nonzero, a selection and a stack per finger, the back-projection)
    fu, fv = grid.full_origin
    cam = obs.camera
    pix, starts, palm_points, palm = _split_hand(np.ascontiguousarray(grid.full_mask), label, k, fu, fv,
                                                 np.ascontiguousarray(depth), len(fingers),
                                                 cam.cx, cam.cy, cam.fx, cam.fy)
    for i, f in enumerate(fingers):
        f.pixels = pix[starts[i]:starts[i + 1]]
    ou, ov = grid.origin
    ex_full = (extremal + np.array([ou, ov])) * k + k // 2
    t4 = time.perf_counter()
    timings = {"graph": (t1 - t0) * 1e3, "xy": (t2 - t1) * 1e3, "z": (t3 - t2) * 1e3, "palm": (t4 - t3) * 1e3,
               "total": (t4 - t0) * 1e3}
    return FingerDetection(fingers, palm, palm_points, ex_full, timings)
