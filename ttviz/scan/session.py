"""One scan transfer end to end: select and warp, optionally simulate on a fitted rope and record, as a document.

Shared by `ttviz transfer` and the app's download, so both write the same file for the same cloud.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any

from ttviz.engine.presets import Policy
from ttviz.errors import InvalidInputError
from ttviz.library import Library
from ttviz.registration import EXECUTION, SELECTION, RegistrationSettings
from ttviz.rope_fit import RopeFit, fit_rope_to_cloud
from ttviz.scan.pipeline import (
    CloudTransfer,
    execute_on_rope,
    library_rope_config,
    transfer_to_cloud,
)
from ttviz.scan.prepare import ScanCloud
from ttviz.scan.trajectory_file import TrajectoryDocument


@dataclass(frozen=True, eq=False)
class ScanOutcome:
    """document: what the trajectory file holds. result: the selection and transfer. fit: the rope fitted to the
    cloud (when simulated). not_simulated: why a simulation that was asked for did not run (no rope fits the
    cloud, or the fitted rope does not lie on the table)."""

    document: TrajectoryDocument
    result: CloudTransfer
    fit: RopeFit | None
    not_simulated: str | None = None


def make_document(
    library: Library,
    cloud: ScanCloud,
    policy: Policy,
    result: CloudTransfer,
    *,
    selection: RegistrationSettings,
    execution: RegistrationSettings,
    library_info: dict[str, Any],
    filters: dict[str, Any],
    simulation: Any = None,
) -> TrajectoryDocument:
    tr = result.transfer
    return TrajectoryDocument(
        trajectory=tr.trajectory,
        chosen=result.chosen,
        top=result.top,
        n_entries=len(library),
        mode=policy.transfer,
        source=tr.source,
        reg_cost=tr.reg_cost,
        bending_f=tr.bending_f,
        bending_g=tr.bending_g,
        cloud=cloud.points,
        cloud_source=os.path.basename(cloud.source),
        n_read=cloud.n_read,
        settings={
            "policy": dataclasses.asdict(policy.greedy()),
            "selection": dataclasses.asdict(selection),
            "execution": dataclasses.asdict(execution),
            "cloud": filters,
        },
        library={**library_info, "n_entries": len(library)},
        simulation=simulation,
    )


def run_scan_transfer(
    library: Library,
    cloud: ScanCloud,
    policy: Policy,
    *,
    library_info: dict[str, Any],
    filters: dict[str, Any],
    k: int = 5,
    simulate: bool = False,
    rrd: str | os.PathLike[str] | None = None,
    selection: RegistrationSettings = SELECTION,
    execution: RegistrationSettings = EXECUTION,
    progress: bool = False,
) -> ScanOutcome:
    """Select and warp for `cloud`; with `simulate`, execute on a rope fitted to the cloud's points; with `rrd`,
    write a Rerun recording of it all."""
    from tqdm import tqdm

    stages = 1 + int(simulate) + int(rrd is not None)
    with tqdm(total=stages, desc="transfer", unit="stage", disable=not progress) as bar:
        result = transfer_to_cloud(
            library, cloud.points, policy, selection=selection, execution=execution, k=k,
            grid_clouds=cloud.grid_clouds, cell_counts=cloud.cell_counts,
        )  # fmt: skip
        bar.update()
        fit = frames = verdict = not_simulated = None
        if simulate:
            from ttviz.sim import RopeWorld

            rope_config = library_rope_config(library)
            world = RopeWorld(rope_config)
            try:
                fit = fit_rope_to_cloud(cloud.points, rope_config)
                record_fps = 10.0 if rrd is not None else None
                verdict, frames = execute_on_rope(world, fit.nodes, result.transfer.trajectory, record_fps=record_fps)
            except InvalidInputError as exc:  # the trajectory is still worth writing: say why it was not simulated
                not_simulated = f"{cloud.source}: not simulated: {exc}"
            finally:
                world.close()
            bar.update()
        doc = make_document(
            library,
            cloud,
            policy,
            result,
            selection=selection,
            execution=execution,
            library_info=library_info,
            filters=filters,
            simulation=verdict,
        )
        if rrd is not None:
            from ttviz.scan.recording import write_transfer_rrd

            source = library.get(result.transfer.source).cloud
            write_transfer_rrd(
                rrd,
                doc,
                entry_cloud=library.get(result.chosen).cloud,
                source_cloud=source,
                warp=result.transfer.warp,
                fitted_rope=None if fit is None else fit.nodes,
                frames=frames,
            )
            bar.update()
    return ScanOutcome(doc, result, fit, not_simulated)
