"""A cloud prepared as a test cloud like the simulator's observation (`prepare_scan_cloud`), in this order: units to
metres, the non-finite check, an optional crop box, an optional height-above-table filter, then the voxel grid and
point cap of the library's own observations (the same `voxel_downsample` the rope world observes with), so a scan
is registered at the density the library was recorded at.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ttviz.errors import FileFormatError, InvalidInputError
from ttviz.geometry import voxel_cells_grids
from ttviz.scan.clouds import read_cloud

Units = Literal["m", "mm"]
_UNIT_SCALE: dict[str, float] = {"m": 1.0, "mm": 1e-3}
# A scene a rope is tied in spans about a metre; one read in metres that spans this much was written in mm.
MM_EXTENT = 20.0
MIN_POINTS = 10


@dataclass(frozen=True)
class CropBox:
    """Axis-aligned box in the world frame (metres): lo (3,) and hi (3,) corners, points on the faces kept."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.lo, dtype=float), np.asarray(self.hi, dtype=float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo) & np.isfinite(hi)) or np.any(lo >= hi):
            raise InvalidInputError(f"crop: expected finite corners lo < hi on every axis, got {self.lo}, {self.hi}")

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool for (N, 3) points."""
        return np.all((points >= self.lo) & (points <= self.hi), axis=1)


@dataclass(frozen=True)
class ObservationDensity:
    """The library's observation grid: voxel size (m), point cap and the table top's height (m)."""

    voxel_size: float
    max_points: int
    table_height: float

    @staticmethod
    def of(rope_config: Any) -> ObservationDensity:
        """The density a `ttviz.sim.RopeConfig` observes at."""
        return ObservationDensity(
            float(rope_config.voxel_size), int(rope_config.max_points), float(rope_config.table_height)
        )


@dataclass(frozen=True)
class ScanCloud:
    """points: (M, 3) metres, downsampled, the test cloud. n_read, n_finite, n_cropped: points in the file,
    finite, inside the crop box and above the table (all equal when no filter applies). grid_clouds: the same
    points on the policy's other voxel grids (`Policy.observed_grids`, as an attempt observes). cell_counts: (M,)
    the scan's points in each of points' cells (the cell weights of `Policy.cell_weights`; a file that holds an
    already downsampled cloud has one point in each)."""

    points: np.ndarray
    n_read: int
    n_finite: int
    n_cropped: int
    source: str
    grid_clouds: tuple[np.ndarray, ...] = ()
    cell_counts: np.ndarray | None = None


def prepare_scan_cloud(
    points: np.ndarray,
    density: ObservationDensity,
    *,
    source: str,
    units: Units = "m",
    crop: CropBox | None = None,
    min_height: float | None = None,
    drop_nonfinite: bool = False,
    grids: int = 1,
) -> ScanCloud:
    """Turn read points into a test cloud. source: the file name, for messages. min_height: keep only points
    higher than this above the table top (removes a scanned table). drop_nonfinite: drop NaN/inf rows (organised
    depth clouds mark missing pixels so) instead of rejecting the file. grids: voxel grids per axis of the
    policy (`Policy.observed_grids`; the first is the test cloud)."""
    if units not in _UNIT_SCALE:
        raise InvalidInputError(f"units: expected one of {', '.join(_UNIT_SCALE)}, got {units!r}")
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise FileFormatError(f"{source}: expected a non-empty (N, 3) array of points, got shape {pts.shape}")
    n_read = len(pts)
    finite = np.all(np.isfinite(pts), axis=1)
    if not finite.all():
        if not drop_nonfinite:
            raise FileFormatError(
                f"{source}: {n_read - int(finite.sum())} of {n_read} points are NaN or inf "
                "(pass --drop-nonfinite to drop them)"
            )
        pts = pts[finite]
        if len(pts) == 0:
            raise FileFormatError(f"{source}: every point is NaN or inf")
    n_finite = len(pts)
    pts = pts * _UNIT_SCALE[units]
    extent = float(np.ptp(pts, axis=0).max())
    if units == "m" and extent > MM_EXTENT:
        raise FileFormatError(
            f"{source}: the cloud spans {extent:.1f} m, which looks like millimetres; pass --units mm "
            "(clouds are read in metres)"
        )
    keep = np.ones(len(pts), dtype=bool)
    if crop is not None:
        keep &= crop.contains(pts)
    if min_height is not None:
        keep &= pts[:, 2] > density.table_height + min_height
    pts = pts[keep]
    if len(pts) == 0:
        raise FileFormatError(f"{source}: no points left after the crop box / height filter (of {n_finite})")
    (down, *others), counts = voxel_cells_grids(pts, density.voxel_size, density.max_points, grids)
    if len(down) < MIN_POINTS:
        raise FileFormatError(
            f"{source}: only {len(down)} voxels of {density.voxel_size} m are occupied; expected at least "
            f"{MIN_POINTS} for a registration (is the cloud a rope, in metres?)"
        )
    return ScanCloud(down, n_read, n_finite, len(pts), source, tuple(others), counts[0])


def load_test_cloud(
    path: str | os.PathLike[str],
    density: ObservationDensity,
    *,
    units: Units = "m",
    crop: CropBox | None = None,
    min_height: float | None = None,
    drop_nonfinite: bool = False,
    grids: int = 1,
) -> ScanCloud:
    """`read_cloud` then `prepare_scan_cloud`: a cloud file as a test cloud at the library's density."""
    return prepare_scan_cloud(
        read_cloud(path),
        density,
        source=str(path),
        units=units,
        crop=crop,
        min_height=min_height,
        drop_nonfinite=drop_nonfinite,
        grids=grids,
    )
