"""Failed transfers of an experiment run directory (`ttviz view --run DIR`): list them, replay one exactly.

Read-only, through `ttviz.engine.context`: the run directory is never changed, and only files inside it are
opened besides the base library and task sets the app was started with, whose digests must match the run's
config.json (else the replay could not be exact). What each attempt ran with comes from
`ttviz.engine.context.attempt_context`, as for every replay; `ttviz.engine.attempt.replay_attempt` then re-runs
it from the stored seed and initial state and checks that every step chose the same entry with the same outcome.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ttviz.errors import InvalidInputError

if TYPE_CHECKING:
    from ttviz.app.compute import Rollout
    from ttviz.engine.context import RunReader
    from ttviz.engine.records import AttemptRecord


@dataclass(frozen=True)
class FailedAttempt:
    """A failed attempt: its record (`ttviz.engine.records.AttemptRecord`) and why it failed."""

    key: str
    kind: str
    record: AttemptRecord

    @property
    def label(self) -> str:
        return f"{self.key} · {self.kind} · {len(self.record.steps)} steps"


@dataclass(frozen=True)
class RunContext:
    """A run directory opened for replay, and its failed attempts in key order."""

    reader: RunReader
    failures: tuple[FailedAttempt, ...]


@dataclass(frozen=True)
class Event:
    """A grasp event on the replay's timeline: gripper, time (s), kind ("grasp", "release", "misgrasp", "slip")."""

    gripper: str
    time: float
    kind: str


def failure_kind(record: AttemptRecord) -> str:
    """The record's outcome (no_knot, sim_fault with its kind, invalid_transfer) and its misgrasp and slip counts,
    e.g. "sim_fault (off_table), 1 misgrasp, 2 slips"."""
    kind = record.outcome if record.fault is None else f"{record.outcome} ({record.fault})"
    for n, what in ((record.misgrasps, "misgrasp"), (record.slips, "slip")):
        if n:
            kind += f", {n} {what}{'s' if n > 1 else ''}"
    return kind


def load_run(run_dir: Path, *, library_path: Path, tasks_dir: Path) -> RunContext:
    """Open a run directory; `library_path` and `tasks_dir` are the base inputs the run was started with."""
    from ttviz.engine.context import open_run
    from ttviz.engine.rundir import iter_records

    reader = open_run(run_dir, library_path=library_path, tasks_dir=tasks_dir)
    failed = sorted((r for r, _ in iter_records(reader.run) if not r.success), key=lambda r: r.key)
    return RunContext(reader, tuple(FailedAttempt(r.key, failure_kind(r), r) for r in failed))


def replay(ctx: RunContext, attempt: FailedAttempt, *, record_fps: float) -> Rollout:
    """Re-run a failed attempt exactly and return its steps as one `ttviz.app.compute.Rollout`."""
    from ttviz.app.compute import Rollout
    from ttviz.engine.attempt import replay_attempt
    from ttviz.engine.context import attempt_context
    from ttviz.knots import crossings, is_overhand
    from ttviz.sim import RopeWorld
    from ttviz.trajectory import GRIPPERS

    t0 = time.perf_counter()
    run = attempt_context(ctx.reader, attempt.key)
    fresh = replay_attempt(
        RopeWorld(), run.library, run.initial_nodes, run.record, stats=run.stats, record_fps=record_fps
    )
    steps_with_frames = [
        (s, p.frames) for s, p in zip(fresh.steps, fresh.payload or (), strict=False) if p.frames is not None
    ]
    if not steps_with_frames:
        raise InvalidInputError(f"replay: {attempt.key} recorded no frames")
    parts = [f for _, f in steps_with_frames]
    times, events, offset, last = [], [], 0.0, -np.inf
    for step, f in steps_with_frames:
        t = np.asarray(f.times, dtype=np.float64)
        if t[0] + offset < last:  # a step's clock restarted: lay the steps end to end
            offset = last - t[0] + 1.0 / record_fps
        times.append(t + offset)
        last = times[-1][-1]
        events += [Event(e.gripper, e.time + offset, e.kind) for e in step.grasps + step.slips]
    final = np.asarray(parts[-1].rope_nodes[-1])
    steps = ", ".join(
        f"step {s.step}: {s.chosen} ({s.status}{', misgrasp' if s.misgrasp else ''}{', slip' if s.slips else ''})"
        for s in fresh.steps
    )
    return Rollout(
        label=f"replay of {attempt.key} ({attempt.kind}); {steps}",
        times=np.concatenate(times),
        rope_nodes=np.concatenate([f.rope_nodes for f in parts]),
        T_world_tool={g: np.concatenate([f.T_world_tool[g] for f in parts]) for g in GRIPPERS},
        opening={g: np.concatenate([f.opening[g] for f in parts]) for g in GRIPPERS},
        events=tuple(events),
        status=attempt.kind,
        knot=bool(is_overhand(final)),
        crossings=len(crossings(final)),
        wall_s=time.perf_counter() - t0,
    )
