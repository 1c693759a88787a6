"""Pure scene-building functions for the inspection app and the offline Fig. 4 renderer (numpy + trimesh only).

Nothing here imports viser: every function turns registration/simulation results into arrays (line segments,
colours, instance transforms) that `ttviz.app.app` hands to viser and `ttviz.app.figure` hands to matplotlib.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import trimesh

from ttviz.errors import InvalidInputError
from ttviz.geometry import arc_fractions, check_points, rotation_to_wxyz
from ttviz.palette import (  # noqa: F401  (the app draws with scene.X_RGB)
    CORR_RGB,
    DEMO_RGB,
    EVENT_RGB,
    GRID_RGB,
    GRIPPER_RGB,
    RGB,
    ROPE_RGB,
    TABLE_RGB,
    TABLE_SIZE,
    TEST_RGB,
    WARPED_RGB,
)

WarpMethod = Literal["tps_rpm", "known", "bootstrapped", "rope"]
WARP_METHODS: tuple[WarpMethod, ...] = ("tps_rpm", "known", "bootstrapped")  # Fig. 4's three
SIDE_BY_SIDE: tuple[WarpMethod, ...] = (*WARP_METHODS, "rope")  # the app's side-by-side panels (b)-(e)
WARP_LABELS: dict[WarpMethod, str] = {
    "tps_rpm": "TPS-RPM",
    "known": "Known correspondences",
    "bootstrapped": "Bootstrapped",
    "rope": "Rope-aware (arc length)",
}


def solid_colors(n: int, rgb: RGB) -> np.ndarray:
    """(n, 3) uint8 array of one colour."""
    return np.broadcast_to(np.asarray(rgb, dtype=np.uint8), (n, 3)).copy()


@dataclass(frozen=True)
class CorrespondenceLines:
    """Correspondences kept by a weight threshold.

    pairs: (K, 2) int (source index, target index); weights: (K,) row-normalised weights in (0, 1];
    segments: (K, 2, 3) source point to target point.
    """

    pairs: np.ndarray
    weights: np.ndarray
    segments: np.ndarray


def select_correspondences(
    source: np.ndarray, target: np.ndarray, corr: np.ndarray, *, threshold: float
) -> CorrespondenceLines:
    """Pairs (n, m) whose row-normalised weight corr[n, m] / Σ_m corr[n, m] is at least `threshold` in [0, 1].

    source (N, 3), target (M, 3), corr (N, M) non-negative (a TPS-RPM soft-assignment matrix, outliers dropped).
    Rows that sum to zero (points the registration called outliers) contribute no line.
    """
    x = check_points("source", source)
    y = check_points("target", target)
    c = np.asarray(corr, dtype=np.float64)
    if c.shape != (len(x), len(y)):
        raise InvalidInputError(f"corr: expected shape ({len(x)}, {len(y)}), got {c.shape}")
    if not np.all(np.isfinite(c)) or np.any(c < 0):
        raise InvalidInputError("corr: expected finite non-negative weights")
    if not 0.0 <= threshold <= 1.0:
        raise InvalidInputError(f"threshold: expected a weight in [0, 1], got {threshold}")
    rows = c.sum(axis=1, keepdims=True)
    w = np.divide(c, rows, out=np.zeros_like(c), where=rows > 0)
    n, m = np.nonzero((w >= threshold) & (w > 0))
    return CorrespondenceLines(
        pairs=np.stack([n, m], axis=1),
        weights=w[n, m],
        segments=np.stack([x[n], y[m]], axis=1),
    )


def known_correspondence_matrix(
    demo_cloud: np.ndarray, demo_nodes: np.ndarray, test_cloud: np.ndarray, test_nodes: np.ndarray
) -> np.ndarray:
    """(N, M) one-hot matrix: each demo point to the test cloud point nearest to it in arc-length fraction."""
    fd = arc_fractions(check_points("demo_cloud", demo_cloud), check_points("demo_nodes", demo_nodes, min_points=2))
    ft = arc_fractions(check_points("test_cloud", test_cloud), check_points("test_nodes", test_nodes, min_points=2))
    corr = np.zeros((len(fd), len(ft)))
    corr[np.arange(len(fd)), np.argmin(np.abs(fd[:, None] - ft[None]), axis=1)] = 1.0
    return corr


def rotation_wxyz(R: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z), w >= 0, of (..., 3, 3) rotation matrices (viser's convention)."""
    q = rotation_to_wxyz(R)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


@dataclass(frozen=True)
class CapsuleInstances:
    """Instance transforms placing one unit-length capsule (axis +z, centred) on every rope segment.

    positions: (V-1, 3) segment midpoints; wxyzs: (V-1, 4) rotations taking +z to the segment direction;
    scales: (V-1, 3) per-axis scale (1, 1, segment length / mesh length).
    """

    positions: np.ndarray
    wxyzs: np.ndarray
    scales: np.ndarray


def capsule_instances(nodes: np.ndarray, *, mesh_length: float) -> CapsuleInstances:
    """Instances for (V, 3) rope nodes and a capsule mesh whose cylinder part is `mesh_length` long along z."""
    p = check_points("nodes", nodes, min_points=2)
    d = np.diff(p, axis=0)
    length = np.linalg.norm(d, axis=1)
    u = d / np.maximum(length, 1e-12)[:, None]
    # Half-way quaternion between +z and u: (1 + z·u, z × u), normalised; u = -z has no unique half-way axis.
    q = np.stack([1.0 + u[:, 2], -u[:, 1], u[:, 0], np.zeros(len(u))], axis=1)
    flipped = q[:, 0] < 1e-9
    q[flipped] = [0.0, 1.0, 0.0, 0.0]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    scales = np.ones((len(d), 3))
    scales[:, 2] = length / mesh_length
    return CapsuleInstances(positions=(p[:-1] + p[1:]) / 2, wxyzs=q, scales=scales)


def capsule_mesh(*, radius: float, length: float, rgb: RGB = ROPE_RGB) -> trimesh.Trimesh:
    """Capsule along +z, centred at the origin, cylinder part `length` long (caps of `radius` beyond it)."""
    # trimesh >= 4 builds the capsule centred on the origin.
    mesh = trimesh.creation.capsule(height=length, radius=radius, count=[8, 8])
    mesh.visual.face_colors = [*rgb, 255]
    return mesh


def gripper_mesh(*, rgb: RGB, opening: float = 1.0, max_gap: float = 0.06) -> trimesh.Trimesh:
    """Parallel-jaw gripper in its tool frame: fingers along ±x around the origin, palm above them (-z side).

    The tool frame is the one of `ttviz.trajectory`: origin between the fingertips, +z the approach direction.
    """
    gap = max_gap * float(np.clip(opening, 0.0, 1.0)) + 0.01
    finger = (0.008, 0.02, 0.05)
    parts = []
    for side in (-1.0, 1.0):
        f = trimesh.creation.box(extents=finger)
        f.apply_translation([side * (gap / 2 + finger[0] / 2), 0.0, -finger[2] / 2])
        parts.append(f)
    palm = trimesh.creation.box(extents=(gap + 2 * finger[0], 0.03, 0.015))
    palm.apply_translation([0.0, 0.0, -finger[2] - 0.0075])
    parts.append(palm)
    stalk = trimesh.creation.cylinder(radius=0.008, height=0.08)
    stalk.apply_translation([0.0, 0.0, -finger[2] - 0.015 - 0.04])
    parts.append(stalk)
    mesh = trimesh.util.concatenate(parts)
    mesh.visual.face_colors = [*rgb, 255]
    return mesh


def table_grid_segments(*, size: tuple[float, float] = TABLE_SIZE, cell: float = 0.1, z: float = 0.0) -> np.ndarray:
    """(K, 2, 3) lines of a `cell`-spaced grid on the table top (x by y `size`, centred on the origin)."""
    hx, hy = size[0] / 2, size[1] / 2
    xs = np.arange(-hx, hx + 1e-9, cell)
    ys = np.arange(-hy, hy + 1e-9, cell)
    along_y = [[(x, -hy, z), (x, hy, z)] for x in xs]
    along_x = [[(-hx, y, z), (hx, y, z)] for y in ys]
    return np.asarray(along_y + along_x, dtype=np.float64)


def pose_wxyz_position(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 4) quaternions and (..., 3) positions of (..., 4, 4) rigid transforms."""
    T = np.asarray(T, dtype=np.float64)
    return rotation_wxyz(T[..., :3, :3]), T[..., :3, 3].copy()


def frame_at_time(times: np.ndarray, t: float) -> int:
    """Index of the last recorded frame at or before time `t` (clamped to the recording)."""
    times = np.asarray(times, dtype=np.float64)
    return int(np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 1))


def frame_of_event(times: np.ndarray, t: float) -> int:
    """Index of the first recorded frame at or after time `t` (clamped): where the event at `t` has happened."""
    times = np.asarray(times, dtype=np.float64)
    return int(min(np.searchsorted(times, t - 1e-9, side="left"), len(times) - 1))


CameraPreset = Literal["top", "side", "free"]
CAMERA_PRESETS: tuple[CameraPreset, ...] = ("top", "side", "free")
SIDE_ELEVATION = np.deg2rad(30.0)


@dataclass(frozen=True)
class CameraPose:
    """Where a camera sits and what it looks at (world frame); up is +z."""

    position: np.ndarray
    look_at: np.ndarray


def camera_framing(
    lo: np.ndarray,
    hi: np.ndarray,
    preset: Literal["top", "side"],
    *,
    fov: float,
    aspect: float,
    covered: float = 0.0,
    margin: float = 1.15,
) -> CameraPose:
    """A camera that shows the box [lo, hi] whole in the part of the image not `covered` (the fraction of the
    width hidden on the right by the control panel), centred in it.

    top: straight down (screen up = +y, the paper's figures); side: from -y at 30° elevation. fov: vertical
    field of view (rad); aspect: image width / height.
    """
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    centre, size = (lo + hi) / 2, np.maximum(hi - lo, 1e-3)
    tan = np.tan(fov / 2)
    free = max(1.0 - covered, 0.2)
    if preset == "top":
        across, up = size[0], size[1]
        view = np.array([0.0, -1e-3, 1.0])  # a hair off vertical, so that +y is up on screen
    else:
        across, up = size[0], size[1] * np.sin(SIDE_ELEVATION) + size[2] * np.cos(SIDE_ELEVATION)
        view = np.array([0.0, -np.cos(SIDE_ELEVATION), np.sin(SIDE_ELEVATION)])
    # Distance to the box's near face, plus half the box's depth along the view.
    depth = float(np.abs(view) @ size) / 2
    distance = margin * max(up / 2 / tan, across / 2 / (free * tan * aspect)) + depth
    # Look right of the centre by the covered part's share, so the box sits in the middle of the free part.
    shift = covered * distance * tan * aspect
    look_at = centre + np.array([shift, 0.0, 0.0])
    return CameraPose(look_at + distance * view / np.linalg.norm(view), look_at)
