"""A warp drawn as a grid: a lattice around a cloud, pushed through the warp and coloured by how far the warp is
from rigid there (numpy only). The app's registration views, the offline Fig. 4 and `ttviz transfer`'s recording
draw their warps with it; a warp is any `ttviz.registration.Warp` (`.transform`, `.jacobian`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ttviz.errors import InvalidInputError
from ttviz.geometry import check_points
from ttviz.palette import GRID_RGB

if TYPE_CHECKING:
    from ttviz.registration import Warp


@dataclass(frozen=True)
class Grid:
    """A 3-D lattice drawn as polylines, each densely sampled so a warped grid shows its curvature.

    polylines: (L, S, 3) L grid lines of S samples each (lines along x, then y, then z).
    """

    polylines: np.ndarray

    def segments(self) -> np.ndarray:
        """(L * (S - 1), 2, 3) consecutive sample pairs of every polyline."""
        return polyline_segments(self.polylines)


def make_grid(lo: np.ndarray, hi: np.ndarray, *, cells: tuple[int, int, int] = (8, 8, 2), samples: int = 9) -> Grid:
    """Axis-aligned lattice over the box [lo, hi] with `cells` cells per axis and `samples` points per line."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or np.any(hi <= lo):
        raise InvalidInputError(f"grid box: expected lo < hi, two (3,) corners, got lo={lo}, hi={hi}")
    if min(cells) < 1 or samples < 2:
        raise InvalidInputError(f"grid: expected cells >= 1 per axis and samples >= 2, got {cells}, {samples}")
    ticks = [np.linspace(lo[a], hi[a], cells[a] + 1) for a in range(3)]
    t = np.linspace(0.0, 1.0, samples)
    lines = []
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        u, v = np.meshgrid(ticks[others[0]], ticks[others[1]], indexing="ij")
        block = np.empty((u.size, samples, 3))
        block[:, :, axis] = lo[axis] + t * (hi[axis] - lo[axis])
        block[:, :, others[0]] = u.reshape(-1, 1)
        block[:, :, others[1]] = v.reshape(-1, 1)
        lines.append(block)
    return Grid(np.concatenate(lines, axis=0))


def grid_around(
    points: np.ndarray, *, margin: float = 0.06, height: float = 0.12, cell: float = 0.08, samples: int = 9
) -> Grid:
    """Lattice around an (N, 3) rope cloud: its xy bounds plus `margin`, from its lowest point up `height` m."""
    pts = check_points("points", points)
    pad = np.array([margin, margin, 0.0])
    lo = pts.min(0) - pad
    hi = pts.max(0) + pad
    hi[2] = lo[2] + height
    cells = tuple(int(max(1, np.ceil((hi[a] - lo[a]) / cell))) for a in range(3))
    return make_grid(lo, hi, cells=cells, samples=samples)  # type: ignore[arg-type]


def warp_grid(warp: Warp, grid: Grid) -> Grid:
    """The grid with every sample pushed through `warp` (lines stay lines of samples; they bend)."""
    L, S, _ = grid.polylines.shape
    return Grid(np.asarray(warp.transform(grid.polylines.reshape(-1, 3))).reshape(L, S, 3))


def polyline_segments(polylines: np.ndarray) -> np.ndarray:
    """(L * (S - 1), 2, 3) segments of (L, S, 3) polylines (or of one (S, 3) polyline)."""
    p = np.asarray(polylines, dtype=np.float64)
    if p.ndim == 2:
        p = p[None]
    return np.stack([p[:, :-1], p[:, 1:]], axis=2).reshape(-1, 2, 3)


def nonrigidity(warp: Warp, points: np.ndarray) -> np.ndarray:
    """(M,) local departure from a rigid motion at (M, 3) points: max |log σ| over the Jacobian's singular values.

    0 for a rigid motion; log 2 ≈ 0.69 where the warp locally doubles or halves a length.
    """
    J = np.asarray(warp.jacobian(points))
    sigma = np.linalg.svd(J, compute_uv=False)
    return np.abs(np.log(np.maximum(sigma, 1e-12))).max(axis=1)


def nonrigidity_colors(values: np.ndarray, *, full_scale: float = 1.0) -> np.ndarray:
    """(M, 3) uint8: grey where rigid (0) blending to red at `full_scale` (default 1: a length scaled by e) and
    beyond. The -r kernel's Jacobian varies sharply near the data points, so moderate values are normal there."""
    a = np.clip(np.asarray(values, dtype=np.float64) / full_scale, 0.0, 1.0)[:, None]
    return np.round((1 - a) * np.asarray(GRID_RGB) + a * np.asarray([230, 30, 30])).astype(np.uint8)


def warped_grid_segments(warp: Warp, grid: Grid, *, full_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Warped grid as (K, 2, 3) segments and (K, 2, 3) uint8 colours by non-rigidity at each source sample."""
    warped = warp_grid(warp, grid)
    L, S, _ = grid.polylines.shape
    colors = nonrigidity_colors(nonrigidity(warp, grid.polylines.reshape(-1, 3)), full_scale=full_scale)
    colors = colors.reshape(L, S, 3)
    seg_colors = np.stack([colors[:, :-1], colors[:, 1:]], axis=2).reshape(-1, 2, 3)
    return warped.segments(), seg_colors
