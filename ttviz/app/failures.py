"""Failed transfers of an experiment run directory (`ttviz view --run DIR`): list them, replay one exactly.

Read-only: results.jsonl is parsed here (a trailing unterminated line, an interrupted append, is ignored; nothing
is truncated), and only files inside the run directory are opened besides the base library and task sets the app
was started with, whose digests must match the run's config.json (else the replay could not be exact).

The library an attempt ran with is rebuilt as the engine built it: evaluation attempts use their snapshot
(`snapshots/<variant>/set<SS>/after<KKKK>`, or the base library for the baseline); training attempt i of a set
uses the base library plus the delta files of that set's successful attempts before i, and, for UCB policies, the
choice statistics of those attempts. `ttviz.engine.attempt.replay_attempt` then re-runs it from the stored seed
and initial state and checks that every step chose the same entry with the same outcome.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ttviz.errors import FileFormatError, InvalidInputError

Cause = Literal["no_knot", "sim_fault", "invalid_transfer"]


@dataclass(frozen=True)
class FailedAttempt:
    """A failed attempt: its record (`ttviz.engine.records.AttemptRecord`) and why it failed.

    detail: the fault's kind for sim_fault / invalid_transfer, and the misgrasp count ("" when none)."""

    key: str
    cause: Cause
    detail: str
    record: Any

    @property
    def kind(self) -> str:
        """The cause with its detail, as shown in the app."""
        return f"{self.cause} ({self.detail})" if self.detail else self.cause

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
class RecordsRead:
    """A results.jsonl read leniently: the records by key, and one message per line skipped (line numbered)."""

    records: dict[str, Any]
    skipped: tuple[str, ...]


@dataclass(frozen=True)
class RunContext:
    """A run directory opened for replay: its config, every record by key, and the failed ones in key order."""

    root: Path
    config: dict[str, Any]
    records: dict[str, Any]
    failures: tuple[FailedAttempt, ...]
    skipped: tuple[str, ...]  # malformed lines of results.jsonl, one message each (line numbered)
    library_path: Path
    tasks_dir: Path
    inputs: dict[str, Any]  # inputs.json: the paths the run was started with (named in errors, never opened)


@dataclass(frozen=True)
class Event:
    """A grasp event on the replay's timeline: gripper, time (s), kind ("grasp", "release", "misgrasp")."""

    gripper: str
    time: float
    kind: str


def failure_cause(record: Any) -> tuple[Cause, str]:
    """(cause, detail) of a failed attempt, from its steps: the first step that did not run cleanly decides
    (invalid_transfer: the warped trajectory could not be executed; sim_fault: the simulator faulted), else
    no_knot; detail names the fault and counts misgrasps."""
    misgrasps = sum(s.misgrasp for s in record.steps)
    extra = [f"{misgrasps} misgrasp{'s' if misgrasps > 1 else ''}"] if misgrasps else []
    for s in record.steps:
        if s.status != "ok":
            cause: Cause = "invalid_transfer" if s.status == "invalid_transfer" else "sim_fault"
            kind = (s.sim_error or s.status).split(":")[0].strip()
            return cause, ", ".join([kind[:40], *extra])
    return "no_knot", ", ".join(extra)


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


def read_records(path: Path) -> RecordsRead:
    """Records of a results.jsonl by key, without modifying the file; a malformed line is skipped (and named)."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FileFormatError(f"{path}: cannot read results ({exc.strerror or exc})") from exc
    lines = data.decode("utf-8", errors="replace").split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    elif lines:
        lines.pop()  # an interrupted append: the run resumes from before it
    out: dict[str, Any] = {}
    skipped: list[str] = []
    for n, line in enumerate(lines, start=1):
        try:
            record = parse_record(line, f"{path}: line {n}")
        except FileFormatError as exc:
            skipped.append(str(exc))
            continue
        out[record.key] = record
    return RecordsRead(out, tuple(skipped))


def parse_record(line: str, where: str) -> Any:
    """One results.jsonl line as an `AttemptRecord`; FileFormatError naming `where` if it is not one."""
    from ttviz.engine.records import AttemptRecord

    try:
        obj = json.loads(line)
    except ValueError as exc:
        raise FileFormatError(f"{where}: not valid JSON ({exc})") from exc
    try:
        return AttemptRecord.from_json(obj, where)
    except FileFormatError:
        raise
    except (IndexError, KeyError, TypeError, ValueError, AttributeError) as exc:  # a field of the wrong shape
        raise FileFormatError(f"{where}: malformed attempt record ({type(exc).__name__}: {exc})") from exc


def load_run(run_dir: Path, *, library_path: Path, tasks_dir: Path) -> RunContext:
    """Open a run directory; `library_path` and `tasks_dir` are the base inputs the run was started with."""
    root = Path(run_dir).resolve()
    config_path = root / "config.json"
    try:
        config = json.loads(config_path.read_text())
    except OSError as exc:
        raise FileFormatError(f"{config_path}: cannot read the run's config ({exc.strerror or exc})") from exc
    except ValueError as exc:
        raise FileFormatError(f"{config_path}: not valid JSON ({exc})") from exc
    if not isinstance(config, dict):
        raise FileFormatError(f"{config_path}: expected a JSON object")
    read = read_records(root / "results.jsonl")
    failures = tuple(
        FailedAttempt(key, *failure_cause(r), r) for key, r in sorted(read.records.items()) if not r.success
    )
    try:
        inputs = json.loads((root / "inputs.json").read_text())
    except (OSError, ValueError):
        inputs = {}
    return RunContext(
        root, config, read.records, failures, read.skipped, Path(library_path), Path(tasks_dir), dict(inputs)
    )


def _inside(ctx: RunContext, path: Path) -> Path:
    resolved = path.resolve()
    if not resolved.is_relative_to(ctx.root):
        raise InvalidInputError(f"run: {path} points outside the run directory {ctx.root}")
    return resolved


def _check_digest(ctx: RunContext, path: Path, expected: Any, what: str) -> None:
    from ttviz.engine.rundir import file_digest

    if expected is not None and file_digest(path) != expected:
        used = ""
        if ctx.inputs:
            used = f" (it was run with library {ctx.inputs.get('library')}, tasks {ctx.inputs.get('tasks_dir')})"
        raise FileFormatError(
            f"{path}: differs from the {what} this run used (digest mismatch in config.json){used}; start the app "
            "with the run's inputs (--library DIR, --tasks DIR/eval.*) to replay its attempts"
        )


def attempt_inputs(ctx: RunContext, record: Any) -> tuple[Any, np.ndarray, Any]:
    """(library, initial nodes (V, 3), stats or None) exactly as the attempt ran."""
    from ttviz.assets import task_file
    from ttviz.engine.library_growth import load_delta, stats_array, update_stats
    from ttviz.engine.records import train_key
    from ttviz.engine.rundir import RunDir
    from ttviz.library import load_library
    from ttviz.tasks import load_tasks

    run = RunDir(ctx.root)
    _check_digest(ctx, ctx.library_path, ctx.config.get("library_digest"), "base library")
    base = load_library(ctx.library_path)
    if not record.task or Path(record.task).name != record.task or record.task.startswith("."):
        raise FileFormatError(
            f"{run.results}: attempt {record.key}: field 'task': expected a task-set name, got {record.task!r}"
        )
    tasks_path = task_file(ctx.tasks_dir, record.task)
    _check_digest(ctx, tasks_path, ctx.config.get("tasks", {}).get(tasks_path.name), "task set")
    nodes = load_tasks(tasks_path).initial_nodes[record.task_index]
    stats = None
    if record.phase == "eval":
        if record.set_index is None or record.snapshot is None:
            library = base
        else:
            library = load_library(_inside(ctx, run.snapshot(record.variant, record.set_index, record.snapshot)))
        return library, nodes, stats
    library, counts = base, {}
    for j in range(record.index):
        prev = ctx.records.get(train_key(record.variant, record.set_index, j))
        if prev is None:
            raise FileFormatError(f"{run.results}: attempt {j} of {record.key}'s set is missing; cannot rebuild it")
        if prev.success:
            library = library.with_entries(load_delta(_inside(ctx, run.delta(record.variant, record.set_index, j))))
        update_stats(counts, prev)
    if record.policy.get("explore") == "ucb":
        stats = stats_array(library, counts)
    return library, nodes, stats


@dataclass(frozen=True)
class AttemptReplay:
    """A failed attempt re-run exactly: the library it ran with, the fresh record (its payload holds each step's
    observed cloud, true nodes and recorded frames) and the whole attempt as one rollout."""

    attempt: FailedAttempt
    library: Any
    record: Any
    rollout: Any

    @property
    def n_steps(self) -> int:
        return len(self.record.steps)


def replay(ctx: RunContext, attempt: FailedAttempt, *, record_fps: float) -> AttemptReplay:
    """Re-run a failed attempt exactly; its steps laid end to end as one `ttviz.app.compute.Rollout`."""
    from ttviz.app.compute import Rollout, verdict_of
    from ttviz.engine.attempt import replay_attempt
    from ttviz.sim import RopeWorld
    from ttviz.trajectory import GRIPPERS

    t0 = time.perf_counter()
    library, nodes, stats = attempt_inputs(ctx, attempt.record)
    fresh = replay_attempt(RopeWorld(), library, nodes, attempt.record, stats=stats, record_fps=record_fps)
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
        events += [Event(g[0], float(g[2]) + offset, g[3]) for g in step.grasps]
    knot, n_crossings, diagram = verdict_of(np.asarray(parts[-1].rope_nodes[-1]))
    steps = ", ".join(
        f"step {s.step}: {s.chosen} ({s.status}{', misgrasp' if s.misgrasp else ''})" for s in fresh.steps
    )
    rollout = Rollout(
        label=f"replay of {attempt.key} ({attempt.kind}); {steps}",
        times=np.concatenate(times),
        rope_nodes=np.concatenate([f.rope_nodes for f in parts]),
        T_world_tool={g: np.concatenate([f.T_world_tool[g] for f in parts]) for g in GRIPPERS},
        opening={g: np.concatenate([f.opening[g] for f in parts]) for g in GRIPPERS},
        events=tuple(events),
        status=attempt.kind,
        knot=knot,
        crossings=n_crossings,
        wall_s=time.perf_counter() - t0,
        diagram=diagram,
    )
    return AttemptReplay(attempt, library, fresh, rollout)


def step_scene(rep: AttemptReplay, k: int) -> Any:
    """Step `k`'s scene exactly as the attempt saw it: the true rope and the cloud observed with the attempt's
    own noise (from the replay's payload), as a `ttviz.app.compute.TestScene`."""
    from ttviz.app.compute import TestScene

    payload = _payload(rep, k)
    label = f"{rep.attempt.key} step {k}"
    return TestScene(label, "attempt", ("attempt", k), np.asarray(payload.nodes), np.asarray(payload.cloud), -1)


def step_rollout(rep: AttemptReplay, k: int, *, beside: Any = None) -> Any:
    """Step `k`'s recorded execution as a rollout (verdict on its last frame); `beside`: played next to it."""
    from ttviz.app.compute import rollout_from_frames

    step, frames = rep.record.steps[k], _payload(rep, k).frames
    if frames is None or not len(frames.times):
        raise InvalidInputError(f"replay: step {k} of {rep.attempt.key} recorded no frames")
    events = tuple(Event(g[0], float(g[2]), g[3]) for g in step.grasps)
    label = f"{rep.attempt.key} step {k}: {step.chosen} ({step.status}{', misgrasp' if step.misgrasp else ''})"
    rollout = rollout_from_frames(label, frames, events, step.status, np.asarray(frames.rope_nodes[-1]), 0.0)
    return replace(rollout, beside=beside)


def _payload(rep: AttemptReplay, k: int) -> Any:
    payload = rep.record.payload or ()
    if not 0 <= k < len(payload):
        raise InvalidInputError(f"step: expected 0..{len(payload) - 1} for {rep.attempt.key}, got {k}")
    return payload[k]
