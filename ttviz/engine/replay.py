"""Replay a stored attempt of a run directory exactly (for the inspection app and for checking a run).

The library an attempt ran with is rebuilt from the run directory: the originals plus, for a training attempt,
the deltas of the same set's earlier successful attempts (and the UCB statistics of its earlier records); for an
evaluation attempt, its snapshot (or the originals for the baseline). The initial state comes from the task set
named in the record, found through the input paths the run recorded in `inputs.json`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ttviz.engine.attempt import replay_attempt
from ttviz.engine.library_growth import count_choices, load_delta, stats_array
from ttviz.engine.policies import EntryStats
from ttviz.engine.records import AttemptRecord, train_key
from ttviz.engine.rundir import INPUTS, RunDir, read_record, read_results
from ttviz.errors import FileFormatError
from ttviz.library import Library, load_library
from ttviz.tasks import load_tasks


@dataclass(frozen=True, eq=False)
class AttemptContext:
    """Everything `replay_attempt` needs: the stored record, its library, initial nodes (V, 3) and stats."""

    record: AttemptRecord
    library: Library
    initial_nodes: np.ndarray
    stats: EntryStats | None


def _inputs(run: RunDir) -> dict[str, str]:
    path = run.root / INPUTS
    try:
        data = json.loads(path.read_text())
        return {"library": str(data["library"]), "tasks_dir": str(data["tasks_dir"])}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise FileFormatError(f"{path}: missing or malformed (needs 'library' and 'tasks_dir')") from exc


def attempt_context(run_dir: str | Path, key: str) -> AttemptContext:
    """Load what attempt `key` of the run in `run_dir` ran with."""
    from ttviz.assets import task_file

    run = RunDir(Path(run_dir))
    results = read_results(run)
    record = read_record(run, key)
    inputs = _inputs(run)
    originals = load_library(inputs["library"])
    stats = None
    if record.phase == "train":
        library = originals
        counts: dict[str, list[int]] = {}
        for i in range(record.index):
            earlier = results.get(train_key(record.variant, record.set_index or 0, i))
            if earlier is None:
                raise FileFormatError(f"{run.results}: attempt {i} before {key!r} is missing")
            if earlier["success"]:
                library = library.with_entries(load_delta(run.delta(record.variant, record.set_index or 0, i)))
            count_choices(counts, (st["chosen"] for st in earlier["steps"]), earlier["success"])
        if record.policy.get("explore") == "ucb" and not record.burn_in:
            stats = stats_array(library, counts)
    elif record.set_index is None or record.snapshot is None:
        library = originals
    else:
        library = load_library(run.snapshot(record.variant, record.set_index, record.snapshot))
    tasks = load_tasks(task_file(Path(inputs["tasks_dir"]), record.task))
    return AttemptContext(record, library, tasks.initial_nodes[record.task_index], stats)


def replay_from_run(run_dir: str | Path, key: str, *, record_fps: float | None = 10.0, world: object = None):
    """Re-run attempt `key` of a run; returns the fresh `AttemptRecord` (payload: clouds, nodes, frames).

    Raises SimulationError if it does not reproduce the stored outcome.
    """
    ctx = attempt_context(run_dir, key)
    if world is None:
        from ttviz.sim import RopeWorld

        world = RopeWorld()
    return replay_attempt(world, ctx.library, ctx.initial_nodes, ctx.record, stats=ctx.stats, record_fps=record_fps)
