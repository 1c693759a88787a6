"""`ttviz bench sim`: steps/s and real-time factor of the default rope while both grippers drag it.

Each run resets a gently curved rope, grasps it near both ends, then times only the dragging: both grippers
sweep circles of `radius` at `speed` (out of phase), so the rope slides on the table and bends. One process,
then `processes` processes at once (multiprocessing, spawn), each running the same scenario.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass


@dataclass(frozen=True)
class BenchSimConfig:
    """Dragging scenario and process counts of `ttviz bench sim`."""

    drag_time: float = 6.0
    """Simulated seconds of two-gripper dragging timed per run."""
    speed: float = 0.2
    """Gripper speed along the circular sweep (m/s)."""
    radius: float = 0.08
    """Radius of each gripper's circular sweep (m)."""
    processes: int = 2
    """Processes in the parallel run (0 skips it)."""
    repeats: int = 2
    """Single-process runs; the fastest is reported."""


def _drag_once(config: BenchSimConfig) -> dict[str, float]:
    import time

    import numpy as np

    from ttviz.geometry import make_pose
    from ttviz.sim import RopeWorld
    from ttviz.trajectory import GripperTrajectory, Trajectory

    world = RopeWorld()
    s = np.linspace(0.0, 1.0, 40)
    world.reset(np.stack([s - 0.5, 0.05 * np.sin(2 * math.pi * s), np.zeros_like(s)], axis=1))
    nodes = world.rope_nodes()
    down = np.diag([1.0, -1.0, -1.0])
    grasp_at = {"left": nodes[5], "right": nodes[-6]}

    def shift(p: np.ndarray, dx: float, dy: float, dz: float) -> np.ndarray:
        return p + np.array([dx, dy, dz])

    def poses(points: np.ndarray) -> np.ndarray:
        return np.stack([make_pose(down, p) for p in points])

    # Grasp: above, down, close, lift 3 cm.
    grasp = {}
    for g, p in grasp_at.items():
        pts = np.array([shift(p, 0, 0, 0.05), p, p, shift(p, 0, 0, 0.03)])
        grasp[g] = GripperTrajectory(poses(pts), np.array([1.0, 1.0, 0.0, 0.0]))
    first = world.execute(Trajectory(grasp["left"], grasp["right"]))
    if first.status != "ok" or any(e.kind != "grasp" for e in first.grasps):
        raise RuntimeError(f"bench scenario failed to grasp: {first.fault} {first.grasps}")
    n_laps = max(1.0, config.drag_time * config.speed / (2 * math.pi * config.radius))
    n_way = max(8, int(48 * n_laps))
    phi = np.linspace(0.0, 2 * math.pi * n_laps, n_way)
    drag = {}
    for k, (g, p) in enumerate(grasp_at.items()):
        centre = shift(p, (-1) ** k * config.radius, 0.0, 0.03)
        a = phi + (math.pi if k == 0 else 0.0)
        pts = centre + config.radius * np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
        drag[g] = GripperTrajectory(poses(pts), np.zeros(n_way))
    wall0 = time.perf_counter()
    result = world.execute(Trajectory(drag["left"], drag["right"], speed=np.full(n_way, config.speed)))
    wall = time.perf_counter() - wall0
    if result.fault is not None:
        raise RuntimeError(f"bench drag faulted: {result.fault.message}")
    steps = result.sim_time / world.config.timestep
    return {"sim_time": result.sim_time, "wall_time": wall, "steps_per_s": steps / wall, "rtf": result.sim_time / wall}


def main(config: BenchSimConfig) -> int:
    import multiprocessing as mp
    import os
    import time

    from ttviz.sim import RopeConfig

    rope = RopeConfig()
    single = max((_drag_once(config) for _ in range(max(1, config.repeats))), key=lambda r: r["steps_per_s"])
    out: dict[str, object] = {
        "bench": "sim",
        "rope": {"n_vertices": rope.n_vertices, "length": rope.length, "timestep": rope.timestep},
        "drag": {"sim_time": round(single["sim_time"], 3), "speed": config.speed, "radius": config.radius},
        "cpu_count": os.cpu_count(),
        "single": {"steps_per_s": round(single["steps_per_s"], 1), "rtf": round(single["rtf"], 2)},
    }
    if config.processes > 0:
        ctx = mp.get_context("spawn")
        with ctx.Pool(config.processes) as pool:
            wall0 = time.perf_counter()
            runs = pool.map(_drag_once, [config] * config.processes)
            wall = time.perf_counter() - wall0
        total = sum(r["steps_per_s"] for r in runs)
        out["parallel"] = {
            "processes": config.processes,
            "steps_per_s_each": [round(r["steps_per_s"], 1) for r in runs],
            "rtf_each": [round(r["rtf"], 2) for r in runs],
            "steps_per_s_total": round(total, 1),
            "scaling": round(total / single["steps_per_s"], 2),
            "wall_time": round(wall, 2),
        }
    print(json.dumps(out))
    return 0
