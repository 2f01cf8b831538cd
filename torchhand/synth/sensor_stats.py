"""Statistics of a depth sensor's artefacts, measured the same way on real frames and on our renders.

The noise presets (``noise.py``) are calibrated so these numbers match the bundled SR305 frames; run

    python -m torchhand.synth.sensor_stats PATH/TO/sr305          # the real frames (0.124987 mm units)
    python -m torchhand.synth.sensor_stats --synthetic 12 --noise sr305

Each function takes one depth map (H, W) in mm (0 = no depth) and returns plain numbers or arrays:

- :func:`gap_widths`: zero runs along image rows between a near and a far surface (depth jump > ``jump``),
  split by which side the near surface is on; a structured-light projector's shadow makes the runs on
  one side wider, growing with ``1/z_near - 1/z_far``;
- :func:`silhouette_dropout`: the fraction of missing pixels in the 2-pixel band inside the outline of the
  morphologically closed foreground (ragged silhouettes); on :func:`near_band` (the pixels within 70 mm
  of the nearest: the hand's near side) it measures the hand's silhouette;
- :func:`enclosed_holes`: areas of the empty components enclosed by depth (random holes);
- :func:`hole_distance_counts`: the hole density by distance to the silhouette (holes crowd along it);
- :func:`noise_sigma`: the depth noise, as plane-fit residuals of small flat blocks, per depth bin;
- :func:`value_gaps`: how the depth values present are spaced (quantisation).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np


def gap_widths(depth: np.ndarray, jump: float = 40.0, max_width: int = 60) -> dict:
    """Zero runs in rows bounded by depth on both sides, the two sides differing by more than ``jump`` mm.

    Returns dict(width (K,) px, near_left (K,) bool: the nearer surface is left of the run,
    inv (K,) 1/z_near - 1/z_far in 1/mm)."""
    d = np.asarray(depth, dtype=np.float64)
    W, L, X = [], [], []
    for row in d:
        v = row > 0
        ch = np.flatnonzero(np.diff(v.astype(np.int8)) != 0)
        for a, b in zip(ch[:-1], ch[1:]):
            if not (v[a] and not v[a + 1] and v[b + 1]):
                continue
            w = b - a
            if w > max_width:
                continue
            zl, zr = row[a], row[b + 1]  # the last and first pixels with depth
            if abs(zl - zr) <= jump:
                continue
            W.append(w)
            L.append(zl < zr)
            X.append(abs(1.0 / zl - 1.0 / zr))
    return dict(width=np.array(W, dtype=np.int64), near_left=np.array(L, dtype=bool), inv=np.array(X))


def silhouette_dropout(depth: np.ndarray, close: int = 7, band: int = 2) -> float:
    """Missing fraction of the ``band``-pixel strip inside the outline of the foreground closed with a
    ``close`` x ``close`` ellipse (the outline a clean sensor would give)."""
    valid = (np.asarray(depth) > 0).astype(np.uint8)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (close, close))
    closed = cv2.morphologyEx(valid, cv2.MORPH_CLOSE, k)
    inner = cv2.erode(closed, np.ones((2 * band + 1, 2 * band + 1), np.uint8), borderType=cv2.BORDER_REPLICATE)
    strip = (closed > 0) & (inner == 0)
    return float((strip & (valid == 0)).sum() / max(strip.sum(), 1))


def near_band(depth: np.ndarray, band: float = 70.0, skip_corner: bool = True) -> np.ndarray:
    """The depth map kept only within ``band`` mm of its 10th-nearest pixel (the hand's near side, when
    the hand is nearest, as in the SR305 frames; 0 elsewhere).  ``skip_corner``: ignore the image's
    bottom-right 50 x 60 px, where sequence 231615 shows another object nearer than the hand."""
    d = np.array(depth, dtype=np.float64)
    probe = d.copy()
    if skip_corner:
        probe[-60:, -50:] = 0
    v = probe[probe > 0]
    if len(v) < 20:
        return np.zeros_like(d)
    near = np.partition(v, 10)[10]
    return np.where((probe > 0) & (probe < near + band), d, 0.0)


def enclosed_holes(depth: np.ndarray, max_area: int = 200) -> dict:
    """Empty 4-connected components not touching the border, at most ``max_area`` px, with every
    8-neighbour of the component holding depth.  Returns dict(areas (K,), valid: pixels with depth)."""
    valid = np.asarray(depth) > 0
    n, lab, stats, _ = cv2.connectedComponentsWithStats((~valid).astype(np.uint8), connectivity=4)
    H, W = valid.shape
    areas = []
    for i in range(1, n):
        x, y, w, h, a = stats[i]
        if a > max_area or x == 0 or y == 0 or x + w == W or y + h == H:
            continue
        sub = lab[y - 1:y + h + 1, x - 1:x + w + 1] == i
        ring = cv2.dilate(sub.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & ~sub
        if valid[y - 1:y + h + 1, x - 1:x + w + 1][ring].all():
            areas.append(int(a))
    return dict(areas=np.array(areas, dtype=np.int64), valid=int(valid.sum()))


HOLE_BINS = (0, 3, 6, 10, 20, 40, 10_000)


def hole_distance_counts(depth: np.ndarray, big_empty: int = 200, bins=HOLE_BINS) -> tuple[np.ndarray, np.ndarray]:
    """Small empty components (<= ``big_empty`` px) binned by their centroid's distance (px) to the nearest
    large empty region (the silhouette against nothing), and the pixels with depth in the same bins:
    (holes (B,), pixels (B,)); holes / pixels * 1e4 is the hole density per distance bin."""
    valid = np.asarray(depth) > 0
    n, lab, st, _ = cv2.connectedComponentsWithStats((~valid).astype(np.uint8), connectivity=4)
    area = st[:, cv2.CC_STAT_AREA]
    big = np.isin(lab, np.flatnonzero(area > big_empty)) & ~valid
    dt = cv2.distanceTransform((~big).astype(np.uint8), cv2.DIST_L2, 3)
    small = (~valid) & ~big
    n2, _, _, cen = cv2.connectedComponentsWithStats(small.astype(np.uint8), connectivity=4)
    dh = np.array([dt[int(y), int(x)] for x, y in cen[1:]]) if n2 > 1 else np.zeros(0)
    return np.histogram(dh, bins)[0], np.histogram(dt[valid], bins)[0]


def noise_sigma(depth: np.ndarray, bins=(300, 400, 500, 600, 700, 800, 900, 1000), patch: int = 7,
                flat: float = 30.0) -> dict:
    """Depth noise std (mm) per depth bin: the residual of a least-squares plane through each
    non-overlapping ``patch`` x ``patch`` block that has depth everywhere and spans less than ``flat``
    mm (smooth surfaces; at 700 mm a 7-pixel block of the SR305 is 10 mm wide, so a torso's curvature
    adds nothing measurable), the median over the blocks of each bin.  Returns {bin_low: (sigma, blocks)}."""
    d = np.asarray(depth, dtype=np.float64)
    H, W = (d.shape[0] // patch) * patch, (d.shape[1] // patch) * patch
    blocks = d[:H, :W].reshape(H // patch, patch, W // patch, patch).transpose(0, 2, 1, 3).reshape(-1, patch * patch)
    ok = (blocks > 0).all(1) & (np.ptp(blocks, axis=1) < flat)
    b = blocks[ok]
    yy, xx = np.mgrid[0:patch, 0:patch]
    A = np.stack([xx.ravel(), yy.ravel(), np.ones(patch * patch)], 1)
    r = b - (b @ np.linalg.pinv(A).T) @ A.T
    sig = r.std(1) * np.sqrt(patch * patch / (patch * patch - 3))
    z = b.mean(1)
    out = {}
    for lo, hi in zip(bins[:-1], bins[1:]):
        m = (z >= lo) & (z < hi)
        if m.sum() >= 20:
            out[int(lo)] = (float(np.median(sig[m])), int(m.sum()))
    return out


def value_gaps(depth: np.ndarray, unit: float, lo: float, hi: float) -> float:
    """Median spacing, in multiples of ``unit`` mm, between consecutive distinct depth values in [lo, hi)."""
    v = np.unique(np.round(np.asarray(depth)[(depth >= lo) & (depth < hi)] / unit).astype(np.int64))
    return float(np.median(np.diff(v))) if len(v) > 2 else float("nan")


def summarise(depths, unit: float = 0.125) -> dict:
    """Pool the statistics over frames: the numbers the presets are calibrated to."""
    gw = [gap_widths(d) for d in depths]
    width = np.concatenate([g["width"] for g in gw])
    left = np.concatenate([g["near_left"] for g in gw])
    inv = np.concatenate([g["inv"] for g in gw])
    holes = [enclosed_holes(d) for d in depths]
    areas = np.concatenate([h["areas"] for h in holes])
    valid = sum(h["valid"] for h in holes)
    sig = {}
    for d in depths:
        for k, (s, n) in noise_sigma(d).items():
            sig.setdefault(k, []).append((s, n))
    big = inv > 2.5e-4  # hand-over-body jumps (e.g. 550 over 700 mm)
    hc = np.sum([hole_distance_counts(d) for d in depths], axis=0)  # (2, B)
    return dict(
        frames=len(depths),
        gap_count_per_frame=float(len(width) / len(depths)),
        gap_median_near_left=float(np.median(width[left])) if left.any() else None,
        gap_median_near_right=float(np.median(width[~left])) if (~left).any() else None,
        gap_median_near_left_big_jump=float(np.median(width[left & big])) if (left & big).any() else None,
        gap_median_near_right_big_jump=float(np.median(width[~left & big])) if (~left & big).any() else None,
        gap_share_near_left=float(left.mean()) if len(left) else None,
        silhouette_dropout=float(np.mean([silhouette_dropout(d) for d in depths])),
        near_band_silhouette_dropout=float(np.mean([silhouette_dropout(near_band(d)) for d in depths])),
        holes_per_1e4_valid=float(len(areas) / valid * 1e4),
        hole_area_median=float(np.median(areas)) if len(areas) else None,
        hole_area_p90=float(np.percentile(areas, 90)) if len(areas) else None,
        holes_per_1e4_by_silhouette_distance={f"{lo}-{hi}px": float(h / max(v, 1) * 1e4) for lo, hi, h, v in
                                              zip(HOLE_BINS[:-1], HOLE_BINS[1:], hc[0], hc[1])},
        noise_sigma_mm={k: float(np.average([s for s, _ in v], weights=[n for _, n in v]))
                        for k, v in sorted(sig.items())},
        value_gap_units_500_700=float(np.nanmedian([value_gaps(d, unit, 500, 700) for d in depths])),
        value_gap_units_700_1000=float(np.nanmedian([value_gaps(d, unit, 700, 1000) for d in depths])),
    )


def read_sr305(folder: str | Path) -> list[np.ndarray]:
    from ..data.depth_io import read_depth

    return [read_depth(p, depth_unit_mm=0.124987) for p in sorted(Path(folder).glob("*.png"))]


def synthetic_frames(n: int, noise: str = "sr305", camera: str = "sr305", seed: int = 0) -> list[np.ndarray]:
    """n camera-scene renders of the fitted MSRA subject-1 motion, the hand 470-690 mm away (the SR305
    frames' range), body behind it, with the named noise preset."""
    import torch

    from .motion import subject1_motion
    from .noise import NoiseConfig
    from .scene import SceneConfig, render_scene

    rng = np.random.default_rng(seed)
    motion = torch.as_tensor(subject1_motion())
    cfg = SceneConfig.camera(camera, noise=NoiseConfig.preset(noise, camera))
    out = []
    for i in range(n):
        th = motion[int(rng.integers(len(motion)))].clone()
        th[:3] = torch.tensor([rng.uniform(-80, 80), rng.uniform(-80, 40), rng.uniform(470, 690)])
        out.append(render_scene(th, 1.0, config=cfg, seed=rng).depth)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("folder", nargs="?", help="folder of SR305 16-bit PNGs (0.124987 mm units)")
    p.add_argument("--synthetic", type=int, default=0, help="measure this many camera-scene renders instead")
    p.add_argument("--noise", default="sr305", help="noise preset of the renders")
    p.add_argument("--camera", default="sr305")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    if a.synthetic:
        depths = synthetic_frames(a.synthetic, a.noise, a.camera, a.seed)
    elif a.folder:
        depths = read_sr305(a.folder)
    else:
        p.error("give a folder or --synthetic N")
    print(json.dumps(summarise(depths), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
