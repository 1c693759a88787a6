"""A run that survives its workers (issue 33), on the local pool: a worker killed mid-unit is replaced and its unit
re-run from its first unrecorded attempt (records equal to an undisturbed run's), a unit that keeps dying is skipped
and resumed by a re-run, and a run directory that fills up (a small tmpfs, where a mount namespace can be had) or
turns unwritable mid-write (simulated) stops the run with one line, exit 2, nothing half-written, and a re-run
resumes. The Ray side is in test_ray.py."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import types
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from test_engine_memory import PRESET as FAKE
from test_engine_memory import FakeBackend
from test_engine_memory import _driver as _fake_driver

from ttviz import assets, cli
from ttviz.engine import rundir
from ttviz.engine.backend import exit_cause, unit_messages
from ttviz.engine.presets import Preset
from ttviz.engine.records import AttemptRecord, comparable
from ttviz.engine.runner import run_experiment
from ttviz.engine.work import TrainTask, execute_task
from ttviz.errors import IncompleteRunError, SimulationError, TtvizError

LIBRARY = assets.default_library()
TASKS = assets.default_tasks_dir()
# As in test_engine_runner.py: burn-in, a bootstrapping attempt, a snapshot, baseline and snapshot evaluation.
TINY = Preset("tiny", n_sets=1, n_burn_in=1, snapshots=(1,), n_eval=1, variants=("iterated",), max_steps=1,
              record_fps=4.0, rrd="all", eval_chunk=1)  # fmt: skip
TRAIN = "train/iterated/set00"
# The same sizes through the command line.
TINY_ARGS = ["--preset", "smoke", "--burn-in", "1", "--snapshots", "1", "--eval-states", "1", "--max-steps", "1",
             "--workers", "1", "--no-progress"]  # fmt: skip


def _run(out: Path, **options: Any) -> dict[str, Any]:
    options = {"workers": 2, **options}
    return run_experiment(TINY, out=out, seed=3, library_path=LIBRARY, tasks_dir=TASKS, progress=False, **options)


def _lines(run: Path) -> list[dict]:
    return [comparable(json.loads(line)) for line in (run / "results.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def undisturbed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("faults") / "undisturbed"
    _run(out)
    return out


@dataclass(frozen=True)
class _Logged:
    """The engine's unit executor (pickled by reference into the pool), logging each start as "pid task_id first
    attempt" to `log`. stall: the training unit's first try waits after its first record (a file "stalled" beside
    the log says so) until it is killed; die: the task id of a unit whose worker kills itself at every start."""

    log: str
    stall: bool = False
    die: str | None = None

    def __call__(self, task: Any) -> Iterator[AttemptRecord]:
        first = task.start if isinstance(task, TrainTask) else task.attempts[0][1]
        with open(self.log, "a") as fh:
            fh.write(f"{os.getpid()} {task.task_id} {first}\n")
        if task.task_id == self.die:
            os.kill(os.getpid(), signal.SIGKILL)
        stalled = Path(self.log).with_name("stalled")
        for record in execute_task(task):
            yield record
            if self.stall and isinstance(task, TrainTask) and not stalled.exists():
                stalled.touch()
                time.sleep(120)


def _starts(log: Path, task_id: str) -> list[tuple[int, int]]:
    rows = [line.split() for line in log.read_text().splitlines()]
    return [(int(pid), int(first)) for pid, tid, first in rows if tid == task_id]


def _kill_once_recorded(out: Path, log: Path, killed: list[int]) -> None:
    """Kill -9 the stalled training worker once the driver has recorded its first attempt."""
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        results = out / "results.jsonl"
        if log.with_name("stalled").exists() and results.exists() and f'"{TRAIN}/a0000"' in results.read_text():
            pid = _starts(log, TRAIN)[0][0]
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
            return
        time.sleep(0.05)


@pytest.mark.slow
def test_killed_workers_are_replaced_units_resume_or_are_skipped_and_a_rerun_finishes(
    undisturbed: Path, tmp_path: Path, capsys: Any
) -> None:
    """The training unit's worker is killed once mid-unit (its unit must resume at its first unrecorded attempt);
    the first baseline chunk's worker dies at every start (skipped after its one re-run)."""
    out, log, unit = tmp_path / "run", tmp_path / "starts.log", "eval/baseline/e0000+1"
    killed: list[int] = []
    killer = threading.Thread(target=_kill_once_recorded, args=(out, log, killed))
    killer.start()
    with pytest.raises(IncompleteRunError) as info:
        _run(out, unit_retries=1, execute=_Logged(str(log), stall=True, die=unit))
    killer.join()
    assert killed, "the training worker was never killed"
    (first_pid, first_start), (second_pid, second_start) = _starts(log, TRAIN)
    assert (first_pid, first_start, second_start) == (killed[0], 0, 1) and second_pid != first_pid
    assert len(_starts(log, unit)) == 2  # the first try and its one re-run
    assert isinstance(info.value, TtvizError)  # the command line prints it as one line, exit status 2
    cause = "worker died (SIGKILL) (after 1 re-runs)"
    assert str(info.value) == (
        f"1 of 4 attempts not run, 1 work unit(s) skipped ({unit}: {cause}); re-run the same command to resume them"
    )
    skipped = [line for line in capsys.readouterr().err.splitlines() if line.startswith("ttviz: skipped")]
    assert skipped == [f"ttviz: skipped work unit {unit} (1 attempts not run): {cause}"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_missing"] == 1 and summary["skipped_units"] == {unit: cause}
    # Everything else ran, key by key and bit for bit as in the undisturbed run.
    assert _lines(out) == [line for line in _lines(undisturbed) if line["key"] != "eval/baseline/e0000"]
    summary = _run(out, workers=1)
    assert summary["n_missing"] == 0 and "skipped_units" not in summary
    assert _lines(out) == _lines(undisturbed)


class _LosingBackend(FakeBackend):
    """test_engine_memory's fake pool, losing each training unit's worker after every record but the last (the unit
    got further each time) and the first baseline chunk's at every start (it never does)."""

    def __init__(self) -> None:
        super().__init__()
        self.starts: list[tuple[str, int]] = []

    def submit(self, task: Any) -> None:
        self.starts.append((task.task_id, task.start if isinstance(task, TrainTask) else task.attempts[0][1]))
        super().submit(task)
        task_id, unit = self.units[-1]
        self.units[-1] = (task_id, self._losing(task, unit))

    @staticmethod
    def _losing(task: Any, unit: Iterator[AttemptRecord]) -> Iterator[AttemptRecord | None]:
        if task.task_id == "eval/baseline/e0000+2":
            yield None
        for record in unit:
            yield record
            if isinstance(task, TrainTask) and record.index < task.stop - 1:
                yield None

    def next_message(self, timeout: float) -> Any:
        if not self.units:
            return None
        self.turn = (self.turn + 1) % min(2, len(self.units))
        task_id, unit = self.units[self.turn]
        item = next(unit, "done")
        if isinstance(item, AttemptRecord):
            return ("record", task_id, item)
        del self.units[self.turn]
        return ("done", task_id, None) if item == "done" else ("lost", task_id, "worker died (SIGKILL)")


def test_reruns_start_at_the_first_unrecorded_attempt_and_count_from_the_last_progress(tmp_path: Path) -> None:
    calm = _fake_driver(tmp_path / "calm", FakeBackend())
    calm.execute()
    backend = _LosingBackend()
    driver = _fake_driver(tmp_path / "rough", backend)
    driver.unit_retries = 1
    driver.execute()
    # Each training unit lost its worker after 5 of its 6 attempts and went on each time: one re-run since its
    # last progress is never exceeded. The baseline chunk made no progress: skipped after its one re-run.
    assert driver.skipped == {"eval/baseline/e0000+2": "worker died (SIGKILL) (after 1 re-runs)"}
    assert [i for tid, i in backend.starts if tid == "train/iterated/set00"] == list(range(FAKE.n_train))
    assert [i for tid, i in backend.starts if tid == "eval/baseline/e0000+2"] == [0, 0]
    baseline = {"eval/baseline/e0000", "eval/baseline/e0001"}
    assert sorted(driver.done) == sorted(calm.done - baseline)


def test_a_crash_of_the_work_may_be_retried_a_ttviz_error_may_not() -> None:
    task = types.SimpleNamespace(task_id="eval/baseline/e0000+1")

    def crashes(task: Any) -> Iterator[AttemptRecord]:
        yield "record"  # type: ignore[misc]
        raise ValueError("out of luck\non two lines")

    def refuses(task: Any) -> Iterator[AttemptRecord]:
        raise SimulationError("state outside the simulator")
        yield

    kind, _, cause = list(unit_messages(task, crashes))[-1]  # type: ignore[arg-type]
    assert kind == "lost" and cause.startswith("ValueError: out of luck on two lines (at test_faults.py:")
    assert list(unit_messages(task, refuses)) == [  # type: ignore[arg-type]
        ("failed", task.task_id, "SimulationError: state outside the simulator")
    ]
    assert list(unit_messages(task, lambda t: iter(["r"]))) == [  # type: ignore[arg-type]
        ("record", task.task_id, "r"),
        ("done", task.task_id, None),
    ]
    assert (exit_cause(-9), exit_cause(-11), exit_cause(1)) == (
        "worker died (SIGKILL)",
        "worker died (SIGSEGV)",
        "worker exited with status 1",
    )


def _assert_nothing_half_written(run: Path) -> None:
    lines = (run / "results.jsonl").read_bytes().splitlines(keepends=True)
    assert lines and all(line.endswith(b"\n") and json.loads(line) for line in lines)
    assert not [p for p in run.rglob("*") if ".tmp-" in p.name]
    for snapshot in (run / "snapshots").glob("*/*/after*"):
        assert (snapshot / "manifest.json").exists()


def _can_mount_tmpfs(probe: Path) -> bool:
    if shutil.which("unshare") is None:
        return False
    probe.mkdir()
    cmd = f"mount -t tmpfs -o size=64k tmpfs {probe}"
    return subprocess.run(["unshare", "-rm", "sh", "-c", cmd], capture_output=True).returncode == 0


@pytest.mark.slow
def test_a_full_disk_stops_the_run_with_one_line_and_nothing_half_written(tmp_path: Path) -> None:
    if not _can_mount_tmpfs(tmp_path / "probe"):
        pytest.skip("no mount namespace for a small tmpfs here (unshare -rm)")
    mnt, kept = tmp_path / "mnt", tmp_path / "kept"
    mnt.mkdir()
    # 700 kB: the training attempts and their recordings fit, the snapshot (≈ 1.4 MB) does not. The tmpfs lives in
    # its own mount namespace, so the run directory is copied out before it goes.
    script = (
        f"mount -t tmpfs -o size=700k tmpfs {mnt} && "
        f"{sys.executable} -m ttviz run {' '.join(TINY_ARGS)} --out {mnt}/run 2> {tmp_path}/err; "
        f"echo $? > {tmp_path}/rc; cp -a {mnt}/run {kept}"
    )
    subprocess.run(["unshare", "-rm", "sh", "-c", script], check=True, timeout=300)
    err = (tmp_path / "err").read_text()
    assert (tmp_path / "rc").read_text().strip() == "2", err
    assert err.count("\n") == 1 and err.startswith("ttviz: error: out: cannot write the run directory"), err
    assert "No space left on device" in err and "re-run the same command to resume" in err
    _assert_nothing_half_written(kept)
    assert not (kept / "snapshots" / "iterated" / "set00" / "after0001").exists()  # the write that did not fit


@pytest.mark.slow
def test_a_directory_turning_unwritable_mid_line_leaves_no_half_record(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: Any
) -> None:
    """The second results line gets half written, then the file system refuses (as a disk filling up or a remount
    read-only mid-write would): that half line is cut off again."""
    writes: list[int] = []

    def write(fd: int, data: bytes) -> int:
        writes.append(len(data))
        return os.write(fd, data if len(writes) == 1 else data[: len(data) // 2])

    fake_os = types.ModuleType("os")
    fake_os.__dict__.update(vars(os))
    fake_os.write = write  # type: ignore[attr-defined]
    monkeypatch.setattr(rundir, "os", fake_os)  # the driver's results appends only; workers are other processes
    out = tmp_path / "run"
    assert cli.main(["run", *TINY_ARGS, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("ttviz: error: out: cannot write the run directory"), err
    assert f"{out / 'results.jsonl'}: short write" in err
    assert len(writes) == 2 and len((out / "results.jsonl").read_text().splitlines()) == 1
    _assert_nothing_half_written(out)
    monkeypatch.undo()
    assert cli.main(["run", *TINY_ARGS, "--out", str(out)]) == 0
    assert len((out / "results.jsonl").read_text().splitlines()) == 4


def test_bench_faults_compares_records_bit_for_bit_and_finds_busy_workers(tmp_path: Path, capsys: Any) -> None:
    from ttviz.bench.faults import busy_workers, records_differing

    def write(run: Path, records: list[dict]) -> Path:
        run.mkdir()
        (run / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
        return run

    a = [{"key": "eval/baseline/e0000", "reg_cost": 0.1, "timing": {"total": 1.0}}, {"key": "eval/baseline/e0001"}]
    retimed = [{**a[0], "timing": {"total": 2.0}}, a[1]]
    nudged = [{**a[0], "reg_cost": 0.1 + 2**-56}, a[1]]  # the next float after 0.1
    calm = write(tmp_path / "calm", a)
    assert records_differing(calm, write(tmp_path / "retimed", retimed)) == []
    assert records_differing(calm, write(tmp_path / "nudged", nudged)) == ["eval/baseline/e0000"]
    assert records_differing(calm, write(tmp_path / "short", a[:1])) == ["eval/baseline/e0001"]
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    log = tmp_path / "units.log"
    me = os.getpid()
    log.write_text(f"start {me} train/a\nend {me} train/a\nstart {me} eval/b\nstart {dead.pid} eval/c\n")
    assert busy_workers(log) == {me: "eval/b"}
    log.write_text(f"start {me} train/a\nend {me} train/a\n")
    assert busy_workers(log) == {}
    assert cli.main(["bench", "faults", "--every", "0"]) == 2
    assert capsys.readouterr().err.startswith("ttviz: error: every, workers: expected > 0")
