"""`ttviz run`: the paper's experiment (SPEC §6) with resume, parallel workers and all outputs.

The driver owns every file of the run directory (see `ttviz.engine.rundir`); workers only return records. Per
(variant, set) the driver mirrors the growing library from the records it receives, writes each successful
attempt's delta before its results line, freezes snapshots as their attempt counts are reached and then queues
their evaluation. On start it reads what is already done and submits only the rest, so re-running the same
command after a kill resumes. When everything is done it sorts results.jsonl by key (identical content for equal
seeds whatever --workers is; wall-clock timings live in each line's "timing" field) and writes summary.json and
fig3.png.
"""

from __future__ import annotations

import json
import signal
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from ttviz import assets
from ttviz.assets import task_file
from ttviz.engine.config import RunConfig
from ttviz.engine.context import training_states
from ttviz.engine.library_growth import (
    derived_entries,
    save_delta,
    snapshot_after,
    update_stats,
)
from ttviz.engine.presets import PRESETS, VARIANTS, Preset
from ttviz.engine.records import RECORD_VERSION, AttemptRecord, eval_key, train_key
from ttviz.engine.rundir import (
    INPUTS,
    ResultsWriter,
    RunDir,
    check_or_write_config,
    file_digest,
    read_results,
    rewrite_sorted,
    slim,
    write_text_atomic,
)
from ttviz.engine.work import EvalTask, RunSpec, TrainTask
from ttviz.errors import FileFormatError, InvalidInputError
from ttviz.library import Library, load_library, save_library
from ttviz.tasks import load_tasks


@dataclass
class _Unit:
    """Driver-side mirror of one (variant, set) training run."""

    variant: str
    set_index: int
    library: Library
    stats: dict[str, list[int]] = field(default_factory=dict)
    done: int = 0


@dataclass
class _Rate:
    n: int = 0
    successes: int = 0

    def add(self, success: bool) -> float:
        self.n += 1
        self.successes += int(success)
        return self.successes / self.n


def _unit_id(record_key: str) -> str:
    """Recording/unit id of an attempt key: everything but the last path element."""
    return record_key.rsplit("/", 1)[0]


class _Driver:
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
    ) -> None:
        self.preset, self.seed, self.backend = preset, seed, backend
        self.run = RunDir(Path(out))
        self.library_path = Path(library_path)
        self.originals = load_library(self.library_path)
        if any(not e.is_original for e in self.originals.entries):
            raise InvalidInputError(f"library: {library_path} holds derived entries; expected original demonstrations")
        self.eval_file = task_file(Path(tasks_dir), "eval")
        self.train_files = [task_file(Path(tasks_dir), f"train_{s:02d}") for s in range(preset.n_sets)]
        n_eval = len(load_tasks(self.eval_file))
        if preset.n_eval > n_eval:
            raise InvalidInputError(
                f"preset {preset.name!r}: needs {preset.n_eval} eval states, {self.eval_file} has {n_eval}"
            )
        for f in self.train_files:
            n = len(load_tasks(f))
            if preset.n_train > n:
                raise InvalidInputError(f"preset {preset.name!r}: needs {preset.n_train} training states, {f} has {n}")
        check_or_write_config(self.run, self._config_json())
        inputs = {"library": str(self.library_path.resolve()), "tasks_dir": str(Path(tasks_dir).resolve())}
        write_text_atomic(self.run.root / INPUTS, json.dumps(inputs, indent=1) + "\n")
        self.results = read_results(self.run)
        self.spec = RunSpec(
            seed,
            preset.max_steps,
            preset.record_fps if preset.rrd != "none" else None,
            preset.top_k_logged,
            preset.n_burn_in,
        )
        self.eval_spec = replace(self.spec, record_fps=self.spec.record_fps if preset.rrd == "all" else None)
        self.units: dict[tuple[str, int], _Unit] = {}
        self.rates: dict[str, _Rate] = {}
        self.outstanding: set[str] = set()
        self.writer: ResultsWriter | None = None
        remaining = preset.n_attempts() - len(self.results)
        self.bar = tqdm(
            total=remaining,
            unit="attempt",
            disable=not progress,
            dynamic_ncols=True,
            file=sys.stderr,
            desc=f"ttviz run {preset.name}",
        )
        self.rate_train, self.rate_eval = _Rate(), _Rate()

    def _config_json(self) -> dict[str, Any]:
        preset = {k: v for k, v in asdict(self.preset).items() if k != "description"}
        return {
            "preset": preset,
            "seed": self.seed,
            "record_version": RECORD_VERSION,
            "library_digest": file_digest(self.library_path),
            "tasks": {p.name: file_digest(p) for p in [self.eval_file, *self.train_files]},
        }

    # ------------------------------------------------------------------------------------------ scheduling
    def _restore_units(self) -> None:
        for variant in self.preset.variants:
            for s in range(self.preset.n_sets):
                unit = _Unit(variant, s, self.originals)
                earlier = []
                while len(earlier) < self.preset.n_train and train_key(variant, s, len(earlier)) in self.results:
                    obj = self.results[train_key(variant, s, len(earlier))]
                    earlier.append((bool(obj["success"]), [st["chosen"] for st in obj["steps"]]))
                for unit.library, unit.stats in training_states(
                    self.originals, earlier, partial(self.run.delta, variant, s)
                ):
                    unit.done += 1
                    self._ensure_snapshot(unit)
                later = [k for k in self.results if k.startswith(f"train/{variant}/set{s:02d}/")]
                if len(later) != unit.done:
                    raise FileFormatError(
                        f"{self.run.results}: training records of {variant} set {s} are not a contiguous prefix"
                    )
                self.units[(variant, s)] = unit
        for key, obj in self.results.items():
            self._rate(key).add(bool(obj["success"]))
            (self.rate_train if obj["phase"] == "train" else self.rate_eval).add(bool(obj["success"]))

    def _rate(self, key: str) -> _Rate:
        return self.rates.setdefault(_unit_id(key), _Rate())

    def _ensure_snapshot(self, unit: _Unit) -> int | None:
        snap = snapshot_after(self.preset.n_burn_in, self.preset.snapshots, unit.done - 1)
        if snap is None:
            return None
        path = self.run.snapshot(unit.variant, unit.set_index, snap)
        if not path.exists():
            meta = {
                **unit.library.meta,
                "snapshot": {"variant": unit.variant, "set": unit.set_index, "after": snap, "seed": self.seed},
            }
            save_library(Library(unit.library.entries, unit.library.demos, meta), path)
        return snap

    def _submit_eval(self, variant: str, set_index: int | None, snapshot: int | None, library_path: Path) -> None:
        missing = [
            i for i in range(self.preset.n_eval) if eval_key(variant, set_index, snapshot, i) not in self.results
        ]
        for c in range(0, len(missing), self.preset.eval_chunk):
            chunk = tuple(missing[c : c + self.preset.eval_chunk])
            task_id = f"{eval_key(variant, set_index, snapshot, chunk[0])}+{len(chunk)}"
            self.outstanding.add(task_id)
            self.backend.submit(
                EvalTask(
                    task_id, variant, set_index, snapshot, chunk, str(library_path), str(self.eval_file), self.eval_spec
                )
            )

    def _submit_all(self) -> None:
        for (variant, s), unit in self.units.items():
            if unit.done < self.preset.n_train:
                task_id = f"train/{variant}/set{s:02d}"
                self.outstanding.add(task_id)
                self.backend.submit(
                    TrainTask(
                        task_id,
                        variant,
                        s,
                        unit.done,
                        self.preset.n_train,
                        unit.library,
                        unit.stats,
                        str(self.train_files[s]),
                        self.spec,
                    )
                )
        self._submit_eval("baseline", None, None, self.library_path)
        for (variant, s), _unit in self.units.items():
            for snap in self.preset.snapshots:
                path = self.run.snapshot(variant, s, snap)
                if path.exists():
                    self._submit_eval(variant, s, snap, path)

    # ---------------------------------------------------------------------------------------------- results
    def _entry_cloud(self, record: AttemptRecord) -> Callable[[str], np.ndarray | None]:
        library = self.originals if record.set_index is None else self.units[(record.variant, record.set_index)].library

        def lookup(entry_id: str) -> np.ndarray | None:
            try:
                return library.get(entry_id).cloud
            except InvalidInputError:
                return None

        return lookup

    def _accept(self, record: AttemptRecord) -> None:
        if record.key in self.results:  # a retried task re-sent a finished attempt
            return
        assert self.writer is not None
        obj = record.to_json()
        line = json.dumps(obj, sort_keys=True, allow_nan=False, separators=(",", ":"))
        snap = None
        if record.phase == "train":
            unit = self.units[(record.variant, record.set_index)]
            if record.index != unit.done:
                raise RuntimeError(f"training record {record.key} out of order (expected attempt {unit.done})")
            new = derived_entries(unit.library, record)
            if new:
                save_delta(new, self.run.delta(unit.variant, unit.set_index, record.index))
            lookup = self._entry_cloud(record)  # before the library grows: the chosen entries exist already
            self.writer.append(line)
            unit.library = unit.library.with_entries(new)
            update_stats(unit.stats, record)
            unit.done += 1
            snap = self._ensure_snapshot(unit)
        else:
            lookup = self._entry_cloud(record)
            self.writer.append(line)
        self.results[record.key] = slim(obj)
        running = self._rate(record.key).add(record.success)
        (self.rate_train if record.phase == "train" else self.rate_eval).add(record.success)
        if self.preset.rrd == "all" or (self.preset.rrd == "train" and record.phase == "train"):
            from ttviz.rerun_log import write_attempt_rrd

            write_attempt_rrd(
                self.run.rrd(record.key),
                f"{self.run.root.name}/seed{self.seed}/{_unit_id(record.key)}",
                record,
                entry_cloud=lookup,
                running_success_rate=running,
            )
        if snap is not None:
            self._submit_eval(
                record.variant, record.set_index, snap, self.run.snapshot(record.variant, record.set_index, snap)
            )
        self.bar.update(1)
        self.bar.set_postfix(train=f"{self._pct(self.rate_train)}", eval=f"{self._pct(self.rate_eval)}", refresh=False)

    @staticmethod
    def _pct(rate: _Rate) -> str:
        return f"{rate.successes}/{rate.n}" if rate.n else "-"

    def execute(self) -> None:
        self._restore_units()
        self._submit_all()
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
                    self.outstanding.discard(task_id)
                else:
                    raise RuntimeError(f"work unit {task_id} failed in a worker:\n{body}")
        finally:
            self.writer.close()
            self.bar.close()

    def finish(self) -> dict[str, Any]:
        from ttviz.engine.fig3 import plot_fig3
        from ttviz.engine.summary import summarise

        rewrite_sorted(self.run)
        summary = summarise(list(self.results.values()), self.preset, seed=self.seed)
        write_text_atomic(self.run.root / "summary.json", json.dumps(summary, indent=1, sort_keys=True) + "\n")
        plot_fig3(summary, self.run.root / "fig3.png")
        return summary


def _make_backend(kind: str, workers: int, address: str | None) -> Any:
    if kind == "local":
        from ttviz.engine.backend import LocalBackend

        return LocalBackend(workers)
    if kind == "ray":
        from ttviz.engine.ray_backend import RayBackend

        return RayBackend(workers=workers, address=address)
    raise InvalidInputError(f"backend: expected 'local' or 'ray', got {kind!r}")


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
) -> dict[str, Any]:
    """Run (or resume) `preset` into `out`; returns the summary."""
    if workers < 1:
        raise InvalidInputError(f"workers: expected >= 1, got {workers}")
    back = _make_backend(backend, workers, address)
    previous = signal.getsignal(signal.SIGTERM)
    # SIGTERM unwinds like Ctrl-C so the pool's workers are stopped; what was written stays consistent anyway.
    signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        driver = _Driver(
            preset, out=out, seed=seed, library_path=library_path, tasks_dir=tasks_dir, backend=back, progress=progress
        )
        driver.execute()
    finally:
        back.close()
        signal.signal(signal.SIGTERM, previous)
    return driver.finish()


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def resolve_preset(config: RunConfig) -> Preset:
    preset = PRESETS[config.preset]
    if config.variants is not None:
        unknown = [v for v in config.variants if v not in VARIANTS]
        if unknown:
            raise InvalidInputError(f"variants: unknown {unknown}; expected some of {', '.join(VARIANTS)}")
        preset = replace(preset, variants=tuple(config.variants))
    return preset


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def main(config: RunConfig) -> int:
    preset = resolve_preset(config)
    out = config.out if config.out is not None else Path("recordings") / preset.name
    summary = run_experiment(
        preset,
        out=out,
        workers=config.workers,
        seed=config.seed,
        library_path=config.library if config.library is not None else assets.default_library(),
        tasks_dir=config.tasks if config.tasks is not None else assets.default_tasks_dir(),
        backend=config.backend,
        address=config.address,
        progress=config.progress,
    )
    base = summary["baseline"]
    print(f"baseline: {_pct(base['rate'])} [{_pct(base['ci95'][0])}, {_pct(base['ci95'][1])}] (n={base['n']})")
    for variant, v in summary["variants"].items():
        for snap in preset.snapshots:
            s = v["snapshots"][str(snap)]
            print(
                f"{variant} after {snap}: mean {_pct(s['mean'])} ± {_pct(s['std'])}, best {_pct(s['best'])}, "
                f"pooled {_pct(s['pooled']['rate'])} [{_pct(s['pooled']['ci95'][0])}, {_pct(s['pooled']['ci95'][1])}]"
            )
    print(f"outputs: {out}/results.jsonl, summary.json, fig3.png")
    return 0
