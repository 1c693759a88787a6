"""`ttviz demos generate|verify|counts` and `ttviz tasks generate`: configs (light: no mujoco import here) and
runners."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from ttviz.errors import InvalidInputError


@dataclass(frozen=True)
class DemosGenerateConfig:
    """Record demonstrations with the scripted overhand expert and save them as a library directory.

    The result depends only on --n and --seed (not on --workers): `ttviz demos generate --n 36 --seed 0 --out
    assets/demos/default` reproduces the shipped library bit for bit.
    """

    out: Path
    """library directory to write (replaced atomically if it exists)"""
    n: int = 36
    """number of demonstrations"""
    seed: int = 0
    """seed of the initial states (SeedSequence children 0, 1, 2, ... are tried in order)"""
    workers: int = 2
    """worker processes"""


@dataclass(frozen=True)
class DemosVerifyConfig:
    """Replay every demonstration of a library open-loop from its initial rope and check the knot."""

    path: Annotated[Path, tyro.conf.Positional]
    """library directory"""
    workers: int = 2
    """worker processes"""


@dataclass(frozen=True)
class DemosCountsConfig:
    """Add each original entry's cell counts (sensed points per voxel cell, which `Policy.cell_weights` "both"
    needs) to a generated library: its demonstrations' replay observations drawn again from their generators, each
    checked to give the stored cloud bit for bit."""

    path: Annotated[Path, tyro.conf.Positional]
    """library directory (written by `ttviz demos generate`)"""
    out: Path
    """library directory to write (replaced atomically if it exists; may be the input)"""


@dataclass(frozen=True)
class TasksGenerateConfig:
    """Draw settled initial rope states from a library's demonstrations (SPEC §6) and save them as a task set."""

    library: Path
    """library directory whose demonstrations' initial ropes are perturbed"""
    n: int
    """number of states"""
    seed: int
    """seed (task i uses child i of SeedSequence(seed))"""
    out: Path
    """task-set file to write (.npz)"""
    workers: int = 2
    """worker processes that settle ropes (the result does not depend on it)"""
    both_ways: bool = False
    """rotate by theta ~ U[-pi/4, pi/4] instead of the authors' one-way U[0, pi/4]"""


def _check_workers(workers: int) -> None:
    if workers < 1:
        raise InvalidInputError(f"--workers: expected >= 1, got {workers}")


def run_demos_generate(config: DemosGenerateConfig) -> int:
    from ttviz.expert import generate_library
    from ttviz.library import save_library

    _check_workers(config.workers)
    command = f"ttviz demos generate --n {config.n} --seed {config.seed} --out {config.out}"
    library, report = generate_library(
        config.n, config.seed, workers=config.workers, command=command, progress=sys.stderr.isatty()
    )
    save_library(library, config.out)
    tried = len(report.candidates)
    for c in report.candidates:
        if c.outcome != "accepted":
            print(f"candidate {c.index} ({c.kind}): {c.outcome}: {c.detail}")
    print(
        f"expert tied {report.expert_tied}/{tried} initial states ({100.0 * report.expert_tied / tried:.1f} %); "
        f"replay rejected {sum(c.outcome == 'replay_failed' for c in report.candidates)}; "
        f"wrote {config.n} demonstrations ({len(library.entries)} entries) to {config.out}"
    )
    return 0


def run_demos_verify(config: DemosVerifyConfig) -> int:
    from tqdm import tqdm

    from ttviz.expert import verify_library
    from ttviz.library import load_library

    _check_workers(config.workers)
    library = load_library(config.path)
    n = len(library.demos)
    if n == 0:
        raise InvalidInputError(f"path: {config.path} holds no demonstrations to verify")
    tied = identical = 0
    with tqdm(total=n, desc="verify", unit="demo", file=sys.stderr, disable=not sys.stderr.isatty()) as bar:
        for check in verify_library(library, workers=config.workers):
            tied += check.tied
            identical += check.identical
            dets = ",".join(map(str, check.replay.determinants))
            status = "tied" if check.tied else "NOT TIED"
            extra = f" ({check.replay.sim_error})" if check.replay.sim_error else ""
            tqdm.write(
                f"{check.demo_id}: {status}  determinant after each step: {dets}  "
                f"states identical to the stored ones: {'yes' if check.identical else 'no'}{extra}"
            )
            bar.update()
    print(f"total: {tied}/{n} demonstrations tied the knot open-loop; {identical}/{n} replayed bit for bit")
    return 0 if tied == n else 1


def run_demos_counts(config: DemosCountsConfig) -> int:
    from ttviz.expert import with_original_counts
    from ttviz.library import load_library, save_library

    library = load_library(config.path)
    counted = with_original_counts(library)
    save_library(counted, config.out)
    n = sum(e.cell_counts is not None for e in counted.originals())
    originals = len(counted.originals())
    print(f"{n}/{originals} original entries' clouds redrawn bit for bit with their counts; wrote {config.out}")
    return 0


def run_tasks_generate(config: TasksGenerateConfig) -> int:
    import numpy as np

    from ttviz.library import load_library
    from ttviz.tasks import PerturbationSettings, generate_tasks, save_tasks

    _check_workers(config.workers)
    library = load_library(config.library)
    settings = PerturbationSettings(rotation="both_ways" if config.both_ways else "one_way")
    command = (
        f"ttviz tasks generate --library {config.library} --n {config.n} --seed {config.seed} --out {config.out}"
        + (" --both-ways" if config.both_ways else "")
    )
    tasks = generate_tasks(
        library,
        config.n,
        np.random.default_rng(config.seed),
        settings=settings,
        workers=config.workers,
        command=command,
        progress=sys.stderr.isatty(),
    )
    save_tasks(tasks, config.out)
    print(
        f"wrote {len(tasks)} settled states to {config.out} "
        f"(perturbations drawn per state: mean {tasks.draws.mean():.2f}, max {tasks.draws.max()})"
    )
    return 0
