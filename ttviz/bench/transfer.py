"""`ttviz bench transfer`: baseline attempts on a range of evaluation states, outcomes by cause.

Runs the originals-only nearest-neighbour baseline on evaluation states start .. start + n - 1 exactly as `ttviz
run` evaluates it (same seeds, so the same records), in a local pool; `--registration rope` runs the same policy
with the rope-aware execution registration, `--registration known` with the true correspondences read off the
simulated rope (on the same states and noise, so the runs pair state by state). Prints
one JSON object: outcomes by cause (knot, no_knot, sim_fault by kind, invalid_transfer), misgrasp and slip counts,
the success rate with its 95 % Wilson interval, the fault and invalid-transfer rates, and attempts per hour.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

from ttviz import assets
from ttviz.engine.presets import BASELINE, VARIANTS, cell_weights_for
from ttviz.engine.registrations import RegistrationMethod


@dataclass(frozen=True)
class BenchTransferConfig:
    """Which evaluation states `ttviz bench transfer` attempts, and how."""

    start: int = 0
    """First evaluation state."""
    n: int = 100
    """Number of evaluation states."""
    workers: int = 2
    """Worker processes."""
    max_steps: int = 5
    """Step limit per attempt (the paper's)."""
    registration: RegistrationMethod = "tps_rpm"
    """Execution registration of the transfer: the paper's TPS-RPM (the baseline), the rope-aware one, or the true
    correspondences from the simulated rope (an oracle: what perfect correspondences would give)."""
    seed: int = 0
    """Run seed (the observation noise of `ttviz run --seed`)."""
    library: Path | None = None
    """Library directory (default: the shipped demos/default)."""
    tasks: Path | None = None
    """Task-set directory (default: the shipped tasks/)."""


def registration_variant(registration: RegistrationMethod) -> str:
    """The variant that evaluates as the baseline does but with `registration` ("baseline" for the baseline's own)."""
    if registration == BASELINE.registration:
        return "baseline"
    weights = cell_weights_for(registration, BASELINE.grids)
    wanted = replace(BASELINE, originals_only=False, registration=registration, cell_weights=weights)
    return next(name for name, policy in VARIANTS.items() if policy == wanted)


def evaluation_inputs(library: Path | None, tasks: Path | None, start: int, n: int) -> tuple[Path, Path]:
    """(library directory, evaluation task file): the shipped ones where None, the file checked to hold states
    start .. start + n - 1."""
    from ttviz.errors import InvalidInputError
    from ttviz.tasks import load_tasks

    library = library if library is not None else assets.default_library()
    eval_file = assets.task_file(tasks if tasks is not None else assets.default_tasks_dir(), "eval")
    available = len(load_tasks(eval_file))
    if start + n > available:
        raise InvalidInputError(f"n: states {start} .. {start + n - 1} requested, {eval_file} has {available}")
    return Path(library), Path(eval_file)


def main(config: BenchTransferConfig) -> int:
    from tqdm import tqdm

    from ttviz.bench.rollout import baseline_records, phase_breakdown
    from ttviz.engine.summary import outcome_stats
    from ttviz.errors import InvalidInputError
    from ttviz.library import load_library

    if config.start < 0 or config.n < 1 or config.workers < 1 or config.max_steps < 1:
        raise InvalidInputError("start, n, workers, max_steps: expected start >= 0 and n, workers, max_steps >= 1")
    library, eval_file = evaluation_inputs(config.library, config.tasks, config.start, config.n)
    library_size = len(load_library(library))
    indices = list(range(config.start, config.start + config.n))
    records = []
    t0 = time.perf_counter()
    variant = registration_variant(config.registration)
    with tqdm(total=config.n, desc=f"{variant} attempts", unit="attempt") as bar:
        for record in baseline_records(
            Path(library), eval_file, indices, workers=config.workers, seed=config.seed,
            max_steps=config.max_steps, chunk=5, variant=variant,
        ):  # fmt: skip
            records.append(record)
            bar.update()
    elapsed = time.perf_counter() - t0
    stats = outcome_stats([r.to_json() for r in records])
    out = {
        "bench": "transfer",
        "start": config.start,
        "n": config.n,
        "workers": config.workers,
        "max_steps": config.max_steps,
        "registration": config.registration,
        "seed": config.seed,
        "library_size": library_size,
        "cpu_count": os.cpu_count(),
        **stats,
        "sim_fault_rate": stats["outcomes"]["sim_fault"] / config.n,
        "invalid_transfer_rate": stats["outcomes"]["invalid_transfer"] / config.n,
        "attempts_per_hour": 3600.0 * config.n / elapsed,
        "elapsed_s": elapsed,
        "phases": phase_breakdown(records),
    }
    print(json.dumps(out, sort_keys=True))
    return 0
