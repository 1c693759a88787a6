"""From a test cloud to a warped trajectory, and that trajectory executed on a rope fitted to the cloud.

The same steps as one step of an attempt (`ttviz.engine.attempt.run_attempt`): score every library entry with
the selection settings, choose greedily by the policy, register with the policy's execution registration and warp
the trajectory (`ttviz.engine.transfer.transfer`, the attempt's own step), all with single-threaded BLAS (as
attempts run) so a cloud saved from a simulated observation gives the attempt's choice and trajectory bit for bit.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from ttviz.engine.attempt import cloud_stage, entry_stages, library_table
from ttviz.engine.policies import choose, top_k
from ttviz.engine.presets import Policy
from ttviz.engine.selection import cost_counts, prepare_selection, step_costs
from ttviz.engine.transfer import Transfer, transfer
from ttviz.errors import InvalidInputError
from ttviz.library import Library
from ttviz.registration import EXECUTION, SELECTION, RegistrationSettings
from ttviz.scan.trajectory_file import Simulation
from ttviz.trajectory import Trajectory


@dataclass(frozen=True, eq=False)
class CloudTransfer:
    """costs: (L,) selection cost per library entry (+inf outside the policy's short list). top: ((entry id,
    cost), ...) the k cheapest. chosen: the entry picked. transfer: the execution registration's result (warped
    trajectory, costs)."""

    costs: np.ndarray
    top: tuple[tuple[str, float], ...]
    chosen: str
    transfer: Transfer


def library_rope_config(library: Library) -> Any:
    """The `RopeConfig` a generated library was recorded with (its meta), the defaults where it records none."""
    from ttviz.sim.config import RopeConfig

    recorded = library.meta.get("rope_config")
    if not isinstance(recorded, dict):
        return RopeConfig()
    names = {f.name for f in dataclasses.fields(RopeConfig)}
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in recorded.items() if k in names}
    return RopeConfig(**values)


@threadpool_limits.wrap(limits=1, user_api="blas")
def transfer_to_cloud(
    library: Library,
    cloud: np.ndarray,
    policy: Policy,
    *,
    selection: RegistrationSettings = SELECTION,
    execution: RegistrationSettings = EXECUTION,
    k: int = 5,
    grid_clouds: Sequence[np.ndarray] = (),
    cell_counts: np.ndarray | None = None,
) -> CloudTransfer:
    """Select over `library` for the (M, 3) test cloud and warp the chosen entry's trajectory onto it, as an
    attempt's step does (grid_clouds: the scan on the policy's other voxel grids, `ScanCloud.grid_clouds`;
    cell_counts: the scan's points per cell of `cloud`, `ScanCloud.cell_counts`, which weighted cell weights need;
    the stage extension reads the cloud's stage as attempts do). The policy is used greedily (exploration needs a
    training history a scan does not have); its registration "known" is refused (a scan has no rope nodes)."""
    if (policy.cell_weights != "uniform" or policy.cost_weights != "uniform") and cell_counts is None:
        raise InvalidInputError(
            f'cell_counts: cell_weights "{policy.cell_weights}", cost_weights "{policy.cost_weights}" need the '
            "scan's points per cell (ScanCloud.cell_counts)"
        )
    clouds, roots, is_original = library_table(library)
    greedy = policy.greedy()
    read = cloud_stage(cloud, library_rope_config(library), reader=policy.stage_reader) if policy.stages else None
    allowed = None if read is None else np.array([st == read for st in entry_stages(library)])
    table = prepare_selection(clouds, policy=greedy, settings=selection, cell_counts=cost_counts(library, policy))
    costs = step_costs(
        table, (cloud, *grid_clouds), policy=greedy, roots=roots, is_original=is_original, allowed=allowed,
        settings=selection, counts=cell_counts,
    )  # fmt: skip
    # Greedy choices never draw from the generator; it is only the argument `choose` requires.
    choice = choose(
        costs, roots=roots, is_original=is_original, policy=greedy, rng=np.random.default_rng(0), allowed=allowed
    )
    chosen = library.entries[choice.index]
    tr = transfer(
        library, chosen, cloud, mode=policy.transfer, settings=execution, registration=policy.registration,
        grid_clouds=grid_clouds if policy.grids > 1 else (), cell_weights=policy.cell_weights, test_counts=cell_counts,
    )  # fmt: skip
    top = tuple((library.entries[i].id, float(costs[i])) for i in top_k(costs, k))
    return CloudTransfer(costs, top, chosen.id, tr)


def execute_on_rope(
    world: Any, rope_nodes: np.ndarray, trajectory: Trajectory, *, record_fps: float | None = None
) -> tuple[Simulation, Any]:
    """Lay the rope along `rope_nodes` (V, 3), execute the trajectory, settle, check the knot.

    Returns the verdict and the execution's frames (None unless record_fps). A trajectory leaving the workspace
    is the verdict "invalid_transfer", as in an attempt.
    """
    from ttviz.errors import InvalidInputError
    from ttviz.knots import is_overhand

    world.reset(rope_nodes)
    try:
        result = world.execute(trajectory, record_fps=record_fps)
    except InvalidInputError as exc:
        return Simulation("invalid_transfer", False, str(exc)), None
    fault = result.fault if result.fault is not None else world.settle().fault
    grasps = tuple((g.gripper, g.waypoint, g.kind, g.vertex) for g in result.grasps)
    knot = bool(is_overhand(world.rope_nodes()))
    status = "ok" if fault is None else "sim_fault"
    return Simulation(status, knot, None if fault is None else fault.message, grasps, len(result.slips)), result.frames
