"""`ttviz bench memory`: resident memory of the driver and of each worker over a run of N attempts.

The attempts are a real `ttviz run` (the same driver, pool, results file, deltas, snapshots and recordings) of a
preset sized to N: one training set per worker (10 burn-in + 10·k bootstrapping attempts), snapshots every 10
attempts, and the baseline plus every snapshot evaluated on as many states as make up N. The training comes first,
so after the first ~100 attempts the run is in its steady state (evaluation against fixed libraries): memory that
still grows there grows with the number of attempts. RSS (VmRSS from /proc, Linux) is sampled every `every`
attempts; one JSON object is printed at the end.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ttviz import assets
from ttviz.engine.presets import RrdMode

_BURN_IN, _SNAPSHOT_EVERY, _STEADY_AFTER = 10, 10, 100


@dataclass(frozen=True)
class BenchMemoryConfig:
    """Size of `ttviz bench memory`."""

    attempts: int = 300
    """Attempts to run (at least 50; the preset is sized to this, the total can exceed it by a few)."""
    workers: int = 2
    """Worker processes."""
    max_steps: int = 1
    """Step limit per attempt (short attempts measure more of them per hour; the paper's limit is 5)."""
    every: int = 25
    """Sample RSS every this many attempts."""
    rrd: RrdMode = "train"
    """Which attempts get a Rerun recording (as in the quick and paper presets)."""
    cache_mb: int = 384
    """Cache budget per worker (see `ttviz run --cache-mb`)."""
    seed: int = 0
    out: Path | None = None
    """Run directory to keep (default: a temporary one, removed afterwards)."""
    library: Path | None = None
    """Original demonstration library (default: the shipped one)."""
    tasks: Path | None = None
    """Directory of the eval and train_XX task sets (default: the shipped ones)."""


def bench_preset(attempts: int, *, workers: int, n_eval_states: int, n_train_states: int, max_steps: int, rrd: str):
    """The smallest number of snapshots k for which `attempts` fit the task sets; see the module docstring."""
    from ttviz.engine.presets import Preset
    from ttviz.errors import InvalidInputError

    sets = min(workers, 10)
    k = 1
    while _BURN_IN + _SNAPSHOT_EVERY * k <= n_train_states:
        train = sets * (_BURN_IN + _SNAPSHOT_EVERY * k)
        n_eval = max(1, math.ceil((attempts - train) / (1 + sets * k)))
        if n_eval <= n_eval_states:
            return Preset(
                name="bench-memory",
                n_sets=sets,
                n_burn_in=_BURN_IN,
                snapshots=tuple(_SNAPSHOT_EVERY * (i + 1) for i in range(k)),
                n_eval=n_eval,
                variants=("iterated",),
                max_steps=max_steps,
                record_fps=5.0,
                rrd=rrd,  # type: ignore[arg-type]
                eval_chunk=10,
            )
        k += 1
    raise InvalidInputError(f"attempts: {attempts} do not fit the task sets ({n_eval_states} evaluation states)")


def _rss_mb(pid: int | str) -> dict[str, float]:
    """VmRSS and VmHWM (peak) of a process in MiB."""
    out = {}
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith(("VmRSS:", "VmHWM:")):
                out[line[:5]] = int(line.split()[1]) / 1024
    return {"rss_mb": round(out["VmRSS"], 1), "peak_mb": round(out["VmHWM"], 1)}


def _worker_pids() -> list[str]:
    """This process's pool workers (spawned children, not multiprocessing's resource tracker)."""
    me, pids = str(os.getpid()), []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/stat") as fh:
                ppid = fh.read().rsplit(")", 1)[1].split()[1]
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                cmd = fh.read()
        except OSError:
            continue
        if ppid == me and b"spawn_main" in cmd:
            pids.append(pid)
    return sorted(pids, key=int)


def _growth(samples: list[dict[str, Any]], who: str) -> float | None:
    """Relative RSS growth of `who` from the first sample at >= 100 attempts to the last sample."""
    series = [(s["attempts"], s[who]["rss_mb"]) for s in samples if who in s]
    steady = [rss for n, rss in series if n >= _STEADY_AFTER]
    return None if len(steady) < 2 else round(steady[-1] / steady[0] - 1, 4)


def main(config: BenchMemoryConfig) -> int:
    from ttviz.engine.runner import run_experiment
    from ttviz.errors import InvalidInputError
    from ttviz.tasks import load_tasks

    library = config.library if config.library is not None else assets.default_library()
    tasks = config.tasks if config.tasks is not None else assets.default_tasks_dir()

    if config.attempts < 50 or config.workers < 1 or config.every < 1:
        raise InvalidInputError("attempts, workers, every: expected attempts >= 50, workers >= 1, every >= 1")
    preset = bench_preset(
        config.attempts,
        workers=config.workers,
        n_eval_states=len(load_tasks(assets.task_file(tasks, "eval"))),
        n_train_states=len(load_tasks(assets.task_file(tasks, "train_00"))),
        max_steps=config.max_steps,
        rrd=config.rrd,
    )
    samples: list[dict[str, Any]] = []
    t0 = time.perf_counter()

    def sample(done: int) -> None:
        if done % config.every and done != preset.n_attempts():
            return
        point: dict[str, Any] = {"attempts": done, "elapsed_s": round(time.perf_counter() - t0, 1)}
        point["driver"] = _rss_mb(os.getpid())
        for i, pid in enumerate(_worker_pids()):
            try:
                point[f"worker{i}"] = {"pid": int(pid), **_rss_mb(pid)}
            except OSError:  # the worker exited between listing and reading
                pass
        samples.append(point)

    interrupted = False
    with tempfile.TemporaryDirectory(prefix="ttviz-bench-memory-") as tmp:
        out = Path(config.out) if config.out is not None else Path(tmp) / "run"
        try:
            run_experiment(
                preset,
                out=out,
                workers=config.workers,
                seed=config.seed,
                library_path=library,
                tasks_dir=tasks,
                cache_mb=config.cache_mb,
                on_record=sample,
            )
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM: report the curve so far (the run resumes with --out)
            interrupted = True
        elapsed = time.perf_counter() - t0
        results_mb = (out / "results.jsonl").stat().st_size / 2**20 if (out / "results.jsonl").exists() else 0.0
    done = samples[-1]["attempts"] if samples else 0
    workers = sorted({k for s in samples for k in s if k.startswith("worker")})
    report = {
        "bench": "memory",
        "attempts": done,
        "interrupted": interrupted,
        "workers": config.workers,
        "max_steps": config.max_steps,
        "cache_mb": config.cache_mb,
        "preset": {k: v for k, v in asdict(preset).items() if k != "description"},
        "elapsed_s": round(elapsed, 1),
        "attempts_per_hour": round(3600 * done / elapsed, 1),
        "results_jsonl_mb": round(results_mb, 2),
        # after the run: finishing (sorting results.jsonl, the summary, fig3.png) included in the peak
        "driver_after_finish": _rss_mb(os.getpid()),
        "growth_after_100": {who: _growth(samples, who) for who in ["driver", *workers]},
        "samples": samples,
    }
    print(json.dumps(report, sort_keys=True))
    return 0
