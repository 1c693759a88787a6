"""`ttviz view`: the viser inspection app.

Threads: viser's own (GUI callbacks: they only change `AppState`), one redraw loop (reads the state, submits
heavy work, redraws inside `server.atomic()`), and four workers: sim (owns the `RopeWorld`: test scenes,
rollouts, replays), fit (execution-setting TPS-RPM), fast (10-iteration previews, known-correspondence fits) and
score (every entry's selection cost). A selection change is drawn first with the preview fits and redrawn when
the execution fits land; every fit is cached, so going back to a selection redraws at once.
"""

from __future__ import annotations

import json
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import viser

from ttviz import assets
from ttviz.app import compute, scene
from ttviz.app.config import ViewConfig
from ttviz.app.state import AppState, RedrawTiming, Selection
from ttviz.errors import FileFormatError, InvalidInputError, TtvizError
from ttviz.trajectory import GRIPPERS

METHOD_BY_LABEL = {label: method for method, label in scene.WARP_LABELS.items()}
NEAREST = "nearest derived entry"
NONE_LEFT = "(none)"
SCENE_TASK, SCENE_SEED = "task set", "fresh state (seed)"
VIEW_REG, VIEW_ROLLOUT = "registration", "rollout"
RECORD_FPS = 30.0
LOOP_HZ = 60.0


@dataclass
class Gui:
    """Every GUI handle, in one place."""

    status: Any
    error: Any
    view: Any
    entry: Any
    chain: Any
    scene_source: Any
    task_index: Any
    seed: Any
    method: Any
    side_by_side: Any
    derived: Any
    show_corr: Any
    threshold: Any
    cost: Any
    execute: Any
    play: Any
    step_back: Any
    step_forward: Any
    frame: Any
    verdict: Any
    failures: Any
    replay: Any


def _entry_label(library: Any, entry: Any) -> str:
    kind = (
        "original"
        if entry.is_original
        else "derived ← " + " ← ".join(reversed(compute.chain_of(library, entry.id)[:-1]))
    )
    return f"{entry.id} · step {entry.step} · {kind}"


class App:
    """The running app: data, viser server, GUI, redraw loop and worker. `start()` then `stop()`."""

    def __init__(self, config: ViewConfig) -> None:
        self.config = config
        compute.single_thread_blas()
        self.state = AppState()
        self.library: Any = None
        self.tasks: Any = None
        self.failures: list[Any] = []
        self.run_context: Any = None
        self._errors: list[str] = []
        self._load_data()
        self.server = viser.ViserServer(host=config.host, port=config.port, verbose=False)
        self.server.scene.set_up_direction("+z")
        # Shadow maps are a second render pass per frame: with software WebGL they halve the playback rate.
        self.server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        self._entry_ids: dict[str, str] = {}
        self._failure_ids: dict[str, int] = {}
        self.gui = self._build_gui()
        self._handles: dict[str, Any] = {}
        self._rollout_handles: dict[str, Any] = {}
        # Workers: sim (owns the RopeWorld: scenes, rollouts, replays), fit (execution registrations), fast
        # (previews, known-correspondence fits), score (every entry's selection cost, ~1 s for 100 entries), so
        # slow work never delays a preview.
        self._sim = ThreadPoolExecutor(1, thread_name_prefix="ttviz-sim")
        self._fit = ThreadPoolExecutor(1, thread_name_prefix="ttviz-fit")
        self._fast = ThreadPoolExecutor(1, thread_name_prefix="ttviz-fast")
        self._score = ThreadPoolExecutor(1, thread_name_prefix="ttviz-score")
        self._wanted: set[tuple[Any, ...]] = set()
        self._done_at: dict[int, float] = {}  # id(view) -> when its fit finished
        # (root id, scene key) -> (derived entry made in simulation, library extended with it)
        self._made: dict[tuple[Any, ...], tuple[Any, Any]] = {}
        self._drawn_signature: tuple[Any, ...] = ()
        self._timed: tuple[int, str] = (-1, "")
        self._layout = ""
        self._gripper_shown: dict[str, str] = {}  # gripper -> which mesh variant ("open"/"closed") is visible
        self._rope_scales = np.zeros((0, 3))
        self._world: Any = None
        self._stop = threading.Event()
        self._loop_thread = threading.Thread(target=self._loop, name="ttviz-redraw", daemon=True)
        self.drawn_version = -1  # last selection version drawn with execution-quality fits
        self.drawn_preview = -1  # last selection version drawn at all
        self.drawn_rollout = (-1, -1)
        self._rollout_view_version = -1
        self._requests: list[tuple[Any, ...]] = []
        self._play_clock: float | None = None
        self._playback: list[tuple[float, int]] = []  # (wall time, frame) of every frame drawn while playing
        self.frame_draw_ms: list[float] = []  # viser time of every rollout frame update (scene builds excluded)
        first = self.library.originals()[0].id if self.library is not None and self.library.entries else None
        self.state.select("start", entry_id=first, scene_key=("task", 0) if self.tasks is not None else ("seed", 0))
        self.state.set_status("ready", error="\n".join(self._errors))

    # ---------------------------------------------------------------------------------------------------------
    # data

    def _load_data(self) -> None:
        from ttviz.library import load_library
        from ttviz.tasks import load_tasks

        lib_path = None
        try:
            lib_path = Path(self.config.library) if self.config.library is not None else assets.default_library()
            self.library = load_library(lib_path)
            if not self.library.entries:
                raise FileFormatError(f"{lib_path}: the library has no entries")
        except (TtvizError, OSError) as exc:
            self.library = None
            self._errors.append(f"library: {exc}")
        tasks_path = None
        try:
            tasks_path = Path(self.config.tasks) if self.config.tasks is not None else assets.default_eval_tasks()
            self.tasks = load_tasks(tasks_path)
        except (TtvizError, OSError) as exc:
            self._errors.append(f"tasks: {exc}")
        if self.config.run is not None and lib_path is not None and tasks_path is not None:
            try:
                from ttviz.app import failures

                # Replays need the run's base inputs: this library, and task sets beside the --tasks file.
                self.run_context = failures.load_run(
                    Path(self.config.run), library_path=lib_path, tasks_dir=tasks_path.parent
                )
                self.failures = list(self.run_context.failures)
            except (TtvizError, OSError) as exc:
                self._errors.append(f"run: {exc}")

    # ---------------------------------------------------------------------------------------------------------
    # GUI: callbacks only change the state

    def _build_gui(self) -> Gui:
        g = self.server.gui
        st = self.state
        status = g.add_markdown("**status:** starting")
        error = g.add_markdown("")
        view = g.add_dropdown("View", (VIEW_REG, VIEW_ROLLOUT), initial_value=VIEW_REG)
        with g.add_folder("Scene"):
            labels = [_entry_label(self.library, e) for e in self.library.entries] if self.library else [NONE_LEFT]
            if self.library:
                self._entry_ids = {lab: e.id for lab, e in zip(labels, self.library.entries, strict=True)}
            entry = g.add_dropdown("Library entry", labels, initial_value=labels[0])
            chain = g.add_markdown("")
            scene_source = g.add_dropdown(
                "Test scene", (SCENE_TASK, SCENE_SEED), initial_value=SCENE_TASK if self.tasks else SCENE_SEED
            )
            n_tasks = len(self.tasks) if self.tasks is not None else 1
            task_index = g.add_slider("Task index", 0, max(n_tasks - 1, 1), 1, 0, disabled=self.tasks is None)
            seed = g.add_number("Seed", 0, min=0, step=1)
        with g.add_folder("Warp"):
            method = g.add_dropdown("Warp method", tuple(METHOD_BY_LABEL), initial_value="TPS-RPM")
            side_by_side = g.add_checkbox("Side by side (Fig. 4)", False)
            derived = g.add_dropdown("Bootstrap from", (NEAREST,), initial_value=NEAREST)
            show_corr = g.add_checkbox("Correspondence lines", True)
            threshold = g.add_slider("Weight threshold", 0.0, 1.0, 0.05, 0.2)
            cost = g.add_markdown("")
        with g.add_folder("Rollout"):
            execute = g.add_button("Execute transfer", hint="run the warped trajectory in MuJoCo")
            play = g.add_button("Play / pause")
            step_back = g.add_button("Step back")
            step_forward = g.add_button("Step forward")
            frame = g.add_slider("Frame", 0, 1, 1, 0)
            verdict = g.add_markdown("no rollout yet")
        with g.add_folder("Failed transfers", visible=self.config.run is not None):
            labels_f = [self._failure_label(i, a) for i, a in enumerate(self.failures)] or [NONE_LEFT]
            self._failure_ids = {lab: i for i, lab in enumerate(labels_f) if self.failures}
            failures = g.add_dropdown("Attempt", labels_f, initial_value=labels_f[0])
            replay = g.add_button("Replay attempt", disabled=not self.failures)

        def scene_key() -> tuple[Any, ...]:
            if scene_source.value == SCENE_TASK and self.tasks is not None:
                return ("task", int(task_index.value))
            return ("seed", int(seed.value))

        view.on_update(lambda _: st.select("view", view="registration" if view.value == VIEW_REG else "rollout"))
        entry.on_update(lambda _: st.select("entry", entry_id=self._entry_ids.get(entry.value), derived_id=None))
        scene_source.on_update(lambda _: st.select("scene", scene_key=scene_key()))
        task_index.on_update(lambda _: st.select("scene", scene_key=scene_key()))
        seed.on_update(lambda _: st.select("scene", scene_key=scene_key()))
        method.on_update(lambda _: st.select("method", method=METHOD_BY_LABEL[method.value]))
        side_by_side.on_update(lambda _: st.select("side by side", side_by_side=bool(side_by_side.value)))
        derived.on_update(
            lambda _: st.select("bootstrap entry", derived_id=None if derived.value == NEAREST else derived.value),
        )
        show_corr.on_update(lambda _: st.select("correspondences", show_corr=bool(show_corr.value)))
        threshold.on_update(lambda _: st.select("threshold", corr_threshold=float(threshold.value)))
        execute.on_click(lambda _: self._request("execute"))
        play.on_click(lambda _: st.toggle_play())
        step_back.on_click(lambda _: st.step(-1))
        step_forward.on_click(lambda _: st.step(+1))

        def on_frame(event: Any) -> None:
            if event.client is not None:  # the loop moves the slider during playback; only a user pauses it
                with st.lock:
                    st.playing = False
                    st.set_frame(int(frame.value))

        frame.on_update(on_frame)
        replay.on_click(lambda _: self._request("replay", self._failure_ids.get(failures.value)))
        return Gui(
            status,
            error,
            view,
            entry,
            chain,
            scene_source,
            task_index,
            seed,
            method,
            side_by_side,
            derived,
            show_corr,
            threshold,
            cost,
            execute,
            play,
            step_back,
            step_forward,
            frame,
            verdict,
            failures,
            replay,
        )

    @staticmethod
    def _failure_label(i: int, attempt: Any) -> str:
        return f"#{i} · {attempt.label}"

    def _request(self, *request: Any) -> None:
        with self.state.lock:
            self._requests.append(request)

    # ---------------------------------------------------------------------------------------------------------
    # lifecycle

    @property
    def url(self) -> str:
        host = self.config.host if self.config.host not in ("0.0.0.0", "::") else "127.0.0.1"
        return f"http://{host}:{self.server.get_port()}"

    def start(self) -> App:
        self._loop_thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._loop_thread.is_alive():
            self._loop_thread.join(timeout=10)
        for pool in (self._sim, self._fit, self._fast, self._score):
            pool.shutdown(wait=True, cancel_futures=True)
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

    # ---------------------------------------------------------------------------------------------------------
    # worker jobs (run on the worker thread)

    def _world_instance(self) -> Any:
        if self._world is None:
            from ttviz.sim import RopeWorld

            self._world = RopeWorld()
        return self._world

    def _submit(
        self,
        pool: ThreadPoolExecutor,
        key: tuple[Any, ...],
        label: str,
        fn: Callable[[], Any],
        store: Callable[[Any], None],
        *,
        wanted: Callable[[], bool] | None = None,
    ) -> None:
        """Run `fn` on `pool` once per key; `store` its result under the lock; show failures in the app.

        wanted: checked when the job starts; a job nobody needs any more (the selection moved on) is dropped.
        """
        st = self.state
        with st.lock:
            if key in st.pending or key in st.failed:
                return
            st.pending.add(key)

        def job() -> None:
            if wanted is not None and not wanted():
                with st.lock:
                    st.pending.discard(key)
                return
            st.set_status(label + " …")
            try:
                result = fn()
            except (TtvizError, ValueError, np.linalg.LinAlgError) as exc:
                with st.lock:
                    st.failed[key] = str(exc)
                    st.pending.discard(key)
                st.set_status("ready", error=f"{label}: {exc}")
                return
            except Exception as exc:  # an unexpected fault must not kill the app: show it, keep serving
                traceback.print_exc()
                with st.lock:
                    st.failed[key] = repr(exc)
                    st.pending.discard(key)
                st.set_status("ready", error=f"{label}: internal error {exc!r}")
                return
            with st.lock:
                store(result)
                st.pending.discard(key)
                busy = bool(st.pending)
            st.set_status("working …" if busy else "ready", error="\n".join(self._errors))

        pool.submit(job)

    def _scene(self, key: tuple[Any, ...]) -> Any:
        """Test scene `key`, computed on the worker thread when missing (the worker is single-threaded)."""
        with self.state.lock:
            cached = self.state.scenes.get(key)
        if cached is not None:
            return cached
        world = self._world_instance()
        if key[0] == "task":
            made = compute.task_scene(world, self.tasks, int(key[1]))
        elif key[0] == "seed":
            made = compute.seed_scene(world, self.library, int(key[1]))
        else:
            raise InvalidInputError(f"scene: unknown kind {key[0]!r}")
        with self.state.lock:
            self.state.scenes[key] = made
        return made

    def _derived_for(self, sel: Selection) -> Any:
        """The bootstrapped method's derived entry, or None while unknown (costs or the made state pending).

        Without a derived entry of the root in the library, one is made in simulation at the state halfway to
        the test state (as `ttviz figure fig4` does; its id ends in "+halfway" and the panel says so).
        """
        entry = self.library.get(sel.entry_id)
        candidates = compute.derived_entries(self.library, entry.root)
        if not candidates:
            made = self._made.get((entry.root, sel.scene_key))
            return made[0] if made is not None else None
        if not entry.is_original and sel.derived_id is None:
            return entry
        if sel.derived_id is not None:
            return self.library.get(sel.derived_id)
        costs = self.state.costs.get(sel.scene_key)
        if costs is None:
            return None
        return min(candidates, key=lambda e: costs[e.id])

    def _needed(self, sel: Selection) -> list[tuple[Any, ...]]:
        """(method, derived id) pairs the current selection draws."""
        methods = scene.WARP_METHODS if sel.side_by_side else (sel.method,)
        out = []
        for m in methods:
            derived = self._derived_for(sel) if m == "bootstrapped" else None
            out.append((m, derived.id if derived is not None else None))
        return out

    def _ensure(self, sel: Selection) -> tuple[Any, list[Any]]:
        """Submit missing work; return (scene or None, [best view so far | error string | None per panel]).

        Each panel gets a fast preview fit first and the execution fit afterwards (on its own worker, dropped
        if the selection has moved on by the time it would start).
        """
        st = self.state
        key = sel.scene_key
        if key not in st.scenes:
            self._submit(
                self._sim, ("scene", key), f"simulating test scene {key}", lambda: self._scene(key), lambda s: None
            )
            return None, []
        test = st.scenes[key]
        entry = self.library.get(sel.entry_id)
        if key not in st.costs:  # every entry's selection cost: shown, and it picks the nearest derived entry
            entries = self.library.entries

            def costs() -> dict[str, float]:
                c = compute.selection_costs(entries, test.cloud)
                return {e.id: float(v) for e, v in zip(entries, c, strict=True)}

            self._submit(
                self._score, ("costs", key), "scoring library entries", costs, lambda c: st.costs.__setitem__(key, c)
            )
        out: list[Any] = []
        wanted: set[tuple[Any, ...]] = set()
        for method, derived_id in self._needed(sel):
            if method == "bootstrapped" and derived_id is None:
                made_key = ("halfway", entry.root, key)
                if compute.derived_entries(self.library, entry.root):
                    out.append(None)  # the nearest one is known once the selection costs are in
                elif made_key in st.failed:
                    out.append(f"no derived entry with root {entry.root}: {st.failed[made_key]}")
                else:
                    root = self.library.get(entry.root)
                    self._submit(
                        self._sim,
                        made_key,
                        f"making a derived state of {root.id} halfway to {test.label}",
                        lambda root=root: compute.intermediate_entry(self._world_instance(), root, test),
                        lambda d, k=(entry.root, key): self._made.__setitem__(k, (d, self.library.with_entries([d]))),
                    )
                    out.append(None)
                continue
            derived, library = self._lookup(derived_id) if derived_id else (None, self.library)
            best: Any = None
            qualities = ("execution",) if method == "known" else ("execution", "preview")
            for quality in qualities:
                vkey = ("view", sel.entry_id, key, method, derived_id, quality)
                wanted.add(vkey)
                if vkey in st.views:
                    best = st.views[vkey] if best is None else best
                    continue
                if vkey in st.failed:
                    best = st.failed[vkey] if best is None else best
                    continue
                if best is not None:
                    continue  # the execution fit is there: no preview needed

                def make(
                    method: Any = method, derived: Any = derived, quality: Any = quality, lib: Any = library
                ) -> Any:
                    return compute.warp_view(lib, entry, test, method, derived=derived, quality=quality)

                pool = self._fit if quality == "execution" and method != "known" else self._fast
                label = f"{scene.WARP_LABELS[method]} ({quality}): {entry.id} → {test.label}"
                self._submit(
                    pool,
                    vkey,
                    label,
                    make,
                    lambda v, k=vkey: self._store_view(k, v),
                    wanted=lambda k=vkey: k in self._wanted,
                )
            out.append(best)
        self._wanted = wanted
        return test, out

    def _lookup(self, entry_id: str) -> tuple[Any, Any]:
        """(entry, a library holding it and its root): the app's library or one extended with a made state."""
        for derived, library in self._made.values():
            if derived.id == entry_id:
                return derived, library
        return self.library.get(entry_id), self.library

    def _store_view(self, key: tuple[Any, ...], view: Any) -> None:
        self.state.views[key] = view
        self._done_at[id(view)] = time.perf_counter()

    def _handle_requests(self, sel: Selection) -> None:
        with self.state.lock:
            requests, self._requests = self._requests, []
        waiting = []
        for req in requests:
            if req[0] == "execute" and not self._submit_execute(sel):
                waiting.append(req)
            elif req[0] == "replay" and req[1] is not None:
                self._submit_replay(int(req[1]))
        if waiting:
            with self.state.lock:
                self._requests[:0] = waiting[-1:]

    def _submit_execute(self, sel: Selection) -> bool:
        """Start executing the chosen method's warp; False while its execution fit is still being computed."""
        st = self.state
        drawn_wanted = self._wanted
        test, views = self._ensure(replace(sel, side_by_side=False))
        self._wanted = drawn_wanted | self._wanted  # keep the side-by-side fits alive
        view = views[0] if views else None
        if isinstance(view, str):
            st.set_status("ready", error=f"execute: {view}")
            return True
        if test is None or view is None or view.quality != "execution":
            st.set_status("execute: waiting for the execution fit …")
            return False
        key = ("rollout", view.method, view.chain, test.key, time.monotonic())

        def run() -> Any:
            return compute.execute_view(self._world_instance(), test, view, record_fps=RECORD_FPS)

        def store(rollout: Any) -> None:
            st.set_rollout(rollout)
            st.select("rollout ready", view="rollout")

        self._submit(self._sim, key, f"executing {scene.WARP_LABELS[view.method]} transfer in MuJoCo", run, store)
        return True

    def _submit_replay(self, index: int) -> None:
        from ttviz.app import failures

        st = self.state
        attempt = self.failures[index]
        key = ("replay", index, time.monotonic())

        def run() -> Any:
            return failures.replay(self.run_context, attempt, record_fps=RECORD_FPS)

        def store(result: Any) -> None:
            st.set_rollout(result)
            st.select("replay ready", view="rollout")

        self._submit(self._sim, key, f"replaying failed attempt #{index}", run, store)

    # ---------------------------------------------------------------------------------------------------------
    # the redraw loop

    def _loop(self) -> None:
        period = 1.0 / LOOP_HZ
        shown_status = None
        while not self._stop.is_set():
            tick = time.perf_counter()
            try:
                sel, version = self.state.snapshot()
                view_label = VIEW_REG if sel.view == "registration" else VIEW_ROLLOUT
                if self.gui.view.value != view_label:  # the app switched views itself (a rollout finished)
                    self.gui.view.value = view_label
                if self.library is not None and sel.entry_id is not None:
                    self._handle_requests(sel)
                    if sel.view == "registration":
                        self._maybe_draw_registration(sel, version)
                    elif sel.view == "rollout":
                        self._draw_rollout(sel, version)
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

    def _maybe_draw_registration(self, sel: Selection, version: int) -> None:
        test, views = self._ensure(sel)
        if test is None or any(v is None for v in views):
            return
        signature = (version, sel.scene_key in self.state.costs, *(id(v) for v in views))
        if signature == self._drawn_signature:
            return
        t0 = time.perf_counter()
        entry = self.library.get(sel.entry_id)
        with self.server.atomic():
            self._set_visible(registration=True)
            self._draw_registration(sel, entry, test, views)
            self._update_panel_text(sel, entry, test, views)
        t1 = time.perf_counter()
        fits = [v for v in views if not isinstance(v, str)]
        quality = "preview" if any(v.quality == "preview" for v in fits) else "execution"
        with self.state.lock:
            if self.state.version == version and self._timed != (version, quality):
                self._timed = (version, quality)
                self.state.timings.append(
                    RedrawTiming(
                        self.state.changed_what,
                        quality,
                        (t1 - self.state.changed_at) * 1e3,
                        # fits finished after the change were waited for; cached ones cost nothing
                        max((v.compute_s for v in fits if self._done_at[id(v)] > self.state.changed_at), default=0.0)
                        * 1e3,
                        (t1 - t0) * 1e3,
                    )
                )
        self._drawn_signature = signature
        self.drawn_version = version if quality == "execution" else self.drawn_version
        self.drawn_preview = version

    def _replace(self, store: dict[str, Any], new: dict[str, Any]) -> None:
        for name, handle in store.items():
            if name not in new:
                handle.remove()
        store.clear()
        store.update(new)

    def _set_visible(self, *, registration: bool) -> None:
        for h in self._handles.values():
            h.visible = registration
        for h in self._rollout_handles.values():
            h.visible = not registration
        self._gripper_shown = {}  # both gripper variants are visible now: the next frame picks one

    def _draw_registration(self, sel: Selection, entry: Any, test: Any, views: list[Any]) -> None:
        sc = self.server.scene
        new: dict[str, Any] = {}
        # Side by side, each panel is centred on its own cloud (the demonstration and test ropes lie in
        # different places on the table); alone, everything stays in world coordinates.
        extent = np.maximum(np.ptp(test.cloud, axis=0), np.ptp(entry.cloud, axis=0))
        spacing = (float(extent[0]) + 0.3, float(extent[1]) + 0.3)
        panels: list[tuple[str, Any]] = [("demo", None)] if sel.side_by_side else []
        panels += [
            (v.method if not isinstance(v, str) else m, v) for v, m in zip(views, self._methods(sel), strict=True)
        ]
        offsets = scene.side_by_side_offsets(len(panels), spacing=spacing) if sel.side_by_side else np.zeros((1, 3))
        for (name, view), offset in zip(panels, offsets, strict=True):
            root = f"/reg/{name}"
            cloud = entry.cloud if name == "demo" else test.cloud
            centre = (cloud.min(0) + cloud.max(0)) / 2 if sel.side_by_side else np.zeros(3)
            shift = offset - [centre[0], centre[1], 0.0]
            pos = tuple(shift)
            if name == "demo":
                title = f"(a) demonstration state {entry.id}"
                new[root + "/cloud"] = sc.add_point_cloud(
                    root + "/cloud", entry.cloud, scene.DEMO_RGB, point_size=0.008, position=pos
                )
                grid = scene.grid_around(entry.cloud)
                new[root + "/grid"] = sc.add_line_segments(
                    root + "/grid", grid.segments(), scene.GRID_RGB, thickness=0.0015, position=pos
                )
                self._add_trajectory(new, root, entry.trajectory, pos)
            else:
                letter = {"tps_rpm": "(b)", "known": "(c)", "bootstrapped": "(d)"}[name] if sel.side_by_side else ""
                title = f"{letter} {scene.WARP_LABELS[name]}".strip()
                new[root + "/test"] = sc.add_point_cloud(
                    root + "/test", test.cloud, scene.TEST_RGB, point_size=0.008, position=pos
                )
                if isinstance(view, str):
                    title += f": {view}"
                else:
                    title += " (" + " → ".join(view.chain) + " → test)"
                    if view.chain[-1].endswith("+halfway"):
                        title += " (made in sim)"
                    new[root + "/warped"] = sc.add_point_cloud(
                        root + "/warped", view.warped_cloud, scene.WARPED_RGB, point_size=0.007, position=pos
                    )
                    new[root + "/grid"] = sc.add_line_segments(
                        root + "/grid", view.grid_segments, view.grid_colors, thickness=0.0015, position=pos
                    )
                    self._add_trajectory(new, root, view.trajectory, pos)
                    if not sel.side_by_side:
                        new[root + "/source"] = sc.add_point_cloud(
                            root + "/source", view.source_cloud, scene.DEMO_RGB, point_size=0.007, position=pos
                        )
                    if sel.show_corr:
                        lines = scene.select_correspondences(
                            view.source_cloud if not sel.side_by_side else view.warped_cloud,
                            view.corr_targets,
                            view.corr,
                            threshold=sel.corr_threshold,
                        )
                        if len(lines.pairs):
                            new[root + "/corr"] = sc.add_line_segments(
                                root + "/corr", lines.segments, scene.CORR_RGB, thickness=0.001, position=pos
                            )
            corner = (shift[0] + cloud[:, 0].min(), shift[1] + cloud[:, 1].max() + 0.06, 0.0)
            new[root + "/label"] = sc.add_label(root + "/label", title, position=corner, anchor="bottom-left")
        self._replace(self._handles, new)
        layout = "side by side" if sel.side_by_side else "single"
        if layout != self._layout:
            self._layout = layout
            self._aim_cameras(1.3 if sel.side_by_side else 0.7, look_at=np.zeros(3))

    def _aim_cameras(self, distance: float, *, look_at: np.ndarray) -> None:
        """Point new clients' and every connected client's camera at the scene from the front, above."""
        position = look_at + distance * np.array([0.0, -1.0, 1.1])
        self.server.initial_camera.position = tuple(position)
        self.server.initial_camera.look_at = tuple(look_at)
        for client in self.server.get_clients().values():
            client.camera.position = tuple(position)
            client.camera.look_at = tuple(look_at)

    @staticmethod
    def _methods(sel: Selection) -> tuple[Any, ...]:
        return scene.WARP_METHODS if sel.side_by_side else (sel.method,)

    def _add_trajectory(self, new: dict[str, Any], root: str, traj: Any, pos: tuple[float, ...]) -> None:
        sc = self.server.scene
        for g in GRIPPERS:
            gt = traj.gripper(g)
            name = f"{root}/traj_{g}"
            new[name] = sc.add_line_segments(
                name, scene.polyline_segments(gt.positions), scene.GRIPPER_RGB[g], thickness=0.003, position=pos
            )
            closed = gt.closed.astype(int)
            grasp = np.flatnonzero(np.diff(closed) == 1) + 1
            release = np.flatnonzero(np.diff(closed) == -1) + 1
            marks = np.concatenate([gt.positions[grasp], gt.positions[release]])
            if len(marks):
                colors = np.concatenate(
                    [
                        scene.solid_colors(len(grasp), scene.EVENT_RGB["grasp"]),
                        scene.solid_colors(len(release), scene.EVENT_RGB["release"]),
                    ]
                )
                new[name + "_events"] = sc.add_point_cloud(
                    name + "_events", marks, colors, point_size=0.02, point_shape="circle", position=pos
                )

    def _update_panel_text(self, sel: Selection, entry: Any, test: Any, views: list[Any]) -> None:
        chain = compute.chain_of(self.library, entry.id)
        self.gui.chain.content = "chain: " + " → ".join(chain) + f"  \ntest: {test.label}, {len(test.cloud)} points"
        lines = []
        for v in views:
            if isinstance(v, str):
                lines.append(f"- {v}")
            else:
                cost = f"{v.cost:.4g}" if v.cost is not None else "n/a (no registration)"
                lines.append(
                    f"- {scene.WARP_LABELS[v.method]}: registration cost {cost}, fit {v.compute_s * 1e3:.0f} ms"
                )
        costs = self.state.costs.get(sel.scene_key)
        if costs is not None:
            rank = 1 + sum(c < costs[entry.id] for c in costs.values())
            lines.append(f"- selection cost of {entry.id}: {costs[entry.id]:.4g} (rank {rank} of {len(costs)})")
        self.gui.cost.content = "\n".join(lines)
        candidates = compute.derived_entries(self.library, entry.root)
        options = (NEAREST, *[e.id for e in candidates])
        if tuple(self.gui.derived.options) != options:
            self.gui.derived.options = options

    # ---- rollout

    def _draw_rollout(self, sel: Selection, version: int) -> None:
        st = self.state
        with st.lock:
            rollout, rv, frame, playing = st.rollout, st.rollout_version, st.frame, st.playing
        if rollout is None:
            if version != self._rollout_view_version:
                with self.server.atomic():
                    self._set_visible(registration=False)
                self.gui.verdict.content = "no rollout yet: press *Execute transfer*"
                self._rollout_view_version = version
            return
        now = time.perf_counter()
        if playing:
            if self._play_clock is None:
                self._play_clock = now - float(rollout.times[frame] - rollout.times[0]) / st.speed
            t = rollout.times[0] + (now - self._play_clock) * st.speed
            new_frame = scene.frame_at_time(rollout.times, t)
            with st.lock:
                st.frame = new_frame
                if new_frame >= len(rollout.times) - 1:
                    st.playing = False
            frame = new_frame
        else:
            self._play_clock = None
        if (rv, frame) == self.drawn_rollout and version == self._rollout_view_version:
            return
        t0 = time.perf_counter()
        built = rv != self.drawn_rollout[0]
        with self.server.atomic():
            if built:
                self._build_rollout(rollout)
            if built or version != self._rollout_view_version:
                self._set_visible(registration=False)
            self._show_frame(rollout, frame)
        t1 = time.perf_counter()
        if not built:
            self.frame_draw_ms.append((t1 - t0) * 1e3)
        if playing:
            self._playback.append((t1, frame))
            st.frames_drawn += 1
        self.drawn_rollout = (rv, frame)
        self._rollout_view_version = version

    def _build_rollout(self, rollout: Any) -> None:
        sc = self.server.scene
        new: dict[str, Any] = {}
        if self._layout != "rollout":
            self._layout = "rollout"
            self._aim_cameras(0.7, look_at=np.zeros(3))
        nodes = rollout.rope_nodes[0]
        seg = float(np.median(np.linalg.norm(np.diff(nodes, axis=0), axis=1)))
        self._mesh_length = seg
        inst = scene.capsule_instances(nodes, mesh_length=seg)
        self._rope_scales = inst.scales
        new["/rollout/rope"] = sc.add_batched_meshes_trimesh(
            "/rollout/rope",
            scene.capsule_mesh(radius=0.008, length=seg),
            inst.wxyzs,
            inst.positions,
            batched_scales=inst.scales,
            lod="off",
            cast_shadow=False,
            receive_shadow=False,
        )
        new["/rollout/start"] = sc.add_line_segments(
            "/rollout/start", scene.polyline_segments(nodes), (180, 180, 180), thickness=0.002
        )
        for g in GRIPPERS:
            for kind, opening in (("open", 1.0), ("closed", 0.0)):
                name = f"/rollout/{g}_{kind}"
                # No shadows: with software WebGL they cost most of a frame.
                new[name] = sc.add_mesh_trimesh(
                    name,
                    scene.gripper_mesh(rgb=scene.GRIPPER_RGB[g], opening=opening),
                    cast_shadow=False,
                    receive_shadow=False,
                )
            path = rollout.T_world_tool[g][:, :3, 3]
            new[f"/rollout/{g}_path"] = sc.add_line_segments(
                f"/rollout/{g}_path", scene.polyline_segments(path), scene.GRIPPER_RGB[g], thickness=0.0015
            )
        for i, ev in enumerate(rollout.events):
            f = scene.frame_at_time(rollout.times, float(ev.time))
            p = rollout.T_world_tool[ev.gripper][f, :3, 3]
            name = f"/rollout/event_{i}"
            new[name] = sc.add_point_cloud(
                name, p[None], scene.EVENT_RGB.get(ev.kind, (0, 0, 0)), point_size=0.015, point_shape="circle"
            )
            new[name + "_label"] = sc.add_label(
                name + "_label",
                f"{ev.kind} ({ev.gripper}) t={ev.time:.1f}s",
                position=(float(p[0]), float(p[1]), float(p[2]) + 0.03),
            )
        new["/rollout/table"] = sc.add_line_segments(
            "/rollout/table", scene.table_grid_segments(), (200, 200, 200), thickness=1.0, thickness_units="screen"
        )
        self._replace(self._rollout_handles, new)
        n = len(rollout.times)
        self.gui.frame.max = max(n - 1, 1)
        verdict = "**knot** (overhand)" if rollout.knot else "**no knot**"
        ev = ", ".join(f"{e.kind} {e.gripper} {e.time:.1f} s" for e in rollout.events) or "none"
        self.gui.verdict.content = (
            f"{rollout.label}  \nverdict: {verdict}, {rollout.crossings} crossings, status {rollout.status}  \n"
            f"events: {ev}  \n{n} frames, {rollout.times[-1] - rollout.times[0]:.1f} s simulated "
            f"in {rollout.wall_s:.1f} s"
        )

    def _show_frame(self, rollout: Any, frame: int) -> None:
        h = self._rollout_handles
        inst = scene.capsule_instances(rollout.rope_nodes[frame], mesh_length=self._mesh_length)
        rope = h["/rollout/rope"]
        rope.batched_positions = inst.positions
        rope.batched_wxyzs = inst.wxyzs
        # Send only what changed: every property update costs the browser a re-render of that node.
        if np.abs(inst.scales - self._rope_scales).max() > 1e-3:
            rope.batched_scales = inst.scales
            self._rope_scales = inst.scales
        for g in GRIPPERS:
            wxyz, pos = scene.pose_wxyz_position(rollout.T_world_tool[g][frame])
            shown = "closed" if rollout.opening[g][frame] < 0.5 else "open"
            m = h[f"/rollout/{g}_{shown}"]
            m.wxyz, m.position = wxyz, pos
            if self._gripper_shown.get(g) != shown:
                m.visible = True
                h[f"/rollout/{g}_{'open' if shown == 'closed' else 'closed'}"].visible = False
                self._gripper_shown[g] = shown
        if self.gui.frame.value != frame:
            self.gui.frame.value = frame

    # ---------------------------------------------------------------------------------------------------------
    # measurement

    def playback_fps(self) -> float:
        """Frames drawn per second over the last playback (distinct frames shown)."""
        pts = self._playback
        if len(pts) < 2:
            return 0.0
        return (len(pts) - 1) / (pts[-1][0] - pts[0][0])


def _measure(app: App) -> dict[str, Any]:
    """Drive the app without a browser: selection changes (each waited for until its execution fits are drawn),
    then a rollout executed and played back at real time. Returns the timings (ms) as one JSON-able dict."""
    st = app.state
    if app.library is None:
        raise TtvizError(f"measure: no library to measure with ({st.error})")
    entries = [e.id for e in app.library.entries]
    plan: list[tuple[str, dict[str, Any]]] = [("method", {"method": "known"}), ("method", {"method": "tps_rpm"})]
    plan += [("entry", {"entry_id": e}) for e in entries[1:4]] + [("entry", {"entry_id": entries[0]})]
    plan += [("threshold", {"corr_threshold": 0.5}), ("correspondences", {"show_corr": False})]
    plan += [("side by side", {"side_by_side": True}), ("side by side", {"side_by_side": False})]
    n_tasks = len(app.tasks) if app.tasks is not None else 0
    plan += [("scene", {"scene_key": ("task", i)}) for i in range(1, min(n_tasks, 3))]
    if not app.wait_drawn(timeout=120):
        raise TtvizError(f"measure: the first view did not draw in 120 s ({st.error})")
    changes = []
    for what, change in plan:
        n_before = len(st.timings)
        st.select(what, **change)
        if not app.wait_drawn(timeout=120):
            raise TtvizError(f"measure: redraw after {what} did not finish in 120 s ({st.error})")
        got = st.timings[n_before:]
        changes.append(
            {
                "what": what,
                "first_ms": got[0].total_ms,
                "final_ms": got[-1].total_ms,
                "draw_ms": max(t.draw_ms for t in got),
                "first_quality": got[0].quality,
            }
        )
    st.select("method", method="tps_rpm")
    app.wait_drawn(timeout=120)
    app._request("execute")
    end = time.monotonic() + 300
    while st.rollout is None and time.monotonic() < end:
        time.sleep(0.05)
    if st.rollout is None:
        raise TtvizError(f"measure: rollout did not finish ({st.error})")
    while app.drawn_rollout[0] != st.rollout_version and time.monotonic() < end:
        time.sleep(0.05)
    st.toggle_play()
    while st.playing and time.monotonic() < end:
        time.sleep(0.05)
    reg = [c for c in changes if c["what"] != "scene"]
    scenes = [c for c in changes if c["what"] == "scene"]
    return {
        "changes": changes,
        "registration_first_draw_ms_max": max(c["first_ms"] for c in reg),
        "registration_final_draw_ms_max": max(c["final_ms"] for c in reg),
        "scene_change_first_draw_ms_max": max((c["first_ms"] for c in scenes), default=None),
        "viser_draw_ms_max": max(c["draw_ms"] for c in changes),
        "rollout_frames": len(st.rollout.times),
        "rollout_sim_s": float(st.rollout.times[-1] - st.rollout.times[0]),
        "rollout_compute_s": st.rollout.wall_s,
        "playback_fps": app.playback_fps(),
        "record_fps": RECORD_FPS,
        "frame_draw_ms_median": float(np.median(app.frame_draw_ms)),
        "frame_draw_ms_max": float(np.max(app.frame_draw_ms)),
    }


def main(config: ViewConfig) -> int:
    app = App(config).start()
    print(f"ttviz view: serving on {app.url}", flush=True)
    try:
        if config.measure:
            print(json.dumps(_measure(app), indent=1))
            return 0
        while True:
            time.sleep(3600)
    finally:
        app.stop()


__all__ = ["App", "main"]
