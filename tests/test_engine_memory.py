"""Bounded memory and run sizes (issues 15, 20), without the simulator: the driver keeps counts and ids, not records
or libraries; resume rebuilds what it needs from the run directory; caches evict by bytes; size overrides are
validated with one-line errors, and a resume with other sizes names what differs."""

from __future__ import annotations

import gc
import json
import weakref
from collections import Counter, deque
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ttviz import assets, cli
from ttviz.engine import command, runner, work
from ttviz.engine.config import RunConfig
from ttviz.engine.library_growth import derived_entries
from ttviz.engine.presets import PRESETS, Policy, Preset
from ttviz.engine.records import (
    AttemptIdentity,
    AttemptRecord,
    StepPayload,
    StepRecord,
    comparable,
    eval_key,
    train_key,
)
from ttviz.engine.rundir import RunDir, iter_results, rewrite_sorted
from ttviz.engine.summary import summarise
from ttviz.engine.units import EntryRef
from ttviz.engine.work import EvalTask, TrainTask
from ttviz.errors import InvalidInputError
from ttviz.library import Library, load_library
from ttviz.registration import batch

LIBRARY = assets.default_library()
TASKS = assets.default_tasks_dir()
PRESET = Preset("fake", n_sets=2, n_burn_in=2, snapshots=(2, 4), n_eval=3, variants=("iterated", "ucb"),
                max_steps=2, rrd="none", eval_chunk=2)  # fmt: skip


def _fake_record(
    task: TrainTask | EvalTask, library: Library, index: int, key: str, snapshot: int | None = None
) -> AttemptRecord:
    """A deterministic function of (library, index): chooses the newest entry, succeeds on even indices."""
    chosen = library.entries[-1]
    root = library.get(chosen.root)
    success = index % 2 == 0
    step = StepRecord(
        step=0, chosen=chosen.id, witness=chosen.id, probability=1.0, n_candidates=len(library),
        top=((chosen.id, 0.1),), transfer="iterated", reg_cost=0.1, bending_f=0.0, bending_g=0.0,
        trajectory=chosen.trajectory, status="ok", fault=None, detail=None, grasps=(), slips=(), knot=success,
        sim_time=1.0, n_cloud=len(chosen.cloud),
    )  # fmt: skip
    cloud = chosen.cloud + 0.001 * (index + 1)
    corr = np.full((len(root.cloud), len(cloud)), 1.0 / len(cloud))
    train = isinstance(task, TrainTask)
    return AttemptRecord(
        identity=AttemptIdentity(key, "train" if train else "eval", task.variant, task.set_index,
                                 snapshot, index, "x", index,
                                 burn_in=train and index < task.spec.n_burn_in),
        seed=(0, index), library_size=len(library), max_steps=2,
        policy=Policy(), success=success, steps=(step,), timing={"total": 0.0},
        payload=(StepPayload(cloud, chosen.nodes, corr),),
    )  # fmt: skip


def _fake_unit(task: TrainTask | EvalTask) -> Iterator[AttemptRecord]:
    if isinstance(task, TrainTask):
        library = task.library
        for i in range(task.start, task.stop):
            record = _fake_record(task, library, i, train_key(task.variant, task.set_index, i))
            library = library.with_entries(derived_entries(library, record))
            yield record
    else:
        paths = dict(task.libraries)
        for snapshot, i in task.attempts:
            library = load_library(paths[snapshot])
            yield _fake_record(task, library, i, eval_key(task.variant, task.set_index, snapshot, i), snapshot)


class FakeBackend:
    """Two 'workers' taking turns on the oldest submitted units; records stream back like the real pool's."""

    registration_threads = 1

    def __init__(self, *, stop_after: int | None = None) -> None:
        self.units: deque[tuple[str, Iterator[AttemptRecord]]] = deque()
        self.sent: list[weakref.ref] = []
        self.turn, self.stop_after = 0, stop_after
        self.train_libraries: dict[str, int] = {}
        self.trained: Counter[tuple[str, int]] = Counter()  # training records sent, by (variant, set)
        self.evals: list[tuple[EvalTask, int]] = []  # each evaluation task, and its set's training records then

    def submit(self, task: TrainTask | EvalTask) -> None:
        if isinstance(task, TrainTask):
            self.train_libraries[task.task_id] = len(task.library)
        else:
            self.evals.append((task, self.trained[(task.variant, task.set_index)]))
        self.units.append((task.task_id, _fake_unit(task)))

    def next_message(self, timeout: float):
        if self.stop_after is not None and len(self.sent) >= self.stop_after:
            raise KeyboardInterrupt
        if not self.units:
            return None
        self.turn = (self.turn + 1) % min(2, len(self.units))
        task_id, unit = self.units[self.turn]
        record = next(unit, None)
        if record is None:
            del self.units[self.turn]
            return ("done", task_id, None)
        self.sent += [weakref.ref(record), weakref.ref(record.payload[0].cloud)]
        if record.phase == "train":
            self.trained[(record.variant, record.set_index)] += 1
        return ("record", task_id, record)

    def close(self) -> None:
        pass


def _driver(out: Path, backend: FakeBackend, preset: Preset = PRESET) -> runner._Driver:
    return runner._Driver(preset, out=out, seed=0, library_path=LIBRARY, tasks_dir=TASKS, backend=backend,
                          progress=False)  # fmt: skip


def _lines(out: Path) -> list[dict]:
    return [comparable(json.loads(line)) for line in (out / "results.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def full_run(tmp_path_factory) -> tuple[Path, runner._Driver, FakeBackend, dict]:
    out = tmp_path_factory.mktemp("fake") / "run"
    backend = FakeBackend()
    driver = _driver(out, backend)
    driver.execute()
    return out, driver, backend, driver.finish()


def test_driver_drops_records_and_payloads_and_keeps_no_library(full_run):
    out, driver, backend, summary = full_run
    gc.collect()
    assert len(backend.sent) == 2 * PRESET.n_attempts()
    assert all(ref() is None for ref in backend.sent), "the driver still references a record or its payload"
    assert len(driver.done) == PRESET.n_attempts()
    for unit in driver.units.values():
        assert unit.done == PRESET.n_train and unit.successes == [0, 2, 4, 6][: len(unit.successes)]
        assert all(isinstance(ref, EntryRef) for ref in unit.lineage.derived.values())
        assert len(unit.lineage.derived) == len(unit.successes)  # one executed step per success
    # The summary streamed from results.jsonl is the summary of every record.
    assert summary == summarise(list(iter_results(RunDir(out))), PRESET, seed=0)
    assert summary["n_attempts"] == PRESET.n_attempts()


def test_a_sets_snapshots_are_evaluated_together_once_its_training_ends(full_run):
    out, _, backend, _ = full_run
    for task, trained in backend.evals:
        if task.set_index is None:
            assert task.libraries == ((None, str(LIBRARY)),) and trained == 0
            continue
        assert trained == PRESET.n_train  # queued when the last snapshot froze
        paths = [str(out / "snapshots" / task.variant / f"set{task.set_index:02d}" / f"after{s:04d}") for s in (2, 4)]
        assert task.libraries == tuple(zip((2, 4), paths, strict=True))
        # eval_chunk states against every snapshot, library by library, in one task.
        states = sorted({i for _, i in task.attempts})
        assert task.attempts == tuple((s, i) for s in (2, 4) for i in states) and len(states) <= PRESET.eval_chunk
    chunks = -(-PRESET.n_eval // PRESET.eval_chunk)
    assert len(backend.evals) == (1 + PRESET.n_sets * len(PRESET.variants)) * chunks


def test_snapshots_are_built_from_the_deltas(full_run):
    out, *_ = full_run
    originals = load_library(LIBRARY)
    lines = {line["key"]: line for line in _lines(out)}
    for snap in PRESET.snapshots:
        library = load_library(out / "snapshots" / "ucb" / "set01" / f"after{snap:04d}")
        wins = [i for i in range(PRESET.n_burn_in + snap) if lines[train_key("ucb", 1, i)]["success"]]
        assert [e.id for e in library.entries[len(originals) :]] == [f"{train_key('ucb', 1, i)}/s0" for i in wins]
        last = library.entries[-1]
        # The fake worker moved the chosen cloud by 0.001 * (index + 1): the stored arrays are the records' payloads.
        parent = library.get(last.parent)
        np.testing.assert_allclose(last.cloud - parent.cloud, 0.001 * (wins[-1] + 1))
        assert last.corr_to_root.shape == (len(library.get(last.root).cloud), len(last.cloud))


def test_resume_rebuilds_units_from_the_run_directory(full_run, tmp_path):
    reference, *_ = full_run
    out = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        _driver(out, FakeBackend(stop_after=7)).execute()
    assert 1 <= len(_lines(out)) < PRESET.n_attempts()
    backend = FakeBackend()
    driver = _driver(out, backend)
    driver.execute()
    driver.finish()
    assert _lines(out) == _lines(reference)
    # A resumed training unit got its library back from the deltas (the fake records depend on its size).
    assert any(n > len(load_library(LIBRARY)) for n in backend.train_libraries.values())


def test_resume_with_other_sizes_names_every_difference(full_run):
    out, *_ = full_run
    other = replace(PRESET, max_steps=3, snapshots=(2, 5))
    with pytest.raises(InvalidInputError) as err:
        _driver(out, FakeBackend(), other)
    msg = str(err.value)
    assert "different configuration" in msg and "\n" not in msg
    assert "field 'preset.max_steps': 2 there, 3 now (--max-steps)" in msg
    assert "field 'preset.snapshots': [2, 4] there, [2, 5] now (--snapshots)" in msg


def test_eval_range_beyond_the_task_set_is_rejected(tmp_path):
    with pytest.raises(InvalidInputError, match=r"--eval-first/--eval-states: .* states 299\.\.301, .* has 300"):
        _driver(tmp_path / "x", FakeBackend(), replace(PRESET, eval_first=299))
    with pytest.raises(InvalidInputError, match=r"--burn-in/--snapshots: .* needs 171 training states"):
        _driver(tmp_path / "y", FakeBackend(), replace(PRESET, n_burn_in=51, snapshots=(120,)))


def test_eval_first_selects_the_evaluated_states(tmp_path):
    preset = replace(PRESET, eval_first=10, n_eval=2, n_sets=1, variants=("iterated",), snapshots=(1,), n_burn_in=0)
    driver = _driver(tmp_path / "run", FakeBackend(), preset)
    driver.execute()
    evals = [line for line in _lines(tmp_path / "run") if line["phase"] == "eval"]
    assert sorted({line["index"] for line in evals}) == [10, 11]
    assert all(line["seed"] == [0, line["index"]] for line in evals)


def test_results_are_sorted_streaming_and_an_interrupted_line_dropped(full_run, tmp_path):
    reference, *_ = full_run
    lines = (reference / "results.jsonl").read_bytes().splitlines(keepends=True)
    run = RunDir(tmp_path / "run")
    run.root.mkdir()
    run.results.write_bytes(b"".join(lines[::-1]) + lines[0][:40])
    rewrite_sorted(run)
    assert run.results.read_bytes() == b"".join(lines)
    assert [obj["key"] for obj in iter_results(run)] == sorted(json.loads(x)["key"] for x in lines)


# ------------------------------------------------------------------------------------------------ overrides
def test_overrides_replace_the_preset_sizes():
    config = RunConfig(preset="quick", sets=3, burn_in=5, snapshots=(10, 20), eval_states=40, eval_first=100,
                       variants=("ucb",), max_steps=2)  # fmt: skip
    p = command.resolve_preset(config)
    assert (p.n_sets, p.n_burn_in, p.snapshots, p.n_eval, p.eval_first, p.variants, p.max_steps) == (
        3, 5, (10, 20), 40, 100, ("ucb",), 2
    )  # fmt: skip
    assert list(p.eval_indices) == list(range(100, 140))
    assert command.resolve_preset(RunConfig(preset="quick")) == PRESETS["quick"]


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ({"sets": 0}, "--sets: expected an integer >= 1, got 0"),
        ({"burn_in": -1}, "--burn-in: expected an integer >= 0, got -1"),
        ({"max_steps": 0}, "--max-steps: expected an integer >= 1, got 0"),
        ({"eval_states": 0}, "--eval-states: expected an integer >= 1, got 0"),
        ({"eval_first": -5}, "--eval-first: expected an integer >= 0, got -5"),
        ({"snapshots": (60, 30)}, "--snapshots: expected increasing positive attempt counts, got [60, 30]"),
        ({"snapshots": (0, 30)}, "--snapshots: expected increasing positive attempt counts, got [0, 30]"),
        ({"variants": ("ucb", "ucb")}, "--variants: expected a non-empty list without repeats"),
        ({"variants": ("nope",)}, "--variants: unknown ['nope']"),
    ],
)
def test_bad_overrides_are_one_line_errors(override, message):
    with pytest.raises(InvalidInputError) as err:
        command.resolve_preset(RunConfig(preset="quick", **override))
    assert message in str(err.value) and "\n" not in str(err.value)


def test_bad_override_on_the_command_line(capsys):
    assert cli.main(["run", "--preset", "quick", "--snapshots", "30", "10"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--snapshots: expected increasing positive attempt counts" in err


def test_local_preset_is_sized_as_issue_15_asks():
    p = PRESETS["local"]
    assert p.n_sets >= 3 and p.n_burn_in == 50 and 120 in p.snapshots and p.n_boot == 120 and p.n_eval == 300
    assert "iterated" in p.variants and len(p.variants) == 2
    assert p.n_attempts() == 2 * 3 * 170 + 300 * (1 + 2 * 3 * 1) == 3120


# ------------------------------------------------------------------------------------------------ caches
def test_registration_cache_evicts_by_bytes_and_keeps_the_newest():
    lru = batch._LRU(max_bytes=2_500_000)
    mb = [np.zeros(125_000) for _ in range(4)]  # 1 MB each
    for i, arr in enumerate(mb[:3]):
        lru.put(i, arr)
    assert lru.get(0) is None and lru.get(1) is mb[1] and lru.get(2) is mb[2] and lru.bytes == 2_000_000
    lru.get(1)  # now 2 is the least recently used
    lru.put(3, mb[3])
    assert lru.get(2) is None and lru.get(1) is mb[1]
    lru.put("big", np.zeros(1_000_000))  # larger than the budget: kept alone
    assert list(lru.data) == ["big"] and lru.bytes == 8_000_000
    lru.resize(0)
    assert list(lru.data) == ["big"]
    with pytest.raises(InvalidInputError, match="clouds: expected a byte count"):
        batch.set_cache_bytes(clouds=-1, libraries=0)


def test_registration_caches_count_prepared_operators(monkeypatch):
    rng = np.random.default_rng(0)
    clouds = [rng.normal(size=(40, 3)) for _ in range(6)]
    monkeypatch.setattr(batch, "_CLOUD_CACHE", batch._LRU(10**9))
    monkeypatch.setattr(batch, "_LIBRARY_CACHE", batch._LRU(10**9))
    batch.prepare_library(clouds)
    one = next(iter(batch._CLOUD_CACHE.data.values()))[1]
    assert one >= 40 * 44 * 8  # u alone is (N, N + 4) float64
    batch._CLOUD_CACHE.resize(3 * one)
    assert len(batch._CLOUD_CACHE.data) == 3
    costs = batch.registration_costs(clouds, clouds[0])  # evicted operators are prepared again: same costs
    batch._CLOUD_CACHE.resize(10**9)
    np.testing.assert_array_equal(costs, batch.registration_costs(clouds, clouds[0]))


def test_worker_library_cache_evicts_by_bytes():
    library = load_library(LIBRARY)
    size = work.library_nbytes(library)
    assert size > sum(e.cloud.nbytes for e in library.entries)
    state = work._WorkerState()
    state.library_bytes = int(2.5 * size)
    for name in "abc":
        state.put_library(name, library)
    assert list(state.libraries) == ["b", "c"]
    state.library("b")  # most recently used moves last
    state.put_library("d", library)
    assert list(state.libraries) == ["b", "d"]
    state.library_bytes = 0
    state.put_library("e", library)
    assert list(state.libraries) == ["e"]  # the library in use always stays


# ------------------------------------------------------------------------------------------------ recordings
def test_recorder_reuses_one_stream_per_unit_and_files_stay_separate(tmp_path):
    import os

    from rerun.chunk import RrdReader

    from ttviz.engine.rerun_log import AttemptRecorder

    spec = work.RunSpec(seed=0, max_steps=1, record_fps=None, top_k_logged=1, n_burn_in=0)
    task = TrainTask("t", "iterated", 0, 0, 8, load_library(LIBRARY), {}, "train_00", spec)
    recorder = AttemptRecorder()
    threads = []
    for record in _fake_unit(task):
        recorder.write(tmp_path / f"a{record.index}.rrd", "unit", record, entry_cloud=lambda eid: None,
                       running_success_rate=0.5)  # fmt: skip
        threads.append(len(os.listdir("/proc/self/task")))
    assert len(recorder._streams) == 1
    assert threads[-1] == threads[1], "writing recordings leaks threads"
    for i in (0, 5):
        reader = RrdReader(str(tmp_path / f"a{i}.rrd"))
        assert [r.recording_id for r in reader.recordings()] == ["unit"]
        texts = [
            str(text)
            for c in reader.stream().to_chunks()
            if c.entity_path == "/events"
            for name, column in zip(c.to_record_batch().schema.names, c.to_record_batch().columns, strict=True)
            if name.endswith(":text")
            for text in column.to_pylist()
            if isinstance(text, list) and text and isinstance(text[0], str)
        ]
        assert texts and all(f"a{i:04d}" in t for t in texts), texts  # this attempt's events, none of another's


def test_bench_memory_sizes_its_run_to_the_attempts_asked():
    from ttviz.bench.memory import bench_preset

    sizes = {"workers": 2, "n_eval_states": 300, "n_train_states": 170, "max_steps": 1, "rrd": "train"}
    p = bench_preset(1000, **sizes)
    assert p.n_sets == 2 and p.snapshots == (10, 20) and 1000 <= p.n_attempts() < 1000 + 1 + 2 * 2
    assert bench_preset(300, **sizes).n_attempts() == 301
    with pytest.raises(InvalidInputError, match="do not fit"):
        bench_preset(10**6, **sizes)


def test_each_unit_recording_is_finished_when_its_last_attempt_arrives(tmp_path, monkeypatch):
    from ttviz.engine.rerun_log import AttemptRecorder

    finished: list[tuple[str, int]] = []
    driver = _driver(tmp_path / "run", FakeBackend(), replace(PRESET, rrd="all"))
    real = AttemptRecorder.finish_unit

    def spy(self, unit_path):
        finished.append((unit_path.relative_to(tmp_path / "run" / "rrd").as_posix(), len(driver.done)))
        real(self, unit_path)

    monkeypatch.setattr(AttemptRecorder, "finish_unit", spy)
    driver.execute()
    done_at = dict(finished)
    units = {f"train/{v}/set{s:02d}.rrd" for v in PRESET.variants for s in range(PRESET.n_sets)}
    units |= {f"eval/{v}/set{s:02d}/after{n:04d}.rrd" for v in PRESET.variants for s in range(2) for n in (2, 4)}
    assert set(done_at) == units | {"eval/baseline.rrd"} and len(finished) == len(done_at)
    # Training units end long before the run does: their files are finished (footer written) right then.
    assert all(done_at[u] < PRESET.n_attempts() for u in units if u.startswith("train/"))
