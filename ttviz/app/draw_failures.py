"""The failed-transfers panel: the filtered attempt list, why it failed, the step selector and its text, the
runner-ups, the attempt's recording.

Written by the redraw loop (`FailureList.update`) from the state the filter and attempt callbacks set.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ttviz.app import failures
from ttviz.app.gui import NONE_LEFT, REPLAY_LABEL, Gui, attempt_label, shown_entry, shown_label
from ttviz.app.rerun_viewer import RerunViewers
from ttviz.app.state import AppState, ReplayJob, Selection

if TYPE_CHECKING:
    from ttviz.app.failures import AttemptReplay, FailedAttempt, RunContext
    from ttviz.library import Library
    from ttviz.trajectory import Trajectory


class FailureList:
    """Keeps the attempt dropdown, its count, the why line, the step slider, the runner-ups, the step text, the
    recording and which controls can act in step with the state."""

    def __init__(self, gui: Gui, st: AppState, run: RunContext | None, viewers: RerunViewers, *, base: Library) -> None:
        self.gui, self.state, self.run, self.viewers, self.base = gui, st, run, viewers, base
        self._filter: object = None
        self._shown: tuple[object, ...] = ()
        self._recording = self._default_recording = ""
        self._replay_since: float | None = None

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
            if not shown:
                self.gui.attempt.value = NONE_LEFT
                self.state.select("attempt", attempt=None, step=0)
                sel = replace(sel, attempt=None, step=0, shown=None)
            elif sel.attempt not in shown:
                self.state.select("attempt", attempt=shown[0], step=0)
                sel = replace(sel, attempt=shown[0], step=0, shown=None)
        with self.state.lock:
            rep = None if sel.attempt is None else self.state.jobs.replays.get(ReplayJob(sel.attempt))
        key = (sel.attempt, sel.step, sel.shown, rep is not None)
        if key != self._shown:
            self._shown = key
            self._write(run, sel, rep)
        self._show_replay_progress(sel.attempt)
        if sel.attempt is not None:  # a viewer opened for it starts, serves or exits while it stays selected
            path = recording_path(run, run.failures[sel.attempt])
            text = self.viewers.describe(path) or self._default_recording
            if text != self._recording:
                self._recording = self.gui.recording.content = text

    def _show_replay_progress(self, attempt: int | None) -> None:
        """While the attempt is replayed (seconds of MuJoCo), its button says so and for how long (a label keeps
        the panel's layout: a status line that changes every second would move the buttons under the pointer)."""
        with self.state.lock:
            busy = attempt is not None and self.state.jobs.replays.is_pending(ReplayJob(attempt))
        if not busy:
            label, self._replay_since = REPLAY_LABEL, None
        else:
            self._replay_since = self._replay_since or time.perf_counter()
            label = f"Replaying … {time.perf_counter() - self._replay_since:.0f} s"
        if self.gui.replay.label != label:
            self.gui.replay.label = label
            self.gui.replay.disabled = busy or attempt is None

    def _write(self, run: RunContext, sel: Selection, rep: AttemptReplay | None) -> None:
        """Everything the selected attempt and step say; with no attempt, nothing, and no control can act."""
        gui = self.gui
        none = sel.attempt is None
        for button in (gui.replay, gui.show_step, gui.play_step, gui.open_rrd):
            button.disabled = none
        gui.shown.disabled = none
        if none:
            gui.step.disabled = True
            gui.why.content = gui.step_info.content = gui.recording.content = ""
            gui.shown.options = (NONE_LEFT,)
            self._recording = self._default_recording = ""
            return
        attempt = run.failures[sel.attempt]
        record = attempt.record
        label = attempt_label(sel.attempt, attempt)
        if label in gui.attempt.options and gui.attempt.value != label:
            gui.attempt.value = label
        n = len(record.steps)
        gui.step.max = max(n - 1, 1)
        gui.step.disabled = n < 2
        if gui.step.value != sel.step:
            gui.step.value = sel.step
        # The library it ran with, for the lineage: known once replayed, or the base library for an attempt that
        # chose among its originals only (a baseline or burn-in attempt).
        library = rep.library if rep is not None else self.base if record.policy.originals_only else None
        gui.why.content = why_text(attempt, library)
        gui.open_rrd.disabled = not recording_path(run, attempt).exists()
        for control in (gui.show_step, gui.play_step, gui.shown):  # a step to show, play or warp otherwise
            control.disabled = not record.steps
        self._default_recording = recording_text(run, attempt)
        if record.steps:
            step = record.steps[min(sel.step, n - 1)]
            options = tuple(shown_label(e, c, chosen=e == step.chosen) for e, c in _chosen_first(step.top, step.chosen))
            gui.shown.options = options
            current = next((o for o in options if shown_entry(o) == (sel.shown or step.chosen)), options[0])
            if gui.shown.value != current:
                gui.shown.value = current
        gui.step_info.content = step_text(record, sel.step, library=library)


def _chosen_first(top: tuple[tuple[str, float], ...], chosen: str) -> list[tuple[str, float]]:
    """The selection's top-k with the chosen entry first (it may not be among them: then with no cost)."""
    costs = dict(top)
    return [(chosen, costs.get(chosen, float("nan"))), *((e, c) for e, c in top if e != chosen)]


def why_text(attempt: FailedAttempt, library: Library | None) -> str:
    """One line per step of why the attempt failed: its outcome, and each step's status with a wrong-stage flag
    (`ttviz.engine.explain.explain_step`, the story the step text tells in full)."""
    from ttviz.engine.explain import explain_step

    record = attempt.record
    parts = []
    for k in range(len(record.steps)):
        story = explain_step(record, k, library=library)
        flag = f" **wrong stage** ({story.chosen_stage} state, {story.stage_before} rope)" if story.wrong_stage else ""
        misgrasp = ", misgrasp" if any(e.kind == "misgrasp" for e in story.events) else ""
        parts.append(f"{k}: {story.chosen}{flag}, {story.fault or story.status}{misgrasp}")
    return f"**why:** {attempt.kind}  \nsteps " + " · ".join(parts)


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


def recording_text(run: RunContext, attempt: FailedAttempt) -> str:
    from ttviz.engine.rerun_log import unit_recording_path

    path = recording_path(run, attempt)
    if not path.exists():
        mode = run.reader.config.get("preset", {}).get("rrd")
        return f"no recording of {attempt.key} (the run's preset records {mode or 'no'} attempts)"
    unit = unit_recording_path(path)
    whole = f"  \nits set, attempts one after another: `rerun {unit}`" if unit.exists() else ""
    return f"recording: `rerun {path}`{whole}"
