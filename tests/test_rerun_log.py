"""Rerun recordings of attempt records: written atomically, verified by the rerun CLI, entities read back."""

from __future__ import annotations

import itertools
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ttviz.engine.presets import Policy
from ttviz.engine.records import AttemptIdentity, AttemptRecord, StepPayload, StepRecord, train_key
from ttviz.engine.rerun_log import write_attempt_rrd
from ttviz.geometry import make_pose
from ttviz.sim.types import Frames, GraspEvent, SlipEvent
from ttviz.trajectory import GripperTrajectory, Trajectory

RERUN = Path(sys.executable).with_name("rerun")


def _record(index: int, *, success: bool) -> AttemptRecord:
    rng = np.random.default_rng(index)
    n, f = 5, 7
    T = np.stack([make_pose(np.eye(3), [0.1 * i, 0, 0.1]) for i in range(n)])
    traj = Trajectory(GripperTrajectory(T, np.ones(n)), GripperTrajectory(T, np.zeros(n)))
    frames = Frames(
        times=10.0 + np.arange(f) * 0.2,
        rope_nodes=rng.normal(size=(f, 51, 3)),
        T_world_tool={g: np.repeat(T[:1], f, axis=0) for g in ("left", "right")},
        opening={g: np.ones(f) for g in ("left", "right")},
    )
    step = StepRecord(
        step=0, chosen="demo0/s0", witness="demo0/s0", probability=1.0, n_candidates=3, top=(("demo0/s0", 0.1),),
        transfer="iterated", reg_cost=0.1, bending_f=0.01, bending_g=0.02, trajectory=traj, status="ok", fault=None,
        detail=None, grasps=(GraspEvent("left", 2, 10.4, "misgrasp", None), GraspEvent("right", 3, 10.6, "grasp", 12)),
        slips=(SlipEvent("right", 4, 10.9, 2, 14, 4.6),), knot=success, sim_time=2.0, n_cloud=30,
    )  # fmt: skip
    return AttemptRecord(
        identity=AttemptIdentity(train_key("iterated", 0, index), "train", "iterated", 0, None, index, "train_00",
                                 index, burn_in=True),
        seed=(0, 0, 0, index), library_size=3, max_steps=5, policy=Policy(), success=success, steps=(step,),
        payload=(StepPayload(rng.normal(size=(30, 3)), rng.normal(size=(51, 3)), None, frames),),
    )  # fmt: skip


def _verify(*paths: Path) -> None:
    proc = subprocess.run([str(RERUN), "rrd", "verify", *map(str, paths)], capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr


def test_attempt_recordings_verify_and_hold_the_expected_entities(tmp_path):
    from rerun.chunk import RrdReader

    paths = []
    for i, success in enumerate((True, False)):
        path = tmp_path / f"a{i}.rrd"
        write_attempt_rrd(path, "run/train/iterated/set00", _record(i, success=success),
                          entry_cloud=lambda eid: np.zeros((4, 3)), running_success_rate=0.5)  # fmt: skip
        paths.append(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a0.rrd", "a1.rrd"]  # no temporary files left
    if not RERUN.exists():
        pytest.skip("rerun CLI not installed beside the interpreter")
    _verify(*paths)
    reader = RrdReader(str(paths[0]))
    (entry,) = reader.recordings()
    assert entry.recording_id == "run/train/iterated/set00" and entry.application_id == "ttviz"
    chunks = reader.stream().to_chunks()
    entities = {c.entity_path for c in chunks}
    expected = {"/world/table", "/world/observed", "/world/chosen_cloud", "/world/warped/left",
                "/world/warped/right", "/world/rope", "/world/grippers/left", "/world/grippers/right", "/events",
                "/steps/registration_cost", "/steps/knot", "/stats/success", "/stats/running_success_rate"}  # fmt: skip
    assert expected <= entities, expected - entities
    timelines = set().union(*(set(c.timeline_names) for c in chunks if not c.is_static))
    assert {"attempt", "step", "sim_time", "set_time"} <= timelines
    # The recorded frames arrive as columns: one chunk holds all 7 rope frames, on the simulated-time timeline.
    (rope,) = [c for c in chunks if c.entity_path == "/world/rope" and not c.is_static]
    assert rope.num_rows == 7
    # The layout travels with the file: a blueprint store beside the recording.
    proc = subprocess.run([str(RERUN), "rrd", "print", str(paths[0])], capture_output=True, text=True, timeout=120)
    assert "Blueprint" in proc.stdout


def test_a_unit_recording_holds_its_attempts_one_after_another(tmp_path):
    from rerun.chunk import RrdReader

    from ttviz.engine.rerun_log import AttemptRecorder, unit_recording_path

    if not RERUN.exists():
        pytest.skip("rerun CLI not installed beside the interpreter")
    recorder = AttemptRecorder()
    paths = [tmp_path / "rrd" / "train" / "iterated" / "set00" / f"a{i:04d}.rrd" for i in range(3)]
    for i, path in enumerate(paths):
        recorder.write(path, "unit", _record(i, success=i == 2), entry_cloud=lambda eid: None,
                       running_success_rate=0.0)  # fmt: skip
    unit = unit_recording_path(paths[0])
    assert unit == tmp_path / "rrd" / "train" / "iterated" / "set00.rrd" and unit.exists()
    # Readable while the run goes on (flushed after every attempt, read whole: no footer yet, see `add_footer`),
    # and complete, with its footer and its layout, once the unit is finished.
    with pytest.warns(Warning, match="no footer"):
        assert {c.entity_path for c in RrdReader(str(unit)).stream().to_chunks()} >= {"/world/rope"}
    recorder.finish_unit(unit)
    assert recorder._units == {}
    _verify(unit, *paths)
    assert [b.kind for b in RrdReader(str(unit)).blueprints()] == ["blueprint"]
    chunks = RrdReader(str(unit)).stream().to_chunks()
    ropes = [c.to_record_batch() for c in chunks if c.entity_path == "/world/rope" and not c.is_static]
    # set_time in nanoseconds; attempts' frames in arrival order, each 2 s step after the one before.
    starts = sorted(int(b.column("set_time")[0].value) / 1e9 for b in ropes)
    assert len(starts) == 3 and all(b - a >= 2.0 for a, b in itertools.pairwise(starts)), starts


def test_recordings_of_one_unit_merge(tmp_path):
    if shutil.which(str(RERUN)) is None:
        pytest.skip("rerun CLI not installed beside the interpreter")
    for i in range(2):
        write_attempt_rrd(tmp_path / f"a{i}.rrd", "unit", _record(i, success=False),
                          entry_cloud=lambda eid: None, running_success_rate=0.0)  # fmt: skip
    merged = tmp_path / "merged.rrd"
    proc = subprocess.run([str(RERUN), "rrd", "merge", str(tmp_path / "a0.rrd"), str(tmp_path / "a1.rrd"), "-o",
                           str(merged)], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    from rerun.chunk import RrdReader

    reader = RrdReader(str(merged))
    assert [r.recording_id for r in reader.recordings()] == ["unit"]
    entities = {c.entity_path for c in reader.stream().to_chunks()}
    assert "/world/rope" in entities


@pytest.mark.parametrize("reuse", [True, False], ids=["0.41 shim", "public API"])
def test_attempt_files_carry_the_layout_and_saves_start_no_threads(tmp_path, monkeypatch, reuse):
    import os

    from rerun.chunk import RrdReader

    from ttviz.engine import rerun_log
    from ttviz.engine.rerun_log import AttemptRecorder

    monkeypatch.setattr(rerun_log, "_REUSE_BLUEPRINT_STREAMS", reuse)
    recorder = AttemptRecorder(units=False)

    def write(i: int) -> Path:
        path = tmp_path / f"a{i}.rrd"
        recorder.write(path, "run/x", _record(i, success=False), entry_cloud=lambda eid: None,
                       running_success_rate=0.0)  # fmt: skip
        return path

    write(0)
    threads = len(os.listdir("/proc/self/task"))
    paths = [write(i) for i in range(1, 6)]
    if reuse:  # the shim's reason: the public calls start 2 threads per file that never end
        assert len(os.listdir("/proc/self/task")) == threads
    for path in paths:
        (store,) = RrdReader(str(path)).blueprints()
        assert store.application_id == "ttviz"
        entities = {c.entity_path for c in RrdReader(str(path)).stream(store=store).to_chunks()}
        assert any("container" in e for e in entities) and any("view" in e for e in entities), entities
