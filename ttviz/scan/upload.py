"""Scans as the app's test scenes, and the app's trajectory download (no viser here: `ttviz.app.scans` wires
these in).

A scan scene is the prepared cloud plus a rope fitted to it: the fitted rope stands in for the true rope where a
view needs one (known correspondences, rollouts); a cloud that is not one rope still gives a scene for the
registration views, with `fit_error` saying why the rope-based views are unavailable.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ttviz.engine.presets import Policy
from ttviz.errors import InvalidInputError
from ttviz.library import Library
from ttviz.registration import EXECUTION, SELECTION
from ttviz.rope_fit import fit_rope_to_cloud
from ttviz.scan.clouds import parse_cloud
from ttviz.scan.pipeline import library_rope_config, transfer_to_cloud
from ttviz.scan.prepare import ObservationDensity, ScanCloud, Units, prepare_scan_cloud
from ttviz.scan.session import make_document
from ttviz.scan.trajectory_file import document_json


@dataclass(frozen=True, eq=False)
class ScanScene:
    """cloud: prepared at the library's density. nodes: (V, 3) rope fitted to the cloud, None when the fit
    failed (fit_error says why)."""

    cloud: ScanCloud
    nodes: np.ndarray | None
    fit_error: str | None


def scan_cloud(name: str, data: bytes, library: Library, *, units: Units = "m") -> ScanCloud:
    """A cloud file's bytes (an upload, or the file of `ttviz view --cloud`) prepared at the library's density."""
    density = ObservationDensity.of(library_rope_config(library))
    return prepare_scan_cloud(
        parse_cloud(name, data), density, source=os.path.basename(name), units=units, grids=Policy().observed_grids
    )


def scan_scene(name: str, data: bytes, library: Library, *, units: Units = "m") -> ScanScene:
    """`scan_cloud` and a rope fitted to it."""
    cloud = scan_cloud(name, data, library, units=units)
    try:
        return ScanScene(cloud, fit_rope_to_cloud(cloud.points, library_rope_config(library)).nodes, None)
    except InvalidInputError as exc:
        return ScanScene(cloud, None, str(exc))


def trajectory_download(
    library: Library, cloud: ScanCloud, *, units: Units, library_info: dict[str, Any]
) -> tuple[str, bytes]:
    """(file name, bytes) of the trajectory file `ttviz transfer` writes for this cloud (default policy)."""
    policy = Policy()
    result = transfer_to_cloud(
        library, cloud.points, policy, grid_clouds=cloud.grid_clouds, cell_counts=cloud.cell_counts
    )
    doc = make_document(
        library,
        cloud,
        policy,
        result,
        selection=SELECTION,
        execution=EXECUTION,
        library_info=library_info,
        filters={"units": units, "crop": None, "min_height": None},
    )
    return f"{Path(cloud.source).stem}.trajectory.json", document_json(doc).encode()
