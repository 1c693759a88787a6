"""Scripted overhand expert: ties knots in the simulator, replays open-loop, and the shipped library reproduces."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from ttviz.errors import InvalidInputError
from ttviz.expert import (
    INITIAL_KINDS,
    ExpertSettings,
    StepContext,
    initial_rope,
    make_candidate,
    plan_loop,
    replay,
    tie_overhand,
    with_original_counts,
    xy_crossings,
)
from ttviz.expert.steps import _step_loop
from ttviz.geometry import polyline_length
from ttviz.knots import is_overhand, knot_determinant
from ttviz.library import Library, load_library
from ttviz.tasks import xy_self_intersects

SHIPPED = Path(__file__).resolve().parents[1] / "assets" / "demos" / "default"


@pytest.mark.parametrize("kind", INITIAL_KINDS)
def test_initial_ropes_fit_the_table_and_are_seeded(kind) -> None:
    for seed in range(20):
        a = initial_rope(kind, np.random.default_rng(seed))
        b = initial_rope(kind, np.random.default_rng(seed))
        np.testing.assert_array_equal(a, b)
        assert a.shape == (51, 3)
        assert abs(polyline_length(a) - 1.0) < 1e-9
        assert np.all(np.abs(a[:, 0]) <= 0.8 - 0.15 + 1e-9) and np.all(np.abs(a[:, 1]) <= 0.6 - 0.15 + 1e-9)
    with pytest.raises(InvalidInputError, match="kind"):
        initial_rope("spiral", np.random.default_rng(0))  # type: ignore[arg-type]


@pytest.mark.slow
def test_the_loop_step_stays_on_the_table_for_ropes_along_its_edges(world) -> None:
    """The executed loop step (not the planner's own footprint) keeps both grippers inside the table's margin, for
    straight ropes along both long edges, where an unturned sweep would leave the table."""
    s = ExpertSettings()
    hx, hy = world.config.table_size[0] / 2, world.config.table_size[1] / 2
    for y in (0.45, -0.45):
        x = np.linspace(-0.5, 0.5, 51)
        world.reset(np.stack([x, np.full(51, y), np.full(51, 0.008)], axis=1))
        plan = plan_loop(world.rope_nodes(), (hx, hy), s)
        assert abs(plan.u[0]) < 0.99  # turned away from the edge
        world.move_grippers_away()
        executed = _step_loop(StepContext.start(world, plan, s))
        for g in ("left", "right"):  # every waypoint where the gripper holds the rope
            gt = executed.gripper(g)
            xy = gt.positions[gt.opening < 0.5, :2]
            assert len(xy) > 3
            assert np.all(np.abs(xy[:, 0]) <= hx - s.table_margin + 1e-9)
            assert np.all(np.abs(xy[:, 1]) <= hy - s.table_margin + 1e-9)
    # across the middle of the table the plan keeps the rope's own direction
    x = np.linspace(-0.5, 0.5, 51)
    middle = plan_loop(np.stack([x, np.zeros(51), np.full(51, 0.008)], axis=1), (hx, hy), s)
    assert abs(middle.u[0]) > 0.99


def test_xy_crossings_over_under() -> None:
    # the rope comes back across its first segment once, higher on the second pass
    nodes = np.array([[0, 0, 0.008], [1, 0, 0.008], [1, 1, 0.008], [0.5, 1, 0.03], [0.5, -1, 0.03]], dtype=float)
    cs = xy_crossings(nodes)
    assert len(cs) == 1 and cs[0].over == "upper"
    np.testing.assert_allclose([cs[0].lower, cs[0].upper], [0.5 / 4.5, 3.5 / 4.5], rtol=1e-3)
    np.testing.assert_allclose(cs[0].position, [0.5, 0.0])


@pytest.fixture(scope="module")
def world():
    from ttviz.sim import RopeWorld

    return RopeWorld()


@pytest.mark.slow
def test_expert_ties_and_replays_open_loop(world) -> None:
    """One tie from a U-shaped rope; the stored trajectories replay to the same states and the same knot; the
    loose loop after step 1 is not a knot, the tied rope is (issue 5: simulator ropes)."""
    world.reset(initial_rope("u_shape", np.random.default_rng(123)))
    initial = world.rope_nodes()
    run = tie_overhand(world, initial, np.random.default_rng(1))
    assert run.failure is None, run.failure
    assert run.tied and [st.determinant_after for st in run.steps][-1] == 3
    assert is_overhand(run.final_nodes) and knot_determinant(run.final_nodes) == 3
    loose_loop = run.steps[1].nodes  # the rope after step 1: one crossing, a loop, no knot
    assert len(xy_crossings(loose_loop)) >= 1 and not is_overhand(loose_loop)
    assert knot_determinant(loose_loop) == 1
    assert not is_overhand(initial) and not xy_self_intersects(initial)
    for st in run.steps:  # the grippers open and close inside each step (several grasp events)
        closes = np.diff((st.trajectory.left.opening < 0.5).astype(int)) > 0
        assert closes.sum() >= 1
    rp = replay(world, initial, [st.trajectory for st in run.steps], np.random.default_rng(2))
    assert rp.tied and rp.sim_error is None
    for a, st in zip(rp.nodes, run.steps, strict=True):
        np.testing.assert_array_equal(a, st.nodes)
    np.testing.assert_array_equal(rp.final_nodes, run.final_nodes)


@pytest.mark.slow
def test_shipped_library_matches_its_generating_command(world) -> None:
    lib = load_library(SHIPPED)
    meta = lib.meta
    assert meta["command"] == "ttviz demos generate --n 36 --seed 0 --out assets/demos/default"
    assert meta["n"] == 36 and meta["seed"] == 0 and len(lib.demos) == 36 and len(lib.entries) == 108
    assert meta["expert_settings"] == ExpertSettings().__dict__
    assert meta["candidates_tried"] == meta["n"] + len(meta["failures"])
    assert {d["kind"] for d in meta["demos"]} == set(INITIAL_KINDS)
    # spot check: regenerate demonstration 0 from its candidate index and compare every array bit for bit
    first = meta["demos"][0]
    cand = make_candidate(world, meta["seed"], first["candidate"])
    assert cand.outcome == "accepted" and cand.identical
    demo = lib.demos[0]
    np.testing.assert_array_equal(demo.initial_nodes, cand.initial_nodes)
    for j, eid in enumerate(demo.entry_ids):
        e = lib.get(eid)
        assert e.step == j and e.is_original and e.root == eid
        np.testing.assert_array_equal(e.cloud, cand.replay.clouds[j])
        np.testing.assert_array_equal(e.nodes, cand.replay.nodes[j])
        np.testing.assert_array_equal(e.cell_counts, cand.replay.cell_counts[j])
        # The planning math (rotations from tangents) may differ in the last bit between numpy/scipy builds; the
        # simulator's outputs above must not.
        st = cand.run.steps[j].trajectory
        for g in ("left", "right"):
            np.testing.assert_allclose(e.trajectory.gripper(g).T_world_tool, st.gripper(g).T_world_tool, atol=1e-12)
            np.testing.assert_array_equal(e.trajectory.gripper(g).opening, st.gripper(g).opening)
        np.testing.assert_array_equal(e.trajectory.speed, st.speed)
    assert list(cand.replay.determinants) == first["determinants"]


def test_original_cell_counts_redraw_the_stored_clouds(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from ttviz import cli
    from ttviz.sim import RopeConfig

    shipped = load_library(SHIPPED)
    lib = Library(tuple(dataclasses.replace(e, cell_counts=None) for e in shipped.entries), shipped.demos, shipped.meta)
    counted = with_original_counts(lib)
    samples = RopeConfig().surface_samples
    for e, c in zip(shipped.entries, counted.entries, strict=True):
        assert np.array_equal(c.cloud, e.cloud) and np.array_equal(c.cell_counts, e.cell_counts)  # the shipped ones
        assert c.cell_counts.sum() == samples and c.cell_counts.min() >= 1  # every sample lands in a kept cell
    # `ttviz demos counts` writes the same library.
    assert cli.main(["demos", "counts", str(SHIPPED), "--out", str(tmp_path / "counted")]) == 0
    assert "108/108 original entries' clouds redrawn bit for bit" in capsys.readouterr().out
    back = load_library(tmp_path / "counted")
    for a, b in zip(back.entries, counted.entries, strict=True):
        np.testing.assert_array_equal(a.cell_counts, b.cell_counts)
    # A cloud the redraw does not give, or a library without its generation seeds, is refused by name.
    first = lib.entries[4]
    moved = dataclasses.replace(first, cloud=first.cloud + 1e-9)
    edited = Library(tuple(moved if e.id == first.id else e for e in lib.entries), lib.demos, lib.meta)
    with pytest.raises(InvalidInputError, match=rf"^entry '{first.id}': field 'cloud': the replay's observation drawn"):
        with_original_counts(edited)
    unseeded = Library(lib.entries, lib.demos, {k: v for k, v in lib.meta.items() if k != "seed"})
    with pytest.raises(InvalidInputError, match=r"^library meta: fields 'seed' and 'demos': expected"):
        with_original_counts(unseeded)
