"""`ttviz bench rollout`: full attempts per hour (observe, score, register, execute, settle, knot check).

Baseline attempts (originals-only nearest neighbour) on the first evaluation states, through the same local
process pool the runner uses, once per worker count. Each pool is warmed first (one attempt per worker: imports,
world construction), then `attempts` attempts are timed from submission to the last record.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

from ttviz import assets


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


def _measure(config: BenchRolloutConfig, workers: int, library: Path, eval_file: Path) -> dict[str, float]:
    from ttviz.engine.backend import LocalBackend
    from ttviz.engine.work import EvalTask, RunSpec

    spec = RunSpec(config.seed, config.max_steps, None, 3, 0)

    def run(indices: list[int]) -> list:
        for i in indices:
            backend.submit(EvalTask(f"e{i}", "baseline", None, None, (i,), str(library), str(eval_file), spec))
        records, done = [], 0
        while done < len(indices):
            msg = backend.next_message(timeout=1.0)
            if msg is None:
                continue
            kind, task_id, body = msg
            if kind == "error":
                raise RuntimeError(f"bench attempt {task_id} failed:\n{body}")
            if kind == "record":
                records.append(body)
            else:
                done += 1
        return records

    backend = LocalBackend(workers)
    try:
        run(list(range(workers)))
        t0 = time.perf_counter()
        records = run(list(range(workers, workers + config.attempts)))
        elapsed = time.perf_counter() - t0
    finally:
        backend.close()
    return {
        "attempts_per_hour": 3600.0 * len(records) / elapsed,
        "elapsed_s": elapsed,
        "mean_attempt_wall_s": sum(r.timing["total"] for r in records) / len(records),
        "mean_steps": sum(len(r.steps) for r in records) / len(records),
        "successes": sum(r.success for r in records),
    }


def main(config: BenchRolloutConfig) -> int:
    from ttviz.errors import InvalidInputError
    from ttviz.tasks import load_tasks

    if config.attempts < 1 or not config.workers or min(config.workers) < 1:
        raise InvalidInputError("attempts, workers: expected attempts >= 1 and worker counts >= 1")
    library = config.library if config.library is not None else assets.default_library()
    eval_file = assets.task_file(config.tasks if config.tasks is not None else assets.default_tasks_dir(), "eval")
    need = max(config.workers) + config.attempts
    if len(load_tasks(eval_file)) < need:
        raise InvalidInputError(f"attempts: needs {need} evaluation states, {eval_file} has fewer")
    out = {
        "bench": "rollout",
        "attempts": config.attempts,
        "max_steps": config.max_steps,
        "cpu_count": os.cpu_count(),
        "workers": {str(w): _measure(config, w, library, eval_file) for w in config.workers},
    }
    print(json.dumps(out, sort_keys=True))
    return 0
