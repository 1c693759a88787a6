"""Demonstration library: entries (cloud + bimanual trajectory), demonstrations, and the on-disk format.

On disk a library is a directory::

    manifest.json            format name + version, meta, per-file sha256/dtype/shape, entries' and demos' metadata
    clouds.npy               (sum N, 3)   float64  every entry's observed cloud, concatenated in entry order
    nodes.npy                (sum V, 3)   float64  true rope nodes at each entry's step start
    left_T_world_tool.npy    (sum T, 4, 4) float64 left gripper poses;  left_opening.npy (sum T,)
    right_T_world_tool.npy   (sum T, 4, 4) float64 right gripper poses; right_opening.npy (sum T,)
    speed.npy                (sum T_s,)   float64  speed caps of the entries that carry them
    corr_to_root.npy         (sum N_root*N,) float64  flattened correspondence matrices of derived entries
    cell_counts.npy          (sum N,)     float64  sensed points per cloud cell, of the entries that keep them
                                                   (only in a library where some entry does)
    demo_initial_nodes.npy   (sum V_d, 3) float64  each demonstration's initial rope

Why this format: `np.save` output is byte-deterministic (no timestamps, unlike `np.savez` zips, so a regenerated
library is bit-identical to the shipped one), readable with numpy alone (no h5py/HDF5 C library to pin), and a
handful of concatenated arrays keeps a library of thousands of entries to 10 or 11 files instead of thousands. The
manifest's per-file sha256 catches corruption that still parses. A save writes a sibling temporary directory,
fsyncs it, and swaps it in with one `renameat2(RENAME_EXCHANGE)` (two renames where the kernel lacks it), so a
reader sees the old complete library or the new one, never a mix.

An entry's arrays, header fields and trajectory are read and written by `ttviz.codec` (shared with the library
deltas); this module lays them out in the directory.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ttviz.atomic import write_directory_atomically
from ttviz.codec import ENTRY_ROWS, entry_arrays, entry_fields, entry_header
from ttviz.errors import FileFormatError, InvalidInputError
from ttviz.jsonfields import Fields, read_json_object
from ttviz.trajectory import Trajectory

FORMAT_NAME = "ttviz-library"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
# Each entry array's file (`ttviz.codec.ENTRY_ROWS` names); the demonstrations' initial ropes have their own.
_ENTRY_FILES = {name: f"{name}.npy" for name in ENTRY_ROWS} | {"cloud": "clouds.npy"}
_DEMO_FILE = "demo_initial_nodes.npy"
_ARRAY_FILES = (*_ENTRY_FILES.values(), _DEMO_FILE)
# Written only where some entry has cell counts, so a library without them keeps the bytes it always had.
_COUNTS_FILE = _ENTRY_FILES["cell_counts"]
# Trailing shape of each file's rows (the leading axis is the concatenation axis).
_ROW_SHAPE = {_ENTRY_FILES[name]: rows for name, rows in ENTRY_ROWS.items()} | {_DEMO_FILE: (3,)}


def _points(name: str, value: Any, *, min_points: int = 1) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < min_points:
        raise InvalidInputError(f"{name}: expected an (N, 3) array with N >= {min_points}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name}: contains NaN or inf")
    return arr


@dataclass(frozen=True, eq=False)
class LibraryEntry:
    """One library state and the bimanual trajectory executed from it.

    cloud: (N, 3) observed rope cloud at the step start. nodes: (V, 3) true rope nodes at the step start (known
    correspondences, drawing). corr_to_root: (N_root, N) correspondence from the root entry's cloud to this one,
    None for originals. step: index within the root demonstration (0, 1, 2; derived entries keep their parent's).
    cell_counts: (N,) how many sensed points fell in each of the cloud's voxel cells (`RopeWorld.observe_cells`),
    where the entry keeps them (the two-sided cell weights of `Policy.cell_weights` = "both" need them), else None.
    """

    id: str
    step: int
    parent: str | None
    root: str
    cloud: np.ndarray
    nodes: np.ndarray
    trajectory: Trajectory
    corr_to_root: np.ndarray | None = None
    cell_counts: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.id, str) or not self.id:
            raise InvalidInputError(f"id: expected a non-empty string, got {self.id!r}")
        if not isinstance(self.step, int | np.integer) or isinstance(self.step, bool) or self.step < 0:
            raise InvalidInputError(f"step: expected a non-negative integer, got {self.step!r}")
        object.__setattr__(self, "step", int(self.step))
        if self.parent is not None and (not isinstance(self.parent, str) or not self.parent):
            raise InvalidInputError(f"parent: expected None or a non-empty id string, got {self.parent!r}")
        if not isinstance(self.root, str) or not self.root:
            raise InvalidInputError(f"root: expected a non-empty id string, got {self.root!r}")
        if self.parent is None and self.root != self.id:
            raise InvalidInputError(f"root: an original entry (parent None) is its own root, got {self.root!r}")
        object.__setattr__(self, "cloud", _points("cloud", self.cloud))
        object.__setattr__(self, "nodes", _points("nodes", self.nodes, min_points=2))
        if not isinstance(self.trajectory, Trajectory):
            raise InvalidInputError(f"trajectory: expected a ttviz.trajectory.Trajectory, got {type(self.trajectory)}")
        if self.corr_to_root is not None:
            corr = np.asarray(self.corr_to_root, dtype=np.float64)
            if corr.ndim != 2 or corr.shape[1] != len(self.cloud):
                raise InvalidInputError(
                    f"corr_to_root: expected an (N_root, {len(self.cloud)}) matrix, got shape {corr.shape}"
                )
            if not np.all(np.isfinite(corr)) or corr.min() < 0:
                raise InvalidInputError("corr_to_root: expected finite non-negative values")
            object.__setattr__(self, "corr_to_root", corr)
        if self.cell_counts is not None:
            counts = np.asarray(self.cell_counts, dtype=np.float64)
            if counts.shape != (len(self.cloud),):
                raise InvalidInputError(
                    f"cell_counts: expected shape ({len(self.cloud)},) (one count per cloud point), got {counts.shape}"
                )
            if not np.all(np.isfinite(counts)) or not np.all(counts > 0):
                raise InvalidInputError("cell_counts: expected finite counts > 0")
            object.__setattr__(self, "cell_counts", counts)

    @property
    def is_original(self) -> bool:
        return self.parent is None

    @staticmethod
    def read(raw: Fields, arrays: dict[str, np.ndarray]) -> LibraryEntry:
        """The entry stored as header fields `raw` and `arrays` (`ttviz.codec.entry_fields`); a FileFormatError
        names `raw`'s place and the field."""
        try:
            return LibraryEntry(**entry_fields(raw, arrays))
        except InvalidInputError as exc:
            raise raw.fail(f"field {exc}") from exc


@dataclass(frozen=True, eq=False)
class Demonstration:
    """One recorded demonstration: its initial rope (V, 3) and its step entries' ids in order."""

    id: str
    initial_nodes: np.ndarray
    entry_ids: tuple[str, ...]

    def __post_init__(self) -> None:
        if not isinstance(self.id, str) or not self.id:
            raise InvalidInputError(f"id: expected a non-empty string, got {self.id!r}")
        object.__setattr__(self, "initial_nodes", _points("initial_nodes", self.initial_nodes, min_points=2))
        ids = tuple(self.entry_ids)
        if not ids or not all(isinstance(i, str) and i for i in ids):
            raise InvalidInputError(f"entry_ids: expected a non-empty sequence of id strings, got {self.entry_ids!r}")
        object.__setattr__(self, "entry_ids", ids)


def _library_problem(entries: tuple[LibraryEntry, ...], demos: tuple[Demonstration, ...]) -> str | None:
    """Cross-entry consistency; returns a message naming the entry and field, or None."""
    by_id: dict[str, LibraryEntry] = {}
    for e in entries:
        if e.id in by_id:
            return f"entry {e.id!r}: field 'id': duplicate id"
        by_id[e.id] = e
    for e in entries:
        if e.parent is not None and e.parent not in by_id:
            return f"entry {e.id!r}: field 'parent': no entry with id {e.parent!r}"
        root = by_id.get(e.root)
        if root is None:
            return f"entry {e.id!r}: field 'root': no entry with id {e.root!r}"
        if not root.is_original:
            return f"entry {e.id!r}: field 'root': entry {e.root!r} is not an original"
        if e.corr_to_root is not None and e.corr_to_root.shape[0] != len(root.cloud):
            return (
                f"entry {e.id!r}: field 'corr_to_root': expected {len(root.cloud)} rows (root cloud size), "
                f"got {e.corr_to_root.shape[0]}"
            )
    demo_ids: set[str] = set()
    for d in demos:
        if d.id in demo_ids:
            return f"demo {d.id!r}: field 'id': duplicate id"
        demo_ids.add(d.id)
        for eid in d.entry_ids:
            if eid not in by_id:
                return f"demo {d.id!r}: field 'entry_ids': no entry with id {eid!r}"
    return None


@dataclass(frozen=True, eq=False)
class Library:
    """All entries (originals first, derived ones appended), the original demonstrations, and free-form meta."""

    entries: tuple[LibraryEntry, ...]
    demos: tuple[Demonstration, ...] = ()
    meta: dict[str, Any] = field(default_factory=dict)
    _index: dict[str, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        entries = tuple(self.entries)
        demos = tuple(self.demos)
        for e in entries:
            if not isinstance(e, LibraryEntry):
                raise InvalidInputError(f"entries: expected LibraryEntry items, got {type(e)}")
        problem = _library_problem(entries, demos)
        if problem is not None:
            raise InvalidInputError(problem)
        object.__setattr__(self, "entries", entries)
        object.__setattr__(self, "demos", demos)
        object.__setattr__(self, "meta", dict(self.meta))
        object.__setattr__(self, "_index", {e.id: i for i, e in enumerate(entries)})

    def __len__(self) -> int:
        return len(self.entries)

    def get(self, entry_id: str) -> LibraryEntry:
        i = self._index.get(entry_id)
        if i is None:
            raise InvalidInputError(f"entry_id: no entry {entry_id!r} in the library")
        return self.entries[i]

    def originals(self) -> tuple[LibraryEntry, ...]:
        return tuple(e for e in self.entries if e.is_original)

    def derived_of(self, root: str) -> tuple[LibraryEntry, ...]:
        """The derived (bootstrapped) entries whose root is `root`."""
        return tuple(e for e in self.entries if not e.is_original and e.root == root)

    def chain(self, entry_id: str) -> tuple[str, ...]:
        """Entry ids from the root down to `entry_id`, following parent links (its lineage)."""
        chain = [entry_id]
        while (parent := self.get(chain[-1]).parent) is not None:
            if parent in chain:
                raise InvalidInputError(f"library: entry {entry_id!r} has a cyclic parent chain")
            chain.append(parent)
        return tuple(reversed(chain))

    def with_entries(self, new_entries: Iterable[LibraryEntry]) -> Library:
        """A new library with `new_entries` appended (ids must be new; parents/roots must exist)."""
        return Library(self.entries + tuple(new_entries), self.demos, self.meta)


# ---------------------------------------------------------------------------------------------------------------
# Writing


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    return buf.getvalue()


def _concat(parts: list[np.ndarray], row_shape: tuple[int, ...]) -> np.ndarray:
    if not parts:
        return np.zeros((0, *row_shape), dtype=np.float64)
    return np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, *row_shape) for p in parts])


def _is_library_dir(path: Path) -> bool:
    try:
        return json.loads((path / MANIFEST).read_text()).get("format") == FORMAT_NAME
    except (OSError, ValueError, AttributeError):
        return False


def library_files(library: Library) -> dict[str, bytes]:
    """The exact bytes `save_library` writes, by file name (deterministic for a given library)."""
    entries = library.entries
    stored = [entry_arrays(e) for e in entries]
    arrays = {
        file: _concat([a[name] for a in stored if name in a], ENTRY_ROWS[name]) for name, file in _ENTRY_FILES.items()
    }
    arrays[_DEMO_FILE] = _concat([d.initial_nodes for d in library.demos], (3,))
    if not any(e.cell_counts is not None for e in entries):
        del arrays[_COUNTS_FILE]
    blobs = {name: _npy_bytes(arr) for name, arr in arrays.items()}
    manifest = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "meta": library.meta,
        "files": {
            name: {"sha256": hashlib.sha256(blobs[name]).hexdigest(), "shape": list(arrays[name].shape)}
            for name in _ARRAY_FILES
            if name in arrays
        },
        "entries": [
            entry_header(e)
            | {
                "n_cloud": len(e.cloud),
                "n_nodes": len(e.nodes),
                "n_waypoints": len(e.trajectory),
                "has_speed": e.trajectory.speed is not None,
                "corr_to_root_shape": None if e.corr_to_root is None else list(e.corr_to_root.shape),
            }
            | ({} if e.cell_counts is None else {"has_cell_counts": True})
            for e in entries
        ],
        "demos": [{"id": d.id, "n_nodes": len(d.initial_nodes), "entry_ids": list(d.entry_ids)} for d in library.demos],
    }
    try:
        text = json.dumps(manifest, indent=1, sort_keys=True, allow_nan=False) + "\n"
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"library.meta: must be JSON-serialisable without NaN ({exc})") from exc
    return {MANIFEST: text.encode(), **blobs}


def save_library(library: Library, path: str | os.PathLike[str]) -> None:
    """Write `library` as directory `path` (atomic; replaces an existing library directory)."""
    write_directory_atomically(Path(path), library_files(library), is_replaceable=_is_library_dir)


# ---------------------------------------------------------------------------------------------------------------
# Reading


def _load_array(root: Path, name: str, spec: Fields) -> np.ndarray:
    digest = spec.get("sha256", str)
    path = root / name
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FileFormatError(f"{path}: cannot read array file ({exc.strerror})") from exc
    if hashlib.sha256(data).hexdigest() != digest:
        raise FileFormatError(f"{path}: sha256 does not match the manifest (file corrupt or edited)")
    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise FileFormatError(f"{path}: not a readable .npy array ({exc})") from exc
    if arr.dtype != np.float64:
        raise FileFormatError(f"{path}: expected dtype float64, got {arr.dtype}")
    if arr.ndim != 1 + len(_ROW_SHAPE[name]) or arr.shape[1:] != _ROW_SHAPE[name]:
        raise FileFormatError(f"{path}: expected shape (K, {', '.join(map(str, _ROW_SHAPE[name]))}), got {arr.shape}")
    return arr


class _Cursor:
    """Sequential slicing of a concatenated array, checking the total length at the end."""

    def __init__(self, arr: np.ndarray, path: Path) -> None:
        self.arr, self.path, self.pos = arr, path, 0

    def take(self, n: int, where: str, field_name: str) -> np.ndarray:
        if self.pos + n > len(self.arr):
            raise FileFormatError(
                f"{self.path}: {where}: field {field_name!r}: needs rows {self.pos}..{self.pos + n} "
                f"but the file has {len(self.arr)} (manifest and arrays disagree)"
            )
        out = self.arr[self.pos : self.pos + n]
        self.pos += n
        return out

    def finish(self) -> None:
        if self.pos != len(self.arr):
            raise FileFormatError(f"{self.path}: has {len(self.arr)} rows, the manifest accounts for {self.pos}")


def load_library(path: str | os.PathLike[str]) -> Library:
    """Read and validate a library directory written by `save_library`."""
    root = Path(path)
    mpath = root / MANIFEST
    manifest = Fields(read_json_object(mpath, "library manifest").obj, f"{mpath}: manifest")
    fmt = manifest.get("format", str)
    if fmt != FORMAT_NAME:
        raise manifest.fail(f"field 'format': expected {FORMAT_NAME!r}, got {fmt!r}")
    version = manifest.get("version", int)
    if version != FORMAT_VERSION:
        raise manifest.fail(f"field 'version': this ttviz reads version {FORMAT_VERSION}, got {version}")
    meta = manifest.get("meta", dict)
    files = Fields(manifest.get("files", dict), f"{mpath}: field 'files'")
    cursors = {}
    for name in _ARRAY_FILES:
        if name == _COUNTS_FILE and name not in files.obj:
            continue
        spec = Fields(files.get(name, dict), f"{mpath}: files[{name!r}]")
        cursors[name] = _Cursor(_load_array(root, name, spec), root / name)

    entries: list[LibraryEntry] = []
    for i, obj in enumerate(manifest.items("entries")):
        eid = Fields(obj, f"{mpath}: entries[{i}]").get("id", str)
        where = f"entry {eid!r}"
        raw = Fields(obj, f"{mpath}: {where}")
        counts = {"cloud": raw.count("n_cloud"), "nodes": raw.count("n_nodes")}
        n_wp = raw.count("n_waypoints")
        counts |= {name: n_wp for name in ENTRY_ROWS if name.startswith(("left_", "right_"))}
        if raw.get("has_speed", bool):
            counts["speed"] = n_wp
        if raw.optional("has_cell_counts", bool, False):
            if _COUNTS_FILE not in cursors:
                raise raw.fail(f"field 'has_cell_counts': the manifest lists no {_COUNTS_FILE}")
            counts["cell_counts"] = counts["cloud"]
        corr_shape = raw.get("corr_to_root_shape", (list, type(None)))
        if corr_shape is not None:
            if len(corr_shape) != 2 or not all(isinstance(s, int) and not isinstance(s, bool) for s in corr_shape):
                raise raw.fail(f"field 'corr_to_root_shape': expected [rows, cols], got {corr_shape}")
            counts["corr_to_root"] = corr_shape[0] * corr_shape[1]
        parts = {name: cursors[_ENTRY_FILES[name]].take(n, where, name) for name, n in counts.items()}
        if corr_shape is not None:
            parts["corr_to_root"] = parts["corr_to_root"].reshape(corr_shape)
        entries.append(LibraryEntry.read(raw, parts))

    demos: list[Demonstration] = []
    for i, obj in enumerate(manifest.items("demos")):
        did = Fields(obj, f"{mpath}: demos[{i}]").get("id", str)
        where = f"demo {did!r}"
        raw = Fields(obj, f"{mpath}: {where}")
        n_nodes = raw.count("n_nodes")
        ids = raw.items("entry_ids")
        initial = cursors[_DEMO_FILE].take(n_nodes, where, "initial_nodes")
        try:
            demos.append(Demonstration(did, initial, tuple(ids)))
        except InvalidInputError as exc:
            raise raw.fail(f"field {exc}") from exc
    for cursor in cursors.values():
        cursor.finish()
    problem = _library_problem(tuple(entries), tuple(demos))
    if problem is not None:
        raise FileFormatError(f"{mpath}: {problem}")
    return Library(tuple(entries), tuple(demos), meta)
