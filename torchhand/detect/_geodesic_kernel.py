"""The finger detector's compiled loops (numba), each bitwise the code it replaced (tests/test_detect.py):
the low-resolution hand from OpenCV's block means (``fingers._downsample``), single-source shortest
paths over the pixel graph (``fingers._geodesic``), the mask metric's graph (``fingers._graph``), the
segment growth test (``fingers._grow_segment``), the XY rounds' segment selection, trim, extent and
claim (``fingers._detect_xy``), the Z detector's choice of tips (``fingers._detect_z``) and the palm
split (``fingers.detect_fingers``).

Shortest paths: scipy's ``csgraph.dijkstra`` spends ~22 us validating and converting its input before any
work, and the detector runs seven searches per frame over ~1,500 nodes, most of them stopped early by a
distance limit (then the validation is most of the call). This is the same algorithm on the same CSR
arrays, with an indexed binary heap instead of scipy's Fibonacci heap. The distances are bitwise scipy's:
each final distance is the minimum of ``dist[u] + w(u, v)`` over the neighbours settled before v (a
neighbour settled later cannot be smaller, weights being positive), so it does not depend on the heap or
on the order of ties; a test holds the two together.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def dijkstra(indptr, indices, data, src, limit):
    """Distances (n,) float64 from node ``src`` over a directed CSR graph with positive weights; inf where
    the distance exceeds ``limit`` or the node is unreachable (scipy's ``dijkstra(..., limit=)``).

    An indexed binary heap of nodes keyed by ``dist`` (decrease-key moves a node up in place): at most n
    entries, against one per relaxed edge for a heap that leaves stale entries behind (64 vs 120 us for
    a full search over 1,272 nodes)."""
    n = indptr.shape[0] - 1
    dist = np.full(n, np.inf)
    pos = np.full(n, -1, np.int64)  # heap slot; -1 never queued, -2 settled
    heap = np.empty(n, np.int64)
    dist[src] = 0.0
    heap[0], pos[src], size = src, 0, 1
    while size > 0:
        u = heap[0]
        pos[u] = -2
        size -= 1
        if size > 0:  # the last entry sifts down from the root
            last, key, i = heap[size], dist[heap[size]], 0
            while True:
                c = 2 * i + 1
                if c >= size:
                    break
                if c + 1 < size and dist[heap[c + 1]] < dist[heap[c]]:
                    c += 1
                if dist[heap[c]] >= key:
                    break
                heap[i] = heap[c]
                pos[heap[i]] = i
                i = c
            heap[i], pos[last] = last, i
        d = dist[u]
        for j in range(indptr[u], indptr[u + 1]):
            v = indices[j]
            if pos[v] == -2:
                continue
            nd = d + data[j]
            if nd < dist[v] and nd <= limit:
                dist[v] = nd
                i = pos[v]
                if i == -1:
                    i, size = size, size + 1
                while i > 0:  # sift up
                    p = (i - 1) >> 1
                    if dist[heap[p]] <= nd:
                        break
                    heap[i] = heap[p]
                    pos[heap[i]] = i
                    i = p
                heap[i], pos[v] = v, i
    return dist


@njit(cache=True, nogil=True)
def mask_graph(mask, depth, steps, step):
    """``fingers._graph`` for the mask metric, compiled: the 8-connected graph of mask (h, w) bool, the
    edge to neighbour k (offset steps[k] = (dv, du)) of length step[k] * (z + z_k) + 1e-3 (float32 sum,
    float64 product, as the array form).  Returns (indptr (n + 1,) int32, indices (E,)
    int32, data (E,) float64, node index (h, w) int32 (-1 off the mask), flat pixel ids (n,) int64)."""
    h, w = mask.shape
    ids = np.full((h, w), -1, np.int32)
    n = 0
    for v in range(h):
        for u in range(w):
            if mask[v, u]:
                ids[v, u] = n
                n += 1
    flat = np.empty(n, np.int64)
    indptr = np.zeros(n + 1, np.int32)
    indices = np.empty(8 * n, np.int32)
    data = np.empty(8 * n)
    e = 0
    for v in range(h):
        for u in range(w):
            i = ids[v, u]
            if i < 0:
                continue
            flat[i] = v * w + u
            z = depth[v, u]
            for k in range(8):
                vv, uu = v + steps[k, 0], u + steps[k, 1]
                if vv < 0 or vv >= h or uu < 0 or uu >= w:
                    continue
                j = ids[vv, uu]
                if j < 0:
                    continue
                indices[e] = j
                data[e] = step[k] * np.float64(np.float32(z + depth[vv, uu])) + 1e-3
                e += 1
            indptr[i + 1] = e
    return indptr, indices[:e].copy(), data[:e].copy(), ids, flat


@njit(cache=True, nogil=True)
def first_wide(gk, area, step, nb, nband, width_mm):
    """The growth test of ``fingers._grow_segment``, compiled: with hist[i] the area (float64, summed in
    node order as ``np.bincount``) of the nodes at geodesic distance in [i step, (i + 1) step), i < nb,
    the first r in [nband, nb] whose window hist[r - nband : r] averages wider than ``width_mm`` per mm
    (window nband step mm long), or -1."""
    hist = np.zeros(nb)
    for i in range(gk.shape[0]):
        if gk[i] < nb * step:
            hist[np.int64(gk[i] / step)] += area[i]
    cum = np.empty(nb + 1)
    cum[0] = 0.0
    acc = 0.0
    for i in range(nb):
        acc += hist[i]
        cum[i + 1] = acc
    for r in range(nband, nb + 1):
        if (cum[r] - cum[r - nband]) / (nband * step) > width_mm:
            return r
    return -1


@njit(cache=True, nogil=True)
def split_hand(full_mask, label, k, fu, fv, depth, nf, cx, cy, fx, fy):
    """The hand's full-resolution pixels split by the low-resolution label image (0 palm, i + 1 finger
    i): full_mask (H', W') bool of the crop at (fu, fv), label (H' // k, W' // k) int8, depth the whole
    frame.  Returns (finger pixels (Q, 2) int64 (u, v), finger i's rows starts[i]:starts[i + 1] in
    row-major order, palm points (M, 3) float64 back-projected as ((u - cx) z / fx, (v - cy) z /
    fy, z), palm mask of the frame).  ``fingers.detect_fingers``' palm stage, compiled."""
    H, W = full_mask.shape
    count = np.zeros(nf + 1, np.int64)
    for v in range(H):
        for u in range(W):
            if full_mask[v, u]:
                count[label[v // k, u // k]] += 1
    starts = np.zeros(nf + 1, np.int64)  # finger i: pix[starts[i] : starts[i + 1]]
    for i in range(1, nf + 1):
        starts[i] = starts[i - 1] + count[i]
    pix = np.empty((starts[nf], 2), np.int64)
    fill = starts[:nf].copy()
    points = np.empty((count[0], 3))
    palm = np.zeros(depth.shape, np.bool_)
    m = 0
    for v in range(H):
        for u in range(W):
            if not full_mask[v, u]:
                continue
            lab = label[v // k, u // k]
            uu, vv = u + fu, v + fv
            if lab == 0:
                z = np.float64(depth[vv, uu])
                points[m, 0] = (uu - cx) * z / fx
                points[m, 1] = (vv - cy) * z / fy
                points[m, 2] = z
                palm[vv, uu] = True
                m += 1
            else:
                j = fill[lab - 1]
                pix[j, 0], pix[j, 1] = uu, vv
                fill[lab - 1] = j + 1
    return pix, starts, points, palm


@njit(cache=True, nogil=True)
def segment_pixels(gk, cut, taken, max_overlap, tip_window):
    """The start of an XY round's segment test (``fingers._detect_xy``) in one pass: the segment's nodes
    are those with gk < cut; the segment is dropped (status 1) when fewer than 4 remain, or when more
    than ``max_overlap`` of them belong to an earlier finger (``taken``, bool (n,)).  Returns (status,
    idx the unclaimed nodes in node order, tip the nodes of idx with gk < tip_window); status 0 = go on.
    The array form it replaced: ``flatnonzero``, a mask, ``count_nonzero`` and two selections."""
    n = gk.shape[0]
    idx = np.empty(n, np.int64)
    size, kept = 0, 0
    for i in range(n):
        if gk[i] < cut:
            size += 1
            if not taken[i]:
                idx[kept] = i
                kept += 1
    empty = np.empty(0, np.int64)
    if size < 4 or (size - kept) / size > max_overlap or kept < 4:
        return 1, empty, empty
    tip = np.empty(kept, np.int64)
    nt = 0
    for j in range(kept):
        if gk[idx[j]] < tip_window:
            tip[nt] = idx[j]
            nt += 1
    return 0, idx[:kept].copy(), tip[:nt].copy()


@njit(cache=True, nogil=True)
def separated(points, min_dist, limit):
    """The Z detector's choice of tip candidates (``fingers._detect_z``): walk ``points`` (m, 3) float32 in
    order and keep each one farther than ``min_dist`` from every point kept so far, until ``limit`` are
    kept.  Returns (their indices, ambiguous).  The detector's test is ``np.linalg.norm(p - q) <
    min_dist`` in float32 (BLAS's rounding); this measures the float32 differences exactly in float64,
    which decides the same wherever the distance is not within 1e-5 relative of ``min_dist`` (float32's
    rounding of a 3-term sum and a root is below 1e-6).  ``ambiguous``: some pair fell inside that band,
    and the caller must decide with the detector's own test."""
    m = points.shape[0]
    kept = np.empty(min(m, max(limit, 0)), np.int64)
    nk = 0
    for i in range(m):
        if nk >= limit:
            break
        far = True
        for j in range(nk):
            s = 0.0
            for a in range(3):
                d = np.float64(points[i, a] - points[kept[j], a])
                s += d * d
            dist = np.sqrt(s)
            if abs(dist - min_dist) <= 1e-5 * min_dist:
                return kept[:nk].copy(), True
            if dist < min_dist:
                far = False
                break
        if far:
            kept[nk] = i
            nk += 1
    return kept[:nk].copy(), False


@njit(cache=True, nogil=True)
def near_axis(off, along, trim2):
    """The XY round's trim of a segment (``fingers._detect_xy``): off (n, 3) float32 offsets from the
    segment's mean, along (n,) float32 their projections on its axis, trim2 float32 -> (keep (n,) bool,
    whether all are kept), keep = |off|^2 - along^2 <= trim2, every operation in float32 in numpy's order
    (the squared norm summed left to right, as numpy reduces a row of three)."""
    n = off.shape[0]
    keep = np.empty(n, np.bool_)
    every = True
    for i in range(n):
        s = off[i, 0] * off[i, 0] + off[i, 1] * off[i, 1]
        s = s + off[i, 2] * off[i, 2]
        keep[i] = s - along[i] * along[i] <= trim2
        every &= keep[i]
    return keep, every


@njit(cache=True, nogil=True)
def segment_extent(gk, idx, area, half_width):
    """The segment's geodesic length and the areas its width is measured on (``fingers._detect_xy``):
    length = max gk[idx]; cap = min(half_width, length / 2) (the rounded tip, left out); returns (length,
    cap, the areas of the nodes of idx with gk >= cap, in idx order, for numpy to sum as before)."""
    length = -np.inf
    for j in range(idx.shape[0]):
        length = max(length, gk[idx[j]])
    cap = min(half_width, 0.5 * length)
    sel = np.empty(idx.shape[0], area.dtype)
    k = 0
    for j in range(idx.shape[0]):
        if gk[idx[j]] >= cap:
            sel[k] = area[idx[j]]
            k += 1
    return length, cap, sel[:k].copy()


@njit(cache=True, nogil=True)
def claim(taken, idx, flat, size):
    """An accepted segment's nodes: marks them in ``taken`` (n,) bool, in place, and returns the segment's
    mask over the crop's ``size`` low-resolution pixels (``flat``: the nodes' flat pixel ids)."""
    mask = np.zeros(size, np.bool_)
    for j in range(idx.shape[0]):
        taken[idx[j]] = True
        mask[flat[idx[j]]] = True
    return mask


@njit(cache=True, nogil=True)
def block_depth(total, frac, u0, v0, fx, fy):
    """The low-resolution hand from OpenCV's block means (``fingers._downsample``): total, frac (h, w)
    float32, the means of the depth and of the hand mask; u0 = ou - cx, v0 = ov - cy and fx, fy float32
    (the crop's origin and the low-resolution camera).  Returns (mask = frac >= 0.5, depth z = total /
    max(frac, 1e-6) on the mask and 0 off it, points (h, w, 3) = (x z, y z, z) with x = (u + u0) / fx),
    every operation in float32, as numpy did it with float32 arrays and Python scalars."""
    h, w = total.shape
    mask = np.empty((h, w), np.bool_)
    z = np.empty((h, w), np.float32)
    pts = np.empty((h, w, 3), np.float32)
    half, tiny = np.float32(0.5), np.float32(1e-6)
    for i in range(h):
        y = (np.float32(i) + v0) / fy
        for j in range(w):
            x = (np.float32(j) + u0) / fx
            m = frac[i, j] >= half
            d = total[i, j] / max(frac[i, j], tiny) if m else np.float32(0.0)
            mask[i, j], z[i, j] = m, d
            pts[i, j, 0], pts[i, j, 1], pts[i, j, 2] = x * d, y * d, d
    return mask, z, pts
