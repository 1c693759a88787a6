"""Scan transfer: a saved observation gives the attempt's own choice and trajectory; ropes fitted to clouds;
`ttviz transfer` end to end (file, recording, simulated knot)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from conftest import ObserveOnly

from ttviz import cli
from ttviz.assets import default_eval_tasks, default_library
from ttviz.engine.attempt import AttemptIdentity, run_attempt
from ttviz.engine.presets import VARIANTS, Policy
from ttviz.errors import InvalidInputError
from ttviz.geometry import arc_fractions
from ttviz.library import Library, load_library
from ttviz.rope_fit import fit_rope, order_along_curve
from ttviz.scan.clouds import save_cloud
from ttviz.scan.pipeline import library_rope_config, transfer_to_cloud
from ttviz.scan.prepare import ObservationDensity, load_test_cloud
from ttviz.scan.trajectory_file import load_trajectory_file
from ttviz.scan.upload import scan_scene, trajectory_download


@pytest.fixture(scope="module")
def library() -> Library:
    return load_library(default_library())


@pytest.fixture(scope="module")
def small_library(library: Library) -> Library:
    """The first four demonstrations (12 entries): selection over them takes a fraction of a second."""
    return Library(library.entries[:12], library.demos[:4], library.meta)


@pytest.mark.parametrize("suffix", [".pcd", ".ply"])
def test_saved_observation_gives_the_attempts_selection_and_trajectory(tmp_path, small_library, suffix):
    from ttviz.sim import RopeWorld
    from ttviz.tasks import load_tasks

    rope_config = library_rope_config(small_library)
    world = RopeWorld(rope_config)
    nodes = load_tasks(default_eval_tasks()).initial_nodes[3]
    # A saved observation is the downsampled cloud, not the sensed points: only a one-grid attempt with uniform cell
    # weights is reproducible from it (a scan file holds the sensed points, which `grids` downsamples again and
    # counts per cell; checked below).
    policy = dataclasses.replace(VARIANTS["iterated"], grids=1, cell_weights="uniform", cost_weights="uniform")
    identity = AttemptIdentity("k", "eval", "iterated", None, None, 0, "eval", 3)
    record = run_attempt(ObserveOnly(world), small_library, nodes, policy, (7, 3), identity=identity, max_steps=1)
    step = record.steps[0]
    assert step.status == "invalid_transfer"  # the proxy refused to execute: selection and transfer ran
    path = tmp_path / f"observed{suffix}"
    save_cloud(path, record.payload[0].cloud)

    cloud = load_test_cloud(path, ObservationDensity.of(rope_config))
    assert np.array_equal(cloud.points, record.payload[0].cloud)
    result = transfer_to_cloud(small_library, cloud.points, policy, k=len(step.top))
    assert result.chosen == step.chosen
    assert result.top == step.top
    assert result.transfer.reg_cost == step.reg_cost
    for g in ("left", "right"):
        ours, theirs = result.transfer.trajectory.gripper(g), step.trajectory.gripper(g)
        assert np.array_equal(ours.T_world_tool, theirs.T_world_tool)
        assert np.array_equal(ours.opening, theirs.opening)
    two = load_test_cloud(path, ObservationDensity.of(rope_config), grids=2)
    assert np.array_equal(two.points, cloud.points) and len(two.grid_clouds) == 3
    assert np.all(cloud.cell_counts == 1)  # each saved centroid alone in its cell


def _loop_curve(n: int = 600) -> tuple[np.ndarray, int, int]:
    """(n, 3) points of a rope with one loop, and the indices of its two points over the crossing in plan view:
    the strand of the first lies a rope diameter (16 mm) above the second there."""
    t = np.linspace(0, 1, n)
    xy = np.stack([0.6 * (t - 0.5) + 0.15 * np.sin(2 * np.pi * t), 0.15 * (1 - np.cos(2 * np.pi * t))], axis=1)
    plan = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    far = np.abs(t[:, None] - t[None]) > 0.2
    i, j = sorted(np.unravel_index(np.argmin(np.where(far, plan, np.inf)), plan.shape))
    z = 0.008 + 0.016 * np.exp(-(((t - t[i]) / 0.03) ** 2))
    return np.concatenate([xy, z[:, None]], axis=1), int(i), int(j)


def _length(pts: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


def test_ordering_follows_the_rope_through_its_crossing():
    pts, _, _ = _loop_curve()
    sample = np.sort(np.random.default_rng(0).permutation(len(pts))[:200])
    order = order_along_curve(pts[sample], spacing=0.025)
    along = sample[order] if sample[order][0] < sample[order][-1] else sample[order][::-1]
    assert along[0] < 0.05 * len(pts) and along[-1] > 0.95 * len(pts)
    assert np.all(np.diff(along) > 0), "the walk must not turn into the other strand at the crossing"


def test_fitted_rope_keeps_the_crossing_the_cloud_shows():
    pts, i, j = _loop_curve()
    fit = fit_rope(pts, n_vertices=51, length=_length(pts), radius=0.008, table_height=0.0, spacing=0.025)
    assert fit.crossings == 1
    frac = arc_fractions(fit.nodes, pts)
    cross = arc_fractions(pts[[i, j]], pts)
    if frac[0] > frac[-1]:
        frac = frac[::-1]
        nodes = fit.nodes[::-1]
    else:
        nodes = fit.nodes
    assert np.all(np.diff(frac) > 0)
    over = np.abs(frac - cross[0]) < 0.03
    under = np.abs(frac - cross[1]) < 0.03
    assert over.any() and under.any()
    assert nodes[over, 2].max() >= nodes[under, 2].max() + 2 * 0.008 - 1e-9


def test_clouds_that_are_not_one_rope_are_rejected():
    s = np.linspace(0, 1, 60)
    two = np.concatenate([np.stack([s * 0.4, 0 * s, 0 * s + 0.008], 1), np.stack([s * 0.4, 0 * s + 0.3, 0 * s], 1)])
    with pytest.raises(InvalidInputError, match=r"not one curve: .* points lie farther"):
        fit_rope(two, n_vertices=51, length=0.8, radius=0.008, table_height=0.0, spacing=0.025)
    short = np.stack([s * 0.4, 0 * s, 0 * s + 0.008], 1)
    with pytest.raises(InvalidInputError, match=r"walked along it is 0\.3\d\d m of the rope's 1\.000 m"):
        fit_rope(short, n_vertices=51, length=1.0, radius=0.008, table_height=0.0, spacing=0.025)
    # Raised points (a strand on top of another) where the ordered path does not cross itself: a tangle.
    bump = np.stack([s, 0 * s, 0.008 + 0.03 * (np.abs(s - 0.5) < 0.05)], 1)
    with pytest.raises(InvalidInputError, match="lying on itself where the fitted rope does not cross"):
        fit_rope(bump, n_vertices=51, length=1.0, radius=0.008, table_height=0.0, spacing=0.025)


@pytest.mark.slow
def test_transfer_command_simulates_a_knot_from_a_scanned_loop(tmp_path, library, capsys):
    """The loop state of a demonstration, scanned densely with a table under it: the library's loop-step entry is
    chosen, and its warped trajectory ties the knot on the rope fitted to the scan."""
    from ttviz.sim import RopeWorld
    from ttviz.sim.observe import surface_points

    world = RopeWorld(library_rope_config(library))
    world.reset(library.get("demo00.step1").nodes)
    rng = np.random.default_rng(11)
    rope = surface_points(world.rope_nodes(), 0.008, rng, samples=20000, noise=0.001)
    table = rng.uniform([-0.8, -0.6, -0.003], [0.8, 0.6, 0.001], (20000, 3))
    scan = tmp_path / "scan.pcd"
    save_cloud(scan, np.concatenate([rope, table]) * 1000.0)
    out, rrd = tmp_path / "traj.json", tmp_path / "t.rrd"
    args = ["transfer", "--cloud", str(scan), "--units", "mm", "--min-height", "0.004", "--simulate"]
    assert cli.main([*args, "--out", str(out), "--rrd", str(rrd)]) == 0
    printed = capsys.readouterr().out
    assert "KNOT (overhand)" in printed
    doc = load_trajectory_file(out)
    assert doc.chosen == "demo00.step1" and doc.simulation is not None and doc.simulation.knot
    assert doc.n_read == 40000 and len(doc.trajectory) == len(library.get("demo00.step1").trajectory)
    assert json.loads(out.read_text())["settings"]["cloud"] == {"units": "mm", "crop": None, "min_height": 0.004}
    from rerun.chunk import RrdReader

    entities = {c.entity_path for c in RrdReader(str(rrd)).stream().to_chunks()}
    expected = {"/scan/cloud", "/scan/chosen_cloud", "/scan/warped_cloud", "/scan/warp_grid", "/scan/fitted_rope",
                "/scan/trajectory/left", "/scan/trajectory/right", "/sim/rope", "/scan/verdict"}  # fmt: skip
    assert expected <= entities, expected - entities


def test_app_download_is_the_file_the_command_writes(tmp_path, small_library, capsys):
    from ttviz.library import save_library

    lib_dir = tmp_path / "lib"
    save_library(small_library, lib_dir)
    scan = tmp_path / "loop.ply"
    save_cloud(scan, small_library.get("demo01.step1").cloud + np.array([0.02, -0.01, 0.0]))
    out = tmp_path / "loop.json"
    assert cli.main(["transfer", "--cloud", str(scan), "--library", str(lib_dir), "--out", str(out)]) == 0
    assert "chosen demo01.step1" in capsys.readouterr().out
    library = load_library(lib_dir)
    scene = scan_scene(str(scan), scan.read_bytes(), library)
    assert (
        scene.nodes is not None
        and scene.fit_error is None
        and scene.nodes.shape == (library_rope_config(library).n_vertices, 3)
    )
    info = json.loads(out.read_text())["library"]
    name, data = trajectory_download(library, scene.cloud, units="m", library_info=info)
    assert name == "loop.trajectory.json"
    assert data == out.read_bytes()


def test_transfer_command_rejects_a_bad_file_in_one_line(tmp_path, capsys):
    bad = tmp_path / "scan.xyz"
    bad.write_text("1 2 nan\n3 4 5\n")
    assert cli.main(["transfer", "--cloud", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"ttviz: error: {bad}: 1 of 2 points are NaN or inf")


def test_a_scan_no_rope_fits_still_gets_its_trajectory_file(tmp_path, small_library, capsys):
    from ttviz.library import save_library

    lib_dir = tmp_path / "lib"
    save_library(small_library, lib_dir)
    scan = tmp_path / "knot.npy"
    save_cloud(scan, small_library.get("demo00.step2").cloud)  # a tied knot: its crossings defeat the ordering
    out = tmp_path / "knot.json"
    assert cli.main(["transfer", "--cloud", str(scan), "--library", str(lib_dir), "--out", str(out), "--simulate"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"ttviz: error: {scan}: not simulated: cloud: ")
    doc = load_trajectory_file(out)
    assert doc.simulation is None and doc.chosen == "demo00.step2"


def test_pooled_selection_costs_are_the_mean_over_the_observations_voxel_grids(small_library):
    from ttviz.engine.attempt import attempt_generators
    from ttviz.engine.policies import top_k
    from ttviz.engine.presets import runs_baseline_on_originals
    from ttviz.engine.transfer import selection_costs
    from ttviz.registration import SELECTION, registration_costs
    from ttviz.sim import RopeWorld
    from ttviz.tasks import load_tasks

    world = RopeWorld(library_rope_config(small_library))
    nodes = load_tasks(default_eval_tasks()).initial_nodes[3]
    policy = VARIANTS["pooled"]
    identity = AttemptIdentity("k", "eval", "pooled", None, None, 0, "eval", 3)
    record = run_attempt(ObserveOnly(world), small_library, nodes, policy, (7, 3), identity=identity, max_steps=1)
    obs_rng, _ = attempt_generators((7, 3))
    world.reset(nodes)
    world.move_grippers_away()
    observed = world.observe_grids(obs_rng, 2)  # what the attempt observed, on four grids
    clouds = [e.cloud for e in small_library.entries]
    each = [registration_costs(clouds, c, SELECTION) for c in observed]
    pooled = np.mean(each, axis=0)
    step, payload = record.steps[0], record.payload[0]
    assert np.array_equal(payload.cloud, observed[0]) and payload.grid_clouds == ()  # one grid for the warp
    assert step.top == tuple((small_library.entries[i].id, float(pooled[i])) for i in top_k(pooled, len(step.top)))
    assert np.array_equal(selection_costs(clouds, observed), each[0])  # one grid: the paper's cost, bit for bit
    with pytest.raises(InvalidInputError, match="at least 4 clouds"):
        selection_costs(clouds, observed[:2], cost_grids=2)
    for bad in ({"cost_grids": 0}, {"cost_grids": True}, {"grids": 2, "cost_grids": 3, "cell_weights": "uniform"}):
        with pytest.raises(InvalidInputError, match="cost_grids: expected"):
            dataclasses.replace(Policy(), **bad)
    assert (
        not runs_baseline_on_originals(policy)
        and Policy(grids=2, cost_grids=2, cell_weights="uniform", cost_weights="uniform").observed_grids == 2
    )


@pytest.mark.parametrize("weights", ["samples", "both"])
def test_a_cell_weighted_attempt_weighs_the_cells_by_their_samples_in_the_warp_alone(small_library, weights):
    from ttviz.engine.attempt import attempt_generators
    from ttviz.engine.library_growth import derived_entries
    from ttviz.engine.records import AttemptRecord
    from ttviz.engine.transfer import transfer
    from ttviz.expert import with_original_counts
    from ttviz.sim import RopeWorld
    from ttviz.tasks import load_tasks

    world = RopeWorld(library_rope_config(small_library))
    nodes = load_tasks(default_eval_tasks()).initial_nodes[3]
    identity = AttemptIdentity("k", "eval", "iterated", None, None, 0, "eval", 3)
    if weights == "both":  # the library's cells weighed too: its originals' counts, which the shipped ones keep
        countless = Library(
            tuple(dataclasses.replace(e, cell_counts=None) for e in small_library.entries), small_library.demos,
            small_library.meta,
        )  # fmt: skip
        with pytest.raises(InvalidInputError, match=r'^cell_weights: "both" needs every library entry\'s cell counts'):
            run_attempt(
                ObserveOnly(world), countless, nodes, Policy(cell_weights="both", cost_weights="uniform"), (7, 3),
                identity=identity, max_steps=1,
            )  # fmt: skip
        for counted, shipped in zip(with_original_counts(countless).entries, small_library.entries, strict=True):
            assert np.array_equal(counted.cell_counts, shipped.cell_counts)
    policy = dataclasses.replace(VARIANTS["iterated"], cell_weights=weights)
    runs = [
        run_attempt(ObserveOnly(world), small_library, nodes, p, (7, 3), identity=identity, max_steps=1)
        for p in (policy, policy, dataclasses.replace(policy, cell_weights="uniform"))
    ]
    weighted, again, uniform = (r.steps[0] for r in runs)
    payload, plain_payload = runs[0].payload[0], runs[2].payload[0]
    # Deterministic under the seed.
    assert again == weighted
    assert np.array_equal(again.trajectory.left.T_world_tool, weighted.trajectory.left.T_world_tool)
    # The same observation (the same draws) and the same selection; only the warp differs.
    assert np.array_equal(payload.cloud, plain_payload.cloud)
    assert np.array_equal(payload.cell_counts, plain_payload.cell_counts)
    assert (weighted.chosen, weighted.top) == (uniform.chosen, uniform.top)
    assert not np.array_equal(weighted.trajectory.left.T_world_tool, uniform.trajectory.left.T_world_tool)
    # The payload holds the first grid's counts, which re-run the step's transfer bit for bit (as `ttviz explain`).
    obs_rng, _ = attempt_generators((7, 3))
    world.reset(nodes)
    world.move_grippers_away()
    _, counts = world.observe_cells(obs_rng, 1)
    assert np.array_equal(payload.cell_counts, counts) and counts.sum() == world.config.surface_samples
    chosen = small_library.get(weighted.chosen)
    tr = transfer(
        small_library,
        chosen,
        payload.cloud,
        mode=policy.transfer,
        cell_weights=weights,
        test_counts=payload.cell_counts,
    )
    assert np.array_equal(tr.trajectory.left.T_world_tool, weighted.trajectory.left.T_world_tool)
    assert tr.reg_cost == weighted.reg_cost
    back = AttemptRecord.from_json(json.loads(runs[0].to_line()), "line")
    assert back == runs[0] and back.policy.cell_weights == weights
    # A library grown from it keeps the step's counts, so its entries can be weighed in turn.
    as_training = dataclasses.replace(
        runs[0], identity=dataclasses.replace(identity, phase="train"), success=True,
        steps=(dataclasses.replace(weighted, status="ok"),),  # as if executed (ObserveOnly refuses execution)
    )  # fmt: skip
    (grown,) = derived_entries(small_library, as_training)
    assert np.array_equal(grown.cell_counts, payload.cell_counts)
    # A scan's step weighs its cells by the scan's points per cell: given the attempt's counts, it is the attempt's.
    scan = transfer_to_cloud(small_library, payload.cloud, policy, cell_counts=payload.cell_counts)
    assert scan.chosen == weighted.chosen and scan.transfer.reg_cost == weighted.reg_cost
    with pytest.raises(
        InvalidInputError, match=rf'^cell_counts: cell_weights "{weights}", cost_weights "both" need the scan\'s points'
    ):
        transfer_to_cloud(small_library, payload.cloud, policy)
