"""Rerun recordings of attempts: consumes `AttemptRecord`s (with their in-memory payload), never computes.

One `.rrd` file per attempt, written atomically, all attempts of a work unit (a training set, the baseline, or
one snapshot's evaluation) sharing one recording id, so opening several files together (or `rerun rrd merge`)
shows them as one recording. Timelines: "attempt" (sequence: attempt index), "step" (sequence: step within the
attempt) and "sim_time" (duration: simulated seconds since the attempt started, across its steps).

Entities, under `a<index>/`: `step<k>/observed` (observed cloud), `step<k>/chosen_cloud` (the chosen entry's
cloud), `step<k>/warped/<gripper>` (warped tool path), `rope` (rope nodes over sim time), `grippers/<gripper>`
(tool poses over sim time), `events` (grasp/release/misgrasp/slip text log), `verdict` (knot verdict, per step and
final); and for the unit: `stats/success`, `stats/running_success_rate` (scalars on the attempt timeline).
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable
from pathlib import Path

import numpy as np
import rerun as rr

from ttviz.engine.records import AttemptRecord
from ttviz.trajectory import GRIPPERS

APP_ID = "ttviz"
_GRIPPER_COLOURS = {"left": (230, 80, 60), "right": (60, 170, 90)}


def new_recording(recording_id: str, *, app_id: str = APP_ID) -> rr.RecordingStream:
    """An explicit (never global) recording stream."""
    return rr.RecordingStream(app_id, recording_id=recording_id)


def log_attempt(
    rec: rr.RecordingStream,
    record: AttemptRecord,
    *,
    entry_cloud: Callable[[str], np.ndarray | None],
    running_success_rate: float,
) -> None:
    """Log one attempt. entry_cloud(entry id) -> (N, 3) cloud of a library entry, or None if unknown."""
    a = f"a{record.index:04d}"
    payload = record.payload or ()
    rec.set_time("attempt", sequence=record.index)
    rec.log("stats/success", rr.Scalars(float(record.success)))
    rec.log("stats/running_success_rate", rr.Scalars(running_success_rate))
    offset = 0.0
    for k, step in enumerate(record.steps):
        extra = payload[k] if k < len(payload) else None
        rec.set_time("step", sequence=k)
        rec.set_time("sim_time", duration=offset)
        if extra is not None:
            rec.log(f"{a}/step{k}/observed", rr.Points3D(extra.cloud, radii=0.004, colors=(40, 120, 230)))
        cloud = entry_cloud(step.chosen)
        if cloud is not None:
            rec.log(f"{a}/step{k}/chosen_cloud", rr.Points3D(cloud, radii=0.004, colors=(240, 160, 30)))
        for g in GRIPPERS:
            path = step.trajectory.gripper(g).positions
            rec.log(f"{a}/step{k}/warped/{g}", rr.LineStrips3D([path], radii=0.002, colors=_GRIPPER_COLOURS[g]))
        frames = extra.frames if extra is not None else None
        if frames is not None and len(frames.times):
            t0 = float(frames.times[0])
            for f in range(len(frames.times)):
                rec.set_time("sim_time", duration=offset + float(frames.times[f]) - t0)
                rec.log(f"{a}/rope", rr.LineStrips3D([frames.rope_nodes[f]], radii=0.008, colors=(40, 90, 220)))
                for g in GRIPPERS:
                    T = frames.T_world_tool[g][f]
                    rec.log(f"{a}/grippers/{g}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        texts = [
            (e.time, f"{e.gripper} {e.kind} at waypoint {e.waypoint} (vertex {e.vertex})", e.kind == "misgrasp")
            for e in step.grasps
        ] + [
            (e.time, f"{e.gripper} slip of {e.vertices} vertices moving to waypoint {e.waypoint} at {e.force:.1f} N "
             + (f"(now vertex {e.vertex})" if e.vertex is not None else "(slid off the end)"), True)
            for e in step.slips
        ]  # fmt: skip
        for t, text, warn in sorted(texts, key=lambda x: x[0]):
            base = float(frames.times[0]) if frames is not None and len(frames.times) else t
            rec.set_time("sim_time", duration=offset + max(t - base, 0.0))
            rec.log(f"{a}/events", rr.TextLog(f"step {k}: {text}", level="WARN" if warn else "INFO"))
        offset += step.sim_time
        rec.set_time("sim_time", duration=offset)
        verdict = "knot" if step.knot else (f"{step.status}: {step.detail}" if step.status != "ok" else "no knot")
        rec.log(f"{a}/verdict", rr.TextLog(f"step {k} ({step.chosen}): {verdict}", level="INFO"))
    final = (
        f"{record.key}: {'SUCCESS' if record.success else 'failure'} ({record.outcome}) after {len(record.steps)} "
        f"step(s), {record.misgrasps} misgrasp(s), {record.slips} slip(s)"
    )
    rec.log(f"{a}/verdict", rr.TextLog(final, level="INFO" if record.success else "WARN"))


class AttemptRecorder:
    """Writes attempts' `.rrd` files, one recording stream per recording id, reused for every file of that id.

    rerun-sdk 0.41 never releases a dropped stream's batcher and sink threads and their buffers (≈ 1.3 MB per
    stream, measured), so a stream per attempt made a long run's driver grow without bound; a stream per work
    unit bounds it by the number of units. Each `save` starts a new, self-contained file.
    """

    def __init__(self) -> None:
        self._streams: dict[str, rr.RecordingStream] = {}

    def write(
        self,
        path: str | os.PathLike[str],
        recording_id: str,
        record: AttemptRecord,
        *,
        entry_cloud: Callable[[str], np.ndarray | None],
        running_success_rate: float,
    ) -> None:
        """Write one attempt's recording to `path` atomically (temporary file, then rename)."""
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.parent / f".{target.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}.rrd"
        rec = self._streams.get(recording_id)
        if rec is None:
            rec = self._streams[recording_id] = new_recording(recording_id)
        try:
            rec.save(tmp)
            rec.reset_time()  # a reused stream still holds the previous attempt's times
            log_attempt(rec, record, entry_cloud=entry_cloud, running_success_rate=running_success_rate)
            rec.flush()
            rec.disconnect()
            os.replace(tmp, target)
        finally:
            if tmp.exists():
                tmp.unlink()


def write_attempt_rrd(
    path: str | os.PathLike[str],
    recording_id: str,
    record: AttemptRecord,
    *,
    entry_cloud: Callable[[str], np.ndarray | None],
    running_success_rate: float,
) -> None:
    """Write one attempt's recording to `path` atomically (a one-off; keep an `AttemptRecorder` for many)."""
    AttemptRecorder().write(
        path, recording_id, record, entry_cloud=entry_cloud, running_success_rate=running_success_rate
    )
