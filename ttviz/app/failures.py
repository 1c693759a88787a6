"""Failed transfers of an experiment run directory (`ttviz view --run DIR`): list them, filter them by cause,
variant, snapshot and set, replay one exactly and step through it.

Read-only: results.jsonl is parsed leniently here (a malformed line is skipped and named, a trailing unterminated
line, an interrupted append, is ignored; nothing is truncated), and only files inside the run directory are opened
besides the base library and task sets the app was started with. What each attempt ran with comes from
`ttviz.engine.context.attempt_context`, as for every replay (the base inputs must match config.json's digests);
`ttviz.engine.attempt.replay_attempt` then re-runs it from the stored seed and initial state and checks that
every step chose the same entry with the same outcome.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ttviz.engine.explain import Event, FaultSite, failure_kind, fault_site, step_events
from ttviz.errors import InvalidInputError

if TYPE_CHECKING:
    from ttviz.app.rollouts import Rollout
    from ttviz.app.scenes import TestScene
    from ttviz.engine.context import RunReader
    from ttviz.engine.records import AttemptRecord
    from ttviz.library import Library


@dataclass(frozen=True)
class FailedAttempt:
    """A failed attempt: its record (`ttviz.engine.records.AttemptRecord`) and why it failed (`failure_kind`)."""

    key: str
    kind: str
    record: AttemptRecord

    @property
    def cause(self) -> str:
        """The outcome by cause: no_knot, sim_fault or invalid_transfer."""
        return self.record.outcome

    @property
    def label(self) -> str:
        return f"{self.key} · {self.kind} · {len(self.record.steps)} steps"

    @property
    def set_label(self) -> str:
        """The work unit: "baseline", or the training/evaluation set ("set00")."""
        return "baseline" if self.record.set_index is None else f"set{self.record.set_index:02d}"

    @property
    def snapshot_label(self) -> str:
        """The snapshot an evaluation ran on ("after0010"), "training" or "base library"."""
        if self.record.phase == "train":
            return "training"
        return "base library" if self.record.snapshot is None else f"after{self.record.snapshot:04d}"


@dataclass(frozen=True)
class RunContext:
    """A run directory opened for replay, its failed attempts in key order, and the malformed lines skipped (one
    message each, naming the line)."""

    reader: RunReader
    failures: tuple[FailedAttempt, ...]
    skipped: tuple[str, ...] = ()

    @property
    def root(self) -> Path:
        return self.reader.run.root


def filter_failures(
    failures: tuple[FailedAttempt, ...],
    *,
    cause: str | None = None,
    variant: str | None = None,
    snapshot: str | None = None,
    set: str | None = None,
) -> tuple[int, ...]:
    """Indices of the failures matching every given field (None: any)."""
    return tuple(
        i
        for i, f in enumerate(failures)
        if (cause is None or f.cause == cause)
        and (variant is None or f.record.variant == variant)
        and (snapshot is None or f.snapshot_label == snapshot)
        and (set is None or f.set_label == set)
    )


def load_run(run_dir: Path, *, library_path: Path, tasks_dir: Path) -> RunContext:
    """Open a run directory; `library_path` and `tasks_dir` are the base inputs the run was started with. A
    malformed line is skipped and named (`RunContext.skipped`), never fatal: the app shows the rest."""
    from ttviz.engine.context import open_run
    from ttviz.engine.rundir import iter_records

    skipped: list[str] = []
    reader = open_run(run_dir, library_path=library_path, tasks_dir=tasks_dir, skip=lambda e: skipped.append(str(e)))
    failed = sorted((r for r, _ in iter_records(reader.run, skip=lambda e: None) if not r.success), key=lambda r: r.key)
    return RunContext(reader, tuple(FailedAttempt(r.key, failure_kind(r), r) for r in failed), tuple(skipped))


@dataclass(frozen=True)
class AttemptReplay:
    """A failed attempt re-run exactly: the library it ran with, the fresh record (its payload holds each step's
    observed cloud, true nodes and recorded frames) and the whole attempt as one rollout."""

    attempt: FailedAttempt
    index: int  # into the run's failures
    library: Library
    record: AttemptRecord
    rollout: Rollout

    @property
    def n_steps(self) -> int:
        return len(self.record.steps)


def replay(ctx: RunContext, index: int, *, record_fps: float) -> AttemptReplay:
    """Re-run failed attempt `index` exactly; its steps laid end to end as one `ttviz.app.rollouts.Rollout`."""
    from ttviz.app.rollouts import Rollout, verdict_of
    from ttviz.engine.attempt import replay_attempt
    from ttviz.engine.context import attempt_context
    from ttviz.sim import RopeWorld
    from ttviz.trajectory import GRIPPERS

    t0 = time.perf_counter()
    attempt = ctx.failures[index]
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
    times, events, offset, last, fault = [], [], 0.0, -np.inf, None
    for step, f in steps_with_frames:
        t = np.asarray(f.times, dtype=np.float64)
        if t[0] + offset < last:  # a step's clock restarted: lay the steps end to end
            offset = last - t[0] + 1.0 / record_fps
        times.append(t + offset)
        last = times[-1][-1]
        events += [replace(e, time=e.time + offset) for e in step_events(step)]
        if step.fault is not None:
            fault = fault_site(step.fault, times[-1], f.rope_nodes)
            events.append(fault_event(fault))
    knot, n_crossings, diagram = verdict_of(np.asarray(parts[-1].rope_nodes[-1]))
    steps = ", ".join(
        f"step {s.step}: {s.chosen} ({s.status}{', misgrasp' if s.misgrasp else ''}{', slip' if s.slips else ''})"
        for s in fresh.steps
    )
    rollout = Rollout(
        label=f"replay of {attempt.key} ({attempt.kind}); {steps}",
        times=np.concatenate(times),
        rope_nodes=np.concatenate([f.rope_nodes for f in parts]),
        T_world_tool={g: np.concatenate([f.T_world_tool[g] for f in parts]) for g in GRIPPERS},
        opening={g: np.concatenate([f.opening[g] for f in parts]) for g in GRIPPERS},
        events=tuple(sorted(events, key=lambda e: e.time)),
        status=attempt.kind,
        knot=knot,
        crossings=n_crossings,
        wall_s=time.perf_counter() - t0,
        diagram=diagram,
        fault=fault,
        attempt=index,
    )
    return AttemptReplay(attempt, index, run.library, fresh, rollout)


def fault_event(site: FaultSite) -> Event:
    """The fault as a timeline event (of the rope, not of a gripper)."""
    return Event("rope", site.time, "fault")


def step_scene(rep: AttemptReplay, k: int) -> TestScene:
    """Step `k`'s scene exactly as the attempt saw it (`observed_scene` of the replay)."""
    _payload(rep, k)
    return observed_scene(rep.record, k, label=f"{rep.attempt.key} step {k}")


def observed_scene(record: AttemptRecord, k: int, *, label: str) -> TestScene:
    """Step `k` of a freshly run or replayed attempt (its payload) as a `ttviz.app.scenes.TestScene`: the true
    rope at the step's start and the cloud observed with the attempt's own noise."""
    from ttviz.app.scenes import TestScene

    payload = (record.payload or ())[k]
    return TestScene(
        label, "attempt", ("attempt", k), np.asarray(payload.nodes), np.asarray(payload.cloud), -1,
        grid_clouds=payload.grid_clouds, cell_counts=payload.cell_counts,
    )  # fmt: skip


def step_rollout(rep: AttemptReplay, k: int, *, beside: Rollout | None = None) -> Rollout:
    """Step `k`'s recorded execution as a rollout (verdict on its last frame); `beside`: played next to it."""
    from ttviz.app.rollouts import rollout_from_frames

    step, frames = rep.record.steps[k], _payload(rep, k).frames
    if frames is None or not len(frames.times):
        raise InvalidInputError(f"replay: step {k} of {rep.attempt.key} recorded no frames")
    fault = None if step.fault is None else fault_site(step.fault, frames.times, frames.rope_nodes)
    events = tuple(
        sorted((*step_events(step), *(() if fault is None else (fault_event(fault),))), key=lambda e: e.time)
    )
    label = f"{rep.attempt.key} step {k}: {step.chosen} ({step.status}{', misgrasp' if step.misgrasp else ''})"
    rollout = rollout_from_frames(label, frames, events, step.status, np.asarray(frames.rope_nodes[-1]), 0.0)
    return replace(rollout, beside=beside, fault=fault, attempt=rep.index, step=k)


def _payload(rep: AttemptReplay, k: int) -> Any:
    payload = rep.record.payload or ()
    if not 0 <= k < len(payload):
        raise InvalidInputError(f"step: expected 0..{len(payload) - 1} for {rep.attempt.key}, got {k}")
    return payload[k]
