"""The app's test scenes (no viser): a task of the evaluation set as its evaluation attempt observed it, a fresh
state, an attempt's step (`ttviz.app.failures`) or a scan (`ttviz.app.scans`), each a `TestScene`; and the
selection costs of the library on one."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from ttviz.errors import InvalidInputError

if TYPE_CHECKING:
    from ttviz.library import Library, LibraryEntry
    from ttviz.sim import RopeWorld
    from ttviz.tasks import TaskSet


SceneKind = Literal["task", "seed", "scan", "attempt"]
# ("task", index in the task set, run seed) | ("seed", seed of a fresh state) | ("scan", n) | ("attempt", step of a
# replay)
SceneKey = tuple[SceneKind, int] | tuple[Literal["task"], int, int]


@dataclass(frozen=True)
class TestScene:
    """A rope state to transfer to: nodes (V, 3) true settled rope, cloud (M, 3) its observation. A scan's nodes
    are the rope fitted to its cloud, None when none fits (rope_error says why; the views needing a rope fail).
    grid_clouds: an attempt step's observation on the execution warp's other voxel grids (`Policy.grids`).
    cell_counts: (M,) int the sensed points in each of cloud's cells (an attempt step's `StepPayload.cell_counts`, a
    task's or a scan's; the execution registration weighs them under the policy's cell_weights), else None."""

    label: str
    source: SceneKind
    key: SceneKey
    nodes: np.ndarray | None
    cloud: np.ndarray
    seed: int
    rope_error: str | None = None
    grid_clouds: tuple[np.ndarray, ...] = ()
    cell_counts: np.ndarray | None = None

    def rope(self) -> np.ndarray:
        """(V, 3) the rope, or the one-line reason there is none."""
        if self.nodes is None:
            raise InvalidInputError(f"{self.label}: no rope fitted to the scan: {self.rope_error}")
        return self.nodes


def scene_label(key: SceneKey, scan_names: Sequence[object] = ()) -> str:
    """A scene key as the page words it ("task 3 (run seed 0)", "scan 0: loop.pcd"), never as a tuple."""
    if key[0] == "task":
        return f"task {key[1]}" + (f" (run seed {key[2]})" if len(key) > 2 else "")
    if key[0] == "seed":
        return f"fresh state, seed {key[1]}"
    if key[0] == "scan":
        name = getattr(scan_names[key[1]], "name", "") if key[1] < len(scan_names) else ""
        return f"scan {key[1]}" + (f": {name}" if name else "")
    return f"step {key[1]} of the attempt"


def observe_scene(
    world: RopeWorld, nodes: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lay `nodes` in the world, park the grippers, observe with `rng`, as an attempt's first step does:
    (settled nodes (V, 3), cloud (M, 3), its cells' (M,) counts)."""
    world.reset(nodes)
    world.move_grippers_away()
    (cloud,), counts = world.observe_cells(rng, 1)
    return world.rope_nodes(), cloud, counts


def task_scene(world: RopeWorld, tasks: TaskSet, index: int, *, run_seed: int) -> TestScene:
    """Test scene `index` of the evaluation task set as evaluation attempt `index` of a run seeded `run_seed` first
    observes it: with the observation generator of its seed `eval_seed(run_seed, index)` (`attempt_generators`)."""
    from ttviz.engine.attempt import attempt_generators
    from ttviz.engine.work import eval_seed

    if not 0 <= index < len(tasks):
        raise InvalidInputError(f"task index: expected 0..{len(tasks) - 1}, got {index}")
    obs_rng, _ = attempt_generators(eval_seed(run_seed, index))
    nodes, cloud, counts = observe_scene(world, tasks.initial_nodes[index], obs_rng)
    label = f"task {index} (run seed {run_seed})"
    return TestScene(label, "task", ("task", index, run_seed), nodes, cloud, run_seed, cell_counts=counts)


def seed_scene(world: RopeWorld, library: Library, seed: int) -> TestScene:
    """A fresh initial state from the SPEC §6 distribution (`ttviz.tasks`), drawn with `default_rng(seed)`."""
    from ttviz.tasks import generate_tasks

    ts = generate_tasks(library, 1, np.random.default_rng(seed), workers=1, command=f"ttviz view (seed {seed})")
    obs_seed = int(ts.seeds[0])
    nodes, cloud, counts = observe_scene(world, ts.initial_nodes[0], np.random.default_rng(obs_seed))
    return TestScene(f"fresh state, seed {seed}", "seed", ("seed", seed), nodes, cloud, obs_seed, cell_counts=counts)


def selection_costs(entries: tuple[LibraryEntry, ...], test: TestScene) -> np.ndarray:
    """(L,) selection-setting registration cost of each entry's cloud to the test cloud (the cost NN selection
    ranks), its cells weighed as the default policy weighs them (`Policy.cost_weights`) where the scene and every
    entry keep their counts, else uniform (a library or a scene without them)."""
    from ttviz.engine.presets import Policy
    from ttviz.registration import SELECTION, registration_costs

    weighed = Policy().cost_weights == "both" and test.cell_counts is not None
    weighed = weighed and all(e.cell_counts is not None for e in entries)
    masses = {"x_mass": [e.cell_counts for e in entries], "y_mass": test.cell_counts} if weighed else {}
    return np.asarray(registration_costs([e.cloud for e in entries], test.cloud, SELECTION, **masses), np.float64)
