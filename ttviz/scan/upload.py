"""Scans as the app's test scenes, and the app's trajectory download (no viser here: the app wires these in).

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
from ttviz.scan.clouds import ObservationDensity, PreparedCloud, Units, parse_cloud, prepare_cloud
from ttviz.scan.pipeline import fit_rope_to_cloud, library_rope_config, transfer_to_cloud
from ttviz.scan.session import make_document
from ttviz.scan.trajectory_file import document_json


@dataclass(frozen=True, eq=False)
class ScanScene:
    """name: the file's name. cloud: prepared at the library's density. nodes: (V, 3) rope fitted to the cloud,
    None when the fit failed (fit_error says why). units: of the file's coordinates."""

    name: str
    cloud: PreparedCloud
    nodes: np.ndarray | None
    fit_error: str | None
    units: Units = "m"


def scan_scene(name: str, data: bytes, library: Library, *, units: Units = "m") -> ScanScene:
    """A test scene from a cloud file's bytes (an upload, or a file read by `ttviz view --cloud`)."""
    rope_config = library_rope_config(library)
    cloud = prepare_cloud(
        parse_cloud(name, data), ObservationDensity.of(rope_config), source=os.path.basename(name), units=units
    )
    try:
        nodes, error = fit_rope_to_cloud(cloud.points, rope_config).nodes, None
    except InvalidInputError as exc:
        nodes, error = None, str(exc)
    return ScanScene(os.path.basename(name), cloud, nodes, error, units)


def scan_scene_from_file(path: str | os.PathLike[str], library: Library, *, units: Units = "m") -> ScanScene:
    from ttviz.errors import FileFormatError

    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FileFormatError(f"{path}: unreadable ({exc.strerror})") from exc
    return scan_scene(str(path), data, library, units=units)


def trajectory_download(library: Library, scene: ScanScene, *, library_info: dict[str, Any]) -> tuple[str, bytes]:
    """(file name, bytes) of the trajectory file `ttviz transfer` writes for this scan (default policy)."""
    policy = Policy()
    result = transfer_to_cloud(library, scene.cloud.points, policy)
    doc = make_document(
        library,
        scene.cloud,
        policy,
        result,
        selection=SELECTION,
        execution=EXECUTION,
        library_info=library_info,
        filters={"units": scene.units, "crop": None, "min_height": None},
    )
    return f"{Path(scene.name).stem}.trajectory.json", document_json(doc).encode()
