"""Pure scene-building functions of the inspection app (no viser, no browser)."""

from __future__ import annotations

import numpy as np
import pytest

from ttviz import warp_grid
from ttviz.app import scene
from ttviz.errors import InvalidInputError
from ttviz.geometry import make_pose, resample_polyline, rot_z, wxyz_to_rotation
from ttviz.trajectory import GripperTrajectory, Trajectory


class Affine:
    """x -> A x + b, a warp with a constant Jacobian."""

    def __init__(self, A: np.ndarray, b: np.ndarray) -> None:
        self.A, self.b = A, b

    def transform(self, points: np.ndarray) -> np.ndarray:
        return points @ self.A.T + self.b

    def jacobian(self, points: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self.A, (len(points), 3, 3)).copy()


class Bend:
    """x -> x + (0, 0, k x²): a non-rigid warp."""

    def __init__(self, k: float) -> None:
        self.k = k

    def transform(self, points: np.ndarray) -> np.ndarray:
        out = points.copy()
        out[:, 2] += self.k * points[:, 0] ** 2
        return out

    def jacobian(self, points: np.ndarray) -> np.ndarray:
        J = np.broadcast_to(np.eye(3), (len(points), 3, 3)).copy()
        J[:, 2, 0] = 2 * self.k * points[:, 0]
        return J


def test_make_grid_lines_lie_on_the_lattice() -> None:
    grid = warp_grid.make_grid(np.zeros(3), np.array([2.0, 1.0, 0.5]), cells=(4, 2, 1), samples=5)
    # lines along x: (2+1)*(1+1), along y: (4+1)*(1+1), along z: (4+1)*(2+1)
    assert grid.polylines.shape == (6 + 10 + 15, 5, 3)
    along_x = grid.polylines[:6]
    np.testing.assert_allclose(along_x[:, :, 0], np.tile(np.linspace(0, 2, 5), (6, 1)))
    assert np.all(np.ptp(along_x[:, :, 1:], axis=1) == 0)  # y and z constant along an x line
    np.testing.assert_allclose(np.unique(along_x[:, :, 1]), np.linspace(0, 1, 3))
    assert grid.segments().shape == (31 * 4, 2, 3)


def test_warp_grid_equals_transform_of_grid_points() -> None:
    grid = warp_grid.make_grid(np.array([-0.3, -0.2, 0.0]), np.array([0.3, 0.2, 0.1]), cells=(3, 2, 1), samples=4)
    warp = Bend(2.0)
    warped = warp_grid.warp_grid(warp, grid)
    np.testing.assert_allclose(warped.polylines.reshape(-1, 3), warp.transform(grid.polylines.reshape(-1, 3)))
    segs = warped.segments()
    np.testing.assert_allclose(segs[:, 0], warped.polylines[:, :-1].reshape(-1, 3))
    np.testing.assert_allclose(segs[:, 1], warped.polylines[:, 1:].reshape(-1, 3))


def test_identity_warp_leaves_grid_and_reads_rigid() -> None:
    cloud = np.random.default_rng(0).uniform([-0.4, -0.3, 0.0], [0.4, 0.3, 0.02], size=(80, 3))
    grid = warp_grid.grid_around(cloud)
    identity = Affine(np.eye(3), np.zeros(3))
    np.testing.assert_array_equal(warp_grid.warp_grid(identity, grid).polylines, grid.polylines)
    segs, colors = warp_grid.warped_grid_segments(identity, grid)
    assert np.all(colors == np.asarray(scene.GRID_RGB, dtype=np.uint8))
    assert segs.shape == colors.shape
    lo, hi = grid.polylines.reshape(-1, 3).min(0), grid.polylines.reshape(-1, 3).max(0)
    assert np.all(lo[:2] < cloud.min(0)[:2]) and np.all(hi[:2] > cloud.max(0)[:2])
    assert lo[2] == pytest.approx(cloud[:, 2].min())


def test_grid_stretch_reads_one_for_a_rotation_and_the_factor_for_a_stretch() -> None:
    grid = warp_grid.make_grid(np.array([-0.3, -0.2, 0.0]), np.array([0.3, 0.2, 0.1]), cells=(3, 2, 1), samples=4)
    rigid = Affine(rot_z(0.7), np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(warp_grid.segment_stretch(grid, warp_grid.warp_grid(rigid, grid)), 1.0)
    squeeze = Affine(np.diag([0.5, 1.0, 1.0]), np.zeros(3))  # x lengths halved: reads 2x, as a doubling would
    factors = warp_grid.segment_stretch(grid, warp_grid.warp_grid(squeeze, grid))
    assert factors.max() == pytest.approx(2.0) and factors.min() == pytest.approx(1.0)
    colors = warp_grid.stretch_colors(np.array([1.0, 1.3, warp_grid.GRID_SCALE[-1][0], 9.0]))
    assert colors.dtype == np.uint8
    assert tuple(colors[0]) == scene.GRID_RGB and tuple(colors[2]) == tuple(colors[3]) == warp_grid.GRID_SCALE[-1][1]
    assert colors[1, 0] > colors[0, 0]


def test_warp_quality_compares_stretch_and_grasp_offsets() -> None:
    grid = warp_grid.make_grid(np.array([-0.3, -0.2, 0.0]), np.array([0.3, 0.2, 0.1]), cells=(3, 2, 1), samples=4)
    stretch = Affine(np.diag([1.5, 1.0, 3.0]), np.zeros(3))  # the z lines do not count: the table's plane only
    rope = np.stack([np.linspace(-0.5, 0.5, 11), np.zeros(11), np.zeros(11)], axis=1)
    poses = np.repeat(np.eye(4)[None], 3, axis=0)
    poses[:, :3, 3] = [[0.0, 0.02, 0.0], [0.1, 0.03, 0.0], [0.2, 0.0, 0.5]]
    closes = GripperTrajectory(poses, np.array([1.0, 0.0, 1.0]))  # closes at the second waypoint only
    parked = GripperTrajectory(poses, np.ones(3))
    q = warp_grid.warp_quality(grid, warp_grid.warp_grid(stretch, grid), Trajectory(closes, parked), rope)
    assert q.stretch_p95 == pytest.approx(1.5) and q.grasp_offset == pytest.approx(0.03)
    assert warp_grid.warp_quality(grid, grid, Trajectory(parked, parked), rope).grasp_offset is None


def test_colours_are_distinct_and_solid() -> None:
    c = scene.solid_colors(5, scene.DEMO_RGB)
    assert c.shape == (5, 3) and c.dtype == np.uint8 and np.all(c == scene.DEMO_RGB)
    assert len({scene.DEMO_RGB, scene.TEST_RGB, scene.WARPED_RGB}) == 3


def test_select_correspondences_by_threshold() -> None:
    x = np.arange(9.0).reshape(3, 3)
    y = -np.arange(6.0).reshape(2, 3)
    corr = np.array([[3.0, 1.0], [0.5, 0.5], [0.0, 0.0]])  # row 2: an outlier, no line
    lines = scene.select_correspondences(x, y, corr, threshold=0.5)
    np.testing.assert_array_equal(lines.pairs, [[0, 0], [1, 0], [1, 1]])
    np.testing.assert_allclose(lines.weights, [0.75, 0.5, 0.5])
    np.testing.assert_array_equal(lines.segments[0], [x[0], y[0]])
    assert len(scene.select_correspondences(x, y, corr, threshold=0.8).pairs) == 0
    assert len(scene.select_correspondences(x, y, corr, threshold=0.0).pairs) == 4
    with pytest.raises(InvalidInputError, match="corr"):
        scene.select_correspondences(x, y, corr[:, :1], threshold=0.5)
    with pytest.raises(InvalidInputError, match="threshold"):
        scene.select_correspondences(x, y, corr, threshold=1.5)


def _rope(shape: str, n: int = 51) -> np.ndarray:
    s = np.linspace(0.0, 1.0, n)
    if shape == "straight":
        pts = np.stack([s - 0.5, np.zeros(n), np.full(n, 0.008)], axis=1)
    else:
        pts = np.stack([0.3 * np.cos(2.5 * s), 0.3 * np.sin(2.5 * s), np.full(n, 0.008)], axis=1)
    return resample_polyline(pts, n)


def test_known_correspondence_matrix_matches_by_arc_fraction() -> None:
    demo, test = _rope("straight"), _rope("arc")
    rng = np.random.default_rng(2)
    frac = rng.uniform(0, 1, 40)
    from ttviz.geometry import point_at_fraction

    cloud, expected = point_at_fraction(demo, frac), point_at_fraction(test, frac)
    corr = scene.known_correspondence_matrix(cloud, demo, expected, test)
    np.testing.assert_array_equal(np.argmax(corr, axis=1), np.arange(40))
    np.testing.assert_array_equal(corr.sum(1), 1.0)


def test_capsule_instances_map_mesh_ends_onto_nodes() -> None:
    nodes = _rope("arc", 12)
    nodes[5, 2] += 0.05  # one segment pointing up, one down
    nodes = np.vstack([nodes, nodes[-1] - [0, 0, 0.02]])  # an exactly -z segment
    L0 = 0.02
    inst = scene.capsule_instances(nodes, mesh_length=L0)
    R = wxyz_to_rotation(inst.wxyzs)
    ends = np.array([[0, 0, -L0 / 2], [0, 0, L0 / 2]])
    local_to_world = np.einsum("kab,eb->kea", R * inst.scales[:, None, :], ends) + inst.positions[:, None]
    np.testing.assert_allclose(local_to_world[:, 0], nodes[:-1], atol=1e-12)
    np.testing.assert_allclose(local_to_world[:, 1], nodes[1:], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(inst.wxyzs, axis=1), 1.0)
    assert np.all(inst.scales[:, :2] == 1.0)


def test_quaternion_round_trip_and_pose_split() -> None:
    rng = np.random.default_rng(3)
    A = rng.normal(size=(30, 3, 3))
    U, _, Vt = np.linalg.svd(A)
    R = U @ Vt * np.sign(np.linalg.det(U @ Vt))[:, None, None]
    q = scene.rotation_wxyz(R)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(wxyz_to_rotation(q), R, atol=1e-12)
    T = make_pose(rot_z(0.5), np.array([0.1, 0.2, 0.3]))
    wxyz, pos = scene.pose_wxyz_position(np.stack([T, T]))
    np.testing.assert_allclose(wxyz[0], [np.cos(0.25), 0, 0, np.sin(0.25)])
    np.testing.assert_allclose(pos[1], [0.1, 0.2, 0.3])


def test_meshes_frames_and_layout() -> None:
    cap = scene.capsule_mesh(radius=0.008, length=0.02)
    np.testing.assert_allclose(cap.bounds, [[-0.008, -0.008, -0.018], [0.008, 0.008, 0.018]], atol=1e-3)
    open_g, closed_g = scene.gripper_mesh(rgb=(1, 2, 3), opening=1.0), scene.gripper_mesh(rgb=(1, 2, 3), opening=0.0)
    assert np.ptp(open_g.vertices[:, 0]) > np.ptp(closed_g.vertices[:, 0])
    assert open_g.vertices[:, 2].max() <= 1e-9  # nothing beyond the fingertips along the approach axis
    times = np.array([0.0, 0.1, 0.2, 0.3])
    assert [scene.frame_at_time(times, t) for t in (-1.0, 0.0, 0.15, 0.3, 9.0)] == [0, 0, 1, 3, 3]
    table = scene.table_grid_segments(size=(1.6, 1.2), cell=0.4)
    assert table.shape == (5 + 4, 2, 3) and np.all(table[..., 2] == 0.0)
    np.testing.assert_allclose(np.abs(table[..., :2]).max(axis=(0, 1)), [0.8, 0.6])


def test_state_setters() -> None:
    from types import SimpleNamespace

    from ttviz.app.state import AppState

    st = AppState()
    v = st.version
    st.select("method", method="known")
    st.select("method", method="known")  # unchanged: no new version, no redraw
    assert st.version == v + 1 and st.selection.method == "known" and st.changed_what == "method"
    st.toggle_play()
    assert not st.playing  # nothing to play yet
    st.set_rollout(SimpleNamespace(times=np.arange(5) / 30))
    st.set_frame(99)
    assert st.frame == 4
    st.toggle_play()  # at the end: play restarts from the first frame
    assert st.playing and st.frame == 0
    st.step(+2)
    assert not st.playing and st.frame == 2
    st.step(-9)
    assert st.frame == 0


def _project(pose: scene.CameraPose, points: np.ndarray, fov: float, aspect: float) -> np.ndarray:
    """(N, 2) normalised image coordinates (x right, y up, ±1 at the edges) of a pinhole camera with up +z."""
    forward = pose.look_at - pose.position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = points - pose.position
    depth = rel @ forward
    tan = np.tan(fov / 2)
    return np.stack([(rel @ right) / depth / (tan * aspect), (rel @ up) / depth / tan], axis=1)


@pytest.mark.parametrize("preset", ["top", "side"])
def test_the_camera_frames_the_box_beside_the_controls(preset: str) -> None:
    lo, hi = np.array([-0.4, -0.1, 0.0]), np.array([0.5, 0.3, 0.05])
    fov, aspect, covered = np.deg2rad(60.0), 1.5, 0.25
    pose = scene.camera_framing(lo, hi, preset, fov=fov, aspect=aspect, covered=covered)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    uv = _project(pose, corners, fov, aspect)
    free_right = 1.0 - 2.0 * covered  # the controls cover the image right of this
    assert uv[:, 0].min() > -1.0 and uv[:, 0].max() < free_right and np.abs(uv[:, 1]).max() < 1.0
    centre = _project(pose, ((lo + hi) / 2)[None], fov, aspect)[0]
    assert abs(centre[0] - (free_right - 1.0) / 2) < 0.05  # centred in the free part
    fill = max((uv[:, 0].max() - uv[:, 0].min()) / (free_right + 1.0), (uv[:, 1].max() - uv[:, 1].min()) / 2.0)
    assert fill > 0.6  # framed, not lost in the distance
    view = (pose.position - pose.look_at) / np.linalg.norm(pose.position - pose.look_at)
    expected_z = 1.0 if preset == "top" else np.sin(scene.SIDE_ELEVATION)
    assert abs(view[2] - expected_z) < 1e-3


def test_table_matches_the_simulator() -> None:
    from ttviz.sim.config import RopeConfig

    assert scene.TABLE_SIZE == RopeConfig().table_size and RopeConfig().table_height == 0.0
