"""Compiled (numba) kernels of `ttviz.registration.rope_order`'s curve reading, loaded there with a fallback.

Each kernel reproduces its plain Python counterpart in rope_order.py bit for bit: the same float64 operations in the
same order (no fast-math, no BLAS) and the same tie-breaking (stable sorts, first maximum, first state per head bead).
`trace` also reproduces the scipy calls that pick the beam search's starts. scipy's Kruskal takes the dense graph's
entries (those > 1e-8) in row-major order, stably sorted by weight, so among equal weights edge {i, j}, i < j, ranks
by (i, j); under that strict order the minimum spanning forest is unique, and Prim's algorithm comparing edges by
(weight, i, j) finds it without a sort. Path lengths through the tree are summed outward from each source, as
Dijkstra sums them, or by Floyd–Warshall where scipy's `shortest_path` picks that (graphs denser than a quarter).
Arrays only, no lists or library sorts: they would take seconds to compile. The tuning constants stay in rope.py.
"""

from __future__ import annotations

import numpy as np

from ttviz.registration.fast import njit_cached

# scipy masks dense-graph entries within this of 0 (np.ma.masked_values' atol): they are not edges.
_NULL_TOL = 1e-8


@njit_cached()
def _norm(points, i, j):
    """‖points[i] − points[j]‖ summed as np.linalg.norm sums three squares."""
    dx = points[i, 0] - points[j, 0]
    dy = points[i, 1] - points[j, 1]
    dz = points[i, 2] - points[j, 2]
    return np.sqrt(dx * dx + dy * dy + dz * dz)


@njit_cached()
def farthest_seeds(points, first, radius):
    """(S,) indices of farthest-point seeds of the (N,3) points from point first until all lie within radius."""
    n = points.shape[0]
    dist = np.empty(n)
    for i in range(n):
        dist[i] = _norm(points, i, first)
    seeds = np.empty(n, np.int64)
    seeds[0] = first
    count = 1
    while True:
        k = 0
        for i in range(1, n):  # first maximum, as np.argmax
            if dist[i] > dist[k]:
                k = i
        if not dist[k] > radius:
            return seeds[:count].copy()
        seeds[count] = k
        count += 1
        for i in range(n):
            d = _norm(points, i, k)
            if d < dist[i]:
                dist[i] = d


@njit_cached()
def _before(w, i, j, w_best, i_best, j_best):
    """Edge (w, i, j) ranks before edge (w_best, i_best, j_best), i <= j: by weight, then row, then column."""
    return w < w_best or (w == w_best and (i < i_best or (i == i_best and j < j_best)))


@njit_cached()
def _spanning_tree(dist):
    """(K,K) symmetric weights (0: no edge) of the minimum spanning forest of the (K,K) distances, as scipy's."""
    k = dist.shape[0]
    tree = np.zeros((k, k))
    joined = np.zeros(k, np.bool_)
    # Each bead's cheapest edge {lo, hi} to the growing tree; none yet: (inf, u, u), the lowest index first.
    weight, lo, hi = np.full(k, np.inf), np.arange(k), np.arange(k)
    for _ in range(k):
        v = -1
        for u in range(k):
            if not joined[u] and (v < 0 or _before(weight[u], lo[u], hi[u], weight[v], lo[v], hi[v])):
                v = u
        joined[v] = True
        if lo[v] != hi[v]:
            tree[lo[v], hi[v]] = tree[hi[v], lo[v]] = weight[v]
        for u in range(k):
            w = dist[v, u]
            if not joined[u] and w > _NULL_TOL and _before(w, min(u, v), max(u, v), weight[u], lo[u], hi[u]):
                weight[u], lo[u], hi[u] = w, min(u, v), max(u, v)
    return tree


@njit_cached()
def _tree_lengths(tree):
    """(K,K) path lengths through the tree (inf between pieces), summed in the order scipy's `shortest_path` sums."""
    k = tree.shape[0]
    edges = 0
    for i in range(k):
        for j in range(k):
            edges += tree[i, j] > 0
    out = np.full((k, k), np.inf)
    if edges < k * k / 4:  # scipy's Dijkstra: outward from each source, each bead once through its parent
        stack = np.empty(k, np.int64)
        for s in range(k):
            out[s, s] = 0.0
            stack[0] = s
            top = 1
            while top > 0:
                top -= 1
                u = stack[top]
                for v in range(k):
                    if tree[u, v] > 0 and out[s, v] == np.inf:
                        out[s, v] = out[s, u] + tree[u, v]
                        stack[top] = v
                        top += 1
        return out
    for i in range(k):  # scipy's Floyd–Warshall
        for j in range(k):
            if tree[i, j] > 0:
                out[i, j] = tree[i, j]
        out[i, i] = 0.0
    for m in range(k):
        for i in range(k):
            if out[i, m] == np.inf:
                continue
            for j in range(k):
                via = out[i, m] + out[m, j]
                if via < out[i, j]:
                    out[i, j] = via
    return out


@njit_cached()
def _starts(dist, count):
    """(≤ count,) start beads: the ends of the spanning tree's longest path, then its leaves in index order."""
    k = dist.shape[0]
    tree = _spanning_tree(dist)
    lengths = _tree_lengths(tree)
    flat = 0
    for i in range(k * k):  # first maximum of the flattened matrix, as np.argmax
        if lengths[i // k, i % k] > lengths[flat // k, flat % k]:
            flat = i
    starts = np.empty(k + 1, np.int64)
    starts[0], starts[1] = flat // k, flat % k
    n = 1 if starts[1] == starts[0] else 2
    for i in range(k):
        degree = 0
        for j in range(k):
            degree += tree[i, j] > 0
        if degree == 1 and i != starts[0] and i != starts[1]:
            starts[n] = i
            n += 1
    return starts[: min(n, count)].copy()


@njit_cached()
def _head(values, n, count, out):
    """Write into out the indices of the count smallest of values[:n], in order, the first index first among equal
    values (the head of a stable argsort); returns how many (count, or n when fewer)."""
    size = 0
    for i in range(n):
        at = size
        while at > 0 and values[out[at - 1]] > values[i]:
            at -= 1
        if at < count:
            for r in range(min(size, count - 1), at, -1):
                out[r] = out[r - 1]
            out[at] = i
            size = min(size + 1, count)
    return size


@njit_cached()
def trace(beads, dist, reach, link_price, unit, n_starts, beam, branch, turn, miss_price):
    """(P,) bead indices of the cheapest open path the beam search finds: rope.py's `_trace`, bit for bit.

    beads (K,3), dist (K,K), reach (K,K) bool, link_price (K,K), unit (K,K,3) as `_trace` builds them.
    """
    k = beads.shape[0]
    starts = _starts(dist, n_starts)
    best, best_length, best_price = np.empty(k, np.int64), 1, np.inf
    best[0] = starts[0]
    paths, seen, prices = np.empty((beam, k), np.int64), np.empty((beam, k), np.bool_), np.empty(beam)
    new_paths, new_seen, new_prices = np.empty_like(paths), np.empty_like(seen), np.empty_like(prices)
    wide = beam * branch
    parent, bead, child_price = np.empty(wide, np.int64), np.empty(wide, np.int64), np.empty(wide)
    cand, step, taken = np.empty(k, np.int64), np.empty(k), np.empty(k, np.bool_)
    best_steps, order = np.empty(branch, np.int64), np.empty(wide, np.int64)
    h0 = h1 = h2 = 0.0
    for start in starts:
        paths[0, 0] = start
        for j in range(k):
            seen[0, j] = j == start
        prices[0] = 0.0
        width, length = 1, 1
        while width > 0:
            children = 0
            for b in range(width):
                head = paths[b, length - 1]
                n_cand = 0
                for j in range(k):
                    if reach[head, j] and not seen[b, j]:
                        cand[n_cand] = j
                        n_cand += 1
                if n_cand == 0:
                    total = prices[b] + miss_price * float(k - length)
                    if total < best_price:
                        best_price, best_length = total, length
                        for r in range(length):
                            best[r] = paths[b, r]
                    continue
                if length > 1:
                    back = paths[b, max(length - 3, 0)]
                    norm = _norm(beads, head, back)
                    h0 = (beads[head, 0] - beads[back, 0]) / norm
                    h1 = (beads[head, 1] - beads[back, 1]) / norm
                    h2 = (beads[head, 2] - beads[back, 2]) / norm
                for c in range(n_cand):
                    j = cand[c]
                    step[c] = link_price[head, j]
                    if length > 1:
                        cos = unit[head, j, 0] * h0 + unit[head, j, 1] * h1 + unit[head, j, 2] * h2
                        step[c] = step[c] + turn * (1.0 - cos)
                for r in range(_head(step, n_cand, branch, best_steps)):
                    parent[children] = b
                    bead[children] = cand[best_steps[r]]
                    child_price[children] = prices[b] + step[best_steps[r]]
                    children += 1
            _head(child_price, children, children, order)
            for j in range(k):
                taken[j] = False
            width = 0
            for r in range(children):
                c = order[r]
                if taken[bead[c]]:
                    continue
                taken[bead[c]] = True
                for j in range(length):
                    new_paths[width, j] = paths[parent[c], j]
                new_paths[width, length] = bead[c]
                for j in range(k):
                    new_seen[width, j] = seen[parent[c], j]
                new_seen[width, bead[c]] = True
                new_prices[width] = child_price[c]
                width += 1
                if width == beam:
                    break
            paths, new_paths = new_paths, paths
            seen, new_seen = new_seen, seen
            prices, new_prices = new_prices, prices
            length += 1
    return best[:best_length].copy()


@njit_cached()
def untangle(dist, path, sparse, spacing, window, detour):
    """(P',) rope.py's `_untangle` of the (P,) path over the (K,K) bead distances, bit for bit."""
    p = path.copy()
    n = p.shape[0]
    improved = True
    while improved:
        improved = False
        for i in range(1, n - 1):
            for j in range(i + 1, min(i + window, n - 1)):
                if dist[p[i - 1], p[j]] + dist[p[i], p[j + 1]] < dist[p[i - 1], p[i]] + dist[p[j], p[j + 1]] - 1e-12:
                    for r in range((j - i + 1) // 2):  # reverse p[i..j]
                        p[i + r], p[j - r] = p[j - r], p[i + r]
                    improved = True
    keep = np.empty(n, np.int64)
    keep[0] = p[0]
    kept = 1
    for i in range(1, n - 1):
        a, b, c = keep[kept - 1], p[i], p[i + 1]
        if not sparse[b] or dist[a, b] + dist[b, c] - dist[a, c] <= detour * spacing:
            keep[kept] = b
            kept += 1
    keep[kept] = p[n - 1]
    return keep[: kept + 1].copy()


def warm_up() -> None:
    """Compile (or load from the cache) every kernel, for the argument types rope.py passes, on a toy rope."""
    beads = np.zeros((4, 3))
    beads[:, 0] = np.arange(4.0)
    dist = np.abs(beads[:, None, 0] - beads[None, :, 0])
    unit = np.zeros((4, 4, 3))
    unit[:, :, 0] = np.sign(beads[None, :, 0] - beads[:, None, 0])
    path = trace(beads, dist, (dist > 0) & (dist < 2.0), dist.copy(), unit, 4, 8, 3, 3.0, 10.0)
    untangle(dist, path, np.zeros(4, dtype=np.bool_), 1.0, 4, 0.6)
    farthest_seeds(beads, 0, 1.5)
