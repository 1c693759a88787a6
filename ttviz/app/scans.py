"""Scans in the app: an uploaded (or `ttviz view --cloud`) cloud file as the test scene of every view, and the
download of the warped trajectory in the file format `ttviz transfer` writes.

The upload callback only stores the file in the state and selects its scene; the sim worker reads it
(`scan_test_scene`) like any scene, so a bad file is reported in the app's error line and the app keeps serving.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import numpy as np

from ttviz.app.scenes import TestScene
from ttviz.app.state import AppState, Download, ScanFile, SceneKey

if TYPE_CHECKING:
    import viser

    from ttviz.library import Library
    from ttviz.scan.prepare import Units

SCAN_SUFFIXES = ".ply .pcd .npy .npz .xyz .txt"


def scan_label(index: int, name: str) -> str:
    """The test-scene dropdown's option for scan `index`."""
    return f"scan {index}: {name}"


def scan_test_scene(library: Library, index: int, scan: ScanFile) -> TestScene:
    """Read, prepare and fit a rope to scan `index` (sim worker)."""
    from ttviz.scan.upload import scan_scene

    made = scan_scene(scan.name, scan.data, library, units=scan.units)
    return TestScene(
        f"scan {scan.name}", "scan", ("scan", index), made.nodes, made.cloud.points, 0, made.fit_error,
        cell_counts=made.cloud.cell_counts,
    )  # fmt: skip


def trajectory_file(library: Library, test: TestScene, scan: ScanFile | None) -> tuple[str, bytes]:
    """(file name, bytes) of the trajectory file for `test`: a scan's exactly as `ttviz transfer` writes it for
    the same file; a simulated scene's for its observed cloud."""
    from ttviz.scan.prepare import ScanCloud
    from ttviz.scan.upload import scan_cloud, trajectory_download

    info = {"path": None, "command": library.meta.get("command")}
    if scan is not None:
        cloud = scan_cloud(scan.name, scan.data, library, units=scan.units)
        return trajectory_download(library, cloud, units=scan.units, library_info=info)
    n = len(test.cloud)
    name = test.label.replace(",", "").replace(" ", "_")
    cloud = ScanCloud(np.asarray(test.cloud), n, n, n, name)
    return trajectory_download(library, cloud, units="m", library_info=info)


def add_scan_controls(
    gui: viser.GuiApi, st: AppState, source: viser.GuiDropdownHandle[str], scans: dict[str, SceneKey]
) -> None:
    """The upload button, its units and the download button (in the current folder). `scans` maps the scene
    dropdown's scan options to their keys; an upload adds one and selects it."""
    units = gui.add_dropdown("Scan units", ("m", "mm"), initial_value="m")
    upload = gui.add_upload_button("Upload scan", hint=f"a rope cloud file ({SCAN_SUFFIXES}) as the test scene")
    download = gui.add_button("Download trajectory", hint="this scene's warped trajectory, as ttviz transfer writes it")

    @upload.on_upload
    def _(_: object) -> None:
        file = upload.value
        unit: Units = "mm" if units.value == "mm" else "m"
        add_scan(st, source, scans, ScanFile(file.name, file.content, unit))

    @download.on_click
    def _(event: viser.GuiEvent[viser.GuiButtonHandle]) -> None:
        if event.client is not None:
            st.request(Download(functools.partial(event.client.send_file_download, save_immediately=True)))


def add_scan(st: AppState, source: viser.GuiDropdownHandle[str], scans: dict[str, SceneKey], scan: ScanFile) -> None:
    """Register `scan` as a test scene, list it in the scene dropdown and select it."""
    key = st.add_scan(scan)
    label = scan_label(key[1], scan.name)
    scans[label] = key
    source.options = (*source.options, label)
    source.value = label
    st.select("scene", scene_key=key)
