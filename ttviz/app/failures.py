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
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ttviz.errors import FileFormatError, InvalidInputError

FailureKind = Literal["no knot", "misgrasp", "sim_error"]


@dataclass(frozen=True)
class FailedAttempt:
    """A failed attempt: its record (`ttviz.engine.records.AttemptRecord`) and why it failed."""

    key: str
    kind: FailureKind
    record: Any

    @property
    def label(self) -> str:
        return f"{self.key} · {self.kind} · {len(self.record.steps)} steps"


@dataclass(frozen=True)
class RunContext:
    """A run directory opened for replay: its config, every record by key, and the failed ones in key order."""

    root: Path
    config: dict[str, Any]
    records: dict[str, Any]
    failures: tuple[FailedAttempt, ...]
    library_path: Path
    tasks_dir: Path
    inputs: dict[str, Any]  # inputs.json: the paths the run was started with (named in errors, never opened)


@dataclass(frozen=True)
class Event:
    """A grasp event on the replay's timeline: gripper, time (s), kind ("grasp", "release", "misgrasp")."""

    gripper: str
    time: float
    kind: str


def failure_kind(record: Any) -> FailureKind:
    """sim_error if any step faulted, else misgrasp if any close held nothing, else "no knot"."""
    if any(s.status != "ok" for s in record.steps):
        return "sim_error"
    if any(s.misgrasp for s in record.steps):
        return "misgrasp"
    return "no knot"


def read_records(path: Path) -> dict[str, Any]:
    """Records of a results.jsonl by key, without modifying the file."""
    from ttviz.engine.records import AttemptRecord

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
    for n, line in enumerate(lines, start=1):
        where = f"{path}: line {n}"
        try:
            obj = json.loads(line)
        except ValueError as exc:
            raise FileFormatError(f"{where}: not valid JSON ({exc})") from exc
        record = AttemptRecord.from_json(obj, where)
        out[record.key] = record
    return out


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
    records = read_records(root / "results.jsonl")
    failures = tuple(FailedAttempt(key, failure_kind(r), r) for key, r in sorted(records.items()) if not r.success)
    try:
        inputs = json.loads((root / "inputs.json").read_text())
    except (OSError, ValueError):
        inputs = {}
    return RunContext(root, config, records, failures, Path(library_path), Path(tasks_dir), dict(inputs))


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


def replay(ctx: RunContext, attempt: FailedAttempt, *, record_fps: float) -> Any:
    """Re-run a failed attempt exactly and return its steps as one `ttviz.app.compute.Rollout`."""
    from ttviz.app.compute import Rollout
    from ttviz.engine.attempt import replay_attempt
    from ttviz.knots import crossings, is_overhand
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
    final = np.asarray(parts[-1].rope_nodes[-1])
    steps = ", ".join(
        f"step {s.step}: {s.chosen} ({s.status}{', misgrasp' if s.misgrasp else ''})" for s in fresh.steps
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
