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
    simulation               null, or {status, knot, sim_error, grasps: [{gripper, waypoint, kind, vertex}]}

A reader rejects another format or a newer version, and checks every field's type and shape.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ttviz.errors import FileFormatError, InvalidInputError
from ttviz.scan.clouds import write_bytes_atomically
from ttviz.trajectory import GRIPPERS, GripperTrajectory, Trajectory

FORMAT_NAME = "ttviz-trajectory"
FORMAT_VERSION = 1
TRANSFER_MODES = ("iterated", "warp_root", "selection_only")


@dataclass(frozen=True)
class Simulation:
    """The trajectory executed in the rope world: status ("ok" | "sim_error" | "invalid_transfer"), knot verdict,
    the fault message, and the grasp events as (gripper, waypoint, kind, vertex or None)."""

    status: str
    knot: bool
    sim_error: str | None = None
    grasps: tuple[tuple[str, int, str, int | None], ...] = ()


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


def _pose_list(g: GripperTrajectory) -> dict[str, Any]:
    return {"T_world_tool": g.T_world_tool.tolist(), "opening": g.opening.tolist()}


def document_json(doc: TrajectoryDocument) -> str:
    """The file's text (deterministic for a given document)."""
    tr = doc.trajectory
    sim = doc.simulation
    body = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "n_waypoints": len(tr),
        "grippers": {g: _pose_list(tr.gripper(g)) for g in GRIPPERS},
        "speed": None if tr.speed is None else tr.speed.tolist(),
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
    write_bytes_atomically(Path(path), document_json(doc).encode())


class _Fields:
    """Typed access to a parsed document whose errors name the file and the field."""

    def __init__(self, path: str) -> None:
        self.path = path

    def fail(self, where: str, expected: str) -> FileFormatError:
        return FileFormatError(f"{self.path}: field {where!r}: expected {expected}")

    def get(self, obj: dict[str, Any], key: str, kind: type | tuple[type, ...], where: str, expected: str) -> Any:
        name = f"{where}.{key}" if where else key
        if not isinstance(obj, dict) or key not in obj:
            raise self.fail(name, f"{expected} (missing)")
        value = obj[key]
        if not isinstance(value, kind) or (isinstance(value, bool) and bool not in _tuple(kind)):
            raise self.fail(name, f"{expected}, got {type(value).__name__}")
        return value

    def array(self, value: Any, shape: tuple[int | None, ...], where: str) -> np.ndarray:
        dims = " x ".join("N" if d is None else str(d) for d in shape)
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.fail(where, f"a {dims} array of numbers") from None
        if arr.ndim != len(shape) or any(d is not None and d != s for d, s in zip(shape, arr.shape, strict=True)):
            raise self.fail(where, f"a {dims} array of numbers, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise self.fail(where, "finite numbers")
        return arr


def _tuple(kind: type | tuple[type, ...]) -> tuple[type, ...]:
    return kind if isinstance(kind, tuple) else (kind,)


def parse_trajectory_document(text: str, *, source: str) -> TrajectoryDocument:
    """Validate the JSON text of a trajectory file; `source` names it in errors."""
    f = _Fields(source)
    try:
        body = json.loads(text)
    except ValueError as exc:
        raise FileFormatError(f"{source}: not a JSON document ({exc})") from exc
    if not isinstance(body, dict) or body.get("format") != FORMAT_NAME:
        raise f.fail("format", f"{FORMAT_NAME!r} (is this a ttviz trajectory file?)")
    version = f.get(body, "version", int, "", "an integer version")
    if version > FORMAT_VERSION or version < 1:
        raise f.fail("version", f"1..{FORMAT_VERSION} (written by a newer ttviz?), got {version}")
    n = f.get(body, "n_waypoints", int, "", "an integer >= 1")
    grippers = f.get(body, "grippers", dict, "", "an object with left and right")
    parts = []
    for g in GRIPPERS:
        raw = f.get(grippers, g, dict, "grippers", "an object with T_world_tool and opening")
        T = f.array(f.get(raw, "T_world_tool", list, f"grippers.{g}", "a list of poses"), (n, 4, 4), f"grippers.{g}")
        opening = f.array(f.get(raw, "opening", list, f"grippers.{g}", "a list of numbers"), (n,), f"grippers.{g}")
        try:
            parts.append(GripperTrajectory(T, opening))
        except InvalidInputError as exc:
            raise FileFormatError(f"{source}: field 'grippers.{g}': {exc}") from exc
    speed_raw = body.get("speed")
    speed = None if speed_raw is None else f.array(speed_raw, (n,), "speed")
    try:
        trajectory = Trajectory(parts[0], parts[1], speed)
    except InvalidInputError as exc:
        raise FileFormatError(f"{source}: field 'speed': {exc}") from exc

    sel = f.get(body, "selection", dict, "", "an object")
    chosen = f.get(sel, "chosen", str, "selection", "an entry id")
    top = []
    for i, item in enumerate(f.get(sel, "top", list, "selection", "a list")):
        entry = f.get(item, "entry", str, f"selection.top[{i}]", "an entry id")
        cost = item.get("cost") if isinstance(item, dict) else None
        if cost is not None and (not isinstance(cost, int | float) or isinstance(cost, bool)):
            raise f.fail(f"selection.top[{i}].cost", "a number or null")
        top.append((entry, math.inf if cost is None else float(cost)))
    n_entries = f.get(sel, "n_entries", int, "selection", "an integer")

    tr = f.get(body, "transfer", dict, "", "an object")
    mode = f.get(tr, "mode", str, "transfer", f"one of {', '.join(TRANSFER_MODES)}")
    if mode not in TRANSFER_MODES:
        raise f.fail("transfer.mode", f"one of {', '.join(TRANSFER_MODES)}, got {mode!r}")
    numbers = {}
    for key in ("reg_cost", "bending_f", "bending_g"):
        value = f.get(tr, key, (int, float, type(None)), "transfer", "a number or null")
        numbers[key] = math.inf if value is None else float(value)

    cloud = f.get(body, "cloud", dict, "", "an object")
    points = f.array(f.get(cloud, "points", list, "cloud", "a list of points"), (None, 3), "cloud.points")
    sim_raw = body.get("simulation")
    simulation = None
    if sim_raw is not None:
        grasps = []
        for i, g in enumerate(f.get(sim_raw, "grasps", list, "simulation", "a list")):
            where = f"simulation.grasps[{i}]"
            vertex = g.get("vertex") if isinstance(g, dict) else None
            if vertex is not None and not isinstance(vertex, int):
                raise f.fail(f"{where}.vertex", "an integer or null")
            grasps.append(
                (
                    f.get(g, "gripper", str, where, "left or right"),
                    f.get(g, "waypoint", int, where, "an integer"),
                    f.get(g, "kind", str, where, "grasp, misgrasp or release"),
                    vertex,
                )
            )
        sim_error = sim_raw.get("sim_error")
        if sim_error is not None and not isinstance(sim_error, str):
            raise f.fail("simulation.sim_error", "a string or null")
        simulation = Simulation(
            f.get(sim_raw, "status", str, "simulation", "a status string"),
            f.get(sim_raw, "knot", bool, "simulation", "true or false"),
            sim_error,
            tuple(grasps),
        )
    return TrajectoryDocument(
        trajectory=trajectory,
        chosen=chosen,
        top=tuple(top),
        n_entries=n_entries,
        mode=mode,
        source=f.get(tr, "source", str, "transfer", "an entry id"),
        reg_cost=numbers["reg_cost"],
        bending_f=numbers["bending_f"],
        bending_g=numbers["bending_g"],
        cloud=points,
        cloud_source=f.get(cloud, "source", str, "cloud", "a file name"),
        n_read=f.get(cloud, "n_read", int, "cloud", "an integer"),
        settings=f.get(body, "settings", dict, "", "an object"),
        library=f.get(body, "library", dict, "", "an object"),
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
