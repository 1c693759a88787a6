"""The warps the app draws (no viser): every view is the engine's own attempt step (`ttviz.engine.transfer.transfer`
through `ttviz.engine.registrations`), so what is drawn is what an attempt would run, and a recorded step's view
(`attempt_step_view`) is what it ran. Test scenes are `ttviz.app.scenes`, rollouts `ttviz.app.rollouts`.

Run these off the event loop (the app's worker thread owns one `RopeWorld`; MuJoCo data is not shared).
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from ttviz import warp_grid
from ttviz.app.scene import WarpMethod
from ttviz.app.scenes import observe_scene
from ttviz.errors import InvalidInputError
from ttviz.trajectory import Trajectory

if TYPE_CHECKING:
    from ttviz.app.scenes import TestScene
    from ttviz.engine.presets import CellWeights, Policy, RegistrationMethod
    from ttviz.engine.records import StepRecord
    from ttviz.library import Library, LibraryEntry
    from ttviz.registration import RegistrationSettings, Warp
    from ttviz.sim import RopeWorld


Quality = Literal["preview", "execution"]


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
    figures: warp_grid.WarpQuality | None = None  # what compares it with the other warps of the same test


def figures_text(view: WarpView) -> str:
    """A warp's comparable figures in one line: registration cost, largest stretch, grasp offset from the rope."""
    parts = [f"cost {view.cost:.3g}"]
    if view.figures is not None:
        parts.append(f"stretch p95 {view.figures.stretch_p95:.2f}×")
        if view.figures.grasp_offset is not None:
            parts.append(f"grasps ≤ {view.figures.grasp_offset * 1e3:.0f} mm off the rope")
    return " · ".join(parts)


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
    rope: np.ndarray | None,
) -> WarpView:
    """rope: the test rope the warped grasp points are measured against (None: not known, a scan without one)."""
    grid = warp_grid.grid_around(source_cloud)
    segs, colors = warp_grid.warped_grid_segments(warp, grid)
    figures = warp_grid.warp_quality(grid, warp_grid.warp_grid(warp, grid), trajectory, rope)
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
        figures=figures,
    )


def previewed(method: WarpMethod) -> bool:
    """Whether view `method` is drawn first from a preview (selection-settings) fit: an annealed registration, or
    the bootstrapped chain's TPS-RPM; a one-fit method is only ever drawn at the execution settings."""
    from ttviz.engine.registrations import method_named

    return method == "bootstrapped" or method_named(method).annealed


def default_cell_weights(
    method: WarpMethod, source: LibraryEntry, test_counts: np.ndarray | None
) -> tuple[CellWeights, np.ndarray | None]:
    """(cell weights, test counts) of the registration source -> a test cloud with `test_counts` as an attempt of the
    default policy runs it (`cell_weights_for`): weighted where the method takes masses and both clouds keep their
    counts, else "uniform" (a library or a scene without them)."""
    from ttviz.engine.presets import cell_weights_for

    weights = cell_weights_for("tps_rpm" if method == "bootstrapped" else method, 1)
    if weights == "uniform" or test_counts is None or (weights == "both" and source.cell_counts is None):
        return "uniform", None
    return weights, test_counts


def registration_view(
    library: Library,
    entry: LibraryEntry,
    test: TestScene,
    method: RegistrationMethod,
    *,
    quality: Quality = "execution",
) -> WarpView:
    """The registration `method` from the entry's cloud to the test cloud and the entry's trajectory through it:
    the engine's iterated transfer (`ttviz.engine.transfer.transfer`), its cells weighted as the default policy
    weighs them (`default_cell_weights`). Only an annealed method has a preview; the others always fit at the
    execution settings. "known" needs the test rope (a scan's fitted one)."""
    from ttviz.engine.registrations import method_named
    from ttviz.engine.transfer import transfer

    t0 = time.perf_counter()
    how = method_named(method)
    quality = quality if how.annealed else "execution"
    nodes = test.rope() if how.needs_test_nodes else test.nodes
    weights, counts = default_cell_weights(method, entry, test.cell_counts)
    tr = transfer(
        library,
        entry,
        test.cloud,
        mode="iterated",
        settings=settings_for(quality),
        registration=method,
        test_nodes=nodes,
        cell_weights=weights,
        test_counts=counts,
    )
    corr = tr.registration.corr
    return _grid_and_view(
        method, (entry.id,), tr.warp, entry.cloud, corr, test.cloud, tr.trajectory, tr.reg_cost, t0, quality, test.nodes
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
    weights, counts = default_cell_weights("bootstrapped", derived, test.cell_counts)
    tr = transfer(
        library, derived, test.cloud, mode="iterated", settings=settings_for(quality), cell_weights=weights,
        test_counts=counts,
    )  # fmt: skip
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
        test.nodes,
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
    links = []
    for a, b in itertools.pairwise(library.chain(derived.id)):
        source, target = library.get(a), library.get(b)
        weights, counts = default_cell_weights("tps_rpm", source, target.cell_counts)
        links.append(
            register(
                source, target.cloud, settings=EXECUTION, method="tps_rpm", cell_weights=weights, test_counts=counts
            )
        )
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
    nodes, cloud, counts = observe_scene(world, blend, np.random.default_rng(test.seed + 1))
    weights, test_counts = default_cell_weights("tps_rpm", root, counts)
    tr = transfer(
        library, root, cloud, mode="warp_root", settings=settings_for(quality), cell_weights=weights,
        test_counts=test_counts,
    )  # fmt: skip
    return LibraryEntry(
        id=f"{root.id}+halfway",
        step=root.step,
        parent=root.id,
        root=root.id,
        cloud=cloud,
        nodes=nodes,
        trajectory=tr.trajectory,
        corr_to_root=tr.corr_to_root,
        cell_counts=counts,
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
        grid_clouds=test.grid_clouds,
        cell_weights=policy.cell_weights,
        test_counts=test.cell_counts,
    )
    corr = tr.corr_to_root if tr.corr_to_root is not None else tr.registration.corr
    source = library.get(tr.source).cloud
    chain = (tr.source,) if tr.source == step.chosen else (tr.source, step.chosen)
    return _grid_and_view(
        policy.registration,
        chain,
        tr.warp,
        source,
        corr,
        test.cloud,
        tr.trajectory,
        tr.reg_cost,
        t0,
        "execution",
        test.nodes,
    )
