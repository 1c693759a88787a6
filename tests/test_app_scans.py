"""Scans in the app: `ttviz view --cloud`, an upload through the browser, the trajectory download."""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from ttviz.assets import default_library
from ttviz.library import Library, load_library, save_library
from ttviz.scan.clouds import save_cloud
from ttviz.scan.pipeline import library_rope_config

CHROMIUM = Path("/usr/bin/chromium")


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A 12-entry library and two scans of its loop states, in two formats (one in millimetres)."""
    root = tmp_path_factory.mktemp("scans")
    full = load_library(default_library())
    small = Library(full.entries[:12], full.demos[:4], full.meta)
    save_library(small, root / "lib")
    save_cloud(root / "loop1.pcd", small.get("demo01.step1").cloud + np.array([0.02, -0.01, 0.0]))
    save_cloud(root / "loop2.xyz", 1000.0 * small.get("demo02.step1").cloud, encoding="ascii")
    save_cloud(root / "knot.npy", small.get("demo00.step2").cloud)  # a tied knot: no rope fits it
    (root / "broken.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    names = {"scan": "loop1.pcd", "mm": "loop2.xyz", "knot": "knot.npy", "bad": "broken.ply"}
    return {"library": root / "lib", **{k: root / v for k, v in names.items()}}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(**kwargs: object):
    from ttviz.app.app import App
    from ttviz.app.config import ViewConfig

    return App(ViewConfig(port=_free_port(), **kwargs)).start()  # type: ignore[arg-type]


def _wait(predicate, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def test_view_cloud_makes_the_scan_the_test_scene_and_downloads_its_trajectory(files):
    from ttviz.app.state import Download, ScanFile, SceneJob
    from ttviz.scan.upload import scan_cloud, trajectory_download

    app = _start(library=files["library"], cloud=files["scan"])
    st = app.state
    try:
        assert st.selection.scene_key == ("scan", 0)
        assert app.wait_drawn(timeout=120), st.error
        test = st.jobs.scenes[SceneJob(("scan", 0))]
        assert (
            test.label == "scan loop1.pcd"
            and test.nodes is not None
            and test.nodes.shape == (library_rope_config(load_library(files["library"])).n_vertices, 3)
        )
        assert app.gui.chain.content.endswith(f"test: scan loop1.pcd, {len(test.cloud)} points")
        sent: list[tuple[str, bytes]] = []
        st.request(Download(lambda name, data: sent.append((name, data))))
        _wait(lambda: bool(sent), 120, "the download")
        name, data = sent[0]
        library = load_library(files["library"])
        cloud = scan_cloud("loop1.pcd", files["scan"].read_bytes(), library)
        info = {"path": None, "command": library.meta.get("command")}
        assert (name, data) == trajectory_download(library, cloud, units="m", library_info=info)
        assert json.loads(data)["selection"]["chosen"] == "demo01.step1"

        # Fig. 4 side by side on the scan: the known-correspondence and bootstrapped panels use the fitted rope.
        st.select("side by side", side_by_side=True)
        assert app.wait_drawn(timeout=240), st.error
        handles = set(app.registration_view.handles)
        assert {"/reg/tps_rpm/label", "/reg/known/label", "/reg/bootstrapped/grid"} <= handles
        assert "+halfway" in app.registration_view.handles["/reg/bootstrapped/chain"].text
        st.select("side by side", side_by_side=False)

        # A scan in millimetres, as the units dropdown passes it.
        key = st.add_scan(ScanFile("loop2.xyz", files["mm"].read_bytes(), "mm"))
        st.select("scene", scene_key=key)
        assert app.wait_drawn(timeout=120), st.error
        expected = library.get("demo02.step1").cloud  # in metres, and once downsampled a fixed point of the grid
        np.testing.assert_allclose(st.jobs.scenes[SceneJob(key)].cloud, expected, atol=1e-9)

        # A bad upload is reported in one line naming the file; the app keeps serving.
        from ttviz.app import scans

        key = st.add_scan(ScanFile("broken.ply", files["bad"].read_bytes()))
        st.select("scene", scene_key=key)
        _wait(lambda: "broken.ply" in st.error, 60, "the bad file's error")
        assert "\n" not in st.error and "PLY" in st.error
        assert app.loop_thread.is_alive()
        assert scans.scan_label(1, "broken.ply") == "scan 1: broken.ply"

        # A knot no rope fits: registration still works; the known-correspondence view says why it cannot.
        key = st.add_scan(ScanFile("knot.npy", files["knot"].read_bytes()))
        st.select("scene", scene_key=key, method="known")
        _wait(lambda: "no rope fitted to the scan" in st.error, 60, "the known view's error")
        assert st.error.startswith("Known correspondences (execution)") and "scan knot.npy" in st.error
        st.select("method", method="tps_rpm")
        assert app.wait_drawn(timeout=120), st.error
    finally:
        app.stop()


@pytest.mark.browser
def test_browser_uploads_a_scan_and_downloads_the_trajectory(files, tmp_path):
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} not installed (apt install chromium)")
    from playwright.sync_api import sync_playwright

    from ttviz.app.state import SceneJob
    from ttviz.scan.trajectory_file import parse_trajectory_document

    app = _start(library=files["library"])
    st = app.state
    try:
        # Let the start-up work finish first: status lines that keep changing move the panel's buttons.
        assert app.wait_drawn(timeout=240), st.error
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=str(CHROMIUM), headless=True, args=["--no-sandbox", "--enable-unsafe-swiftshader"]
            )
            page = browser.new_page(viewport={"width": 1280, "height": 800}, accept_downloads=True)
            page.set_default_timeout(120_000)  # software WebGL on a machine shared with other work can stall for long
            page.goto(app.url)
            upload = page.get_by_role("button", name="Upload scan")
            upload.wait_for(timeout=30_000)
            # The button's file input, as the file chooser fills it (a click's actionability checks can starve
            # on a loaded machine; the input is what the button opens).
            page.locator("input[type=file]").set_input_files(str(files["scan"]))
            _wait(lambda: st.selection.scene_key == ("scan", 0), 30, "the upload selecting its scene")
            assert st.scans[0].name == "loop1.pcd" and st.scans[0].units == "m"
            assert app.wait_drawn(timeout=120), st.error
            assert st.jobs.scenes[SceneJob(("scan", 0))].label == "scan loop1.pcd"
            with page.expect_download(timeout=120_000) as download:
                page.get_by_role("button", name="Download trajectory").dispatch_event("click")
            assert download.value.suggested_filename == "loop1.trajectory.json"
            saved = tmp_path / "downloaded.json"
            download.value.save_as(saved)
            browser.close()
        doc = parse_trajectory_document(saved.read_text(), source=str(saved))
        assert doc.chosen == "demo01.step1" and doc.cloud_source == "loop1.pcd"
        assert doc.settings["cloud"]["units"] == "m"
        np.testing.assert_allclose(doc.cloud, st.jobs.scenes[SceneJob(("scan", 0))].cloud)
    finally:
        app.stop()
