"""Small numpy-only geometry helpers shared by every layer (polylines, arc length, rotations; the quaternion
conversions are scipy's `Rotation`, imported when called, the one definition the simulator, the records and the
app share)."""

from __future__ import annotations

import numpy as np

from ttviz.errors import InvalidInputError


def check_points(name: str, points: np.ndarray, *, min_points: int = 1, dim: int = 3) -> np.ndarray:
    """Validate an (N, dim) finite float array with N >= min_points; return it as float64."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise InvalidInputError(f"{name}: expected an (N, {dim}) array, got shape {arr.shape}")
    if arr.shape[0] < min_points:
        raise InvalidInputError(f"{name}: expected at least {min_points} points, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name}: contains NaN or inf")
    return arr


def polyline_length(nodes: np.ndarray) -> float:
    """Total length of an (N, D) polyline."""
    return float(np.linalg.norm(np.diff(nodes, axis=0), axis=1).sum())


def cumulative_arclength(nodes: np.ndarray) -> np.ndarray:
    """(N,) arc length from the first node to each node of an (N, D) polyline."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(nodes, axis=0), axis=1))])


def resample_polyline(nodes: np.ndarray, n: int) -> np.ndarray:
    """(n, D) points evenly spaced in arc length along an (N, D) polyline, endpoints kept."""
    nodes = np.asarray(nodes, dtype=np.float64)
    s = cumulative_arclength(nodes)
    if s[-1] <= 0:
        raise InvalidInputError("nodes: polyline has zero length")
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, nodes[:, d]) for d in range(nodes.shape[1])], axis=1)


def point_at_fraction(nodes: np.ndarray, fraction: float | np.ndarray) -> np.ndarray:
    """Point(s) at arc-length fraction(s) in [0, 1] along an (N, D) polyline: (D,) or (K, D)."""
    s = cumulative_arclength(nodes)
    t = np.clip(np.asarray(fraction, dtype=np.float64), 0.0, 1.0) * s[-1]
    return np.stack([np.interp(t, s, nodes[:, d]) for d in range(nodes.shape[1])], axis=-1)


def arc_positions(points: np.ndarray, nodes: np.ndarray, *, extend_ends: bool = False) -> np.ndarray:
    """(M,) arc length along the (N, 3) polyline of the closest point on it to each of (M, 3) points; with
    extend_ends, on its end segments extended past the ends (negative before the start, beyond the length after)."""
    a, b = nodes[:-1], nodes[1:]
    ab = b - a
    seg_len2 = np.maximum((ab * ab).sum(1), 1e-18)
    low, high = np.zeros(len(ab)), np.ones(len(ab))
    if extend_ends:
        low[0], high[-1] = -np.inf, np.inf
    t = np.clip(np.einsum("mnd,nd->mn", points[:, None, :] - a[None], ab) / seg_len2, low, high)
    closest = a[None] + t[..., None] * ab[None]
    k = np.argmin(((points[:, None, :] - closest) ** 2).sum(-1), axis=1)
    return cumulative_arclength(nodes)[k] + t[np.arange(len(points)), k] * np.sqrt(seg_len2[k])


def arc_fractions(points: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """(M,) arc-length fraction in [0, 1] of the closest point on the (N, 3) polyline to each of (M, 3) points.

    This is the rope's own parameterisation: it gives true correspondences between two clouds of the same rope.
    """
    return arc_positions(points, nodes) / cumulative_arclength(nodes)[-1]


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """Nearest proper rotation(s) (det +1) in the Frobenius sense to (..., 3, 3) matrices, by SVD."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones(U.shape[:-1])
    D[..., -1] = d
    return (U * D[..., None, :]) @ Vt


def rot_z(theta: float) -> np.ndarray:
    """(3, 3) rotation about +z by theta radians."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_pose(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(4, 4) homogeneous transform from a (3, 3) rotation and a (3,) translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def rotation_to_wxyz(R: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z) of (..., 3, 3) rotation matrices (MuJoCo's order; the sign scipy's
    `Rotation.as_quat` gives)."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    return np.roll(Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat(), 1, axis=-1).reshape(*R.shape[:-2], 4)


def wxyz_to_rotation(q: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices of (..., 4) quaternions (w, x, y, z) (normalised first)."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(q, dtype=np.float64)
    return Rotation.from_quat(np.roll(q.reshape(-1, 4), -1, axis=-1)).as_matrix().reshape(*q.shape[:-1], 3, 3)


def voxel_cells(
    points: np.ndarray, voxel: float, max_points: int, *, origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> tuple[np.ndarray, np.ndarray]:
    """The occupied cells of a world-anchored grid of size `voxel` with a corner at `origin`, in cell order:
    (centroids (M, 3), counts (M,) int64, the points in each cell, summing to N); the cell grows by 10 % steps
    until at most `max_points` cells are occupied."""
    if len(points) == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    size = voxel
    anchored = points - np.asarray(origin, dtype=np.float64) if any(origin) else points
    while True:
        keys = np.floor(anchored / size).astype(np.int64)
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        if len(counts) <= max_points:
            break
        size *= 1.1
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse.ravel(), points)
    return sums / counts[:, None], counts.astype(np.int64)


def voxel_downsample(
    points: np.ndarray, voxel: float, max_points: int, *, origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> np.ndarray:
    """(M, 3) centroids of `voxel_cells`."""
    return voxel_cells(points, voxel, max_points, origin=origin)[0]


def voxel_cells_grids(
    points: np.ndarray, voxel: float, max_points: int, grids: int
) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
    """`voxel_cells` of the same (N, 3) points on grids x grids grids whose corners step by voxel / grids in x and
    y: (grids² centroid clouds (M_k, 3), their grids² counts (M_k,)), the unshifted grid's first (the execution
    warp averages over them, method §10)."""
    if isinstance(grids, bool) or not isinstance(grids, int) or grids < 1:
        raise InvalidInputError(f"grids: expected an integer >= 1, got {grids!r}")
    step = voxel / grids
    corners = [(a * step, b * step, 0.0) for a in range(grids) for b in range(grids)]
    cells = [voxel_cells(points, voxel, max_points, origin=c) for c in corners]
    return tuple(c[0] for c in cells), tuple(c[1] for c in cells)


def voxel_downsample_grids(points: np.ndarray, voxel: float, max_points: int, grids: int) -> tuple[np.ndarray, ...]:
    """The grids² centroid clouds of `voxel_cells_grids`."""
    return voxel_cells_grids(points, voxel, max_points, grids)[0]
