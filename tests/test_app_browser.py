"""The inspection app end to end: its computations on a tiny library, and a real browser driving its GUI.

The browser test runs Debian Chromium through Playwright (WebGL through SwiftShader) against the app started in
this process, and checks both what the page shows (a non-blank 3-D canvas with the clouds' colours) and that
clicking the viser controls changed the server-side state.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import signal
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from ttviz.errors import InvalidInputError
from ttviz.geometry import make_pose, resample_polyline, rot_z
from ttviz.trajectory import GripperTrajectory, Trajectory

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def _rope(kind: str, n: int = 51) -> np.ndarray:
    s = np.linspace(0.0, 1.0, 200)
    y = {
        "straight": 0.0 * s,
        "bent": 0.12 * np.sin(np.pi * s),
        "wave": -0.1 * np.sin(2 * np.pi * s),
        "bent2": 0.15 * np.sin(np.pi * s) + 0.05 * s,
    }[kind]
    return resample_polyline(np.stack([s - 0.5, y, np.full_like(s, 0.008)], axis=1), n)


def _grab_and_drag(nodes: np.ndarray, vertex: int, shift: tuple[float, float, float]) -> Trajectory:
    """Left gripper grasps `vertex` from above (fingers across the rope), drags it by `shift`, lets go."""
    R = rot_z(np.pi / 2) @ np.diag([1.0, -1.0, -1.0])
    p = nodes[vertex].copy()
    p[2] = 0.008
    q = p + np.asarray(shift)
    up = np.array([0.0, 0.0, 0.08])
    left = np.array([make_pose(R, x) for x in (p + up, p, p, q + up / 2, q, q, q + up)])
    parked = make_pose(np.diag([1.0, -1.0, -1.0]), np.array([0.6, 0.0, 0.3]))
    return Trajectory(
        GripperTrajectory(left, np.array([1, 1, 0, 0, 0, 1, 1.0])),
        GripperTrajectory(np.repeat(parked[None], 7, axis=0), np.ones(7)),
    )


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two originals and one derived entry (with its correspondence to the root), and a two-state task set."""
    from ttviz.app.compute import single_thread_blas
    from ttviz.engine.transfer import normalise_rows, warp_trajectory
    from ttviz.library import Demonstration, Library, LibraryEntry, save_library
    from ttviz.registration import SELECTION, tps_rpm_bij
    from ttviz.sim import RopeWorld
    from ttviz.tasks import TaskSet, save_tasks

    root = tmp_path_factory.mktemp("app")
    single_thread_blas()  # as the app does: threaded OpenBLAS on a busy machine is many times slower
    world = RopeWorld()

    def observe(nodes: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        world.reset(nodes)
        world.move_grippers_away()
        (cloud,), counts = world.observe_cells(np.random.default_rng(seed), 1)
        return world.rope_nodes(), cloud, counts

    n0, c0, k0 = observe(_rope("straight"), 0)
    n1, c1, k1 = observe(_rope("wave"), 1)
    nb, cb, kb = observe(_rope("bent"), 2)
    t0 = _grab_and_drag(n0, len(n0) * 4 // 5, (-0.1, 0.15, 0.0))
    reg = tps_rpm_bij(c0, cb, settings=SELECTION)
    t1 = _grab_and_drag(n1, len(n1) // 5, (0.1, -0.1, 0.0))
    entries = (  # with their cells' counts, as the default two-sided cell weights need
        LibraryEntry("d0-s0", 0, None, "d0-s0", c0, n0, t0, cell_counts=k0),
        LibraryEntry("d1-s0", 0, None, "d1-s0", c1, n1, t1, cell_counts=k1),
        LibraryEntry(
            "d0-s0+a0", 0, "d0-s0", "d0-s0", cb, nb, warp_trajectory(reg.f, t0), normalise_rows(reg.corr),
            cell_counts=kb,
        ),
    )  # fmt: skip
    demos = (
        Demonstration("d0", _rope("straight"), ("d0-s0",)),
        Demonstration("d1", _rope("wave"), ("d1-s0",)),
    )
    save_library(Library(entries, demos, {"command": "test fixture"}), root / "lib")
    tasks = TaskSet(
        np.stack([_rope("bent2"), _rope("wave")[::-1]]),
        np.array([11, 12], dtype=np.uint64),
        np.array([0, 1]),
        np.zeros(2),
        np.ones(2, dtype=np.int64),
        {"command": "test fixture"},
    )
    save_tasks(tasks, root / "tasks.zip")
    (root / "bad_lib").mkdir()
    (root / "bad_lib" / "manifest.json").write_text("{ not json")
    return {"library": root / "lib", "tasks": root / "tasks.zip", "bad_library": root / "bad_lib"}


@pytest.fixture(scope="module")
def run_dir(data: dict[str, Path]) -> Path:
    """A run directory holding one failed baseline evaluation attempt on task 0 (config.json + results.jsonl)."""
    from ttviz.engine.attempt import AttemptIdentity, run_attempt
    from ttviz.engine.presets import BASELINE
    from ttviz.engine.records import eval_key
    from ttviz.engine.rerun_log import AttemptRecorder
    from ttviz.engine.rundir import RunDir, file_digest
    from ttviz.library import load_library
    from ttviz.sim import RopeWorld
    from ttviz.tasks import load_tasks

    lib, tasks = load_library(data["library"]), load_tasks(data["tasks"])
    identity = AttemptIdentity(eval_key("baseline", None, None, 0), "eval", "baseline", None, None, 0, "tasks", 0)
    record = run_attempt(
        RopeWorld(), lib, tasks.initial_nodes[0], BASELINE, (0, 1, 0, 0), identity=identity, max_steps=1,
        record_fps=10.0,
    )  # fmt: skip
    assert not record.success
    run = data["library"].parent / "run"
    run.mkdir()
    config = {"library_digest": file_digest(data["library"]), "tasks": {"tasks.zip": file_digest(data["tasks"])}}
    (run / "config.json").write_text(json.dumps(config))
    (run / "results.jsonl").write_text(record.to_line() + "\n" + '{"key": "interrupted app')  # a torn last line
    recorder = AttemptRecorder()  # its recording and its unit's, as the runner writes them
    recorder.write(RunDir(run).rrd(record.key), "run/eval/baseline", record,
                   entry_cloud=lambda i: lib.get(i).cloud, running_success_rate=0.0)  # fmt: skip
    recorder.close()
    return run


def test_failed_attempts_are_listed_and_replayed_exactly(data: dict[str, Path], run_dir: Path) -> None:
    from ttviz.app import failures
    from ttviz.errors import FileFormatError

    before = (run_dir / "results.jsonl").read_bytes()
    ctx = failures.load_run(run_dir, library_path=data["library"], tasks_dir=data["tasks"].parent)
    assert (run_dir / "results.jsonl").read_bytes() == before  # read-only: the torn line is skipped, not cut
    assert [f.key for f in ctx.failures] == ["eval/baseline/e0000"]
    failed = ctx.failures[0]
    assert failed.kind.startswith("no_knot") and failed.kind == failures.failure_kind(failed.record)
    assert failed.cause == "no_knot" and failed.set_label == "baseline" and failed.snapshot_label == "base library"
    assert ctx.skipped == ()  # the torn last line is an interrupted append, not a malformed record
    assert failures.filter_failures(ctx.failures, cause="no_knot", set="baseline", snapshot="base library") == (0,)
    assert failures.filter_failures(ctx.failures, cause="sim_fault") == ()
    assert failures.filter_failures(ctx.failures, variant="iterated") == ()
    rep = failures.replay(ctx, 0, record_fps=20.0)
    rollout = rep.rollout
    assert not rollout.knot and rollout.status == failed.kind and rollout.diagram is not None
    assert len(rollout.times) == len(rollout.rope_nodes) > 5 and np.all(np.diff(rollout.times) > 0)
    step = failed.record.steps[0]
    assert sorted(e.kind for e in rollout.events) == sorted(e.kind for e in step.grasps + step.slips)
    # The step as the attempt saw it: its own observation noise, not the task set's.
    scene = failures.step_scene(rep, 0)
    assert scene.cloud.shape == (failed.record.steps[0].n_cloud, 3)
    np.testing.assert_array_equal(scene.cloud, rep.record.payload[0].cloud)
    played = failures.step_rollout(rep, 0)
    assert len(played.times) == len(rep.record.payload[0].frames.times) and played.beside is None
    assert (rollout.attempt, played.attempt, played.step) == (0, 0, 0) and rollout.fault is None  # it has none
    # Inputs other than the run's are refused (the replay could not be exact).
    other = failures.load_run(run_dir, library_path=data["bad_library"], tasks_dir=data["tasks"].parent)
    with pytest.raises(FileFormatError, match="digest"):
        failures.replay(other, 0, record_fps=20.0)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(**kwargs: object):
    from ttviz.app.app import App
    from ttviz.app.config import ViewConfig

    return App(ViewConfig(port=_free_port(), **kwargs)).start()  # type: ignore[arg-type]


def test_views_of_the_three_methods(data: dict[str, Path]) -> None:
    from ttviz.app import compute, scenes
    from ttviz.library import load_library
    from ttviz.sim import RopeWorld
    from ttviz.tasks import load_tasks

    lib, tasks = load_library(data["library"]), load_tasks(data["tasks"])
    test = scenes.task_scene(RopeWorld(), tasks, 0, run_seed=0)
    entry = lib.get("d0-s0")
    known = compute.registration_view(lib, entry, test, "known")
    # True correspondences: the warped demo cloud lands on the test rope (within its radius plus the fit's slack).
    from ttviz.geometry import arc_fractions, point_at_fraction

    on_rope = point_at_fraction(test.nodes, arc_fractions(known.warped_cloud, test.nodes))
    assert np.median(np.linalg.norm(known.warped_cloud - on_rope, axis=1)) < 0.01
    assert known.quality == "execution" and known.chain == ("d0-s0",)
    preview = compute.registration_view(lib, entry, test, "tps_rpm", quality="preview")
    assert (
        preview.quality == "preview"
        and preview.cost is not None
        and preview.corr.shape
        == (
            len(entry.cloud),
            len(test.cloud),
        )
    )
    boot = compute.bootstrapped_view(lib, lib.get("d0-s0+a0"), test, quality="preview")
    assert boot.chain == ("d0-s0", "d0-s0+a0")
    np.testing.assert_array_equal(boot.source_cloud, entry.cloud)  # drawn from the root state
    # The warped grid is the grid pushed through the iterated warp, sample for sample.
    np.testing.assert_allclose(
        boot.grid_segments[:, 0], boot.warp.transform(boot.grid.polylines[:, :-1].reshape(-1, 3)), atol=1e-12
    )
    # Rope-aware: correspondences by arc length, so the warped demo cloud lands on the test rope too.
    rope = compute.registration_view(lib, entry, test, "rope", quality="preview")
    on_rope = point_at_fraction(test.nodes, arc_fractions(rope.warped_cloud, test.nodes))
    assert rope.method == "rope" and rope.quality == "execution"  # one fit: no preview
    assert np.median(np.linalg.norm(rope.warped_cloud - on_rope, axis=1)) < 0.01
    with pytest.raises(InvalidInputError, match="'d0-s0' is an original entry"):
        compute.bootstrapped_view(lib, entry, test)
    # An entry grown by iterated transfer stores no correspondence: the root -> derived link is the execution
    # TPS-RPM between the two clouds, refitted, each fit with the cells weighted on both sides as by default.
    from dataclasses import replace

    from ttviz.library import Library
    from ttviz.registration import EXECUTION, tps_rpm_bij

    derived = lib.get("d0-s0+a0")
    iterated = replace(derived, corr_to_root=None)
    lib_iterated = Library(tuple(iterated if e is derived else e for e in lib.entries), lib.demos, lib.meta)
    boot_iterated = compute.bootstrapped_view(lib_iterated, iterated, test, quality="preview")
    link = tps_rpm_bij(
        entry.cloud, derived.cloud, settings=EXECUTION, x_mass=entry.cell_counts, y_mass=derived.cell_counts
    ).f
    probe = entry.cloud[:10]
    last = tps_rpm_bij(
        derived.cloud, test.cloud, settings=compute.settings_for("preview"), x_mass=derived.cell_counts,
        y_mass=test.cell_counts,
    ).f  # fmt: skip
    assert test.cell_counts is not None
    np.testing.assert_allclose(boot_iterated.warp.transform(probe), last.transform(link.transform(probe)), atol=1e-9)
    assert lib.chain("d0-s0+a0") == ("d0-s0", "d0-s0+a0")
    assert [e.id for e in lib.derived_of("d0-s0")] == ["d0-s0+a0"]


@pytest.mark.parametrize("option", ["--library", "--tasks", "--run", "--cloud", "--cloud missing"])
def test_bad_inputs_stop_the_app_before_it_serves(
    option: str, data: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from ttviz.cli import main as cli_main

    port = _free_port()
    (tmp_path / "garbage.pcd").write_bytes(b"garbage\x00\x01 not a point cloud")
    bad = {
        "--library": data["bad_library"],
        "--tasks": tmp_path / "missing.npz",
        "--run": tmp_path,
        "--cloud": tmp_path / "garbage.pcd",
        "--cloud missing": tmp_path / "missing.ply",
    }[option]
    option = option.split()[0]
    args = ["--library", str(data["library"]), "--tasks", str(data["tasks"])]
    args = [*args, option, str(bad)] if option != "--library" else ["--library", str(bad)]
    assert cli_main(["view", *args, "--port", str(port)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith(f"ttviz: error: {option}: ") and str(bad) in err, err
    with socket.socket() as s:  # nothing was served
        s.bind(("127.0.0.1", port))


def test_malformed_records_are_skipped_and_counted(data: dict[str, Path], run_dir: Path, tmp_path: Path) -> None:
    import shutil

    from ttviz.app import failures

    broken = tmp_path / "run"
    shutil.copytree(run_dir, broken)
    good = (run_dir / "results.jsonl").read_text().splitlines()[0]
    record = json.loads(good)
    record["steps"][0]["grasps"] = [["left"]]  # not an event object
    (broken / "results.jsonl").write_text(f"{good}\n{json.dumps(record)}\nnot json\n")
    ctx = failures.load_run(broken, library_path=data["library"], tasks_dir=data["tasks"].parent)
    assert len(ctx.failures) == 1 and len(ctx.skipped) == 2
    assert "line 2.steps[0].grasps[0]: expected a JSON object" in ctx.skipped[0]
    assert "line 3: not valid JSON" in ctx.skipped[1]
    app = _start(library=data["library"], tasks=data["tasks"], run=broken)
    try:
        _wait(lambda: "2 malformed record(s) skipped" in app.gui.failures_count.content, 30, "the skipped count")
        _wait(lambda: "line 2.steps[0]" in app.gui.error.content, 30, "the first skipped line named in the page")
    finally:
        app.stop()


def test_an_attempt_with_no_steps_is_listed_with_nothing_to_step_through(
    data: dict[str, Path], run_dir: Path, tmp_path: Path
) -> None:
    """An attempt that failed before its first step: the failure browser lists it and says so, its step controls
    cannot be pressed, and asking for its step view (the View dropdown allows it) shows why there is none."""
    import shutil
    from dataclasses import replace

    from ttviz.app.state import ReplayJob
    from ttviz.engine.records import AttemptRecord

    stepless = tmp_path / "run"
    shutil.copytree(run_dir, stepless)
    line = json.loads((run_dir / "results.jsonl").read_text().splitlines()[0])
    record = AttemptRecord.from_json(line, "fixture")
    (stepless / "results.jsonl").write_text(AttemptRecord.to_line(replace(record, steps=())) + "\n")
    app = _start(library=data["library"], tasks=data["tasks"], run=stepless)
    st, gui = app.state, app.gui
    try:
        _wait(lambda: gui.failures_count.content.startswith("1 of 1 failed"), 30, "the attempt listed")
        _wait(lambda: st.selection.attempt == 0 and gui.step_info.content == "no steps", 30, "the attempt shown")
        assert gui.why.content.startswith("**why:** no_knot")
        assert gui.show_step.disabled and gui.play_step.disabled and gui.shown.disabled and gui.step.disabled
        # Picked, it is replayed at once: the replay fails (here it takes the step the record lacks), saying why,
        # and leaves nothing busy.
        _wait(lambda: st.jobs.replays.failure(ReplayJob(0)) is not None and not gui.replay.disabled, 60, "the replay")
        why = st.jobs.replays.failure(ReplayJob(0)).reason
        assert why in st.error
        st.select("view", view="step")
        _wait(lambda: gui.chain.content == why, 30, "the step view saying why it is empty")
        assert not any(app.registration_view.handles[n].visible for n in app.registration_view.handles)
        assert "internal error" not in st.error, st.error
    finally:
        app.stop()


def _row(page, label: str):
    """The viser GUI row whose label is `label` (the innermost flex row containing it)."""
    return page.locator("div.mantine-Flex-root", has=page.locator("label", has_text=label)).last


def _wait(predicate, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def _scene_pixels(png: bytes) -> np.ndarray:
    """(H, W, 3) int pixels of the 3-D view, without the GUI panel (right) and the WebGL notice (top left)."""
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    return img[170:, : img.shape[1] - 360]


def _colour_counts(png: bytes) -> tuple[float, int, int]:
    img = _scene_pixels(png)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    blue = int(((b > r + 80) & (b > g + 30)).sum())  # test cloud (30, 110, 230)
    orange = int(((r > b + 100) & (g > b + 30)).sum())  # demo cloud (235, 120, 20)
    return float(img.std()), blue, orange


def _pick(page, label: str, option: str) -> None:
    """Choose `option` in the dropdown labelled `label`, as a user does."""
    _row(page, label).get_by_role("combobox").click()
    page.get_by_role("option", name=option, exact=False).first.click()


def _set_slider(page, label: str, value: float, reached) -> None:
    box = _row(page, label).locator("input").last
    for _ in range(3):  # a keystroke can be lost while the page is busy redrawing on a loaded machine
        box.fill(str(value))
        box.press("Enter")
        with contextlib.suppress(AssertionError):
            _wait(reached, 15, f"the {label} slider")
            return
    _wait(reached, 15, f"the {label} slider")


def _view_direction(app) -> np.ndarray:
    """Unit vector from what the (one) browser's camera looks at to the camera, as the browser reports it."""
    (client,) = app.server.get_clients().values()
    d = np.asarray(client.camera.position) - np.asarray(client.camera.look_at)
    return d / np.linalg.norm(d)


def _launch(pw):
    return pw.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)


@pytest.mark.browser
def test_browser_drives_the_app(data: dict[str, Path], run_dir: Path, tmp_path: Path) -> None:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} not installed (apt install chromium)")
    from playwright.sync_api import sync_playwright

    from ttviz.app import scene, scenes, timeline
    from ttviz.app.state import ReplayJob
    from ttviz.sim import RopeWorld
    from ttviz.tasks import load_tasks

    app = _start(library=data["library"], tasks=data["tasks"], run=run_dir)
    st = app.state
    try:
        assert app.wait_drawn(preview=True, timeout=60), st.error
        with sync_playwright() as pw:
            browser = _launch(pw)
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.set_default_timeout(120_000)
            page.goto(app.url)
            # The 3-D view's canvas (viser's dock layer adds an empty overlay canvas before it).
            canvas = page.locator("[data-camera-controls-version] canvas").first
            canvas.wait_for(timeout=30_000)
            _row(page, "Library entry").wait_for(timeout=30_000)
            shot = b""
            end = time.monotonic() + 90  # the scene streams in over the websocket after the page loads
            while time.monotonic() < end:
                time.sleep(0.25)
                shot = page.screenshot()  # the canvas fills the page; no wait for it to be still
                std, blue, orange = _colour_counts(shot)
                if blue > 50 and orange > 50:
                    break
            page.screenshot(path=tmp_path / "registration.png")
            std, blue, orange = _colour_counts(shot)
            # The test cloud once streamed in whole (the loop above stops at its first points).
            assert app.wait_drawn(timeout=60), st.error
            blue_registration = max(_colour_counts(page.screenshot())[1] for _ in range(4))
            assert std > 2.0, "the 3-D canvas is blank"
            assert blue > 50 and orange > 50, f"clouds not rendered: {blue} blue, {orange} orange pixels"
            # Registrations open from above (the paper's view), on the table, with a legend.
            _wait(lambda: _view_direction(app)[2] > 0.99, 30, "the top view")
            assert "/reg/table" in app.registration_view.handles
            for what in ("demonstration cloud", "test cloud", "warped demonstration"):
                assert page.get_by_text(what).first.is_visible()
            _pick(page, "Camera", "side")
            _wait(lambda: abs(_view_direction(app)[2] - np.sin(scene.SIDE_ELEVATION)) < 0.05, 30, "the side view")
            _pick(page, "Camera", "top")
            _wait(lambda: _view_direction(app)[2] > 0.99, 30, "the top view again")

            # Library entry: pick the second original through the dropdown.
            _pick(page, "Library entry", "d1-s0")
            _wait(lambda: st.selection.entry_id == "d1-s0", 30, "entry change on the server")
            assert app.wait_drawn(st.version, preview=True, timeout=60), st.error
            _pick(page, "Warp method", "Known correspondences")
            _wait(lambda: st.selection.method == "known", 30, "method change on the server")
            assert app.wait_drawn(timeout=60), st.error
            assert st.timings[-1].what == "method"
            # Side by side: Fig. 4's four panels and the rope-aware warp, each titled in full inside its tile.
            _row(page, "Side by side").locator("input[type=checkbox]").check()
            _wait(lambda: st.selection.side_by_side, 30, "side-by-side on the server")
            assert app.wait_drawn(timeout=120), st.error
            h = app.registration_view.handles
            # Titles are wrapped at their separators to fit their cell.
            titles = {n: h[f"/reg/{n}/label"].text.replace("\n", " · ")
                      for n in ("demo", "tps_rpm", "known", "bootstrapped", "rope")}  # fmt: skip
            assert titles["demo"] == "(a) demonstration"
            figures = r" · cost \d\.\d{3} · stretch p95 \d+\.\d\d× · grasps ≤ \d+ mm off the rope"
            warps = {"tps_rpm": "(b) TPS-RPM", "known": "(c) Known correspondences", "bootstrapped": "(d) Bootstrapped"}
            warps["rope"] = "(e) Rope-aware (arc length)"
            for name, title in warps.items():  # each warp's figures, to compare: cost, stretch, grasps' offsets
                assert re.fullmatch(re.escape(title) + figures, titles[name]), titles[name]
            # d1-s0 has no derived entry: (d) warps from a state made in simulation halfway to the test.
            assert "d1-s0+halfway" in h["/reg/bootstrapped/chain"].text
            assert {"/reg/rope/warped", "/reg/rope/table", "/reg/bootstrapped/grid"} <= set(h)
            _check_clipped_to_cells(app, ("demo", *warps))
            _pick(page, "Camera", "side")
            _wait(lambda: st.selection.camera == "side" and app.wait_drawn(timeout=1), 30, "the side view drawn")
            _check_clipped_to_cells(app, ("demo", *warps))
            _pick(page, "Camera", "top")
            _wait(lambda: st.selection.camera == "top" and app.wait_drawn(timeout=1), 30, "the top view drawn")
            time.sleep(2)
            page.screenshot(path=tmp_path / "side_by_side.png")
            _row(page, "Side by side").locator("input[type=checkbox]").uncheck()

            # Rollout: execute the known-correspondence transfer, then step through it.
            page.get_by_role("button", name="Execute transfer").click()
            _wait(lambda: st.rollout is not None and app.rollout_view.drawn[0] == st.rollout_version, 90, "the rollout")
            assert st.selection.view == "rollout"
            rollout = st.rollout
            assert len(rollout.times) > 10 and "d1-s0" in rollout.label
            h = app.rollout_view.handles
            markers = [k for k in h if k.startswith("/rollout/event_") and k != "/rollout/event_label"]
            assert len(markers) == len(rollout.events) >= 2  # the grasp and the release are marked
            assert not any(k.endswith("_label") and k != "/rollout/event_label" for k in h)  # one label only
            red = 0
            end = time.monotonic() + 90  # the rope's capsules (ROPE_RGB, red) replace the blue test cloud
            while time.monotonic() < end:
                time.sleep(0.25)
                shot = page.screenshot()  # the canvas fills the page; no wait for it to be still
                img = _scene_pixels(shot)
                red = int(((img[..., 0] > img[..., 1] + 80) & (img[..., 0] > img[..., 2] + 80)).sum())
                _, blue, _ = _colour_counts(shot)
                if red > 50 and blue < blue_registration / 5:
                    break
            page.screenshot(path=tmp_path / "rollout.png")
            assert red > 50 and blue < blue_registration / 5, f"rollout not shown: {red} rope, {blue} cloud pixels"
            page.get_by_role("button", name="Step forward").click()
            page.get_by_role("button", name="Step forward").click()
            _wait(lambda: st.frame == 2, 30, "two steps forward")
            _wait(lambda: app.rollout_view.drawn[1] == 2, 30, "frame 2 drawn")
            assert not h["/rollout/event_label"].visible  # before the first event: no label
            # The events timeline: jump to the second event; its label is the one shown.
            second = rollout.events[1]
            _pick(page, "Jump to event", timeline.timeline(rollout.events)[1].label(2))  # the simulator's clock
            _wait(lambda: st.frame == scene.frame_of_event(rollout.times, second.time), 30, "the jump to event 2")
            _wait(lambda: h["/rollout/event_label"].visible and second.kind in h["/rollout/event_label"].text, 30,
                  "the current event's label")  # fmt: skip
            assert "**▶ 2\\." in app.gui.events.content
            _set_slider(page, "Speed", 2.0, lambda: st.speed == 2.0)
            middle = len(rollout.times) // 2
            _set_slider(page, "Frame", middle, lambda: st.frame == middle)
            page.get_by_role("button", name="Play / pause").click()
            _wait(lambda: st.frame > middle, 30, "playback")
            rope = h["/rollout/main/rope"]

            def rope_of_drawn_frame() -> bool:
                # Playback redraws meanwhile: a read counts only if the drawn frame did not move during it.
                frame = app.rollout_view.drawn[1]
                drawn = np.asarray(rope.batched_positions)[0]
                expected = rollout.rope_nodes[frame, :2].mean(0)
                return app.rollout_view.drawn[1] == frame and np.allclose(drawn, expected, rtol=0, atol=1e-6)

            _wait(rope_of_drawn_frame, 30, "the drawn frame's rope")
            # At the end: the verdict and the crossing diagram.
            last = len(rollout.times) - 1
            page.get_by_role("button", name="Play / pause").click()  # pause (or restart, then the slider stops it)
            _set_slider(page, "Frame", last, lambda: st.frame == last)
            _wait(lambda: app.gui.diagram.visible and "verdict: **" in app.gui.outcome.content, 30, "the verdict")
            page.get_by_text("crossing diagram").first.wait_for(timeout=30_000)
            page.screenshot(path=tmp_path / "rollout_end.png")

            # Failed transfers: filter by cause, pick the attempt, see its step as it saw it.
            _pick(page, "Cause", "no_knot")
            _wait(lambda: st.failure_filter.cause == "no_knot", 30, "the cause filter")
            _wait(lambda: app.gui.failures_count.content.startswith("1 of 1 failed"), 30, "the filtered count")
            assert "eval/baseline/e0000" in _row(page, "Attempt").get_by_role("combobox").input_value()
            assert "`rerun " in app.gui.recording.content and "e0000.rrd" in app.gui.recording.content
            assert "set, attempts one after another" in app.gui.recording.content
            page.get_by_role("button", name="Show step registration").click()
            _wait(lambda: st.selection.view == "step" and app._drawn_signature[:1] == ("step",), 180, "the step view")
            rep = st.jobs.replays[ReplayJob(0)]
            seen = rep.record.payload[0].cloud  # the cloud the attempt observed, with its own noise
            drawn = np.asarray(app.registration_view.handles["/reg/tps_rpm/test"].points)
            np.testing.assert_allclose(drawn, seen, atol=1e-3)
            # "task 0" for the run seed is what evaluation attempt 0 observed (the fixture's seed is eval_seed(0, 0)).
            task_cloud = scenes.task_scene(RopeWorld(), load_tasks(data["tasks"]), 0, run_seed=0).cloud
            np.testing.assert_array_equal(task_cloud, seen)
            chosen = rep.record.steps[0].chosen
            assert f"**{chosen}**" in app.gui.step_info.content and "top " in app.gui.step_info.content
            assert chosen in app.registration_view.handles["/reg/tps_rpm/label"].text
            # The failure browser owns the context: the Scene and Warp panels and the legend are the step's.
            assert app.gui.chain.content.startswith(f"failure step 0 of #0 ({rep.attempt.key}), chosen entry {chosen}")
            assert "recorded: registration cost" in app.gui.cost.content and "stretch p95" in app.gui.cost.content
            assert "fault (where the simulator stopped)" in app.gui.legend.content
            assert app.gui.why.content.startswith("**why:** no_knot") and f"0: {chosen}" in app.gui.why.content
            time.sleep(2)
            page.screenshot(path=tmp_path / "failure_step.png")
            # A runner-up's warp onto the same cloud, picked from the step's candidates.
            runner_up = next(e for e, _ in rep.record.steps[0].top if e != chosen)
            _pick(page, "Warp shown", runner_up)
            _wait(lambda: st.selection.shown == runner_up, 30, "the runner-up picked")
            _wait(lambda: f"runner-up (not what ran) {runner_up}" in app.gui.chain.content, 120, "the runner-up drawn")
            assert runner_up in app.registration_view.handles["/reg/tps_rpm/label"].text
            assert "recomputed" not in app.gui.step_info.content  # a runner-up's warp is not compared with the record
            _pick(page, "Warp shown", chosen)
            _wait(lambda: st.selection.shown is None, 30, "back to the chosen entry")
            page.get_by_role("button", name="Play step beside demonstration").click()
            _wait(
                lambda: (
                    st.rollout is not None
                    and st.rollout.beside is not None
                    and app.rollout_view.drawn[0] == st.rollout_version
                ),
                180,
                "the step beside its demonstration",
            )
            assert {"/rollout/main/rope", "/rollout/beside/rope", "/rollout/beside/title"} <= set(
                app.rollout_view.handles
            )
            time.sleep(2)
            page.screenshot(path=tmp_path / "failure_step_beside.png")
            page.get_by_role("button", name="Replay attempt").click()
            _wait(
                lambda: (
                    st.rollout is not None
                    and st.rollout.label.startswith("replay of eval/baseline/e0000")
                    and app.rollout_view.drawn[0] == st.rollout_version
                ),
                90,
                "the replay",
            )
            assert not st.rollout.knot
            _check_the_replays_timeline(app, page, rep)
            # Open in Rerun: no display here, so Rerun's web viewer is served and its URL shown.
            page.get_by_role("button", name="Open in Rerun").click()
            _wait(lambda: "Rerun web viewer (no display here): [http://127.0.0.1:" in app.gui.recording.content, 90,
                  "the Rerun web viewer's URL")  # fmt: skip
            web_port = int(app.gui.recording.content.split("[http://127.0.0.1:", 1)[1].split("/", 1)[0])
            assert _serves(web_port)
            # No attempt matches the filter: nothing of the last one stays, and nothing that cannot act is enabled.
            st.set_filter(cause="sim_fault")  # what the Cause dropdown sets (it lists only the causes present)
            _wait(lambda: app.gui.failures_count.content.startswith("0 of 1 failed"), 30, "no attempt left")
            _wait(lambda: st.selection.attempt is None and st.rollout is None, 30, "the attempt and its rollout gone")
            for name in ("Replay attempt", "Show step registration", "Play step beside demonstration", "Open in Rerun"):
                _wait(lambda n=name: page.get_by_role("button", name=n).is_disabled(), 30, f"{name} disabled")
            _wait(lambda: app.gui.events.content == "" and not app.gui.diagram.visible, 30, "the Rollout panel cleared")
            assert app.gui.why.content == app.gui.step_info.content == "" and app.gui.jump.disabled
            browser.close()
    finally:
        app.stop()


def _check_clipped_to_cells(app, names: tuple[str, ...]) -> None:
    """Side by side, every panel's grid and paths are seen, from where the browser's camera is, over the panel's
    own piece of table (nothing spills into a neighbour, whatever the camera)."""
    from ttviz.app.panels import seen_on_table

    h = app.registration_view.handles
    (client,) = app.server.get_clients().values()
    tables = [h[f"/reg/{n}/table"] for n in names]
    lo = np.min([np.asarray(t.position) - np.asarray(t.dimensions) / 2 for t in tables], axis=0)
    hi = np.max([np.asarray(t.position) + np.asarray(t.dimensions) / 2 for t in tables], axis=0)
    aimed = app.registration_view.camera.eye(lo * [1, 1, 0], hi * [1, 1, 0], app.state.selection.camera)
    _wait(lambda: np.allclose(client.camera.position, aimed, atol=5e-3), 30, "the camera at its framing")
    eye = np.asarray(client.camera.position)
    for name, table in zip(names, tables, strict=True):
        cell_lo = np.asarray(table.position)[:2] - np.asarray(table.dimensions)[:2] / 2
        cell_hi = np.asarray(table.position)[:2] + np.asarray(table.dimensions)[:2] / 2
        for part in ("grid", "traj_left", "traj_right", "warped", "test", "cloud"):
            if f"/reg/{name}/{part}" not in h:
                continue
            node = h[f"/reg/{name}/{part}"]
            points = np.asarray(node.points, dtype=np.float64).reshape(-1, 3) + np.asarray(node.position)
            seen, _ = seen_on_table(points, eye)
            assert len(points) or part.startswith("traj_"), (name, part)  # a parked gripper's path may be all out
            assert np.all(seen >= cell_lo - 0.01) and np.all(seen <= cell_hi + 0.01), (name, part)


FIG4_PANELS = ("demo", "tps_rpm", "known", "bootstrapped", "rope")


def _to_pixels(client, points: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(N, 2) pixel (x, y) of (N, 3) world points in a `size` (width, height) image of the client's camera."""
    cam = client.camera
    eye, ahead = np.asarray(cam.position), np.asarray(cam.look_at) - np.asarray(cam.position)
    ahead /= np.linalg.norm(ahead)
    right = np.cross(ahead, np.asarray(cam.up_direction))
    right /= np.linalg.norm(right)
    up = np.cross(right, ahead)
    d = np.asarray(points, dtype=np.float64) - eye
    tan = np.tan(cam.fov / 2) * (d @ ahead)
    ndc = np.stack([(d @ right) / (tan * size[0] / size[1]), (d @ up) / tan], axis=1)
    return (np.stack([ndc[:, 0] + 1, 1 - ndc[:, 1]], axis=1) / 2) * size


def _unlabelled_bands(app, png: bytes) -> list[str]:
    """Side by side, the title and caption bands (label by label) showing no text in the screenshot `png`: a band
    shows its label's text when it holds the dark pixels of a few glyphs (the table and the labels' backgrounds
    are light)."""
    from PIL import Image

    from ttviz.app.panels import LINE_EM

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    dark = img.max(axis=-1) < 120
    (client,) = app.server.get_clients().values()
    h = app.registration_view.handles
    missing = []
    for name in FIG4_PANELS:
        table = h[f"/reg/{name}/table"]
        width = float(np.asarray(table.dimensions)[0])
        for part, down in (("label", 1), ("chain", -1)):  # a title hangs down from its corner, a caption sits up
            label = h[f"/reg/{name}/{part}"]
            lines = label.text.count("\n") + 1
            corner = np.asarray(label.position)
            # The band: the cell's width to the right of the corner, its lines' height down (up) from it.
            far = corner + np.array([0.9 * width, -down * lines * LINE_EM * label.font_scene_height, 0.0])
            (x0, y0), (x1, y1) = _to_pixels(client, np.stack([corner, far]), (img.shape[1], img.shape[0]))
            band = dark[int(min(y0, y1)) : int(max(y0, y1)) + 1, int(x0) : int(x1) + 1]
            if band.sum() < 30:
                missing.append(f"{name}/{part} ({band.sum()} dark px)")
    return missing


@pytest.mark.browser
def test_browser_fig4_titles_and_captions_show_on_the_first_draw(data: dict[str, Path], tmp_path: Path) -> None:
    """Fig. 4 turned on from above: every panel's title and caption gets rendered with no camera change or redraw.
    viser rasterises scene-sized labels' glyphs a few per frame and shows new text only once its glyphs are in, so
    the app has every page rasterise Fig. 4's glyphs from when it connects (a hidden label): pinned here by the
    label being there before Fig. 4 is asked for and by every drawn character being one of its glyphs. (Timed with
    the page's scripts slowed 6x: all labels 10 s after the draw with it, 31 s without; not asserted, a speed.)"""
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} not installed (apt install chromium)")
    from playwright.sync_api import sync_playwright

    from ttviz.app.draw_registration import FIG4_GLYPHS

    parts = ("label", "chain")
    app = _start(library=data["library"], tasks=data["tasks"])
    st = app.state
    try:
        assert app.wait_drawn(timeout=180), st.error
        with sync_playwright() as pw:
            browser = _launch(pw)
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.set_default_timeout(120_000)
            page.goto(app.url)
            page.locator("[data-camera-controls-version] canvas").first.wait_for(timeout=30_000)
            end = time.monotonic() + 90  # the registration view streams in after the page loads
            while time.monotonic() < end and min(_colour_counts(page.screenshot())[1:]) <= 50:
                time.sleep(0.25)
            _wait(lambda: _view_direction(app)[2] > 0.99, 30, "the top view")
            glyphs = app.registration_view.glyphs  # in the scene since the server started: sent on connecting
            assert glyphs.text == FIG4_GLYPHS and not glyphs.visible
            _row(page, "Side by side").locator("input[type=checkbox]").check()
            _wait(lambda: st.selection.side_by_side, 30, "side-by-side on the server")
            version = st.version
            assert app.wait_drawn(version, timeout=180), st.error
            drawn = time.monotonic()
            missing = ["not looked at yet"]
            while missing and time.monotonic() < drawn + 120:  # (each look places the bands from where the camera is)
                time.sleep(0.5)
                missing = _unlabelled_bands(app, page.screenshot())
            page.screenshot(path=tmp_path / "fig4_top.png")
            print(f"\nFig. 4 labels all rendered {time.monotonic() - drawn:.1f} s after the draw")
            assert not missing, f"labels without text: {missing}"
            assert st.version == version and st.selection.camera == "top"  # nothing was redrawn meanwhile
            texts = "".join(app.registration_view.handles[f"/reg/{n}/{p}"].text for n in FIG4_PANELS for p in parts)
            assert set(texts) - set(FIG4_GLYPHS) <= {" ", "\n"}  # every glyph drawn was rasterised in advance
            browser.close()
    finally:
        app.stop()


PLAYBACK = ("Play / pause", "Step back", "Step forward")


@pytest.mark.browser
def test_browser_a_new_user_finds_why_an_attempt_failed(data: dict[str, Path], run_dir: Path) -> None:
    """From opening the run to reading why its first failed attempt failed (which step, what it chose, what
    happened), as a user does it: shown without scrolling, the time printed (the goal, under a minute, is a speed:
    `scripts/app_screenshots.py` reports it); with no rollout, playback cannot be pressed, and it can once the
    attempt is replayed."""
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} not installed (apt install chromium)")
    from playwright.sync_api import sync_playwright

    app = _start(library=data["library"], tasks=data["tasks"], run=run_dir)
    st = app.state
    try:
        with sync_playwright() as pw:
            browser = _launch(pw)
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.set_default_timeout(120_000)
            t0 = time.perf_counter()
            page.goto(app.url)
            why = page.get_by_text("why:", exact=True).first.locator("xpath=..")
            why.wait_for(state="visible")  # the first failed attempt is selected when the run opens
            shown = time.perf_counter() - t0
            box = why.bounding_box()  # the failures come first in the panel: no scrolling to read it
            assert box is not None and box["y"] + box["height"] <= 1000, box
            text = why.inner_text()
            record = app.data.run.failures[0].record
            assert f"0: {record.steps[0].chosen}" in text and "no_knot" in text, text
            # Picking it as a user would (or another): software WebGL makes each of the dropdown's animation
            # frames slow on a loaded machine, so this is reported, not held to the minute.
            t1 = time.perf_counter()
            _pick(page, "Attempt", "#0 ·")
            _wait(lambda: st.selection.attempt == 0, 30, "the attempt picked")
            why.wait_for(state="visible")
            print(f"\npage load -> why line visible {shown:.2f} s; picking attempt #0 {time.perf_counter() - t1:.2f} s")
            # Nothing to play yet: the playback controls and Jump to event cannot be pressed.
            for name in PLAYBACK:
                assert page.get_by_role("button", name=name).is_disabled(), name
            assert app.gui.frame.disabled and app.gui.jump.disabled
            assert page.get_by_role("button", name="Replay attempt").is_enabled()
            assert page.get_by_role("button", name="Open in Rerun").is_enabled()  # the fixture records it
            assert "('" not in page.locator("body").inner_text()  # no Python tuple reprs in the page
            page.get_by_role("button", name="Replay attempt").click()
            _wait(lambda: st.rollout is not None, 180, "the replay")
            for name in PLAYBACK:
                _wait(lambda n=name: page.get_by_role("button", name=n).is_enabled(), 30, f"{name} enabled")
            _wait(lambda: not app.gui.frame.disabled and not app.gui.jump.disabled, 30, "the frame slider enabled")
            browser.close()
    finally:
        app.stop()


def _check_the_replays_timeline(app, page, rep) -> None:
    """The replay's timeline: the step text's clock, a fault drawn and listed, the current line followed by Jump to
    event up to the last one."""
    from dataclasses import replace

    from ttviz.app.failures import fault_event
    from ttviz.engine.explain import fault_site

    st = app.state
    rollout = st.rollout
    first = rollout.events[0]
    assert app.gui.jump.options[0].startswith(f"1. {first.time:.2f} s · {first.kind}")
    assert f"{first.kind} {first.gripper} {first.time:.2f} s" in app.gui.step_info.content  # one clock
    # A fault where the rope stretched most: drawn there and listed in the timeline.
    site = fault_site("overstretch", rollout.times, rollout.rope_nodes)
    events = tuple(sorted((*rollout.events, fault_event(site)), key=lambda e: e.time))
    st.set_rollout(replace(rollout, fault=site, events=events))
    _wait(lambda: app.rollout_view.drawn[0] == st.rollout_version, 30, "the rollout with a fault")
    h = app.rollout_view.handles
    assert {"/rollout/fault/site", "/rollout/fault/edge", "/rollout/fault/label"} <= set(h)
    np.testing.assert_allclose(h["/rollout/fault/site"].points[0], site.position, atol=1e-3)
    last = len(rollout.times) - 1
    _set_slider(page, "Frame", last, lambda: st.frame == last)
    n = len(app.gui.jump.options)
    _wait(lambda: app.gui.jump.value == app.gui.jump.options[-1], 30, "Jump to event at the last line")
    # The fault is listed at its time (a site taken from the replay's frames, so not necessarily its last event).
    assert f"{site.time:.2f} s · fault · rope" in " | ".join(app.gui.jump.options)
    assert f"**▶ {n}\\." in app.gui.events.content
    _set_slider(page, "Frame", 0, lambda: st.frame == 0)
    _wait(lambda: "▶" not in app.gui.events.content, 30, "no current line before the first event")


@pytest.mark.browser
def test_rerun_web_viewer_shows_a_unit_recording_offline(run_dir: Path, tmp_path: Path) -> None:
    """The set recording opens in Rerun's own web viewer, served locally with every outside request refused."""
    import subprocess
    import sys

    from PIL import Image

    from ttviz.engine.rerun_log import unit_recording_path

    rerun = Path(sys.executable).with_name("rerun")
    if not CHROMIUM.exists() or not rerun.exists():
        pytest.skip("needs Chromium and the rerun CLI")
    from playwright.sync_api import sync_playwright

    unit = unit_recording_path(run_dir / "rrd" / "eval" / "baseline" / "e0000.rrd")
    web, grpc = _free_port(), _free_port()
    quiet = subprocess.DEVNULL
    viewer = subprocess.Popen(
        [str(rerun), str(unit), "--web-viewer", "--web-viewer-port", str(web), "--port", str(grpc), "--bind",
         "127.0.0.1"], stdout=quiet, stderr=quiet, env={"BROWSER": "true", "PATH": "/usr/bin:/bin"},
        start_new_session=True,
    )  # fmt: skip
    refused: set[str] = set()
    try:
        with sync_playwright() as pw:
            browser = _launch(pw)
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.set_default_timeout(120_000)

            def local_only(route) -> None:
                host = route.request.url.split("/")[2].split(":")[0]
                if host in ("127.0.0.1", "localhost"):
                    route.continue_()
                else:
                    refused.add(host)
                    route.abort()

            page.route("**/*", local_only)
            url = f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy&renderer=webgl"
            _wait(lambda: _serves(web), 60, "the Rerun web viewer's server")
            page.goto(url)
            canvas = page.locator("canvas").first
            canvas.wait_for(timeout=120_000)
            std = 0.0
            for _ in range(60):  # the viewer (wasm) starts, then streams the recording in
                time.sleep(1.0)
                img = np.asarray(Image.open(io.BytesIO(canvas.screenshot())).convert("RGB")).astype(int)
                std = float(img.std())
                if std > 20:
                    break
            time.sleep(3)
            page.screenshot(path=tmp_path / "rerun_web_viewer.png")
            crashed = page.get_by_text("Rerun has crashed").count()
            browser.close()
    finally:
        os.killpg(viewer.pid, signal.SIGTERM)  # the `rerun` script's viewer process too, not only the script
        viewer.wait(timeout=30)
    # The viewer draws its panels (egui, on the canvas); text is not in the DOM, so only its look is checked.
    assert not crashed and std > 20, f"the Rerun web viewer shows nothing (pixel std {std:.1f})"
    assert refused <= {"app.rerun.io", "tel.rerun.io", "api.github.com", "fonts.googleapis.com"}, refused


def _serves(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def test_fig4_renders_four_panels_and_derives_a_state_when_needed(data: dict[str, Path], tmp_path: Path) -> None:
    from PIL import Image

    from ttviz.app import figure, scene, scenes
    from ttviz.cli import main as cli_main
    from ttviz.library import Library, load_library
    from ttviz.sim import RopeWorld
    from ttviz.tasks import load_tasks

    lib = load_library(data["library"])
    world = RopeWorld()
    test = scenes.task_scene(world, load_tasks(data["tasks"]), 0, run_seed=0)
    panels = figure.fig4_panels(world, lib, test, entry_id="d0-s0", quality="preview")
    assert panels.derived_source == "library" and panels.views[2].chain == ("d0-s0", "d0-s0+a0")
    originals = Library(lib.originals(), lib.demos)
    made = figure.fig4_panels(world, originals, test, entry_id="d0-s0", quality="preview")
    assert made.derived_source == "made in simulation" and made.views[2].chain == ("d0-s0", "d0-s0+halfway")
    assert [v.method for v in made.views] == ["tps_rpm", "known", "bootstrapped"]
    out = tmp_path / "fig4.png"
    figure.render_fig4(made, out)
    # Four panels in a 2 x 2 grid: (a) the demonstration cloud alone, (b)-(d) the test cloud and the warped demo.
    img = np.asarray(Image.open(out).convert("RGB"), dtype=int)
    h, w = img.shape[0] // 2, img.shape[1] // 2
    panels_px = [img[:h, :w], img[:h, w:], img[h:, :w], img[h:, w:]]

    def shows(px: np.ndarray, rgb: tuple[int, int, int]) -> bool:
        return np.count_nonzero(np.abs(px - np.asarray(rgb)).sum(axis=-1) < 30) > 5

    assert shows(panels_px[0], scene.DEMO_RGB) and not shows(panels_px[0], scene.TEST_RGB)
    for px in panels_px[1:]:
        assert shows(px, scene.TEST_RGB) and shows(px, scene.WARPED_RGB) and not shows(px, scene.DEMO_RGB)
    assert cli_main(["figure", "fig4", "--out", str(tmp_path / "fig4.txt")]) == 2
