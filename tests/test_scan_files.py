"""Cloud files and trajectory files: round trips, hand-written fixtures, unit detection, bad files rejected."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from ttviz.errors import FileFormatError, InvalidInputError
from ttviz.geometry import make_pose, rot_z, voxel_downsample
from ttviz.scan.clouds import _lzf_decompress, read_cloud, save_cloud
from ttviz.scan.prepare import CropBox, ObservationDensity, load_test_cloud, prepare_scan_cloud
from ttviz.scan.trajectory_file import (
    Simulation,
    TrajectoryDocument,
    document_json,
    load_trajectory_file,
    parse_trajectory_document,
    save_trajectory_file,
)
from ttviz.trajectory import GripperTrajectory, Trajectory

DENSITY = ObservationDensity(voxel_size=0.025, max_points=150, table_height=0.0)


def _rope_points(rng: np.random.Generator, n: int = 400) -> np.ndarray:
    """Points along a 1 m arc lying on the table, 1 mm noise."""
    s = rng.uniform(0, 1, n)
    curve = np.stack([0.6 * s - 0.3, 0.2 * np.sin(np.pi * s), np.full(n, 0.008)], axis=1)
    return curve + rng.normal(0, 0.001, curve.shape)


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".npy", ".npz", ".xyz", ".txt"])
@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_every_format_round_trips_exactly(tmp_path, suffix, encoding):
    pts = np.random.default_rng(0).normal(size=(37, 3)) * [0.3, 0.2, 0.01]
    path = tmp_path / f"cloud{suffix}"
    save_cloud(path, pts, encoding=encoding)
    assert np.array_equal(read_cloud(path), pts)
    if suffix in (".ply", ".pcd"):
        kind = {"binary": b"binary", "ascii": b"ascii"}[encoding]
        assert kind in path.read_bytes()[:400]


def test_ply_with_extra_properties_and_faces_by_trimesh(tmp_path):
    # A scanner's PLY: float32 coordinates with colours and a face element, written by hand.
    head = (
        b"ply\nformat binary_little_endian 1.0\ncomment scanner\nelement vertex 3\nproperty float x\n"
        b"property float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
        b"element face 1\nproperty list uchar int vertex_indices\nend_header\n"
    )
    verts = [(0.5, -0.25, 0.125), (1.0, 2.0, 3.0), (-1.5, 0.0, 0.75)]
    body = b"".join(struct.pack("<fffBBB", *v, 10, 20, 30) for v in verts) + struct.pack("<Biii", 3, 0, 1, 2)
    path = tmp_path / "scan.ply"
    path.write_bytes(head + body)
    assert np.array_equal(read_cloud(path), np.array(verts))


def test_pcd_fixtures_ascii_padded_binary_and_compressed(tmp_path):
    ascii_pcd = (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 2\n"
        "HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n0.1 0.2 0.3 4.2e6\n-1 -2 -3 0\n"
    )
    (tmp_path / "a.pcd").write_text(ascii_pcd)
    assert np.allclose(read_cloud(tmp_path / "a.pcd"), [[0.1, 0.2, 0.3], [-1, -2, -3]])

    # PCL's padding fields are all named "_"; z is stored before y here, as FIELDS says.
    header = "VERSION 0.7\nFIELDS x _ z y _\nSIZE 4 1 8 4 2\nTYPE F U F F U\nCOUNT 1 3 1 1 1\nWIDTH 2\nHEIGHT 1\n"
    pts = [(1.5, 3.25, -2.0), (0.0, 1.0, 0.5)]
    body = b"".join(struct.pack("<f3Bdf H", x, 0, 0, 0, z, y, 7) for x, y, z in pts)
    (tmp_path / "b.pcd").write_bytes((header + "POINTS 2\nDATA binary\n").encode() + body)
    assert np.array_equal(read_cloud(tmp_path / "b.pcd"), np.array(pts))

    # binary_compressed stores each field's column in turn, LZF-compressed; literal runs are valid LZF.
    cols = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], dtype="<f4")  # x y z of 2 points
    raw = cols[:, 0].tobytes() + cols[:, 1].tobytes() + cols[:, 2].tobytes()
    packed = bytes([len(raw) - 1]) + raw
    head = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\n"
    data = (head + "DATA binary_compressed\n").encode() + struct.pack("<II", len(packed), len(raw)) + packed
    (tmp_path / "c.pcd").write_bytes(data)
    assert np.array_equal(read_cloud(tmp_path / "c.pcd"), cols)


def test_lzf_back_references_including_overlapping_ones():
    # literal "abc", then 3 bytes from distance 3; literal "x", then 5 bytes from distance 1 (overlapping).
    src = bytes([2]) + b"abc" + bytes([0x20, 0x02]) + bytes([0]) + b"x" + bytes([0x60, 0x00])
    assert _lzf_decompress(None, src, 12) == b"abcabcxxxxxx"
    with pytest.raises(FileFormatError, match="corrupt LZF"):
        _lzf_decompress("f.pcd", bytes([0x20, 0x05]), 4)


def test_units_are_detected_and_converted(tmp_path):
    pts = _rope_points(np.random.default_rng(1))
    save_cloud(tmp_path / "mm.ply", pts * 1000.0)
    with pytest.raises(FileFormatError, match=r"mm\.ply: the cloud spans .* millimetres; pass --units mm"):
        load_test_cloud(tmp_path / "mm.ply", DENSITY)
    in_mm = load_test_cloud(tmp_path / "mm.ply", DENSITY, units="mm")
    in_m = prepare_scan_cloud(pts, DENSITY, source="m")
    assert np.allclose(in_mm.points, in_m.points, atol=1e-12)


def test_preparation_matches_the_simulator_voxel_grid_and_filters():
    rng = np.random.default_rng(2)
    rope = _rope_points(rng)
    table = rng.uniform([-0.8, -0.6, -0.002], [0.8, 0.6, 0.002], (3000, 3))
    stray = np.array([[0.7, 0.5, 0.3]])
    prepared = prepare_scan_cloud(np.concatenate([rope, table, stray]), DENSITY, source="scan", min_height=0.004)
    assert prepared.n_read == 3401 and prepared.n_cropped == 401
    crop = CropBox((-0.5, -0.5, -0.1), (0.5, 0.5, 0.1))
    both = prepare_scan_cloud(np.concatenate([rope, table, stray]), DENSITY, source="scan", min_height=0.004, crop=crop)
    assert both.n_cropped == 400
    assert np.array_equal(both.points, voxel_downsample(rope, 0.025, 150))
    # Downsampled once, a cloud is a fixed point: each centroid lies inside its own cell.
    assert np.array_equal(prepare_scan_cloud(both.points, DENSITY, source="again").points, both.points)


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("empty.xyz", b"# nothing\n", "empty"),
        ("short.txt", b"1 2\n", "line 1: expected at least 3 columns"),
        ("words.xyz", b"1 2 three\n", "line 1: expected numbers"),
        ("binary.txt", b"\xff\xfe\x00", "found binary data"),
        ("bad.ply", b"not a ply", "not a PLY file"),
        ("cut.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nend_header\n", "PLY"),
        ("bad.npz", b"PK\x03\x04garbage", "unreadable .npz"),
        ("bad.npy", b"\x93NUMPY garbage", "unreadable .npy"),
        ("noz.pcd", b"FIELDS x y\nSIZE 4 4\nTYPE F F\nPOINTS 1\nDATA ascii\n1 2\n", "missing z"),
        ("cut.pcd", b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 4\nDATA binary\n\x00\x00", "need 48 bytes"),
        ("rows.pcd", b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 3\nDATA ascii\n1 2 3\n", "expected 3 rows"),
        ("kind.pcd", b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA zip\n", "field 'DATA'"),
        ("cloud.obj", b"v 1 2 3\n", "unknown cloud file type '.obj'"),
    ],
)
def test_bad_files_are_rejected_in_one_line_naming_the_file(tmp_path, name, content, message):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(FileFormatError, match=message) as info:
        read_cloud(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_bad_arrays_and_clouds_are_rejected(tmp_path):
    np.save(tmp_path / "flat.npy", np.zeros((5, 2)))
    with pytest.raises(FileFormatError, match=r"flat\.npy: expected an \(N, 3\) array .* got shape \(5, 2\)"):
        read_cloud(tmp_path / "flat.npy")
    np.savez(tmp_path / "two.npz", a=np.zeros((3, 3)), b=np.zeros((3, 3)))
    with pytest.raises(FileFormatError, match="array named 'points'"):
        read_cloud(tmp_path / "two.npz")
    np.save(tmp_path / "text.npy", np.array([["a", "b", "c"]]))
    with pytest.raises(FileFormatError, match="numeric"):
        read_cloud(tmp_path / "text.npy")
    with pytest.raises(FileFormatError, match="no such file"):
        read_cloud(tmp_path / "missing.ply")

    pts = _rope_points(np.random.default_rng(3))
    pts[[5, 9]] = np.nan
    with pytest.raises(FileFormatError, match=r"scan: 2 of 400 points are NaN or inf .*--drop-nonfinite"):
        prepare_scan_cloud(pts, DENSITY, source="scan")
    assert prepare_scan_cloud(pts, DENSITY, source="scan", drop_nonfinite=True).n_finite == 398
    with pytest.raises(FileFormatError, match="no points left after the crop box"):
        prepare_scan_cloud(pts, DENSITY, source="scan", drop_nonfinite=True, min_height=0.5)
    with pytest.raises(FileFormatError, match="only 1 voxels"):
        prepare_scan_cloud(np.zeros((20, 3)), DENSITY, source="scan")
    with pytest.raises(InvalidInputError, match="crop: expected finite corners lo < hi"):
        CropBox((0, 0, 0), (1, -1, 1))


def _document(rng: np.random.Generator, *, simulation: Simulation | None = None) -> TrajectoryDocument:
    n = 7
    poses = np.stack([make_pose(rot_z(a), rng.normal(size=3) * 0.1) for a in rng.uniform(-3, 3, n)])
    left = GripperTrajectory(poses, rng.uniform(0, 1, n))
    right = GripperTrajectory(poses[::-1].copy(), rng.uniform(0, 1, n))
    return TrajectoryDocument(
        trajectory=Trajectory(left, right, rng.uniform(0.1, 0.5, n)),
        chosen="demo01.step1",
        top=(("demo01.step1", 0.25), ("demo07.step1", 0.5), ("demo02.step0", float("inf"))),
        n_entries=108,
        mode="iterated",
        source="demo01.step1",
        reg_cost=0.125,
        bending_f=0.01,
        bending_g=0.02,
        cloud=rng.normal(size=(30, 3)),
        cloud_source="scan.pcd",
        n_read=12345,
        settings={"policy": {"transfer": "iterated"}},
        library={"path": "lib", "n_entries": 108},
        simulation=simulation,
    )


@pytest.mark.parametrize("simulation", [None, Simulation("ok", True, None, (("left", 2, "grasp", 17),), 1)])
def test_trajectory_file_round_trips_exactly(tmp_path, simulation):
    doc = _document(np.random.default_rng(4), simulation=simulation)
    save_trajectory_file(tmp_path / "t.json", doc)
    back = load_trajectory_file(tmp_path / "t.json")
    for g in ("left", "right"):
        assert np.array_equal(back.trajectory.gripper(g).T_world_tool, doc.trajectory.gripper(g).T_world_tool)
        assert np.array_equal(back.trajectory.gripper(g).opening, doc.trajectory.gripper(g).opening)
    assert np.array_equal(back.trajectory.speed, doc.trajectory.speed)
    assert np.array_equal(back.cloud, doc.cloud)
    assert back.top == doc.top and back.simulation == simulation
    assert (back.chosen, back.mode, back.source, back.n_read) == ("demo01.step1", "iterated", "demo01.step1", 12345)
    assert document_json(back) == document_json(doc)
    assert json.loads((tmp_path / "t.json").read_text())["version"] == 1


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.update(format="something-else"), "field 'format'"),
        (lambda d: d.update(version=2), "field 'version': expected 1..1"),
        (lambda d: d["grippers"]["left"].update(opening=[0.5]), r"field 'grippers.left.opening': expected a 7 array"),
        (lambda d: d["grippers"]["right"]["opening"].__setitem__(0, 3.0), r"'grippers.right': opening: expected"),
        (lambda d: d["grippers"]["left"]["T_world_tool"][0][0].__setitem__(0, 5.0), "rigid transforms"),
        (lambda d: d["selection"].pop("chosen"), r"missing field 'selection.chosen'"),
        (lambda d: d["transfer"].update(mode="magic"), "field 'transfer.mode'"),
        (lambda d: d["cloud"].update(points=[[1, 2]]), r"field 'cloud.points': expected a N x 3 array"),
        (lambda d: d.update(simulation={"status": "ok", "knot": "yes", "grasps": []}), "'simulation.knot'"),
    ],
)
def test_bad_trajectory_files_name_the_field(edit, message):
    body = json.loads(document_json(_document(np.random.default_rng(5))))
    edit(body)
    with pytest.raises(FileFormatError, match=message) as info:
        parse_trajectory_document(json.dumps(body), source="t.json")
    assert str(info.value).startswith("t.json: ")


def test_unreadable_trajectory_files(tmp_path):
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(FileFormatError, match=r"x\.json: not a JSON document"):
        load_trajectory_file(tmp_path / "x.json")
    with pytest.raises(FileFormatError, match="no such file"):
        load_trajectory_file(tmp_path / "missing.json")
