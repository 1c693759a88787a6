"""`ttviz bench faults`: a run that loses a worker every N seconds, against the same run undisturbed.

The same `ttviz run` (same sizes and seed) runs twice into temporary directories: undisturbed, then with a busy
worker killed (SIGKILL, as the out-of-memory killer does) every `every` seconds until it ends. The workers run the
engine's units through `_Logged`, which appends "start PID UNIT" and "end PID UNIT" lines to a log beside the runs:
a worker whose last line is a start is busy, and starts beyond the first per unit are the re-runs the faults cost.
A fault is survived when the unit it hit was not skipped. Prints one JSON object: faults injected and survived,
retries, whether the disturbed run completed, and whether its records equal the undisturbed run's key by key
(every field but the wall-clock timings); exits 0 only if all of that holds. `--backend ray` runs both on a Ray
cluster started on this machine (`ray.cluster_utils.Cluster`: one node of 1 CPU per worker, the first the head).
"""

from __future__ import annotations

import json
import os
import random
import signal
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ttviz import assets
from ttviz.engine.config import Backend
from ttviz.engine.presets import PresetName, VariantName


@dataclass(frozen=True)
class BenchFaultsConfig:
    """Size of `ttviz bench faults`: the run's sizes as in `ttviz run` (default: a quick-sized run, 34 attempts)."""

    preset: PresetName = "quick"
    sets: int | None = 1
    burn_in: int | None = 5
    snapshots: tuple[int, ...] | None = (5,)
    eval_states: int | None = 12
    eval_first: int | None = 0
    variants: tuple[VariantName, ...] | None = ("iterated",)
    max_steps: int | None = None
    workers: int = 2
    """Worker processes (local) or 1-CPU nodes of the Ray cluster (ray)."""
    every: float = 20.0
    """Seconds between kills of a busy worker in the disturbed run."""
    unit_retries: int = 2
    """As `ttviz run --unit-retries`."""
    backend: Backend = "local"
    """local: the process pool; ray: a Ray cluster of `workers` nodes started on this machine."""
    seed: int = 0
    library: Path | None = None
    """Original demonstration library (default: the shipped one)."""
    tasks: Path | None = None
    """Directory of the eval and train_XX task sets (default: the shipped ones)."""


@dataclass(frozen=True)
class _Logged:
    """The engine's unit executor, logging each unit's start and end as one line (one append write each, so the
    lines of concurrent workers do not interleave)."""

    log: str

    def _line(self, event: str, task_id: str) -> None:
        fd = os.open(self.log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, f"{event} {os.getpid()} {task_id}\n".encode())
        finally:
            os.close(fd)

    def __call__(self, task: Any) -> Iterator[Any]:
        from ttviz.engine.work import execute_task

        self._line("start", task.task_id)
        yield from execute_task(task)
        self._line("end", task.task_id)


def _events(log: Path) -> list[tuple[str, int, str]]:
    if not log.exists():
        return []
    rows = [line.split(" ", 2) for line in log.read_text().splitlines()]
    return [(event, int(pid), task_id) for event, pid, task_id in rows]


def busy_workers(log: Path) -> dict[int, str]:
    """Live worker pids whose last logged event is a unit's start -> that unit."""
    last: dict[int, tuple[str, str]] = {}
    for event, pid, task_id in _events(log):
        last[pid] = (event, task_id)
    busy = {}
    for pid, (event, task_id) in last.items():
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            continue
        if event == "start":
            busy[pid] = task_id
    return busy


def _kill_every(every: float, log: Path, rng: random.Random, stop: threading.Event, t0: float) -> list[dict]:
    """Until `stop`: every `every` seconds SIGKILL one busy worker (chosen by `rng`); the kills made."""
    kills: list[dict[str, Any]] = []
    while not stop.wait(every):
        busy = busy_workers(log)
        if not busy:
            continue
        pid = rng.choice(sorted(busy))
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:  # it ended between the look and the kill
            continue
        kills.append({"t_s": round(time.perf_counter() - t0, 1), "pid": pid, "unit": busy[pid]})
    return kills


def records_differing(a: Path, b: Path) -> list[str]:
    """Keys whose records differ between two runs' results.jsonl, or that only one has (timings not compared)."""
    from ttviz.engine.records import comparable

    def records(run: Path) -> dict[str, dict[str, Any]]:
        lines = (run / "results.jsonl").read_text().splitlines() if (run / "results.jsonl").exists() else []
        return {obj["key"]: comparable(obj) for obj in map(json.loads, lines)}

    ra, rb = records(a), records(b)
    return sorted(k for k in ra.keys() | rb.keys() if ra.get(k) != rb.get(k))


def _timed_run(run: Any, out: Path, **options: Any) -> tuple[float, bool]:
    """(seconds, completed) of one run; a run with skipped units ends in IncompleteRunError."""
    from ttviz.errors import IncompleteRunError

    t0 = time.perf_counter()
    try:
        run(out=out, **options)
    except IncompleteRunError:
        return time.perf_counter() - t0, False
    return time.perf_counter() - t0, True


def _ray_cluster(nodes: int) -> Any:
    """A Ray cluster on this machine, `nodes` nodes of 1 CPU, joined by this process."""
    from ttviz.engine.ray_backend import import_ray

    ray = import_ray()
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    for _ in range(nodes - 1):
        cluster.add_node(num_cpus=1)
    ray.init(address=cluster.address, log_to_driver=False)  # stdout holds the one JSON object
    cluster.wait_for_nodes()
    return cluster


def main(config: BenchFaultsConfig) -> int:
    from functools import partial

    from ttviz.engine.command import resolve_preset
    from ttviz.engine.config import RunConfig
    from ttviz.engine.runner import run_experiment
    from ttviz.errors import InvalidInputError

    if config.every <= 0 or config.workers < 1:
        raise InvalidInputError(f"every, workers: expected > 0 and >= 1, got {config.every} and {config.workers}")
    sizes = ("preset", "sets", "burn_in", "snapshots", "eval_states", "eval_first", "variants", "max_steps")
    preset = resolve_preset(RunConfig(**{k: getattr(config, k) for k in sizes}))
    run = partial(
        run_experiment,
        preset,
        workers=config.workers,
        seed=config.seed,
        library_path=config.library if config.library is not None else assets.default_library(),
        tasks_dir=config.tasks if config.tasks is not None else assets.default_tasks_dir(),
        backend=config.backend,
        progress=False,
        unit_retries=config.unit_retries,
    )
    cluster = _ray_cluster(config.workers) if config.backend == "ray" else None
    try:
        with tempfile.TemporaryDirectory(prefix="ttviz-bench-faults-") as tmp:
            calm, rough, log = Path(tmp) / "undisturbed", Path(tmp) / "disturbed", Path(tmp) / "units.log"
            calm_s, _ = _timed_run(run, calm)
            stop, found = threading.Event(), []
            t0 = time.perf_counter()
            killer = threading.Thread(
                target=lambda: found.extend(_kill_every(config.every, log, random.Random(config.seed), stop, t0))
            )
            killer.start()
            try:
                rough_s, complete = _timed_run(run, rough, execute=_Logged(str(log)))
            finally:
                stop.set()
                killer.join()
            starts = Counter(task_id for event, _, task_id in _events(log) if event == "start")
            summary = json.loads((rough / "summary.json").read_text())
            skipped = summary.get("skipped_units", {})
            differing = records_differing(calm, rough)
    finally:
        if cluster is not None:
            import ray

            ray.shutdown()
            cluster.shutdown()
    survived = sum(k["unit"] not in skipped for k in found)
    report = {
        "bench": "faults",
        "backend": config.backend,
        "workers": config.workers,
        "every_s": config.every,
        "unit_retries": config.unit_retries,
        "seed": config.seed,
        "preset": {k: v for k, v in asdict(preset).items() if k != "description"},
        "attempts": preset.n_attempts(),
        "undisturbed": {"elapsed_s": round(calm_s, 1), "attempts_per_hour": round(3600 * preset.n_attempts() / calm_s)},
        "disturbed": {
            "elapsed_s": round(rough_s, 1),
            "complete": complete,
            "missing_attempts": summary["n_missing"],
            "skipped_units": skipped,
        },
        "faults_injected": len(found),
        "faults_survived": survived,
        "retries": sum(starts.values()) - len(starts),
        "kills": found,
        "records_equal": not differing,
        "records_differing": differing[:10],
    }
    print(json.dumps(report, sort_keys=True))
    return 0 if complete and not differing and survived == len(found) else 1
