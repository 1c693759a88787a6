"""Attempt records: what one attempt did, step by step, and their JSON-lines form.

A record's JSON holds everything needed to identify and replay the attempt (key, task set and index, seed
entropy, policy, library size) and what happened (per step: chosen entry, top-k costs, registration summary,
the warped trajectory in `ttviz.codec`'s packed float32 form, grasp and slip events, status
with the fault kind, knot verdict), and the attempt's outcome by cause (`Outcome`) with its misgrasp and slip
counts. Wall-clock timings live under the one top-level "timing" field so that comparisons between runs drop
exactly that field. Large arrays needed only in memory (observed clouds, node states, exact correspondences,
recorded frames) travel in `payload`, which is never serialised.

One module on purpose: the record types and their JSON form, written and validated field by field,
change together; splitting them would put every field in two places.

Record version 2 (grasps that slip): version 1 files (from before slipping grasps changed the physics, with faults
and invalid transfers both under "sim_error") are rejected with a message naming both versions.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from typing import Any, Literal, get_args, get_type_hints

import numpy as np

from ttviz.codec import trajectory_from_packed, trajectory_to_packed
from ttviz.engine.presets import Policy
from ttviz.errors import FileFormatError, InvalidInputError
from ttviz.jsonfields import Fields
from ttviz.knots import ROPE_STAGES, RopeStage
from ttviz.sim.types import FAULT_KINDS, FaultKind, GraspEvent, SlipEvent
from ttviz.trajectory import GRIPPERS, Trajectory

Phase = Literal["train", "eval"]
StepStatus = Literal["ok", "sim_fault", "invalid_transfer"]
STEP_STATUSES: tuple[StepStatus, ...] = ("ok", "sim_fault", "invalid_transfer")
# Every attempt ends in exactly one: knot; no_knot (ran out of steps); sim_fault (the simulator stopped a step:
# overstretch, off_table, unstable); invalid_transfer (warped waypoints outside the workspace).
Outcome = Literal["knot", "no_knot", "sim_fault", "invalid_transfer"]
OUTCOMES: tuple[Outcome, ...] = ("knot", "no_knot", "sim_fault", "invalid_transfer")
RECORD_VERSION = 2


def train_key(variant: str, set_index: int, index: int) -> str:
    return f"train/{variant}/set{set_index:02d}/a{index:04d}"


def eval_key(variant: str, set_index: int | None, snapshot: int | None, index: int) -> str:
    """Without a set: the baseline, or a variant's own baseline (its rule on the originals)."""
    if set_index is None or snapshot is None:
        return f"eval/baseline/e{index:04d}" if variant == "baseline" else f"eval/{variant}/originals/e{index:04d}"
    return f"eval/{variant}/set{set_index:02d}/after{snapshot:04d}/e{index:04d}"


@dataclass(frozen=True)
class StepPayload:
    """In-memory companions of a step (never serialised). cloud (M, 3) observed; nodes (V, 3) true rope at the
    step start; corr_to_root (N_root, M) row-normalised or None; frames: the recorded execution or None;
    grid_clouds: the same observation on the other voxel grids of the execution warp (`Policy.grids`);
    cell_counts: (M,) int the sensed points in each of cloud's cells (`RopeWorld.observe_cells`; the execution
    registration weighs them under `Policy.cell_weights` "samples" or "both", and a grown library keeps them), or
    None where the step's observation kept none (a scan)."""

    cloud: np.ndarray
    nodes: np.ndarray
    corr_to_root: np.ndarray | None
    frames: Any = None
    grid_clouds: tuple[np.ndarray, ...] = ()
    cell_counts: np.ndarray | None = None


@dataclass(frozen=True)
class StepRecord:
    """One step. chosen: entry whose trajectory was transferred; witness: entry whose cost won (eq2: a state of
    chosen's root). top: the top-k (entry id, cost) of the scoring. registration: cost and bending energies of
    the execution registration (f: source -> test, g: test -> source). status: "ok", "sim_fault" (fault: its
    kind) or "invalid_transfer"; detail: the fault's or the rejected waypoint's message. grasps, slips: the
    execution's events. knot: verdict after settling. sim_time: simulated seconds of execution + settling.
    stage_before, stage_after: the rope's `rope_stage` at the step's start and end (after a fault: the restored
    start); chosen_stage: that of the chosen entry's state. None in records written before stages were kept."""

    step: int
    chosen: str
    witness: str
    probability: float
    n_candidates: int
    top: tuple[tuple[str, float], ...]
    transfer: str
    reg_cost: float
    bending_f: float
    bending_g: float
    trajectory: Trajectory = field(compare=False)
    status: StepStatus
    fault: FaultKind | None
    detail: str | None
    grasps: tuple[GraspEvent, ...]
    slips: tuple[SlipEvent, ...]
    knot: bool
    sim_time: float
    n_cloud: int
    stage_before: RopeStage | None = None
    stage_after: RopeStage | None = None
    chosen_stage: RopeStage | None = None

    def __post_init__(self) -> None:
        if self.status not in STEP_STATUSES:
            raise InvalidInputError(f"status: expected one of {STEP_STATUSES}, got {self.status!r}")
        if (self.fault is not None) != (self.status == "sim_fault") or (
            self.fault is not None and self.fault not in FAULT_KINDS
        ):
            raise InvalidInputError(
                f"fault: expected one of {FAULT_KINDS} exactly when status is 'sim_fault', got {self.fault!r} "
                f"with status {self.status!r}"
            )
        stages = (self.stage_before, self.stage_after, self.chosen_stage)
        if stages != (None,) * 3 and not all(s in ROPE_STAGES for s in stages):
            raise InvalidInputError(
                f"stage_before, stage_after, chosen_stage: expected all None or all of {ROPE_STAGES}, got {stages}"
            )

    @property
    def misgrasps(self) -> int:
        return sum(e.kind == "misgrasp" for e in self.grasps)

    @property
    def misgrasp(self) -> bool:
        return self.misgrasps > 0

    def to_json(self) -> dict[str, Any]:
        stages = {"before": self.stage_before, "after": self.stage_after, "chosen": self.chosen_stage}
        return {
            "step": self.step,
            "chosen": self.chosen,
            "witness": self.witness,
            "probability": self.probability,
            "n_candidates": self.n_candidates,
            "top": [[i, c if math.isfinite(c) else None] for i, c in self.top],
            "transfer": self.transfer,
            "registration": {"cost": self.reg_cost, "bending_f": self.bending_f, "bending_g": self.bending_g},
            "trajectory": trajectory_to_packed(self.trajectory),
            "status": self.status,
            "fault": self.fault,
            "detail": self.detail,
            "grasps": [asdict(e) for e in self.grasps],
            "slips": [{k: v for k, v in asdict(e).items() if k != "kind"} for e in self.slips],
            "knot": self.knot,
            "sim_time": self.sim_time,
            "n_cloud": self.n_cloud,
        } | ({} if self.stage_before is None else {"stages": stages})

    @staticmethod
    def from_json(d: Any, where: str) -> StepRecord:
        r = Fields(d, where)
        reg = r.sub("registration")
        try:
            return StepRecord(
                step=r.get("step", int),
                chosen=r.get("chosen", str),
                witness=r.get("witness", str),
                probability=r.number("probability"),
                n_candidates=r.get("n_candidates", int),
                top=tuple(_top_item(item, f"{where}.top[{i}]") for i, item in enumerate(r.items("top"))),
                transfer=r.get("transfer", str),
                reg_cost=reg.number("cost"),
                bending_f=reg.number("bending_f"),
                bending_g=reg.number("bending_g"),
                trajectory=trajectory_from_packed(r.get("trajectory", dict), f"{where}.trajectory"),
                status=r.choice("status", STEP_STATUSES),  # type: ignore[arg-type]
                fault=None if r.get("fault", (str, type(None))) is None else r.choice("fault", FAULT_KINDS),  # type: ignore[arg-type]
                detail=r.get("detail", (str, type(None))),
                grasps=tuple(_grasp(g, f"{where}.grasps[{i}]") for i, g in enumerate(r.items("grasps"))),
                slips=tuple(_slip(g, f"{where}.slips[{i}]") for i, g in enumerate(r.items("slips"))),
                knot=r.get("knot", bool),
                sim_time=r.number("sim_time"),
                n_cloud=r.get("n_cloud", int),
                **_stages(r),
            )
        except InvalidInputError as exc:
            raise FileFormatError(f"{where}: {exc}") from exc


def _stages(r: Fields) -> dict[str, RopeStage | None]:
    """The optional "stages" object {"before", "after", "chosen"} as StepRecord fields (older records lack it)."""
    if "stages" not in r.obj:
        return {}
    st = r.sub("stages")
    return {
        "stage_before": st.choice("before", ROPE_STAGES),
        "stage_after": st.choice("after", ROPE_STAGES),
        "chosen_stage": st.choice("chosen", ROPE_STAGES),
    }


def _top_item(item: Any, where: str) -> tuple[str, float]:
    """One [entry id, cost or null (infinite)] pair of a step's top-k list."""
    ok = isinstance(item, list) and len(item) == 2 and isinstance(item[0], str)
    cost = item[1] if ok else None
    if not ok or (cost is not None and (isinstance(cost, bool) or not isinstance(cost, int | float))):
        raise FileFormatError(f"{where}: expected [entry id, cost or null], got {item!r}")
    return item[0], math.inf if cost is None else float(cost)


def _grasp(d: Any, where: str) -> GraspEvent:
    r = Fields(d, where)
    return GraspEvent(
        gripper=r.choice("gripper", GRIPPERS),  # type: ignore[arg-type]
        waypoint=r.get("waypoint", int),
        time=r.number("time"),
        kind=r.choice("kind", ("grasp", "release", "misgrasp")),  # type: ignore[arg-type]
        vertex=r.get("vertex", (int, type(None))),
    )


def _slip(d: Any, where: str) -> SlipEvent:
    r = Fields(d, where)
    return SlipEvent(
        gripper=r.choice("gripper", GRIPPERS),  # type: ignore[arg-type]
        waypoint=r.get("waypoint", int),
        time=r.number("time"),
        vertices=r.get("vertices", int),
        vertex=r.get("vertex", (int, type(None))),
        force=r.number("force"),
    )


@dataclass(frozen=True)
class AttemptIdentity:
    """Where an attempt belongs. key: unique, sortable id (see `train_key`, `eval_key`). variant: a variant name
    or "baseline". set_index/snapshot: None for the baseline; snapshot None for training. index: attempt index in
    the set (training) or evaluation state index. task/task_index: task set name and row of the initial state.
    burn_in: a training attempt of the burn-in (originals only)."""

    key: str
    phase: Phase
    variant: str
    set_index: int | None
    snapshot: int | None
    index: int
    task: str
    task_index: int
    burn_in: bool = False

    @staticmethod
    def from_fields(r: Fields) -> AttemptIdentity:
        return AttemptIdentity(
            key=r.get("key", str),
            phase=r.choice("phase", get_args(Phase)),  # type: ignore[arg-type]
            variant=r.get("variant", str),
            set_index=r.get("set", (int, type(None))),
            snapshot=r.get("snapshot", (int, type(None))),
            index=r.get("index", int),
            task=r.get("task", str),
            task_index=r.get("task_index", int),
            burn_in=r.get("burn_in", bool),
        )


# Policy fields newer than some records, with the value those records ran with.
POLICY_FIELDS_ADDED: dict[str, Any] = {
    "grids": 1, "stages": False, "cost_grids": 1, "shortlist": None, "growth": "all", "cell_weights": "uniform",
    "cost_weights": "uniform", "stage_reader": "fit",
}  # fmt: skip


def policy_fields_added(policy: dict[str, Any]) -> dict[str, Any]:
    """The fields a stored policy (JSON form) lacks, each with the value it ran with. Without the stage rule no
    reader ran, so such a policy reads as today's default reader (it equals today's policy of that variant)."""
    added = {name: value for name, value in POLICY_FIELDS_ADDED.items() if name not in policy}
    if "stage_reader" in added and not policy.get("stages", POLICY_FIELDS_ADDED["stages"]):
        added["stage_reader"] = Policy().stage_reader
    return added


def _policy(r: Fields) -> Policy:
    """The `Policy` stored in field 'policy': its fields, each of its type (string choices among their values)."""
    p = r.sub("policy")
    values: dict[str, Any] = policy_fields_added(p.obj)  # a record from before a field: what it ran with
    for f, hint in get_type_hints(Policy).items():
        if f in values:
            continue
        choices = get_args(hint)
        if choices and all(isinstance(c, str) for c in choices):
            values[f] = p.choice(f, choices)
        elif hint is bool:
            values[f] = p.get(f, bool)
        elif hint is int:
            values[f] = p.get(f, int)
        elif hint == int | None:
            values[f] = p.get(f, (int, type(None)))
        else:
            values[f] = p.number(f)
    extra = sorted(set(p.obj) - set(values))
    if extra:
        raise p.fail(f"unknown field(s) {', '.join(map(repr, extra))}")
    try:
        return Policy(**values)
    except InvalidInputError as exc:
        raise p.fail(str(exc)) from exc


@dataclass(frozen=True)
class AttemptRecord:
    """One attempt: where it belongs (`identity`, whose fields read through as `record.key`, `record.phase`, ...),
    seed: the SeedSequence entropy its generators derive from; library_size: entries at its start; max_steps: the
    step limit; policy: the `Policy` it ran (burn-in attempts: the greedy originals-only one); timing: wall-clock
    seconds (total, per step), never compared."""

    identity: AttemptIdentity
    seed: tuple[int, ...]
    library_size: int
    max_steps: int
    policy: Policy
    success: bool
    steps: tuple[StepRecord, ...]
    timing: dict[str, Any] = field(default_factory=dict, compare=False)
    payload: tuple[StepPayload, ...] | None = field(default=None, compare=False, repr=False)

    # The identity's fields, read through (stored once, in `identity`).
    @property
    def key(self) -> str:
        return self.identity.key

    @property
    def phase(self) -> Phase:
        return self.identity.phase

    @property
    def variant(self) -> str:
        return self.identity.variant

    @property
    def set_index(self) -> int | None:
        return self.identity.set_index

    @property
    def snapshot(self) -> int | None:
        return self.identity.snapshot

    @property
    def index(self) -> int:
        return self.identity.index

    @property
    def task(self) -> str:
        return self.identity.task

    @property
    def task_index(self) -> int:
        return self.identity.task_index

    @property
    def burn_in(self) -> bool:
        return self.identity.burn_in

    @property
    def outcome(self) -> Outcome:
        """knot, or why not: the last step's fault or invalid transfer (either ends an attempt), else no_knot."""
        if self.success:
            return "knot"
        last = self.steps[-1].status if self.steps else "ok"
        return "no_knot" if last == "ok" else last

    @property
    def fault(self) -> FaultKind | None:
        """The fault kind when the outcome is sim_fault."""
        return self.steps[-1].fault if self.outcome == "sim_fault" else None

    @property
    def misgrasps(self) -> int:
        return sum(s.misgrasps for s in self.steps)

    @property
    def slips(self) -> int:
        return sum(len(s.slips) for s in self.steps)

    def to_json(self) -> dict[str, Any]:
        identity = asdict(self.identity)
        identity["set"] = identity.pop("set_index")
        return {
            "version": RECORD_VERSION,
            **identity,
            "seed": list(self.seed),
            "library_size": self.library_size,
            "max_steps": self.max_steps,
            "policy": asdict(self.policy),
            "success": self.success,
            "outcome": self.outcome,
            "fault": self.fault,
            "misgrasps": self.misgrasps,
            "slips": self.slips,
            "steps": [s.to_json() for s in self.steps],
            "timing": self.timing,
        }

    def to_line(self) -> str:
        return json.dumps(self.to_json(), sort_keys=True, allow_nan=False, separators=(",", ":"))

    @staticmethod
    def from_json(d: Any, where: str) -> AttemptRecord:
        """The record of one parsed results.jsonl line; `where` names the file and line in every error."""
        r = Fields(d, where)
        version = r.get("version", int)
        if version != RECORD_VERSION:
            raise FileFormatError(
                f"{where}: record version {version}, this ttviz reads version {RECORD_VERSION} only"
                + (" (version 1 predates slipping grasps and outcomes by cause: re-run it)" if version == 1 else "")
            )
        seed = r.items("seed")
        if not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in seed):
            raise r.fail(f"field 'seed': expected a list of non-negative integers, got {seed!r}")
        record = AttemptRecord(
            identity=AttemptIdentity.from_fields(r),
            seed=tuple(seed),
            library_size=r.count("library_size"),
            max_steps=r.count("max_steps"),
            policy=_policy(r),
            success=r.get("success", bool),
            steps=tuple(StepRecord.from_json(s, f"{where}.steps[{i}]") for i, s in enumerate(r.items("steps"))),
            timing=r.get("timing", dict),
        )
        for key in ("outcome", "fault", "misgrasps", "slips"):
            if r.get(key, (str, int, type(None))) != getattr(record, key):
                raise r.fail(f"field {key!r}: {r.obj[key]!r} disagrees with the steps ({getattr(record, key)!r})")
        return record


def comparable(line_json: dict[str, Any]) -> dict[str, Any]:
    """A record's JSON without its wall-clock timings (what must agree between equivalent runs)."""
    return {k: v for k, v in line_json.items() if k != "timing"}


def check_record_key(record: AttemptRecord) -> None:
    """The key must match the record's identity fields (guards hand-edited or mixed-up results files)."""
    expected = (
        train_key(record.variant, record.set_index or 0, record.index)
        if record.phase == "train"
        else eval_key(record.variant, record.set_index, record.snapshot, record.index)
    )
    if record.key != expected:
        raise InvalidInputError(f"record key {record.key!r} does not match its fields (expected {expected!r})")
