"""The failed-transfers panel: the filtered attempt list, the step selector's text, the attempt's recording.

Written by the redraw loop (`FailureList.update`) from the state the filter and attempt callbacks set.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ttviz.app import failures
from ttviz.app.gui import NONE_LEFT, Gui, attempt_label
from ttviz.app.state import AppState, Selection

if TYPE_CHECKING:
    from ttviz.app.failures import FailedAttempt, RunContext
    from ttviz.library import Library
    from ttviz.trajectory import Trajectory


class FailureList:
    """Keeps the attempt dropdown, its count, the step slider and the step text in step with the state."""

    def __init__(self, gui: Gui, st: AppState, run: RunContext | None) -> None:
        self.gui, self.state, self.run = gui, st, run
        self._filter: object = None
        self._attempt: tuple[int | None, int] = (None, -1)

    def update(self, sel: Selection) -> None:
        run = self.run
        if run is None:
            return
        with self.state.lock:
            filt = self.state.failure_filter
        if filt != self._filter:
            self._filter = filt
            shown = failures.filter_failures(
                run.failures, cause=filt.cause, variant=filt.variant, snapshot=filt.snapshot, set=filt.set
            )
            labels = tuple(attempt_label(i, run.failures[i]) for i in shown) or (NONE_LEFT,)
            self.gui.attempt.options = labels
            skipped = f"; {len(run.skipped)} malformed record(s) skipped" if run.skipped else ""
            self.gui.failures_count.content = (
                f"{len(shown)} of {len(run.failures)} failed attempts ({len(run.reader.results)} records{skipped})"
            )
            if shown and sel.attempt not in shown:
                self.state.select("attempt", attempt=shown[0], step=0)
            if labels[0] == NONE_LEFT:
                self.gui.attempt.value = NONE_LEFT
        if (sel.attempt, sel.step) != self._attempt and sel.attempt is not None:
            attempt = run.failures[sel.attempt]
            if self._attempt[0] != sel.attempt:
                label = attempt_label(sel.attempt, attempt)
                if label in self.gui.attempt.options:
                    self.gui.attempt.value = label
                n = len(attempt.record.steps)
                self.gui.step.max = max(n - 1, 1)
                self.gui.step.disabled = n < 2
                self.gui.recording.content = recording_text(run, attempt)
            if self.gui.step.value != sel.step:
                self.gui.step.value = sel.step
            self._attempt = (sel.attempt, sel.step)
            rep = self.state.replays.get(sel.attempt)
            library = None if rep is None else rep.library
            self.gui.step_info.content = step_text(attempt.record, sel.step, library=library)


def step_text(record: Any, k: int, *, library: Library | None = None, recomputed: Trajectory | None = None) -> str:
    """Step `k` of an attempt record as `ttviz explain` tells it (`ttviz.engine.explain.step_markdown`); library:
    the one the attempt ran with (known once replayed: the lineage), recomputed: the step view's trajectory."""
    from ttviz.engine.explain import explain_step, step_markdown

    if not record.steps:
        return "no steps"
    k = min(k, len(record.steps) - 1)
    text = step_markdown(explain_step(record, k, library=library, recomputed=recomputed), len(record.steps))
    return text if library is not None else text + "  \n(*Show step registration* replays the attempt first)"


def recording_path(run: RunContext, attempt: FailedAttempt) -> Path:
    return run.reader.run.rrd(attempt.key)


def rerun_command(path: Path) -> list[str]:
    """The Rerun viewer command line for `path` (the viewer shipped with rerun-sdk, beside this Python)."""
    beside = Path(sys.executable).parent / "rerun"
    exe = str(beside) if beside.exists() else (shutil.which("rerun") or "rerun")
    return [exe, str(path)]


def recording_text(run: RunContext, attempt: FailedAttempt) -> str:
    from ttviz.engine.rerun_log import unit_recording_path

    path = recording_path(run, attempt)
    if not path.exists():
        mode = run.reader.config.get("preset", {}).get("rrd")
        return f"no recording of {attempt.key} (the run's preset records {mode!r} attempts)"
    unit = unit_recording_path(path)
    whole = f"  \nits set, attempts one after another: `rerun {unit}`" if unit.exists() else ""
    return f"recording: `rerun {path}`{whole}"


def open_recording(run: RunContext, attempt: FailedAttempt) -> str:
    """Start the Rerun viewer on the attempt's recording (detached); what happened, as the page shows it."""
    path = recording_path(run, attempt)
    if not path.exists():
        return recording_text(run, attempt)
    command = rerun_command(path)
    try:
        proc = subprocess.Popen(
            command,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
    except OSError as exc:
        return f"could not start the Rerun viewer ({exc.strerror or exc}); run `{' '.join(command)}`"
    return f"opened in the Rerun viewer (pid {proc.pid}): `{' '.join(command)}`"
