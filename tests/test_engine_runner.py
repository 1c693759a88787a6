"""The engine end to end on the real simulator, registration, knots and shipped assets: one attempt, a tiny run
with 1 and 2 workers (identical results), replays from the run directory, resume after SIGKILL, bad run dirs."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ttviz import assets
from ttviz.engine.attempt import AttemptIdentity, replay_attempt, run_attempt
from ttviz.engine.backend import idle_cores_per_worker
from ttviz.engine.presets import VARIANTS, Preset
from ttviz.engine.records import AttemptRecord, comparable
from ttviz.engine.runner import run_experiment, task_file
from ttviz.errors import FileFormatError, InvalidInputError, SimulationError
from ttviz.library import load_library
from ttviz.tasks import load_tasks

pytestmark = pytest.mark.slow
LIBRARY = assets.default_library()
TASKS = assets.default_tasks_dir()
# The smallest run with every kind of work: burn-in, a bootstrapping attempt, a snapshot, baseline and snapshot
# evaluation. One step per attempt keeps it to seconds.
TINY = Preset("tiny", n_sets=1, n_burn_in=1, snapshots=(1,), n_eval=1, variants=("iterated",), max_steps=1,
              record_fps=4.0, rrd="all", eval_chunk=1)  # fmt: skip
TINY_SRC = (
    'Preset("tiny", n_sets=1, n_burn_in=1, snapshots=(1,), n_eval=1, variants=("iterated",), max_steps=1, '
    'record_fps=4.0, rrd="all", eval_chunk=1)'
)


def _lines(run: Path) -> list[dict]:
    return [comparable(json.loads(line)) for line in (run / "results.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "w1"
    run_experiment(TINY, out=out, workers=1, seed=3, library_path=LIBRARY, tasks_dir=TASKS, progress=False)
    return out


def test_one_attempt_end_to_end():
    from ttviz.sim import RopeWorld

    library = load_library(LIBRARY)
    nodes = load_tasks(task_file(TASKS, "eval")).initial_nodes[0]
    ident = AttemptIdentity("eval/baseline/e0000", "eval", "baseline", None, None, 0, "eval", 0)
    world = RopeWorld()
    rec = run_attempt(world, library, nodes, VARIANTS["iterated"], (5, 1, 0, 0), identity=ident, max_steps=2,
                      record_fps=5.0)  # fmt: skip
    assert 1 <= len(rec.steps) <= 2 and rec.success == rec.steps[-1].knot
    assert all(not s.knot for s in rec.steps[:-1])  # it stops at the first knot
    step = rec.steps[0]
    assert step.chosen in {e.id for e in library.entries} and len(step.top) == min(5, len(library))
    assert [c for _, c in step.top] == sorted(c for _, c in step.top)
    assert step.chosen == step.top[0][0]  # greedy nn
    assert np.isfinite([step.reg_cost, step.bending_f, step.bending_g]).all()
    src = library.get(step.chosen).trajectory
    np.testing.assert_array_equal(step.trajectory.left.opening, src.left.opening)  # root timing kept
    assert rec.payload[0].frames is not None and len(rec.payload[0].cloud) == step.n_cloud
    back = AttemptRecord.from_json(json.loads(rec.to_line()), "line")
    assert back == rec  # the stored form holds the same record (trajectories and timings not compared)


def test_results_do_not_depend_on_worker_count_and_outputs_exist(reference_run, tmp_path):
    out = tmp_path / "w2"
    summary = run_experiment(TINY, out=out, workers=2, seed=3, library_path=LIBRARY, tasks_dir=TASKS, progress=False)
    # The reference run's one worker also registered with every core's thread, these with one fewer.
    assert idle_cores_per_worker(1) == len(os.sched_getaffinity(0)) >= idle_cores_per_worker(2) >= 1
    assert _lines(out) == _lines(reference_run)
    keys = [line["key"] for line in _lines(out)]
    assert keys == sorted(keys) and len(keys) == TINY.n_attempts() == 4
    assert summary["baseline"]["n"] == 1
    assert (out / "fig3.png").exists() and json.loads((out / "summary.json").read_text())["preset"] == "tiny"
    snap = load_library(out / "snapshots" / "iterated" / "set00" / "after0001")
    train = [line for line in _lines(out) if line["phase"] == "train"]
    added = sum(sum(s["status"] == "ok" for s in t["steps"]) for t in train if t["success"])
    assert len(snap) == len(load_library(LIBRARY)) + added
    rrds = sorted(map(str, (out / "rrd").rglob("*.rrd")))
    attempt_rrds = [p for p in rrds if re.fullmatch(r"[ae]\d{4}", Path(p).stem)]
    assert len(attempt_rrds) == 4  # one per attempt, and one per unit beside its attempts' directory
    assert sorted(set(rrds) - set(attempt_rrds)) == sorted({str(Path(p).parent) + ".rrd" for p in attempt_rrds})
    rerun = Path(sys.executable).with_name("rerun")
    proc = subprocess.run([str(rerun), "rrd", "verify", *rrds], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


def test_stored_attempts_replay_from_the_run_directory(reference_run):
    from ttviz.engine.context import attempt_context, open_run
    from ttviz.engine.replay import replay_from_run
    from ttviz.sim import RopeWorld

    for key in ("train/iterated/set00/a0001", "eval/iterated/set00/after0001/e0000"):
        stored = json.loads(next(x for x in (reference_run / "results.jsonl").read_text().splitlines() if key in x))
        fresh = replay_from_run(reference_run, key, record_fps=5.0)
        assert comparable(fresh.to_json()) == comparable(stored)
        assert fresh.payload[0].frames is not None
    # A stored record that the replay does not reproduce is reported, not silently replaced.
    ctx = attempt_context(open_run(reference_run), key)
    other = next(e.id for e in ctx.library.entries if e.id != ctx.record.steps[0].chosen)
    tampered = replace(ctx.record, steps=(replace(ctx.record.steps[0], chosen=other), *ctx.record.steps[1:]))
    with pytest.raises(SimulationError, match="diverged"):
        replay_attempt(RopeWorld(), ctx.library, ctx.initial_nodes, tampered, stats=ctx.stats, record_fps=None)


def test_resume_after_kill_skips_finished_work(reference_run, tmp_path):
    out = tmp_path / "killed"
    code = (
        "from pathlib import Path\n"
        "from ttviz.engine.presets import Preset\n"
        "from ttviz.engine.runner import run_experiment\n"
        f"run_experiment({TINY_SRC}, out=Path({str(out)!r}), workers=1, seed=3, library_path=Path({str(LIBRARY)!r}), "
        f"tasks_dir=Path({str(TASKS)!r}), progress=False)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    results = out / "results.jsonl"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:
        if results.exists() and results.read_bytes().count(b"\n") >= 1:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    before = {json.loads(x)["key"]: json.loads(x)["timing"] for x in results.read_text().splitlines()}
    assert 1 <= len(before) < TINY.n_attempts()
    run_experiment(TINY, out=out, workers=1, seed=3, library_path=LIBRARY, tasks_dir=TASKS, progress=False)
    after = {json.loads(x)["key"]: json.loads(x)["timing"] for x in results.read_text().splitlines()}
    assert all(after[k] == t for k, t in before.items())  # finished attempts were not re-run
    assert _lines(out) == _lines(reference_run)


def test_bad_run_directories_are_rejected(reference_run, tmp_path):
    with pytest.raises(InvalidInputError, match="different configuration"):
        run_experiment(TINY, out=reference_run, workers=1, seed=4, library_path=LIBRARY, tasks_dir=TASKS,
                       progress=False)  # fmt: skip
    older = tmp_path / "older"  # a run begun under other policy defaults (four voxel grids): not resumed
    older.mkdir()
    config = json.loads((reference_run / "config.json").read_text())
    config["policies"]["baseline"]["grids"] = 2
    (older / "config.json").write_text(json.dumps(config))
    with pytest.raises(InvalidInputError, match=r"field 'policies.baseline.grids': 2 there, 1 now"):
        run_experiment(TINY, out=older, workers=1, seed=3, library_path=LIBRARY, tasks_dir=TASKS, progress=False)
    config["policies"]["baseline"]["grids"] = 1
    del config["policies"]["baseline"]["cost_grids"]  # begun before the field: ran with one grid, resumed
    config["policies"]["iterated"]["shortlist"] = 32  # but a value the field did not have then is a difference
    (older / "config.json").write_text(json.dumps(config))
    with pytest.raises(InvalidInputError, match=r"different configuration: field 'policies.iterated.shortlist': 32"):
        run_experiment(TINY, out=older, workers=1, seed=3, library_path=LIBRARY, tasks_dir=TASKS, progress=False)
    unstaged = tmp_path / "unstaged"  # begun before the stage reader: without the stage rule none ran, resumed
    shutil.copytree(reference_run, unstaged)
    config = json.loads((unstaged / "config.json").read_text())
    for policy in config["policies"].values():
        del policy["stage_reader"]
    (unstaged / "config.json").write_text(json.dumps(config))
    run_experiment(TINY, out=unstaged, workers=1, seed=3, library_path=LIBRARY, tasks_dir=TASKS, progress=False)
    assert _lines(unstaged) == _lines(reference_run)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text((reference_run / "config.json").read_text())
    lines = (reference_run / "results.jsonl").read_text().splitlines()
    (bad / "results.jsonl").write_text(lines[0] + "\n{broken\n" + lines[1] + "\n")
    with pytest.raises(FileFormatError, match=r"results.jsonl: line 2"):
        run_experiment(TINY, out=bad, workers=1, seed=3, library_path=LIBRARY, tasks_dir=TASKS, progress=False)
    with pytest.raises(FileFormatError, match="manifest"):
        run_experiment(TINY, out=tmp_path / "x", workers=1, seed=3, library_path=tmp_path, tasks_dir=TASKS,
                       progress=False)  # fmt: skip


def test_report_reads_a_real_run(reference_run, tmp_path, capsys):
    from ttviz import cli

    assert cli.main(["report", "--run", str(reference_run), "--out", str(tmp_path / "report.md")]) == 0
    text = (tmp_path / "report.md").read_text()
    assert text == capsys.readouterr().out
    assert "of 1 states" in text and "| iterated | 0 | 1 |" in text


def test_bench_transfer_runs_the_rope_registration_on_the_same_states():
    from ttviz.bench.rollout import baseline_records

    eval_file = task_file(TASKS, "eval")
    runs = {
        v: list(baseline_records(LIBRARY, eval_file, [3], workers=1, seed=0, max_steps=1, variant=v))
        for v in ("baseline", "rope")
    }
    (base,), (rope,) = runs["baseline"], runs["rope"]
    assert (base.policy.registration, rope.policy.registration) == ("tps_rpm", "rope")
    assert base.seed == rope.seed and base.steps[0].chosen == rope.steps[0].chosen  # same noise, same selection


def test_bench_rollouts_grown_library_keeps_cell_counts_and_runs_the_default_policy(tmp_path):
    from ttviz.bench.rollout import baseline_records, grown_library
    from ttviz.library import save_library

    library = load_library(LIBRARY)
    grown = grown_library(library, 130, np.random.default_rng(0))
    assert len(grown) >= 130
    for entry in grown.entries[len(library) :]:  # a copy keeps its demonstration's counts (cell_weights="both")
        source = library.get(entry.id.rsplit(".c", 1)[0])
        np.testing.assert_array_equal(entry.cell_counts, source.cell_counts)
    save_library(grown, tmp_path / "grown")
    (record,) = baseline_records(tmp_path / "grown", task_file(TASKS, "eval"), [3], workers=1, seed=0, max_steps=1)
    assert record.library_size == len(grown) and len(record.steps) == 1


def test_a_variant_with_its_own_rule_is_also_evaluated_on_the_originals(tmp_path):
    from ttviz.engine.presets import PRESETS
    from ttviz.engine.report import load_reading, to_markdown

    # Transfer modes and exploration coincide with the baseline on the originals; stages, registration, grids not.
    assert PRESETS["local"].own_baselines == () and PRESETS["local"].n_attempts() == 3120
    assert replace(TINY, variants=("iterated", "stage", "rope", "ucb")).own_baselines == ("stage", "rope")
    preset = replace(TINY, variants=("iterated", "stage"), rrd="train")
    summary = run_experiment(preset, out=tmp_path / "r", workers=1, seed=3, library_path=LIBRARY, tasks_dir=TASKS,
                             progress=False)  # fmt: skip
    lines = [json.loads(line) for line in (tmp_path / "r" / "results.jsonl").read_text().splitlines()]
    assert len(lines) == preset.n_attempts() == 2 * 2 + 1 * (1 + 1 + 2)
    own = [r for r in lines if r["key"] == "eval/stage/originals/e0000"]
    assert len(own) == 1 and own[0]["variant"] == "stage" and own[0]["set"] is None and own[0]["policy"]["stages"]
    assert summary["variants"]["stage"]["own_baseline"]["n"] == 1
    assert "own_baseline" not in summary["variants"]["iterated"]
    assert summary["baseline"]["n"] == 1  # the own baseline is not mixed into the paper's
    reading = load_reading(tmp_path / "r")
    assert reading.baseline_n == 1
    stage = [g for g in reading.groups if g.variant == "stage"]
    assert [(g.set_index, g.paired_own is None) for g in stage] == [(None, True), (0, False)]
    text = to_markdown(reading)
    assert "| stage | originals | 0 |" in text and "paired with own baseline" in text
