"""Library format: round trip, determinism, atomic replacement, and rejection of corrupt files."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from ttviz.errors import FileFormatError, InvalidInputError
from ttviz.geometry import make_pose, rot_z
from ttviz.library import Demonstration, Library, LibraryEntry, load_library, save_library
from ttviz.trajectory import GripperTrajectory, Trajectory


def _traj(rng: np.random.Generator, T: int, *, speed: bool) -> Trajectory:
    def one() -> GripperTrajectory:
        poses = np.stack(
            [make_pose(rot_z(a), p) for a, p in zip(rng.uniform(-3, 3, T), rng.normal(size=(T, 3)), strict=True)]
        )
        return GripperTrajectory(poses, (rng.uniform(size=T) > 0.5).astype(float))

    return Trajectory(one(), one(), rng.uniform(0.05, 0.3, T) if speed else None)


def _library(seed: int = 0) -> Library:
    rng = np.random.default_rng(seed)
    entries, demos = [], []
    for d in range(2):
        ids = [f"demo{d:02d}.step{k}" for k in range(3)]
        for k, eid in enumerate(ids):
            entries.append(
                LibraryEntry(
                    eid,
                    k,
                    None,
                    eid,
                    rng.normal(size=(40 + k, 3)),
                    rng.normal(size=(51, 3)),
                    _traj(rng, 5 + k, speed=k != 1),
                )
            )
        demos.append(Demonstration(f"demo{d:02d}", rng.normal(size=(51, 3)), tuple(ids)))
    root = entries[1]
    derived = LibraryEntry(
        "boot.0",
        1,
        root.id,
        root.id,
        rng.normal(size=(33, 3)),
        rng.normal(size=(51, 3)),
        _traj(rng, 7, speed=True),
        rng.uniform(size=(len(root.cloud), 33)),
    )
    child = LibraryEntry(
        "boot.1",
        1,
        "boot.0",
        root.id,
        rng.normal(size=(30, 3)),
        rng.normal(size=(51, 3)),
        _traj(rng, 4, speed=False),
        rng.uniform(size=(len(root.cloud), 30)),
    )
    return Library(tuple(entries), tuple(demos), {"command": "test", "n": 2}).with_entries([derived, child])


def _same(a: Library, b: Library) -> None:
    assert [e.id for e in a.entries] == [e.id for e in b.entries]
    assert a.meta == b.meta
    for x, y in zip(a.entries, b.entries, strict=True):
        assert (x.step, x.parent, x.root) == (y.step, y.parent, y.root)
        np.testing.assert_array_equal(x.cloud, y.cloud)
        np.testing.assert_array_equal(x.nodes, y.nodes)
        for g in ("left", "right"):
            np.testing.assert_array_equal(x.trajectory.gripper(g).T_world_tool, y.trajectory.gripper(g).T_world_tool)
            np.testing.assert_array_equal(x.trajectory.gripper(g).opening, y.trajectory.gripper(g).opening)
        assert (x.trajectory.speed is None) == (y.trajectory.speed is None)
        if x.trajectory.speed is not None:
            np.testing.assert_array_equal(x.trajectory.speed, y.trajectory.speed)
        assert (x.corr_to_root is None) == (y.corr_to_root is None)
        if x.corr_to_root is not None:
            np.testing.assert_array_equal(x.corr_to_root, y.corr_to_root)
        assert (x.cell_counts is None) == (y.cell_counts is None)
        if x.cell_counts is not None:
            np.testing.assert_array_equal(x.cell_counts, y.cell_counts)
    for x, y in zip(a.demos, b.demos, strict=True):
        assert (x.id, x.entry_ids) == (y.id, y.entry_ids)
        np.testing.assert_array_equal(x.initial_nodes, y.initial_nodes)


def _files(path: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(path.iterdir())}


def test_round_trip_and_queries(tmp_path: Path) -> None:
    lib = _library()
    save_library(lib, tmp_path / "lib")
    back = load_library(tmp_path / "lib")
    _same(lib, back)
    assert len(back.originals()) == 6 and all(e.is_original for e in back.originals())
    assert back.get("boot.1").parent == "boot.0" and back.get("boot.1").root == "demo00.step1"
    with pytest.raises(InvalidInputError, match=r"nope"):
        back.get("nope")


def test_bytes_deterministic_and_replacement_atomic(tmp_path: Path) -> None:
    save_library(_library(), tmp_path / "a")
    save_library(_library(), tmp_path / "b")
    assert _files(tmp_path / "a") == _files(tmp_path / "b")
    other = _library(seed=5)
    save_library(other, tmp_path / "a")  # replaces the existing library
    _same(other, load_library(tmp_path / "a"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]  # no temporary directories left behind


def _counted(lib: Library, every: int) -> Library:
    """`lib` with cell counts on every `every`-th entry."""
    rng = np.random.default_rng(9)
    return Library(
        tuple(
            dataclasses.replace(e, cell_counts=rng.integers(1, 60, len(e.cloud))) if i % every == 0 else e
            for i, e in enumerate(lib.entries)
        ),
        lib.demos,
        lib.meta,
    )


def test_cell_counts_round_trip_and_a_library_without_them_keeps_its_files(tmp_path: Path) -> None:
    plain = _library()
    save_library(plain, tmp_path / "plain")
    assert "cell_counts.npy" not in _files(tmp_path / "plain")
    assert "cell_counts" not in (tmp_path / "plain" / "manifest.json").read_text()
    counted = _counted(plain, 3)
    assert sum(e.cell_counts is not None for e in counted.entries) == 3
    save_library(counted, tmp_path / "counted")
    back = load_library(tmp_path / "counted")
    _same(counted, back)
    assert back.entries[1].cell_counts is None and back.entries[3].cell_counts.dtype == np.float64
    # The other files keep their bytes: the counts are one more file and a flag on the entries that have them.
    files, plain_files = _files(tmp_path / "counted"), _files(tmp_path / "plain")
    assert sorted(files) == sorted([*plain_files, "cell_counts.npy"])
    assert all(files[k] == v for k, v in plain_files.items() if k != "manifest.json")


def test_bad_cell_counts_are_rejected(tmp_path: Path) -> None:
    e = _library().entries[0]
    for bad, message in (
        (np.ones(len(e.cloud) + 1), rf"^cell_counts: expected shape \({len(e.cloud)},\) \(one count per cloud point\)"),
        (np.zeros(len(e.cloud)), r"^cell_counts: expected finite counts > 0"),
        (np.full(len(e.cloud), np.nan), r"^cell_counts: expected finite counts > 0"),
    ):
        with pytest.raises(InvalidInputError, match=message):
            dataclasses.replace(e, cell_counts=bad)
    save_library(_counted(_library(), 3), tmp_path / "lib")
    manifest = json.loads((tmp_path / "lib" / "manifest.json").read_text())
    del manifest["files"]["cell_counts.npy"]
    (tmp_path / "lib" / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(FileFormatError, match=r"entry 'demo00.step0': field 'has_cell_counts': the manifest lists no"):
        load_library(tmp_path / "lib")


def test_refuses_to_replace_foreign_directory(tmp_path: Path) -> None:
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(InvalidInputError, match=r"refusing to replace"):
        save_library(_library(), tmp_path / "mine")
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


def test_constructor_rejects_inconsistent_libraries() -> None:
    lib = _library()
    e = lib.entries[0]
    with pytest.raises(InvalidInputError, match=r"duplicate id"):
        lib.with_entries([e])
    with pytest.raises(InvalidInputError, match=r"parent"):
        lib.with_entries([LibraryEntry("x", 0, "ghost", e.id, e.cloud, e.nodes, e.trajectory)])
    with pytest.raises(InvalidInputError, match=r"corr_to_root"):
        lib.with_entries([LibraryEntry("x", 0, e.id, e.id, e.cloud, e.nodes, e.trajectory, np.ones((3, len(e.cloud))))])
    with pytest.raises(InvalidInputError, match=r"cloud"):
        LibraryEntry("x", 0, None, "x", np.full((4, 3), np.nan), e.nodes, e.trajectory)
    with pytest.raises(InvalidInputError, match=r"root"):
        LibraryEntry("x", 0, None, "y", e.cloud, e.nodes, e.trajectory)


# --- corrupt files --------------------------------------------------------------------------------------------


def _saved(tmp_path: Path) -> Path:
    path = tmp_path / "lib"
    save_library(_library(), path)
    return path


def _edit_manifest(path: Path, edit) -> None:
    manifest = json.loads((path / "manifest.json").read_text())
    edit(manifest)
    (path / "manifest.json").write_text(json.dumps(manifest))


def _replace_array(path: Path, name: str, arr: np.ndarray) -> None:
    """Overwrite an array file and update its checksum, so only the content check can catch it."""
    np.save(path / name, arr)
    digest = hashlib.sha256((path / name).read_bytes()).hexdigest()
    _edit_manifest(path, lambda m: m["files"][name].update(sha256=digest))


def test_missing_or_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(FileFormatError, match=r"manifest.json.*cannot read"):
        load_library(tmp_path / "absent")
    path = _saved(tmp_path)
    (path / "manifest.json").write_text("{not json")
    with pytest.raises(FileFormatError, match=r"manifest.json: not valid JSON"):
        load_library(path)
    path = _saved(tmp_path / "x")
    (path / "nodes.npy").unlink()
    with pytest.raises(FileFormatError, match=r"nodes.npy: cannot read"):
        load_library(path)


def test_checksum_catches_flipped_bytes(tmp_path: Path) -> None:
    path = _saved(tmp_path)
    data = bytearray((path / "clouds.npy").read_bytes())
    data[-5] ^= 0xFF
    (path / "clouds.npy").write_bytes(bytes(data))
    with pytest.raises(FileFormatError, match=r"clouds\.npy: sha256 does not match"):
        load_library(path)


def test_wrong_format_or_version(tmp_path: Path) -> None:
    path = _saved(tmp_path)
    _edit_manifest(path, lambda m: m.update(version=99))
    with pytest.raises(FileFormatError, match=r"field 'version'.*got 99"):
        load_library(path)
    _edit_manifest(path, lambda m: m.update(format="something-else"))
    with pytest.raises(FileFormatError, match=r"field 'format'"):
        load_library(path)


def test_missing_and_mistyped_fields_name_the_entry(tmp_path: Path) -> None:
    path = _saved(tmp_path)
    _edit_manifest(path, lambda m: m["entries"][2].pop("step"))
    with pytest.raises(FileFormatError, match=r"entry 'demo00.step2': missing field 'step'"):
        load_library(path)
    path = _saved(tmp_path / "x")
    _edit_manifest(path, lambda m: m["entries"][4].update(n_cloud="many"))
    with pytest.raises(FileFormatError, match=r"entry 'demo01.step1': field 'n_cloud'"):
        load_library(path)


def test_dangling_parent_and_root(tmp_path: Path) -> None:
    path = _saved(tmp_path)
    _edit_manifest(path, lambda m: m["entries"][-1].update(parent="ghost"))
    with pytest.raises(FileFormatError, match=r"entry 'boot.1': field 'parent': no entry with id 'ghost'"):
        load_library(path)
    path = _saved(tmp_path / "x")
    _edit_manifest(path, lambda m: m["entries"][-2].update(root="boot.1"))
    with pytest.raises(FileFormatError, match=r"entry 'boot.0': field 'root'"):
        load_library(path)
    path = _saved(tmp_path / "y")
    _edit_manifest(path, lambda m: m["demos"][1]["entry_ids"].append("ghost"))
    with pytest.raises(FileFormatError, match=r"demo 'demo01': field 'entry_ids'"):
        load_library(path)


def test_wrong_shape_dtype_and_nan(tmp_path: Path) -> None:
    path = _saved(tmp_path)
    _replace_array(path, "clouds.npy", np.zeros((10, 2)))
    with pytest.raises(FileFormatError, match=r"clouds\.npy: expected shape \(K, 3\)"):
        load_library(path)
    path = _saved(tmp_path / "x")
    nodes = np.load(path / "nodes.npy")
    _replace_array(path, "nodes.npy", nodes.astype(np.float32))
    with pytest.raises(FileFormatError, match=r"nodes.npy: expected dtype float64"):
        load_library(path)
    _replace_array(path, "nodes.npy", nodes[:-1])
    with pytest.raises(FileFormatError, match=r"entry 'boot.1': field 'nodes'"):
        load_library(path)
    nodes[51 + 7] = np.nan  # second entry
    _replace_array(path, "nodes.npy", nodes)
    with pytest.raises(FileFormatError, match=r"entry 'demo00.step1': field nodes: contains NaN"):
        load_library(path)
    path = _saved(tmp_path / "y")
    T = np.load(path / "right_T_world_tool.npy")
    T[0, :3, :3] *= 2.0
    _replace_array(path, "right_T_world_tool.npy", T)
    with pytest.raises(FileFormatError, match=r"entry 'demo00.step0': field 'trajectory.right'.*rigid"):
        load_library(path)
