"""Work units the driver hands to a backend, and the worker side that runs them.

A unit is either a training set of one variant (sequential: the library grows) resumed from some attempt, or a
chunk of evaluation attempts against one frozen library. `execute_task` yields one `AttemptRecord` (with payload)
per finished attempt; workers never write files, so any backend (local pool, Ray) only has to ship tasks out and
records back. Each worker process builds one RopeWorld and restores its pristine state before every attempt, so an
attempt's outcome does not depend on which worker ran what before it.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ttviz.engine.attempt import AttemptIdentity, StepMemo, run_attempt
from ttviz.engine.library_growth import derived_entries, stats_array, update_stats
from ttviz.engine.presets import BASELINE, VARIANTS, Policy
from ttviz.engine.records import AttemptRecord, eval_key, train_key
from ttviz.library import Library, load_library
from ttviz.tasks import TaskSet, load_tasks

TRAIN_PHASE, EVAL_PHASE = 0, 1


@dataclass(frozen=True)
class RunSpec:
    """Per-run settings every attempt needs. cache_mb: each worker's cache budget (results do not depend on it),
    a third each for prepared registration operators of clouds, stacked libraries, and loaded snapshot libraries;
    a cache always keeps the item in use, so a library larger than its third still works. registration_threads:
    threads of each attempt's library scoring and execution registration (results do not depend on it either)."""

    seed: int
    max_steps: int
    record_fps: float | None
    top_k_logged: int
    n_burn_in: int
    cache_mb: int = 384
    registration_threads: int = 1


@dataclass(frozen=True)
class TrainTask:
    """Training attempts start..stop-1 of one set for one variant; library and stats as of attempt `start`."""

    task_id: str
    variant: str
    set_index: int
    start: int
    stop: int
    library: Library
    stats: dict[str, list[int]]
    tasks_file: str
    spec: RunSpec


@dataclass(frozen=True)
class EvalTask:
    """Evaluation attempts against frozen libraries: `libraries` are (snapshot, path) pairs of one unit, nested and
    in order (a training set's snapshots; the originals alone, snapshot None, for a baseline), `attempts` the
    (snapshot, state index) pairs to run, library by library. The attempts of one state share their steps
    (`StepMemo`), so a later snapshot re-runs only the steps whose choice changed."""

    task_id: str
    variant: str
    set_index: int | None
    libraries: tuple[tuple[int | None, str], ...]
    attempts: tuple[tuple[int | None, int], ...]
    tasks_file: str
    spec: RunSpec

    def keys(self) -> list[str]:
        """The attempts' record keys, in order."""
        return [eval_key(self.variant, self.set_index, snapshot, i) for snapshot, i in self.attempts]


def train_seed(seed: int, set_index: int, index: int) -> tuple[int, ...]:
    return (seed, TRAIN_PHASE, set_index, index)


def eval_seed(seed: int, index: int) -> tuple[int, ...]:
    """The same for the baseline and every snapshot and variant: paired comparisons on identical noise."""
    return (seed, EVAL_PHASE, 0, index)


def eval_policy(variant: str) -> Policy:
    return BASELINE if variant == "baseline" else VARIANTS[variant].greedy()


def library_nbytes(library: Library) -> int:
    """Bytes of a library's arrays (clouds, nodes, trajectories, correspondences)."""
    total = 0
    for e in library.entries:
        t = e.trajectory
        arrays = (e.cloud, e.nodes, e.corr_to_root, t.speed, t.left.T_world_tool, t.left.opening, t.right.T_world_tool)
        total += sum(a.nbytes for a in (*arrays, t.right.opening) if a is not None)
    return total


class _WorkerState:
    """Per-process caches: one world (and its pristine state), task sets by path, and loaded libraries by path up
    to `library_bytes` (least recently used out first; the newest always stays)."""

    def __init__(self) -> None:
        self.world: Any = None
        self.pristine: Any = None
        self.tasks: dict[str, TaskSet] = {}
        self.libraries: dict[str, tuple[Library, int]] = {}
        self.library_bytes = 128 * 2**20

    def set_cache_mb(self, cache_mb: int) -> None:
        from ttviz.registration.batch import set_cache_bytes

        third = cache_mb * 2**20 // 3
        set_cache_bytes(clouds=third, libraries=third)
        self.library_bytes = third

    def fresh_world(self) -> Any:
        if self.world is None:
            from ttviz.sim import RopeConfig, RopeWorld

            self.world = RopeWorld(RopeConfig())
            self.pristine = self.world.get_state()
        else:
            self.world.set_state(self.pristine)
        return self.world

    def taskset(self, path: str) -> TaskSet:
        if path not in self.tasks:
            self.tasks[path] = load_tasks(path)
        return self.tasks[path]

    def library(self, path: str) -> Library:
        if path not in self.libraries:
            self.put_library(path, load_library(path))
        item = self.libraries.pop(path)
        self.libraries[path] = item  # most recently used last
        return item[0]

    def put_library(self, path: str, library: Library) -> None:
        self.libraries.pop(path, None)
        self.libraries[path] = (library, library_nbytes(library))
        while len(self.libraries) > 1 and sum(n for _, n in self.libraries.values()) > self.library_bytes:
            self.libraries.pop(next(iter(self.libraries)))


_STATE = _WorkerState()


def cache_inputs(*, tasks: dict[str, TaskSet], libraries: dict[str, Library]) -> None:
    """Seed this worker's caches by path (a remote worker gets the driver's files this way)."""
    _STATE.tasks.update(tasks)
    for path, library in libraries.items():
        _STATE.put_library(path, library)


def execute_task(task: TrainTask | EvalTask) -> Iterator[AttemptRecord]:
    """Run a unit, yielding each attempt's record as it finishes."""
    spec = task.spec
    _STATE.set_cache_mb(spec.cache_mb)
    tasks = _STATE.taskset(task.tasks_file)
    name = Path(task.tasks_file).name.split(".")[0]
    if isinstance(task, TrainTask):
        library = task.library
        stats = {k: list(v) for k, v in task.stats.items()}
        base = VARIANTS[task.variant]
        for i in range(task.start, task.stop):
            burn_in = i < spec.n_burn_in
            policy = base.burn_in() if burn_in else base
            record = run_attempt(
                _STATE.fresh_world(),
                library,
                tasks.initial_nodes[i],
                policy,
                train_seed(spec.seed, task.set_index, i),
                identity=AttemptIdentity(
                    train_key(task.variant, task.set_index, i),
                    "train",
                    task.variant,
                    task.set_index,
                    None,
                    i,
                    name,
                    i,
                    burn_in,
                ),
                max_steps=spec.max_steps,
                stats=stats_array(library, stats) if policy.explore == "ucb" else None,
                record_fps=spec.record_fps,
                top_k_logged=spec.top_k_logged,
                registration_threads=spec.registration_threads,
            )
            library = library.with_entries(derived_entries(library, record))
            update_stats(stats, record)
            yield record
        return
    policy = eval_policy(task.variant)
    paths = dict(task.libraries)
    shares = StepMemo.shares(policy)  # otherwise each attempt runs on its own
    memos: dict[int, StepMemo] = {}
    for snapshot, i in task.attempts:
        yield run_attempt(
            _STATE.fresh_world(),
            _STATE.library(paths[snapshot]),
            tasks.initial_nodes[i],
            policy,
            eval_seed(spec.seed, i),
            identity=AttemptIdentity(
                eval_key(task.variant, task.set_index, snapshot, i),
                "eval",
                task.variant,
                task.set_index,
                snapshot,
                i,
                name,
                i,
            ),
            max_steps=spec.max_steps,
            record_fps=spec.record_fps,
            top_k_logged=spec.top_k_logged,
            registration_threads=spec.registration_threads,
            memo=memos.setdefault(i, StepMemo()) if shares else None,
        )
