"""`ttviz explain --run DIR KEY`: the story of one attempt, step by step, and the one text of it the app shows too.

Per step, from the stored record: the rope's stage before and after (`ttviz.knots.rope_stage`; None in records
written before stages were kept), the chosen entry (its stage, original or derived, its lineage parent -> root from
the library it ran with) and the runners-up of the selection with their costs and margins over the winning cost,
the execution registration's cost and bending, the grasp, slip and fault events, the knot verdict. A choice whose
stage differs from the rope's is flagged (`wrong_stage`).

Event times are the simulator's clock (`GraspEvent.time`, `SlipEvent.time`: simulated seconds since the attempt's
rope was laid), the times the app's failure panel and its step rollouts show; `step_events` is the one list of a
step's events both use. A fault has no time of its own in a record: it ends the step.

Recomputed: the attempt is replayed from its seed (`replay_attempt`: the same observation generator, so the same
clouds), and each step's transfer is run again through the one step API (`ttviz.engine.transfer.transfer` with
the record's policy) on the step's observed cloud; `matches_record` says whether that trajectory equals the
executed one at the record's float32 storage precision (`same_as_stored`).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from ttviz.engine.config import ExplainConfig
    from ttviz.engine.context import AttemptContext
    from ttviz.engine.records import AttemptRecord, StepRecord
    from ttviz.library import Library
    from ttviz.trajectory import Trajectory


@dataclass(frozen=True)
class Event:
    """A grasp event on the simulator's clock: gripper, time (s), kind ("grasp", "release", "misgrasp", "slip")."""

    gripper: str
    time: float
    kind: str


def step_events(step: StepRecord) -> tuple[Event, ...]:
    """The step's grasps and slips in time order."""
    events = (Event(e.gripper, float(e.time), e.kind) for e in (*step.grasps, *step.slips))
    return tuple(sorted(events, key=lambda e: e.time))


@dataclass(frozen=True)
class FaultSite:
    """Where a step's simulator fault happened in its recorded frames: the frame (its time on the simulator clock),
    the vertices at fault (overstretch: the longest edge's two ends; off_table: the lowest vertex; unstable: none)
    and the point to mark (their midpoint; the rope's centre for unstable)."""

    kind: str
    time: float
    frame: int
    vertices: tuple[int, ...]
    position: np.ndarray


def fault_site(kind: str, times: np.ndarray, rope_nodes: np.ndarray) -> FaultSite:
    """The frame where fault `kind` was worst over a step's frames (times (F,), rope_nodes (F, V, 3)): the
    longest edge (overstretch) or the lowest vertex (off_table); the last frame for any other fault."""
    nodes = np.asarray(rope_nodes, dtype=np.float64)
    if kind == "overstretch":
        edges = np.linalg.norm(np.diff(nodes, axis=1), axis=2)  # (F, V - 1)
        frame, edge = np.unravel_index(int(np.argmax(edges)), edges.shape)
        vertices: tuple[int, ...] = (int(edge), int(edge) + 1)
    elif kind == "off_table":
        frame, vertex = np.unravel_index(int(np.argmin(nodes[..., 2])), nodes.shape[:2])
        vertices = (int(vertex),)
    else:
        frame, vertices = len(nodes) - 1, ()
    at = nodes[int(frame)]
    position = at[list(vertices)].mean(0) if vertices else at.mean(0)
    return FaultSite(kind, float(np.asarray(times)[int(frame)]), int(frame), vertices, position)


def failure_kind(record: AttemptRecord) -> str:
    """The record's outcome (knot, no_knot, sim_fault with its kind, invalid_transfer) and its misgrasp and slip
    counts, e.g. "sim_fault (off_table), 1 misgrasp, 2 slips"."""
    kind = record.outcome if record.fault is None else f"{record.outcome} ({record.fault})"
    for n, what in ((record.misgrasps, "misgrasp"), (record.slips, "slip")):
        if n:
            kind += f", {n} {what}{'s' if n > 1 else ''}"
    return kind


@dataclass(frozen=True)
class Candidate:
    """One of the selection's top-k: entry, selection cost, margin = cost minus the winning (witness's) cost (None
    when the witness is not among the top-k), whether it was chosen."""

    entry: str
    cost: float
    margin: float | None
    chosen: bool


@dataclass(frozen=True)
class StepStory:
    """One step told from its record. lineage: chosen -> parent -> ... -> root (None without the library).
    matches_record: the recomputed trajectory equals the executed one (None: not recomputed)."""

    step: int
    stage_before: str | None
    stage_after: str | None
    chosen: str
    chosen_stage: str | None
    lineage: tuple[str, ...] | None
    witness: str
    probability: float
    n_candidates: int
    candidates: tuple[Candidate, ...]
    transfer: str
    registration: str
    reg_cost: float
    bending_f: float
    bending_g: float
    events: tuple[Event, ...]
    status: str
    fault: str | None
    detail: str | None
    knot: bool
    matches_record: bool | None

    @property
    def original(self) -> bool | None:
        """Whether the chosen entry is an original demonstration (None without the library)."""
        return None if self.lineage is None else len(self.lineage) == 1

    @property
    def wrong_stage(self) -> bool | None:
        """The chosen entry's state is at another stage than the rope's (None: stages not recorded)."""
        if self.stage_before is None or self.chosen_stage is None:
            return None
        return self.chosen_stage != self.stage_before

    def to_json(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "stage_before": self.stage_before,
            "stage_after": self.stage_after,
            "chosen": {
                "entry": self.chosen,
                "stage": self.chosen_stage,
                "original": self.original,
                "lineage": None if self.lineage is None else list(self.lineage),
                "witness": self.witness,
                "probability": self.probability,
                "n_candidates": self.n_candidates,
            },
            "wrong_stage": self.wrong_stage,
            "candidates": [
                {"entry": c.entry, "cost": _finite(c.cost), "margin": _finite(c.margin), "chosen": c.chosen}
                for c in self.candidates
            ],
            "transfer": self.transfer,
            "registration": {
                "method": self.registration,
                "cost": self.reg_cost,
                "bending_f": self.bending_f,
                "bending_g": self.bending_g,
            },
            "events": [{"kind": e.kind, "gripper": e.gripper, "time": e.time} for e in self.events],
            "status": self.status,
            "fault": None if self.fault is None else {"kind": self.fault, "message": self.detail},
            "detail": self.detail,
            "knot": self.knot,
            "matches_record": self.matches_record,
        }


@dataclass(frozen=True)
class AttemptStory:
    """An attempt told step by step: key, outcome (`failure_kind`), knot verdict, policy summary, steps."""

    key: str
    outcome: str
    knot: bool
    policy: str
    library_size: int
    steps: tuple[StepStory, ...]

    def to_json(self) -> dict[str, Any]:
        return {
            "key": self.key,
            "outcome": self.outcome,
            "knot": self.knot,
            "policy": self.policy,
            "library_size": self.library_size,
            "steps": [s.to_json() for s in self.steps],
        }


def _finite(x: float | None) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def explain_step(
    record: AttemptRecord, k: int, *, library: Library | None = None, recomputed: Trajectory | None = None
) -> StepStory:
    """Step `k` of `record` as a `StepStory` (library: the one the attempt ran with, for the lineage; recomputed:
    the step's trajectory recomputed from its inputs, compared with the executed one)."""
    s = record.steps[k]
    costs = dict(s.top)
    won = costs.get(s.witness)
    candidates = tuple(Candidate(i, c, None if won is None else c - won, i == s.chosen) for i, c in s.top)
    return StepStory(
        step=s.step,
        stage_before=s.stage_before,
        stage_after=s.stage_after,
        chosen=s.chosen,
        chosen_stage=s.chosen_stage,
        lineage=None if library is None else tuple(reversed(library.chain(s.chosen))),
        witness=s.witness,
        probability=s.probability,
        n_candidates=s.n_candidates,
        candidates=candidates,
        transfer=s.transfer,
        registration=record.policy.registration,
        reg_cost=s.reg_cost,
        bending_f=s.bending_f,
        bending_g=s.bending_g,
        events=step_events(s),
        status=s.status,
        fault=s.fault,
        detail=s.detail,
        knot=s.knot,
        matches_record=None if recomputed is None else same_as_stored(recomputed, s.trajectory),
    )


def explain_attempt(
    record: AttemptRecord,
    *,
    library: Library | None = None,
    recomputed: Sequence[Trajectory | None] | None = None,
) -> AttemptStory:
    """The whole attempt (recomputed: per step, its recomputed trajectory, None where the replay did not reach it;
    a step so left is reported as not matching)."""
    steps = []
    for k in range(len(record.steps)):
        redone = None
        if recomputed is not None:
            redone = recomputed[k] if k < len(recomputed) else None
        story = explain_step(record, k, library=library, recomputed=redone)
        if recomputed is not None and redone is None:
            story = replace(story, matches_record=False)
        steps.append(story)
    p = record.policy
    policy = f"{p.selection} selection, {p.explore}, {p.transfer} transfer, {p.registration} registration"
    return AttemptStory(record.key, failure_kind(record), record.success, policy, record.library_size, tuple(steps))


def same_as_stored(recomputed: Trajectory, stored: Trajectory) -> bool:
    """Whether `recomputed` equals `stored` at the record's float32 storage precision: its stored form, decoded,
    is `stored` exactly (`stored` as read back from results.jsonl, `trajectory_from_packed`)."""
    from ttviz.codec import trajectory_from_packed, trajectory_to_packed
    from ttviz.trajectory import GRIPPERS

    if len(recomputed) != len(stored):
        return False
    again = trajectory_from_packed(trajectory_to_packed(recomputed), "recomputed")
    same = all(
        np.array_equal(again.gripper(g).T_world_tool, stored.gripper(g).T_world_tool)
        and np.array_equal(again.gripper(g).opening, stored.gripper(g).opening)
        for g in GRIPPERS
    )
    if again.speed is None or stored.speed is None:
        return same and again.speed is None and stored.speed is None
    return same and np.array_equal(again.speed, stored.speed)


def recompute(ctx: AttemptContext) -> tuple[Trajectory | None, ...]:
    """Each step's trajectory recomputed from the record's inputs: the attempt replayed from its seed (its observed
    clouds and rope nodes), then each step's transfer run again on them with the record's policy and the entry it
    chose. None for a step the replay did not reach (it diverged)."""
    from ttviz.engine.attempt import replay_attempt
    from ttviz.engine.transfer import transfer
    from ttviz.sim import RopeConfig, RopeWorld

    record = ctx.record
    world = RopeWorld(RopeConfig())  # the world every attempt runs in (`ttviz.engine.work`)
    try:
        fresh = replay_attempt(
            world, ctx.library, ctx.initial_nodes, record, stats=ctx.stats, record_fps=None, strict=False
        )
    finally:
        world.close()
    out: list[Trajectory | None] = []
    for step, payload in zip(record.steps, fresh.payload or (), strict=False):
        tr = transfer(
            ctx.library,
            ctx.library.get(step.chosen),
            payload.cloud,
            mode=record.policy.transfer,
            registration=record.policy.registration,
            test_nodes=payload.nodes,
            grid_clouds=payload.grid_clouds,
            cell_weights=record.policy.cell_weights,
            test_counts=payload.cell_counts,
        )
        out.append(tr.trajectory)
    return tuple(out)


def step_markdown(story: StepStory, n_steps: int) -> str:
    """The step's story as the app's failure panel and `ttviz explain` print it (Markdown)."""
    stages = (
        f"rope {story.stage_before} → {story.stage_after}" if story.stage_before is not None else "stages not recorded"
    )
    about = [] if story.original is None else ["original" if story.original else "derived"]
    about += [] if story.chosen_stage is None else [f"{story.chosen_stage} state"]
    about += [] if story.lineage is None or len(story.lineage) == 1 else [f"lineage {' → '.join(story.lineage)}"]
    details = f" ({', '.join(about)})" if about else ""
    flag = (
        f"  \n**wrong stage**: chose a {story.chosen_stage} state for a {story.stage_before} rope"
        if story.wrong_stage
        else ""
    )
    top = "\n".join(
        f"  {n}. {'**' if c.chosen else ''}{c.entry}{'**' if c.chosen else ''} {c.cost:.4g}"
        + ("" if c.margin is None or c.chosen else f" (+{c.margin:.3g})")
        + (" (witness)" if c.entry == story.witness and not c.chosen else "")
        for n, c in enumerate(story.candidates, start=1)
    )
    how = "direct" if story.original else story.transfer  # an original's trajectory is warped once, not iterated
    outcome = "knot" if story.knot else (f"{story.status}: {story.detail}" if story.status != "ok" else "no knot")
    events = ", ".join(f"{e.kind} {e.gripper} {e.time:.2f} s" for e in story.events)
    checked = {
        None: "",
        True: "  \nrecomputed: matches the record",
        False: "  \nrecomputed: **differs** from the record",
    }
    return (
        f"**step {story.step} of {n_steps}** ({stages}): chose **{story.chosen}**{details} of {story.n_candidates} "
        f"candidates; {how} transfer, {story.registration} registration cost {story.reg_cost:.4g}, "
        f"bending {story.bending_f:.3g} / {story.bending_g:.3g}; outcome: {outcome}{flag}  \n"
        f"events (simulator clock): {events or 'none'}  \n"
        f"top {len(story.candidates)} by selection cost (margin over the winner):\n\n{top}"
        f"{checked[story.matches_record]}"
    )


def attempt_markdown(story: AttemptStory) -> str:
    """The whole attempt: a header line, then each step (`step_markdown`)."""
    head = f"**{story.key}**: {story.outcome}; {story.policy}; library of {story.library_size} entries"
    return "\n\n".join([head, *(step_markdown(s, len(story.steps)) for s in story.steps)])


def main(config: ExplainConfig) -> int:
    from ttviz.engine.context import attempt_context, open_run

    reader = open_run(config.run, library_path=config.library, tasks_dir=config.tasks)
    ctx = attempt_context(reader, config.key)
    story = explain_attempt(ctx.record, library=ctx.library, recomputed=recompute(ctx))
    print(json.dumps(story.to_json(), sort_keys=True) if config.json else attempt_markdown(story))
    return 0
