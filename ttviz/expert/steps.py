"""The three steps (loop, tuck, tighten), sharing one `StepContext`, and running them: `tie_overhand` with
feedback, `replay` open-loop with the step protocol shared with `ttviz demos verify` and the engine."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ttviz.errors import InvalidInputError
from ttviz.expert.plan import (
    DEFAULT_SETTINGS,
    N_STEPS,
    STEP_NAMES,
    ExpertFailure,
    ExpertSettings,
    LoopPlan,
    Rope,
    XYCrossing,
    perp,
    plan_loop,
    unit,
    up,
    xy_crossings,
)
from ttviz.expert.segments import Segments, half_table, on_table, table_z
from ttviz.geometry import point_at_fraction, polyline_length
from ttviz.trajectory import GRIPPERS, Trajectory

if TYPE_CHECKING:
    from ttviz.sim import RopeWorld


@dataclass(frozen=True)
class StepContext:
    """What a step works with: the world, the plan and settings, the rope read in the plan's parameterisation
    (its nodes (V, 3) and length L at the step's start), the step's segment builder and the height of the rope
    lying on the table. One per step (`start`)."""

    world: RopeWorld
    plan: LoopPlan
    s: ExpertSettings
    rope: Rope
    nodes: np.ndarray
    L: float
    seg: Segments
    z0: float

    @staticmethod
    def start(world: RopeWorld, plan: LoopPlan, s: ExpertSettings) -> StepContext:
        rope = Rope(world, plan.flip)
        seg = Segments(world)
        nodes = rope.nodes()
        return StepContext(world, plan, s, rope, nodes, polyline_length(nodes), seg, table_z(world))


def _loop_crossing(nodes: np.ndarray, s: ExpertSettings) -> XYCrossing:
    """The loop's crossing: the working part passes over the standing part (lower strand under)."""
    cands = [c for c in xy_crossings(nodes) if c.over == "upper" and c.lower > s.pin_fraction * 0.5]
    if not cands:
        raise ExpertFailure("no loop: the end does not cross over the standing part")
    return min(cands, key=lambda c: c.lower)


def _step_loop(ctx: StepContext) -> Trajectory:
    plan, s, rope, seg, z0, L = ctx.plan, ctx.s, ctx.rope, ctx.seg, ctx.z0, ctx.L
    seg.grasp("left", rope, s.pin_fraction, s)
    seg.grasp("right", rope, s.end_fraction, s)
    pin = point_at_fraction(rope.nodes(), s.pin_fraction)
    origin, u, v = pin[:2], plan.u, plan.side * perp(plan.u)
    work_len = (s.end_fraction - s.pin_fraction) * L * s.straight_fraction

    def at(x: float, y: float, h: float) -> np.ndarray:
        return np.append(origin + x * u + y * v, z0 + h)

    # straighten: drag the end away from the pin (lifted a little so it does not snag)
    seg.move(s.work_speed, right=seg.position("right") + up(s.drag_height))
    seg.move(s.work_speed, right=at(work_len, 0.0, s.drag_height))
    seg.move(s.work_speed, right=at(work_len, 0.0, s.sweep_height))
    # sweep a half circle from the end round to the crossing point on the standing part, then past it
    c = s.crossing_offset
    m, R = (work_len + c) / 2, (work_len - c) / 2
    for phi in np.linspace(0, math.pi, 19)[1:]:
        seg.move(s.work_speed, right=at(m + R * math.cos(phi), R * math.sin(phi), s.sweep_height))
    seg.move(s.work_speed, right=at(c, -s.lay_offset, s.sweep_height))
    seg.move(s.work_speed, right=at(c, -s.lay_offset, 0.0))
    seg.run()
    # pull the tail outwards until the loop is short enough (feedback on the crossing)
    pulled = 0.0
    while True:
        cross = _loop_crossing(rope.nodes(), s)
        loop = (cross.upper - cross.lower) * L
        if loop <= s.loop_length or pulled >= s.max_pull:
            break
        step = min(s.pull_increment, loop - s.loop_length + 0.005)
        pulled += step
        seg.move(s.work_speed, right=at(c, -s.lay_offset - pulled, 0.0))
        seg.run()
    if loop > s.loop_length + 0.05:
        raise ExpertFailure(f"loop stayed {loop:.2f} m long after pulling the tail {pulled:.2f} m")
    seg.release(s, "right")
    seg.release(s, "left")
    return seg.trajectory()


def _step_tuck(ctx: StepContext) -> Trajectory:
    world, s, rope, seg, z0, nodes, L = ctx.world, ctx.s, ctx.rope, ctx.seg, ctx.z0, ctx.nodes, ctx.L
    cross = _loop_crossing(nodes, s)
    f_strand = cross.lower + s.tunnel_offset / L
    # take the tail end first: with the strand lifted the rope keeps sliding for a while
    seg.grasp("right", rope, s.end_fraction, s)
    seg.grasp("left", rope, f_strand, s)
    q = seg.position("left")
    seg.move(s.work_speed, left=np.append(q[:2], z0 + s.tunnel_height))
    seg.run()
    # the lift reshapes a small loop: aim at where the loop is now
    loop_pts = point_at_fraction(rope.nodes(), np.linspace(cross.lower, cross.upper, 25))[:, :2]
    centre = loop_pts.mean(axis=0)
    n = unit(centre - q[:2])
    far = float(np.max((loop_pts - centre) @ n))
    h = z0 + s.thread_height - world.config.radius
    seg.move(s.work_speed, right=np.append(seg.position("right")[:2], h))
    seg.move(s.work_speed, right=np.append(q[:2] - s.entry_distance * n, h))
    seg.move(s.work_speed, right=np.append(q[:2], h))
    seg.move(s.work_speed, right=np.append(centre, h))
    seg.run()
    # lay the lifted strand down on the tail, then take the tail over the loop's far side
    seg.move(s.work_speed, left=np.append(q[:2], z0 + 0.005))
    seg.release(s, "left")
    beyond = centre + (far + s.beyond_distance) * n
    seg.move(s.work_speed, right=np.append(centre, z0 + s.over_height))
    seg.move(s.work_speed, right=np.append(beyond, z0 + s.over_height))
    seg.move(s.work_speed, right=np.append(beyond, z0))
    seg.release(s, "right")
    return seg.trajectory()


def _step_tighten(ctx: StepContext) -> Trajectory:
    world, s, rope, seg, z0, nodes, L = ctx.world, ctx.s, ctx.rope, ctx.seg, ctx.z0, ctx.nodes, ctx.L
    seg.grasp("left", rope, 1.0 - s.tighten_fraction, s)
    seg.grasp("right", rope, s.tighten_fraction, s)
    # pull each end away from the knot, blended with the line through both ends so that ends leaving the knot at
    # an angle do not drag it sideways
    centre = np.mean([c.position for c in xy_crossings(nodes)] or [nodes[:, :2].mean(axis=0)], axis=0)
    axis = unit(seg.position("right")[:2] - seg.position("left")[:2])
    dirs = {
        "left": unit(unit(seg.position("left")[:2] - centre) - axis),
        "right": unit(unit(seg.position("right")[:2] - centre) + axis),
    }
    seg.move(s.work_speed, **{g: seg.position(g) + up(s.tighten_lift) for g in GRIPPERS})
    seg.run()
    rest = world.config.length / (world.config.n_vertices - 1)
    for _ in range(int(L / s.tighten_increment)):
        span = float(np.linalg.norm(seg.position("left")[:2] - seg.position("right")[:2]))
        stretch = float(np.linalg.norm(np.diff(world.rope_nodes(), axis=0), axis=1).max()) / rest
        if span >= s.tighten_span * L or stretch >= s.max_tighten_stretch:
            break
        targets = {g: seg.position(g) + np.append(s.tighten_increment * dirs[g], 0) for g in GRIPPERS}
        targets = {g: p for g, p in targets.items() if on_table(world, p[:2], s.table_margin)}
        if not targets:
            break
        seg.move(s.work_speed, **targets)
        seg.run()
    seg.move(s.work_speed, **{g: np.append(seg.position(g)[:2], z0) for g in GRIPPERS})
    seg.release(s, "left", "right")
    return seg.trajectory()


_STEPS = (_step_loop, _step_tuck, _step_tighten)


# ---------------------------------------------------------------------------------------------------------------
# Running the expert and replaying its trajectories


@dataclass(frozen=True)
class ExpertStep:
    """One executed step: cloud (N, 3) and nodes (V, 3) at its start, the trajectory executed, and the knot
    determinant after it settled (1 unknot, 3 overhand)."""

    cloud: np.ndarray
    nodes: np.ndarray
    trajectory: Trajectory
    determinant_after: int


@dataclass(frozen=True)
class ExpertRun:
    """The expert's attempt: the steps it completed and, if it stopped early, why."""

    plan: LoopPlan | None
    steps: tuple[ExpertStep, ...]
    final_nodes: np.ndarray
    failure: str | None

    @property
    def tied(self) -> bool:
        return self.failure is None and len(self.steps) == N_STEPS and self.steps[-1].determinant_after == 3


def _determinant(nodes: np.ndarray) -> int:
    from ttviz.knots import knot_determinant

    return int(knot_determinant(nodes))


def tie_overhand(
    world: RopeWorld,
    initial_nodes: np.ndarray,
    rng: np.random.Generator,
    *,
    settings: ExpertSettings = DEFAULT_SETTINGS,
) -> ExpertRun:
    """Reset the world to `initial_nodes` (V, 3) and tie an overhand knot in three steps with feedback."""
    if not isinstance(rng, np.random.Generator):
        raise InvalidInputError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    world.reset(initial_nodes)
    steps: list[ExpertStep] = []
    plan = None
    try:
        plan = plan_loop(world.rope_nodes(), half_table(world), settings)
        for name, step in zip(STEP_NAMES, _STEPS, strict=True):
            world.move_grippers_away()
            cloud = world.observe(rng)
            nodes = world.rope_nodes()
            try:
                traj = step(StepContext.start(world, plan, settings))
            except ExpertFailure as exc:
                raise ExpertFailure(f"step {name}: {exc}") from exc
            settled = world.settle()
            if settled.fault is not None:
                raise ExpertFailure(f"step {name}: simulator fault while settling: {settled.fault.message}")
            steps.append(ExpertStep(cloud, nodes, traj, _determinant(world.rope_nodes())))
    except ExpertFailure as exc:
        return ExpertRun(plan, tuple(steps), world.rope_nodes(), str(exc))
    return ExpertRun(plan, tuple(steps), world.rope_nodes(), None)


@dataclass(frozen=True)
class DemoReplay:
    """An open-loop replay: per step the cloud (N, 3) and nodes (V, 3) at its start, the determinant after it;
    sim_error: the fault's message if a step faulted (then the later steps were not run); cell_counts: per step
    the (N,) sensed points in each of the cloud's cells (`RopeWorld.observe_cells`)."""

    clouds: tuple[np.ndarray, ...]
    nodes: tuple[np.ndarray, ...]
    determinants: tuple[int, ...]
    final_nodes: np.ndarray
    sim_error: str | None
    cell_counts: tuple[np.ndarray, ...] = ()

    @property
    def tied(self) -> bool:
        return self.sim_error is None and bool(self.determinants) and self.determinants[-1] == 3


def replay(
    world: RopeWorld, initial_nodes: np.ndarray, trajectories: list[Trajectory], rng: np.random.Generator
) -> DemoReplay:
    """Replay step trajectories open-loop from `initial_nodes` with the shared step protocol."""
    world.reset(initial_nodes)
    clouds, nodes, dets, counts = [], [], [], []

    def result(error: str | None) -> DemoReplay:
        return DemoReplay(tuple(clouds), tuple(nodes), tuple(dets), world.rope_nodes(), error, tuple(counts))

    for traj in trajectories:
        world.move_grippers_away()
        (cloud,), cell_counts = world.observe_cells(rng, 1)  # `observe`'s cloud and draws
        clouds.append(cloud)
        counts.append(cell_counts)
        nodes.append(world.rope_nodes())
        executed = world.execute(traj)
        if executed.fault is not None:
            return result(executed.fault.message)
        settled = world.settle()
        if settled.fault is not None:
            return result(settled.fault.message)
        dets.append(_determinant(world.rope_nodes()))
    return result(None)
