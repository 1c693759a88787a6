"""What an attempt of a run ran with, rebuilt from the run directory: the one place the app's failed-transfer
browser, `ttviz.engine.replay` and the runner's resume get it from (if they disagreed, replays would stop being
exact).

`open_run` reads a run directory without changing it (a torn last line of results.jsonl, an interrupted append,
is skipped, not cut) and opens only files inside it, besides the base library and task sets. `attempt_context`
gives attempt `key`'s record, the library it ran with (the base library for the baseline, its snapshot for an
evaluation, the base library plus the deltas of the set's earlier successful attempts for training), the
snapshot, the initial rope, the UCB statistics and the seed; the base inputs must match the digests in
config.json. `training_library` is the step shared with the runner: the library a training attempt starts from.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ttviz.assets import task_file
from ttviz.engine.library_growth import count_choices, load_delta, stats_array
from ttviz.engine.policies import EntryStats
from ttviz.engine.records import AttemptRecord, train_key
from ttviz.engine.rundir import INPUTS, RunDir, file_digest, iter_records, read_record, slim
from ttviz.errors import FileFormatError, InvalidInputError
from ttviz.jsonfields import read_json_object
from ttviz.library import Library, load_library
from ttviz.tasks import load_tasks


@dataclass(frozen=True)
class RunReader:
    """A run directory opened read-only: config.json, inputs.json (empty when missing), every attempt's slim record
    by key (`ttviz.engine.rundir.slim`), and the base inputs replays use (the ones inputs.json names unless others
    were given). Full records are read on demand (`record`): they hold every step's trajectory."""

    run: RunDir
    config: dict[str, Any]
    inputs: dict[str, Any]
    results: dict[str, dict[str, Any]]
    library_path: Path
    tasks_dir: Path

    def record(self, key: str) -> AttemptRecord:
        return read_record(self.run, key)

    def inside(self, path: Path) -> Path:
        """`path` resolved; an error if it leaves the run directory."""
        resolved = path.resolve()
        if not resolved.is_relative_to(self.run.root):
            raise InvalidInputError(f"run: {path} points outside the run directory {self.run.root}")
        return resolved


def open_run(run_dir: str | Path, *, library_path: Path | None = None, tasks_dir: Path | None = None) -> RunReader:
    """Open `run_dir` read-only. library_path, tasks_dir: the base inputs (default: those in inputs.json)."""
    run = RunDir(Path(run_dir).resolve())
    config = read_json_object(run.config, "the run's config").obj
    inputs = read_json_object(run.root / INPUTS, "the run's inputs").obj if (run.root / INPUTS).exists() else {}
    base: dict[str, Path] = {}
    for name, given in (("library", library_path), ("tasks_dir", tasks_dir)):
        recorded = inputs.get(name)
        if given is None and not isinstance(recorded, str):
            raise FileFormatError(f"{run.root / INPUTS}: field {name!r}: missing; name the run's base inputs")
        base[name] = Path(given if given is not None else recorded)
    results = {record.key: slim(obj) for record, obj in iter_records(run)}
    return RunReader(run, config, inputs, results, base["library"], base["tasks_dir"])


@dataclass(frozen=True, eq=False)
class AttemptContext:
    """Everything `replay_attempt` needs: the record, its library (and snapshot: None for training and the
    baseline), initial nodes (V, 3), UCB statistics (None unless the attempt explored with UCB) and seed."""

    record: AttemptRecord
    library: Library
    snapshot: int | None
    initial_nodes: np.ndarray
    stats: EntryStats | None
    seed: tuple[int, ...]


def training_library(
    base: Library, successes: Iterable[int], before: int, delta_path: Callable[[int], Path]
) -> Library:
    """The library training attempt `before` of a set starts from (Alg. 1): `base` plus the entries of the delta
    files of the set's successful attempts before it, in order."""
    entries = [e for i in sorted(successes) if i < before for e in load_delta(delta_path(i))]
    return base.with_entries(entries)


def _check_digest(reader: RunReader, path: Path, expected: object, what: str) -> None:
    if expected is not None and file_digest(path) != expected:
        used = ""
        if reader.inputs:
            used = f" (it was run with library {reader.inputs.get('library')}, tasks {reader.inputs.get('tasks_dir')})"
        raise FileFormatError(
            f"{path}: differs from the {what} this run used (digest mismatch in config.json){used}; give the run's "
            "inputs (--library DIR, --tasks DIR/eval.*) to replay its attempts"
        )


def attempt_context(reader: RunReader, key: str) -> AttemptContext:
    """What attempt `key` of the run ran with (see the module docstring)."""
    record = reader.record(key)
    _check_digest(reader, reader.library_path, reader.config.get("library_digest"), "base library")
    base = load_library(reader.library_path)
    if not record.task or Path(record.task).name != record.task or record.task.startswith("."):
        raise FileFormatError(
            f"{reader.run.results}: attempt {key}: field 'task': expected a task-set name, got {record.task!r}"
        )
    tasks_path = task_file(reader.tasks_dir, record.task)
    _check_digest(reader, tasks_path, reader.config.get("tasks", {}).get(tasks_path.name), "task set")
    nodes = load_tasks(tasks_path).initial_nodes[record.task_index]
    stats = None
    if record.phase == "eval":
        if record.set_index is None or record.snapshot is None:
            library = base
        else:
            snapshot = reader.run.snapshot(record.variant, record.set_index, record.snapshot)
            library = load_library(reader.inside(snapshot))
        return AttemptContext(record, library, record.snapshot, nodes, stats, record.seed)
    set_index = record.set_index if record.set_index is not None else 0
    successes, counts = [], {}
    for i in range(record.index):
        prev = reader.results.get(train_key(record.variant, set_index, i))
        if prev is None:
            raise FileFormatError(f"{reader.run.results}: attempt {i} of {key}'s set is missing; cannot rebuild it")
        if prev["success"]:
            successes.append(i)
        count_choices(counts, (st["chosen"] for st in prev["steps"]), prev["success"])

    def delta(i: int) -> Path:
        path = reader.inside(reader.run.delta(record.variant, set_index, i))
        if not path.exists():
            raise FileFormatError(f"{path}: missing; results.jsonl says training attempt {i} succeeded")
        return path

    library = training_library(base, successes, record.index, delta)
    if record.policy.explore == "ucb":  # burn-in attempts record the greedy policy they ran
        stats = stats_array(library, counts)
    return AttemptContext(record, library, None, nodes, stats, record.seed)
