"""A warp drawn as a grid: a lattice around a cloud, pushed through the warp and coloured by how much the warp
stretches it there, and the figures that compare warps (`warp_quality`); numpy only. The app's registration
views, the offline Fig. 4 and `ttviz transfer`'s recording draw their warps with it; a warp is any
`ttviz.registration.Warp` (`.transform`, `.jacobian`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ttviz.errors import InvalidInputError
from ttviz.geometry import check_points
from ttviz.palette import GRID_RGB
from ttviz.trajectory import GRIPPERS

if TYPE_CHECKING:
    from ttviz.registration import Warp
    from ttviz.trajectory import Trajectory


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


# The grid's colour scale: (stretch factor, colour) stops, linear between them. A factor is a grid segment's warped
# length over its rest length or the inverse, whichever is >= 1 (a squeeze to half reads 2x like a doubling). Grid
# segments rather than the Jacobian: the -r kernel's Jacobian swings by 10x near the data points, segments ~1 cm
# long show the stretch a grasp point sees (measured on the shipped library: 1.3x-2.4x in the table plane).
GRID_SCALE: tuple[tuple[float, tuple[int, int, int]], ...] = (
    (1.0, GRID_RGB),
    (1.75, (240, 150, 30)),
    (2.5, (220, 30, 30)),
)


def segment_stretch(grid: Grid, warped: Grid) -> np.ndarray:
    """(K,) stretch factor >= 1 of each segment of `grid` (`Grid.segments` order) under the warp to `warped`."""
    rest = np.linalg.norm(np.diff(grid.segments(), axis=1)[:, 0], axis=1)
    now = np.linalg.norm(np.diff(warped.segments(), axis=1)[:, 0], axis=1)
    ratio = np.maximum(now, 1e-12) / np.maximum(rest, 1e-12)
    return np.maximum(ratio, 1.0 / ratio)


def stretch_colors(factors: np.ndarray) -> np.ndarray:
    """(K, 3) uint8 colours of stretch factors along `GRID_SCALE` (clamped at its ends)."""
    f = np.asarray(factors, dtype=np.float64)
    stops = np.array([v for v, _ in GRID_SCALE])
    rgbs = np.array([c for _, c in GRID_SCALE], dtype=np.float64)
    return np.round(np.stack([np.interp(f, stops, rgbs[:, k]) for k in range(3)], axis=1)).astype(np.uint8)


def warped_grid_segments(warp: Warp, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Warped grid as (K, 2, 3) segments and (K, 2, 3) uint8 colours by each segment's stretch (`GRID_SCALE`)."""
    warped = warp_grid(warp, grid)
    colors = stretch_colors(segment_stretch(grid, warped))
    return warped.segments(), np.repeat(colors[:, None], 2, axis=1)


@dataclass(frozen=True)
class WarpQuality:
    """Figures that compare warps of one demonstration onto one test rope.

    stretch_p95: the 95th percentile of the grid segments' stretch factors on the table, in the lattice's lowest
    layer (1: the warp keeps lengths there; the percentile, as a few segments at the lattice's corners, far from
    any data, extrapolate to 50x and more).
    grasp_offset: the largest distance (m) of a warped grasp point from the test rope (None: no grasp, or no rope
    known for the test cloud); a grasp much farther than the rope's radius closes on nothing.
    """

    stretch_p95: float
    grasp_offset: float | None


def warp_quality(grid: Grid, warped: Grid, trajectory: Trajectory, rope: np.ndarray | None) -> WarpQuality:
    """`WarpQuality` of a warp drawn as `grid` -> `warped`, of its warped `trajectory`, to the test rope (V, 3)."""
    segs = grid.segments()
    # Lines along x and y in the lattice's lowest layer: lengths on the table where the rope lies (the layers
    # above are extrapolated from a flat cloud, and a warp may squash them without touching the rope).
    low = segs[:, :, 2].min()
    flat = np.all(np.abs(segs[:, :, 2] - low) < 1e-9, axis=1)
    stretch = segment_stretch(grid, warped)[flat]
    grasps = grasp_points(trajectory)
    offset = None
    if rope is not None and len(grasps):
        offset = float(distance_to_polyline(grasps, np.asarray(rope, dtype=np.float64)).max())
    return WarpQuality(float(np.percentile(stretch, 95)) if len(stretch) else 1.0, offset)


def grasp_points(trajectory: Trajectory) -> np.ndarray:
    """(G, 3) tool positions where a gripper closes (a waypoint closed after an open one, or closed at the start)."""
    points = []
    for g in GRIPPERS:
        gt = trajectory.gripper(g)
        closed = gt.closed.astype(int)
        closes = np.flatnonzero(np.diff(np.concatenate([[0], closed])) == 1)
        points.append(gt.positions[closes])
    return np.concatenate(points).reshape(-1, 3)


def distance_to_polyline(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """(M,) distance of (M, 3) points to the (V, 3) polyline's nearest segment."""
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    t = np.einsum("mvk,vk->mv", points[:, None] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-18)
    nearest = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return np.linalg.norm(points[:, None] - nearest, axis=2).min(axis=1)
