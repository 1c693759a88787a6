"""The one codec of trajectories and entries: each stored form round-trips bit for bit and keeps the bytes of files
written before it (the shipped library, attempt records, library deltas, trajectory files)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from ttviz import assets
from ttviz.codec import (
    entry_arrays,
    trajectory_from_json,
    trajectory_from_packed,
    trajectory_to_json,
    trajectory_to_packed,
)
from ttviz.engine.library_growth import load_delta, save_delta
from ttviz.errors import FileFormatError
from ttviz.geometry import make_pose, rot_z
from ttviz.jsonfields import Fields
from ttviz.library import LibraryEntry, library_files, load_library
from ttviz.trajectory import GripperTrajectory, Trajectory


def _trajectory() -> Trajectory:
    T = np.stack([make_pose(rot_z(0.3 * i), [0.1 * i, -0.2, 0.05]) for i in range(2)])
    return Trajectory(
        GripperTrajectory(T, np.array([1.0, 0.0])),
        GripperTrajectory(T[::-1], np.array([0.0, 0.25])),
        np.array([0.5, 0.1]),
    )


def _same(a: Trajectory, b: Trajectory) -> None:
    for name in ("left", "right"):
        np.testing.assert_array_equal(a.gripper(name).T_world_tool, b.gripper(name).T_world_tool)
        np.testing.assert_array_equal(a.gripper(name).opening, b.gripper(name).opening)
    np.testing.assert_array_equal(a.speed, b.speed)


def test_shipped_library_is_rewritten_byte_for_byte():
    path = assets.default_library()
    written = library_files(load_library(path))
    assert sorted(written) == sorted(p.name for p in path.iterdir() if p.is_file())
    for name, data in written.items():
        assert (path / name).read_bytes() == data, name


def test_packed_form_keeps_the_records_bytes_and_round_trips():
    # Written by the records' encoder before the codec existed: results.jsonl files hold exactly these strings.
    stored = {
        "n": 2,
        "left": "eJxjYGBgOHvGZx8Q2zKggAZ7ED575owturw/m6SdlEKtPYgNABrqD00=",
        "right": "eJw7e+aM7dkzPvuA2JYBCvzZJO2kFGrtYXx0eQhoAMo32AEAc6kPTA==",
        "speed": "eJxjYGCwP3vmjC0ACLAC4g==",
    }
    assert trajectory_to_packed(_trajectory()) == stored
    back = trajectory_from_packed(stored, "x")
    assert trajectory_to_packed(back) == stored
    np.testing.assert_allclose(back.left.T_world_tool, _trajectory().left.T_world_tool, atol=1e-6)
    with pytest.raises(FileFormatError, match=r"x\.right: corrupt packed array"):
        trajectory_from_packed(stored | {"right": "!!"}, "x")


def test_exact_json_round_trips_bit_for_bit_and_names_the_field():
    text = json.dumps(trajectory_to_json(_trajectory()))
    body = json.loads(text)
    assert list(body) == ["n_waypoints", "grippers", "speed"]
    _same(trajectory_from_json(Fields(body, "t.json")), _trajectory())
    body["grippers"]["right"]["opening"] = [0.0]
    with pytest.raises(FileFormatError, match=r"t\.json: field 'grippers\.right\.opening': expected a 2 array"):
        trajectory_from_json(Fields(body, "t.json"))


def test_delta_keeps_its_array_names_and_round_trips_bit_for_bit(tmp_path):
    rng = np.random.default_rng(0)
    entry = LibraryEntry(
        "t/s0", 1, "A", "A", rng.normal(size=(4, 3)), rng.normal(size=(5, 3)), _trajectory(), np.ones((3, 4))
    )
    save_delta((entry,), tmp_path / "d.npz")
    with np.load(tmp_path / "d.npz") as z:
        names = z.files
        header = json.loads(str(z["header"]))
    assert names == [
        "header",
        "0_cloud",
        "0_nodes",
        "0_left_T",
        "0_left_opening",
        "0_right_T",
        "0_right_opening",
        "0_speed",
        "0_corr",
    ]
    assert header["entries"] == [
        {"id": "t/s0", "step": 1, "parent": "A", "root": "A", "has_speed": True, "has_corr": True}
    ]
    (back,) = load_delta(tmp_path / "d.npz")
    assert (back.id, back.step, back.parent, back.root) == ("t/s0", 1, "A", "A")
    for name, arr in entry_arrays(entry).items():
        np.testing.assert_array_equal(entry_arrays(back)[name], arr)
    # An entry with cell counts stores them as one more array, flagged in its header (absent without).
    counted = replace(entry, id="t/s1", cell_counts=np.arange(1.0, 5.0))
    save_delta((entry, counted), tmp_path / "c.npz")
    with np.load(tmp_path / "c.npz") as z:
        assert [n for n in z.files if n.startswith("1_")][-1] == "1_cell_counts" and "0_cell_counts" not in z.files
        assert json.loads(str(z["header"]))["entries"][1]["has_cell_counts"] is True
    plain, back_counted = load_delta(tmp_path / "c.npz")
    assert plain.cell_counts is None
    np.testing.assert_array_equal(back_counted.cell_counts, counted.cell_counts)
    np.savez(tmp_path / "bad.npz", header=np.array(json.dumps(header | {"format": "ttviz-library-delta"})))
    with pytest.raises(FileFormatError, match=r"bad\.npz: entry 0: missing array '0_cloud' \(field 'cloud'\)"):
        load_delta(tmp_path / "bad.npz")
