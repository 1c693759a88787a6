"""The app draws what ran: for every registration x transfer mode, a recorded step's view (built from the attempt's
record and policy) draws the executed trajectory and the cloud the attempt observed; "task i" is evaluation
attempt i's observation."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import ObserveOnly

from ttviz.app import compute, failures, scenes
from ttviz.assets import default_eval_tasks, default_library
from ttviz.engine.attempt import AttemptIdentity, attempt_generators, replay_attempt, run_attempt
from ttviz.engine.explain import explain_step, same_as_stored
from ttviz.engine.presets import Policy
from ttviz.engine.records import AttemptRecord
from ttviz.engine.transfer import transfer
from ttviz.engine.work import eval_seed
from ttviz.expert import with_original_counts
from ttviz.library import Library, LibraryEntry, load_library
from ttviz.registration import SELECTION, registration_costs
from ttviz.sim import RopeWorld
from ttviz.tasks import load_tasks

TASK = 3
SEED = (5, TASK)


@pytest.fixture(scope="module")
def setup() -> tuple[Library, LibraryEntry, np.ndarray, RopeWorld]:
    """Four demonstrations and a derived entry (the cloud the attempt below will observe, its root's trajectory
    transferred onto it by warp_root), so every mode takes its derived-entry path; the task's nodes; a world. Every
    entry keeps its cell counts (for cell_weights "both")."""
    full = with_original_counts(load_library(default_library()))
    small = Library(full.entries[:12], full.demos[:4], full.meta)
    nodes = load_tasks(default_eval_tasks()).initial_nodes[TASK]
    world = RopeWorld()
    world.reset(nodes)
    world.move_grippers_away()
    (cloud,), counts = world.observe_cells(attempt_generators(SEED)[0], 1)
    rope = world.rope_nodes()
    root = small.entries[int(np.argmin(registration_costs([e.cloud for e in small.entries], cloud, SELECTION)))]
    tr = transfer(small, root, cloud, mode="warp_root")
    derived = LibraryEntry(
        f"{root.id}+d", root.step, root.id, root.id, cloud, rope, tr.trajectory, tr.corr_to_root, cell_counts=counts
    )
    return small.with_entries([derived]), derived, nodes, world


@pytest.mark.parametrize(
    ("registration", "cell_weights"),
    [("tps_rpm", "uniform"), ("rope", "uniform"), ("known", "uniform"), ("tps_rpm", "samples"), ("tps_rpm", "both")],
)
@pytest.mark.parametrize("mode", ["iterated", "warp_root", "selection_only"])
def test_a_recorded_steps_view_draws_what_ran(setup, registration: str, cell_weights: str, mode: str) -> None:
    library, derived, nodes, world = setup
    policy = Policy(transfer=mode, registration=registration, cell_weights=cell_weights)  # type: ignore[arg-type]
    identity = AttemptIdentity("k", "eval", "x", None, None, TASK, "eval", TASK)
    record = run_attempt(ObserveOnly(world), library, nodes, policy, SEED, identity=identity, max_steps=1)
    assert record.steps[0].chosen == derived.id  # the derived entry's path of each mode
    kept = AttemptRecord.from_json(json.loads(record.to_line()), "results.jsonl")  # as a run directory keeps it
    stored = kept.steps[0]
    # The app's path: the attempt replayed, the step's scene from the replay, the view from the record's policy.
    fresh = replay_attempt(ObserveOnly(world), library, nodes, record, record_fps=None)
    scene = failures.observed_scene(fresh, 0, label="step 0")
    view = compute.attempt_step_view(library, fresh.steps[0], fresh.policy, scene)
    assert np.array_equal(scene.cloud, record.payload[0].cloud)  # the cloud the attempt observed
    assert same_as_stored(view.trajectory, stored.trajectory)  # the trajectory it executed
    assert view.method == registration and view.cost == stored.reg_cost
    source = derived if mode == "iterated" else library.get(derived.root)
    assert np.array_equal(view.source_cloud, source.cloud)
    assert view.chain == ((derived.id,) if mode == "iterated" else (derived.root, derived.id))
    probe = source.cloud[:5]
    assert len(scene.grid_clouds) == policy.grids**2 - 1  # the other voxel grids of the execution warp
    assert np.array_equal(scene.cell_counts, record.payload[0].cell_counts)  # the counts the warp may weigh cells by
    want = transfer(
        library, derived, scene.cloud, mode=mode, registration=registration, test_nodes=scene.nodes,
        grid_clouds=scene.grid_clouds, cell_weights=cell_weights, test_counts=scene.cell_counts,
    )  # fmt: skip
    assert np.array_equal(view.warp.transform(probe), want.warp.transform(probe))  # the warp applied
    # `ttviz explain` and the failure panel check the same thing.
    assert explain_step(kept, 0, library=library, recomputed=view.trajectory).matches_record is True


def test_task_i_is_evaluation_attempt_is_observation() -> None:
    tasks = load_tasks(default_eval_tasks())
    world = RopeWorld()
    scene = scenes.task_scene(world, tasks, TASK, run_seed=7)
    obs_rng, _ = attempt_generators(eval_seed(7, TASK))
    world.reset(tasks.initial_nodes[TASK])
    world.move_grippers_away()
    assert np.array_equal(scene.cloud, world.observe(obs_rng))
    other = scenes.task_scene(world, tasks, TASK, run_seed=8)
    assert not np.array_equal(other.cloud, scene.cloud) and other.label == f"task {TASK} (run seed 8)"
    # Its TPS-RPM view is the first step of that attempt under the default policy (cells weighted on both sides).
    library = load_library(default_library())
    policy = Policy(originals_only=True)
    identity = AttemptIdentity("k", "eval", "baseline", None, None, TASK, "eval", TASK)
    record = run_attempt(ObserveOnly(world), library, tasks.initial_nodes[TASK], policy, eval_seed(7, TASK),
                         identity=identity, max_steps=1)  # fmt: skip
    assert policy.cell_weights == "both" and np.array_equal(scene.cell_counts, record.payload[0].cell_counts)
    view = compute.registration_view(library, library.get(record.steps[0].chosen), scene, "tps_rpm")
    assert view.cost == record.steps[0].reg_cost
    assert np.array_equal(view.trajectory.left.T_world_tool, record.steps[0].trajectory.left.T_world_tool)
    world.close()


def test_the_apps_selection_costs_weigh_the_cells_as_the_default_policy(setup) -> None:
    import dataclasses

    library, _, nodes, world = setup
    world.reset(nodes)
    world.move_grippers_away()
    (cloud,), counts = world.observe_cells(np.random.default_rng(3), 1)
    entries, clouds = library.entries, [e.cloud for e in library.entries]
    test = scenes.TestScene("t", "task", ("task", TASK), nodes, cloud, 3, cell_counts=counts)
    masses = {"x_mass": [e.cell_counts for e in entries], "y_mass": counts}
    weighted = registration_costs(clouds, cloud, SELECTION, **masses)  # Policy().cost_weights == "both"
    np.testing.assert_array_equal(scenes.selection_costs(entries, test), weighted)
    plain = registration_costs(clouds, cloud, SELECTION)  # a scene without counts: the paper's cost
    np.testing.assert_array_equal(scenes.selection_costs(entries, dataclasses.replace(test, cell_counts=None)), plain)
    assert not np.allclose(weighted, plain)
