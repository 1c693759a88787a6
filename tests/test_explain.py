"""`ttviz explain`: one attempt of a run told step by step, recomputed through the one transfer API, and the same
text in the app's failure panel."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from ttviz import cli
from ttviz.assets import default_eval_tasks, default_library, default_tasks_dir
from ttviz.engine.attempt import AttemptIdentity, run_attempt
from ttviz.engine.context import attempt_context, open_run
from ttviz.engine.explain import (
    explain_attempt,
    explain_step,
    recompute,
    same_as_stored,
    step_events,
    step_markdown,
)
from ttviz.engine.presets import Policy
from ttviz.engine.records import AttemptRecord, eval_key
from ttviz.engine.rundir import file_digest
from ttviz.library import Library, load_library, save_library
from ttviz.sim import RopeWorld
from ttviz.tasks import load_tasks

TASK = 4


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, AttemptRecord, Library]:
    """A run directory holding one two-step rope-aware evaluation attempt on the shipped eval state TASK."""
    return _run_dir(
        tmp_path_factory.mktemp("explain"), Policy(registration="rope", originals_only=True, cell_weights="uniform"), 2
    )


def _run_dir(root: Path, policy: Policy, max_steps: int) -> tuple[Path, AttemptRecord, Library]:
    full = load_library(default_library())
    library = Library(full.entries[:12], full.demos[:4], full.meta)
    save_library(library, root / "lib")
    eval_file = default_eval_tasks()
    key = eval_key("baseline", None, None, TASK)
    identity = AttemptIdentity(key, "eval", "baseline", None, None, TASK, "eval", TASK)
    nodes = load_tasks(eval_file).initial_nodes[TASK]
    record = run_attempt(RopeWorld(), library, nodes, policy, (0, 1, 0, TASK), identity=identity, max_steps=max_steps)
    out = root / "run"
    out.mkdir()
    config = {"library_digest": file_digest(root / "lib"), "tasks": {eval_file.name: file_digest(eval_file)}}
    (out / "config.json").write_text(json.dumps(config))
    (out / "inputs.json").write_text(json.dumps({"library": str(root / "lib"), "tasks_dir": str(default_tasks_dir())}))
    (out / "results.jsonl").write_text(record.to_line() + "\n")
    return out, AttemptRecord.from_json(json.loads(record.to_line()), "results.jsonl"), library


def test_explain_json_recomputes_every_step_from_the_record(run, capsys) -> None:
    out, record, _ = run
    assert cli.main(["explain", "--run", str(out), record.key, "--json"]) == 0
    story = json.loads(capsys.readouterr().out)
    assert story["key"] == record.key and story["knot"] == record.success
    assert len(story["steps"]) == len(record.steps)
    for got, step in zip(story["steps"], record.steps, strict=True):
        assert got["matches_record"] is True
        assert (got["stage_before"], got["stage_after"]) == (step.stage_before, step.stage_after)
        assert got["stage_before"] in ("straight", "loop", "tucked", "knot")
        assert got["chosen"] == {
            "entry": step.chosen,
            "stage": step.chosen_stage,
            "original": True,
            "lineage": [step.chosen],
            "witness": step.witness,
            "probability": step.probability,
            "n_candidates": step.n_candidates,
        }
        assert got["wrong_stage"] == (step.chosen_stage != step.stage_before)
        costs = [c for _, c in step.top]
        assert [c["cost"] for c in got["candidates"]] == costs
        assert [c["margin"] for c in got["candidates"]] == [c - costs[0] for c in costs]  # greedy: the cheapest won
        assert got["registration"] == {
            "method": "rope",
            "cost": step.reg_cost,
            "bending_f": step.bending_f,
            "bending_g": step.bending_g,
        }
        # The simulator's clock, as the app shows it.
        assert [e["time"] for e in got["events"]] == sorted(e.time for e in (*step.grasps, *step.slips))
        assert got["knot"] == step.knot


def test_explain_recomputes_a_cell_weighted_step_from_its_counts(tmp_path, capsys) -> None:
    policy = Policy(originals_only=True, cell_weights="samples")
    out, record, _ = _run_dir(tmp_path, policy, 1)
    assert record.policy.cell_weights == "samples"
    assert cli.main(["explain", "--run", str(out), record.key, "--json"]) == 0
    story = json.loads(capsys.readouterr().out)
    assert [s["matches_record"] for s in story["steps"]] == [True] * len(record.steps)


def test_explain_text_is_the_failure_panels_text(run, capsys) -> None:
    from ttviz.app.draw_failures import step_text

    out, record, library = run
    assert cli.main(["explain", "--run", str(out), record.key]) == 0
    text = capsys.readouterr().out
    # The trajectories explain compares: recomputed in full precision (the stored ones are float32 rotations as
    # quaternions, which do not pass through the codec unchanged a second time).
    recomputed = recompute(attempt_context(open_run(out), record.key))
    for k in range(len(record.steps)):
        panel = step_text(record, k, library=library, recomputed=recomputed[k])
        assert panel in text and f"step {k} of {len(record.steps)}" in panel
    assert "recomputed: matches the record" in text and "events (simulator clock)" in text


def test_a_wrong_stage_choice_and_a_differing_trajectory_are_flagged(run) -> None:
    _, record, library = run
    step = record.steps[0]
    other = "knot" if step.stage_before != "knot" else "straight"
    wrong = replace(record, steps=(replace(step, chosen_stage=other), *record.steps[1:]))
    shifted = replace(step.trajectory.left, T_world_tool=step.trajectory.left.T_world_tool.copy())
    shifted.T_world_tool[0, 0, 3] += 1e-3
    moved = replace(step.trajectory, left=shifted)
    story = explain_step(wrong, 0, library=library, recomputed=moved)
    assert story.wrong_stage is True and story.matches_record is False
    text = step_markdown(story, len(record.steps))
    assert f"**wrong stage**: chose a {other} state for a {step.stage_before} rope" in text
    assert "**differs** from the record" in text
    assert not same_as_stored(moved, step.trajectory) and same_as_stored(step.trajectory, step.trajectory)
    # Records from before stages were kept: nothing flagged, said so.
    old = replace(record, steps=tuple(replace(s, stage_before=None, stage_after=None, chosen_stage=None)
                                      for s in record.steps))  # fmt: skip
    assert explain_step(old, 0).wrong_stage is None and "stages not recorded" in step_markdown(explain_step(old, 0), 1)
    # A replay that stopped early leaves the later steps unmatched.
    partial = explain_attempt(record, library=library, recomputed=(step.trajectory,))
    assert [s.matches_record for s in partial.steps] == [True] + [False] * (len(record.steps) - 1)
    assert step_events(step) == tuple(sorted(step_events(step), key=lambda e: e.time))


def test_explain_names_an_unknown_key(run, capsys) -> None:
    out, _, _ = run
    assert cli.main(["explain", "--run", str(out), "eval/baseline/e9999"]) == 2
    assert "no attempt 'eval/baseline/e9999'" in capsys.readouterr().err
