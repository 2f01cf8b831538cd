"""Pixel passes of ``observe`` as compiled loops (numba), each bitwise equal to the array or torch code it
replaces (tests/test_sensing.py holds them to it): the usable-depth copy, the segmentation's band and
component minima, the wrist cut, the hand's pixels and points, the exact distance transform and the
full-frame distance map.

Why: a 320 x 240 frame is 77k pixels; the array forms pass over it several times and allocate a
full-frame temporary per step (the wrist cut: three float64 frames).  The distance transform and the
full-frame map are slower alone in a loop over one frame than OpenCV's and numpy's, but make the whole
``observe`` faster inside the tracker, where OpenCV's worker threads and numpy's temporaries cost more
than in a tight loop.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def apply_cut(d, a, b, threshold):
    """In place: zero d[v, u] (float32) where d * (b[v] + a[u]) > threshold, in float64 as numpy's
    ``d * (b[:, None] + a[None, :]) > threshold`` (observation._apply_cut)."""
    h, w = d.shape
    for v in range(h):
        bv = b[v]
        for u in range(w):
            if np.float64(d[v, u]) * (bv + a[u]) > threshold:
                d[v, u] = 0.0
    return d


@njit(cache=True, nogil=True)
def distance_to_mask(mask):
    """Exact Euclidean distance (px, float32) of every pixel of ``mask`` (h, w) bool to the nearest True
    pixel: OpenCV's DIST_MASK_PRECISE transform of ~mask with its squared distances snapped to integers
    (observation._distance_px).  Felzenszwalb-Huttenlocher: a column pass, then per row the lower
    envelope of parabolas, all in integers; sqrt of the integer in float32."""
    h, w = mask.shape
    big = (h + w) * (h + w)  # beyond any squared distance in the image
    g = np.empty((h, w), np.int64)  # squared vertical distance to the nearest True of the column
    for u in range(w):
        last = -1
        for v in range(h):
            if mask[v, u]:
                last = v
            g[v, u] = (v - last) ** 2 if last >= 0 else big
        last = -1
        for v in range(h - 1, -1, -1):
            if mask[v, u]:
                last = v
            if last >= 0 and (last - v) ** 2 < g[v, u]:
                g[v, u] = (last - v) ** 2
    out = np.empty((h, w), np.float32)
    site = np.empty(w, np.int64)  # parabola apexes of the envelope
    start = np.empty(w + 1, np.float64)  # where each takes over
    for v in range(h):
        k = -1
        for q in range(w):
            fq = g[v, q]
            if fq >= big:
                continue
            s = -np.inf  # where q's parabola passes the envelope's last one (none yet: everywhere)
            while k >= 0:
                p = site[k]
                s = ((fq + q * q) - (g[v, p] + p * p)) / (2.0 * (q - p))
                if s > start[k]:
                    break
                k -= 1  # never below 0: start[0] is -inf
            k += 1
            site[k] = q
            start[k] = s
        j = 0
        for u in range(w):
            while j < k and start[j + 1] < u:
                j += 1
            p = site[j]
            out[v, u] = math.sqrt((u - p) ** 2 + g[v, p])
    return out


@njit(cache=True, nogil=True)
def full_frame_distance(crop, u0, v0, u1, v1, height, width, mm_per_px):
    """observation._full_frame_distance's map (height, width) float32 from the crop's map (px, float32),
    in its float32 operations: (edge value + sqrt(dv^2 + du^2)) * mm_per_px."""
    out = np.empty((height, width), np.float32)
    scale = np.float32(mm_per_px)
    for v in range(height):
        vc = min(max(v, v0), v1 - 1)
        dv = np.float32(v - vc)
        for u in range(width):
            uc = min(max(u, u0), u1 - 1)
            du = np.float32(u - uc)
            ring = np.float32(np.sqrt(np.float32(dv * dv + du * du)))
            out[v, u] = np.float32(crop[vc - v0, uc - u0] + ring) * scale
    return out


@njit(cache=True, nogil=True)
def hand_pixels(d, m, u0, v0, cx, cy, fx, fy):
    """The hand pixels of a cleaned crop: depth d (h, w) float32 and mask m (h, w) bool, the crop at
    (u0, v0) of a camera (cx, cy, fx, fy).  Returns (mask & (d > 0), d * mask, points (P, 3) float32
    back-projected in row-major pixel order, their depths (P,)), in the float32 operations of the torch
    code it replaced (``Camera.backproject`` of ``torch.nonzero``'s pixels)."""
    h, w = d.shape
    mask = np.empty((h, w), np.bool_)
    depth = np.empty((h, w), np.float32)
    n = 0
    for v in range(h):
        for u in range(w):
            keep = m[v, u] and d[v, u] > 0
            mask[v, u] = keep
            depth[v, u] = d[v, u] if keep else np.float32(0.0)
            n += keep
    points = np.empty((n, 3), np.float32)
    z = np.empty(n, np.float32)
    cx32, cy32, fx32, fy32 = np.float32(cx), np.float32(cy), np.float32(fx), np.float32(fy)
    i = 0
    for v in range(h):
        y = np.float32(v) + np.float32(v0)
        for u in range(w):
            if mask[v, u]:
                x = np.float32(u) + np.float32(u0)
                zz = depth[v, u]
                points[i, 0] = (x - cx32) * zz / fx32
                points[i, 1] = (y - cy32) * zz / fy32
                points[i, 2] = zz
                z[i] = zz
                i += 1
    return mask, depth, points, z


@njit(cache=True, nogil=True)
def usable_depth(depth):
    """A float32 copy of ``depth`` (any real dtype) with every unusable value (NaN, inf, negative) set to
    0, in one pass: numpy's ``astype(float32)`` and ``d[~((d >= 0) & (d < inf))] = 0`` (as_depth_array)."""
    h, w = depth.shape
    d = np.empty((h, w), np.float32)
    for v in range(h):
        for u in range(w):
            x = np.float32(depth[v, u])
            d[v, u] = x if (x >= 0 and x < np.inf) else np.float32(0.0)
    return d


@njit(cache=True, nogil=True)
def positive_values(d):
    """d's values > 0 (float32, row-major order): ``d[d > 0]`` (observation._nearest_component)."""
    h, w = d.shape
    out = np.empty(h * w, np.float32)
    n = 0
    for v in range(h):
        for u in range(w):
            if d[v, u] > 0:
                out[n] = d[v, u]
                n += 1
    return out[:n].copy()


@njit(cache=True, nogil=True)
def depth_band(d, far):
    """The pixels with 0 < d <= far (far float32, as numpy compared the float32 frame with it), as a
    uint8 0/1 image, and their bounding box (r0, r1, c0, c1), exclusive; r0 = r1 = 0 when there are none."""
    h, w = d.shape
    band = np.zeros((h, w), np.uint8)
    r0, r1, c0, c1 = h, 0, w, 0
    for v in range(h):
        for u in range(w):
            x = d[v, u]
            if x > 0 and x <= far:
                band[v, u] = 1
                r0, r1 = min(r0, v), max(r1, v + 1)
                c0, c1 = min(c0, u), max(c1, u + 1)
    if r1 == 0:
        r0 = c0 = 0
    return band, r0, r1, c0, c1


@njit(cache=True, nogil=True)
def label_minima(labels, d, n):
    """The smallest d (float32) of each of the n labels of ``labels`` (int32, the same shape as d): one
    pass instead of ``d[labels == i].min()`` per label; inf for a label with no pixel."""
    out = np.full(n, np.inf, np.float32)
    h, w = d.shape
    for v in range(h):
        for u in range(w):
            i = labels[v, u]
            if d[v, u] < out[i]:
                out[i] = d[v, u]
    return out
