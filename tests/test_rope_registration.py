"""Rope-aware registration: orders read off clouds, known warps recovered, fallbacks and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from ttviz.errors import InvalidInputError
from ttviz.geometry import arc_fractions, make_pose, resample_polyline, rot_z
from ttviz.registration import (
    EXECUTION,
    SELECTION,
    RopeRegistration,
    RopeShapeError,
    known_registration,
    known_targets,
    nearer_order,
    order_from_nodes,
    order_rope,
    rope_registration,
    tps_rpm_bij,
)
from ttviz.registration import fast as fast_module

RADIUS = 0.008


def _rope(points_xy: np.ndarray, z: np.ndarray | None = None, length: float = 1.0) -> np.ndarray:
    """(51,3) nodes of a rope of `length` along a planar polyline, lying on the table (or at heights z)."""
    p = np.column_stack([points_xy, np.full(len(points_xy), RADIUS) if z is None else z])
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1).sum()
    return resample_polyline(p * (length / seg), 51)


def _cloud(nodes: np.ndarray, rng: np.random.Generator, *, noise: float = 0.002, voxel: float = 0.025) -> np.ndarray:
    """Points all round the rope's tube plus noise, voxel-filtered: what the simulator's observer returns."""
    frac = rng.uniform(0.0, 1.0, 3000)
    axis = np.stack([np.interp(frac, np.linspace(0, 1, len(nodes)), nodes[:, d]) for d in range(3)], axis=1)
    pts = axis + RADIUS * _unit(rng.normal(size=axis.shape)) + rng.normal(0.0, noise, axis.shape)
    _, cell, counts = np.unique(np.floor(pts / voxel), axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, cell.ravel(), pts)
    return sums / counts[:, None]


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _curved() -> np.ndarray:
    t = np.linspace(0.0, 1.0, 200)
    return _rope(np.column_stack([t, 0.25 * np.sin(2.5 * t)]))


def _crossing() -> np.ndarray:
    """A rope with one loop: the nodal cubic (t², t³ − t), strands crossing at right angles, one passing over."""
    t = np.linspace(-1.45, 1.45, 400)
    xy = np.column_stack([t**2, t**3 - t])
    z = RADIUS + 2 * RADIUS * np.exp(-(((t - 1.0) / 0.15) ** 2))
    return _rope(xy, z)


def _fraction_error(order, points: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    truth = arc_fractions(points, nodes)
    a, b = np.abs(order.fraction - truth), np.abs(1.0 - order.fraction - truth)
    return a if a.mean() < b.mean() else b


def _material_error(reg, source_nodes: np.ndarray, target_nodes: np.ndarray) -> np.ndarray:
    return np.linalg.norm(reg.f.transform(source_nodes) - target_nodes, axis=1)


def _rigid(nodes: np.ndarray, theta: float, shift: tuple[float, float, float]) -> np.ndarray:
    T = make_pose(rot_z(theta), np.asarray(shift))
    return nodes @ T[:3, :3].T + T[:3, 3]


def test_order_of_a_curved_rope_matches_its_arc_length():
    rng = np.random.default_rng(0)
    nodes = _curved()
    cloud = _cloud(nodes, rng)
    order = order_rope(cloud)
    assert order.missed <= 0.1 * len(order.beads) and order.fraction.shape == (len(cloud),)
    assert abs(order.length - 1.0) < 0.05
    assert np.percentile(_fraction_error(order, cloud, nodes), 95) < 0.015


def test_order_goes_straight_through_a_self_crossing():
    rng = np.random.default_rng(1)
    nodes = _crossing()
    cloud = _cloud(nodes, rng)
    order = order_rope(cloud)
    err = _fraction_error(order, cloud, nodes)
    # A shortcut at the crossing would misplace a whole loop (errors of ~0.3); points at the crossing itself are
    # ambiguous within a rope diameter or two.
    assert np.percentile(err, 95) < 0.03 and err.max() < 0.06


def test_known_rigid_motion_of_a_looped_rope_is_recovered():
    rng = np.random.default_rng(2)
    x_nodes = _crossing()
    y_nodes = _rigid(x_nodes, 0.6, (0.1, -0.05, 0.0))
    x, y = _cloud(x_nodes, rng), _cloud(y_nodes, rng)
    reg = rope_registration(x, y)
    assert isinstance(reg, RopeRegistration) and reg.fallback is None
    assert np.median(_material_error(reg, x_nodes, y_nodes)) < 0.01
    # With both orders exact (the true nodes), only the cloud's spread round the rope is left.
    exact = rope_registration(x, y, x_order=order_from_nodes(x, x_nodes), y_order=order_from_nodes(y, y_nodes))
    assert np.median(_material_error(exact, x_nodes, y_nodes)) < 0.003


def _bowed_pair(rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """A straight rope and the same rope bowed: nodes (51, 3) each and clouds of both."""
    t = np.linspace(0.0, 1.0, 51)
    x_nodes = _rope(np.column_stack([t, np.zeros_like(t)]))
    # Same material points, re-spaced non-uniformly (inextensibility aside): node i keeps its fraction on y.
    y_nodes = _rope(np.column_stack([t, 0.3 * np.sin(np.pi * t)]))
    return x_nodes, y_nodes, _cloud(x_nodes, rng), _cloud(y_nodes, rng)


def test_material_points_do_not_slide_where_tps_rpm_lets_them():
    """A straight rope pulled along its own axis into a bow: a material point moves along the rope."""
    x_nodes, y_nodes, x, y = _bowed_pair(np.random.default_rng(3))
    rope = np.median(_material_error(rope_registration(x, y), x_nodes, y_nodes))
    plain = np.median(_material_error(tps_rpm_bij(x, y, settings=EXECUTION), x_nodes, y_nodes))
    assert rope < 0.008 and rope < 0.5 * plain


def test_orientation_does_not_depend_on_the_end_an_order_starts_from():
    from dataclasses import replace

    rng = np.random.default_rng(4)
    x_nodes = _crossing()
    y_nodes = _rigid(x_nodes, 0.7, (0.1, 0.3, 0.0))
    x, y = _cloud(x_nodes, rng), _cloud(y_nodes, rng)
    y_order = order_rope(y)
    reversed_order = replace(y_order, beads=y_order.beads[::-1], fraction=1.0 - y_order.fraction)
    a = rope_registration(x, y, y_order=y_order)
    b = rope_registration(x, y, y_order=reversed_order)
    assert a.flipped != b.flipped
    np.testing.assert_allclose(b.f.transform(x_nodes), a.f.transform(x_nodes), atol=1e-9)
    assert np.median(_material_error(a, x_nodes, y_nodes)) < 0.008
    # Reading y's points in another order changes nothing but round-off.
    again = rope_registration(x, y[::-1])
    np.testing.assert_allclose(again.f.transform(x_nodes), a.f.transform(x_nodes), atol=1e-6)


def test_missing_pieces_and_noise_are_tolerated():
    rng = np.random.default_rng(5)
    x_nodes = _crossing()
    y_nodes = _rigid(x_nodes, -0.4, (0.0, 0.2, 0.0))
    x = _cloud(x_nodes, rng, noise=0.004)
    y = _cloud(y_nodes, rng, noise=0.004)
    frac = arc_fractions(y, y_nodes)
    y = y[(frac < 0.30) | (frac > 0.35)]  # a 5 cm occlusion
    reg = rope_registration(x, y)
    assert reg.fallback is None
    assert np.median(_material_error(reg, x_nodes, y_nodes)) < 0.01


def test_library_nodes_give_the_exact_order():
    rng = np.random.default_rng(6)
    nodes = _curved()
    cloud = _cloud(nodes, rng)
    order = order_from_nodes(nodes, nodes)
    np.testing.assert_allclose(order.fraction, np.linspace(0.0, 1.0, 51), atol=1e-4)
    y_nodes = _rigid(nodes, 0.3, (0.05, 0.0, 0.0))
    reg = rope_registration(cloud, _cloud(y_nodes, rng), x_order=order_from_nodes(cloud, nodes))
    assert np.median(_material_error(reg, nodes, y_nodes)) < 0.006


def test_curve_reading_is_arc_length_along_the_closest_segment_past_the_ends():
    from ttviz.registration.rope import curve_reading

    curve = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    # arc lengths 0.25, 1.5, -0.5 (before the first end) and 4.0 (past the last): read 0 and 1 at the extremes
    points = np.array([[0.25, 0.1, 0.0], [1.1, 0.5, 0.0], [-0.5, 0.0, 0.0], [1.0, 3.0, 0.1]])
    np.testing.assert_allclose(curve_reading(points, curve), [0.75 / 4.5, 2.0 / 4.5, 0.0, 1.0])
    # a curve whose parameter slid along the rope (uneven vertices) reads the same arc length
    uneven = np.array([[0.0, 0.0, 0.0], [0.9, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    np.testing.assert_allclose(curve_reading(points, uneven), curve_reading(points, curve), atol=1e-12)


def test_result_has_the_registration_shape_and_is_deterministic():
    rng = np.random.default_rng(7)
    x, y = _cloud(_curved(), rng), _cloud(_rigid(_curved(), 0.2, (0.0, 0.1, 0.0)), rng)
    a, b = rope_registration(x, y), rope_registration(x, y)
    assert a.corr.shape == (len(x), len(y)) and np.all(a.corr >= 0) and np.all(a.corr.sum(axis=1) <= 1 + 1e-9)
    np.testing.assert_array_equal(a.f.w, b.f.w)
    np.testing.assert_array_equal(a.g.w, b.g.w)
    assert a.cost == b.cost and a.cost >= 0
    assert a.agreement > 0.95 and a.y_fraction.shape == (len(y),)
    # g maps y back onto x.
    assert np.median(np.linalg.norm(a.g.transform(a.f.transform(x)) - x, axis=1)) < 0.005
    from dataclasses import replace

    objective = rope_registration(x, y, settings=replace(SELECTION, cost="objective"))
    assert np.isfinite(objective.cost) and objective.cost > 0


def test_too_few_points_and_separate_pieces_fall_back_or_raise():
    rng = np.random.default_rng(8)
    nodes = _curved()
    few = _cloud(nodes, rng)[::20]
    with pytest.raises(RopeShapeError, match="at least 10"):
        rope_registration(few, _cloud(nodes, rng), on_failure="raise")
    reg = rope_registration(few, _cloud(nodes, rng))
    assert reg.fallback is not None and "at least 10" in reg.fallback
    # Two ropes 30 cm apart are not one curve.
    t = np.linspace(0.0, 1.0, 100)
    half = _rope(np.column_stack([t, np.zeros_like(t)]), length=0.5)
    two = np.concatenate([_cloud(half, rng), _cloud(half + np.array([0.0, 0.3, 0.0]), rng)])
    with pytest.raises(RopeShapeError, match="not one curve"):
        order_rope(two, name="y")
    x = _cloud(nodes, rng)
    reg = rope_registration(x, two)
    assert "not one curve" in reg.fallback
    np.testing.assert_array_equal(reg.corr, tps_rpm_bij(x, two, settings=EXECUTION).corr)


def test_bad_input_is_rejected_clearly():
    rng = np.random.default_rng(9)
    x = _cloud(_curved(), rng)
    with pytest.raises(InvalidInputError, match="x: expected an \\(N, 3\\) array"):
        rope_registration(x[:, :2], x)
    bad = x.copy()
    bad[3, 1] = np.nan
    with pytest.raises(InvalidInputError, match="y: contains NaN"):
        rope_registration(x, bad)
    with pytest.raises(InvalidInputError, match="prior_width"):
        rope_registration(x, x, prior_width=0.0)
    with pytest.raises(InvalidInputError, match="on_failure"):
        rope_registration(x, x, on_failure="ignore")  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="settings"):
        rope_registration(x, x, settings="execution")  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="x_order"):
        rope_registration(x, x, x_order=order_rope(x[:50]))


def test_engine_transfer_and_policy_take_the_rope_option():
    from ttviz.engine.presets import VARIANTS, Policy
    from ttviz.engine.transfer import transfer
    from ttviz.library import Library, LibraryEntry
    from ttviz.trajectory import GripperTrajectory, Trajectory

    rng = np.random.default_rng(10)
    nodes = _curved()
    y_nodes = _rigid(nodes, 0.3, (0.05, 0.02, 0.0))
    grasp = nodes[[10, 40]]
    T = np.stack([make_pose(np.eye(3), p) for p in grasp])
    traj = Trajectory(GripperTrajectory(T, np.array([1.0, 0.0])), GripperTrajectory(T, np.array([1.0, 0.0])), None)
    entry = LibraryEntry("A", 0, None, "A", _cloud(nodes, rng), nodes, traj)
    out = transfer(Library((entry,)), entry, _cloud(y_nodes, rng), mode="iterated", registration="rope")
    np.testing.assert_allclose(out.trajectory.left.T_world_tool[:, :3, 3], y_nodes[[10, 40]], atol=0.01)
    assert VARIANTS["rope"].registration == "rope"
    with pytest.raises(InvalidInputError, match="registration"):
        Policy(registration="cpd")  # type: ignore[arg-type]


def test_known_targets_follow_the_rope_parameterisation() -> None:
    from ttviz.geometry import point_at_fraction

    demo, test = _curved(), _rigid(_crossing(), 0.4, (0.1, 0.0, 0.0))
    rng = np.random.default_rng(12)
    frac = rng.uniform(0, 1, 40)
    lift = rng.uniform(-RADIUS, RADIUS, 40)
    cloud = point_at_fraction(demo, frac) + np.column_stack([np.zeros((40, 2)), lift])
    expected = point_at_fraction(test, frac)
    expected[:, 2] += lift
    np.testing.assert_allclose(known_targets(cloud, demo, test), expected, atol=1e-9)
    # Same rope: the targets are the points themselves.
    np.testing.assert_allclose(known_targets(cloud, demo, demo), cloud, atol=1e-9)


def test_known_registration_recovers_a_translation_from_either_end():
    from ttviz.geometry import point_at_fraction

    rng = np.random.default_rng(13)
    x_nodes = _curved()
    shift = np.array([0.12, -0.07, 0.0])
    # Points on the centre line and above it: their images are known exactly (a point beside it maps onto it).
    x = point_at_fraction(x_nodes, rng.uniform(0, 1, 120))
    x[:, 2] += rng.uniform(0, RADIUS, 120)
    y = x + shift
    for y_nodes in (x_nodes + shift, (x_nodes + shift)[::-1]):  # a rope numbered from its other end
        np.testing.assert_array_equal(nearer_order(x_nodes, y_nodes), x_nodes + shift)
        np.testing.assert_array_equal(nearer_order(x_nodes[::2], y_nodes), x_nodes + shift)  # ends decide
        reg = known_registration(x, x_nodes, y, y_nodes)
        # Translation is not regularised: the fit to exact images is exact.
        np.testing.assert_allclose(reg.f.transform(x_nodes), x_nodes + shift, atol=1e-6)
        np.testing.assert_allclose(reg.g.transform(y), x, atol=1e-6)
        assert reg.corr.shape == (len(x), len(y)) and np.isfinite(reg.cost) and len(reg.trace.cost) == 0


def test_known_correspondences_beat_both_registrations_on_a_bowed_rope():
    x_nodes, y_nodes, x, y = _bowed_pair(np.random.default_rng(14))
    known = np.median(_material_error(known_registration(x, x_nodes, y, y_nodes), x_nodes, y_nodes))
    rope = np.median(_material_error(rope_registration(x, y), x_nodes, y_nodes))
    assert known < 0.003 and known < rope


def test_known_registration_rejects_bad_nodes():
    x_nodes = _curved()
    x = _cloud(x_nodes, np.random.default_rng(15))
    with pytest.raises(InvalidInputError, match="y_nodes"):
        known_registration(x, x_nodes, x, x_nodes[:1])
    with pytest.raises(InvalidInputError, match="x_nodes"):
        known_registration(x, np.full((5, 3), np.nan), x, x_nodes)


def test_engine_transfer_takes_the_known_option_only_with_the_test_nodes():
    from ttviz.engine.presets import VARIANTS
    from ttviz.engine.transfer import transfer
    from ttviz.library import Library, LibraryEntry
    from ttviz.trajectory import GripperTrajectory, Trajectory

    rng = np.random.default_rng(16)
    nodes = _curved()
    y_nodes = _rigid(nodes, 0.3, (0.05, 0.02, 0.0))
    T = np.stack([make_pose(np.eye(3), p) for p in nodes[[10, 40]]])
    traj = Trajectory(GripperTrajectory(T, np.array([1.0, 0.0])), GripperTrajectory(T, np.array([1.0, 0.0])), None)
    entry = LibraryEntry("A", 0, None, "A", _cloud(nodes, rng), nodes, traj)
    y = _cloud(y_nodes, rng)
    out = transfer(Library((entry,)), entry, y, mode="iterated", registration="known", test_nodes=y_nodes)
    np.testing.assert_allclose(out.trajectory.left.T_world_tool[:, :3, 3], y_nodes[[10, 40]], atol=0.005)
    assert VARIANTS["known"].registration == "known"
    with pytest.raises(InvalidInputError, match="test rope's nodes"):
        transfer(Library((entry,)), entry, y, mode="iterated", registration="known")


@pytest.mark.slow
def test_correspondence_bench_prints_one_json_object(capsys):
    import json

    from ttviz.bench.correspondence import BenchCorrespondenceConfig, main

    assert main(BenchCorrespondenceConfig(n_tasks=1, n_entries=1)) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["groups"]) == {"perturbed", "step0", "step1", "step2"}
    for group in out["groups"].values():
        assert {"tps_rpm", "rope", "rope_nodes", "true_tps"} <= set(group)
        assert group["true_tps"]["material"]["median_mm"] < 5.0
    with pytest.raises(InvalidInputError, match="n_tasks"):
        main(BenchCorrespondenceConfig(n_tasks=0))


@pytest.fixture(scope="module")
def kernels():

    module = fast_module.rope_kernels()
    assert module is not None, "numba is a dependency: the compiled rope kernels must load here"
    return module


def _plain_order(cloud: np.ndarray, monkeypatch: pytest.MonkeyPatch):
    from ttviz.registration import rope_order

    with monkeypatch.context() as m:
        m.setattr(rope_order, "rope_kernels", lambda: None)
        return order_rope(cloud)


def _assert_same_order(cloud: np.ndarray, monkeypatch: pytest.MonkeyPatch, kernels) -> None:
    """The compiled path reads the cloud exactly as the plain Python path: same beads, path, fractions, bit for bit."""
    from ttviz.registration import rope_order

    pts = np.asarray(cloud, dtype=np.float64)
    spacing = float(np.median(rope_order.cKDTree(pts).query(pts, k=2)[0][:, 1]))
    beads, label = rope_order._beads(pts, rope_order._BEAD_RADIUS * spacing, None)
    fast_beads, fast_label = rope_order._beads(pts, rope_order._BEAD_RADIUS * spacing, kernels)
    np.testing.assert_array_equal(fast_beads, beads)
    np.testing.assert_array_equal(fast_label, label)
    if len(beads) >= 3:
        dist = np.linalg.norm(beads[:, None] - beads[None], axis=2)
        assert kernels._starts(dist, rope_order._STARTS).tolist() == rope_order._starts(dist)
    try:
        plain = _plain_order(cloud, monkeypatch)
    except RopeShapeError as exc:
        with pytest.raises(RopeShapeError) as fast:
            order_rope(cloud)
        assert str(fast.value) == str(exc)
        return
    fast = order_rope(cloud)
    for field in ("beads", "fraction", "bead_fraction"):
        np.testing.assert_array_equal(getattr(fast, field), getattr(plain, field))
    assert (fast.length, fast.missed) == (plain.length, plain.missed)


def _synthetic_clouds() -> list[np.ndarray]:
    """Straight, curved, bowed, looped and spiral ropes, at several noise levels and voxel sizes, some with pieces
    missing; then exactly regular clouds (many tied distances) and clouds of only a few beads."""
    rng = np.random.default_rng(11)
    t = np.linspace(0.0, 1.0, 200)
    ring = 0.2 + 0.3 * t
    shapes = [
        _rope(np.column_stack([t, np.zeros_like(t)])),
        _curved(),
        _crossing(),
        _rope(np.column_stack([t, 0.3 * np.sin(np.pi * t)])),
        _rope(np.column_stack([ring * np.cos(4 * np.pi * t), ring * np.sin(4 * np.pi * t)]), length=1.5),
    ]
    clouds = []
    for nodes in shapes:
        for noise, voxel in ((0.001, 0.015), (0.002, 0.025), (0.004, 0.035)):
            cloud = _cloud(_rigid(nodes, rng.uniform(-3.0, 3.0), (0.1, 0.0, 0.0)), rng, noise=noise, voxel=voxel)
            frac = arc_fractions(cloud, nodes)
            clouds += [cloud, cloud[(frac < 0.4) | (frac > 0.45)], cloud[::-1]]
    grid = np.stack(np.meshgrid(np.arange(24.0), np.arange(3.0), [0.0], indexing="ij"), axis=-1).reshape(-1, 3)
    clouds += [grid / 64, np.column_stack([np.arange(60.0) / 32, np.zeros(60), np.zeros(60)])]
    angle = np.linspace(0.0, 2 * np.pi, 80, endpoint=False)
    clouds.append(np.column_stack([np.cos(angle), np.sin(angle), np.zeros(80)]))
    for _ in range(12):  # 3 to 8 beads: scipy's shortest_path takes Floyd–Warshall for the fewest
        n = int(rng.integers(10, 30))
        xs = np.sort(rng.uniform(0.0, 0.02 * rng.integers(1, 5), n))
        clouds.append(np.column_stack([xs, rng.normal(0.0, 0.002, (n, 2))]))
    return clouds


def test_compiled_kernels_read_ropes_exactly_as_the_plain_path(monkeypatch, kernels):
    for cloud in _synthetic_clouds():
        _assert_same_order(cloud, monkeypatch, kernels)


@pytest.mark.slow
def test_compiled_kernels_read_the_shipped_library_exactly_as_the_plain_path(monkeypatch, kernels):
    from ttviz.assets import default_library
    from ttviz.library import load_library

    for entry in load_library(default_library()).entries:
        _assert_same_order(entry.cloud, monkeypatch, kernels)


def test_compiled_starts_break_ties_as_scipy(kernels):
    from ttviz.registration import rope_order

    rng = np.random.default_rng(12)
    for k in range(3, 12):
        for _ in range(20):
            # Integer coordinates: many distances tie exactly, and which tied edge joins the tree decides the starts.
            beads = rng.integers(0, 4, (k, 3)).astype(float) if rng.random() < 0.5 else rng.normal(size=(k, 3))
            dist = np.linalg.norm(beads[:, None] - beads[None], axis=2)
            assert kernels._starts(dist, rope_order._STARTS).tolist() == rope_order._starts(dist)


def test_default_order_is_the_compiled_one_and_without_numba_the_plain_one_with_one_warning(monkeypatch, kernels):
    import sys
    import warnings

    cloud = _cloud(_crossing(), np.random.default_rng(13))
    fast = order_rope(cloud)
    monkeypatch.setitem(sys.modules, "numba", None)  # `import numba` raises ImportError
    monkeypatch.delitem(sys.modules, "ttviz.registration._rope_kernels", raising=False)
    monkeypatch.setattr(fast_module, "_LOADED", {})
    with pytest.warns(RuntimeWarning, match=r"_rope_kernels unavailable \(ModuleNotFoundError.*plain Python path"):
        plain = order_rope(cloud)
    assert fast_module.rope_kernels() is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = order_rope(cloud)
    for order in (plain, again):
        np.testing.assert_array_equal(order.fraction, fast.fraction)
        np.testing.assert_array_equal(order.beads, fast.beads)


def test_compiled_beam_search_and_2opt_break_ties_as_the_plain_code(kernels):
    """Beads on an integer lattice: links, turns and prices tie exactly, so only the same tie-breaking (stable
    sorts, the first state per head bead) gives the same paths."""
    from ttviz.registration import rope_order

    rng = np.random.default_rng(14)
    values = rng.integers(0, 3, 40).astype(float)
    out = np.empty(40, dtype=np.int64)
    for n, count in ((40, 3), (40, 40), (2, 3), (0, 3)):
        size = kernels._head(values, n, count, out)
        np.testing.assert_array_equal(out[:size], np.argsort(values[:n], kind="stable")[:count])
    lattice = np.stack(np.meshgrid(np.arange(4), np.arange(4), np.arange(2), indexing="ij"), -1).reshape(-1, 3)
    for trial in range(150):
        if trial % 3 == 0:
            beads = np.column_stack([np.arange(20), np.arange(20) % 2, np.zeros(20)])[: 3 + trial % 18]  # zigzag
        else:
            beads = lattice[rng.choice(len(lattice), int(rng.integers(3, len(lattice))), replace=False)]
        beads = beads.astype(float)
        dist = np.linalg.norm(beads[:, None] - beads[None], axis=2)
        spacing = float(np.median(np.partition(dist + np.diag(np.full(len(beads), np.inf)), 1, axis=1)[:, 0]))
        assert list(rope_order._trace(beads, dist, spacing, kernels)) == rope_order._trace(beads, dist, spacing, None)
        path, sparse = rng.permutation(len(beads)), rng.random(len(beads)) < 0.5
        fast = rope_order._untangle(dist, path, spacing, sparse, kernels)
        assert list(fast) == rope_order._untangle(dist, list(path), spacing, sparse, None)


def test_inside_a_knot_the_warp_reading_overrides_a_slid_stretch_of_y_order(monkeypatch) -> None:
    """A tucked library state (3 crossings) moved rigidly; y's order given with a stretch slid by 5 cm (inside
    `TEMPLATE_TOL`, as the beam search misreads knots): only the knot rule lets the warp's reading replace it."""
    import dataclasses

    from ttviz.assets import default_library
    from ttviz.knots import crossings
    from ttviz.library import load_library
    from ttviz.registration import rope

    entry = next(e for e in load_library(default_library()).entries if e.step == 2)
    assert len(crossings(entry.nodes)) >= rope.KNOTTED_CROSSINGS
    rng = np.random.default_rng(8)
    x_nodes, y_nodes = entry.nodes, _rigid(entry.nodes, 0.4, (0.05, -0.03, 0.0))
    x, y = _cloud(x_nodes, rng), _cloud(y_nodes, rng)
    y_true = order_from_nodes(y, y_nodes)
    stretch = (y_true.fraction > 0.4) & (y_true.fraction < 0.6)
    slid = dataclasses.replace(y_true, fraction=np.where(stretch, y_true.fraction + 0.05, y_true.fraction), exact=False)
    s = np.linspace(0.0, 1.0, len(x_nodes))
    inside = (s > 0.42) & (s < 0.58)

    def stretch_error() -> float:
        reg = rope_registration(x, y, x_order=order_from_nodes(x, x_nodes), y_order=slid)
        return float(np.median(_material_error(reg, x_nodes, y_nodes)[inside]))

    with_rule = stretch_error()
    monkeypatch.setattr(rope, "KNOTTED_CROSSINGS", 10**6)
    assert with_rule < 0.005 and stretch_error() > 0.03  # measured: 3.0 and 48 mm


def test_a_cloud_crosses_itself_exactly_where_its_rope_does() -> None:
    """Every shipped library cloud (flat at step 0, looped, tucked): raised points mark the crossings of the rope's
    own nodes."""
    from ttviz.assets import default_library
    from ttviz.knots import crossings
    from ttviz.library import load_library
    from ttviz.registration.rope import crosses_itself

    entries = load_library(default_library()).entries
    assert [crosses_itself(e.cloud) for e in entries] == [len(crossings(e.nodes)) > 0 for e in entries]
    assert {e.step for e in entries} == {0, 1, 2}
    assert not crosses_itself(_cloud(_curved(), np.random.default_rng(3)))


def test_a_flat_rope_against_a_knotted_one_reads_y_by_its_own_order(monkeypatch) -> None:
    """Demonstration 4 before its first step (flat) and after its tuck: TPS-RPM's warp between the two shapes is no
    reading of y, so y's own order is used throughout, and the material points land near their places."""
    from ttviz.assets import default_library
    from ttviz.library import load_library
    from ttviz.registration import rope

    library = load_library(default_library())
    flat, tucked = (library.get(library.demos[4].entry_ids[k]) for k in (0, 2))

    def error() -> tuple[float, float]:
        reg = rope_registration(flat.cloud, tucked.cloud, x_order=order_from_nodes(flat.cloud, flat.nodes))
        return float(np.median(_material_error(reg, flat.nodes, tucked.nodes))), reg.agreement

    with_rule, agreement = error()
    monkeypatch.setattr(rope, "crosses_itself", lambda points: False)
    without, _ = error()
    assert agreement == 1.0 and with_rule < 0.012 and without > 0.03  # measured: 7.1 and 54.7 mm


def test_smoothing_spline_is_scipys_make_smoothing_spline() -> None:
    from scipy.interpolate import make_smoothing_spline

    from ttviz.registration.spline import smoothing_spline

    rng = np.random.default_rng(5)
    for n, lam in ((5, 1e-3), (12, 1e-6), (130, 1e-5), (130, 1e-2)):
        t = np.sort(rng.uniform(0.0, 1.0, n))
        values = rng.normal(size=(n, 3))
        at = np.concatenate([t, rng.uniform(t[0], t[-1], 40)])
        np.testing.assert_allclose(
            smoothing_spline(t, values, at, lam=lam), make_smoothing_spline(t, values, lam=lam)(at), atol=1e-8
        )


def test_curve_points_follow_a_bend_where_chords_cut_it() -> None:
    """Points every 2.5 cm on a circle of radius 4 cm (a tight loop): the centre line between two of them stays
    within 1 mm of the circle, where their midpoint lies 2 mm inside it."""
    from ttviz.registration.rope import curve_points

    radius, length = 0.04, 2 * np.pi * 0.04
    s = np.linspace(0.0, 1.0, 11)
    angle = s * 2 * np.pi
    points = np.column_stack([radius * np.cos(angle), radius * np.sin(angle), np.zeros_like(s)])
    mid = 0.5 * (s[3:8] + s[4:9])
    on_curve = curve_points(s, points, mid, length=length)
    chord = 0.5 * (points[3:8] + points[4:9])
    assert np.all(radius - np.linalg.norm(chord, axis=1) > 0.0019)
    assert np.all(np.abs(np.linalg.norm(on_curve, axis=1) - radius) < 0.001)  # measured: 0.42 mm
