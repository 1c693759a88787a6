"""Executing short segments with feedback: waypoints built from the grippers' current poses, executed, kept."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ttviz.errors import InvalidInputError
from ttviz.expert.plan import ExpertFailure, ExpertSettings, Rope, tangent_at, tool_down
from ttviz.geometry import point_at_fraction
from ttviz.trajectory import GRIPPERS, GripperName, GripperTrajectory, Trajectory

if TYPE_CHECKING:
    from ttviz.sim import RopeWorld


def table_z(world: RopeWorld) -> float:
    """Height of the rope's centre line lying on the table."""
    return world.config.table_height + world.config.radius


def half_table(world: RopeWorld) -> tuple[float, float]:
    return world.config.table_size[0] / 2, world.config.table_size[1] / 2


def on_table(world: RopeWorld, xy: np.ndarray, margin: float) -> bool:
    hx, hy = half_table(world)
    return bool(abs(xy[0]) <= hx - margin and abs(xy[1]) <= hy - margin)


class Segments:
    """Builds waypoints from the grippers' current poses, executes them, and keeps everything executed."""

    def __init__(self, world: RopeWorld) -> None:
        self.world = world
        poses = world.gripper_poses()
        openings = world.gripper_openings()
        self.pose = {g: poses[g].copy() for g in GRIPPERS}
        self.opening = {g: float(openings[g]) for g in GRIPPERS}
        self.pending: list[tuple[dict[str, np.ndarray], dict[str, float], float]] = []
        self.executed: list[Trajectory] = []

    def _push(self, speed: float) -> None:
        self.pending.append(({g: self.pose[g].copy() for g in GRIPPERS}, dict(self.opening), speed))

    def move(self, speed: float, **targets: np.ndarray) -> None:
        """One waypoint: each named gripper goes to the (3,) position, the others stay."""
        for g, p in targets.items():
            self.pose[g][:3, 3] = p
        self._push(speed)

    def set_opening(self, speed: float, **openings: float) -> None:
        self.opening.update(openings)
        self._push(speed)

    def position(self, g: GripperName) -> np.ndarray:
        return self.pose[g][:3, 3].copy()

    def run(self) -> None:
        if not self.pending:
            return
        traj = Trajectory(
            *(
                GripperTrajectory(np.stack([w[0][g] for w in self.pending]), np.array([w[1][g] for w in self.pending]))
                for g in GRIPPERS
            ),
            speed=np.array([w[2] for w in self.pending]),
        )
        self.pending = []
        try:
            result = self.world.execute(traj)
        except InvalidInputError as exc:  # a waypoint outside the workspace: this rope state defeats the script
            raise ExpertFailure(str(exc)) from exc
        if result.fault is not None:
            raise ExpertFailure(f"simulator fault: {result.fault.message}")
        if result.misgrasp:
            who = [e.gripper for e in result.grasps if e.kind == "misgrasp"]
            raise ExpertFailure(f"{', '.join(who)} gripper closed on nothing")
        self.executed.append(traj)

    def trajectory(self) -> Trajectory:
        self.run()
        return Trajectory.concatenate(self.executed)

    def grasp(self, g: GripperName, rope: Rope, fraction: float, s: ExpertSettings) -> None:
        """Grasp the rope at an arc-length fraction: approach from above with the fingers across it, descend to its
        centre line, close. The target is re-read from the rope before descending and before closing, since a
        rope that was just released may still creep."""
        z0 = table_z(self.world)
        for height, speed in ((s.approach_height, s.free_speed), (0.0, s.work_speed), (0.0, s.work_speed)):
            nodes = rope.nodes()
            point = np.append(point_at_fraction(nodes, fraction)[:2], z0 + height)
            self.pose[g][:3, :3] = tool_down(tangent_at(nodes, fraction))
            self.move(speed, **{g: point})
            self.run()
        self.set_opening(s.work_speed, **{g: 0.0})
        self.run()
        if self.world.held_vertices()[g] is None:
            raise ExpertFailure(f"{g} gripper did not grasp the rope")

    def release(self, s: ExpertSettings, *names: GripperName) -> None:
        self.set_opening(s.work_speed, **{g: 1.0 for g in names})
        for g in names:
            self.pose[g][:3, 3] += [0.0, 0.0, s.approach_height]
        self._push(s.free_speed)
        self.run()
