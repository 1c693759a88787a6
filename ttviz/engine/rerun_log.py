"""Rerun recordings of attempts: consumes `AttemptRecord`s (with their in-memory payload), never computes.

Two kinds of file, both opening in a laid-out viewer (`blueprint`: the table from above, the events log, the
per-step scalars, the time panel on simulated time):
- one `.rrd` per attempt, written atomically (`rrd/<unit>/<attempt>.rrd`);
- one `.rrd` per work unit (a training set, the baseline, or one snapshot's evaluation: `rrd/<unit>.rrd`) in
  which the unit's attempts follow each other on the "set_time" timeline, so a whole set is scrubbed through in
  one file. It grows as attempts finish (flushed after each); a resumed run starts it afresh with the attempts
  recorded from then on (the per-attempt files keep every attempt). It gets its footer (the index for random
  access) only when the unit is finished (`add_footer`): rerun-sdk 0.41's file sink keeps a footer's index in
  memory until the file is closed, ≈ 0.1 MB per attempt recorded, and does not give it back even then (measured),
  so a long run's driver would grow by that much per attempt. Until then viewers read the file whole.

Every file of a unit shares one recording id. Timelines: "attempt" (sequence), "step" (sequence within the
attempt), "sim_time" (simulated seconds since the attempt started), "set_time" (simulated seconds since the
unit's first attempt in this file). Entities: `world/table`; `world/observed`, `world/chosen_cloud`,
`world/warped/<gripper>` (per step); `world/rope`, `world/grippers/<gripper>` (recorded frames, sent as
columns); `events` (grasp/release/misgrasp/slip and verdicts, one text log); `steps/<scalar>` (registration
cost, knot, misgrasps, slips per step); `stats/success`, `stats/running_success_rate` (per attempt). World entities are
shared by the attempts, so scrubbing a unit shows one attempt at a time.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import uuid
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

# The unit recordings' file sinks warn once each that they write no footer (see above): that is by design here.
os.environ.setdefault("RUST_LOG", "warn,re_log_encoding::rrd::file_sink=error")
import rerun as rr
import rerun.blueprint as rrb

from ttviz.engine.records import AttemptRecord, StepRecord
from ttviz.palette import DEMO_RGB, GRIPPER_RGB, ROPE_RGB, TABLE_RGB, TABLE_SIZE, TEST_RGB
from ttviz.trajectory import GRIPPERS

APP_ID = "ttviz"


def new_recording(recording_id: str, *, app_id: str = APP_ID) -> rr.RecordingStream:
    """An explicit (never global) recording stream."""
    return rr.RecordingStream(app_id, recording_id=recording_id)


# Straight down (a hair off vertical, so that +y is up on screen) on the part of the table the ropes lie on
# (the task distribution's states fit within about ±0.45 m of the centre): at Rerun's 55° field of view, 1.05 m up
# frames ±0.55 m, so the rope fills the view rather than a corner of the whole 1.6 m table.
TOP_EYE = ((0.0, -0.002, 1.05), (0.0, 0.0, 0.0))


def blueprint(*, timeline: str) -> rrb.Blueprint:
    """The layout: the 3-D view from straight above the table, beside the events log over the per-step and
    per-attempt plots; the time panel on `timeline`."""
    position, target = TOP_EYE
    top = rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=position, look_target=target, eye_up=(0.0, 0.0, 1.0))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/world", name="table (from above)", eye_controls=top),
            rrb.Vertical(
                rrb.TextLogView(origin="/events", name="events"),
                rrb.TimeSeriesView(origin="/steps", name="per step"),
                rrb.TimeSeriesView(origin="/stats", name="per attempt"),
                row_shares=[2, 1, 1],
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=timeline, expanded=True),
        collapse_panels=True,
    )


# rerun-sdk 0.41's public ways to give a file its layout (`RecordingStream.save(default_blueprint=...)`,
# `RecordingStream.send_blueprint`) each build a new blueprint stream whose 2 threads are never released (measured:
# 40 more after 20 saves), and a run saves a file per attempt. On 0.41 `_Blueprints` keeps one stream per layout,
# made and written with the calls the SDK's own `create_in_memory_blueprint` makes (private API, nowhere else);
# any other version takes the public call.
_REUSE_BLUEPRINT_STREAMS = rr.__version__.startswith("0.41.")


class _Blueprints:
    """Saves recordings with a layout as their default blueprint, from one blueprint stream per timeline (see
    `_REUSE_BLUEPRINT_STREAMS`)."""

    def __init__(self) -> None:
        self._streams: dict[str, rr.RecordingStream] = {}

    def save(self, rec: rr.RecordingStream, path: Path, *, timeline: str, footer: bool = True) -> None:
        """Start writing `rec` to `path` with the layout for `timeline` as its default blueprint; footer: end the
        file with the index for random access when it is closed."""
        layout = blueprint(timeline=timeline)
        if not _REUSE_BLUEPRINT_STREAMS:
            rec.save(path, default_blueprint=layout, write_footer=footer)
            return
        stream = self._streams.get(timeline)
        if stream is None:
            native = rr.bindings.new_blueprint(
                application_id=APP_ID, make_default=False, make_thread_default=False, default_enabled=True
            )
            stream = self._streams[timeline] = rr.RecordingStream._from_native(native)
        memory = stream.memory_recording()
        stream.set_time("blueprint", sequence=0)
        layout._log_to_stream(stream)
        rr.bindings.save(
            path=str(path), default_blueprint=memory.storage, recording=rec.to_native(), write_footer=footer
        )


def add_footer(path: Path) -> None:
    """Rewrite the recording at `path` with its footer (`rerun rrd merge`, in its own process: the memory the
    footer's index takes is given back when that process ends). Without the `rerun` command the file stays as it
    is, readable whole."""
    command = shutil.which("rerun", path=os.path.dirname(sys.executable)) or shutil.which("rerun")
    if command is None:
        return
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}.rrd")
    try:
        proc = subprocess.run([command, "rrd", "merge", str(path), "-o", str(tmp)], capture_output=True, text=True)
        if proc.returncode != 0:
            warnings.warn(f"{path}: left without its footer ({proc.stderr.strip().splitlines()[-1:]})", stacklevel=2)
            return
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def unit_recording_path(attempt_path: str | os.PathLike[str]) -> Path:
    """Where the unit recording of an attempt's `.rrd` is: `rrd/<unit>/<attempt>.rrd` -> `rrd/<unit>.rrd`."""
    return Path(attempt_path).parent.with_suffix(".rrd")


def _log_table(rec: rr.RecordingStream) -> None:
    hx, hy = TABLE_SIZE[0] / 2, TABLE_SIZE[1] / 2
    xs, ys = np.arange(-hx, hx + 1e-9, 0.1), np.arange(-hy, hy + 1e-9, 0.1)
    lines = [[(x, -hy, 0.0), (x, hy, 0.0)] for x in xs] + [[(-hx, y, 0.0), (hx, y, 0.0)] for y in ys]
    rec.log("world/table", rr.LineStrips3D(lines, radii=0.001, colors=TABLE_RGB), static=True)
    rec.log("world/rope", rr.LineStrips3D.from_fields(radii=0.008, colors=ROPE_RGB), static=True)


def log_attempt(
    rec: rr.RecordingStream,
    record: AttemptRecord,
    *,
    entry_cloud: Callable[[str], np.ndarray | None],
    running_success_rate: float,
    set_offset: float = 0.0,
) -> float:
    """Log one attempt, starting at `set_offset` s on the "set_time" timeline; returns its simulated duration.

    entry_cloud(entry id) -> (N, 3) cloud of a library entry, or None if unknown.
    """
    payload = record.payload or ()
    name = record.key.rsplit("/", 1)[-1]

    def at(t: float) -> None:
        rec.set_time("sim_time", duration=t)
        rec.set_time("set_time", duration=set_offset + t)

    def stats() -> None:
        rec.log("stats/success", rr.Scalars(float(record.success)))
        rec.log("stats/running_success_rate", rr.Scalars(running_success_rate))

    rec.set_time("attempt", sequence=record.index)
    at(0.0)
    stats()
    rec.log("events", rr.TextLog(f"{name}: attempt {record.index} starts ({record.key})", level="INFO"))
    offset = 0.0
    for k, step in enumerate(record.steps):
        extra = payload[k] if k < len(payload) else None
        rec.set_time("step", sequence=k)
        at(offset)
        step_scalars(rec, step)
        if extra is not None:
            rec.log("world/observed", rr.Points3D(extra.cloud, radii=0.004, colors=TEST_RGB))
        cloud = entry_cloud(step.chosen)
        rec.log("world/chosen_cloud", rr.Points3D(cloud if cloud is not None else np.zeros((0, 3)), radii=0.004,
                                                  colors=DEMO_RGB))  # fmt: skip
        for g in GRIPPERS:
            path = step.trajectory.gripper(g).positions
            rec.log(f"world/warped/{g}", rr.LineStrips3D([path], radii=0.002, colors=GRIPPER_RGB[g]))
        top = ", ".join(f"{i} {c:.3g}" for i, c in step.top[:3])
        rec.log("events", rr.TextLog(f"{name} step {k}: chose {step.chosen} (top: {top})", level="INFO"))
        frames = extra.frames if extra is not None else None
        t0 = float(frames.times[0]) if frames is not None and len(frames.times) else None
        if frames is not None and t0 is not None:
            t = offset + np.asarray(frames.times, dtype=np.float64) - t0
            index = [rr.TimeColumn("sim_time", duration=t), rr.TimeColumn("set_time", duration=set_offset + t)]
            nodes = np.asarray(frames.rope_nodes, dtype=np.float32)
            rec.send_columns(
                "world/rope",
                indexes=index,
                columns=rr.LineStrips3D.columns(strips=list(nodes)).partition(np.ones(len(nodes), dtype=np.int32)),
            )
            for g in GRIPPERS:
                T = np.asarray(frames.T_world_tool[g])
                rec.send_columns(
                    f"world/grippers/{g}",
                    indexes=index,
                    columns=rr.Transform3D.columns(translation=T[:, :3, 3], mat3x3=T[:, :3, :3]),
                )
        texts = [
            (e.time, f"{e.gripper} {e.kind} at waypoint {e.waypoint} (vertex {e.vertex})", e.kind == "misgrasp")
            for e in step.grasps
        ] + [
            (e.time, f"{e.gripper} slip of {e.vertices} vertices moving to waypoint {e.waypoint} at {e.force:.1f} N "
             + (f"(now vertex {e.vertex})" if e.vertex is not None else "(slid off the end)"), True)
            for e in step.slips
        ]  # fmt: skip
        for t, text, warn in sorted(texts, key=lambda x: x[0]):
            at(offset + max(t - (t0 if t0 is not None else t), 0.0))
            rec.log("events", rr.TextLog(f"{name} step {k}: {text}", level="WARN" if warn else "INFO"))
        offset += step.sim_time
        at(offset)
        step_scalars(rec, step)
        verdict = "knot" if step.knot else (f"{step.status}: {step.detail}" if step.status != "ok" else "no knot")
        rec.log("events", rr.TextLog(f"{name} step {k} ({step.chosen}): {verdict}", level="INFO"))
    final = (
        f"{record.key}: {'SUCCESS' if record.success else 'failure'} ({record.outcome}) after {len(record.steps)} "
        f"step(s), {record.misgrasps} misgrasp(s), {record.slips} slip(s)"
    )
    rec.log("events", rr.TextLog(final, level="INFO" if record.success else "WARN"))
    stats()  # at the end too: each value spans its step or attempt, so one attempt's plots are lines, not a dot
    return offset


def step_scalars(rec: rr.RecordingStream, step: StepRecord) -> None:
    """The step's plotted values (logged at its start and at its end)."""
    rec.log("steps/registration_cost", rr.Scalars(step.reg_cost))
    rec.log("steps/knot", rr.Scalars(float(step.knot)))
    rec.log("steps/misgrasps", rr.Scalars(float(step.misgrasps)))
    rec.log("steps/slips", rr.Scalars(float(len(step.slips))))


class AttemptRecorder:
    """Writes attempts' `.rrd` files and their units' recordings.

    One stream per recording id for the attempt files, reused for every attempt of the unit (rerun-sdk 0.41
    never releases a dropped stream's batcher and sink threads and their buffers, ≈ 1.3 MB per stream,
    measured), and one stream per unit writing the unit recording: the memory is bounded by the number of units.
    """

    def __init__(self, *, units: bool = True) -> None:
        self.units = units
        self._streams: dict[str, rr.RecordingStream] = {}
        self._units: dict[Path, tuple[rr.RecordingStream, list[float]]] = {}
        self._blueprints = _Blueprints()

    def write(
        self,
        path: str | os.PathLike[str],
        recording_id: str,
        record: AttemptRecord,
        *,
        entry_cloud: Callable[[str], np.ndarray | None],
        running_success_rate: float,
    ) -> None:
        """Write one attempt's recording to `path` atomically (temporary file, then rename), and append it to its
        unit's recording (`unit_recording_path(path)`)."""
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.parent / f".{target.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}.rrd"
        rec = self._streams.get(recording_id)
        if rec is None:
            rec = self._streams[recording_id] = new_recording(recording_id)
        try:
            self._blueprints.save(rec, tmp, timeline="sim_time")
            rec.reset_time()  # a reused stream still holds the previous attempt's times
            _log_table(rec)
            log_attempt(rec, record, entry_cloud=entry_cloud, running_success_rate=running_success_rate)
            rec.flush()
            rec.disconnect()
            os.replace(tmp, target)
        finally:
            if tmp.exists():
                tmp.unlink()
        if self.units:
            self._append_to_unit(unit_recording_path(target), recording_id, record, entry_cloud, running_success_rate)

    def _append_to_unit(
        self,
        unit_path: Path,
        recording_id: str,
        record: AttemptRecord,
        entry_cloud: Callable[[str], np.ndarray | None],
        running_success_rate: float,
    ) -> None:
        unit = self._units.get(unit_path)
        if unit is None:
            unit_rec = new_recording(recording_id)
            self._blueprints.save(unit_rec, unit_path, timeline="set_time", footer=False)
            _log_table(unit_rec)
            unit = self._units[unit_path] = (unit_rec, [0.0])
        unit_rec, unit_time = unit
        unit_rec.reset_time()
        unit_time[0] += log_attempt(
            unit_rec,
            record,
            entry_cloud=entry_cloud,
            running_success_rate=running_success_rate,
            set_offset=unit_time[0],
        )
        unit_time[0] += 1.0  # a gap between attempts
        unit_rec.flush()

    def finish_unit(self, unit_path: Path) -> None:
        """Close a unit's recording (no more attempts will come) and give the file its footer."""
        unit = self._units.pop(unit_path, None)
        if unit is None:
            return
        unit[0].flush()
        unit[0].disconnect()
        add_footer(unit_path)

    def close(self) -> None:
        """Finish every open unit recording; the recorder is unusable afterwards."""
        for unit_path in list(self._units):
            self.finish_unit(unit_path)


def write_attempt_rrd(
    path: str | os.PathLike[str],
    recording_id: str,
    record: AttemptRecord,
    *,
    entry_cloud: Callable[[str], np.ndarray | None],
    running_success_rate: float,
) -> None:
    """Write one attempt's recording to `path` atomically (a one-off; keep an `AttemptRecorder` for many)."""
    recorder = AttemptRecorder(units=False)
    recorder.write(path, recording_id, record, entry_cloud=entry_cloud, running_success_rate=running_success_rate)
    recorder.close()
