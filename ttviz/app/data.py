"""What the app shows: the library, the task set and, with `--run`, the run's failed attempts (loaded once).

A library, task set, run or `--cloud` file that cannot be read stops the app before it serves (`TtvizError`, one
line: the command line prints it and exits 2). Inside a run, a malformed record is skipped and counted in the page
(`AppData.notes`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ttviz import assets
from ttviz.app.state import ScanFile
from ttviz.errors import FileFormatError, TtvizError

if TYPE_CHECKING:
    from ttviz.app.failures import FailedAttempt, RunContext
    from ttviz.library import Library
    from ttviz.scan.prepare import Units
    from ttviz.tasks import TaskSet


@dataclass(frozen=True)
class AppData:
    library: Library
    tasks: TaskSet
    run: RunContext | None
    notes: tuple[str, ...]  # shown in the page: what was skipped while loading
    scan: ScanFile | None = None  # `--cloud`: shown as the first test scene

    @property
    def failures(self) -> tuple[FailedAttempt, ...]:
        return self.run.failures if self.run is not None else ()

    @property
    def run_seed(self) -> int:
        """The `--run`'s seed (config.json), else 0: "task i" is observed as its evaluation attempt i was."""
        seed = self.run.reader.config.get("seed") if self.run is not None else None
        return seed if isinstance(seed, int) else 0


def load_data(
    *, library: Path | None, tasks: Path | None, run: Path | None, cloud: Path | None = None, units: Units = "m"
) -> AppData:
    """Load the inputs of `ttviz view` (defaults: the shipped library and evaluation tasks); TtvizError naming the
    option and the file when one cannot be read."""
    from ttviz.library import load_library
    from ttviz.tasks import load_tasks

    lib_path = Path(library) if library is not None else assets.default_library()
    tasks_path = Path(tasks) if tasks is not None else assets.default_eval_tasks()
    with _option("--library"):
        lib = load_library(lib_path)
        if not lib.entries:
            raise FileFormatError(f"{lib_path}: the library has no entries")
    with _option("--tasks"):
        task_set = load_tasks(tasks_path)
    run_context, notes = None, ()
    if run is not None:
        from ttviz.app import failures

        with _option("--run"):
            if not Path(run).is_dir():
                raise FileFormatError(f"{run}: not a run directory")
            # Replays need the run's base inputs: this library, and task sets beside the --tasks file.
            run_context = failures.load_run(Path(run), library_path=lib_path, tasks_dir=tasks_path.parent)
        if run_context.skipped:
            notes = (f"run: skipped {len(run_context.skipped)} malformed record(s); first: {run_context.skipped[0]}",)
    scan = None
    if cloud is not None:
        from ttviz.scan.upload import scan_cloud

        with _option("--cloud"):
            scan = ScanFile(Path(cloud).name, Path(cloud).read_bytes(), units)
            scan_cloud(str(cloud), scan.data, lib, units=units)  # read and prepared now: a bad file stops here
    return AppData(lib, task_set, run_context, notes, scan)


@contextlib.contextmanager
def _option(name: str) -> Iterator[None]:
    """Prefix an input's error with the option that named the file (one line)."""
    try:
        yield
    except OSError as exc:
        raise FileFormatError(f"{name}: {exc.filename or ''}: cannot read ({exc.strerror or exc})") from exc
    except TtvizError as exc:
        raise type(exc)(f"{name}: " + " ".join(str(exc).split())) from exc
