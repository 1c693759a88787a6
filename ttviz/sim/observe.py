"""Rope point clouds: surface sampling, an offscreen depth camera with rope segmentation, voxel downsampling."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Literal

import mujoco
import numpy as np

from ttviz.geometry import voxel_cells_grids
from ttviz.geometry import voxel_downsample as voxel_downsample  # re-exported: the world downsamples with it

if TYPE_CHECKING:
    from ttviz.sim.config import RopeConfig

Mode = Literal["surface", "depth"]


def surface_points(
    nodes: np.ndarray, radius: float, rng: np.random.Generator, *, samples: int, noise: float
) -> np.ndarray:
    """(samples, 3) points uniform in arc length on the tube of `radius` around the (V, 3) polyline, plus
    isotropic Gaussian noise of std `noise`."""
    seg = np.diff(nodes, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    s = rng.uniform(0.0, cum[-1], samples)
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    t = (s - cum[k]) / np.maximum(seg_len[k], 1e-12)
    axis_pts = nodes[k] + t[:, None] * seg[k]
    u = seg[k] / np.maximum(seg_len[k], 1e-12)[:, None]
    # Any unit vector not parallel to the segment seeds an orthonormal frame around it.
    helper = np.where(np.abs(u[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    e1 = np.cross(u, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(u, e1)
    phi = rng.uniform(0.0, 2.0 * math.pi, samples)
    pts = axis_pts + radius * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
    return pts + rng.normal(0.0, noise, pts.shape) if noise > 0 else pts


def surface_cells(
    nodes: np.ndarray, config: RopeConfig, rng: np.random.Generator, grids: int
) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """The surface sensor's observation of the rope with nodes (V, 3) (`RopeWorld.observe_cells`, "surface"):
    grids² (M_k, 3) clouds of the same sampled points and the first grid's (M_0,) int cell counts."""
    points = surface_points(nodes, config.radius, rng, samples=config.surface_samples, noise=config.surface_noise)
    clouds, counts = voxel_cells_grids(points, config.voxel_size, config.max_points, grids)
    return clouds, counts[0]


class DepthCamera:
    """Offscreen renderer of the world's overhead camera; created once per world and reused."""

    def __init__(self, model: mujoco.MjModel, camera: str, flex_id: int, width: int, height: int) -> None:
        self.model = model
        self.camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        self.flex_id = flex_id
        self.width, self.height = width, height
        self.renderer = mujoco.Renderer(model, height, width)
        # A private MjData: rendering needs mj_forward, which must not touch the simulation's data.
        self.scratch = mujoco.MjData(model)
        f = 0.5 * height / math.tan(math.radians(model.cam_fovy[self.camera_id]) / 2.0)
        u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
        # Camera frame: x right, y up, looking along -z; image row 0 is the top.
        self.rays = np.stack([(u - width / 2.0) / f, -(v - height / 2.0) / f, -np.ones_like(u)], axis=-1)

    def rope_points(self, data: mujoco.MjData, rng: np.random.Generator, *, noise: float) -> np.ndarray:
        """(P, 3) world points of the pixels that see the rope, depth perturbed by Gaussian noise of std `noise`."""
        m, d = self.model, self.scratch
        d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = data.qpos, data.mocap_pos, data.mocap_quat
        mujoco.mj_forward(m, d)
        r = self.renderer
        r.enable_segmentation_rendering()
        r.update_scene(d, camera=self.camera_id)
        seg = r.render()
        r.disable_segmentation_rendering()
        r.enable_depth_rendering()
        r.update_scene(d, camera=self.camera_id)
        depth = r.render()
        r.disable_depth_rendering()
        mask = (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_FLEX)) & (seg[..., 0] == self.flex_id)
        z = depth[mask].astype(np.float64)
        if noise > 0:
            z = z + rng.normal(0.0, noise, z.shape)
        pts_cam = self.rays[mask] * z[:, None]
        R = d.cam_xmat[self.camera_id].reshape(3, 3)
        return pts_cam @ R.T + d.cam_xpos[self.camera_id]

    def close(self) -> None:
        self.renderer.close()
