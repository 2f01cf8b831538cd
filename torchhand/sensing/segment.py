"""Hand segmentation without a wristband and without a prior pose.

A camera sees the hand joined to a forearm, the body behind it and objects around it, any of which may
be nearer than the hand.  The hand is found in three steps, on a working image of at most ~320 px width
(every ``k``-th pixel of the frame), with every threshold in millimetres from hand anatomy:

1. **Depth-continuous regions.**  Between 4-neighbours whose depths differ by more than
   ``edge_px`` working pixels' width (a surface steeper than ~83 degrees, or a gap), the farther pixel is
   dropped; ``cv2.connectedComponentsWithStats`` (4-connected) then gives surfaces that touch in 3-D:
   hand + arm, body, table, objects.
2. **The arm's wrist cut, per region** (:func:`wrist_cut`).  The region's 3-D points near its tip (the
   end away from where the arm enters: the image border, else the farther end) give the arm's axis by
   PCA; the palm centre is the distance-transform maximum (mm) within ``palm_search_mm`` of the tip; the
   wrist is where the width profile along the axis is narrowest between 0.5 and 2.5 palm radii past the
   palm centre.  The cut is a plane across the axis ``cut_offset_mm`` past that slice, the same form as
   the tracker's pose-based wrist plane.
3. **Choosing the hand.**  A region's part before its cut is hand-shaped when its area, palm radius,
   length, area / (pi R^2) (>= 1.2: a fist with its wrist ~1.3, an open hand >= 2) and solidity (a ball
   or a box face ~1, a hand <= 0.9) fall in a hand's ranges; among hand-shaped parts, those attached to an arm (the cut removed forearm, or the
   region reaches the image border) win over loose ones, then the nearest wins.  Fingers that a depth
   step split from the palm (a finger pointing at the camera, a curled finger in front of the palm) are
   added back when their region lies within the hand's box and depth range.

Cost at 640 x 480 (measured by ``torchhand.eval.segmentation``): see docs/segmentation.md.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import distance_transform_edt

from .camera import Camera


@dataclass
class SegmentConfig:
    """Thresholds of the geometric segmentation; lengths in mm (scale 1 hand: palm ~80 mm wide, wrist to
    middle fingertip ~190 mm; adult hands span roughly 0.85-1.2 of that).

    work_width_px: the working image is every k-th pixel with k = ceil(width / work_width_px).
    edge_px: a depth step larger than this many working pixels' width (at the pixel's depth) separates
        two surfaces (tan 83 deg ~ 8: steeper surfaces than that are rare on a hand and its arm).
    edge_min_mm: the smallest step that separates (sensor quantisation near the camera).
    bridge_mm, bridge_step_mm: pieces of the hand that missing depth at most bridge_mm wide (at the
        hand's nearest depth) separates are joined when the two sides of the gap differ in depth by more
        than bridge_step_mm: a structured-light camera's shadow beside a nearer finger is baseline x step
        / depth wide (SR305: 85 mm x 50 mm / 300 mm ~ 14 mm) and dropouts line every depth step, while a
        gap between two surfaces at one depth is a wristband or an occluder's, which separates.
    min_region_mm2: regions smaller than this (mm^2 of surface facing the camera) are noise.
    max_candidates: regions examined, nearest first.
    tip_region_mm: points within this 3-D distance of the tip give the arm axis (hand + distal forearm).
    palm_search_mm: the palm centre lies within this distance of the tip along the axis.
    hand_area_mm2, palm_radius_mm, hand_length_mm: a hand's ranges (projected area, inscribed radius,
        extent along the axis) over poses and hand sizes.
    min_roundness: the least area / (pi palm_radius^2) of a hand.
    max_solidity: the most area / convex-hull area of a hand: fingers, the thumb and the wrist's neck
        leave concavities (an open hand ~0.7, a fist with its wrist ~0.9), a ball or a box face has none.
    cut_offset_mm: the cut lies this far past the narrowest slice toward the arm: the hand's skin runs on
        past the wrist's narrowest point (the tracker's pose-based plane sits 15 mm past the wrist joint
        for the same reason).  On the 240 camera-like scenes 0 / 10 mm gave precision 0.962 / 0.958 and
        recall 0.86 / 0.91 (segmentation alone).
    slice_mm: width-profile bin along the arm's axis.
    wrist_tolerance: the wrist is the first slice within this fraction of the narrowest width past the
        palm (the forearm widens by ~20-30 % over its length: ~1 % per 5 mm slice near the wrist).
    arm_min_mm2: a region whose cut removed at least this much forearm counts as attached to an arm.
    max_root_mm: the longest contact (3-D extent) through which an arm enters the image or joins a torso.
    depth_window_mm: only hand-shaped parts within this depth behind the nearest hand-shaped part compete
        (the body is 100-400 mm behind a raised hand; a wall or a body fringe farther still).
    fringe_mm: pixels left beside a torso by its opening that lie within this depth of their nearest torso
        pixel belong to the torso (an arm joining it leaves it in depth within a few cm).
    arm_margin_mm: an arm-attached part wins over a nearer loose one (an object in front of the hand)
        when at most this much behind it.
    facing_radius_mm: a palm radius above this (palm wider than ~50 mm: turned less than ~55 deg from the
        camera) is preferred over thinner hand-shaped parts (a hand edge-on, a rim of clutter).
    """

    work_width_px: int = 320
    edge_px: float = 8.0
    edge_min_mm: float = 10.0
    bridge_mm: float = 15.0
    bridge_step_mm: float = 10.0
    min_region_mm2: float = 1500.0
    max_candidates: int = 6
    tip_region_mm: float = 300.0
    palm_search_mm: float = 150.0
    hand_area_mm2: tuple[float, float] = (1500.0, 40000.0)
    palm_radius_mm: tuple[float, float] = (8.0, 62.0)
    hand_length_mm: tuple[float, float] = (50.0, 300.0)
    min_roundness: float = 1.2
    max_solidity: float = 0.95
    cut_offset_mm: float = 10.0
    arm_min_mm2: float = 1500.0
    max_root_mm: float = 200.0
    depth_window_mm: float = 250.0
    fringe_mm: float = 40.0
    facing_radius_mm: float = 24.0
    arm_margin_mm: float = 150.0
    slice_mm: float = 5.0
    wrist_tolerance: float = 0.08


@dataclass
class HandRegion:
    """The segmentation's result, in full-frame pixels.

    mask: (H, W) bool hand pixels.  box: (u0, v0, u1, v1) exclusive bounding box.
    palm_px: (u, v) of the palm centre; palm_mm: (3,) its point; palm_radius_mm: inscribed radius.
    cut: (normal (3,), point (3,)) the wrist plane (normal toward the forearm) or None when the region
    has no arm to cut.  armed: the hand is attached to an arm.
    """

    mask: np.ndarray
    box: tuple[int, int, int, int]
    palm_px: tuple[float, float]
    palm_mm: np.ndarray
    palm_radius_mm: float
    cut: tuple | None
    armed: bool


def _work_image(d: np.ndarray, camera: Camera, cfg: SegmentConfig):
    """Every k-th pixel of ``d`` (H, W) and the intrinsics of that grid (fx/k, cx/k: pixel (i, j) is
    full-frame (k i, k j))."""
    k = max(1, int(np.ceil(camera.width / cfg.work_width_px)))
    return np.ascontiguousarray(d[::k, ::k]), k, (camera.fx / k, camera.fy / k, camera.cx / k, camera.cy / k)


def depth_regions(dw: np.ndarray, f: float, cfg: SegmentConfig):
    """Label depth-continuous surfaces of ``dw`` (h, w) mm, 0 missing; f: focal length of that grid (px).

    Returns (n, labels (h, w) int32, stats) as ``cv2.connectedComponentsWithStats``; label 0 is missing
    depth or a dropped step pixel."""
    valid = dw > 0
    keep = valid.copy()
    for a, b in ((dw[1:], dw[:-1]), (dw[:, 1:], dw[:, :-1])):
        both = (a > 0) & (b > 0)
        near = np.minimum(a, b)
        step = both & (np.abs(a - b) > np.maximum(cfg.edge_min_mm, cfg.edge_px * near / f))
        far_a = step & (a > b)
        far_b = step & (b > a)
        if a.shape[0] != dw.shape[0]:  # vertical pairs: a = rows 1.., b = rows ..-1
            keep[1:] &= ~far_a
            keep[:-1] &= ~far_b
        else:
            keep[:, 1:] &= ~far_a
            keep[:, :-1] &= ~far_b
    return cv2.connectedComponentsWithStats(keep.astype(np.uint8), connectivity=4)


def _pct(z: np.ndarray, q: float) -> float:
    """Percentile of ``z`` from at most ~4k evenly strided samples (regions hold up to the whole image)."""
    return float(np.percentile(z[:: max(1, z.size // 4096)], q))


def _points(us, vs, z, intr):
    fx, fy, cx, cy = intr
    return np.stack([(us - cx) * z / fx, (vs - cy) * z / fy, z], 1)


def _distance_inside(mask: np.ndarray) -> np.ndarray:
    """Exact Euclidean distance (px, float32) of each pixel of ``mask`` to the nearest pixel outside it,
    the crop's own border counting as outside (OpenCV treats beyond the image as inside)."""
    m8 = cv2.copyMakeBorder(mask.astype(np.uint8), 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    return cv2.distanceTransform(m8, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]


def split_torso(mask: np.ndarray, dw: np.ndarray, f: float, radius_mm: float):
    """Split a region into its core (the morphological opening by a disc of ``radius_mm``: a torso, a
    head) and the rest (arms, hands).  The opening as two exact distance transforms (erosion: distance
    to the outside >= r; dilation: distance to the eroded set <= r), in mm at each pixel's depth.

    mask, dw: (h, w).  Returns core (h, w) bool."""
    # erosion per pixel in mm (each pixel's own scale); the dilation with the radius in pixels at the
    # eroded set's (the torso's) median depth: a disc never crosses the region's outline, so it cannot
    # reach into a nearer surface beside the torso (a hand), whose pixels are smaller in mm
    inner = (_distance_inside(mask) * (dw / f) >= radius_mm) & mask
    if not inner.any():
        return inner
    r_px = radius_mm * f / float(np.median(dw[inner]))
    back = cv2.distanceTransform((~inner).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return mask & (back <= r_px)


def wrist_cut(mask: np.ndarray, dw: np.ndarray, intr, cfg: SegmentConfig, root_mask: np.ndarray | None = None,
              scale: float = 1.0):
    """The wrist plane of one region (a crop of the working image).

    mask: (h, w) bool region; dw: (h, w) depth mm; intr: (fx, fy, cx, cy) of the crop's grid;
    root_mask: (h, w) bool pixels where an arm would enter (the image border, the torso it joins), or
    None.  scale: multiplies the lengths of ``cfg`` for a hand of known global scale (segment_hand, with
    no hand model, uses 1: the ranges already span adult hands).  Returns a dict: keep (h, w) bool (the hand side, connected to the palm), cut (normal, point)
    or None, palm (u, v) crop px, palm_mm (3,), radius_mm, length_mm (extent of the kept part along
    the axis), area_mm2 (kept), removed_mm2, border (the region has root pixels), near_mm / far_mm
    (10th / 98th percentile depth of the kept part).
    """
    fx, fy, cx, cy = intr
    vs, us = np.nonzero(mask)
    z = dw[vs, us].astype(np.float64)
    P = _points(us.astype(np.float64), vs.astype(np.float64), z, intr)
    px_area = (z / fx) * (z / fy)  # mm^2 each pixel covers, facing the camera
    on_root = root_mask[vs, us] if root_mask is not None else np.zeros(len(vs), bool)
    # an arm enters across a short contact (its own width, or more when it crosses obliquely); a wall or
    # a body around a hole touches the border or the torso core along a long one
    border = bool(on_root.any()) and float(np.linalg.norm(np.ptp(P[on_root], 0))) <= cfg.max_root_mm * scale
    # the tip: the point farthest from where the arm enters, else from the farther end of the main axis
    if border:
        root = P[on_root].mean(0)
    else:
        c = P.mean(0)
        e = np.linalg.eigh(np.cov((P - c).T))[1][:, -1]
        t = (P - c) @ e
        lo, hi = t < _pct(t, 5), t > _pct(t, 95)
        root = P[lo].mean(0) if P[lo, 2].mean() > P[hi, 2].mean() else P[hi].mean(0)
    tip = P[np.argmax(((P - root) ** 2).sum(1))]
    near = ((P - tip) ** 2).sum(1) <= (cfg.tip_region_mm * scale) ** 2
    Q = P[near]
    c = Q.mean(0)
    axis = np.linalg.eigh(np.cov((Q - c).T))[1][:, -1]
    if (root - tip) @ axis < 0:
        axis = -axis
    s0 = float(((Q - tip) @ axis).min())
    s = (P - tip) @ axis - s0  # 0 at the tip, growing toward the arm
    # palm centre: the distance-transform maximum (mm) within palm_search of the tip
    dt = _distance_inside(mask)
    r_mm = dt[vs, us] * z / fx
    i = int(np.argmax(np.where(s <= cfg.palm_search_mm * scale, r_mm, -1.0)))
    radius, s_palm = float(r_mm[i]), float(s[i])
    # width profile along the axis: slice area / slice length (mm), smoothed over three slices
    ds = cfg.slice_mm
    nb = int(max(s.max(), 0.0) // ds) + 1
    bins = np.clip((s // ds).astype(np.int64), 0, nb - 1)
    width = np.convolve(np.bincount(bins, weights=px_area, minlength=nb) / ds, np.ones(3) / 3, mode="same")
    lo_b = int((s_palm + 0.5 * radius) // ds)
    hi_b = int((s_palm + 2.5 * radius) // ds) + 1
    cut = None
    keep = mask.copy()
    # an arm to cut: the region continues past the wrist window, and reaches where an arm enters or is
    # longer than a hand (a hand alone, or cut off by a wristband's gap, stays whole)
    armlike = border or float(np.ptp(s)) > cfg.hand_length_mm[1] * 0.75 * scale
    if armlike and hi_b < nb - 1 and lo_b < hi_b:
        # the first slice as narrow as the window's narrowest (within wrist_tolerance): the width falls
        # from the palm to the wrist and then stays nearly flat along the forearm, where noise alone
        # would place the strict minimum
        win = width[lo_b:hi_b]
        j = lo_b + int(np.flatnonzero(win <= win.min() * (1.0 + cfg.wrist_tolerance))[0])
        s_cut = (j + 0.5) * ds + cfg.cut_offset_mm * scale
        keep[vs[s > s_cut], us[s > s_cut]] = False
        cut = (axis.astype(np.float32), (tip + axis * (s_cut + s0)).astype(np.float32))
        # the plane also passes through unrelated parts of the region: keep the palm's side only
        _, lab = cv2.connectedComponents(keep.astype(np.uint8), connectivity=4)
        keep = lab == lab[vs[i], us[i]]
    kept = keep[vs, us]
    return {"keep": keep, "cut": cut, "palm": (float(us[i]), float(vs[i])), "palm_mm": P[i], "radius_mm": radius,
            "length_mm": float(np.ptp(s[kept])), "area_mm2": float(px_area[kept].sum()),
            "removed_mm2": float(px_area[~kept].sum()), "border": border,
            "near_mm": _pct(z[kept], 10), "far_mm": _pct(z[kept], 98)}


def solidity(mask: np.ndarray) -> float:
    """Area / convex-hull area of the largest outer contour of ``mask`` (h, w) bool."""
    cs, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not cs:
        return 1.0
    c = max(cs, key=cv2.contourArea)
    return float(cv2.contourArea(c) / max(cv2.contourArea(cv2.convexHull(c)), 1e-9))


def hand_shaped(r: dict, cfg: SegmentConfig) -> bool:
    """Whether a region's kept part has a hand's area, palm radius, length, roundness and solidity."""
    a, R, L = r["area_mm2"], r["radius_mm"], r["length_mm"]
    return (cfg.hand_area_mm2[0] <= a <= cfg.hand_area_mm2[1] and cfg.palm_radius_mm[0] <= R <= cfg.palm_radius_mm[1]
            and cfg.hand_length_mm[0] <= L <= cfg.hand_length_mm[1] and a >= cfg.min_roundness * np.pi * R * R
            and solidity(r["keep"]) <= cfg.max_solidity)


def _candidates(dw, labels, stats, n, intr, cfg):
    """(near_mm, box (x, y, w, h), part mask in the box, root mask in the box) of every region big enough,
    regions wider than a palm split into their torso core and the parts around it (arms)."""
    fx, fy = intr[0], intr[1]
    H, W = dw.shape
    out = []
    for i in range(1, n):
        if stats[i, cv2.CC_STAT_AREA] < 20:
            continue
        x, y, w, h = (int(stats[i, c]) for c in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH,
                                                 cv2.CC_STAT_HEIGHT))
        m = labels[y:y + h, x:x + w] == i
        d = dw[y:y + h, x:x + w]
        z = d[m]
        zm = _pct(z, 50)
        if stats[i, cv2.CC_STAT_AREA] * zm * zm / (fx * fy) < cfg.min_region_mm2:
            continue
        border = np.zeros((h, w), bool)
        border[:, 0] |= x == 0
        border[:, -1] |= x + w == W
        border[0, :] |= y == 0
        border[-1, :] |= y + h == H
        core = split_torso(m, d, fx, cfg.palm_radius_mm[1] + 3.0)
        if not core.any():
            out.append((_pct(z, 10), (x, y), m, border))
            continue
        # the opening leaves a rim of the torso (or wall) around everything that joins it, at the
        # torso's own depth: pixels as deep as their nearest core pixel go back to the core
        # nearest core pixel on every second pixel of the crop (the rim is >= 40 mm wide, ~15 px)
        iv, iu = distance_transform_edt(~core[::2, ::2], return_distances=False, return_indices=True)
        zc = d[::2, ::2][iv, iu].repeat(2, 0).repeat(2, 1)[: d.shape[0], : d.shape[1]]
        rest = m & ~core & (np.abs(d - zc) >= cfg.fringe_mm)
        core_all = m & ~rest
        root = border | cv2.dilate(core_all.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        k, lab = cv2.connectedComponents(rest.astype(np.uint8), connectivity=4)
        for j in range(1, k):
            part = lab == j
            zp = d[part]
            if zp.size * float(np.median(zp)) ** 2 / (fx * fy) < cfg.min_region_mm2:
                continue
            out.append((_pct(zp, 10), (x, y), part, root))
    out.sort(key=lambda c: c[0])
    return out


def segment_hand(d: np.ndarray, camera: Camera, cfg: SegmentConfig | None = None) -> HandRegion | str:
    """Find the hand in a depth frame ``d`` (H, W) float32 mm (0 = missing) with no prior pose.

    Returns a HandRegion, or a string saying why there is no hand."""
    cfg = cfg or SegmentConfig()
    dw, k, intr = _work_image(d, camera, cfg)
    fx, fy, cx, cy = intr
    n, labels, stats, _ = depth_regions(dw, fx, cfg)
    if n <= 1:
        return "no depth in the frame"
    cands = _candidates(dw, labels, stats, n, intr, cfg)
    if not cands:
        return "no surface large enough to be a hand"
    found, first = [], None  # hand-shaped parts: (r, (x, y), armed), nearest first
    for _, (x, y), part, root in cands[: cfg.max_candidates]:
        h, w = part.shape
        r = wrist_cut(part, dw[y:y + h, x:x + w], (fx, fy, cx - x, cy - y), cfg, root)
        if not hand_shaped(r, cfg):
            continue
        first = r["near_mm"] if first is None else first
        if r["near_mm"] > first + cfg.depth_window_mm:
            break
        # attached to an arm: the cut removed a forearm (touching the border alone is not enough: a box
        # or the desk's edge may too)
        found.append([r, (x, y), r["removed_mm2"] >= cfg.arm_min_mm2])
    if not found:
        return "no hand-shaped surface"
    # a hand in front of its own forearm hides the wrist: a part touching a farther armed part in the
    # image (across a depth step) is attached to that arm
    for a in found:
        if a[2]:
            continue
        grown = cv2.dilate(_place(a[0]["keep"], a[1], dw.shape).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        a[2] = any(b[2] and b[0]["near_mm"] > a[0]["near_mm"] and (grown & _place(b[0]["keep"], b[1], dw.shape)).any()
                   for b in found)
    # the nearest part, unless an armed one lies within arm_margin_mm behind it (a nearer object beside
    # a hand); among those, a palm seen from the front first
    near0 = found[0][0]["near_mm"]
    attached = [f for f in found if f[2] and f[0]["near_mm"] <= near0 + cfg.arm_margin_mm]
    pool = attached or [found[0]]
    r, (x, y), is_armed = min(pool, key=lambda f: (f[0]["radius_mm"] < cfg.facing_radius_mm, f[0]["near_mm"]))
    armed = is_armed
    keep = _place(r["keep"], (x, y), dw.shape)
    palm, palm_mm, radius, cut = (r["palm"][0] + x, r["palm"][1] + y), r["palm_mm"], r["radius_mm"], r["cut"]
    # another hand-shaped part cut from its arm, across a depth step's missing depth (the shadow or
    # dropouts beside fingers in front of the palm split one hand into fingers and palm-with-arm), in an
    # overlapping depth range: the same hand; the widest part holds the palm, a cut one the wrist plane.
    # A part neither cut nor nearer (the forearm past a wristband, turned away) is not the hand's.
    missing = dw <= 0
    steps = int(np.ceil(cfg.bridge_mm * fx / r["near_mm"]))
    for o, xy, o_armed in found:
        other = _place(o["keep"], xy, dw.shape)
        if o is r or (o["cut"] is None and o["near_mm"] >= r["near_mm"]) or o["area_mm2"] > 1.5 * r["area_mm2"]:
            continue
        if not (_touches(keep, other) or _across_a_step(keep, other, dw, missing, steps, cfg.bridge_step_mm)):
            continue
        if not (o["near_mm"] <= r["far_mm"] + 30.0 and o["far_mm"] >= r["near_mm"] - 100.0):
            continue
        keep |= other
        armed = armed or o_armed
        if o["radius_mm"] > radius:
            palm, palm_mm, radius = (o["palm"][0] + xy[0], o["palm"][1] + xy[1]), o["palm_mm"], o["radius_mm"]
        if cut is None:
            cut = o["cut"]
    # parts of the hand a depth step split from it (a finger pointing at the camera, fingers curled in
    # front of the palm, the palm's other half): regions inside the hand's box, or touching the hand,
    # in its depth range, not larger than it and not solid like a ball or a box
    area = r["area_mm2"]
    for _ in range(2):  # a piece may touch the hand only through another piece
        ys, xs = np.nonzero(keep)
        m = steps + 2
        x0, x1, y0, y1 = max(xs.min() - m, 0), xs.max() + m + 1, max(ys.min() - m, 0), ys.max() + m + 1
        sub, ksub, dsub, msub = labels[y0:y1, x0:x1], keep[y0:y1, x0:x1], dw[y0:y1, x0:x1], missing[y0:y1, x0:x1]
        touching = set(np.unique(sub[(cv2.dilate(ksub.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0) & ~ksub]))
        touching |= {j for j in np.unique(sub[_grow_across_missing(ksub, msub, steps) & ~ksub])
                     if j and j not in touching
                     and _across_a_step(ksub, sub == j, dsub, msub, steps, cfg.bridge_step_mm)}
        ids, counts = np.unique(sub[~ksub], return_counts=True)
        added = False
        for j, cnt in zip(ids, counts):
            if j == 0 or (cnt < 0.9 * stats[j, cv2.CC_STAT_AREA] and j not in touching):
                continue
            mj = labels == j
            zj = dw[mj]
            zmed = float(np.median(zj))
            aj = float(((zj / fx) * (zj / fy)).sum())
            if not (r["near_mm"] - 100.0 <= zmed <= r["far_mm"] + 30.0) or aj > 1.5 * area:
                continue
            if aj > cfg.min_region_mm2 and solidity(mj) > cfg.max_solidity:
                continue
            keep |= mj
            added = True
        if not added:
            break
    if cut is not None:
        # the crop's points were in the crop's grid; the plane is the same in the camera frame
        nrm, pt = cut
        vs, us = np.nonzero(keep)
        P = _points(us.astype(np.float64), vs.astype(np.float64), dw[vs, us].astype(np.float64), intr)
        bad = (P - pt) @ nrm > 0
        keep[vs[bad], us[bad]] = False
    full = _full_mask(keep, d, k, cut, camera)
    vs, us = np.nonzero(full)
    if len(vs) == 0:
        return "hand region vanished at full resolution"
    box = (int(us.min()), int(vs.min()), int(us.max()) + 1, int(vs.max()) + 1)
    return HandRegion(full, box, (palm[0] * k, palm[1] * k), palm_mm, radius, cut, armed)


def _grow_across_missing(mask: np.ndarray, missing: np.ndarray, steps: int) -> np.ndarray:
    """``mask`` (h, w) bool grown by up to ``steps`` pixels through ``missing`` pixels (no depth), then by
    two more pixels into anything: what touches the mask across a gap of missing depth."""
    k3 = np.ones((3, 3), np.uint8)
    cur, free = mask.astype(np.uint8), missing.astype(np.uint8)
    for _ in range(steps):
        nxt = cv2.dilate(cur, k3) & (free | cur)
        if np.array_equal(nxt, cur):
            break
        cur = nxt
    return cv2.dilate(cur, np.ones((5, 5), np.uint8)) > 0


def _touches(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether masks ``a`` and ``b`` come within two pixels of each other."""
    return bool(((cv2.dilate(a.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0) & b).any())


def _across_a_step(a: np.ndarray, b: np.ndarray, dw: np.ndarray, missing: np.ndarray, steps: int,
                   step_mm: float) -> bool:
    """Whether masks ``a`` and ``b`` face each other across at most ``steps`` pixels of missing depth and
    their facing sides differ in depth by more than ``step_mm`` (median depth of each side's pixels the
    other reaches): a shadow or the dropouts of a depth step, not a gap between two surfaces at one depth."""
    b_near = _grow_across_missing(a, missing, steps) & b
    a_near = _grow_across_missing(b, missing, steps) & a
    if not (b_near.any() and a_near.any()):
        return False
    return abs(float(np.median(dw[b_near])) - float(np.median(dw[a_near]))) > step_mm


def _place(m: np.ndarray, xy, shape) -> np.ndarray:
    """A crop's mask ``m`` at offset ``xy`` = (x, y) in a zero image of ``shape``."""
    out = np.zeros(shape, bool)
    x, y = xy
    out[y:y + m.shape[0], x:x + m.shape[1]] = m
    return out


def _full_mask(keep: np.ndarray, d: np.ndarray, k: int, cut, camera: Camera) -> np.ndarray:
    """The working-grid mask at full resolution, on the hand's box: every pixel within one working pixel
    of a kept one whose depth lies within 30 mm of the kept neighbours' depth range (a hand's own depth
    steps between neighbouring pixels are smaller; the body and objects beside it are farther off), and
    on the hand's side of the cut."""
    H, W = d.shape
    ys, xs = np.nonzero(keep)
    y0, y1 = max(ys.min() - 1, 0), min(ys.max() + 2, keep.shape[0])
    x0, x1 = max(xs.min() - 1, 0), min(xs.max() + 2, keep.shape[1])
    kb = keep[y0:y1, x0:x1].astype(np.uint8)
    zb = d[::k, ::k][y0:y1, x0:x1]
    ones = np.ones((3, 3), np.uint8)
    hi = cv2.dilate(np.where(kb > 0, zb, 0).astype(np.float32), ones)
    lo = cv2.erode(np.where(kb > 0, zb, np.inf).astype(np.float32), ones)
    Y0, X0 = y0 * k, x0 * k
    Y1, X1 = min(y1 * k, H), min(x1 * k, W)
    size = (x1 - x0) * k, (y1 - y0) * k
    hi = cv2.resize(hi, size, interpolation=cv2.INTER_NEAREST)[: Y1 - Y0, : X1 - X0]
    lo = cv2.resize(lo, size, interpolation=cv2.INTER_NEAREST)[: Y1 - Y0, : X1 - X0]
    db = d[Y0:Y1, X0:X1]
    sel = (db > 0) & (db <= hi + 30.0) & (db >= lo - 30.0)
    if cut is not None:
        nrm, pt = (np.asarray(x, np.float64) for x in cut)
        vs, us = np.nonzero(sel)
        z = db[vs, us].astype(np.float64)
        P = np.stack([(us + X0 - camera.cx) * z / camera.fx, (vs + Y0 - camera.cy) * z / camera.fy, z], 1)
        bad = (P - pt) @ nrm > 0
        sel[vs[bad], us[bad]] = False
    full = np.zeros((H, W), bool)
    full[Y0:Y1, X0:X1] = sel
    return full
