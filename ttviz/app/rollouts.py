"""Rollouts the app plays (no viser): a view's warped trajectory or a demonstration executed in MuJoCo with its
frames, grasp events and knot verdict (a replayed attempt's are laid out by `ttviz.app.failures`)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from ttviz.app import scene
from ttviz.errors import InvalidInputError
from ttviz.trajectory import GRIPPERS, Trajectory

if TYPE_CHECKING:
    from ttviz.app.compute import WarpView
    from ttviz.app.scenes import TestScene
    from ttviz.engine.explain import FaultSite
    from ttviz.library import LibraryEntry
    from ttviz.sim import RopeWorld
    from ttviz.sim.types import Frames


class TimelineEvent(Protocol):
    """A grasp event on a rollout's timeline (a simulator `GraspEvent`, or a replay's steps laid end to end)."""

    @property
    def gripper(self) -> str: ...
    @property
    def time(self) -> float: ...
    @property
    def kind(self) -> str: ...


@dataclass(frozen=True)
class Rollout:
    """A recorded execution: frames (times (F,), rope_nodes (F, V, 3), T_world_tool/opening per gripper),
    grasp events, status, and the knot verdict on the settled final rope."""

    label: str
    times: np.ndarray
    rope_nodes: np.ndarray
    T_world_tool: dict[str, np.ndarray]
    opening: dict[str, np.ndarray]
    events: tuple[TimelineEvent, ...]
    status: str
    knot: bool
    crossings: int
    wall_s: float
    diagram: np.ndarray | None = None  # (H, W, 3) uint8: the final rope's crossing diagram
    beside: Rollout | None = None  # played beside this one (the demonstration's own execution of a step)
    fault: FaultSite | None = None  # where the simulator fault that ended it happened (also a "fault" event)
    attempt: int | None = None  # the failed attempt it shows (index into the run's failures), with its step
    step: int | None = None


def verdict_of(final_nodes: np.ndarray) -> tuple[bool, int, np.ndarray]:
    """(overhand knot?, number of crossings, crossing diagram) of a settled final rope (V, 3)."""
    from ttviz.app.diagram import crossing_diagram
    from ttviz.knots import crossings, is_overhand

    knot, n = bool(is_overhand(final_nodes)), len(crossings(final_nodes))
    title = "overhand knot" if knot else f"no knot ({n} crossings)"
    return knot, n, crossing_diagram(final_nodes, title=title)


def rollout_from_frames(
    label: str,
    frames: Frames,
    events: tuple[TimelineEvent, ...],
    status: str,
    final_nodes: np.ndarray,
    wall_s: float,
) -> Rollout:
    knot, n_crossings, diagram = verdict_of(final_nodes)
    return Rollout(
        label=label,
        times=np.asarray(frames.times),
        rope_nodes=np.asarray(frames.rope_nodes),
        T_world_tool={g: np.asarray(frames.T_world_tool[g]) for g in GRIPPERS},
        opening={g: np.asarray(frames.opening[g]) for g in GRIPPERS},
        events=tuple(events),
        status=status,
        knot=knot,
        crossings=n_crossings,
        wall_s=wall_s,
        diagram=diagram,
    )


def execute_view(world: RopeWorld, test: TestScene, view: WarpView, *, record_fps: float = 30.0) -> Rollout:
    """Execute the view's warped trajectory from the test state in MuJoCo, recording frames."""
    label = f"{scene.WARP_LABELS[view.method]} from {view.chain[-1]} to {test.label}"
    return _execute(world, test.rope(), view.trajectory, label, record_fps=record_fps)


def demonstration_rollout(world: RopeWorld, entry: LibraryEntry, *, record_fps: float = 30.0) -> Rollout:
    """The entry's own trajectory executed from its own rope state: what the demonstration did."""
    return _execute(world, entry.nodes, entry.trajectory, f"demonstration {entry.id}", record_fps=record_fps)


def _execute(world: RopeWorld, nodes: np.ndarray, trajectory: Trajectory, label: str, *, record_fps: float) -> Rollout:
    t0 = time.perf_counter()
    world.reset(nodes)
    world.move_grippers_away()
    result = world.execute(trajectory, record_fps=record_fps)
    world.settle()
    if result.frames is None:
        raise InvalidInputError("rollout: the simulator recorded no frames")
    status = "misgrasp" if result.misgrasp else "ok"
    if result.fault is not None:
        status = f"sim_fault ({result.fault.kind}): {result.fault.message}"
    if result.slips:
        status += f", {len(result.slips)} slip(s)"
    events = tuple(sorted(result.grasps + result.slips, key=lambda e: e.time))
    return rollout_from_frames(label, result.frames, events, status, world.rope_nodes(), time.perf_counter() - t0)
