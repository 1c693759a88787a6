"""`ttviz run` configuration (frozen; light imports so `ttviz --help` stays fast)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from ttviz.engine.presets import PresetName, VariantName

Backend = Literal["local", "ray"]


@dataclass(frozen=True)
class RunConfig:
    """Run the paper's experiment (SPEC §6): bootstrap libraries, evaluate baseline and snapshots, write results.

    Re-running the same command on the same --out resumes and skips finished work; the results do not depend on
    --workers.
    """

    preset: PresetName = "smoke"
    """smoke (< 1 min, CI), quick (scaled-down protocol), local (Fig. 3 on one 2-core machine), paper (SPEC §6)."""
    workers: int = 2
    """Worker processes (each builds its own rope world)."""
    out: Path | None = None
    """Run directory; default recordings/<preset>."""
    seed: int = 0
    """Run seed: every attempt's generator derives from (seed, phase, set, attempt)."""
    sets: int | None = None
    """Override the preset's number of training sets (train_00, train_01, ... of --tasks)."""
    burn_in: int | None = None
    """Override the preset's burn-in attempts per set."""
    snapshots: tuple[int, ...] | None = None
    """Override the preset's snapshots: increasing post-burn-in attempt counts; the last is the bootstrapping length."""
    eval_states: int | None = None
    """Override how many evaluation states are used (baseline and every snapshot)."""
    eval_first: int | None = None
    """Override the first evaluation state used: states eval_first .. eval_first + eval_states - 1."""
    variants: tuple[VariantName, ...] | None = None
    """Override the preset's variants."""
    max_steps: int | None = None
    """Override the preset's step limit per attempt."""
    library: Path | None = None
    """Original demonstration library (default: the shipped demos/default)."""
    tasks: Path | None = None
    """Directory holding the eval and train_XX task sets (default: the shipped tasks/)."""
    backend: Backend = "local"
    """local: a process pool on this machine; ray: Ray tasks (needs the ttviz[ray] extra)."""
    address: str | None = None
    """Ray cluster address (backend ray); default: start a local Ray instance."""
    cache_mb: int = 384
    """Cache budget per worker in MiB (registration operators, snapshot libraries); lower saves memory, not results."""
    unit_retries: int = 2
    """Re-runs of a unit whose worker died or crashed, counted since it last got further; then skipped (exit 2)."""
    progress: bool = True
    """Show tqdm progress bars on stderr."""


@dataclass(frozen=True)
class ReportConfig:
    """A run's reading as Markdown: each bootstrapped library paired with the baseline on the same evaluation
    states (McNemar's test), how steps on derived entries end, the entries each training set added. Reads the run
    without changing it, so a run in progress can be read."""

    run: Path
    """run directory of `ttviz run`"""
    out: Path | None = None
    """also write the Markdown to this file (default: print only)"""


@dataclass(frozen=True)
class ExplainConfig:
    """The story of one attempt of a run, step by step: the rope's stage before and after, the chosen entry (stage,
    original or derived, lineage) and the runners-up with their costs and margins, the registration's cost and
    bending, grasp / slip / fault events with their times, the knot verdict. Each step is recomputed from the
    record's inputs (the attempt replayed, its transfer run again) and checked against the executed trajectory."""

    run: Path
    """run directory of `ttviz run`"""
    key: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="KEY")]
    """attempt key, e.g. eval/baseline/e0000 (as in results.jsonl)"""
    json: bool = False
    """print one JSON object instead of text (each step says whether it matches the record: "matches_record")"""
    library: Path | None = None
    """the run's base library (default: the one its inputs.json names)"""
    tasks: Path | None = None
    """the run's task-set directory (default: the one its inputs.json names)"""
