"""What the app shows: the library, the task set and, with `--run`, the run's failed attempts (loaded once).

A file that cannot be read is not fatal: the app starts without it and shows why (`AppData.errors`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ttviz import assets
from ttviz.app.state import ScanFile
from ttviz.errors import FileFormatError, TtvizError

if TYPE_CHECKING:
    from ttviz.app.failures import FailedAttempt, RunContext
    from ttviz.library import Library
    from ttviz.scan.clouds import Units
    from ttviz.tasks import TaskSet


@dataclass(frozen=True)
class AppData:
    library: Library | None
    tasks: TaskSet | None
    run: RunContext | None
    errors: tuple[str, ...]
    scan: ScanFile | None = None  # `--cloud`: shown as the first test scene

    @property
    def failures(self) -> tuple[FailedAttempt, ...]:
        return self.run.failures if self.run is not None else ()


def load_data(
    *, library: Path | None, tasks: Path | None, run: Path | None, cloud: Path | None = None, units: Units = "m"
) -> AppData:
    """Load the inputs of `ttviz view` (defaults: the shipped library and evaluation tasks)."""
    from ttviz.library import load_library
    from ttviz.tasks import load_tasks

    errors: list[str] = []
    lib = task_set = run_context = None
    lib_path = tasks_path = None
    try:
        lib_path = Path(library) if library is not None else assets.default_library()
        lib = load_library(lib_path)
        if not lib.entries:
            raise FileFormatError(f"{lib_path}: the library has no entries")
    except (TtvizError, OSError) as exc:
        lib = None
        errors.append(f"library: {exc}")
    try:
        tasks_path = Path(tasks) if tasks is not None else assets.default_eval_tasks()
        task_set = load_tasks(tasks_path)
    except (TtvizError, OSError) as exc:
        errors.append(f"tasks: {exc}")
    if run is not None and lib_path is not None and tasks_path is not None:
        try:
            from ttviz.app import failures

            # Replays need the run's base inputs: this library, and task sets beside the --tasks file.
            run_context = failures.load_run(Path(run), library_path=lib_path, tasks_dir=tasks_path.parent)
        except (TtvizError, OSError) as exc:
            errors.append(f"run: {exc}")
    scan = None
    if cloud is not None:
        try:
            scan = ScanFile(Path(cloud).name, Path(cloud).read_bytes(), units)
        except OSError as exc:
            errors.append(f"cloud: {cloud}: unreadable ({exc.strerror})")
    return AppData(lib, task_set, run_context, tuple(errors), scan)
