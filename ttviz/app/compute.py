"""The heavy work behind the app's views and Fig. 4: test scenes, the warps, rollouts (no viser).

Run these off the event loop (the app's worker thread owns one `RopeWorld`; MuJoCo data is not shared).

It is the app's only door to the engine (scenes, the warp views, the derived halfway state, rollouts and their
verdicts), so the app's other modules import no registration or simulator code. Every warp drawn is the engine's
own step (`ttviz.engine.transfer.transfer` through `ttviz.engine.registrations`), so what is drawn is what an
attempt would run, and a recorded step's view is what it ran.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, Protocol

import numpy as np

from ttviz import warp_grid
from ttviz.app import scene
from ttviz.app.scene import WarpMethod
from ttviz.errors import InvalidInputError
from ttviz.trajectory import GRIPPERS, Trajectory

if TYPE_CHECKING:
    from ttviz.engine.presets import Policy, RegistrationMethod
    from ttviz.engine.records import StepRecord
    from ttviz.library import Library, LibraryEntry
    from ttviz.registration import RegistrationSettings, Warp
    from ttviz.sim import RopeWorld
    from ttviz.sim.types import Frames
    from ttviz.tasks import TaskSet


Quality = Literal["preview", "execution"]
SceneKind = Literal["task", "seed", "scan", "attempt"]
# ("task", index in the task set, run seed) | ("seed", seed of a fresh state) | ("scan", n) | ("attempt", step of a
# replay)
SceneKey = tuple[SceneKind, int] | tuple[Literal["task"], int, int]


def settings_for(quality: Quality) -> RegistrationSettings:
    """TPS-RPM settings: "execution" (50 iterations, what a transfer applies) or "preview" (the 10-iteration
    selection schedule, ~50x faster, drawn first so a selection change shows up at once)."""
    from ttviz.registration import EXECUTION, SELECTION

    return EXECUTION if quality == "execution" else SELECTION


def single_thread_blas() -> None:
    """Limit every loaded BLAS (numpy's and scipy's wheels each bundle an OpenBLAS) to one thread, process-wide.

    The app runs its fits on worker threads beside the simulator; a multi-threaded OpenBLAS on a busy 2-core
    machine then oversubscribes and a 10-iteration TPS-RPM was measured 30x slower (1.7 s instead of 54 ms).
    The environment variables come too late once numpy is imported, so this sets the libraries at run time.
    """
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")


@dataclass(frozen=True)
class TestScene:
    """A rope state to transfer to: nodes (V, 3) true settled rope, cloud (M, 3) its observation. A scan's nodes
    are the rope fitted to its cloud, None when none fits (rope_error says why; the views needing a rope fail)."""

    label: str
    source: SceneKind
    key: SceneKey
    nodes: np.ndarray | None
    cloud: np.ndarray
    seed: int
    rope_error: str | None = None

    def rope(self) -> np.ndarray:
        """(V, 3) the rope, or the one-line reason there is none."""
        if self.nodes is None:
            raise InvalidInputError(f"{self.label}: no rope fitted to the scan: {self.rope_error}")
        return self.nodes


@dataclass(frozen=True)
class WarpView:
    """One warp of a source state onto the test scene, with everything needed to draw it.

    source_cloud (N, 3) and grid live in the source (demonstration) frame; warped_cloud (N, 3), grid_segments
    (K, 2, 3) and trajectory in the test frame. corr (N, M) relates source_cloud to corr_targets (M, 3).
    chain: entry ids from the source state to the test (one entry for a direct warp, root then derived entry for
    an iterated one). cost: the registration cost of the fit that produced the warp.
    """

    method: WarpMethod
    chain: tuple[str, ...]
    warp: Warp
    source_cloud: np.ndarray
    warped_cloud: np.ndarray
    corr: np.ndarray
    corr_targets: np.ndarray
    grid: warp_grid.Grid
    grid_segments: np.ndarray
    grid_colors: np.ndarray
    trajectory: Trajectory
    cost: float
    compute_s: float
    quality: Quality = "execution"


def observe_scene(world: RopeWorld, nodes: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Lay `nodes` in the world, park the grippers, observe with `rng`, as an attempt's first step does:
    (settled nodes (V, 3), cloud (M, 3))."""
    world.reset(nodes)
    world.move_grippers_away()
    cloud = world.observe(rng)
    return world.rope_nodes(), cloud


def task_scene(world: RopeWorld, tasks: TaskSet, index: int, *, run_seed: int) -> TestScene:
    """Test scene `index` of the evaluation task set as evaluation attempt `index` of a run seeded `run_seed` first
    observes it: with the observation generator of its seed `eval_seed(run_seed, index)` (`attempt_generators`)."""
    from ttviz.engine.attempt import attempt_generators
    from ttviz.engine.work import eval_seed

    if not 0 <= index < len(tasks):
        raise InvalidInputError(f"task index: expected 0..{len(tasks) - 1}, got {index}")
    obs_rng, _ = attempt_generators(eval_seed(run_seed, index))
    nodes, cloud = observe_scene(world, tasks.initial_nodes[index], obs_rng)
    label = f"task {index} (run seed {run_seed})"
    return TestScene(label, "task", ("task", index, run_seed), nodes, cloud, run_seed)


def seed_scene(world: RopeWorld, library: Library, seed: int) -> TestScene:
    """A fresh initial state from the SPEC §6 distribution (`ttviz.tasks`), drawn with `default_rng(seed)`."""
    from ttviz.tasks import generate_tasks

    ts = generate_tasks(library, 1, np.random.default_rng(seed), workers=1, command=f"ttviz view (seed {seed})")
    obs_seed = int(ts.seeds[0])
    nodes, cloud = observe_scene(world, ts.initial_nodes[0], np.random.default_rng(obs_seed))
    return TestScene(f"fresh state, seed {seed}", "seed", ("seed", seed), nodes, cloud, obs_seed)


def selection_costs(entries: tuple[LibraryEntry, ...], cloud: np.ndarray) -> np.ndarray:
    """(L,) selection-setting registration cost of each entry's cloud to `cloud` (the cost NN selection ranks)."""
    from ttviz.registration import SELECTION, registration_costs

    return np.asarray(registration_costs([e.cloud for e in entries], cloud, SELECTION), dtype=np.float64)


def _grid_and_view(
    method: WarpMethod,
    chain: tuple[str, ...],
    warp: Warp,
    source_cloud: np.ndarray,
    corr: np.ndarray,
    corr_targets: np.ndarray,
    trajectory: Trajectory,
    cost: float,
    t0: float,
    quality: Quality,
) -> WarpView:
    grid = warp_grid.grid_around(source_cloud)
    segs, colors = warp_grid.warped_grid_segments(warp, grid)
    return WarpView(
        method=method,
        chain=chain,
        warp=warp,
        source_cloud=source_cloud,
        warped_cloud=np.asarray(warp.transform(source_cloud)),
        corr=corr,
        corr_targets=corr_targets,
        grid=grid,
        grid_segments=segs,
        grid_colors=colors,
        trajectory=trajectory,
        cost=cost,
        compute_s=time.perf_counter() - t0,
        quality=quality,
    )


def previewed(method: WarpMethod) -> bool:
    """Whether view `method` is drawn first from a preview (selection-settings) fit: an annealed registration, or
    the bootstrapped chain's TPS-RPM; a one-fit method is only ever drawn at the execution settings."""
    from ttviz.engine.registrations import method_named

    return method == "bootstrapped" or method_named(method).annealed


def registration_view(
    library: Library,
    entry: LibraryEntry,
    test: TestScene,
    method: RegistrationMethod,
    *,
    quality: Quality = "execution",
) -> WarpView:
    """The registration `method` from the entry's cloud to the test cloud and the entry's trajectory through it:
    the engine's iterated transfer (`ttviz.engine.transfer.transfer`). Only an annealed method has a preview; the
    others always fit at the execution settings. "known" needs the test rope (a scan's fitted one)."""
    from ttviz.engine.registrations import method_named
    from ttviz.engine.transfer import transfer

    t0 = time.perf_counter()
    how = method_named(method)
    quality = quality if how.annealed else "execution"
    nodes = test.rope() if how.needs_test_nodes else test.nodes
    tr = transfer(
        library,
        entry,
        test.cloud,
        mode="iterated",
        settings=settings_for(quality),
        registration=method,
        test_nodes=nodes,
    )
    corr = tr.registration.corr
    return _grid_and_view(
        method, (entry.id,), tr.warp, entry.cloud, corr, test.cloud, tr.trajectory, tr.reg_cost, t0, quality
    )


def bootstrapped_view(
    library: Library, derived: LibraryEntry, test: TestScene, *, quality: Quality = "execution"
) -> WarpView:
    """Iterated warp root -> derived -> test (SPEC §4 variant (a)).

    The derived entry's stored (already warped) trajectory is warped by a fresh TPS-RPM derived -> test (the
    engine's iterated transfer); the grid and the root cloud are drawn through the composition of the root ->
    derived TPS (refitted from the stored correspondence matrix) with that fresh fit, so the panel shows the whole
    iterated map from the root state.
    """
    from ttviz.engine.transfer import normalise_rows, pad_empty_rows, transfer
    from ttviz.registration import compose

    if derived.is_original:
        raise InvalidInputError(f"bootstrap entry: {derived.id!r} is an original entry; pick a derived one")
    t0 = time.perf_counter()
    root = library.get(derived.root)
    f_root, corr_root = _root_to_derived(library, derived)
    tr = transfer(library, derived, test.cloud, mode="iterated", settings=settings_for(quality))
    corr = normalise_rows(pad_empty_rows(corr_root @ tr.registration.corr))  # as warp_root composes it
    return _grid_and_view(
        "bootstrapped",
        library.chain(derived.id),
        compose(f_root, tr.warp),
        root.cloud,
        corr,
        test.cloud,
        tr.trajectory,
        tr.reg_cost,
        t0,
        quality,
    )


def _root_to_derived(library: Library, derived: LibraryEntry) -> tuple[Warp, np.ndarray]:
    """The warp root -> derived state and its (N_root, N_derived) row-normalised correspondence.

    Entries grown by warp_root store C_root->derived: one TPS is refitted from it as warp_root fits one
    (`fit_composed`: rows every registration called outliers padded, not dropped). Entries grown by iterated or
    selection-only transfer were reached by execution TPS-RPM fits, which are deterministic in the two clouds, so
    the chain is refitted link by link along the parent links.
    """
    from ttviz.engine.transfer import fit_composed, normalise_rows, pad_empty_rows, register
    from ttviz.registration import EXECUTION, compose

    root = library.get(derived.root)
    if derived.corr_to_root is not None:
        warp = fit_composed(root.cloud, derived.cloud, derived.corr_to_root, settings=EXECUTION)
        return warp, derived.corr_to_root
    links = [
        register(library.get(a), library.get(b).cloud, settings=EXECUTION, method="tps_rpm")
        for a, b in itertools.pairwise(library.chain(derived.id))
    ]
    warp, corr = links[0].f, normalise_rows(links[0].corr)
    for reg in links[1:]:
        warp, corr = compose(warp, reg.f), normalise_rows(pad_empty_rows(corr @ reg.corr))
    return warp, corr


def intermediate_entry(
    world: RopeWorld,
    library: Library,
    root: LibraryEntry,
    test: TestScene,
    *,
    fraction: float = 0.5,
    quality: Quality = "execution",
) -> LibraryEntry:
    """A derived entry of `root` made in simulation at the rope state `fraction` of the way to the test state
    (Fig. 4 (d) for a library without bootstrapped entries; it is not a training success, and says so in its id).

    Node i of both ropes is the same material point (same vertex count and order), so blending node positions
    blends the two shapes; the blend is laid on the table, settled and observed, and the root's trajectory is
    transferred onto it as warp_root grows an entry (TPS-RPM; the correspondence kept as the entry's corr_to_root).
    """
    from ttviz.engine.transfer import transfer
    from ttviz.geometry import resample_polyline
    from ttviz.library import LibraryEntry

    n = max(len(root.nodes), len(test.rope()))
    blend = (1 - fraction) * resample_polyline(root.nodes, n) + fraction * resample_polyline(test.rope(), n)
    nodes, cloud = observe_scene(world, blend, np.random.default_rng(test.seed + 1))
    tr = transfer(library, root, cloud, mode="warp_root", settings=settings_for(quality))
    return LibraryEntry(
        id=f"{root.id}+halfway",
        step=root.step,
        parent=root.id,
        root=root.id,
        cloud=cloud,
        nodes=nodes,
        trajectory=tr.trajectory,
        corr_to_root=tr.corr_to_root,
    )


def warp_view(
    library: Library,
    entry: LibraryEntry,
    test: TestScene,
    method: WarpMethod,
    *,
    derived: LibraryEntry | None,
    quality: Quality = "execution",
) -> WarpView:
    """The view `method`: a registration method's, or the bootstrapped chain through `derived`."""
    if method != "bootstrapped":
        return registration_view(library, entry, test, method, quality=quality)
    if derived is None:
        raise InvalidInputError(f"bootstrapped: the library has no derived entry with root {entry.root!r}")
    return bootstrapped_view(library, derived, test, quality=quality)


class TimelineEvent(Protocol):
    """A grasp event on a rollout's timeline (a simulator `GraspEvent`, or a replay's steps laid end to end)."""

    @property
    def gripper(self) -> str: ...
    @property
    def time(self) -> float: ...
    @property
    def kind(self) -> str: ...


@dataclass(frozen=True)
class Rollout:
    """A recorded execution: frames (times (F,), rope_nodes (F, V, 3), T_world_tool/opening per gripper),
    grasp events, status, and the knot verdict on the settled final rope."""

    label: str
    times: np.ndarray
    rope_nodes: np.ndarray
    T_world_tool: dict[str, np.ndarray]
    opening: dict[str, np.ndarray]
    events: tuple[TimelineEvent, ...]
    status: str
    knot: bool
    crossings: int
    wall_s: float
    diagram: np.ndarray | None = None  # (H, W, 3) uint8: the final rope's crossing diagram
    beside: Rollout | None = None  # played beside this one (the demonstration's own execution of a step)


def verdict_of(final_nodes: np.ndarray) -> tuple[bool, int, np.ndarray]:
    """(overhand knot?, number of crossings, crossing diagram) of a settled final rope (V, 3)."""
    from ttviz.app.diagram import crossing_diagram
    from ttviz.knots import crossings, is_overhand

    knot, n = bool(is_overhand(final_nodes)), len(crossings(final_nodes))
    title = "overhand knot" if knot else f"no knot ({n} crossings)"
    return knot, n, crossing_diagram(final_nodes, title=title)


def rollout_from_frames(
    label: str,
    frames: Frames,
    events: tuple[TimelineEvent, ...],
    status: str,
    final_nodes: np.ndarray,
    wall_s: float,
) -> Rollout:
    knot, n_crossings, diagram = verdict_of(final_nodes)
    return Rollout(
        label=label,
        times=np.asarray(frames.times),
        rope_nodes=np.asarray(frames.rope_nodes),
        T_world_tool={g: np.asarray(frames.T_world_tool[g]) for g in GRIPPERS},
        opening={g: np.asarray(frames.opening[g]) for g in GRIPPERS},
        events=tuple(events),
        status=status,
        knot=knot,
        crossings=n_crossings,
        wall_s=wall_s,
        diagram=diagram,
    )


def execute_view(world: RopeWorld, test: TestScene, view: WarpView, *, record_fps: float = 30.0) -> Rollout:
    """Execute the view's warped trajectory from the test state in MuJoCo, recording frames."""
    label = f"{scene.WARP_LABELS[view.method]} from {view.chain[-1]} to {test.label}"
    return _execute(world, test.rope(), view.trajectory, label, record_fps=record_fps)


def demonstration_rollout(world: RopeWorld, entry: LibraryEntry, *, record_fps: float = 30.0) -> Rollout:
    """The entry's own trajectory executed from its own rope state: what the demonstration did."""
    return _execute(world, entry.nodes, entry.trajectory, f"demonstration {entry.id}", record_fps=record_fps)


def attempt_step_view(library: Library, step: StepRecord, policy: Policy, test: TestScene) -> WarpView:
    """The transfer of an attempt's step as it ran: the attempt's own step (`ttviz.engine.transfer.transfer` with
    the record's policy: its registration and transfer mode) from the chosen entry onto the cloud the attempt
    observed (`test`: the step's scene, with the true rope "known" needs). Deterministic in its inputs, so the
    trajectory drawn is the one executed (the record keeps it at float32) and the warp the one applied; the source
    drawn is the entry whose trajectory was warped (the root under selection_only and warp_root)."""
    from ttviz.engine.transfer import transfer
    from ttviz.registration import EXECUTION

    t0 = time.perf_counter()
    tr = transfer(
        library,
        library.get(step.chosen),
        test.cloud,
        mode=policy.transfer,
        settings=EXECUTION,
        registration=policy.registration,
        test_nodes=test.nodes,
    )
    corr = tr.corr_to_root if tr.corr_to_root is not None else tr.registration.corr
    source = library.get(tr.source).cloud
    chain = (tr.source,) if tr.source == step.chosen else (tr.source, step.chosen)
    return _grid_and_view(
        policy.registration, chain, tr.warp, source, corr, test.cloud, tr.trajectory, tr.reg_cost, t0, "execution"
    )


def _execute(world: RopeWorld, nodes: np.ndarray, trajectory: Trajectory, label: str, *, record_fps: float) -> Rollout:
    t0 = time.perf_counter()
    world.reset(nodes)
    world.move_grippers_away()
    result = world.execute(trajectory, record_fps=record_fps)
    world.settle()
    if result.frames is None:
        raise InvalidInputError("rollout: the simulator recorded no frames")
    status = "misgrasp" if result.misgrasp else "ok"
    if result.fault is not None:
        status = f"sim_fault ({result.fault.kind}): {result.fault.message}"
    if result.slips:
        status += f", {len(result.slips)} slip(s)"
    events = tuple(sorted(result.grasps + result.slips, key=lambda e: e.time))
    return rollout_from_frames(label, result.frames, events, status, world.rope_nodes(), time.perf_counter() - t0)
