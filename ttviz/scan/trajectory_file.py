"""The trajectory file `ttviz transfer` and the app's download write: a warped bimanual trajectory and how it was
chosen, as one JSON document (format "ttviz-trajectory", version 1).

JSON because a robot-side script reads it with any language's standard library, and Python's float repr makes
the numbers round-trip exactly. Fields (lengths in metres, poses in the world frame, tool frame as in
`ttviz.trajectory`: origin between the fingertips, +z the approach axis, +x the opening direction)::

    format, version          "ttviz-trajectory", 1
    n_waypoints              T
    grippers.left/right      T_world_tool: T x 4 x 4 nested lists (row-major homogeneous transforms)
                             opening: T numbers in [0, 1] (1 open, 0 closed; closed below 0.5)
    speed                    T speed caps in m/s of the motion arriving at each waypoint, or null
    selection                chosen: the library entry picked; top: [{"entry", "cost"}] cheapest first;
                             n_entries: library size
    transfer                 mode ("iterated" | "warp_root" | "selection_only"), source (entry whose trajectory
                             was warped), reg_cost, bending_f, bending_g
    cloud                    source (file name), n_read, points (M x 3, the prepared test cloud registered to)
    settings                 free-form: policy, selection and execution registration settings, cloud filters
    library                  free-form: where the library came from (path, size, generating command)
    simulation               null, or {status, knot, sim_error, grasps: [{gripper, waypoint, kind, vertex}],
                             slips (grasps that slid; optional, 0 when absent)}

A reader rejects another format or a newer version, and checks every field's type and shape.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_args

import numpy as np

from ttviz.atomic import write_bytes_atomic
from ttviz.codec import trajectory_from_json, trajectory_to_json
from ttviz.engine.presets import TransferMode
from ttviz.errors import FileFormatError, InvalidInputError
from ttviz.jsonfields import Fields
from ttviz.trajectory import Trajectory

FORMAT_NAME = "ttviz-trajectory"
FORMAT_VERSION = 1
TRANSFER_MODES: tuple[TransferMode, ...] = get_args(TransferMode)


@dataclass(frozen=True)
class Simulation:
    """The trajectory executed in the rope world: status ("ok" | "sim_fault" | "invalid_transfer"), knot verdict,
    the fault message, the grasp events as (gripper, waypoint, kind, vertex or None) and how many grasps slipped."""

    status: str
    knot: bool
    sim_error: str | None = None
    grasps: tuple[tuple[str, int, str, int | None], ...] = ()
    slips: int = 0


@dataclass(frozen=True, eq=False)
class TrajectoryDocument:
    """Everything a trajectory file holds (see the module docstring). cloud: (M, 3) prepared test cloud.
    top: ((entry id, cost), ...) cheapest first."""

    trajectory: Trajectory
    chosen: str
    top: tuple[tuple[str, float], ...]
    n_entries: int
    mode: str
    source: str
    reg_cost: float
    bending_f: float
    bending_g: float
    cloud: np.ndarray
    cloud_source: str
    n_read: int
    settings: dict[str, Any] = field(default_factory=dict)
    library: dict[str, Any] = field(default_factory=dict)
    simulation: Simulation | None = None


def document_json(doc: TrajectoryDocument) -> str:
    """The file's text (deterministic for a given document)."""
    tr = doc.trajectory
    sim = doc.simulation
    body = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        **trajectory_to_json(tr),
        "selection": {
            "chosen": doc.chosen,
            "top": [{"entry": e, "cost": _num(c)} for e, c in doc.top],
            "n_entries": doc.n_entries,
        },
        "transfer": {
            "mode": doc.mode,
            "source": doc.source,
            "reg_cost": _num(doc.reg_cost),
            "bending_f": _num(doc.bending_f),
            "bending_g": _num(doc.bending_g),
        },
        "cloud": {"source": doc.cloud_source, "n_read": doc.n_read, "points": np.asarray(doc.cloud).tolist()},
        "settings": doc.settings,
        "library": doc.library,
        "simulation": None
        if sim is None
        else {
            "status": sim.status,
            "knot": sim.knot,
            "sim_error": sim.sim_error,
            "grasps": [{"gripper": g, "waypoint": w, "kind": k, "vertex": v} for g, w, k, v in sim.grasps],
            "slips": sim.slips,
        },
    }
    try:
        return json.dumps(body, indent=1, allow_nan=False) + "\n"
    except ValueError as exc:
        raise InvalidInputError(f"document: every number must be finite to be written as JSON ({exc})") from exc


def _num(value: float) -> float | None:
    """A cost that is inf (a registration that failed) is written as null: JSON has no infinity."""
    return float(value) if math.isfinite(value) else None


def save_trajectory_file(path: str | os.PathLike[str], doc: TrajectoryDocument) -> None:
    """Write `doc` to `path` atomically."""
    write_bytes_atomic(path, document_json(doc).encode())


def parse_trajectory_document(text: str, *, source: str) -> TrajectoryDocument:
    """Validate the JSON text of a trajectory file; `source` names it in errors."""
    try:
        f = Fields(json.loads(text), source)
    except ValueError as exc:
        raise FileFormatError(f"{source}: not a JSON document ({exc})") from exc
    if f.obj.get("format") != FORMAT_NAME:
        raise f.field_error("format", f"{FORMAT_NAME!r} (is this a ttviz trajectory file?)")
    version = f.get("version", int)
    if version > FORMAT_VERSION or version < 1:
        raise f.field_error("version", f"1..{FORMAT_VERSION} (written by a newer ttviz?), got {version}")
    trajectory = trajectory_from_json(f)

    sel = f.sub("selection")
    top = []
    for item in sel.subs("top"):
        cost = item.optional("cost", (int, float))
        top.append((item.get("entry", str), math.inf if cost is None else float(cost)))
    tr = f.sub("transfer")
    numbers = {key: tr.optional(key, (int, float), math.inf) for key in ("reg_cost", "bending_f", "bending_g")}
    cloud = f.sub("cloud")
    simulation = None
    if f.obj.get("simulation") is not None:
        sim = f.sub("simulation")
        grasps = tuple(
            (g.get("gripper", str), g.get("waypoint", int), g.get("kind", str), g.optional("vertex", int))
            for g in sim.subs("grasps")
        )
        # slips: absent in files written before grasps could slip
        slips = sim.count("slips") if "slips" in sim.obj else 0
        simulation = Simulation(
            sim.get("status", str), sim.get("knot", bool), sim.optional("sim_error", str), grasps, slips
        )
    return TrajectoryDocument(
        trajectory=trajectory,
        chosen=sel.get("chosen", str),
        top=tuple(top),
        n_entries=sel.get("n_entries", int),
        mode=tr.choice("mode", TRANSFER_MODES),
        source=tr.get("source", str),
        reg_cost=float(numbers["reg_cost"]),
        bending_f=float(numbers["bending_f"]),
        bending_g=float(numbers["bending_g"]),
        cloud=cloud.array("points", (None, 3)),
        cloud_source=cloud.get("source", str),
        n_read=cloud.get("n_read", int),
        settings=f.get("settings", dict),
        library=f.get("library", dict),
        simulation=simulation,
    )


def load_trajectory_file(path: str | os.PathLike[str]) -> TrajectoryDocument:
    """Read and validate a trajectory file."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileFormatError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FileFormatError(f"{path}: unreadable ({exc})") from exc
    return parse_trajectory_document(text, source=str(path))
