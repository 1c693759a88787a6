"""Attempt records: what one attempt did, step by step, and their JSON-lines form.

A record's JSON holds everything needed to identify and replay the attempt (key, task set and index, seed
entropy, policy, library size) and what happened (per step: chosen entry, top-k costs, registration summary,
the warped trajectory stored compactly as float32 position + quaternion + opening, grasp and slip events, status
with the fault kind, knot verdict), and the attempt's outcome by cause (`Outcome`) with its misgrasp and slip
counts. Wall-clock timings live under the one top-level "timing" field so that comparisons between runs drop
exactly that field. Large arrays needed only in memory (observed clouds, node states, exact correspondences,
recorded frames) travel in `payload`, which is never serialised.

Record version 2 (grasps that slip): version 1 files (from before slipping grasps changed the physics, with faults
and invalid transfers both under "sim_error") are rejected with a message naming both versions.
"""

from __future__ import annotations

import base64
import json
import math
import zlib
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
from scipy.spatial.transform import Rotation

from ttviz.errors import FileFormatError, InvalidInputError
from ttviz.sim.types import FAULT_KINDS, FaultKind, GraspEvent, SlipEvent
from ttviz.trajectory import GRIPPERS, GripperTrajectory, Trajectory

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
    if set_index is None or snapshot is None:
        return f"eval/baseline/e{index:04d}"
    return f"eval/{variant}/set{set_index:02d}/after{snapshot:04d}/e{index:04d}"


def _pack(arr: np.ndarray) -> str:
    return base64.b64encode(zlib.compress(np.ascontiguousarray(arr, dtype="<f4").tobytes(), 6)).decode("ascii")


def _unpack(text: str, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        raw = zlib.decompress(base64.b64decode(text.encode("ascii"), validate=True))
        arr = np.frombuffer(raw, dtype="<f4").astype(np.float64)
        return arr.reshape(shape)
    except (ValueError, zlib.error) as exc:
        raise FileFormatError(f"{where}: corrupt packed array ({exc})") from exc


def encode_trajectory(traj: Trajectory) -> dict[str, Any]:
    """Compact float32 form: per gripper (T, 8) = position (3), quaternion xyzw (4), opening (1)."""
    out: dict[str, Any] = {"n": len(traj)}
    for name in GRIPPERS:
        g = traj.gripper(name)
        quat = Rotation.from_matrix(g.T_world_tool[:, :3, :3]).as_quat()
        out[name] = _pack(np.concatenate([g.positions, quat, g.opening[:, None]], axis=1))
    out["speed"] = None if traj.speed is None else _pack(traj.speed)
    return out


def decode_trajectory(data: Any, where: str) -> Trajectory:
    """Inverse of `encode_trajectory` (float32 precision; rotations are exact rotations of the stored quaternions)."""
    if not isinstance(data, dict) or not isinstance(data.get("n"), int) or data["n"] < 1:
        raise FileFormatError(f"{where}: expected an encoded trajectory object with a positive 'n'")
    n = data["n"]
    parts = {}
    for name in GRIPPERS:
        if not isinstance(data.get(name), str):
            raise FileFormatError(f"{where}: field {name!r}: expected a packed string")
        arr = _unpack(data[name], (n, 8), f"{where}.{name}")
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, :3, :3] = Rotation.from_quat(arr[:, 3:7]).as_matrix()
        T[:, :3, 3] = arr[:, :3]
        parts[name] = GripperTrajectory(T, np.clip(arr[:, 7], 0.0, 1.0))
    speed = None if data.get("speed") is None else _unpack(data["speed"], (n,), f"{where}.speed")
    return Trajectory(parts["left"], parts["right"], speed)


@dataclass(frozen=True)
class StepPayload:
    """In-memory companions of a step (never serialised). cloud (M, 3) observed; nodes (V, 3) true rope at the
    step start; corr_to_root (N_root, M) row-normalised or None; frames: the recorded execution or None."""

    cloud: np.ndarray
    nodes: np.ndarray
    corr_to_root: np.ndarray | None
    frames: Any = None


@dataclass(frozen=True)
class StepRecord:
    """One step. chosen: entry whose trajectory was transferred; witness: entry whose cost won (eq2: a state of
    chosen's root). top: the top-k (entry id, cost) of the scoring. registration: cost and bending energies of
    the execution registration (f: source -> test, g: test -> source). status: "ok", "sim_fault" (fault: its
    kind) or "invalid_transfer"; detail: the fault's or the rejected waypoint's message. grasps, slips: the
    execution's events. knot: verdict after settling. sim_time: simulated seconds of execution + settling."""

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

    @property
    def misgrasps(self) -> int:
        return sum(e.kind == "misgrasp" for e in self.grasps)

    @property
    def misgrasp(self) -> bool:
        return self.misgrasps > 0

    def to_json(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "chosen": self.chosen,
            "witness": self.witness,
            "probability": self.probability,
            "n_candidates": self.n_candidates,
            "top": [[i, c if math.isfinite(c) else None] for i, c in self.top],
            "transfer": self.transfer,
            "registration": {"cost": self.reg_cost, "bending_f": self.bending_f, "bending_g": self.bending_g},
            "trajectory": encode_trajectory(self.trajectory),
            "status": self.status,
            "fault": self.fault,
            "detail": self.detail,
            "grasps": [asdict(e) for e in self.grasps],
            "slips": [{k: v for k, v in asdict(e).items() if k != "kind"} for e in self.slips],
            "knot": self.knot,
            "sim_time": self.sim_time,
            "n_cloud": self.n_cloud,
        }

    @staticmethod
    def from_json(d: Any, where: str) -> StepRecord:
        r = _Fields(d, where)
        reg = _Fields(r.get("registration", dict), f"{where}.registration")
        try:
            return StepRecord._from_fields(r, reg, where)
        except InvalidInputError as exc:
            raise FileFormatError(f"{where}: {exc}") from exc

    @staticmethod
    def _from_fields(r: _Fields, reg: _Fields, where: str) -> StepRecord:
        return StepRecord(
            step=r.get("step", int),
            chosen=r.get("chosen", str),
            witness=r.get("witness", str),
            probability=float(r.get("probability", (int, float))),
            n_candidates=r.get("n_candidates", int),
            top=tuple((str(i), math.inf if c is None else float(c)) for i, c in r.get("top", list)),
            transfer=r.get("transfer", str),
            reg_cost=float(reg.get("cost", (int, float))),
            bending_f=float(reg.get("bending_f", (int, float))),
            bending_g=float(reg.get("bending_g", (int, float))),
            trajectory=decode_trajectory(r.get("trajectory", dict), f"{where}.trajectory"),
            status=_choice(r, "status", STEP_STATUSES),
            fault=None if r.get("fault", (str, type(None))) is None else _choice(r, "fault", FAULT_KINDS),
            detail=r.get("detail", (str, type(None))),
            grasps=tuple(_grasp(g, f"{where}.grasps[{i}]") for i, g in enumerate(r.get("grasps", list))),
            slips=tuple(_slip(g, f"{where}.slips[{i}]") for i, g in enumerate(r.get("slips", list))),
            knot=r.get("knot", bool),
            sim_time=float(r.get("sim_time", (int, float))),
            n_cloud=r.get("n_cloud", int),
        )


def _choice(r: _Fields, key: str, allowed: tuple[str, ...]) -> Any:
    value = r.get(key, str)
    if value not in allowed:
        raise FileFormatError(f"{r.where}: field {key!r}: expected one of {allowed}, got {value!r}")
    return value


def _gripper(r: _Fields) -> Any:
    return _choice(r, "gripper", GRIPPERS)


def _grasp(d: Any, where: str) -> GraspEvent:
    r = _Fields(d, where)
    return GraspEvent(
        gripper=_gripper(r),
        waypoint=r.get("waypoint", int),
        time=float(r.get("time", (int, float))),
        kind=_choice(r, "kind", ("grasp", "release", "misgrasp")),
        vertex=r.get("vertex", (int, type(None))),
    )


def _slip(d: Any, where: str) -> SlipEvent:
    r = _Fields(d, where)
    return SlipEvent(
        gripper=_gripper(r),
        waypoint=r.get("waypoint", int),
        time=float(r.get("time", (int, float))),
        vertices=r.get("vertices", int),
        vertex=r.get("vertex", (int, type(None))),
        force=float(r.get("force", (int, float))),
    )


@dataclass(frozen=True)
class AttemptRecord:
    """One attempt. key: unique, sortable id (see `train_key`, `eval_key`). variant: a variant name or
    "baseline". set_index/snapshot: None for the baseline; snapshot None for training. index: attempt index in
    the set (training) or evaluation state index. task/task_index: task set name and row of the initial state.
    seed: SeedSequence entropy the attempt's generators derive from. library_size: entries at the attempt's
    start. max_steps: the step limit. policy: the `Policy` fields used. timing: wall-clock seconds (total, per
    step); not compared."""

    key: str
    phase: Phase
    variant: str
    set_index: int | None
    snapshot: int | None
    index: int
    task: str
    task_index: int
    seed: tuple[int, ...]
    burn_in: bool
    library_size: int
    max_steps: int
    policy: dict[str, Any]
    success: bool
    steps: tuple[StepRecord, ...]
    timing: dict[str, Any] = field(default_factory=dict, compare=False)
    payload: tuple[StepPayload, ...] | None = field(default=None, compare=False, repr=False)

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
        return {
            "version": RECORD_VERSION,
            "key": self.key,
            "phase": self.phase,
            "variant": self.variant,
            "set": self.set_index,
            "snapshot": self.snapshot,
            "index": self.index,
            "task": self.task,
            "task_index": self.task_index,
            "seed": list(self.seed),
            "burn_in": self.burn_in,
            "library_size": self.library_size,
            "max_steps": self.max_steps,
            "policy": self.policy,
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
        r = _Fields(d, where)
        version = r.get("version", int)
        if version != RECORD_VERSION:
            raise FileFormatError(
                f"{where}: record version {version}, this ttviz reads version {RECORD_VERSION} only"
                + (" (version 1 predates slipping grasps and outcomes by cause: re-run it)" if version == 1 else "")
            )
        phase = r.get("phase", str)
        if phase not in ("train", "eval"):
            raise FileFormatError(f"{where}: field 'phase': expected 'train' or 'eval', got {phase!r}")
        record = AttemptRecord(
            key=r.get("key", str),
            phase=phase,
            variant=r.get("variant", str),
            set_index=r.get("set", (int, type(None))),
            snapshot=r.get("snapshot", (int, type(None))),
            index=r.get("index", int),
            task=r.get("task", str),
            task_index=r.get("task_index", int),
            seed=tuple(int(s) for s in r.get("seed", list)),
            burn_in=r.get("burn_in", bool),
            library_size=r.get("library_size", int),
            max_steps=r.get("max_steps", int),
            policy=r.get("policy", dict),
            success=r.get("success", bool),
            steps=tuple(StepRecord.from_json(s, f"{where}.steps[{i}]") for i, s in enumerate(r.get("steps", list))),
            timing=r.get("timing", dict),
        )
        for key in ("outcome", "fault", "misgrasps", "slips"):
            if r.get(key, (str, int, type(None))) != getattr(record, key):
                raise FileFormatError(
                    f"{where}: field {key!r}: {r.d[key]!r} disagrees with the steps ({getattr(record, key)!r})"
                )
        return record


class _Fields:
    """Typed field access raising FileFormatError that names the location and the field."""

    def __init__(self, d: Any, where: str) -> None:
        if not isinstance(d, dict):
            raise FileFormatError(f"{where}: expected a JSON object, got {type(d).__name__}")
        self.d, self.where = d, where

    def get(self, key: str, kind: type | tuple[type, ...]) -> Any:
        if key not in self.d:
            raise FileFormatError(f"{self.where}: missing field {key!r}")
        v = self.d[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if (isinstance(v, bool) and bool not in kinds) or not isinstance(v, kinds):
            raise FileFormatError(f"{self.where}: field {key!r}: expected {kind}, got {type(v).__name__}")
        return v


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
