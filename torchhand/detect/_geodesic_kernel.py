"""Single-source shortest paths over the finger detector's pixel graph (``fingers._geodesic``), compiled.

scipy's ``csgraph.dijkstra`` spends ~22 us validating and converting its input before any work, and the
detector runs seven searches per frame over ~1,500 nodes, most of them stopped early by a distance
limit (then the validation is most of the call).  This is the same algorithm on the same CSR arrays,
with an indexed binary heap instead of scipy's Fibonacci heap.  The
distances are bitwise scipy's: each final distance is the minimum of ``dist[u] + w(u, v)`` over the
neighbours settled before v (a neighbour settled later cannot be smaller, weights being positive), so it
does not depend on the heap or on the order of ties; a test holds the two together.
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
