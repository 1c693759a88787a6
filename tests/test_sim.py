"""Rope world: reset/settle, grasp/hold/release, exact state, observation modes, faults, bad input."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest
from scipy.spatial import cKDTree

from ttviz.errors import InvalidInputError
from ttviz.geometry import make_pose, polyline_length, rot_z, voxel_cells
from ttviz.sim import RopeConfig, RopeWorld, SimState
from ttviz.sim.observe import surface_points, voxel_downsample
from ttviz.trajectory import GripperTrajectory, Trajectory

# A short rope keeps the suite fast: 20 vertices at 2 cm spacing.
SMALL = RopeConfig(n_vertices=20, length=0.38)
DOWN = np.diag([1.0, -1.0, -1.0])  # top grasp: tool z down, fingers along world x


def shift(p: np.ndarray, dx: float, dy: float, dz: float) -> np.ndarray:
    return p + np.array([dx, dy, dz])


def poses(points) -> np.ndarray:
    return np.stack([make_pose(DOWN, np.asarray(p, dtype=float)) for p in points])


def parked(world: RopeWorld, name: str, n: int) -> GripperTrajectory:
    return GripperTrajectory(np.repeat(world.gripper_poses()[name][None], n, axis=0), np.ones(n))


def curve(n: int = 15, length: float = 0.38) -> np.ndarray:
    s = np.linspace(0.0, 1.0, n)
    return np.stack([(s - 0.5) * length * 0.9, 0.05 * np.sin(2 * math.pi * s), np.zeros(n)], axis=1)


def dist_to_polyline(points: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    a, ab = nodes[:-1], np.diff(nodes, axis=0)
    t = np.clip(np.einsum("mnd,nd->mn", points[:, None] - a[None], ab) / (ab * ab).sum(1), 0.0, 1.0)
    return np.linalg.norm(points[:, None] - (a[None] + t[..., None] * ab[None]), axis=-1).min(axis=1)


def lift_end(world: RopeWorld, height: float = 0.1, vertex: int = 0) -> Trajectory:
    """Left gripper: above the vertex, down, close, lift by `height`, hold; right stays parked."""
    e = world.rope_nodes()[vertex]
    up = shift(e, 0.0, 0.0, height)
    left = GripperTrajectory(poses([shift(e, 0, 0, 0.05), e, e, up, up]), np.array([1.0, 1.0, 0.0, 0.0, 0.0]))
    return Trajectory(left, parked(world, "right", 5))


def two_hand_drag(world: RopeWorld) -> Trajectory:
    n = world.rope_nodes()
    a, b = n[2], n[-3]
    op = np.array([1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0])
    la = [
        shift(a, 0, 0, 0.05),
        a,
        a,
        shift(a, 0.05, 0.08, 0.03),
        shift(a, 0.08, -0.04, 0.03),
        shift(a, 0.08, -0.04, 0),
        shift(a, 0, 0, 0.05),
    ]
    rb = [
        shift(b, 0, 0, 0.05),
        b,
        b,
        shift(b, -0.05, 0.1, 0.03),
        shift(b, -0.1, 0.05, 0.03),
        shift(b, -0.1, 0.05, 0),
        shift(b, 0, 0, 0.05),
    ]
    speed = np.array([0.5, 0.5, 0.5, 0.2, 0.2, 0.2, 0.3])
    return Trajectory(GripperTrajectory(poses(la), op), GripperTrajectory(poses(rb), op), speed=speed)


@pytest.fixture
def world() -> RopeWorld:
    w = RopeWorld(SMALL)
    w.reset(curve())
    return w


def test_default_config_matches_spec_rope() -> None:
    c = RopeConfig()
    assert (c.n_vertices, c.length, c.radius, c.mass, c.young, c.timestep) == (31, 1.0, 0.008, 0.1, 2e4, 0.005)
    w = RopeWorld(c)
    assert w.rope_nodes().shape == (31, 3)
    assert w.model.opt.integrator == mujoco.mjtIntegrator.mjINT_DISCRETE


def test_reset_preserves_length_and_rests_on_table(world: RopeWorld) -> None:
    nodes = world.rope_nodes()
    assert nodes.shape == (SMALL.n_vertices, 3)
    assert abs(polyline_length(nodes) - SMALL.length) / SMALL.length < 0.02
    assert np.all(np.abs(nodes[:, 2] - SMALL.radius) < 0.003)
    assert world.last_settle is not None and world.last_settle.converged
    # The shape follows the polyline (scaled to the rope's length about its midpoint).
    c = curve()  # symmetric about the origin, so its arc midpoint is the origin
    assert dist_to_polyline(nodes, c * SMALL.length / polyline_length(c)).max() < 0.01


def test_grasp_lifts_end_holds_and_release_drops(world: RopeWorld) -> None:
    result = world.execute(lift_end(world))
    assert result.status == "ok" and not result.misgrasp
    assert [(e.gripper, e.kind, e.vertex) for e in result.grasps] == [("left", "grasp", 0)]
    assert world.held_vertices() == {"left": 0, "right": None}
    world.settle()
    assert world.rope_nodes()[0, 2] == pytest.approx(SMALL.radius + 0.1, abs=0.005)
    hold = world.execute(
        Trajectory(GripperTrajectory(world.gripper_poses()["left"][None], np.zeros(1)), parked(world, "right", 1))
    )
    assert hold.grasps == ()
    world.settle()
    assert world.rope_nodes()[0, 2] == pytest.approx(SMALL.radius + 0.1, abs=0.005)
    release = world.execute(
        Trajectory(GripperTrajectory(world.gripper_poses()["left"][None], np.ones(1)), parked(world, "right", 1))
    )
    assert [(e.kind, e.vertex) for e in release.grasps] == [("release", 0)]
    world.settle()
    assert world.rope_nodes()[:, 2].max() < SMALL.radius + 0.004


def test_grasp_holds_direction(world: RopeWorld) -> None:
    """Two held vertices: rotating the gripper about z turns the held segment with it."""
    n = world.rope_nodes()
    p = n[9]
    before = n[10] - n[9]
    up = shift(p, 0, 0, 0.05)
    T = poses([shift(p, 0, 0, 0.05), p, p, up])
    turned = make_pose(DOWN @ rot_z(math.pi / 2), up)  # tool frame rotated about its own z
    left = GripperTrajectory(np.concatenate([T, turned[None]]), np.array([1.0, 1.0, 0.0, 0.0, 0.0]))
    result = world.execute(Trajectory(left, parked(world, "right", 5)))
    assert result.status == "ok"
    i = result.grasps[0].vertex
    after = world.rope_nodes()
    seg = after[i + 1] - after[i]
    ref = before if i == 9 else n[i + 1] - n[i]
    angle = math.degrees(
        math.acos(np.clip(seg[:2] @ ref[:2] / np.linalg.norm(seg[:2]) / np.linalg.norm(ref[:2]), -1, 1))
    )
    assert 80 < angle < 100


def test_misgrasp_on_empty_space(world: RopeWorld) -> None:
    empty = np.array([0.0, 0.4, SMALL.radius])
    left = GripperTrajectory(poses([empty, empty]), np.array([1.0, 0.0]))
    result = world.execute(Trajectory(left, parked(world, "right", 2)))
    assert result.status == "ok" and result.misgrasp
    assert [(e.kind, e.vertex) for e in result.grasps] == [("misgrasp", None)]
    assert world.held_vertices()["left"] is None


def test_state_round_trip_bit_identical_after_200_steps(world: RopeWorld) -> None:
    assert world.execute(lift_end(world, height=0.05)).status == "ok"
    state = world.get_state()
    for _ in range(200):
        mujoco.mj_step(world.model, world.data)
    expected = world.get_state()
    world.set_state(state)
    for _ in range(200):
        mujoco.mj_step(world.model, world.data)
    assert np.array_equal(world.get_state().physics, expected.physics)
    # A fresh world restored from the state replays identically too: grasp targets travel with the state.
    fresh = RopeWorld(SMALL)
    fresh.set_state(state)
    assert fresh.held_vertices() == {"left": 0, "right": None}
    for _ in range(200):
        mujoco.mj_step(fresh.model, fresh.data)
    assert np.array_equal(fresh.get_state().physics, expected.physics)


def test_execute_replay_bit_identical_with_grasps(world: RopeWorld) -> None:
    traj = two_hand_drag(world)
    start = world.get_state()
    first = world.execute(traj, record_fps=25)
    assert first.status == "ok"
    assert [e.kind for e in first.grasps] == ["grasp", "grasp", "release", "release"]
    end = world.get_state()
    other = RopeWorld(SMALL)
    other.set_state(start)
    second = other.execute(traj, record_fps=25)
    assert second.grasps == first.grasps
    assert np.array_equal(other.get_state().physics, end.physics)
    assert np.array_equal(second.frames.rope_nodes, first.frames.rope_nodes)
    # Executing it in two calls (split while both grippers hold the rope) is the same motion, bit for bit.
    other.set_state(start)
    parts = [other.execute(traj.slice(0, 4)), other.execute(traj.slice(4, len(traj)))]
    assert all(p.status == "ok" for p in parts)
    assert np.array_equal(other.get_state().physics, end.physics)


def test_frames_recorded_at_rate(world: RopeWorld) -> None:
    t0 = world.time
    result = world.execute(lift_end(world), record_fps=20)
    f = result.frames
    assert f is not None
    n = len(f.times)
    assert f.rope_nodes.shape == (n, SMALL.n_vertices, 3)
    assert f.T_world_tool["left"].shape == (n, 4, 4) and f.opening["right"].shape == (n,)
    assert f.times[0] == pytest.approx(t0)
    assert np.allclose(np.diff(f.times), 0.05, atol=SMALL.timestep + 1e-9)
    assert n == pytest.approx(result.sim_time * 20, abs=1.5)
    assert f.opening["left"][0] == 1.0 and f.opening["left"][-1] == 0.0
    assert world.execute(lift_end(world)).frames is None


def test_retiming_honours_speed_caps(world: RopeWorld) -> None:
    assert world.execute(lift_end(world, height=0.02)).status == "ok"  # left holds the rope: capped moves
    here = world.gripper_poses()["left"]
    there = here.copy()
    there[:3, 3] += [0.1, 0.0, 0.0]
    closed = np.zeros(2)
    traj = Trajectory(GripperTrajectory(np.stack([here, there]), closed), parked(world, "right", 2), speed=[1.0, 0.05])
    assert world.execute(traj).sim_time == pytest.approx(2.0, abs=SMALL.timestep)
    turned = there.copy()
    turned[:3, :3] = there[:3, :3] @ rot_z(math.pi / 2)
    traj = Trajectory(GripperTrajectory(np.stack([there, turned]), closed), parked(world, "right", 2))
    expected = (math.pi / 2) / SMALL.max_angular_speed
    assert world.execute(traj).sim_time == pytest.approx(expected, abs=SMALL.timestep)
    # Each gripper has its own caps: while left holds the rope, right (holding nothing) moves at the free speed.
    right_here = world.gripper_poses()["right"]
    right_far = make_pose(right_here[:3, :3], right_here[:3, 3] + [0.0, 0.8, 0.0])
    right = GripperTrajectory(np.stack([right_here, right_far]), np.ones(2))
    left = GripperTrajectory(np.stack([turned, there]), closed)
    expected = max(0.8 / SMALL.free_speed, (math.pi / 2) / SMALL.max_angular_speed)
    both = Trajectory(left, right, speed=[1.0, 1.0])
    assert world.execute(both).sim_time == pytest.approx(expected, abs=SMALL.timestep)
    # Holding nothing, the grippers cannot touch the rope: moves run at the free speeds whatever the caps say.
    world.move_grippers_away()
    here = world.gripper_poses()["left"]
    far = make_pose(here[:3, :3] @ rot_z(math.pi / 2), here[:3, 3] + [0.8, 0.0, 0.0])
    traj = Trajectory(GripperTrajectory(np.stack([here, far]), np.ones(2)), parked(world, "right", 2), speed=[0.05] * 2)
    expected = max(0.8 / SMALL.free_speed, (math.pi / 2) / SMALL.free_angular_speed)
    assert world.execute(traj).sim_time == pytest.approx(expected, abs=SMALL.timestep)


def test_observation_modes_near_rope_and_agree(world: RopeWorld) -> None:
    nodes = world.rope_nodes()
    surface = world.observe(np.random.default_rng(3), mode="surface")
    depth = world.observe(np.random.default_rng(3), mode="depth")
    for cloud, noise in ((surface, SMALL.surface_noise), (depth, SMALL.depth_noise)):
        assert 5 <= len(cloud) <= SMALL.max_points and cloud.shape[1] == 3
        assert dist_to_polyline(cloud, nodes).max() <= SMALL.radius + 3 * noise
    # Each cloud covers the other (within a voxel) and they agree on average to under half a voxel.
    d_sd, d_ds = cKDTree(depth).query(surface)[0], cKDTree(surface).query(depth)[0]
    assert max(d_sd.max(), d_ds.max()) < SMALL.voxel_size
    assert max(d_sd.mean(), d_ds.mean()) < SMALL.voxel_size / 2
    # Deterministic given the generator.
    assert np.array_equal(surface, world.observe(np.random.default_rng(3)))
    assert np.array_equal(depth, world.observe(np.random.default_rng(3), mode="depth"))
    assert not np.array_equal(surface, world.observe(np.random.default_rng(4)))


def test_observe_grids_downsamples_one_observation_on_offset_grids(world: RopeWorld) -> None:
    clouds = world.observe_grids(np.random.default_rng(3), 2)
    assert len(clouds) == 4 and np.array_equal(clouds[0], world.observe(np.random.default_rng(3)))
    points = surface_points(world.rope_nodes(), SMALL.radius, np.random.default_rng(3), samples=SMALL.surface_samples,
                            noise=SMALL.surface_noise)  # fmt: skip
    half = SMALL.voxel_size / 2
    for cloud, origin in zip(clouds, [(0, 0, 0), (0, half, 0), (half, 0, 0), (half, half, 0)], strict=True):
        np.testing.assert_array_equal(
            cloud, voxel_downsample(points, SMALL.voxel_size, SMALL.max_points, origin=origin)
        )
    # Shifting the points and the grid's corner together gives the same cells.
    dx = np.array([0.01, 0.0, 0.0])
    moved = voxel_downsample(points + dx, SMALL.voxel_size, 10_000, origin=(0.01, 0.0, 0.0)) - dx
    np.testing.assert_allclose(moved, voxel_downsample(points, SMALL.voxel_size, 10_000), atol=1e-12)
    with pytest.raises(InvalidInputError, match="grids: expected an integer >= 1"):
        world.observe_grids(np.random.default_rng(0), 0)


def test_voxel_cells_counts_the_points_of_each_cell() -> None:
    points = np.random.default_rng(5).uniform(-0.1, 0.1, size=(400, 3))
    centroids, counts = voxel_cells(points, 0.025, 10_000, origin=(0.01, 0.0, 0.0))
    assert counts.dtype == np.int64 and counts.sum() == len(points) and np.all(counts >= 1)
    np.testing.assert_array_equal(centroids, voxel_downsample(points, 0.025, 10_000, origin=(0.01, 0.0, 0.0)))
    # A plain reference: every point's cell by its key, the cells in key order.
    keys = [tuple(k) for k in np.floor((points - [0.01, 0.0, 0.0]) / 0.025).astype(int)]
    cells = sorted(set(keys))
    np.testing.assert_array_equal(counts, [keys.count(k) for k in cells])
    np.testing.assert_allclose(
        centroids, [points[[key == k for key in keys]].mean(axis=0) for k in cells], rtol=0, atol=1e-15
    )
    assert voxel_cells(np.zeros((0, 3)), 0.025, 10)[1].shape == (0,)


@pytest.mark.parametrize("mode", ["surface", "depth"])
def test_observe_cells_adds_the_first_grids_counts_to_the_same_clouds(world: RopeWorld, mode: str) -> None:
    clouds, counts = world.observe_cells(np.random.default_rng(3), 2, mode=mode)  # type: ignore[arg-type]
    expected = world.observe_grids(np.random.default_rng(3), 2, mode=mode)  # type: ignore[arg-type]
    assert len(clouds) == len(expected) == 4
    for got, want in zip(clouds, expected, strict=True):
        np.testing.assert_array_equal(got, want)
    assert counts.shape == (len(clouds[0]),) and np.all(counts >= 1)
    if mode == "surface":
        assert counts.sum() == SMALL.surface_samples  # every sample falls in one cell
    with pytest.raises(InvalidInputError, match="grids: expected an integer >= 1"):
        world.observe_cells(np.random.default_rng(0), 0)


def test_default_rope_cloud_at_most_150_points() -> None:
    w = RopeWorld()
    w.reset(curve(30, 1.0))
    cloud = w.observe(np.random.default_rng(0))
    assert 30 <= len(cloud) <= 150


def test_yank_fault_is_a_result_and_restores_state() -> None:
    # An unslipping grip (no force limit) yanked at 500 m/s tears the rope.
    w = RopeWorld(RopeConfig(n_vertices=20, length=0.38, max_speed=500.0, grip_force_limit=math.inf))
    w.reset(curve())
    e = w.rope_nodes()[0]
    left = GripperTrajectory(poses([e, e, shift(e, -0.3, 0.0, 0.3)]), np.array([1.0, 0.0, 0.0]))
    before = w.get_state()
    result = w.execute(Trajectory(left, parked(w, "right", 3), speed=np.array([1.0, 1.0, 500.0])))
    assert result.status == "sim_fault" and result.fault.kind in ("overstretch", "unstable") and result.fault.message
    assert np.array_equal(w.get_state().physics, before.physics)
    assert w.held_vertices() == {"left": None, "right": None}


def test_mujoco_reset_is_detected_as_fault(world: RopeWorld) -> None:
    nodes = world.rope_nodes()
    world.data.qvel[0] = np.nan  # MuJoCo then resets the data silently (mjWARN_BADQVEL)
    result = world.settle()
    assert result.status == "sim_fault" and result.fault.kind == "unstable"
    assert "mjWARN_BADQVEL" in result.fault.message
    assert np.array_equal(world.rope_nodes(), nodes)  # restored to the state settle() started from


def test_open_gripper_waypoints_outside_the_workspace_are_clamped(world: RopeWorld) -> None:
    """An open gripper holding nothing cannot touch the rope: a far waypoint it only passes is brought into reach;
    one where it closes, or moves holding the rope, is an invalid trajectory."""
    e = world.rope_nodes()[0]
    far = [3.0, -2.0, 1.5]
    hi = world.config.table_size[0] / 2 + world.config.workspace_margin
    ok = world.execute(Trajectory(GripperTrajectory(poses([far, e]), np.ones(2)), parked(world, "right", 2)))
    assert ok.status == "ok" and world.gripper_poses()["left"][:3, 3] == pytest.approx(e)
    passing = world.execute(Trajectory(GripperTrajectory(poses([far]), np.ones(1)), parked(world, "right", 1)))
    assert passing.status == "ok" and world.gripper_poses()["left"][0, 3] == pytest.approx(hi)
    for opening in ([1.0, 0.0], [0.0, 0.0], [0.0, 1.0]):  # closes there; closed on the way there (twice)
        with pytest.raises(InvalidInputError, match=r"left\.T_world_tool\[1\].*outside the workspace"):
            world.execute(Trajectory(GripperTrajectory(poses([e, far]), np.array(opening)), parked(world, "right", 2)))


def pull_apart(world: RopeWorld, *, apart: float = 0.1) -> Trajectory:
    """Grasp vertices 3 and V-4 from above, lift 2 cm, then move each gripper `apart` outwards along the rope's
    end-to-end axis at 0.2 m/s: the span between them would stretch ~1.7x, far past max_stretch."""
    n = world.rope_nodes()
    a, b = n[3], n[-4]
    axis = (b - a) / np.linalg.norm(b - a)
    up = np.array([0.0, 0.0, 0.02])
    op = np.array([1.0, 1.0, 0.0, 0.0, 0.0])
    left = [shift(a, 0, 0, 0.05), a, a, a + up, a + up - apart * axis]
    right = [shift(b, 0, 0, 0.05), b, b, b + up, b + up + apart * axis]
    speed = np.array([0.5, 0.5, 0.5, 0.2, 0.2])
    return Trajectory(GripperTrajectory(poses(left), op), GripperTrajectory(poses(right), op), speed=speed)


def max_stretch(world: RopeWorld) -> float:
    return float(np.linalg.norm(np.diff(world.rope_nodes(), axis=0), axis=1).max()) / world.config.segment_length


def test_two_handed_pull_apart_slips_instead_of_overstretching() -> None:
    rigid = RopeWorld(dataclasses.replace(SMALL, grip_force_limit=math.inf))
    rigid.reset(curve())
    torn = rigid.execute(pull_apart(rigid, apart=0.05))
    assert torn.fault is not None and torn.fault.kind == "overstretch" and torn.slips == ()
    w = RopeWorld(SMALL)
    w.reset(curve())
    traj = pull_apart(w, apart=0.05)
    stretch = []
    original_slide = w._slide

    def watch(*args: object) -> None:
        stretch.append(max_stretch(w))
        original_slide(*args)

    w._slide = watch  # type: ignore[method-assign]
    result = w.execute(traj)
    assert result.fault is None and result.status == "ok"
    assert {e.gripper for e in result.slips} == {"left", "right"}
    assert all(e.kind == "slip" and e.force > SMALL.grip_force_limit for e in result.slips)
    assert max(stretch) < 1.15 < SMALL.max_stretch
    # Each hold slid towards its own end of the rope: the rope between the grippers gained length.
    grasped = {e.gripper: e.vertex for e in result.grasps}
    for g, sign in (("left", -1), ("right", 1)):
        events = [e for e in result.slips if e.gripper == g]
        end = events[-1].vertex
        assert w.held_vertices()[g] == end and end is not None
        assert end == grasped[g] + sign * sum(e.vertices for e in events)


def test_a_hold_pulled_past_the_rope_end_lets_go() -> None:
    w = RopeWorld(SMALL)
    w.reset(curve())
    n = w.rope_nodes()
    a, b = 0.7 * n[0] + 0.3 * n[1], n[-4]  # the left fingers on the rope's first edge
    axis = (b - a) / np.linalg.norm(b - a)
    up = np.array([0.0, 0.0, 0.02])
    op = np.array([1.0, 1.0, 0.0, 0.0, 0.0])
    left = [shift(a, 0, 0, 0.05), a, a, a + up, a + up - 0.1 * axis]
    right = [shift(b, 0, 0, 0.05), b, b, b + up, b + up + 0.1 * axis]
    speed = np.array([0.5, 0.5, 0.5, 0.2, 0.2])
    result = w.execute(Trajectory(GripperTrajectory(poses(left), op), GripperTrajectory(poses(right), op), speed=speed))
    assert result.fault is None and result.status == "ok"
    assert [e.gripper for e in result.grasps[:2]] == ["left", "right"] and result.grasps[0].vertex == 0
    assert w.held_vertices()["left"] is None  # the rope slid out of its fingers ...
    assert any(e.gripper == "left" and e.vertex is None for e in result.slips)  # ... as a recorded slip
    assert max_stretch(w) < SMALL.max_stretch


def test_two_holds_never_share_a_vertex(world: RopeWorld) -> None:
    e = world.rope_nodes()[6]
    both = GripperTrajectory(poses([shift(e, 0, 0, 0.05), e, e]), np.array([1.0, 1.0, 0.0]))
    result = world.execute(Trajectory(both, both))
    held = world.held_vertices()  # both close on vertex 6: the right gripper takes the nearest edge left free
    assert [(g.gripper, g.kind) for g in result.grasps] == [("left", "grasp"), ("right", "grasp")]
    assert abs(held["right"] - held["left"]) >= 2


def test_gentle_lift_holds_without_slipping(world: RopeWorld) -> None:
    result = world.execute(lift_end(world, height=0.15))
    assert result.status == "ok" and result.slips == ()
    world.settle()
    assert world.held_vertices()["left"] == 0
    assert world.rope_nodes()[0, 2] == pytest.approx(SMALL.radius + 0.15, abs=0.005)


def test_slip_replays_bit_identically_from_a_saved_state() -> None:
    w = RopeWorld(SMALL)
    w.reset(curve())
    traj = pull_apart(w)
    grasp, pull = traj.slice(0, 4), traj.slice(4, len(traj))
    assert w.execute(grasp).slips == ()
    state = w.get_state()
    first = w.execute(pull, record_fps=25)
    assert first.slips and first.fault is None
    end = w.get_state()
    other = RopeWorld(SMALL)
    other.set_state(state)
    second = other.execute(pull, record_fps=25)
    assert second.slips == first.slips and second.grasps == first.grasps
    assert np.array_equal(second.frames.rope_nodes, first.frames.rope_nodes)
    assert np.array_equal(other.get_state().physics, end.physics)
    assert np.array_equal(other.get_state().eq_obj2id, end.eq_obj2id)


def test_bad_inputs_rejected(world: RopeWorld) -> None:
    good = curve()
    bad_nodes = [
        (good[:, :2], "rope_nodes"),
        (good[:1], "at least 2"),
        (np.where(np.arange(15)[:, None] == 3, np.nan, good), "NaN"),
        (shift(good, 2.0, 0.0, 0.0), "within the table"),
        (np.zeros((4, 3)), "zero length"),
    ]
    for nodes, msg in bad_nodes:
        with pytest.raises(InvalidInputError, match=msg):
            world.reset(nodes)
    far = poses([[0.0, 0.0, 0.05], [3.0, 0.0, 0.05]])
    with pytest.raises(InvalidInputError, match=r"trajectory\.left\.T_world_tool\[1\].*workspace"):
        world.execute(Trajectory(GripperTrajectory(far, np.array([1.0, 0.0])), parked(world, "right", 2)))
    with pytest.raises(InvalidInputError, match="T_world_tool"):
        sheared = poses([[0.0, 0.0, 0.05]])
        sheared[0, 0, 1] = 0.3
        GripperTrajectory(sheared, np.ones(1))
    with pytest.raises(InvalidInputError, match="trajectory"):
        world.execute("not a trajectory")  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="record_fps"):
        world.execute(lift_end(world), record_fps=-1.0)
    with pytest.raises(InvalidInputError, match="mode"):
        world.observe(np.random.default_rng(0), mode="lidar")  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="rng"):
        world.observe(0)  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="state"):
        world.set_state(RopeWorld().get_state())
    with pytest.raises(InvalidInputError, match="n_vertices"):
        RopeConfig(n_vertices=2)
    assert isinstance(world.get_state(), SimState)
