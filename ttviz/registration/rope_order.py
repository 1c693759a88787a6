"""A rope cloud read as one curve (the first part of `ttviz.registration.rope`'s registration).

`order_rope`: read a cloud as one curve. Beads by farthest-point sampling (radius 2 median neighbour spacings,
one Lloyd step), then a beam search for the open path through the beads that is short and turns little, keeping
one state per head bead (direction continuity carries the path straight through a self-crossing, where the
nearest bead often belongs to the other strand; the per-head beam keeps a path round a loop alive against the
locally cheaper shortcut), started from the ends of the beads' minimum-spanning-tree diameter and its leaves;
gaps up to 5 bead spacings (occlusion, the voxel filter) are bridged at a price. A short 2-opt pass and dropping
sparse beads the path detours to keep the arc length honest. Each point gets the fraction of its projection onto
the path segments beside its own bead, past the end beads included. The sampling, beam search and 2-opt run
as numba kernels (`_rope_kernels`) that tests pin bit for bit to the plain code here, which runs where numba
cannot compile. `order_from_nodes`: the exact order of a cloud whose rope nodes are known (library entries).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from types import ModuleType

import numpy as np
from scipy.sparse.csgraph import minimum_spanning_tree, shortest_path
from scipy.spatial import cKDTree

from ttviz.errors import InvalidInputError
from ttviz.geometry import arc_fractions, check_points, cumulative_arclength, polyline_length
from ttviz.registration.fast import rope_kernels

# Fewest points a cloud needs to be read as a curve.
MIN_POINTS = 10
# Bead radius in median nearest-neighbour spacings; path links and bridged gaps in median bead spacings.
_BEAD_RADIUS = 2.0
_LINK = 2.0
_GAP = 5.0
# Beam search: states kept, children per state, price of a unit turn (1 − cos) relative to one bead spacing, of a
# bridged gap and of each bead left off the path.
_BEAM = 8
_STARTS = 4
_BRANCH = 3
_TURN = 3.0
_GAP_PRICE = 2.0
_MISS_PRICE = 10.0
# Longest stretch of beads `_untangle` may reverse; detour (in bead spacings) that takes a bead off the path.
_WINDOW = 4
_DETOUR = 0.6
# Fraction of beads the path may leave off for the cloud to count as one rope.
MAX_MISSED = 0.1


class RopeShapeError(InvalidInputError):
    """A cloud cannot be read as one curve (too few points, separate pieces, lengths that do not match)."""


@dataclass(frozen=True, eq=False)
class RopeOrder:
    """A cloud read as one curve. beads (K,3) ordered end to end; fraction (N,) in [0, 1] per point; length: the
    rope's length along the bead path, out to the points past its end beads; missed: beads the path left off
    (their points are projected onto the nearest segment); bead_fraction (K,): each bead's fraction; exact: from
    the rope's nodes (`order_from_nodes`), not read off the cloud."""

    beads: np.ndarray
    fraction: np.ndarray
    length: float
    missed: int
    bead_fraction: np.ndarray
    exact: bool = False


def _beads(points: np.ndarray, radius: float, kernels: ModuleType | None) -> tuple[np.ndarray, np.ndarray]:
    """(K,3) bead centres covering the (N,3) points within radius, and each point's bead (N,)."""
    first = int(np.argmax(np.linalg.norm(points - points.mean(axis=0), axis=1)))
    if kernels is not None:
        seeds = kernels.farthest_seeds(np.ascontiguousarray(points), first, radius)
    else:
        seeds = [first]
        dist = np.linalg.norm(points - points[first], axis=1)
        while dist.max() > radius:
            k = int(np.argmax(dist))
            seeds.append(k)
            np.minimum(dist, np.linalg.norm(points - points[k], axis=1), out=dist)
    label = cKDTree(points[seeds]).query(points)[1]
    counts = np.bincount(label, minlength=len(seeds))
    sums = np.zeros((len(seeds), 3))
    np.add.at(sums, label, points)
    owned = counts > 0  # a seed duplicating another point may own nothing
    centres = sums[owned] / counts[owned, None]
    return centres, cKDTree(centres).query(points)[1]


def _links(beads: np.ndarray, dist: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The beam search's graph over (K,3) beads with distances (K,K): reach (K,K) bool, link price (K,K) and
    unit[i, j] (K,K,3), the direction i -> j."""
    reach = dist < _GAP * spacing
    np.fill_diagonal(reach, False)
    link_price = dist / spacing + np.where(dist > _LINK * spacing, _GAP_PRICE, 0.0)
    unit = (beads[None] - beads[:, None]) / np.maximum(dist, 1e-300)[..., None]
    return reach, link_price, unit


def _starts(dist: np.ndarray) -> list[int]:
    """Up to `_STARTS` beads to start the beam search from, of the beads' (K,K) distances: the ends of their
    minimum spanning tree's longest path, then its leaves."""
    tree = minimum_spanning_tree(dist).toarray()
    tree = tree + tree.T
    hops = shortest_path(tree, directed=False)
    a, b = np.unravel_index(np.argmax(hops), hops.shape)
    leaves = np.flatnonzero((tree > 0).sum(axis=1) == 1)
    return list(dict.fromkeys([int(a), int(b), *leaves.tolist()]))[:_STARTS]


def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a (..., 3) · b (3,) summed in plain order (BLAS kernels round differently), as the compiled kernels sum."""
    return a[..., 0] * b[0] + a[..., 1] * b[1] + a[..., 2] * b[2]


def _trace(beads: np.ndarray, dist: np.ndarray, spacing: float, kernels: ModuleType | None) -> Sequence[int]:
    """Bead indices of the cheapest open path found by beam search over (K,3) beads with distances dist (K,K) and
    median spacing; the compiled `trace` where there is one (this plain code is its reference)."""
    reach, link_price, unit = _links(beads, dist, spacing)
    if kernels is not None:
        return kernels.trace(beads, dist, reach, link_price, unit, _STARTS, _BEAM, _BRANCH, _TURN, _MISS_PRICE)
    k = len(beads)
    starts = _starts(dist)
    best: tuple[float, list[int]] = (np.inf, [starts[0]])
    for start in starts:
        visited = np.zeros(k, dtype=bool)
        visited[start] = True
        beam: list[tuple[float, list[int], np.ndarray]] = [(0.0, [start], visited)]
        while beam:
            children = []
            for price, path, seen in beam:
                head = path[-1]
                cand = np.flatnonzero(reach[head] & ~seen)
                if len(cand) == 0:
                    total = price + _MISS_PRICE * float(np.count_nonzero(~seen))
                    if total < best[0]:
                        best = (total, path)
                    continue
                step = link_price[head, cand]
                if len(path) > 1:
                    # Heading over the last two links: one jittery bead does not turn the path.
                    heading = beads[head] - beads[path[max(len(path) - 3, 0)]]
                    heading /= np.sqrt(_dot3(heading, heading))
                    step = step + _TURN * (1.0 - _dot3(unit[head, cand], heading))
                for j in np.argsort(step, kind="stable")[:_BRANCH]:
                    now = seen.copy()
                    now[cand[j]] = True
                    children.append((price + float(step[j]), [*path, int(cand[j])], now))
            children.sort(key=lambda c: c[0])
            # One state per head bead: near-duplicates of the locally cheapest path would crowd out a path that
            # is dearer now (round a loop) but not doomed to leave beads off later.
            unique: dict[int, tuple[float, list[int], np.ndarray]] = {}
            for child in children:
                unique.setdefault(child[1][-1], child)
            beam = list(unique.values())[:_BEAM]
    return best[1]


def _untangle(
    dist: np.ndarray, path: Sequence[int], spacing: float, sparse: np.ndarray, kernels: ModuleType | None
) -> Sequence[int]:
    """The path with short stretches reversed while that shortens it (2-opt within `_WINDOW` beads: the beam takes
    two beads side by side across the rope in either order), then without the sparse beads (K,) bool it detours to
    by more than `_DETOUR` spacings (stray points beside the rope): both would inflate the arc length. dist (K,K):
    bead distances; the compiled `untangle` where there is one."""
    if kernels is not None:
        return kernels.untangle(dist, np.asarray(path), sparse, spacing, _WINDOW, _DETOUR)
    p = list(path)
    improved = True
    while improved:
        improved = False
        for i in range(1, len(p) - 1):
            for j in range(i + 1, min(i + _WINDOW, len(p) - 1)):
                if dist[p[i - 1], p[j]] + dist[p[i], p[j + 1]] < dist[p[i - 1], p[i]] + dist[p[j], p[j + 1]] - 1e-12:
                    p[i : j + 1] = p[i : j + 1][::-1]
                    improved = True
    keep = [p[0]]
    for i in range(1, len(p) - 1):
        a, b, c = keep[-1], p[i], p[i + 1]
        if not sparse[b] or dist[a, b] + dist[b, c] - dist[a, c] <= _DETOUR * spacing:
            keep.append(b)
    keep.append(p[-1])
    return keep


def order_rope(points: np.ndarray, *, name: str = "points") -> RopeOrder:
    """Read an (N,3) cloud as one curve (see the module docstring); RopeShapeError when it is not one."""
    pts = check_points(name, points)
    if len(pts) < MIN_POINTS:
        raise RopeShapeError(f"{name}: {len(pts)} points; a rope needs at least {MIN_POINTS} to be ordered")
    point_spacing = float(np.median(cKDTree(pts).query(pts, k=2)[0][:, 1]))
    if not point_spacing > 0:
        raise RopeShapeError(f"{name}: most points coincide; cannot read the cloud as a curve")
    kernels = rope_kernels()
    beads, label = _beads(pts, _BEAD_RADIUS * point_spacing, kernels)
    if len(beads) < 3:
        raise RopeShapeError(f"{name}: the cloud spans only {len(beads)} beads; too short to order as a rope")
    dist = np.linalg.norm(beads[:, None] - beads[None], axis=2)
    spacing = float(np.median(np.partition(dist + np.diag(np.full(len(beads), np.inf)), 1, axis=1)[:, 0]))
    path = _trace(beads, dist, spacing, kernels)
    missed = len(beads) - len(path)
    if missed > MAX_MISSED * len(beads):
        raise RopeShapeError(
            f"{name}: not one curve: the rope path reaches {len(path)} of {len(beads)} beads "
            f"(separate pieces, or a gap wider than {_GAP:g} bead spacings)"
        )
    counts = np.bincount(label, minlength=len(beads))
    path = _untangle(dist, path, spacing, counts < 0.5 * np.median(counts), kernels)
    ordered = beads[path]
    seg = np.diff(ordered, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    # Each point is projected onto the two segments beside its own bead (not the nearest segment overall: at a
    # crossing that may belong to the other strand); points of beads off the path onto every segment.
    position = np.full(len(beads), -1)
    position[path] = np.arange(len(path))
    pos = position[label]
    on = pos >= 0
    cands = np.where(on[:, None], np.stack([pos - 1, pos], axis=1), -1)
    cands = np.clip(cands, 0, len(seg) - 1)
    rel = pts[:, None, :] - ordered[cands]
    # Past the end beads the projection runs on (beads sit inside the rope's ends, their points beyond them).
    lo = np.where(cands == 0, -np.inf, 0.0)
    hi = np.where(cands == len(seg) - 1, np.inf, 1.0)
    t = np.clip(np.einsum("nkd,nkd->nk", rel, seg[cands]) / np.maximum(seg_len[cands] ** 2, 1e-300), lo, hi)
    d2 = np.sum((rel - t[..., None] * seg[cands]) ** 2, axis=2)
    pick = np.argmin(d2, axis=1)
    rows = np.arange(len(pts))
    s = cum[cands[rows, pick]] + t[rows, pick] * seg_len[cands[rows, pick]]
    if not np.all(on):
        off = ~on
        rel = pts[off, None, :] - ordered[None, :-1]
        t_all = np.clip(np.einsum("nkd,kd->nk", rel, seg) / np.maximum(seg_len**2, 1e-300), 0.0, 1.0)
        d2_all = np.sum((rel - t_all[..., None] * seg[None]) ** 2, axis=2)
        k = np.argmin(d2_all, axis=1)
        s[off] = cum[k] + t_all[np.arange(len(k)), k] * seg_len[k]
    length = float(s.max() - s.min())
    fraction = (s - s.min()) / length
    bead_fraction = (cum - s.min()) / length
    for arr in (ordered, fraction, bead_fraction):
        arr.flags.writeable = False
    return RopeOrder(beads=ordered, fraction=fraction, length=length, missed=missed, bead_fraction=bead_fraction)


def order_from_nodes(points: np.ndarray, nodes: np.ndarray, *, name: str = "points") -> RopeOrder:
    """The order of an (N,3) cloud of a rope whose (V,3) nodes are known (a library entry): exact fractions."""
    pts = check_points(name, points)
    nd = check_points(f"{name} nodes", nodes, min_points=2)
    length = polyline_length(nd)
    if not length > 0:
        raise InvalidInputError(f"{name} nodes: the rope has zero length")
    fraction = arc_fractions(pts, nd)
    beads = nd.copy()
    bead_fraction = cumulative_arclength(nd) / length
    for arr in (beads, fraction, bead_fraction):
        arr.flags.writeable = False
    return RopeOrder(beads=beads, fraction=fraction, length=length, missed=0, bead_fraction=bead_fraction, exact=True)
