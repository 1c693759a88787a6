"""`ttviz bench rollout`: full attempts per hour (observe, score, register, execute, settle, knot check).

Baseline attempts (originals-only nearest neighbour) on the first evaluation states, through the same local
process pool the runner uses, once per worker count. Each pool is warmed first (one attempt per worker: imports,
world construction), then `attempts` attempts are timed from submission to the last record. Besides attempts per
hour it prints where a step's time goes: wall seconds per phase and simulated seconds per step, the simulator's
real-time factor, and the library size. `--grow-to N` first grows the library to N entries with jittered copies of
its demonstrations (all originals, so the baseline scores every one: selection cost as in a bootstrapped library).
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ttviz import assets

PHASES = ("observe", "select", "transfer", "execute", "settle", "knot")


@dataclass(frozen=True)
class BenchRolloutConfig:
    """Measurement size of `ttviz bench rollout`."""

    attempts: int = 4
    """Timed attempts per worker count."""
    workers: tuple[int, ...] = (1, 2)
    """Worker counts to measure."""
    max_steps: int = 3
    """Step limit per attempt (the paper's is 5)."""
    seed: int = 0
    library: Path | None = None
    """Library directory (default: the shipped demos/default)."""
    tasks: Path | None = None
    """Task-set directory (default: the shipped tasks/)."""
    grow_to: int | None = None
    """Grow the library to this many entries (jittered copies of whole demonstrations) before measuring."""


def grown_library(library: Any, size: int, rng: np.random.Generator, *, jitter: float = 0.002) -> Any:
    """`library` plus copies of its demonstrations, clouds jittered by N(0, jitter) per coordinate, until it has at
    least `size` entries. Copies are originals (ids "<demo>.c<k>"), so they compete in every selection."""
    from ttviz.library import Demonstration, Library, LibraryEntry

    entries, demos = list(library.entries), list(library.demos)
    copy = 0
    while len(entries) < size:
        copy += 1
        for demo in library.demos:
            ids = tuple(f"{e}.c{copy}" for e in demo.entry_ids)
            for new_id, old_id in zip(ids, demo.entry_ids, strict=True):
                e = library.get(old_id)
                cloud = e.cloud + rng.normal(0.0, jitter, e.cloud.shape)
                entries.append(
                    LibraryEntry(new_id, e.step, None, new_id, cloud, e.nodes, e.trajectory, cell_counts=e.cell_counts)
                )
            demos.append(Demonstration(f"{demo.id}.c{copy}", demo.initial_nodes, ids))
            if len(entries) >= size:
                break
    return Library(tuple(entries), tuple(demos), {**library.meta, "grown_to": size})


def baseline_records(
    library: Path,
    eval_file: Path,
    indices: list[int],
    *,
    workers: int,
    seed: int,
    max_steps: int,
    chunk: int = 1,
    variant: str = "baseline",
) -> Iterator[Any]:
    """Yield the baseline's `AttemptRecord` of every evaluation state in `indices` (in finishing order), run in a
    local pool of `workers` processes exactly as `ttviz run` evaluates the baseline, `chunk` states per task.
    variant: the policy (`ttviz.engine.work.eval_policy`) run on the original library instead of the baseline's."""
    from ttviz.engine.backend import LocalBackend
    from ttviz.engine.work import EvalTask, RunSpec

    backend = LocalBackend(workers)
    spec = RunSpec(seed, max_steps, None, 3, 0, registration_threads=backend.registration_threads)
    try:
        tasks = [indices[i : i + chunk] for i in range(0, len(indices), chunk)]
        for k, part in enumerate(tasks):
            attempts = tuple((None, i) for i in part)
            backend.submit(EvalTask(f"t{k}", variant, None, ((None, str(library)),), attempts, str(eval_file), spec))
        done = 0
        while done < len(tasks):
            msg = backend.next_message(timeout=1.0)
            if msg is None:
                continue
            kind, task_id, body = msg
            if kind in ("error", "lost"):
                raise RuntimeError(f"bench attempt {task_id} failed ({kind}):\n{body}")
            if kind == "record":
                yield body
            else:
                done += 1
    finally:
        backend.close()


def phase_breakdown(records: list[Any]) -> dict[str, Any]:
    """Mean wall seconds per step of each phase, simulated seconds per step (execute, settle) and the simulator's
    real-time factor over execute + settle."""
    steps = [t for r in records for t in r.timing["steps"]]
    mean = {p: float(np.mean([t[p] for t in steps])) for p in PHASES}
    sim = {p: float(np.mean([t[f"sim_{p}"] for t in steps])) for p in ("execute", "settle")}
    return {
        "steps": len(steps),
        "wall_s_per_step": {p: round(v, 4) for p, v in mean.items()},
        "sim_s_per_step": {p: round(v, 3) for p, v in sim.items()},
        "real_time_factor": round((sim["execute"] + sim["settle"]) / (mean["execute"] + mean["settle"]), 2),
    }


def _measure(config: BenchRolloutConfig, library: Path, workers: int, eval_file: Path) -> dict[str, Any]:
    def run(indices: list[int]) -> list[Any]:
        return list(
            baseline_records(library, eval_file, indices, workers=workers, seed=config.seed, max_steps=config.max_steps)
        )

    run(list(range(workers)))  # warm-up: imports, world construction
    t0 = time.perf_counter()
    records = run(list(range(workers, workers + config.attempts)))
    elapsed = time.perf_counter() - t0
    return {
        "attempts_per_hour": 3600.0 * len(records) / elapsed,
        "elapsed_s": elapsed,
        "mean_attempt_wall_s": sum(r.timing["total"] for r in records) / len(records),
        "mean_steps": sum(len(r.steps) for r in records) / len(records),
        "successes": sum(r.success for r in records),
        "phases": phase_breakdown(records),
    }


def main(config: BenchRolloutConfig) -> int:
    from ttviz.errors import InvalidInputError
    from ttviz.library import load_library, save_library
    from ttviz.tasks import load_tasks

    if config.attempts < 1 or not config.workers or min(config.workers) < 1:
        raise InvalidInputError("attempts, workers: expected attempts >= 1 and worker counts >= 1")
    library_path = config.library if config.library is not None else assets.default_library()
    tasks_dir = config.tasks if config.tasks is not None else assets.default_tasks_dir()
    eval_file = assets.task_file(tasks_dir, "eval")
    need = max(config.workers) + config.attempts
    if len(load_tasks(eval_file)) < need:
        raise InvalidInputError(f"attempts: needs {need} evaluation states, {eval_file} has fewer")
    library = load_library(library_path)
    with tempfile.TemporaryDirectory(prefix="ttviz-bench-") as tmp:
        path = Path(library_path)
        if config.grow_to is not None:
            library = grown_library(library, config.grow_to, np.random.default_rng(config.seed))
            path = Path(tmp) / "grown"
            save_library(library, path)
        out = {
            "bench": "rollout",
            "attempts": config.attempts,
            "max_steps": config.max_steps,
            "library_size": len(library),
            "cpu_count": os.cpu_count(),
            "workers": {str(w): _measure(config, path, w, eval_file) for w in config.workers},
        }
    print(json.dumps(out, sort_keys=True))
    return 0
