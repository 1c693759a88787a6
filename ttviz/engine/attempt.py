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
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from ttviz.engine.policies import EntryStats, choose, top_k
from ttviz.engine.presets import Policy, StageReader
from ttviz.engine.records import AttemptIdentity, AttemptRecord, StepPayload, StepRecord, StepStatus
from ttviz.engine.selection import cost_counts, prepare_selection, step_costs
from ttviz.engine.transfer import transfer
from ttviz.errors import InvalidInputError, SimulationError
from ttviz.knots import RopeStage, rope_stage
from ttviz.library import Library, LibraryEntry
from ttviz.registration import EXECUTION, SELECTION, RegistrationSettings
from ttviz.registration.rope_order import order_rope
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


def cloud_stage(cloud: np.ndarray, config: Any, *, reader: StageReader) -> RopeStage | None:
    """The `rope_stage` of the (M, 3) cloud read as one rope, or None when it cannot be (a gap, a tangle). reader
    "order": the curve `order_rope` traces through the cloud (its beads, heights included); "fit": the rope
    `ttviz.rope_fit` walks along it (config: the world's RopeConfig)."""
    try:
        if reader == "order":
            return rope_stage(order_rope(cloud).beads)
        return rope_stage(fit_rope_to_cloud(cloud, config).nodes)
    except InvalidInputError:
        return None


def entry_stages(library: Library) -> list[RopeStage]:
    """The `rope_stage` of every entry's state, in entry order (≈ 1 ms per entry, so cached by the nodes' bytes)."""
    return [_stage_of(e.nodes.tobytes(), e.nodes.shape[0]) for e in library.entries]


@functools.lru_cache(maxsize=8192)
def _stage_of(nodes: bytes, n: int) -> RopeStage:
    return rope_stage(np.frombuffer(nodes, dtype=np.float64).reshape(n, 3))


@dataclass(eq=False)
class _Node:
    """A step's start as the attempts whose earlier choices agree all see it: the world after parking the
    grippers (`RopeWorld.get_state`), the observation rng after observing, the true nodes (V, 3), the observed
    clouds (the test cloud first) and cells' counts; the selection cost of every entry scored against it so far;
    the executed step for every entry chosen here so far."""

    state: Any
    obs_rng: dict[str, Any]
    nodes: np.ndarray
    observed: tuple[np.ndarray, ...]
    counts: np.ndarray
    costs: dict[str, float] = field(default_factory=dict)
    children: dict[str, tuple[StepRecord, StepPayload, dict[str, float]]] = field(default_factory=dict)


class StepMemo:
    """The steps one evaluation state's attempts share across nested libraries (each a prefix of the next, as a
    training set's snapshots are), under the same initial nodes, seed, greedy policy and max_steps.

    A greedy attempt is a pure function of its choices so far: equal choices mean the same rope, observation and
    observation rng at the next step. So an attempt against a later library scores only the entries no earlier
    library had, and executes only the steps whose choice differs; every record equals that of a plain
    `run_attempt` call except for its timings (`timing["steps"][k]["reused"]`: 1 where the step was not re-run).
    Selection costs are computed entry by entry, so an entry's cost does not depend on the library around it."""

    def __init__(self) -> None:
        self.nodes: dict[tuple[str, ...], _Node] = {}
        self._bound: tuple[Any, ...] | None = None
        self._ids: tuple[str, ...] = ()

    @staticmethod
    def shares(policy: Policy) -> bool:
        """Whether attempts under `policy` can share steps: greedy, and scoring every entry (a short list's costs
        depend on the library around the entries)."""
        return policy.explore == "greedy" and policy.shortlist is None

    def bind(
        self,
        library: Library,
        initial_nodes: np.ndarray,
        policy: Policy,
        seed: Sequence[int],
        max_steps: int,
        *,
        shared: bool,
        stats: EntryStats | None,
    ) -> None:
        """Check that an attempt may use this memo (a private one: any attempt) and note its library."""
        if not shared:
            return
        if not self.shares(policy) or stats is not None:
            raise InvalidInputError(
                "memo: shared steps need a greedy policy that scores every entry, without stats; got explore "
                f"{policy.explore!r}, shortlist {policy.shortlist}"
            )
        key = (np.asarray(initial_nodes, dtype=np.float64).tobytes(), policy, tuple(int(x) for x in seed), max_steps)
        if self._bound is None:
            self._bound = key
        elif key != self._bound:
            raise InvalidInputError("memo: bound to another initial state, policy, seed or max_steps")
        ids = tuple(e.id for e in library.entries)
        n = min(len(ids), len(self._ids))
        if ids[:n] != self._ids[:n]:
            raise InvalidInputError("library: its entries neither extend nor begin those of the memo's libraries")
        self._ids = max(ids, self._ids, key=len)


def _execute_step(
    world: Any,
    library: Library,
    chosen: LibraryEntry,
    chosen_stage: RopeStage,
    node: _Node,
    k: int,
    *,
    policy: Policy,
    execution: RegistrationSettings,
    record_fps: float | None,
    workers: int,
    grid_clouds: tuple[np.ndarray, ...],
) -> tuple[StepRecord, StepPayload, dict[str, float]]:
    """Transfer `chosen`'s trajectory onto the node's observation, execute it from the world's current state (the
    node's), settle and read the rope's stage. The record's choice fields (witness, probability, n_candidates, top)
    are left for the attempt to fill in: they depend on its library."""
    cloud = node.observed[0]
    t1 = time.perf_counter()
    tr = transfer(
        library,
        chosen,
        cloud,
        mode=policy.transfer,
        settings=execution,
        registration=policy.registration,
        workers=workers,
        test_nodes=node.nodes,
        grid_clouds=grid_clouds,
        cell_weights=policy.cell_weights,
        test_counts=node.counts,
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
    stage_after = rope_stage(world.rope_nodes())
    t4 = time.perf_counter()
    step = StepRecord(
        step=k,
        chosen=chosen.id,
        witness=chosen.id,
        probability=1.0,
        n_candidates=1,
        top=(),
        transfer=policy.transfer,
        reg_cost=tr.reg_cost,
        bending_f=tr.bending_f,
        bending_g=tr.bending_g,
        trajectory=tr.trajectory,
        status=status,
        fault=None if fault is None else fault.kind,
        detail=invalid if invalid else (None if fault is None else fault.message),
        grasps=grasps,
        slips=slips,
        knot=stage_after == "knot",
        sim_time=float(sim_execute + sim_settle),
        n_cloud=len(cloud),
        stage_before=rope_stage(node.nodes),
        stage_after=stage_after,
        chosen_stage=chosen_stage,
    )
    step_payload = StepPayload(
        cloud, node.nodes, tr.corr_to_root, frames=frames, grid_clouds=tuple(grid_clouds), cell_counts=node.counts
    )
    timing = {
        "transfer": t2 - t1,
        "execute": t3 - t2,
        "settle": t_settled - t3,
        "knot": t4 - t_settled,
        "sim_execute": sim_execute,
        "sim_settle": sim_settle,
    }
    return step, step_payload, timing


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
    memo: StepMemo | None = None,
) -> AttemptRecord:
    """Run one attempt from `initial_nodes` (V, 3) in `world` (a RopeWorld) and return its record (with payload).

    seed: SeedSequence entropy (e.g. (run seed, phase, set, attempt)). stats: training statistics aligned with
    `library.entries` (explore="ucb"). record_fps: keep execution frames in the payload for logging.
    registration_threads: threads of the library scoring and the execution registration (their results, hence the
    record, do not depend on it). memo: steps shared with this state's attempts against nested libraries
    (`StepMemo`; None: the attempt's own).
    BLAS runs single-threaded inside: threaded sums differ in the last bits between thread counts, and the rope
    turns such differences into different outcomes; this keeps an attempt identical in any process.
    """
    if max_steps < 1:
        raise InvalidInputError(f"max_steps: expected >= 1, got {max_steps}")
    if len(library) == 0:
        raise InvalidInputError("library: expected at least one entry")
    obs_rng, pol_rng = attempt_generators(seed)
    shared = memo is not None
    memo = StepMemo() if memo is None else memo
    memo.bind(library, initial_nodes, policy, seed, max_steps, shared=shared, stats=stats)
    clouds, roots, is_original = library_table(library)
    ids = [e.id for e in library.entries]
    counted = cost_counts(library, policy)
    table = prepare_selection(
        clouds, policy=policy, settings=selection, workers=registration_threads, cell_counts=counted
    )
    stages = entry_stages(library)
    t_start = time.perf_counter()
    steps: list[StepRecord] = []
    payload: list[StepPayload] = []
    timing_steps: list[dict[str, float]] = []
    success = False
    live = False  # whether the world (and the observation rng) hold the current step's start
    if () not in memo.nodes:
        world.reset(np.asarray(initial_nodes, dtype=np.float64))
        live = True
    prefix: tuple[str, ...] = ()
    for k in range(max_steps):
        t0 = time.perf_counter()
        node = memo.nodes.get(prefix)
        if node is None:
            if not live:
                raise RuntimeError(f"step memo: step {k} after {prefix} is neither stored nor reached")
            world.move_grippers_away()
            nodes = world.rope_nodes()
            observed, counts = world.observe_cells(obs_rng, policy.observed_grids)
            node = _Node(world.get_state(), obs_rng.bit_generator.state, nodes, tuple(observed), counts)
            memo.nodes[prefix] = node
            live = True
        cloud = node.observed[0]
        grid_clouds = node.observed[1:] if policy.grids > 1 else ()
        t_observed = time.perf_counter()
        read = cloud_stage(cloud, world.config, reader=policy.stage_reader) if policy.stages else None
        allowed = None if read is None else np.array([st == read for st in stages])
        missing = [i for i, entry_id in enumerate(ids) if entry_id not in node.costs]
        if missing:
            fresh = step_costs(
                table, node.observed, policy=policy, roots=roots, is_original=is_original, allowed=allowed,
                settings=selection, workers=registration_threads, counts=node.counts,
                entries=None if len(missing) == len(ids) else np.array(missing),
            )  # fmt: skip
            node.costs.update(zip((ids[i] for i in missing), fresh.tolist(), strict=True))
        costs = np.array([node.costs[entry_id] for entry_id in ids])
        choice = choose(
            costs, roots=roots, is_original=is_original, policy=policy, rng=pol_rng, stats=stats, allowed=allowed
        )
        chosen = library.entries[choice.index]
        t1 = time.perf_counter()
        ran = node.children.get(chosen.id)
        if ran is None:
            if not live:  # an earlier library chose otherwise here: run this step from the stored start
                world.set_state(node.state)
                obs_rng.bit_generator.state = node.obs_rng
            ran = _execute_step(
                world, library, chosen, stages[choice.index], node, k, policy=policy, execution=execution,
                record_fps=record_fps, workers=registration_threads, grid_clouds=grid_clouds,
            )  # fmt: skip
            node.children[chosen.id] = ran
            live = True
        else:
            live = False
        step, step_payload, step_timing = ran
        top = top_k(costs, top_k_logged)
        steps.append(
            replace(
                step,
                chosen=chosen.id,
                witness=library.entries[choice.witness].id,
                probability=choice.probability,
                n_candidates=choice.n_candidates,
                top=tuple((library.entries[i].id, float(costs[i])) for i in top),
            )
        )
        payload.append(step_payload)
        spent = step_timing if live else dict.fromkeys(step_timing, 0.0)
        timing_steps.append(spent | {"observe": t_observed - t0, "select": t1 - t_observed, "reused": float(not live)})
        if step.knot:
            success = True
            break
        if step.status != "ok":
            # State restored to before the step: retrying would repeat the same choice and fault.
            break
        prefix += (chosen.id,)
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
