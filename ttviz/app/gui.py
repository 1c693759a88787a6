"""The GUI panel: every control built in one place, each with its callback beside it, every handle in `Gui`.

Callbacks only change the `AppState` (a selection, a request, the playback frame); the redraw loop does the rest.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import viser

from ttviz import warp_grid
from ttviz.app import scans, scene, timeline
from ttviz.app.data import AppData
from ttviz.app.state import AppState, Execute, OpenRecording, PlayStep, Replay, SceneKey, Selection, ViewName

if TYPE_CHECKING:
    from ttviz.app.failures import FailedAttempt
    from ttviz.library import Library, LibraryEntry

METHOD_BY_LABEL = {label: method for method, label in scene.WARP_LABELS.items()}
NEAREST = "nearest derived entry"
NONE_LEFT = "(none)"
SCENE_TASK, SCENE_SEED = "task set", "fresh state (seed)"
VIEWS: dict[str, ViewName] = {"registration": "registration", "rollout": "rollout", "failure step": "step"}
VIEW_LABELS = {view: label for label, view in VIEWS.items()}
ANY = "(any)"
REPLAY_LABEL = "Replay attempt"


@dataclass(frozen=True)
class Gui:
    """The handles the redraw loop writes to (status lines, the panel texts, the frame slider, ...)."""

    status: viser.GuiMarkdownHandle
    error: viser.GuiMarkdownHandle
    view: viser.GuiDropdownHandle[str]
    legend: viser.GuiHtmlHandle
    chain: viser.GuiMarkdownHandle
    method: viser.GuiDropdownHandle[str]
    side_by_side: viser.GuiCheckboxHandle
    derived: viser.GuiDropdownHandle[str]
    threshold: viser.GuiSliderHandle[float]
    cost: viser.GuiMarkdownHandle
    playback: tuple[viser.GuiButtonHandle, viser.GuiButtonHandle, viser.GuiButtonHandle]  # play, step back, forward
    frame: viser.GuiSliderHandle[int]
    verdict: viser.GuiMarkdownHandle
    jump: viser.GuiDropdownHandle[str]
    events: viser.GuiMarkdownHandle
    outcome: viser.GuiMarkdownHandle
    diagram: viser.GuiImageHandle
    failures_count: viser.GuiMarkdownHandle
    attempt: viser.GuiDropdownHandle[str]
    why: viser.GuiMarkdownHandle
    replay: viser.GuiButtonHandle
    step: viser.GuiSliderHandle[int]
    show_step: viser.GuiButtonHandle
    shown: viser.GuiDropdownHandle[str]
    play_step: viser.GuiButtonHandle
    step_info: viser.GuiMarkdownHandle
    open_rrd: viser.GuiButtonHandle
    recording: viser.GuiMarkdownHandle


@dataclass(frozen=True)
class WarpControls:
    """Which of the Warp panel's controls act on what is shown (the loop disables the others): the method and
    Fig. 4 not in the failure step view (it shows the attempt's own warp of the step, alone); the bootstrap entry
    only where a bootstrapped warp is drawn or executed, and a derived entry can be picked; the weight threshold
    only while correspondence lines are drawn."""

    method: bool
    side_by_side: bool
    derived: bool
    threshold: bool


def warp_controls(sel: Selection, *, derived_choices: bool) -> WarpControls:
    """The Warp controls that can act for `sel`; derived_choices: the entry has derived entries to pick from."""
    registration = sel.view != "step"
    bootstrapped = sel.method == "bootstrapped" or (sel.side_by_side and sel.view == "registration")
    return WarpControls(
        method=registration,
        side_by_side=registration,
        derived=registration and bootstrapped and derived_choices,
        threshold=sel.show_corr,
    )


def attempt_label(index: int, attempt: FailedAttempt) -> str:
    return f"#{index} · {attempt.label}"


def attempt_index(label: str) -> int | None:
    """The failure index of an `attempt_label`, None for the placeholder."""
    return int(label[1:].split(" ", 1)[0]) if label.startswith("#") else None


def shown_label(entry: str, cost: float, *, chosen: bool) -> str:
    """An option of "Warp shown": the chosen entry or a runner-up, with its selection cost."""
    return f"{entry} · {'chosen' if chosen else 'runner-up'} · cost {cost:.3g}"


def shown_entry(label: str) -> str:
    return label.split(" · ", 1)[0]


def entry_label(library: Library, entry: LibraryEntry) -> str:
    """`id · step · original` or `id · step · derived ← parent ← … ← root`."""
    if entry.is_original:
        kind = "original"
    else:
        kind = "derived ← " + " ← ".join(reversed(library.chain(entry.id)[:-1]))
    return f"{entry.id} · step {entry.step} · {kind}"


def legend_html(view: ViewName) -> str:
    """What each colour of `view` means, as swatches; a registration (and a failure step, which is one) shows the
    grid's colour scale (`ttviz.warp_grid.GRID_SCALE`)."""
    if view in ("registration", "step"):
        items = [
            (scene.DEMO_RGB, "demonstration cloud"),
            (scene.TEST_RGB, "test cloud"),
            (scene.WARPED_RGB, "warped demonstration"),
            (scene.CORR_RGB, "correspondences"),
        ]
        stops = ", ".join(f"rgb{tuple(int(c) for c in rgb)} {100 * i / (len(warp_grid.GRID_SCALE) - 1):.0f}%"
                          for i, (_, rgb) in enumerate(warp_grid.GRID_SCALE))  # fmt: skip
        ticks = "".join(
            f'<span style="flex:1;text-align:{a}">{v:g}×</span>'
            for (v, _), a in zip(warp_grid.GRID_SCALE, ("left", "center", "right"), strict=False)
        )
        grid = (
            'warped grid: largest stretch (or squeeze) of a length<div style="height:8px;margin-top:2px;'
            f'background:linear-gradient(to right, {stops})"></div><div style="display:flex">{ticks}</div>'
        )
    else:
        items = [(scene.ROPE_RGB, "rope")]
        grid = "marks: the current event"
    items += [(scene.GRIPPER_RGB[g], f"{g} gripper") for g in ("left", "right")]
    items += [(scene.EVENT_RGB[k], k) for k in ("grasp", "release", "misgrasp", "slip")]
    if view != "registration":
        items.append((scene.EVENT_RGB["fault"], "fault (where the simulator stopped)"))
    swatches = "".join(
        f'<span style="white-space:nowrap;margin-right:8px"><span style="display:inline-block;width:10px;'
        f'height:10px;background:rgb{rgb};margin-right:3px"></span>{text}</span> '
        for rgb, text in items
    )
    return f'<div style="font-size:0.8em;line-height:1.5;padding:0 0.5em">{swatches}<br>{grid}</div>'


def build_gui(server: viser.ViserServer, st: AppState, data: AppData) -> Gui:
    """Add every control to `server`'s panel; callbacks write to `st` only."""
    g = server.gui
    status = g.add_markdown("**status:** starting")
    error = g.add_markdown("")
    view = g.add_dropdown("View", tuple(VIEWS), initial_value="registration")
    view.on_update(lambda _: st.select("view", view=VIEWS[view.value]))
    camera = g.add_dropdown("Camera", scene.CAMERA_PRESETS, initial_value="top")
    camera.on_update(lambda _: st.select("camera", camera=scene.CAMERA_PRESETS[camera.options.index(camera.value)]))
    legend = g.add_html(legend_html("registration"))

    with g.add_folder("Scene"):
        library = data.library
        entries = library.entries if library is not None else ()
        entry_ids = {entry_label(library, e): e.id for e in entries} if library is not None else {}
        labels = tuple(entry_ids) or (NONE_LEFT,)
        entry = g.add_dropdown("Library entry", labels, initial_value=labels[0])
        entry.on_update(lambda _: st.select("entry", entry_id=entry_ids.get(entry.value), derived_id=None))
        chain = g.add_markdown("")

        tasks = data.tasks
        source = g.add_dropdown(
            "Test scene", (SCENE_TASK, SCENE_SEED), initial_value=SCENE_TASK if tasks else SCENE_SEED
        )
        n_tasks = len(tasks) if tasks is not None else 1
        task_index = g.add_slider("Task index", 0, max(n_tasks - 1, 1), 1, 0, disabled=tasks is None)
        run_seed = g.add_number(
            "Run seed",
            data.run_seed,
            min=0,
            step=1,
            hint="task i as evaluation attempt i of a run with this seed saw it",
        )
        seed = g.add_number("Seed", 0, min=0, step=1, hint="a fresh state's seed")

        scan_keys: dict[str, SceneKey] = {}  # the dropdown's scan options
        scans.add_scan_controls(g, st, source, scan_keys)
        if data.scan is not None:
            scans.add_scan(st, source, scan_keys, data.scan)

        def scene_key() -> SceneKey:
            if source.value in scan_keys:
                return scan_keys[source.value]
            if source.value == SCENE_TASK and tasks is not None:
                return ("task", int(task_index.value), int(run_seed.value))
            return ("seed", int(seed.value))

        for control in (source, task_index, run_seed, seed):
            control.on_update(lambda _: st.select("scene", scene_key=scene_key()))

    with g.add_folder("Warp"):
        method = g.add_dropdown("Warp method", tuple(METHOD_BY_LABEL), initial_value="TPS-RPM")
        method.on_update(lambda _: st.select("method", method=METHOD_BY_LABEL[method.value]))
        side_by_side = g.add_checkbox("Side by side (Fig. 4)", False)
        side_by_side.on_update(lambda _: st.select("side by side", side_by_side=bool(side_by_side.value)))
        derived = g.add_dropdown("Bootstrap from", (NEAREST,), initial_value=NEAREST, disabled=True)
        derived.on_update(
            lambda _: st.select("bootstrap entry", derived_id=None if derived.value == NEAREST else derived.value)
        )
        show_corr = g.add_checkbox("Correspondence lines", True)
        show_corr.on_update(lambda _: st.select("correspondences", show_corr=bool(show_corr.value)))
        threshold = g.add_slider("Weight threshold", 0.0, 1.0, 0.05, 0.2)
        threshold.on_update(lambda _: st.select("threshold", corr_threshold=float(threshold.value)))
        cost = g.add_markdown("")

    with g.add_folder("Rollout"):
        execute = g.add_button("Execute transfer", hint="run the warped trajectory in MuJoCo")
        execute.on_click(lambda _: st.request(Execute()))
        # Playback controls act on a rollout: disabled until there is one (the loop keeps them in step).
        play = g.add_button("Play / pause", disabled=True)
        play.on_click(lambda _: st.toggle_play())
        step_back = g.add_button("Step back", disabled=True)
        step_back.on_click(lambda _: st.step(-1))
        step_forward = g.add_button("Step forward", disabled=True)
        step_forward.on_click(lambda _: st.step(+1))
        frame = g.add_slider("Frame", 0, 1, 1, 0, disabled=True)

        @frame.on_update
        def _(event: viser.GuiEvent[viser.GuiSliderHandle[int]]) -> None:
            if event.client is not None:  # the loop moves the slider during playback; only a user pauses it
                with st.lock:
                    st.playing = False
                    st.set_frame(int(frame.value))

        # Enabled without a rollout too: it sets the speed the next playback starts at.
        speed = g.add_slider("Speed", 0.1, 4.0, 0.1, 1.0, hint="playback speed, × simulated time")

        @speed.on_update
        def _(_: object) -> None:
            with st.lock:
                st.speed = float(speed.value)

        verdict = g.add_markdown("no rollout yet")
        jump = g.add_dropdown(
            "Jump to event", ("(no events)",), disabled=True, hint="grasp, release, slip, misgrasp, fault"
        )

        @jump.on_update
        def _(event: viser.GuiEvent[viser.GuiDropdownHandle[str]]) -> None:
            if event.client is None:
                return
            with st.lock:
                rollout = st.rollout
                lines = timeline.timeline(rollout.events) if rollout is not None else ()
                if rollout is None or jump.value not in jump.options or not lines:
                    return
                line = lines[list(jump.options).index(jump.value)]
                st.playing = False
                st.set_frame(scene.frame_of_event(rollout.times, line.start))

        events = g.add_markdown("")
        outcome = g.add_markdown("")
        diagram = g.add_image(np.full((8, 8, 3), 255, np.uint8), label="crossing diagram", visible=False)

    # With a run, its failures are what a user opened it for: their folder comes first, under the legend (a new
    # user reads why the first one failed without scrolling past the Scene, Warp and Rollout panels).
    with g.add_folder("Failed transfers", visible=data.run is not None, order=legend.order + 0.5):
        found = data.failures
        failures_count = g.add_markdown("")
        filters = {
            "cause": ("Cause", sorted({f.cause for f in found})),
            "variant": ("Variant", sorted({f.record.variant for f in found})),
            "snapshot": ("Snapshot", sorted({f.snapshot_label for f in found})),
            "set": ("Set", sorted({f.set_label for f in found})),
        }
        for field_name, (label, values) in filters.items():
            dropdown = g.add_dropdown(label, (ANY, *values), initial_value=ANY)

            def on_filter(_: object, name: str = field_name, d: viser.GuiDropdownHandle[str] = dropdown) -> None:
                st.set_filter(**{name: None if d.value == ANY else d.value})

            dropdown.on_update(on_filter)
        attempt = g.add_dropdown("Attempt", (NONE_LEFT,), initial_value=NONE_LEFT)

        @attempt.on_update
        def _(_: object) -> None:
            index = attempt_index(attempt.value)
            if index is not None:
                st.select("attempt", attempt=index, step=0)

        why = g.add_markdown("")
        replay = g.add_button(REPLAY_LABEL, disabled=True, hint="re-run it exactly and play it whole")

        @replay.on_click
        def _(_: object) -> None:
            if st.selection.attempt is not None:
                st.request(Replay(st.selection.attempt))

        step = g.add_slider("Step", 0, 1, 1, 0, disabled=True)

        @step.on_update
        def _(event: viser.GuiEvent[viser.GuiSliderHandle[int]]) -> None:
            if event.client is not None:
                st.select("step", step=int(step.value))

        show_step = g.add_button("Show step registration", disabled=True, hint="the step as the attempt saw it")
        show_step.on_click(lambda _: st.select("show step", view="step"))
        shown = g.add_dropdown("Warp shown", (NONE_LEFT,), disabled=True, hint="the chosen entry or a runner-up")

        @shown.on_update
        def _(event: viser.GuiEvent[viser.GuiDropdownHandle[str]]) -> None:
            if event.client is not None and shown.value in shown.options:
                runner_up = list(shown.options).index(shown.value) > 0  # the first option is the chosen entry
                st.select("runner-up", view="step", shown=shown_entry(shown.value) if runner_up else None)

        play_step = g.add_button("Play step beside demonstration", disabled=True)

        @play_step.on_click
        def _(_: object) -> None:
            sel = st.selection
            if sel.attempt is not None:
                st.request(PlayStep(sel.attempt, sel.step))

        step_info = g.add_markdown("")
        open_rrd = g.add_button("Open in Rerun", disabled=True, hint="the attempt's .rrd in the Rerun viewer")

        @open_rrd.on_click
        def _(_: object) -> None:
            if st.selection.attempt is not None:
                st.request(OpenRecording(st.selection.attempt))

        recording = g.add_markdown("")

    return Gui(
        status,
        error,
        view,
        legend,
        chain,
        method,
        side_by_side,
        derived,
        threshold,
        cost,
        (play, step_back, step_forward),
        frame,
        verdict,
        jump,
        events,
        outcome,
        diagram,
        failures_count,
        attempt,
        why,
        replay,
        step,
        show_step,
        shown,
        play_step,
        step_info,
        open_rrd,
        recording,
    )
