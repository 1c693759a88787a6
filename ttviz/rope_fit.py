"""A rope laid along a cloud: order the cloud's points along the curve, resample to the rope's vertex count.

Ordering (numpy only): a walk starts at a point whose neighbours all lie to one side (an end of the rope) and
repeatedly steps to the nearest unvisited point ahead, nearness discounted by the turn it takes, so at a
self-crossing it goes straight on instead of turning into the other strand; it may jump over the points the first
pass through a crossing already took. Points never reached (voxels beside the ones walked through) are dropped; a
cloud with points far from the walked path, or a path much shorter than the rope, is not one curve and is
rejected. The ordered points are smoothed with a 3-point moving average and resampled evenly in arc length. Where
the curve crosses itself in plan view, the strand lying higher in the cloud is lifted over the other so the
simulated rope starts with the crossing the scan shows; points lying a diameter above the table where the fit does
not cross itself (a knot's tangle the walk could not follow) reject the cloud rather than simulate a wrong rope.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ttviz.errors import InvalidInputError
from ttviz.geometry import check_points, polyline_length, resample_polyline


@dataclass(frozen=True)
class RopeFit:
    """order: (K,) indices of the cloud points the walk visited, along the rope. nodes: (V, 3) the rope's
    vertices. dropped: cloud points left out of the walk. crossings: where the rope crosses itself in plan view."""

    order: np.ndarray
    nodes: np.ndarray
    dropped: int
    crossings: int


def order_along_curve(points: np.ndarray, *, spacing: float, turn_weight: float = 8.0, n_starts: int = 6) -> np.ndarray:
    """(K,) indices of (M, 3) points along the curve they sample, starting at one end.

    spacing: the points' typical spacing (the voxel size). The walk steps at most 3 spacings (it must jump over
    a crossing's points the first pass took); points within a spacing of where it stands are absorbed (left
    out: side-by-side voxels of one stretch of rope). A step to q from c costs |q - c| * (1 + turn_weight *
    (1 - cos a)), a the angle between q - c and the heading over the last spacing walked; steps turning back by
    more than 90 degrees are not taken. Walks start from the `n_starts` most end-like points (neighbours all to
    one side) and the one leaving the fewest points far from its path wins, then the longest.
    """
    pts = check_points("points", points, min_points=2)
    dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    near = (dist < 2.0 * spacing) & (dist > 0)
    unit = (pts[None] - pts[:, None]) / np.maximum(dist, 1e-12)[..., None]
    one_sided = np.linalg.norm((unit * near[..., None]).sum(1), axis=1) / np.maximum(near.sum(1), 1)
    starts = np.argsort(-one_sided, kind="stable")[:n_starts]
    walks = [_walk(pts, dist, int(start), spacing, turn_weight) for start in starts]

    def rank(order: np.ndarray) -> tuple[int, float]:
        far = _distance_to_polyline(pts, pts[order]) > 2.0 * spacing if len(order) > 1 else np.ones(len(pts))
        return int(far.sum()), -polyline_length(pts[order])

    return min(walks, key=rank)


def _walk(pts: np.ndarray, dist: np.ndarray, start: int, spacing: float, turn_weight: float) -> np.ndarray:
    order = [start]
    visited = np.zeros(len(pts), dtype=bool)
    while True:
        c = order[-1]
        visited |= dist[c] < spacing
        d = dist[c]
        ok = ~visited & (d <= 3.0 * spacing)
        back = next((k for k in reversed(order) if dist[c, k] >= spacing), None)
        if back is None:
            score = d
        else:
            heading = (pts[c] - pts[back]) / dist[c, back]
            cos = ((pts - pts[c]) @ heading) / np.maximum(d, 1e-12)
            ok &= cos > 0.0
            score = d * (1.0 + turn_weight * (1.0 - cos))
        if not ok.any():
            return np.asarray(order)
        order.append(int(np.argmin(np.where(ok, score, np.inf))))


def fit_rope(
    points: np.ndarray,
    *,
    n_vertices: int,
    length: float,
    radius: float,
    table_height: float,
    spacing: float,
    min_coverage: float = 0.85,
) -> RopeFit:
    """(V, 3) rope vertices along the (M, 3) cloud.

    length: the rope's length. spacing: the cloud's point spacing (the voxel size). The cloud counts as not one
    curve, and is rejected, when a point lies farther than 2 spacings from the walked path (a second piece, a
    branch, a gap) or the path covers less than `min_coverage` of the rope's length (the walk cut a corner: in a
    tight knot's tangle of crossings it often does).
    """
    pts = check_points("points", points, min_points=3)
    order = order_along_curve(pts, spacing=spacing)
    if len(order) < 3:
        raise InvalidInputError(f"cloud: not one curve: the walk along it stopped after {len(order)} points")
    far = _distance_to_polyline(pts, pts[order]) > 2.0 * spacing
    if far.any():
        raise InvalidInputError(
            f"cloud: not one curve: {int(far.sum())} of {len(pts)} points lie farther than {2.0 * spacing:.3f} m "
            "from the path walked along the rope from one end (a gap, a branch or a second object?)"
        )
    walked = polyline_length(pts[order])
    if walked < min_coverage * length:
        raise InvalidInputError(
            f"cloud: not one curve of the rope's length: the path walked along it is {walked:.3f} m of the rope's "
            f"{length:.3f} m (at least {min_coverage:.0%} expected)"
        )
    dropped = len(pts) - len(order)
    path = pts[order]
    smooth = path.copy()
    smooth[1:-1] = (path[:-2] + path[1:-1] + path[2:]) / 3.0
    nodes = resample_polyline(smooth, n_vertices)
    nodes, over, n_crossings = _lift_crossings(nodes, radius=radius, table_height=table_height)
    # Points a diameter above the table lie on a strand crossing over another: the fit must cross there too.
    stacked = pts[pts[:, 2] > table_height + 2.5 * radius, :2]
    if len(stacked):
        gap = np.linalg.norm(stacked[:, None] - nodes[over][None, :, :2], axis=-1).min(axis=1, initial=np.inf)
        unexplained = int((gap > 2.0 * spacing).sum())
        if unexplained:
            raise InvalidInputError(
                f"cloud: {unexplained} points show the rope lying on itself where the fitted rope does not cross "
                "itself (a knot or a tangle the ordering cannot follow)"
            )
    return RopeFit(order, nodes, dropped, n_crossings)


def fit_rope_to_cloud(points: np.ndarray, rope_config: Any) -> RopeFit:
    """`fit_rope` for a rope of the world's (rope_config: a RopeConfig) vertex count, length and radius along
    (M, 3) cloud points downsampled on its voxel grid."""
    return fit_rope(
        points,
        n_vertices=rope_config.n_vertices,
        length=rope_config.length,
        radius=rope_config.radius,
        table_height=rope_config.table_height,
        spacing=rope_config.voxel_size,
    )


def _distance_to_polyline(points: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """(M,) distance of each of (M, 3) points to the (K, 3) polyline."""
    a, ab = nodes[:-1], np.diff(nodes, axis=0)
    t = np.einsum("mkd,kd->mk", points[:, None] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-18)
    closest = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return np.linalg.norm(points[:, None] - closest, axis=-1).min(axis=1)


def _lift_crossings(nodes: np.ndarray, *, radius: float, table_height: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Where two segments cross in plan view, the higher one's vertices go at least a diameter above the lower
    one, so the rope does not start interpenetrating itself. Returns the vertices, which of them (V,) bool are on
    top at a crossing, and the number of crossings."""
    out = nodes.copy()
    n = len(nodes)
    a, d = nodes[:-1, :2], np.diff(nodes[:, :2], axis=0)
    # Segment k at parameter u in [0, 1] meets segment l at v in [0, 1]: a_k + u d_k = a_l + v d_l.
    cross = d[:, None, 0] * d[None, :, 1] - d[:, None, 1] * d[None, :, 0]
    diff = a[None] - a[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (diff[..., 0] * d[None, :, 1] - diff[..., 1] * d[None, :, 0]) / cross
        v = (diff[..., 0] * d[:, None, 1] - diff[..., 1] * d[:, None, 0]) / cross
    k_idx = np.arange(n - 1)
    apart = np.abs(k_idx[:, None] - k_idx[None]) > 1
    hits = apart & (u >= 0) & (u <= 1) & (v >= 0) & (v <= 1)
    over = np.zeros(n, dtype=bool)
    for k, m in zip(*np.nonzero(np.triu(hits)), strict=True):
        zk = nodes[k, 2] + u[k, m] * (nodes[k + 1, 2] - nodes[k, 2])
        zm = nodes[m, 2] + v[k, m] * (nodes[m + 1, 2] - nodes[m, 2])
        hi, z_lo = (k, zm) if zk >= zm else (m, zk)
        top = max(z_lo, table_height + radius) + 2.0 * radius
        out[hi : hi + 2, 2] = np.maximum(out[hi : hi + 2, 2], top)
        over[hi : hi + 2] = True
    return out, over, int(np.triu(hits).sum())
