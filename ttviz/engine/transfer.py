"""Trajectory transfer from a chosen library entry onto a test cloud (SPEC §4), in the three variants.

- iterated: fresh TPS-RPM entry -> test (execution settings), applied to the entry's stored (possibly already
  warped) trajectory: f_{2->3}(f_{1->2}(t)).
- warp_root: C_root->test = C_root->entry · C_entry->test, rows renormalised (row mass kept as the fit weight),
  then one TPS root -> test fitted on those correspondences (`fit_from_correspondence`, execution λ_final and
  ρ), applied to the root's trajectory.
- selection_only: fresh TPS-RPM root -> test applied to the root's trajectory.
Every "TPS-RPM" above is `tps_rpm_bij`, or with registration="rope" `rope_registration` (arc-length
correspondences; the source entry's rope nodes give its cloud's order, so only the test cloud is read as a curve),
or with registration="known" `known_registration` (the true correspondences: needs the test rope's nodes, which
only the simulator has).
Positions and orientations go through `warp_poses`; the opening sequence (root timing) and speed caps are kept.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ttviz.engine.presets import RegistrationMethod, TransferMode
from ttviz.errors import InvalidInputError
from ttviz.library import Library, LibraryEntry
from ttviz.registration import (
    EXECUTION,
    AveragedWarp,
    Registration,
    RegistrationSettings,
    Warp,
    fit_from_correspondence,
    known_registration,
    order_from_nodes,
    rope_registration,
    tps_rpm_bij,
    warp_poses,
)
from ttviz.trajectory import GripperTrajectory, Trajectory


@dataclass(frozen=True)
class Transfer:
    """trajectory: the warped trajectory to execute. source: id of the entry whose trajectory was warped.
    reg_cost, bending_f, bending_g: the execution registration's cost and the bending energies of the applied
    warp and of the reverse warp. corr_to_root: (N_root, M) row-normalised composed correspondence root -> test
    (warp_root only, else None)."""

    trajectory: Trajectory
    source: str
    reg_cost: float
    bending_f: float
    bending_g: float
    corr_to_root: np.ndarray | None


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


def register(
    source: LibraryEntry,
    test_cloud: np.ndarray,
    *,
    settings: RegistrationSettings,
    method: RegistrationMethod,
    workers: int = 1,
    test_nodes: np.ndarray | None = None,
) -> Registration:
    """The execution registration source.cloud -> test_cloud by `method`, with `workers` threads (test_nodes: the
    test rope's (V, 3) nodes, which "known" needs)."""
    if method == "known":
        if test_nodes is None:
            raise InvalidInputError('registration "known": needs the test rope\'s nodes (test_nodes)')
        return known_registration(source.cloud, source.nodes, test_cloud, test_nodes, settings=settings)
    if method == "rope":
        x_order = order_from_nodes(source.cloud, source.nodes)
        return rope_registration(source.cloud, test_cloud, settings=settings, x_order=x_order, workers=workers)
    return tps_rpm_bij(source.cloud, test_cloud, settings=settings, workers=workers)


@dataclass(frozen=True)
class _Fit:
    """One cloud's warp for `transfer`: the warp, the entry whose trajectory it moves, the registration's cost and
    bending energies, and the row-normalised correspondence root -> cloud (warp_root only)."""

    warp: Warp
    source: LibraryEntry
    reg_cost: float
    bending_f: float
    bending_g: float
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
) -> _Fit:
    if mode == "warp_root" and not chosen.is_original:
        if chosen.corr_to_root is None:
            raise InvalidInputError(
                f"chosen: entry {chosen.id!r} has no corr_to_root; warp_root needs a library grown with warp_root"
            )
        reg = register(
            chosen, test_cloud, settings=settings, method=registration, workers=workers, test_nodes=test_nodes
        )
        root = library.get(chosen.root)
        composed = chosen.corr_to_root @ reg.corr
        # fit_from_correspondence renormalises rows (targets) and weights each root point by its row mass; a row
        # whose mass underflowed gets a negligible uniform one instead of failing the fit.
        empty = composed.sum(axis=1) <= 0
        composed[empty] = 1e-12 / composed.shape[1]
        warp = fit_from_correspondence(
            root.cloud, test_cloud, composed, bend_coef=settings.bend_final, rot_coef=settings.rot_coef
        )
        return _Fit(
            warp, root, float(reg.cost), float(warp.bending_energy()), float(reg.g.bending_energy()),
            normalise_rows(composed),
        )  # fmt: skip
    source = library.get(chosen.root) if mode == "selection_only" else chosen
    reg = register(source, test_cloud, settings=settings, method=registration, workers=workers, test_nodes=test_nodes)
    corr = normalise_rows(reg.corr) if mode == "warp_root" else None
    return _Fit(reg.f, source, float(reg.cost), float(reg.f.bending_energy()), float(reg.g.bending_energy()), corr)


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
) -> Transfer:
    """Warp the trajectory `mode` prescribes for `chosen` onto `test_cloud` (M, 3) (registration: the method,
    run with `workers` threads; test_nodes: the test rope's (V, 3) nodes, for "known").

    grid_clouds: the same observation downsampled on other voxel-grid offsets (`RopeWorld.observe_grids`, after
    `test_cloud`). The trajectory is then moved by the mean of the warps onto every one of them
    (`AveragedWarp`): which cells the sensor's random sampling happens to fill, a partly filled cell counting as a
    whole point, is evened out (method §10). reg_cost and the bending energies are then the means over the
    grids; corr_to_root stays that of `test_cloud`, the cloud a grown library keeps."""
    options = dict(mode=mode, settings=settings, registration=registration, workers=workers, test_nodes=test_nodes)
    fits = [_fit(library, chosen, cloud, **options) for cloud in (test_cloud, *grid_clouds)]  # type: ignore[arg-type]
    first = fits[0]
    warp = first.warp if len(fits) == 1 else AveragedWarp(tuple(f.warp for f in fits))
    return Transfer(
        warp_trajectory(warp, first.source.trajectory),
        first.source.id,
        float(np.mean([f.reg_cost for f in fits])),
        float(np.mean([f.bending_f for f in fits])),
        float(np.mean([f.bending_g for f in fits])),
        first.corr_to_root,
    )
