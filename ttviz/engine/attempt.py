"""One knot-tying attempt (SPEC §5) and its exact replay.

Per step: park the grippers, observe the cloud, score the library entries (batched, selection settings; every
entry, or the policy's short list: `ttviz.engine.selection`), choose by the policy, register with the execution
settings (the cells weighed by their sample counts under `Policy.cell_weights` "samples" or "both") and warp the
trajectory, execute, settle, check for the overhand knot. The attempt stops at the first knot, after max_steps, or
at a simulator fault / invalid transfer (the world restores the state from before the step, so the next step would
see the same rope and repeat it); its `AttemptRecord.outcome` says which.
All randomness comes from two generators spawned from the attempt's SeedSequence entropy: one for observations,
one for the policy, so an exploring policy does not shift the observation noise and an attempt is a pure
function of (world config, library, initial nodes, policy, seed, stats).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from ttviz.engine.policies import EntryStats, choose, top_k
from ttviz.engine.presets import Policy
from ttviz.engine.records import AttemptIdentity, AttemptRecord, StepPayload, StepRecord, StepStatus
from ttviz.engine.selection import cost_counts, prepare_selection, step_costs
from ttviz.engine.transfer import transfer
from ttviz.errors import InvalidInputError, SimulationError
from ttviz.knots import RopeStage, rope_stage
from ttviz.library import Library
from ttviz.registration import EXECUTION, SELECTION, RegistrationSettings
from ttviz.rope_fit import fit_rope_to_cloud


def attempt_generators(seed: Sequence[int]) -> tuple[np.random.Generator, np.random.Generator]:
    """(observation rng, policy rng) from SeedSequence(seed)."""
    obs, pol = np.random.SeedSequence(list(seed)).spawn(2)
    return np.random.default_rng(obs), np.random.default_rng(pol)


def library_table(library: Library) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """(clouds, roots (L,) int index of each root, is_original (L,) bool) in entry order."""
    index = {e.id: i for i, e in enumerate(library.entries)}
    clouds = [e.cloud for e in library.entries]
    roots = np.array([index[e.root] for e in library.entries], dtype=np.int64)
    is_original = np.array([e.is_original for e in library.entries], dtype=bool)
    return clouds, roots, is_original


def cloud_stage(cloud: np.ndarray, config: Any) -> RopeStage | None:
    """The `rope_stage` of a rope fitted along the (M, 3) cloud (`ttviz.rope_fit`; config: the world's
    RopeConfig), or None when no single rope fits it (a tight knot's tangle, a gap)."""
    try:
        return rope_stage(fit_rope_to_cloud(cloud, config).nodes)
    except InvalidInputError:
        return None


def entry_stages(library: Library) -> list[RopeStage]:
    """The `rope_stage` of every entry's state, in entry order (≈ 1 ms per entry, so cached by the nodes' bytes)."""
    return [_stage_of(e.nodes.tobytes(), e.nodes.shape[0]) for e in library.entries]


@functools.lru_cache(maxsize=8192)
def _stage_of(nodes: bytes, n: int) -> RopeStage:
    return rope_stage(np.frombuffer(nodes, dtype=np.float64).reshape(n, 3))


@threadpool_limits.wrap(limits=1, user_api="blas")
def run_attempt(
    world: object,
    library: Library,
    initial_nodes: np.ndarray,
    policy: Policy,
    seed: Sequence[int],
    *,
    identity: AttemptIdentity,
    max_steps: int = 5,
    stats: EntryStats | None = None,
    record_fps: float | None = None,
    top_k_logged: int = 5,
    selection: RegistrationSettings = SELECTION,
    execution: RegistrationSettings = EXECUTION,
    registration_threads: int = 1,
) -> AttemptRecord:
    """Run one attempt from `initial_nodes` (V, 3) in `world` (a RopeWorld) and return its record (with payload).

    seed: SeedSequence entropy (e.g. (run seed, phase, set, attempt)). stats: training statistics aligned with
    `library.entries` (explore="ucb"). record_fps: keep execution frames in the payload for logging.
    registration_threads: threads of the library scoring and the execution registration (their results, hence the
    record, do not depend on it).
    BLAS runs single-threaded inside: threaded sums differ in the last bits between thread counts, and the rope
    turns such differences into different outcomes; this keeps an attempt identical in any process.
    """
    if max_steps < 1:
        raise InvalidInputError(f"max_steps: expected >= 1, got {max_steps}")
    if len(library) == 0:
        raise InvalidInputError("library: expected at least one entry")
    obs_rng, pol_rng = attempt_generators(seed)
    clouds, roots, is_original = library_table(library)
    counted = cost_counts(library, policy)
    table = prepare_selection(
        clouds, policy=policy, settings=selection, workers=registration_threads, cell_counts=counted
    )
    stages = entry_stages(library)
    t_start = time.perf_counter()
    world.reset(np.asarray(initial_nodes, dtype=np.float64))
    steps: list[StepRecord] = []
    payload: list[StepPayload] = []
    timing_steps: list[dict[str, float]] = []
    success = False
    for k in range(max_steps):
        t0 = time.perf_counter()
        world.move_grippers_away()
        nodes = world.rope_nodes()
        observed, counts = world.observe_cells(obs_rng, policy.observed_grids)
        cloud, grid_clouds = observed[0], observed[1:] if policy.grids > 1 else ()
        t_observed = time.perf_counter()
        read = cloud_stage(cloud, world.config) if policy.stages else None
        allowed = None if read is None else np.array([st == read for st in stages])
        costs = step_costs(
            table, observed, policy=policy, roots=roots, is_original=is_original, allowed=allowed, settings=selection,
            workers=registration_threads, counts=counts,
        )  # fmt: skip
        choice = choose(
            costs, roots=roots, is_original=is_original, policy=policy, rng=pol_rng, stats=stats, allowed=allowed
        )
        chosen = library.entries[choice.index]
        t1 = time.perf_counter()
        tr = transfer(
            library,
            chosen,
            cloud,
            mode=policy.transfer,
            settings=execution,
            registration=policy.registration,
            workers=registration_threads,
            test_nodes=nodes,
            grid_clouds=grid_clouds,
            cell_weights=policy.cell_weights,
            test_counts=counts,
        )
        t2 = time.perf_counter()
        fault, grasps, slips, frames, sim_execute, sim_settle = None, (), (), None, 0.0, 0.0
        invalid: str | None = None
        try:
            result = world.execute(tr.trajectory, record_fps=record_fps)
        except InvalidInputError as exc:
            invalid = str(exc)  # a warp that sends a waypoint outside the workspace: a failed transfer
        else:
            fault, grasps, slips, frames = result.fault, result.grasps, result.slips, result.frames
            sim_execute = result.sim_time
        t3 = time.perf_counter()
        if invalid is None and fault is None:
            settled = world.settle()
            sim_settle, fault = settled.sim_time, settled.fault
        t_settled = time.perf_counter()
        status: StepStatus = "invalid_transfer" if invalid else ("ok" if fault is None else "sim_fault")
        detail = invalid if invalid else (None if fault is None else fault.message)
        stage_after = rope_stage(world.rope_nodes())
        knot = stage_after == "knot"
        t4 = time.perf_counter()
        top = top_k(costs, top_k_logged)
        steps.append(
            StepRecord(
                step=k,
                chosen=chosen.id,
                witness=library.entries[choice.witness].id,
                probability=choice.probability,
                n_candidates=choice.n_candidates,
                top=tuple((library.entries[i].id, float(costs[i])) for i in top),
                transfer=policy.transfer,
                reg_cost=tr.reg_cost,
                bending_f=tr.bending_f,
                bending_g=tr.bending_g,
                trajectory=tr.trajectory,
                status=status,
                fault=None if fault is None else fault.kind,
                detail=detail,
                grasps=grasps,
                slips=slips,
                knot=knot,
                sim_time=float(sim_execute + sim_settle),
                n_cloud=len(cloud),
                stage_before=rope_stage(nodes),
                stage_after=stage_after,
                chosen_stage=stages[choice.index],
            )
        )
        payload.append(
            StepPayload(
                cloud, nodes, tr.corr_to_root, frames=frames, grid_clouds=tuple(grid_clouds), cell_counts=counts
            )
        )
        timing_steps.append(
            {
                "observe": t_observed - t0,
                "select": t1 - t_observed,
                "transfer": t2 - t1,
                "execute": t3 - t2,
                "settle": t_settled - t3,
                "knot": t4 - t_settled,
                "sim_execute": sim_execute,
                "sim_settle": sim_settle,
            }
        )
        if knot:
            success = True
            break
        if status != "ok":
            # State restored to before the step: retrying would repeat the same choice and fault.
            break
    return AttemptRecord(
        identity=identity,
        seed=tuple(int(s) for s in seed),
        library_size=len(library),
        max_steps=max_steps,
        policy=policy,
        success=success,
        steps=tuple(steps),
        timing={"total": time.perf_counter() - t_start, "steps": timing_steps},
        payload=tuple(payload),
    )


def replay_attempt(
    world: object,
    library: Library,
    initial_nodes: np.ndarray,
    record: AttemptRecord,
    *,
    stats: EntryStats | None = None,
    record_fps: float | None = 10.0,
    strict: bool = True,
) -> AttemptRecord:
    """Re-run a stored attempt exactly (same library, initial state, policy, seed and stats as when it ran) and
    return the fresh record, whose payload carries the clouds and frames to step through.

    Raises SimulationError if the replay diverges from the stored record (chosen entries, knot verdicts, success),
    unless not `strict` (`ttviz explain` reports a divergence step by step instead).
    """
    if len(library) != record.library_size:
        raise InvalidInputError(
            f"library: record {record.key!r} ran with {record.library_size} entries, this library has {len(library)}"
        )
    fresh = run_attempt(
        world,
        library,
        initial_nodes,
        record.policy,
        record.seed,
        identity=record.identity,
        max_steps=record.max_steps,
        stats=stats,
        record_fps=record_fps,
        top_k_logged=len(record.steps[0].top) if record.steps else 5,
    )
    got = [(s.chosen, s.knot, s.status, len(s.slips)) for s in fresh.steps]
    want = [(s.chosen, s.knot, s.status, len(s.slips)) for s in record.steps]
    if strict and (got != want or fresh.success != record.success):
        raise SimulationError(
            f"replay of {record.key!r} diverged from the stored record: steps (chosen, knot, status, slips) {got} vs "
            f"{want}"
        )
    return fresh
