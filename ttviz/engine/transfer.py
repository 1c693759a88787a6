"""Trajectory transfer from a chosen library entry onto a test cloud (SPEC §4), in the three modes: the one attempt
step (register, warp) that the engine, the app, `ttviz transfer` and the benches all run.

- iterated: fresh registration entry -> test (execution settings), applied to the entry's stored (possibly
  already warped) trajectory: f_{2->3}(f_{1->2}(t)).
- warp_root: C_root->test = C_root->entry · C_entry->test, rows renormalised (row mass kept as the fit weight),
  then one TPS root -> test fitted on those correspondences (`fit_composed`, execution λ_final and ρ), applied to
  the root's trajectory.
- selection_only: fresh registration root -> test applied to the root's trajectory.
The registration is the policy's method (`ttviz.engine.registrations`: tps_rpm, rope, known); `transfer` is the
only place a transfer mode becomes code. Positions and orientations go through `warp_poses`; the opening sequence
(root timing) and speed caps are kept.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits

from ttviz.engine.presets import CellWeights, TransferMode
from ttviz.engine.registrations import RegistrationMethod, method_named
from ttviz.errors import InvalidInputError
from ttviz.library import Library, LibraryEntry
from ttviz.registration import (
    EXECUTION,
    SELECTION,
    AveragedWarp,
    PreparedLibrary,
    Registration,
    RegistrationSettings,
    ThinPlateSpline,
    Warp,
    fit_from_correspondence,
    registration_costs,
    warp_poses,
)
from ttviz.trajectory import GripperTrajectory, Trajectory


@dataclass(frozen=True, eq=False)
class Transfer:
    """trajectory: the warped trajectory to execute. source: id of the entry whose trajectory was warped.
    reg_cost, bending_f, bending_g: the execution registration's cost and the bending energies of the applied
    warp and of the reverse warp (means over the voxel grids, see `transfer`). corr_to_root: (N_root, M)
    row-normalised composed correspondence root -> test (warp_root only, else None). warp: the warp applied to
    the source's trajectory (source cloud -> test). registration: the registration fitted onto the first grid's
    cloud (entry or root -> test; under warp_root from a derived entry, the derived entry's, whose correspondence
    was composed)."""

    trajectory: Trajectory
    source: str
    reg_cost: float
    bending_f: float
    bending_g: float
    corr_to_root: np.ndarray | None
    warp: Warp
    registration: Registration


def normalise_rows(corr: np.ndarray) -> np.ndarray:
    """Rows scaled to sum 1 (all-zero rows, i.e. outliers, stay zero)."""
    sums = corr.sum(axis=1, keepdims=True)
    return np.divide(corr, sums, out=np.zeros_like(corr), where=sums > 0)


def warp_trajectory(warp: object, trajectory: Trajectory) -> Trajectory:
    """Push both grippers' poses through `warp` (a Warp); openings and speed caps unchanged."""
    parts = [
        GripperTrajectory(warp_poses(warp, g.T_world_tool), g.opening) for g in (trajectory.left, trajectory.right)
    ]
    return Trajectory(parts[0], parts[1], trajectory.speed)


def pad_empty_rows(corr: np.ndarray) -> np.ndarray:
    """A copy of `corr` (N, M) in which a row whose mass underflowed (a point every registration called an outlier)
    has a negligible uniform mass instead: `fit_from_correspondence` weights each point by its row mass and would
    fail on a zero row."""
    padded = np.array(corr, dtype=np.float64)
    padded[padded.sum(axis=1) <= 0] = 1e-12 / padded.shape[1]
    return padded


def fit_composed(
    root_cloud: np.ndarray, target_cloud: np.ndarray, composed: np.ndarray, *, settings: RegistrationSettings
) -> ThinPlateSpline:
    """The TPS root (N, 3) -> target (M, 3) on a composed correspondence (N, M) (SPEC §4 (b); rows renormalised
    inside, each root point weighted by its row mass, empty rows padded by `pad_empty_rows`), at the settings'
    λ_final and ρ."""
    return fit_from_correspondence(
        root_cloud, target_cloud, pad_empty_rows(composed), bend_coef=settings.bend_final, rot_coef=settings.rot_coef
    )


def register(
    source: LibraryEntry,
    test_cloud: np.ndarray,
    *,
    settings: RegistrationSettings,
    method: RegistrationMethod,
    workers: int = 1,
    test_nodes: np.ndarray | None = None,
    cell_weights: CellWeights = "uniform",
    test_counts: np.ndarray | None = None,
) -> Registration:
    """The execution registration source.cloud -> test_cloud by `method`, with `workers` threads (test_nodes: the
    test rope's (V, 3) nodes, which "known" needs). cell_weights (`Policy.cell_weights`): "samples" weighs
    test_cloud's points by test_counts (M,), "both" the source's by its `LibraryEntry.cell_counts` too; only
    "tps_rpm" takes masses."""
    x_mass, y_mass = None, None
    if cell_weights != "uniform":
        if test_counts is None:
            raise InvalidInputError(f'test_counts: cell_weights "{cell_weights}" needs the test cloud\'s cell counts')
        y_mass = test_counts
    if cell_weights == "both":
        if source.cell_counts is None:
            raise InvalidInputError(
                f'cell_weights: "both" needs every library entry\'s cell counts; entry {source.id!r} keeps none '
                "(`ttviz demos counts` adds the originals')"
            )
        x_mass = source.cell_counts
    return method_named(method).register(
        source.cloud, source.nodes, test_cloud, settings=settings, y_nodes=test_nodes, workers=workers,
        x_mass=x_mass, y_mass=y_mass,
    )  # fmt: skip


@dataclass(frozen=True, eq=False)
class _Fit:
    """One cloud's part of `transfer`: the warp, the registration fitted, the entry whose trajectory the warp moves,
    the bending energy of the warp and the row-normalised correspondence root -> cloud (warp_root only)."""

    warp: Warp
    registration: Registration
    source: LibraryEntry
    bending_f: float
    corr_to_root: np.ndarray | None


def _fit(
    library: Library,
    chosen: LibraryEntry,
    test_cloud: np.ndarray,
    *,
    mode: TransferMode,
    settings: RegistrationSettings,
    registration: RegistrationMethod,
    workers: int,
    test_nodes: np.ndarray | None,
    cell_weights: CellWeights,
    test_counts: np.ndarray | None,
) -> _Fit:
    if mode == "warp_root" and not chosen.is_original:
        if chosen.corr_to_root is None:
            raise InvalidInputError(
                f"chosen: entry {chosen.id!r} has no corr_to_root; warp_root needs a library grown with warp_root"
            )
        reg = register(
            chosen, test_cloud, settings=settings, method=registration, workers=workers, test_nodes=test_nodes,
            cell_weights=cell_weights, test_counts=test_counts,
        )  # fmt: skip
        root = library.get(chosen.root)
        composed = pad_empty_rows(chosen.corr_to_root @ reg.corr)
        warp = fit_composed(root.cloud, test_cloud, composed, settings=settings)
        return _Fit(warp, reg, root, float(warp.bending_energy()), normalise_rows(composed))
    source = library.get(chosen.root) if mode == "selection_only" else chosen
    reg = register(
        source, test_cloud, settings=settings, method=registration, workers=workers, test_nodes=test_nodes,
        cell_weights=cell_weights, test_counts=test_counts,
    )  # fmt: skip
    corr = normalise_rows(reg.corr) if mode == "warp_root" else None
    return _Fit(reg.f, reg, source, float(reg.f.bending_energy()), corr)


def selection_costs(
    library_clouds: Sequence[np.ndarray] | PreparedLibrary,
    observed: Sequence[np.ndarray],
    *,
    cost_grids: int = 1,
    settings: RegistrationSettings = SELECTION,
    workers: int = 1,
    entries: np.ndarray | None = None,
    x_mass: Sequence[np.ndarray] | None = None,
    y_mass: np.ndarray | None = None,
) -> np.ndarray:
    """(L,) selection cost of every library cloud against an observation: `observed` is the observation on its voxel
    grids (`RopeWorld.observe_grids`, the test cloud first); the cost is the mean over the first cost_grids² of them
    (`Policy.cost_grids`; 1: the paper's cost on the test cloud, bit for bit). entries (K,): only those entries'
    (K,) costs, bit for bit those of the full call (`registration_costs`; the mean runs entry by entry).
    x_mass, y_mass: the library clouds' and the test cloud's cell masses (`registration_costs`'; one grid only)."""
    clouds = observed[: cost_grids * cost_grids]
    if len(clouds) != cost_grids * cost_grids:
        raise InvalidInputError(f"observed: expected at least {cost_grids * cost_grids} clouds, got {len(observed)}")
    if cost_grids > 1 and (x_mass is not None or y_mass is not None):
        raise InvalidInputError(f"x_mass, y_mass: cell masses are one grid's, expected cost_grids 1, got {cost_grids}")
    masses = {"x_mass": x_mass, "y_mass": y_mass}
    costs = [
        np.asarray(
            registration_costs(library_clouds, c, settings, workers=workers, entries=entries, **masses), np.float64
        )
        for c in clouds
    ]
    return costs[0] if len(costs) == 1 else np.mean(costs, axis=0)


@threadpool_limits.wrap(limits=1, user_api="blas")
def transfer(
    library: Library,
    chosen: LibraryEntry,
    test_cloud: np.ndarray,
    *,
    mode: TransferMode,
    settings: RegistrationSettings = EXECUTION,
    registration: RegistrationMethod = "tps_rpm",
    workers: int = 1,
    test_nodes: np.ndarray | None = None,
    grid_clouds: Sequence[np.ndarray] = (),
    cell_weights: CellWeights = "uniform",
    test_counts: np.ndarray | None = None,
) -> Transfer:
    """Warp the trajectory `mode` prescribes for `chosen` onto `test_cloud` (M, 3) (registration: the method,
    run with `workers` threads; test_nodes: the test rope's (V, 3) nodes, for "known").

    grid_clouds: the same observation downsampled on other voxel-grid offsets (`RopeWorld.observe_grids`, after
    `test_cloud`; `Policy.grids`). The trajectory is then moved by the mean of the warps onto every one of them
    (`AveragedWarp`): which cells the sensor's random sampling happens to fill, a partly filled cell counting as a
    whole point, is evened out (method §10). reg_cost and the bending energies are then the means over the
    grids; corr_to_root and registration stay those of `test_cloud`, the cloud a grown library keeps.

    cell_weights, test_counts: `Policy.cell_weights` and test_cloud's (M,) cell counts (`RopeWorld.observe_cells`).
    Under "samples" the counts are the test points' masses in the registration (`tps_rpm_bij`'s y_mass; "tps_rpm"
    only), so a cell the rope barely grazes weighs little (method §10); under "both" the registered entry's
    `cell_counts` are its points' masses too (x_mass). The counts are one grid's, so not with grid_clouds.

    BLAS runs single-threaded, as in an attempt (`run_attempt`): threaded sums differ in the last bits, so the app,
    `ttviz explain` and `ttviz transfer` get the attempt's result bit for bit wherever they call this."""
    if mode not in ("iterated", "warp_root", "selection_only"):
        raise InvalidInputError(f'mode: expected "iterated", "warp_root" or "selection_only", got {mode!r}')
    if cell_weights != "uniform" and len(grid_clouds):
        raise InvalidInputError(
            f'cell_weights: "{cell_weights}" weighs test_cloud\'s cells by their counts; expected no grid_clouds'
        )
    options = dict(
        mode=mode, settings=settings, registration=registration, workers=workers, test_nodes=test_nodes,
        cell_weights=cell_weights, test_counts=test_counts,
    )  # fmt: skip
    fits = [_fit(library, chosen, cloud, **options) for cloud in (test_cloud, *grid_clouds)]  # type: ignore[arg-type]
    first = fits[0]
    warp = first.warp if len(fits) == 1 else AveragedWarp(tuple(f.warp for f in fits))
    return Transfer(
        warp_trajectory(warp, first.source.trajectory),
        first.source.id,
        float(np.mean([f.registration.cost for f in fits])),
        float(np.mean([f.bending_f for f in fits])),
        float(np.mean([f.registration.g.bending_energy() for f in fits])),
        first.corr_to_root,
        warp,
        first.registration,
    )
