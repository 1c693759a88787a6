"""A scripted overhand-knot expert that reads the privileged rope state (SPEC §9), and the demonstrations it makes.

The expert ties the knot in three steps, each one library entry:

1. loop: pin the rope at 20 % of its length (left gripper), take the working end (right gripper), straighten the
   working part by dragging the end away from the pin, sweep the end low round a wide arc in the rope's own frame
   (origin at the pin, axis pin -> end), cross over the standing part, lay it down, and pull the tail until the
   loop (the rope between the two passes of the crossing) is about 25 cm long.
2. tuck: lift the loop strand just past the crossing (left) to open a tunnel, slide the tail end at table height
   under it through the loop (right) and lay it down beyond the loop's far side.
3. tighten: take both ends, lift them 3 cm and pull them radially apart from the knot until they are 0.9 L apart.

Grasp points are arc-length fractions and waypoints are placed in the rope's frame, so the script adapts to the
rope's shape, position and orientation. Inside a step the expert executes short segments and reads the state
between them (feedback); the step's stored trajectory is the concatenation of what it executed. Each step follows
the protocol shared with `ttviz demos verify` and the engine: `move_grippers_away(); cloud = observe(rng);
execute(...); settle()`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from ttviz.errors import InvalidInputError
from ttviz.geometry import cumulative_arclength, point_at_fraction, polyline_length
from ttviz.trajectory import GRIPPERS, GripperName, GripperTrajectory, Trajectory

if TYPE_CHECKING:
    from ttviz.library import Library
    from ttviz.sim import RopeWorld

N_STEPS = 3
STEP_NAMES = ("loop", "tuck", "tighten")


@dataclass(frozen=True)
class ExpertSettings:
    """Distances in metres (of a rope of length L = the world's rope length), speeds in m/s."""

    pin_fraction: float = 0.2
    end_fraction: float = 0.98  # grasp point of an end: 2 % of the rope from its end
    free_speed: float = 0.5
    work_speed: float = 0.4
    approach_height: float = 0.06  # above the rope before descending to grasp
    drag_height: float = 0.02  # end height while straightening
    straight_fraction: float = 0.97  # straightened pin-to-end distance / rest length of that part
    sweep_height: float = 0.04
    crossing_offset: float = 0.15  # where, from the pin along the standing part, the end crosses over
    lay_offset: float = 0.06  # how far past the standing part the end is laid down
    loop_length: float = 0.32
    pull_increment: float = 0.02
    max_pull: float = 0.5
    tunnel_offset: float = 0.07  # arc length past the crossing of the lifted loop strand
    tunnel_height: float = 0.06
    thread_height: float = 0.012  # tail end height above the table while sliding under the lifted strand
    entry_distance: float = 0.07  # start of the slide, outside the loop
    beyond_distance: float = 0.15  # where past the loop's far side the tail is laid down
    over_height: float = 0.05  # tail end height when passing over the loop's far side
    tighten_fraction: float = 0.96  # grasp points of the ends when tightening (an end slides into the knot)
    tighten_lift: float = 0.03
    tighten_span: float = 0.9  # end-to-end distance / L at which pulling stops
    tighten_increment: float = 0.02
    max_tighten_stretch: float = 1.08  # stop pulling earlier if an edge stretches this much
    table_margin: float = 0.05


class ExpertFailure(Exception):
    """The expert could not complete a step (internal control flow; reported in `ExpertRun.failure`)."""


# ---------------------------------------------------------------------------------------------------------------
# Geometry helpers


def _up(h: float) -> np.ndarray:
    return np.array([0.0, 0.0, h])


def _perp(v: np.ndarray) -> np.ndarray:
    return np.array([-v[1], v[0]])


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        raise ExpertFailure("degenerate direction")
    return v / n


def tool_down(tangent_xy: np.ndarray) -> np.ndarray:
    """(3, 3) top-grasp tool rotation: z down, fingers (x) across the rope's horizontal tangent."""
    x = np.append(_unit(_perp(np.asarray(tangent_xy, dtype=np.float64)[:2])), 0.0)
    z = np.array([0.0, 0.0, -1.0])
    return np.column_stack([x, np.cross(z, x), z])


def tangent_at(nodes: np.ndarray, fraction: float) -> np.ndarray:
    """(2,) unit horizontal tangent (direction of increasing arc length) at an arc-length fraction."""
    d = 0.02
    a = point_at_fraction(nodes, max(0.0, fraction - d))
    b = point_at_fraction(nodes, min(1.0, fraction + d))
    return _unit((b - a)[:2])


@dataclass(frozen=True)
class XYCrossing:
    """A crossing of the rope's table-plane projection: arc fractions of both strands, the over strand, position."""

    lower: float  # arc fraction of the strand met first along the rope
    upper: float  # arc fraction of the strand met second
    over: Literal["lower", "upper"]
    position: np.ndarray  # (2,)


def xy_crossings(nodes: np.ndarray) -> list[XYCrossing]:
    """All proper crossings of non-adjacent segments of the (V, 3) rope's xy projection, ordered by `lower`."""
    p = nodes[:, :2]
    a, b = p[:-1], p[1:]
    i, j = np.triu_indices(len(a), k=2)
    d1, d2 = b[i] - a[i], b[j] - a[j]
    denom = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    ok = np.abs(denom) > 1e-15
    r = a[j] - a[i]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (r[:, 0] * d2[:, 1] - r[:, 1] * d2[:, 0]) / denom
        u = (r[:, 0] * d1[:, 1] - r[:, 1] * d1[:, 0]) / denom
    hit = ok & (t > 0) & (t < 1) & (u > 0) & (u < 1)
    s = cumulative_arclength(nodes)
    L = s[-1]
    out = []
    for k in np.flatnonzero(hit):
        ii, jj, tt, uu = i[k], j[k], t[k], u[k]
        z_i = nodes[ii, 2] + tt * (nodes[ii + 1, 2] - nodes[ii, 2])
        z_j = nodes[jj, 2] + uu * (nodes[jj + 1, 2] - nodes[jj, 2])
        fi = (s[ii] + tt * (s[ii + 1] - s[ii])) / L
        fj = (s[jj] + uu * (s[jj + 1] - s[jj])) / L
        out.append(XYCrossing(float(fi), float(fj), "lower" if z_i > z_j else "upper", a[ii] + tt * d1[k]))
    return sorted(out, key=lambda c: c.lower)


def crossing_pattern(nodes: np.ndarray) -> str:
    """The over/under string met walking along the rope ("o" over, "u" under), e.g. "uououo" for an overhand."""
    events = []
    for c in xy_crossings(nodes):
        events.append((c.lower, "o" if c.over == "lower" else "u"))
        events.append((c.upper, "o" if c.over == "upper" else "u"))
    return "".join(e for _, e in sorted(events))


# ---------------------------------------------------------------------------------------------------------------
# Executing short segments with feedback


class _Segments:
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

    def rotate(self, g: GripperName, R: np.ndarray, speed: float) -> None:
        self.pose[g][:3, :3] = R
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

    def grasp(self, g: GripperName, rope: _Rope, fraction: float, s: ExpertSettings) -> None:
        """Grasp the rope at an arc-length fraction: approach from above with the fingers across it, descend to its
        centre line, close. The target is re-read from the rope before descending and before closing, since a
        rope that was just released may still creep."""
        z0 = _z(self.world)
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


# ---------------------------------------------------------------------------------------------------------------
# The rope's frame and the expert's plan


@dataclass(frozen=True)
class LoopPlan:
    """Decided once from the initial rope: which end works (flip) and the loop's frame.

    flip: the working end is node 0 (the rope is read backwards). u: (2,) pin -> straightened end. side: +1 if the
    loop sweeps to the left of u (counter-clockwise seen from above), -1 to the right.
    """

    flip: bool
    u: np.ndarray
    side: int


class _Rope:
    """The rope read in the expert's parameterisation (reversed when the plan flips it)."""

    def __init__(self, world: RopeWorld, flip: bool) -> None:
        self.world, self.flip = world, flip

    def nodes(self) -> np.ndarray:
        n = self.world.rope_nodes()
        return n[::-1].copy() if self.flip else n


def _footprint(origin: np.ndarray, u: np.ndarray, side: int, work_len: float, s: ExpertSettings) -> np.ndarray:
    """(K, 2) points the loop step sweeps: the straightened part, the sweep arc, the pulled tail."""
    v = side * _perp(u)
    c = s.crossing_offset
    m, R = (work_len + c) / 2, (work_len - c) / 2
    phi = np.linspace(0, math.pi, 13)
    arc = origin + (m + R * np.cos(phi))[:, None] * u + (R * np.sin(phi))[:, None] * v
    line = origin + np.linspace(0, work_len, 9)[:, None] * u
    tail = origin + c * u - np.linspace(0.0, s.lay_offset + 0.25, 6)[:, None] * v
    return np.vstack([arc, line, tail])


def plan_loop(nodes: np.ndarray, half_table: tuple[float, float], s: ExpertSettings) -> LoopPlan:
    """Choose the working end, the straightening direction and the loop side so everything stays on the table.

    Prefers the direction of the rope at the pin (the standing part then continues straight, so straightening does
    not sweep the working part across it), turning away from it only as far as the table requires.
    """
    L = polyline_length(nodes)
    work_len = (1.0 - s.pin_fraction) * L * s.straight_fraction
    hx, hy = half_table
    best: tuple[float, LoopPlan] | None = None
    for flip in (False, True):
        n = nodes[::-1] if flip else nodes
        origin = point_at_fraction(n, s.pin_fraction)[:2]
        t0 = tangent_at(n, s.pin_fraction)
        standing = point_at_fraction(n, np.linspace(0, s.pin_fraction, 5))[:, :2]
        for deg in range(0, 181, 10):
            for sign in (1, -1) if deg else (1,):
                a = math.radians(sign * deg)
                u = np.array([math.cos(a) * t0[0] - math.sin(a) * t0[1], math.sin(a) * t0[0] + math.cos(a) * t0[1]])
                for side in (1, -1):
                    pts = np.vstack([_footprint(origin, u, side, work_len, s), standing])
                    margin = float(np.min(np.minimum(hx - np.abs(pts[:, 0]), hy - np.abs(pts[:, 1]))))
                    # feasible plans: least turning; infeasible ones only by margin (always worse)
                    cost = deg + 0.1 * flip + 0.01 * (side < 0) if margin >= s.table_margin else 1e6 - margin
                    if best is None or cost < best[0]:
                        best = (cost, LoopPlan(flip, u, side))
    assert best is not None
    return best[1]


# ---------------------------------------------------------------------------------------------------------------
# The three steps


def _z(world: RopeWorld) -> float:
    return world.config.table_height + world.config.radius


def _on_table(world: RopeWorld, xy: np.ndarray, margin: float) -> bool:
    hx, hy = world.config.table_size[0] / 2, world.config.table_size[1] / 2
    return bool(abs(xy[0]) <= hx - margin and abs(xy[1]) <= hy - margin)


def _loop_crossing(nodes: np.ndarray, s: ExpertSettings) -> XYCrossing:
    """The loop's crossing: the working part passes over the standing part (lower strand under)."""
    cands = [c for c in xy_crossings(nodes) if c.over == "upper" and c.lower > s.pin_fraction * 0.5]
    if not cands:
        raise ExpertFailure("no loop: the end does not cross over the standing part")
    return min(cands, key=lambda c: c.lower)


def _step_loop(world: RopeWorld, plan: LoopPlan, s: ExpertSettings) -> Trajectory:
    rope = _Rope(world, plan.flip)
    seg = _Segments(world)
    z0 = _z(world)
    nodes = rope.nodes()
    L = polyline_length(nodes)
    seg.grasp("left", rope, s.pin_fraction, s)
    seg.grasp("right", rope, s.end_fraction, s)
    pin = point_at_fraction(rope.nodes(), s.pin_fraction)
    origin, u, v = pin[:2], plan.u, plan.side * _perp(plan.u)
    work_len = (s.end_fraction - s.pin_fraction) * L * s.straight_fraction

    def at(x: float, y: float, h: float) -> np.ndarray:
        return np.append(origin + x * u + y * v, z0 + h)

    # straighten: drag the end away from the pin (lifted a little so it does not snag)
    seg.move(s.work_speed, right=seg.position("right") + _up(s.drag_height))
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


def _step_tuck(world: RopeWorld, plan: LoopPlan, s: ExpertSettings) -> Trajectory:
    rope = _Rope(world, plan.flip)
    seg = _Segments(world)
    z0 = _z(world)
    nodes = rope.nodes()
    L = polyline_length(nodes)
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
    n = _unit(centre - q[:2])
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


def _step_tighten(world: RopeWorld, plan: LoopPlan, s: ExpertSettings) -> Trajectory:
    rope = _Rope(world, plan.flip)
    seg = _Segments(world)
    z0 = _z(world)
    nodes = rope.nodes()
    L = polyline_length(nodes)
    seg.grasp("left", rope, 1.0 - s.tighten_fraction, s)
    seg.grasp("right", rope, s.tighten_fraction, s)
    # pull each end away from the knot, blended with the line through both ends so that ends leaving the knot at
    # an angle do not drag it sideways
    centre = np.mean([c.position for c in xy_crossings(nodes)] or [nodes[:, :2].mean(axis=0)], axis=0)
    axis = _unit(seg.position("right")[:2] - seg.position("left")[:2])
    dirs = {
        "left": _unit(_unit(seg.position("left")[:2] - centre) - axis),
        "right": _unit(_unit(seg.position("right")[:2] - centre) + axis),
    }
    seg.move(s.work_speed, **{g: seg.position(g) + _up(s.tighten_lift) for g in GRIPPERS})
    seg.run()
    rest = world.config.length / (world.config.n_vertices - 1)
    for _ in range(int(L / s.tighten_increment)):
        span = float(np.linalg.norm(seg.position("left")[:2] - seg.position("right")[:2]))
        stretch = float(np.linalg.norm(np.diff(world.rope_nodes(), axis=0), axis=1).max()) / rest
        if span >= s.tighten_span * L or stretch >= s.max_tighten_stretch:
            break
        targets = {g: seg.position(g) + np.append(s.tighten_increment * dirs[g], 0) for g in GRIPPERS}
        targets = {g: p for g, p in targets.items() if _on_table(world, p[:2], s.table_margin)}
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
class StepRecord:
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
    steps: tuple[StepRecord, ...]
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
    settings: ExpertSettings = ExpertSettings(),
) -> ExpertRun:
    """Reset the world to `initial_nodes` (V, 3) and tie an overhand knot in three steps with feedback."""
    if not isinstance(rng, np.random.Generator):
        raise InvalidInputError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    world.reset(initial_nodes)
    c = world.config
    steps: list[StepRecord] = []
    plan = None
    try:
        plan = plan_loop(world.rope_nodes(), (c.table_size[0] / 2, c.table_size[1] / 2), settings)
        for name, step in zip(STEP_NAMES, _STEPS, strict=True):
            world.move_grippers_away()
            cloud = world.observe(rng)
            nodes = world.rope_nodes()
            try:
                traj = step(world, plan, settings)
            except ExpertFailure as exc:
                raise ExpertFailure(f"step {name}: {exc}") from exc
            settled = world.settle()
            if settled.fault is not None:
                raise ExpertFailure(f"step {name}: simulator fault while settling: {settled.fault.message}")
            steps.append(StepRecord(cloud, nodes, traj, _determinant(world.rope_nodes())))
    except ExpertFailure as exc:
        return ExpertRun(plan, tuple(steps), world.rope_nodes(), str(exc))
    return ExpertRun(plan, tuple(steps), world.rope_nodes(), None)


@dataclass(frozen=True)
class Replay:
    """An open-loop replay: per step the cloud (N, 3) and nodes (V, 3) at its start, the determinant after it;
    sim_error: the fault's message if a step faulted (then the later steps were not run)."""

    clouds: tuple[np.ndarray, ...]
    nodes: tuple[np.ndarray, ...]
    determinants: tuple[int, ...]
    final_nodes: np.ndarray
    sim_error: str | None

    @property
    def tied(self) -> bool:
        return self.sim_error is None and bool(self.determinants) and self.determinants[-1] == 3


def replay(
    world: RopeWorld, initial_nodes: np.ndarray, trajectories: list[Trajectory], rng: np.random.Generator
) -> Replay:
    """Replay step trajectories open-loop from `initial_nodes` with the shared step protocol."""
    world.reset(initial_nodes)
    clouds, nodes, dets = [], [], []
    for traj in trajectories:
        world.move_grippers_away()
        clouds.append(world.observe(rng))
        nodes.append(world.rope_nodes())
        result = world.execute(traj)
        if result.fault is not None:
            return Replay(tuple(clouds), tuple(nodes), tuple(dets), world.rope_nodes(), result.fault.message)
        settled = world.settle()
        if settled.fault is not None:
            return Replay(tuple(clouds), tuple(nodes), tuple(dets), world.rope_nodes(), settled.fault.message)
        dets.append(_determinant(world.rope_nodes()))
    return Replay(tuple(clouds), tuple(nodes), tuple(dets), world.rope_nodes(), None)


# ---------------------------------------------------------------------------------------------------------------
# Initial states of the demonstrations

InitialKind = Literal["straight", "curved", "s_shape", "u_shape"]
INITIAL_KINDS: tuple[InitialKind, ...] = ("straight", "curved", "s_shape", "u_shape")


def initial_rope(
    kind: InitialKind,
    rng: np.random.Generator,
    *,
    length: float = 1.0,
    n_nodes: int = 51,
    half_table: tuple[float, float] = (0.8, 0.6),
    margin: float = 0.15,
    max_offset: tuple[float, float] = (0.2, 0.15),
    height: float = 0.008,
) -> np.ndarray:
    """(n_nodes, 3) rope of `kind` with random bends, rotation and position, `margin` inside the table.

    The shape comes from a curvature profile along the rope (straight 0; curved: one bend of 60-180°; s_shape: two
    opposite bends of 60-135° each; u_shape: a 180° turn over 20-45 cm between straight arms) plus smooth noise
    (random low-frequency curvature); it is rotated uniformly and its centre placed within `max_offset` of the
    table centre.
    """
    if kind not in INITIAL_KINDS:
        raise InvalidInputError(f"kind: expected one of {INITIAL_KINDS}, got {kind!r}")
    s = np.linspace(0.0, length, n_nodes)
    f = s / length
    if kind == "straight":
        kappa = np.zeros_like(s)
    elif kind == "curved":
        kappa = np.full_like(s, rng.uniform(math.pi / 3, math.pi) / length)
    elif kind == "s_shape":
        turn = rng.uniform(math.pi / 3, 0.75 * math.pi, 2) / (length / 2)
        kappa = np.where(f < 0.5, turn[0], -turn[1])
    else:
        arc = rng.uniform(0.2, 0.45) * length
        mid = rng.uniform(0.4, 0.6) * length
        kappa = np.where(np.abs(s - mid) < arc / 2, math.pi / arc, 0.0)
    kappa = kappa * rng.choice([-1.0, 1.0])
    for k in range(1, 4):  # smooth noise: a few low-frequency curvature waves
        kappa = kappa + rng.normal(0.0, 0.8 / k) * np.sin(k * math.pi * f + rng.uniform(0, 2 * math.pi))
    ds = np.diff(s)
    heading = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    seg = np.stack([np.cos(heading[:-1] + 0.5 * np.diff(heading)), np.sin(heading[:-1] + 0.5 * np.diff(heading))], 1)
    xy = np.vstack([[0.0, 0.0], np.cumsum(seg * ds[:, None], axis=0)])
    xy -= 0.5 * (xy.min(axis=0) + xy.max(axis=0))
    hx, hy = half_table
    for _ in range(1000):
        a = rng.uniform(0, 2 * math.pi)
        R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        p = xy @ R.T
        p -= 0.5 * (p.min(axis=0) + p.max(axis=0))
        room = np.array([hx, hy]) - margin - 0.5 * (p.max(axis=0) - p.min(axis=0))
        if np.all(room >= 0):
            lim = np.minimum(room, max_offset)
            p += rng.uniform(-lim, lim)
            return np.column_stack([p, np.full(n_nodes, height)])
    raise InvalidInputError(f"kind: no rotation of this {kind} rope fits on the table with margin {margin}")


# ---------------------------------------------------------------------------------------------------------------
# Demonstration libraries


@dataclass(frozen=True)
class Candidate:
    """One initial state offered to the expert: index (its SeedSequence child), kind, outcome.

    outcome: "accepted" (tied, and the open-loop replay tied too), "expert_failed" or "replay_failed".
    identical: the replay reproduced the expert's rope states bit for bit (only meaningful when both ran).
    """

    index: int
    kind: InitialKind
    outcome: Literal["accepted", "expert_failed", "replay_failed"]
    detail: str | None
    initial_nodes: np.ndarray
    run: ExpertRun
    replay: Replay | None
    identical: bool


def make_candidate(
    world: RopeWorld, seed: int, index: int, *, settings: ExpertSettings = ExpertSettings()
) -> Candidate:
    """Draw initial state `index` of `seed` (kind cycles through INITIAL_KINDS), let the expert tie it, and replay
    the executed trajectories open-loop from the same state (exactly as `ttviz demos verify` does)."""
    child = np.random.SeedSequence(seed).spawn(index + 1)[index]
    shape_seq, replay_seq = child.spawn(2)
    rng = np.random.default_rng(shape_seq)
    kind = INITIAL_KINDS[index % len(INITIAL_KINDS)]
    c = world.config
    shape = initial_rope(kind, rng, length=c.length, n_nodes=c.n_vertices, half_table=_half_table(world))
    # The demonstration starts from reset(initial_nodes), so replays start from exactly the same state.
    world.reset(shape)
    initial = world.rope_nodes()
    run = tie_overhand(world, initial, rng, settings=settings)
    if not run.tied:
        detail = run.failure or f"determinant {run.steps[-1].determinant_after} after the last step"
        return Candidate(index, kind, "expert_failed", detail, initial, run, None, False)
    rp = replay(world, initial, [st.trajectory for st in run.steps], np.random.default_rng(replay_seq))
    identical = (
        rp.sim_error is None
        and all(np.array_equal(a, st.nodes) for a, st in zip(rp.nodes, run.steps, strict=True))
        and np.array_equal(rp.final_nodes, run.final_nodes)
    )
    if not rp.tied:
        detail = rp.sim_error or f"determinants {list(rp.determinants)} in the open-loop replay"
        return Candidate(index, kind, "replay_failed", detail, initial, run, rp, identical)
    return Candidate(index, kind, "accepted", None, initial, run, rp, identical)


def _half_table(world: RopeWorld) -> tuple[float, float]:
    return world.config.table_size[0] / 2, world.config.table_size[1] / 2


_WORKER: dict[str, object] = {}


def _init_worker(world_config: object, settings: ExpertSettings) -> None:
    from ttviz.sim import RopeWorld

    _WORKER["world"] = RopeWorld(world_config)  # type: ignore[arg-type]
    _WORKER["settings"] = settings


def _run_job(fn: Callable[..., Any], args: tuple) -> Any:
    return fn(_WORKER["world"], _WORKER["settings"], *args)


def _pool_map(
    fn: Callable[..., Any], jobs: list[tuple], world_config: object, settings: ExpertSettings, workers: int
) -> Iterator[Any]:
    """Yield fn(world, settings, *job) for each job in order, up to 2 * workers in flight in worker processes
    (each with its own world); workers <= 1 runs in this process."""
    if workers <= 1:
        _init_worker(world_config, settings)
        try:
            for job in jobs:
                yield _run_job(fn, job)
        finally:
            _WORKER.clear()
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(workers, ctx, _init_worker, (world_config, settings)) as pool:
        pending = [pool.submit(_run_job, fn, job) for job in jobs[: 2 * workers]]
        nxt = len(pending)
        while pending:
            result = pending.pop(0).result()
            if nxt < len(jobs):
                pending.append(pool.submit(_run_job, fn, jobs[nxt]))
                nxt += 1
            yield result


def _candidate_job(world: RopeWorld, settings: ExpertSettings, seed: int, index: int) -> Candidate:
    return make_candidate(world, seed, index, settings=settings)


@dataclass(frozen=True)
class GenerationReport:
    """Candidates tried in order until n were accepted (expert success = tied / tried)."""

    candidates: tuple[Candidate, ...]

    @property
    def expert_tied(self) -> int:
        return sum(c.outcome != "expert_failed" for c in self.candidates)

    @property
    def accepted(self) -> int:
        return sum(c.outcome == "accepted" for c in self.candidates)


def generate_library(
    n: int,
    seed: int,
    *,
    settings: ExpertSettings = ExpertSettings(),
    world_config: object = None,
    workers: int = 2,
    max_candidates: int | None = None,
    command: str | None = None,
    progress: bool = False,
) -> tuple[Library, GenerationReport]:
    """Demonstrate on initial states 0, 1, 2, ... of `seed` until n are accepted; the result (and its bytes on
    disk) depends only on n, seed, settings and the world configuration, not on `workers`."""
    from ttviz.library import Demonstration, Library, LibraryEntry
    from ttviz.sim import RopeConfig

    if not isinstance(n, int) or n < 1:
        raise InvalidInputError(f"n: expected a positive integer, got {n!r}")
    world_config = RopeConfig() if world_config is None else world_config
    limit = max_candidates if max_candidates is not None else 2 * n + 10
    jobs = [(seed, i) for i in range(limit)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, desc="demonstrations", unit="demo")
    tried: list[Candidate] = []
    for cand in _pool_map(_candidate_job, jobs, world_config, settings, workers):
        tried.append(cand)
        if bar is not None:
            bar.set_postfix_str(f"tried {len(tried)}")
            if cand.outcome == "accepted":
                bar.update()
        if sum(c.outcome == "accepted" for c in tried) == n:
            break
    if bar is not None:
        bar.close()
    report = GenerationReport(tuple(tried))
    if report.accepted < n:
        raise InvalidInputError(f"n: only {report.accepted} of {len(tried)} initial states gave a demonstration")
    entries, demos, demo_meta = [], [], []
    for k, cand in enumerate(c for c in tried if c.outcome == "accepted"):
        assert cand.replay is not None
        demo_id = f"demo{k:02d}"
        ids = tuple(f"{demo_id}.step{j}" for j in range(N_STEPS))
        for j, (eid, st) in enumerate(zip(ids, cand.run.steps, strict=True)):
            entries.append(LibraryEntry(eid, j, None, eid, cand.replay.clouds[j], cand.replay.nodes[j], st.trajectory))
        demos.append(Demonstration(demo_id, cand.initial_nodes, ids))
        dets = list(cand.replay.determinants)
        demo_meta.append(
            {
                "id": demo_id,
                "candidate": cand.index,
                "kind": cand.kind,
                "determinants": dets,
                "tied_after_step": next(j for j, d in enumerate(dets) if d == 3),
                "replay_identical": cand.identical,
            }
        )
    import dataclasses

    import mujoco

    meta = {
        "command": command if command is not None else f"ttviz demos generate --n {n} --seed {seed}",
        "generator": "ttviz.expert.generate_library",
        "n": n,
        "seed": seed,
        "mujoco": mujoco.__version__,
        "expert_settings": dataclasses.asdict(settings),
        "rope_config": dataclasses.asdict(world_config),
        "candidates_tried": len(tried),
        "expert_tied": report.expert_tied,
        "replay_rejected": sum(c.outcome == "replay_failed" for c in tried),
        "failures": [
            {"candidate": c.index, "kind": c.kind, "outcome": c.outcome, "detail": c.detail}
            for c in tried
            if c.outcome != "accepted"
        ],
        "demos": demo_meta,
    }
    return Library(tuple(entries), tuple(demos), meta), report


@dataclass(frozen=True)
class DemoCheck:
    """`ttviz demos verify` result of one demonstration: the open-loop replay, and whether its rope states at each
    step start equal the stored entry nodes bit for bit."""

    demo_id: str
    replay: Replay
    identical: bool

    @property
    def tied(self) -> bool:
        return self.replay.tied


def _verify_job(
    world: RopeWorld, settings: ExpertSettings, demo_id: str, initial: np.ndarray, entries: list, seed: int
) -> DemoCheck:
    rp = replay(world, initial, [e.trajectory for e in entries], np.random.default_rng(seed))
    identical = rp.sim_error is None and all(np.array_equal(a, e.nodes) for a, e in zip(rp.nodes, entries, strict=True))
    return DemoCheck(demo_id, rp, identical)


def verify_library(library: Library, *, world_config: object = None, workers: int = 2) -> Iterator[DemoCheck]:
    """Replay every demonstration of `library` open-loop from its initial rope; yields results in demo order."""
    from ttviz.sim import RopeConfig

    world_config = RopeConfig() if world_config is None else world_config
    jobs = [(d.id, d.initial_nodes, [library.get(e) for e in d.entry_ids], k) for k, d in enumerate(library.demos)]
    return _pool_map(_verify_job, jobs, world_config, ExpertSettings(), workers)
