"""`ttviz bench snapshots`: a training set's snapshots evaluated with shared steps versus attempt by attempt.

On evaluation states start .. start + n - 1 of a run directory's task set, every snapshot of one (variant, set) is
evaluated twice in this process, state by state: once as separate plain attempts, once through one `StepMemo` per
state as `ttviz run` evaluates them. Prints one JSON object: wall seconds of each way and their ratio, the share of
steps not re-executed, the entries scored, and how many shared records differ from the plain ones (any difference
is an error: exit code 1). Where the run's results.jsonl holds an attempt already, the plain record is checked
against it too, so the bench also tells whether a run's evaluation records are those plain attempts would write.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ttviz.engine.presets import VARIANTS, VariantName


@dataclass(frozen=True)
class BenchSnapshotsConfig:
    """Which run, set and evaluation states `ttviz bench snapshots` measures."""

    run: Path
    """Run directory (`ttviz run --out`) whose training froze the snapshots."""
    variant: VariantName = "iterated"
    """Variant whose snapshots are evaluated."""
    set_index: int = 0
    """Training set whose snapshots are evaluated."""
    start: int = 0
    """First evaluation state (an index into the run's evaluation task set)."""
    n: int = 6
    """Number of evaluation states."""
    tasks: Path | None = None
    """Task-set directory (default: the one the run recorded in inputs.json)."""


def _snapshots(run: Any, snapshots: list[int], variant: str, set_index: int) -> list[tuple[int, Path]]:
    """The (snapshot, path) pairs of the preset's snapshots of one set (`RunDir.snapshot`), all frozen."""
    from ttviz.errors import InvalidInputError

    found = [(snap, run.snapshot(variant, set_index, snap)) for snap in snapshots]
    missing = [path.name for _, path in found if not path.is_dir()]
    if missing:
        raise InvalidInputError(
            f"run: {found[0][1].parent} holds no snapshots {', '.join(missing)}; has the set finished training?"
        )
    return found


def main(config: BenchSnapshotsConfig) -> int:
    from ttviz.engine.attempt import StepMemo, run_attempt
    from ttviz.engine.context import open_run
    from ttviz.engine.records import AttemptIdentity, comparable, eval_key, policy_fields_added
    from ttviz.engine.rundir import iter_records
    from ttviz.engine.runner import task_file
    from ttviz.engine.work import eval_policy, eval_seed
    from ttviz.errors import InvalidInputError
    from ttviz.library import load_library
    from ttviz.sim import RopeWorld
    from ttviz.tasks import load_tasks

    if config.n < 1 or config.start < 0:
        raise InvalidInputError(f"start, n: expected start >= 0 and n >= 1, got {config.start}, {config.n}")
    reader = open_run(config.run, tasks_dir=config.tasks)
    eval_file = task_file(reader.tasks_dir, "eval")
    tasks = load_tasks(eval_file)
    if config.start + config.n > len(tasks):
        raise InvalidInputError(f"start, n: {eval_file} has {len(tasks)} states, not {config.start + config.n}")
    seed, max_steps = int(reader.config["seed"]), int(reader.config["preset"]["max_steps"])
    top_k_logged = int(reader.config["preset"]["top_k_logged"])
    stored_policy = reader.config["policies"].get(config.variant)
    if stored_policy is None or stored_policy | policy_fields_added(stored_policy) != asdict(VARIANTS[config.variant]):
        raise InvalidInputError(
            f"variant: {reader.run.config} holds no {config.variant!r} policy, or one other than today's"
        )
    snapshots = [
        (snap, load_library(path))
        for snap, path in _snapshots(reader.run, reader.config["preset"]["snapshots"], config.variant, config.set_index)
    ]
    policy = eval_policy(config.variant)
    indices = range(config.start, config.start + config.n)
    wanted = {eval_key(config.variant, config.set_index, snap, i) for snap, _ in snapshots for i in indices}
    stored = {r.key: comparable(obj) for r, obj in iter_records(reader.run) if r.key in wanted}
    world = RopeWorld()
    pristine = world.get_state()

    def attempt(library: Any, snap: int, i: int, memo: StepMemo | None) -> Any:
        world.set_state(pristine)
        ident = AttemptIdentity(
            eval_key(config.variant, config.set_index, snap, i), "eval", config.variant, config.set_index, snap, i,
            eval_file.name.split(".")[0], i,
        )  # fmt: skip
        return run_attempt(
            world, library, tasks.initial_nodes[i], policy, eval_seed(seed, i), identity=ident, max_steps=max_steps,
            top_k_logged=top_k_logged, memo=memo,
        )  # fmt: skip

    wall = {"plain": 0.0, "shared": 0.0}
    scored = {"plain": 0, "shared": 0}
    steps = reused = differ = checked = stored_differ = 0
    for i in indices:
        memo = StepMemo()
        for snap, library in snapshots:
            t0 = time.perf_counter()
            plain = attempt(library, snap, i, None)
            t1 = time.perf_counter()
            shared = attempt(library, snap, i, memo)
            wall["plain"] += t1 - t0
            wall["shared"] += time.perf_counter() - t1
            want = comparable(json.loads(plain.to_line()))
            differ += comparable(json.loads(shared.to_line())) != want
            if plain.key in stored:
                checked += 1
                stored_differ += stored[plain.key] != want
            steps += len(shared.steps)
            reused += int(sum(t["reused"] for t in shared.timing["steps"]))
            scored["plain"] += len(library) * len(plain.steps)
        scored["shared"] += sum(len(node.costs) for node in memo.nodes.values())
    n_attempts = config.n * len(snapshots)
    print(
        json.dumps(
            {
                "bench": "snapshots",
                "variant": config.variant,
                "set": config.set_index,
                "snapshots": {str(snap): len(library) for snap, library in snapshots},
                "states": [config.start, config.start + config.n - 1],
                "attempts": n_attempts,
                "wall_s": {k: round(v, 2) for k, v in wall.items()},
                "wall_s_per_attempt": {k: round(v / n_attempts, 3) for k, v in wall.items()},
                "speedup": round(wall["plain"] / wall["shared"], 2),
                "steps": steps,
                "steps_reused": reused,
                "entries_scored": scored,
                "records_differ": differ,
                "stored_checked": checked,
                "stored_differ": stored_differ,
            },
            sort_keys=True,
        )
    )
    return 1 if differ or stored_differ else 0
