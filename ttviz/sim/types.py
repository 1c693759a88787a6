"""Result and state types of the rope world (frozen dataclasses, numpy only)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from ttviz.trajectory import GripperName

Status = Literal["ok", "sim_fault"]
FaultKind = Literal["overstretch", "off_table", "unstable"]
GraspKind = Literal["grasp", "release", "misgrasp"]
FAULT_KINDS: tuple[FaultKind, ...] = ("overstretch", "off_table", "unstable")


@dataclass(frozen=True)
class SimFault:
    """Why the simulator stopped an execution or a settle: overstretch (an edge beyond `max_stretch`), off_table
    (a vertex fell off the table), unstable (MuJoCo reset the data on a bad state, or NaN/inf)."""

    kind: FaultKind
    message: str


@dataclass(frozen=True)
class SettleResult:
    """Outcome of `RopeWorld.settle`.

    converged: the largest vertex motion over one settle window fell below the tolerance before the time cap.
    max_motion: that largest motion (m) over the last window. sim_time: simulated seconds spent settling.
    On a fault the state is restored to the one before settling.
    """

    converged: bool
    max_motion: float
    sim_time: float
    fault: SimFault | None = None

    @property
    def status(self) -> Status:
        return "ok" if self.fault is None else "sim_fault"


@dataclass(frozen=True)
class GraspEvent:
    """A close or open of one gripper at a waypoint. vertex: the first of the two held vertices (or None)."""

    gripper: GripperName
    waypoint: int
    time: float
    kind: GraspKind
    vertex: int | None


@dataclass(frozen=True)
class SlipEvent:
    """The held rope slid through one gripper's fingers: the pull along the rope exceeded the grip force limit.

    time: simulated time of the first slide; waypoint: the one being moved to. vertices: rope vertices that passed
    through the fingers (0 for a slip shorter than the rest); consecutive slides in one direction during one move
    are one event. vertex: first held vertex afterwards, None when the rope slid out past its end (the gripper then
    holds nothing). force: the largest pull (N).
    """

    gripper: GripperName
    waypoint: int
    time: float
    vertices: int
    vertex: int | None
    force: float
    kind: Literal["slip"] = "slip"


@dataclass(frozen=True)
class Frames:
    """Recorded playback. times (F,) simulated seconds; rope_nodes (F, V, 3); T_world_tool[name] (F, 4, 4);
    opening[name] (F,) normalised (1 open, 0 closed)."""

    times: np.ndarray
    rope_nodes: np.ndarray
    T_world_tool: dict[str, np.ndarray]
    opening: dict[str, np.ndarray]


@dataclass(frozen=True)
class ExecutionResult:
    """Outcome of `RopeWorld.execute`.

    fault: the physics fault that stopped it, or None; the world was then restored to its state at the start of
    the execution. grasps: closes and opens in order; slips: grasps that slid. sim_time and wall_time: simulated
    and wall-clock seconds the execution took.
    """

    fault: SimFault | None
    grasps: tuple[GraspEvent, ...]
    slips: tuple[SlipEvent, ...]
    frames: Frames | None
    sim_time: float
    wall_time: float

    @property
    def status(self) -> Status:
        return "ok" if self.fault is None else "sim_fault"

    @property
    def misgrasp(self) -> bool:
        """Some close found no rope between the fingers."""
        return any(e.kind == "misgrasp" for e in self.grasps)


@dataclass(frozen=True)
class SimState:
    """Everything the future of a `RopeWorld` depends on.

    physics: MuJoCo's mjSTATE_INTEGRATION | mjSTATE_PLASTIC vector (time, qpos, qvel, warm start, mocap poses,
    active equalities, ...). eq_obj2id (E,), eq_data (E, 11): targets and anchors of the grasp equalities, which
    live in the model. held (2,): first held vertex per gripper (left, right), -1 if none. opening (2,).
    """

    physics: np.ndarray
    eq_obj2id: np.ndarray
    eq_data: np.ndarray
    held: np.ndarray
    opening: np.ndarray
