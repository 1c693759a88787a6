"""`ttviz run`: the paper's experiment (SPEC §6) with resume, parallel workers and all outputs.

The driver owns every file of the run directory (see `ttviz.engine.rundir`); workers only return records. Per
(variant, set) the driver mirrors the growing library from the records it receives, writes each successful
attempt's delta before its results line, freezes snapshots as their attempt counts are reached and, once a set's
last snapshot is frozen, queues the evaluation of all of them together (each state's attempts against the nested
snapshots share their steps: `ttviz.engine.attempt.StepMemo`). On start it reads what is already done and submits
only the rest, so re-running the same command after a kill resumes. A unit whose worker died is re-run from its
first unrecorded attempt, at most `unit_retries` times in a row without getting further; one that keeps failing is
skipped with one line, the rest of the run goes on, and the run ends with an `IncompleteRunError` naming what is
missing (a re-run resumes it). When everything is done it sorts results.jsonl by key (identical content for equal
seeds whatever --workers is; wall-clock timings live in each line's "timing" field) and writes summary.json and
fig3.png. A run directory that cannot be written (disk full, read-only) stops the run with one `OutputError` line;
what was written stays consistent, so a re-run resumes.

One module on purpose (≈ 480 lines): the driver's bookkeeping (units, lineages, snapshots, what resume skips) is
one state machine over one run directory; the command line around it is `ttviz.engine.command`, its units' records
`ttviz.engine.units`, the backends `ttviz.engine.backend.make_backend`, the directory's I/O `ttviz.engine.rundir`.
"""

from __future__ import annotations

import json
import re
import signal
import sys
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from ttviz.assets import task_file
from ttviz.engine.backend import Execute, make_backend
from ttviz.engine.context import training_library
from ttviz.engine.fig3 import plot_fig3
from ttviz.engine.library_growth import (
    count_choices,
    derived_entries,
    load_delta,
    save_delta,
    snapshot_after,
    update_stats,
)
from ttviz.engine.presets import BASELINE, VARIANTS, Preset
from ttviz.engine.records import RECORD_VERSION, AttemptRecord, eval_key, policy_fields_added, train_key
from ttviz.engine.rerun_log import AttemptRecorder, unit_recording_path
from ttviz.engine.rundir import (
    INPUTS,
    ResultsWriter,
    RunDir,
    check_or_write_config,
    file_digest,
    iter_results,
    rewrite_sorted,
    run_directory_errors,
    write_text_atomic,
)
from ttviz.engine.summary import summarise
from ttviz.engine.units import Lineage, Rate, Unit, unit_id
from ttviz.engine.work import EvalTask, RunSpec, TrainTask, execute_task
from ttviz.errors import FileFormatError, IncompleteRunError, InvalidInputError
from ttviz.library import Library, load_library, save_library
from ttviz.tasks import load_tasks


def _policy_fields_added(old: dict[str, Any]) -> None:
    """A run begun before a policy field existed ran with the field's old value (as its records read)."""
    for policy in (old.get("policies") or {}).values():
        if isinstance(policy, dict):
            policy.update(policy_fields_added(policy))


_DERIVED_ID = re.compile(r"^train/(?P<variant>[^/]+)/set(?P<set>\d+)/a(?P<index>\d+)/s\d+$")
# Where each part of config.json comes from on the command line (named when a resume finds a difference).
CONFIG_FLAGS = {
    "preset.name": "--preset",
    "preset.n_sets": "--sets",
    "preset.n_burn_in": "--burn-in",
    "preset.snapshots": "--snapshots",
    "preset.n_eval": "--eval-states",
    "preset.eval_first": "--eval-first",
    "preset.variants": "--variants",
    "preset.max_steps": "--max-steps",
    "seed": "--seed",
    "library_digest": "--library",
}


class _Driver:
    """Schedules the work and writes the run directory. Its memory does not grow with the attempts run: per
    attempt it keeps the key (resume and duplicates) and counters; per unit the lineage of the derived entries
    (ids), not their arrays; records, with their payloads, are dropped once their line and recording are written."""

    def __init__(
        self,
        preset: Preset,
        *,
        out: Path,
        seed: int,
        library_path: Path,
        tasks_dir: Path,
        backend: Any,
        progress: bool,
        cache_mb: int = 384,
        unit_retries: int = 2,
        on_record: Callable[[int], None] | None = None,
    ) -> None:
        self.preset, self.seed, self.backend, self.on_record = preset, seed, backend, on_record
        self.unit_retries = unit_retries
        self.run = RunDir(Path(out))
        self.library_path = Path(library_path)
        self.originals = load_library(self.library_path)
        if any(not e.is_original for e in self.originals.entries):
            raise InvalidInputError(f"library: {library_path} holds derived entries; expected original demonstrations")
        self.eval_file = task_file(Path(tasks_dir), "eval")
        self.train_files = [task_file(Path(tasks_dir), f"train_{s:02d}") for s in range(preset.n_sets)]
        n_eval = len(load_tasks(self.eval_file))
        if preset.eval_first + preset.n_eval > n_eval:
            raise InvalidInputError(
                f"--eval-first/--eval-states: preset {preset.name!r} evaluates states {preset.eval_first}.."
                f"{preset.eval_first + preset.n_eval - 1}, {self.eval_file} has {n_eval} (0..{n_eval - 1})"
            )
        for f in self.train_files:
            n = len(load_tasks(f))
            if preset.n_train > n:
                raise InvalidInputError(
                    f"--burn-in/--snapshots: preset {preset.name!r} needs {preset.n_train} training states "
                    f"({preset.n_burn_in} burn-in + {preset.n_boot}), {f} has {n}"
                )
        with run_directory_errors(self.run.root):
            check_or_write_config(self.run, self._config_json(), flags=CONFIG_FLAGS, upgrade=_policy_fields_added)
            inputs = {"library": str(self.library_path.resolve()), "tasks_dir": str(Path(tasks_dir).resolve())}
            write_text_atomic(self.run.root / INPUTS, json.dumps(inputs, indent=1) + "\n")
        self.spec = RunSpec(
            seed,
            preset.max_steps,
            preset.record_fps if preset.rrd != "none" else None,
            preset.top_k_logged,
            preset.n_burn_in,
            cache_mb,
            backend.registration_threads,
        )
        self.eval_spec = replace(self.spec, record_fps=self.spec.record_fps if preset.rrd == "all" else None)
        self.done: set[str] = set()
        self.unit_done: Counter[str] = Counter()  # attempts done per unit id (`unit_id`)
        self.units: dict[tuple[str, int], Unit] = {}
        self.rates: dict[str, Rate] = {}
        # Submitted units by task id, with what a re-run needs: a training unit's state, an evaluation chunk's task.
        self.outstanding: dict[str, Unit | EvalTask] = {}
        self.reruns: Counter[str] = Counter()  # re-runs per task id since the unit last recorded a new attempt
        self.left: dict[str, int] = {}  # task id -> its attempts not recorded when it was last submitted
        self.skipped: dict[str, str] = {}  # task id -> why it was given up
        self.writer: ResultsWriter | None = None
        self.recorder: Any = None
        self.bar: Any = None
        self.progress = progress
        self.rate_train, self.rate_eval = Rate(), Rate()

    def _config_json(self) -> dict[str, Any]:
        preset = {k: v for k, v in asdict(self.preset).items() if k != "description"}
        return {
            "preset": preset,
            "seed": self.seed,
            "record_version": RECORD_VERSION,
            # The policies themselves: a run started under other defaults (one voxel grid, say) is not resumed.
            "policies": {
                name: asdict(policy)
                for name, policy in [("baseline", BASELINE), *((v, VARIANTS[v]) for v in self.preset.variants)]
            },
            "library_digest": file_digest(self.library_path),
            "tasks": {p.name: file_digest(p) for p in [self.eval_file, *self.train_files]},
        }

    # ------------------------------------------------------------------------------------------ scheduling
    def _restore(self) -> None:
        """One streaming pass over results.jsonl: done keys, counters, and each unit's prefix, stats, successes."""
        self.units = {
            (v, s): Unit(v, s, Lineage(self.originals)) for v in self.preset.variants for s in range(self.preset.n_sets)
        }
        trained: dict[tuple[str, int], set[int]] = {key: set() for key in self.units}
        for obj in iter_results(self.run):
            self.done.add(obj["key"])
            self.unit_done[unit_id(obj["key"])] += 1
            self._rate(obj["key"]).add(bool(obj["success"]))
            (self.rate_train if obj["phase"] == "train" else self.rate_eval).add(bool(obj["success"]))
            unit = self.units.get((obj["variant"], obj["set"])) if obj["phase"] == "train" else None
            if unit is None:
                continue
            trained[(unit.variant, unit.set_index)].add(obj["index"])
            if obj["success"]:
                unit.successes.append(obj["index"])
            count_choices(unit.stats, (st["chosen"] for st in obj["steps"]), obj["success"])
        for key, unit in self.units.items():
            unit.done = len(trained[key])
            if trained[key] != set(range(unit.done)):
                raise FileFormatError(
                    f"{self.run.results}: training records of {unit.variant} set {unit.set_index} are not a "
                    "contiguous prefix"
                )
            unit.successes.sort()
            for i in unit.successes:
                self._delta_path(unit, i)  # a results line always has its delta
            for snap in self.preset.snapshots:
                if self.preset.n_burn_in + snap <= unit.done:
                    self._write_snapshot(unit, snap)

    def _delta_path(self, unit: Unit, index: int) -> Path:
        path = self.run.delta(unit.variant, unit.set_index, index)
        if not path.exists():
            key = train_key(unit.variant, unit.set_index, index)
            raise FileFormatError(f"{path}: missing; results.jsonl says attempt {key!r} succeeded")
        return path

    def _library(self, unit: Unit, before: int) -> Library:
        """The unit's library at the start of training attempt `before`, read from its delta files."""
        return training_library(self.originals, unit.successes, before, partial(self._delta_path, unit))

    def _rate(self, key: str) -> Rate:
        return self.rates.setdefault(unit_id(key), Rate())

    def _write_snapshot(self, unit: Unit, snap: int) -> None:
        path = self.run.snapshot(unit.variant, unit.set_index, snap)
        if not path.exists():
            library = self._library(unit, self.preset.n_burn_in + snap)
            meta = {
                **library.meta,
                "snapshot": {"variant": unit.variant, "set": unit.set_index, "after": snap, "seed": self.seed},
            }
            save_library(Library(library.entries, library.demos, meta), path)

    def _submit_eval(self, variant: str, set_index: int | None, libraries: list[tuple[int | None, Path]]) -> None:
        """Queue the unrecorded evaluation attempts against a unit's nested libraries, eval_chunk states a task:
        each state's attempts run in one worker, library after library, sharing their steps."""
        pending = [
            (snap, i)
            for snap, _ in libraries
            for i in self.preset.eval_indices
            if eval_key(variant, set_index, snap, i) not in self.done
        ]
        states = sorted({i for _, i in pending})
        paths = tuple((snap, str(path)) for snap, path in libraries)
        for c in range(0, len(states), self.preset.eval_chunk):
            chunk = set(states[c : c + self.preset.eval_chunk])
            attempts = tuple(a for a in pending if a[1] in chunk)
            used = {snap for snap, _ in attempts}
            task_id = f"{eval_key(variant, set_index, *attempts[0])}+{len(attempts)}"
            task = EvalTask(
                task_id,
                variant,
                set_index,
                tuple(p for p in paths if p[0] in used),
                attempts,
                str(self.eval_file),
                self.eval_spec,
            )
            self._submit(task, task)

    def _submit_snapshots(self, unit: Unit) -> None:
        """Queue the evaluation of a training set's snapshots once the last of them is frozen."""
        paths = [(snap, self.run.snapshot(unit.variant, unit.set_index, snap)) for snap in self.preset.snapshots]
        if all(path.exists() for _, path in paths):
            self._submit_eval(unit.variant, unit.set_index, paths)

    def _train_task(self, unit: Unit) -> TrainTask:
        """The unit's remaining attempts. A resumed or re-run unit's library is rebuilt from its deltas; a fresh one
        shares the originals."""
        library = self._library(unit, unit.done) if unit.successes else self.originals
        unit.lineage.add(library.entries[len(self.originals) :])
        return TrainTask(
            f"train/{unit.variant}/set{unit.set_index:02d}",
            unit.variant,
            unit.set_index,
            unit.done,
            self.preset.n_train,
            library,
            unit.stats,
            str(self.train_files[unit.set_index]),
            self.spec,
        )

    def _submit(self, task: TrainTask | EvalTask, unit: Unit | EvalTask) -> None:
        self.outstanding[task.task_id] = unit
        self.left[task.task_id] = self._unrecorded(task.task_id)
        self.backend.submit(task)

    def _submit_all(self) -> None:
        for unit in self.units.values():
            if unit.done < self.preset.n_train:
                self._submit(self._train_task(unit), unit)
        for variant in ("baseline", *self.preset.own_baselines):
            self._submit_eval(variant, None, [(None, self.library_path)])
        for unit in self.units.values():
            self._submit_snapshots(unit)

    # ---------------------------------------------------------------------------------------------- results
    def _entry_cloud(self, entry_id: str) -> np.ndarray | None:
        """An entry's cloud for a recording: originals from memory, derived entries from their delta file."""
        try:
            return self.originals.get(entry_id).cloud
        except InvalidInputError:
            pass
        m = _DERIVED_ID.match(entry_id)
        path = m and self.run.delta(m["variant"], int(m["set"]), int(m["index"]))
        if not path or not path.exists():
            return None
        return next((e.cloud for e in load_delta(path) if e.id == entry_id), None)

    def _accept(self, record: AttemptRecord) -> None:
        if record.key in self.done:  # a retried task re-sent a finished attempt
            return
        assert self.writer is not None
        line = json.dumps(record.to_json(), sort_keys=True, allow_nan=False, separators=(",", ":"))
        snap = None
        if record.phase == "train":
            unit = self.units[(record.variant, record.set_index)]
            if record.index != unit.done:
                raise RuntimeError(f"training record {record.key} out of order (expected attempt {unit.done})")
            new = derived_entries(unit.lineage, record)  # type: ignore[arg-type]  # reads parents' id/step/root
            if new:
                save_delta(new, self.run.delta(unit.variant, unit.set_index, record.index))
                unit.successes.append(record.index)
            self.writer.append(line)
            unit.lineage.add(new)
            update_stats(unit.stats, record)
            unit.done += 1
            snap = snapshot_after(self.preset.n_burn_in, self.preset.snapshots, record.index)
            if snap is not None:
                self._write_snapshot(unit, snap)
        else:
            self.writer.append(line)
        self.done.add(record.key)
        running = self._rate(record.key).add(record.success)
        (self.rate_train if record.phase == "train" else self.rate_eval).add(record.success)
        unit_key = unit_id(record.key)
        self.unit_done[unit_key] += 1
        if self.preset.rrd == "all" or (self.preset.rrd == "train" and record.phase == "train"):
            path = self.run.rrd(record.key)
            self.recorder.write(
                path,
                f"{self.run.root.name}/seed{self.seed}/{unit_key}",
                record,
                entry_cloud=self._entry_cloud,
                running_success_rate=running,
            )
            if self.unit_done[unit_key] == (self.preset.n_train if record.phase == "train" else self.preset.n_eval):
                self.recorder.finish_unit(unit_recording_path(path))
        if snap is not None and snap == max(self.preset.snapshots):
            self._submit_snapshots(unit)
        self.bar.update(1)
        self.bar.set_postfix(train=f"{self._pct(self.rate_train)}", eval=f"{self._pct(self.rate_eval)}", refresh=False)
        if self.on_record is not None:
            self.on_record(len(self.done))

    def _unrecorded(self, task_id: str) -> int:
        """Attempts of an outstanding unit not recorded yet."""
        unit = self.outstanding[task_id]
        if isinstance(unit, Unit):
            return self.preset.n_train - unit.done
        return sum(key not in self.done for key in unit.keys())

    def _lost(self, task_id: str, cause: str) -> None:
        """A unit stopped early: run it again from its first unrecorded attempt, or give it up. Its re-runs are
        counted from the last time it got further, so a long unit is not given up over faults far apart."""
        left = self._unrecorded(task_id)
        if left == 0:  # its worker died after the last record
            del self.outstanding[task_id]
            return
        if left < self.left[task_id]:
            self.reruns[task_id] = 0
        if self.reruns[task_id] >= self.unit_retries:
            self._skip(task_id, f"{cause} (after {self.reruns[task_id]} re-runs)")
            return
        self.reruns[task_id] += 1
        unit = self.outstanding[task_id]
        if isinstance(unit, Unit):
            self._submit(self._train_task(unit), unit)
        else:
            left = tuple(a for a, key in zip(unit.attempts, unit.keys(), strict=True) if key not in self.done)
            self._submit(replace(unit, attempts=left), unit)

    def _skip(self, task_id: str, cause: str) -> None:
        n = self._unrecorded(task_id)
        self.bar.write(f"ttviz: skipped work unit {task_id} ({n} attempts not run): {cause}", file=sys.stderr)
        self.skipped[task_id] = cause
        del self.outstanding[task_id]

    @staticmethod
    def _pct(rate: Rate) -> str:
        return f"{rate.successes}/{rate.n}" if rate.n else "-"

    def execute(self) -> None:
        self._restore()
        self._submit_all()
        self.recorder = AttemptRecorder()
        self.bar = tqdm(
            total=self.preset.n_attempts() - len(self.done),
            unit="attempt",
            disable=not self.progress,
            dynamic_ncols=True,
            file=sys.stderr,
            desc=f"ttviz run {self.preset.name}",
        )
        self.writer = ResultsWriter(self.run)
        try:
            while self.outstanding:
                msg = self.backend.next_message(timeout=1.0)
                if msg is None:
                    continue
                kind, task_id, body = msg
                if kind == "record":
                    self._accept(body)
                elif kind == "done":
                    del self.outstanding[task_id]
                elif kind == "lost":
                    self._lost(task_id, body)
                else:
                    self._skip(task_id, body)
        finally:
            self.writer.close()
            self.recorder.close()  # the unit recordings' footers
            self.bar.close()

    def finish(self) -> dict[str, Any]:
        rewrite_sorted(self.run)
        summary = summarise(list(iter_results(self.run)), self.preset, seed=self.seed)
        if self.skipped:
            summary["skipped_units"] = self.skipped
        write_text_atomic(self.run.root / "summary.json", json.dumps(summary, indent=1, sort_keys=True) + "\n")
        plot_fig3(summary, self.run.root / "fig3.png")
        return summary


def run_experiment(
    preset: Preset,
    *,
    out: Path,
    workers: int = 2,
    seed: int = 0,
    library_path: Path,
    tasks_dir: Path,
    backend: str = "local",
    address: str | None = None,
    progress: bool = True,
    cache_mb: int = 384,
    unit_retries: int = 2,
    on_record: Callable[[int], None] | None = None,
    execute: Execute = execute_task,
) -> dict[str, Any]:
    """Run (or resume) `preset` into `out`; returns the summary. on_record(attempts done) after each new record.

    unit_retries: re-runs of a unit whose worker died or crashed (local: from its first unrecorded attempt; Ray: its
    own task retries) before it is skipped; if any was skipped, the summary is written and `IncompleteRunError`
    raised. execute: runs one unit in a worker (default `execute_task`; tests and `ttviz bench faults` wrap it).
    """
    if workers < 1:
        raise InvalidInputError(f"workers: expected >= 1, got {workers}")
    if cache_mb < 1:
        raise InvalidInputError(f"cache_mb: expected >= 1, got {cache_mb}")
    if unit_retries < 0:
        raise InvalidInputError(f"unit_retries: expected >= 0, got {unit_retries}")
    back = make_backend(backend, workers, address, unit_retries, execute)
    previous = signal.getsignal(signal.SIGTERM)
    # SIGTERM unwinds like Ctrl-C so the pool's workers are stopped; what was written stays consistent anyway.
    signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        driver = _Driver(
            preset,
            out=out,
            seed=seed,
            library_path=library_path,
            tasks_dir=tasks_dir,
            backend=back,
            progress=progress,
            cache_mb=cache_mb,
            unit_retries=unit_retries,
            on_record=on_record,
        )
        with run_directory_errors(driver.run.root):
            driver.execute()
    finally:
        back.close()
        signal.signal(signal.SIGTERM, previous)
    with run_directory_errors(driver.run.root):
        summary = driver.finish()
    if driver.skipped:
        units = "; ".join(f"{task_id}: {cause}" for task_id, cause in driver.skipped.items())
        raise IncompleteRunError(
            f"{summary['n_missing']} of {preset.n_attempts()} attempts not run, {len(driver.skipped)} work unit(s) "
            f"skipped ({units}); re-run the same command to resume them"
        )
    return summary


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt
