"""`ttviz view`: the viser inspection app, composed of its parts.

Where things are:
  data.py              the library, task set and run loaded once (`AppData`)
  state.py             what is selected and cached (typed job keys), playback, timings (`AppState`)
  gui.py               the controls, each with its callback (callbacks only change the state)
  plan.py              pure view planning: what the registration view draws and which jobs it needs
  jobs.py              the background workers (sim, fit, fast, score) that fill the caches
  draw_registration.py, draw_rollout.py   drawing by view (viser only)
  scenes.py, compute.py, rollouts.py   the test scenes, the warp views (the engine's step), the executions (no viser)
  scene.py, failures.py                the geometry behind the drawings; a run's failed attempts, replayed
  ttviz/bench/app.py   `ttviz bench app`: the measuring harness

Threads: viser's own (GUI callbacks), one redraw loop (reads the state, starts jobs, redraws inside
`server.atomic()`) and the five workers. A selection change is drawn first with the preview fits and redrawn when
the execution fits land; every fit is cached, so going back to a selection redraws at once.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
import traceback
from dataclasses import replace
from typing import TYPE_CHECKING

import viser

from ttviz.app import compute, plan
from ttviz.app.compute import figures_text
from ttviz.app.config import ViewConfig
from ttviz.app.data import AppData, load_data
from ttviz.app.draw_failures import FailureList, recording_path, step_text
from ttviz.app.draw_registration import RegistrationDrawing, write_panel_text
from ttviz.app.draw_rollout import RolloutDrawing
from ttviz.app.gui import VIEW_LABELS, WarpControls, build_gui, legend_html, warp_controls
from ttviz.app.handles import Camera
from ttviz.app.jobs import Jobs
from ttviz.app.rerun_viewer import RerunViewers
from ttviz.app.scene import WARP_LABELS
from ttviz.app.state import (
    AppState,
    CostsJob,
    DemoJob,
    Download,
    Execute,
    JobFailure,
    OpenRecording,
    PlayStep,
    RedrawTiming,
    Replay,
    ReplayJob,
    Request,
    SceneJob,
    Selection,
    StepViewJob,
)
from ttviz.errors import TtvizError

if TYPE_CHECKING:
    from ttviz.app.plan import Panel
    from ttviz.library import Library

LOOP_HZ = 60.0


class App:
    """The running app: data, viser server, GUI, redraw loop and workers. `start()` then `stop()`."""

    def __init__(self, config: ViewConfig) -> None:
        self.config = config
        compute.single_thread_blas()
        self.data: AppData = load_data(
            library=config.library, tasks=config.tasks, run=config.run, cloud=config.cloud, units=config.units
        )
        self.library = self.data.library
        self.tasks = self.data.tasks
        self.state = AppState(load_errors="\n".join(self.data.notes))
        self.server = viser.ViserServer(host=config.host, port=config.port, verbose=False)
        self.server.scene.set_up_direction("+z")
        # Shadow maps are a second render pass per frame: with software WebGL they halve the playback rate.
        self.server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        self.gui = build_gui(self.server, self.state, self.data)
        camera = Camera(self.server)
        self.registration_view = RegistrationDrawing(self.server, camera)
        self.rollout_view = RolloutDrawing(self.server, camera, self.gui)
        self.jobs = Jobs(self.state, self.library, self.tasks, self.data.run)
        self.viewers = RerunViewers()
        self.failure_list = FailureList(self.gui, self.state, self.data.run, self.viewers, base=self.library)
        self.drawn_version = -1  # last selection version drawn with execution-quality fits
        self.drawn_preview = -1  # last selection version drawn at all
        self._drawn_signature: tuple[object, ...] = ()
        self._timed: tuple[int, str] = (-1, "")
        self._stop = threading.Event()
        self.loop_thread = threading.Thread(target=self._loop, name="ttviz-redraw", daemon=True)
        start = ("scan", 0) if self.data.scan is not None else ("task", 0, self.data.run_seed)
        self.state.select("start", entry_id=self.library.originals()[0].id, scene_key=start)
        self.state.set_status("ready", error=self.state.load_errors)

    # ---- lifecycle

    @property
    def url(self) -> str:
        host = self.config.host if self.config.host not in ("0.0.0.0", "::") else "127.0.0.1"
        return f"http://{host}:{self.server.get_port()}"

    def start(self) -> App:
        self.loop_thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self.loop_thread.is_alive():
            self.loop_thread.join(timeout=10)
        self.jobs.shutdown()
        self.viewers.stop()
        self.server.stop()

    def wait_drawn(self, version: int | None = None, *, preview: bool = False, timeout: float = 60.0) -> bool:
        """Block until the registration view of `version` (default: the current one) has been drawn with the
        execution fits (or with anything, preview fits included, when `preview`)."""
        target = self.state.version if version is None else version
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if (self.drawn_preview if preview else self.drawn_version) >= target:
                return True
            time.sleep(0.01)
        return False

    # ---- the redraw loop

    def _loop(self) -> None:
        period = 1.0 / LOOP_HZ
        shown_status = None
        legend_for = "registration"
        enabled: WarpControls | None = None
        while not self._stop.is_set():
            tick = time.perf_counter()
            try:
                sel, version = self.state.snapshot()
                if self.gui.view.value != VIEW_LABELS[sel.view]:  # the app switched views itself (a rollout)
                    self.gui.view.value = VIEW_LABELS[sel.view]
                if legend_for != sel.view:
                    self.gui.legend.content = legend_html(sel.view)
                    legend_for = sel.view
                controls = warp_controls(sel, derived_choices=len(self.gui.derived.options) > 1)
                if controls != enabled:
                    self._enable_warp_controls(controls)
                    enabled = controls
                self.failure_list.update(sel)
                with self.state.lock:
                    has_rollout = self.state.rollout is not None
                self.rollout_view.enable_playback(has_rollout)
                if sel.attempt is not None:  # replayed as soon as it is picked: its steps are then drawn at once
                    self.jobs.replay(sel.attempt)
                if sel.entry_id is not None:
                    self._handle_requests(sel, self.library)
                    if sel.view == "registration":
                        self._draw_registration(sel, version, self.library)
                    elif sel.view == "step":
                        self._draw_step(sel, version)
                    else:
                        self.rollout_view.update(self.state, version, self.registration_view.handles)
                with self.state.lock:
                    status = (self.state.status, self.state.error)
                if status != shown_status:
                    self.gui.status.content = f"**status:** {status[0]}"
                    self.gui.error.content = f"**error:** {status[1]}" if status[1] else ""
                    shown_status = status
            except Exception as exc:  # a drawing bug must not stop the loop: show it (and log it once)
                message = f"redraw: internal error {exc!r}"
                if message != self.state.error:
                    traceback.print_exc()
                self.state.set_status("ready", error=message)
            self._stop.wait(max(0.0, period - (time.perf_counter() - tick)))

    def _enable_warp_controls(self, controls: WarpControls) -> None:
        gui = self.gui
        gui.method.disabled = not controls.method
        gui.side_by_side.disabled = not controls.side_by_side
        gui.derived.disabled = not controls.derived
        gui.threshold.disabled = not controls.threshold

    def _plan(self, sel: Selection, library: Library) -> plan.RegistrationPlan:
        """Plan the registration view of `sel` and start the jobs it needs."""
        st = self.state
        with st.lock:
            caches = st.jobs.copy()
        planned = plan.plan_registration(sel, library, caches)
        for key in planned.jobs:
            self.jobs.submit(key)
        return planned

    def _draw_registration(self, sel: Selection, version: int, library: Library) -> None:
        planned = self._plan(sel, library)
        self.jobs.wanted = planned.wanted
        test, panels = planned.test, planned.panels
        if test is None or any(p is None for p in panels):
            return
        costs = self.state.jobs.costs.get(CostsJob(sel.scene_key))
        signature = (version, costs is not None, *(id(p) for p in panels))
        if signature == self._drawn_signature:
            return
        t0 = time.perf_counter()
        entry = plan.selected_entry(sel, library)
        with self.server.atomic():
            self.rollout_view.set_visible(False)
            self.registration_view.handles.set_visible(True)
            self.registration_view.draw(sel, entry, test, panels)
            write_panel_text(self.gui, library, entry, test, panels, costs)
        self._record_timing(version, panels, t0, time.perf_counter())
        self._drawn_signature = signature

    def _record_timing(self, version: int, panels: tuple[Panel, ...], t0: float, t1: float) -> None:
        fits = [p for p in panels if p is not None and not isinstance(p, JobFailure)]
        quality = "preview" if any(v.quality == "preview" for v in fits) else "execution"
        st = self.state
        with st.lock:
            if st.version == version and self._timed != (version, quality):
                self._timed = (version, quality)
                # Fits finished after the change were waited for; cached ones cost nothing.
                waited = [v.compute_s for v in fits if self.jobs.done_at.get(id(v), 0.0) > st.changed_at]
                total_ms, draw_ms = (t1 - st.changed_at) * 1e3, (t1 - t0) * 1e3
                compute_ms = max(waited, default=0.0) * 1e3
                st.timings.append(RedrawTiming(st.changed_what, quality, total_ms, compute_ms, draw_ms))
        self.drawn_version = version if quality == "execution" else self.drawn_version
        self.drawn_preview = version

    def _draw_step(self, sel: Selection, version: int) -> None:
        """A failed attempt's step as the attempt saw it (replayed first, then its registration fitted), or a
        runner-up's warp onto the same cloud; the Scene and Warp panels say what it is, and nothing of an earlier
        step stays shown while the next one is computed."""
        from ttviz.app import failures

        if sel.attempt is None:
            self._clear_step("failure step: pick an attempt under *Failed transfers*", version)
            return
        st = self.state
        rep = st.jobs.replays.get(ReplayJob(sel.attempt))
        if rep is None:
            self.jobs.replay(sel.attempt)
            failed = st.jobs.replays.failure(ReplayJob(sel.attempt))
            self._clear_step(failed.reason if failed else f"replaying attempt #{sel.attempt} …", version)
            return
        step = min(sel.step, rep.n_steps - 1)
        key = StepViewJob(sel.attempt, step, sel.shown)
        view = st.jobs.step_views.result(key)
        if view is None:
            self.jobs.step_view(key, rep)
            self._clear_step(f"fitting step {step} of attempt #{sel.attempt} …", version)
            return
        signature = ("step", version, id(view))
        if signature == self._drawn_signature:
            return
        record = rep.record.steps[step]
        test = failures.step_scene(rep, step)
        entry = rep.library.get(sel.shown or record.chosen)
        t0 = time.perf_counter()
        with self.server.atomic():
            self.rollout_view.set_visible(False)
            self.registration_view.handles.set_visible(True)
            drawn = replace(sel, side_by_side=False, method=sel.method if isinstance(view, JobFailure) else view.method)
            self.registration_view.draw(drawn, entry, test, (view,))
            ran = sel.shown is None or sel.shown == record.chosen
            recomputed = None if isinstance(view, JobFailure) or not ran else view.trajectory
            self.gui.step_info.content = step_text(rep.attempt.record, step, library=rep.library, recomputed=recomputed)
            what = "chosen entry" if ran else "runner-up (not what ran)"
            self.gui.chain.content = (
                f"failure step {step} of #{sel.attempt} ({rep.attempt.key}), {what} {entry.id}  \n"
                f"test: the cloud the attempt observed, {len(test.cloud)} points"
            )
            if isinstance(view, JobFailure):
                self.gui.cost.content = f"- {view.reason}"
            else:
                self.gui.cost.content = (
                    f"- {WARP_LABELS[view.method]}: {figures_text(view)}; fit {view.compute_s * 1e3:.0f} ms  \n"
                    f"- recorded: registration cost {record.reg_cost:.4g}"
                )
        self._record_timing(version, (view,) if not isinstance(view, JobFailure) else (), t0, time.perf_counter())
        self._drawn_signature = signature

    def _clear_step(self, why: str, version: int) -> None:
        """The step view while its step is not known yet: nothing of another step drawn, and why."""
        signature = ("step cleared", version, why)
        if signature == self._drawn_signature:
            return
        with self.server.atomic():
            self.rollout_view.set_visible(False)
            self.registration_view.handles.set_visible(False)
            self.gui.chain.content = why
            self.gui.cost.content = ""
        self._drawn_signature = signature

    # ---- requests (execute, replay, play a step, open a recording)

    def _handle_requests(self, sel: Selection, library: Library) -> None:
        with self.state.lock:
            requests, self.state.requests = self.state.requests, []
        waiting: list[Request] = []
        for req in requests:
            if isinstance(req, Execute):
                done = self._execute(sel, library)
            elif isinstance(req, Replay):
                done = self._replay(req)
            elif isinstance(req, PlayStep):
                done = self._play_step(req)
            elif isinstance(req, Download):
                test = self.state.jobs.scenes.get(SceneJob(sel.scene_key))
                if test is not None:  # else the scene is still being made
                    self.jobs.download(test, req.send)
                done = test is not None
            else:
                done = self._open(req)
            if not done:
                waiting.append(req)
        if waiting:
            with self.state.lock:
                self.state.requests[:0] = waiting[-1:]

    def _replay(self, req: Replay) -> bool:
        st = self.state
        if req.index != st.selection.attempt:  # the user moved on to another attempt
            return True
        rep = st.jobs.replays.get(ReplayJob(req.index))
        if rep is None:
            self.jobs.replay(req.index)
            return st.jobs.replays.failure(ReplayJob(req.index)) is not None  # a failed replay stops waiting
        st.set_rollout(rep.rollout)
        st.select("replay ready", view="rollout")
        return True

    def _play_step(self, req: PlayStep) -> bool:
        from ttviz.app import failures

        st = self.state
        if (req.index, req.step) != (st.selection.attempt, st.selection.step):
            return True
        rep = st.jobs.replays.get(ReplayJob(req.index))
        if rep is None:
            self.jobs.replay(req.index)
            return st.jobs.replays.failure(ReplayJob(req.index)) is not None
        step = min(req.step, rep.n_steps - 1)
        key = DemoJob(req.index, step)
        demo = st.jobs.demos.get(key)
        if demo is None:
            self.jobs.demonstration(key, rep)
            return st.jobs.demos.failure(key) is not None
        try:
            rollout = failures.step_rollout(rep, step, beside=demo)
        except TtvizError as exc:
            st.set_status("ready", error=f"play step: {exc}")
            return True
        st.set_rollout(rollout)
        st.select("step rollout ready", view="rollout")
        return True

    def _open(self, req: OpenRecording) -> bool:
        run = self.data.run
        if run is None:  # the button is shown only with a run
            return True
        try:
            self.viewers.open(recording_path(run, run.failures[req.index]))
        except OSError as exc:
            self.state.set_status("ready", error=str(exc))
        return True

    def _execute(self, sel: Selection, library: Library) -> bool:
        """Start executing the selected method's warp; False while its execution fit is still being computed."""
        drawn = self.jobs.wanted
        planned = self._plan(replace(sel, side_by_side=False), library)
        self.jobs.wanted = drawn | planned.wanted  # keep the side-by-side fits alive
        view = planned.panels[0] if planned.panels else None
        if isinstance(view, JobFailure):
            self.state.set_status("ready", error=f"execute: {view.reason}")
            return True
        if planned.test is None or view is None or view.quality != "execution":
            self.state.set_status("execute: waiting for the execution fit …")
            return False
        self.jobs.execute(planned.test, view)
        return True


def main(config: ViewConfig) -> int:
    app = App(config).start()
    print(f"ttviz view: serving on {app.url}", flush=True)
    # A plain kill stops the app as Ctrl-C does: the Rerun web viewers it started go with it.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    try:
        while True:
            time.sleep(3600)
    finally:
        app.stop()


__all__ = ["App", "main"]
