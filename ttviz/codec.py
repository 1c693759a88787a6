"""The one codec of trajectories and library entries: every stored form they take is written and read here.

Each form keeps the bytes of the files already written (shipped assets, committed results, run directories):

- arrays: a trajectory's or an entry's float64 arrays by field name (`trajectory_arrays`, `entry_arrays`,
  `entry_fields`); the library directory concatenates them across entries (`ttviz.library`), a library delta
  stores them per entry (`ttviz.engine.library_growth`).
- exact JSON: nested lists that Python's float repr round-trips exactly ("ttviz-trajectory" files,
  `ttviz.scan.trajectory_file`): `trajectory_to_json`, `trajectory_from_json`.
- packed JSON: per gripper (T, 8) float32 position, quaternion xyzw, opening, zlib-compressed and base64-encoded
  (attempt records, `ttviz.engine.records`): `trajectory_to_packed`, `trajectory_from_packed`.

Readers raise `FileFormatError` naming where (file, line, entry) and the field, with what was expected.
"""

from __future__ import annotations

import base64
import zlib
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from ttviz.errors import FileFormatError, InvalidInputError
from ttviz.geometry import rotation_to_wxyz, wxyz_to_rotation
from ttviz.jsonfields import Fields
from ttviz.trajectory import GRIPPERS, GripperTrajectory, Trajectory

if TYPE_CHECKING:
    from ttviz.library import LibraryEntry

# An entry's arrays by name and the trailing shape of their rows; "speed", "corr_to_root" (flattened: rows
# (),  shape from the entry's header) and "cell_counts" only where the entry has them.
ENTRY_ROWS: dict[str, tuple[int, ...]] = {
    "cloud": (3,),
    "nodes": (3,),
    "left_T_world_tool": (4, 4),
    "left_opening": (),
    "right_T_world_tool": (4, 4),
    "right_opening": (),
    "speed": (),
    "corr_to_root": (),
    "cell_counts": (),
}


# ---------------------------------------------------------------------------------------------------------------
# Arrays


def trajectory_arrays(traj: Trajectory) -> dict[str, np.ndarray]:
    """{gripper}_T_world_tool (T, 4, 4), {gripper}_opening (T,), and speed (T,) when the trajectory has one."""
    out = {}
    for name in GRIPPERS:
        g = traj.gripper(name)
        out[f"{name}_T_world_tool"] = g.T_world_tool
        out[f"{name}_opening"] = g.opening
    if traj.speed is not None:
        out["speed"] = traj.speed
    return out


def trajectory_from_arrays(arrays: Mapping[str, np.ndarray], raw: Fields) -> Trajectory:
    """Inverse of `trajectory_arrays` (no "speed": none); errors name `raw`'s place and 'trajectory.<gripper>'."""
    parts = []
    for name in GRIPPERS:
        try:
            parts.append(GripperTrajectory(arrays[f"{name}_T_world_tool"], arrays[f"{name}_opening"]))
        except InvalidInputError as exc:
            raise raw.fail(f"field {raw.name(f'trajectory.{name}')!r}: {exc}") from exc
    try:
        return Trajectory(parts[0], parts[1], arrays.get("speed"))
    except InvalidInputError as exc:
        raise raw.fail(f"field {raw.name('trajectory.speed')!r}: {exc}") from exc


def entry_header(entry: LibraryEntry) -> dict[str, Any]:
    """The fields of an entry stored beside its arrays: id, step, parent, root."""
    return {"id": entry.id, "step": entry.step, "parent": entry.parent, "root": entry.root}


def entry_arrays(entry: LibraryEntry) -> dict[str, np.ndarray]:
    """An entry's arrays by their `ENTRY_ROWS` name, in that order (cloud (N, 3), nodes (V, 3), the trajectory's,
    corr_to_root (N_root, N) and cell_counts (N,) when the entry has them)."""
    out = {"cloud": entry.cloud, "nodes": entry.nodes, **trajectory_arrays(entry.trajectory)}
    if entry.corr_to_root is not None:
        out["corr_to_root"] = entry.corr_to_root
    if entry.cell_counts is not None:
        out["cell_counts"] = entry.cell_counts
    return out


def entry_fields(raw: Fields, arrays: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """`LibraryEntry`'s arguments from a stored header (`raw`, see `entry_header`) and its arrays (`entry_arrays`'
    names; corr_to_root already in its (N_root, N) shape)."""
    return {
        "id": raw.get("id", str),
        "step": raw.count("step"),
        "parent": raw.get("parent", (str, type(None))),
        "root": raw.get("root", str),
        "cloud": arrays["cloud"],
        "nodes": arrays["nodes"],
        "trajectory": trajectory_from_arrays(arrays, raw),
        "corr_to_root": arrays.get("corr_to_root"),
        "cell_counts": arrays.get("cell_counts"),
    }


# ---------------------------------------------------------------------------------------------------------------
# Exact JSON


def trajectory_to_json(traj: Trajectory) -> dict[str, Any]:
    """{"n_waypoints": T, "grippers": {gripper: {"T_world_tool": T x 4 x 4, "opening": T}}, "speed": T or null}."""
    return {
        "n_waypoints": len(traj),
        "grippers": {
            name: {"T_world_tool": g.T_world_tool.tolist(), "opening": g.opening.tolist()}
            for name, g in zip(GRIPPERS, (traj.left, traj.right), strict=True)
        },
        "speed": None if traj.speed is None else traj.speed.tolist(),
    }


def trajectory_from_json(f: Fields) -> Trajectory:
    """Inverse of `trajectory_to_json`, read from the fields of the object `f` that holds them (bit-exact)."""
    n = f.get("n_waypoints", int)
    grippers = f.sub("grippers")
    parts = []
    for name in GRIPPERS:
        raw = grippers.sub(name)
        try:
            parts.append(GripperTrajectory(raw.array("T_world_tool", (n, 4, 4)), raw.array("opening", (n,))))
        except InvalidInputError as exc:
            raise f.fail(f"field {raw.path!r}: {exc}") from exc
    speed = None if f.obj.get("speed") is None else f.array("speed", (n,))
    try:
        return Trajectory(parts[0], parts[1], speed)
    except InvalidInputError as exc:
        raise f.fail(f"field {f.name('speed')!r}: {exc}") from exc


# ---------------------------------------------------------------------------------------------------------------
# Packed JSON (float32)


def _pack(arr: np.ndarray) -> str:
    return base64.b64encode(zlib.compress(np.ascontiguousarray(arr, dtype="<f4").tobytes(), 6)).decode("ascii")


def _unpack(text: str, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        raw = zlib.decompress(base64.b64decode(text.encode("ascii"), validate=True))
        return np.frombuffer(raw, dtype="<f4").astype(np.float64).reshape(shape)
    except (ValueError, zlib.error) as exc:
        raise FileFormatError(f"{where}: corrupt packed array ({exc})") from exc


def trajectory_to_packed(traj: Trajectory) -> dict[str, Any]:
    """{"n": T, gripper: packed (T, 8) = position (3), quaternion xyzw (4), opening (1), "speed": packed or null}."""
    out: dict[str, Any] = {"n": len(traj)}
    for name in GRIPPERS:
        g = traj.gripper(name)
        quat = np.roll(rotation_to_wxyz(g.T_world_tool[:, :3, :3]), -1, axis=-1)  # stored x, y, z, w
        out[name] = _pack(np.concatenate([g.positions, quat, g.opening[:, None]], axis=1))
    out["speed"] = None if traj.speed is None else _pack(traj.speed)
    return out


def trajectory_from_packed(data: Any, where: str) -> Trajectory:
    """Inverse of `trajectory_to_packed` (float32 precision; rotations are exact rotations of the stored
    quaternions); `where` names the field in errors."""
    if not isinstance(data, dict) or not isinstance(data.get("n"), int) or data["n"] < 1:
        raise FileFormatError(f"{where}: expected an encoded trajectory object with a positive 'n'")
    n = data["n"]
    parts = {}
    for name in GRIPPERS:
        if not isinstance(data.get(name), str):
            raise FileFormatError(f"{where}: field {name!r}: expected a packed string")
        arr = _unpack(data[name], (n, 8), f"{where}.{name}")
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, :3, :3] = wxyz_to_rotation(np.roll(arr[:, 3:7], 1, axis=-1))
        T[:, :3, 3] = arr[:, :3]
        parts[name] = GripperTrajectory(T, np.clip(arr[:, 7], 0.0, 1.0))
    speed = None if data.get("speed") is None else _unpack(data["speed"], (n,), f"{where}.speed")
    return Trajectory(parts["left"], parts["right"], speed)
