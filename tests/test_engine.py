"""Engine logic on hand-made inputs: policies, records, library growth and burn-in, deltas, run-directory I/O,
summary and Fig. 3 (no simulator; the end-to-end runs are in test_engine_runner.py)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from ttviz import assets
from ttviz.codec import trajectory_from_packed
from ttviz.engine import work
from ttviz.engine.library_growth import (
    count_choices,
    derived_entries,
    load_delta,
    save_delta,
    snapshot_after,
    stats_array,
    update_stats,
)
from ttviz.engine.policies import EntryStats, choose
from ttviz.engine.presets import BASELINE, PRESETS, VARIANTS, Policy, Preset
from ttviz.engine.records import (
    AttemptIdentity,
    AttemptRecord,
    StepPayload,
    StepRecord,
    comparable,
    train_key,
)
from ttviz.engine.rundir import ResultsWriter, RunDir, check_or_write_config, read_results
from ttviz.engine.summary import outcome_stats, summarise, wilson
from ttviz.errors import FileFormatError, InvalidInputError
from ttviz.geometry import make_pose, rot_z
from ttviz.library import Library, LibraryEntry, load_library
from ttviz.sim.types import GraspEvent, SlipEvent
from ttviz.trajectory import GripperTrajectory, Trajectory


def _traj(rng: np.random.Generator, n: int = 6) -> Trajectory:
    def gripper() -> GripperTrajectory:
        T = np.stack([make_pose(rot_z(rng.uniform(-3, 3)), rng.uniform(-0.3, 0.3, 3)) for _ in range(n)])
        return GripperTrajectory(T, np.r_[np.ones(n // 2), np.zeros(n - n // 2)])

    return Trajectory(gripper(), gripper(), np.full(n, 0.2))


def _entry(eid: str, rng: np.random.Generator, *, parent: str | None = None, root: str | None = None) -> LibraryEntry:
    return LibraryEntry(eid, 0, parent, root or eid, rng.normal(size=(20, 3)), rng.normal(size=(51, 3)), _traj(rng))


def _library(rng: np.random.Generator) -> Library:
    return Library((_entry("A", rng), _entry("B", rng)))


def _step(
    k: int,
    chosen: str,
    rng: np.random.Generator,
    *,
    status: str = "ok",
    knot: bool = False,
    fault: str | None = None,
    slips: int = 0,
) -> StepRecord:
    grasps = (GraspEvent("left", 2, 1.5, "grasp", 7),) + (
        (GraspEvent("right", 3, 2.0, "misgrasp", None),) if k == 1 else ()
    )
    return StepRecord(
        step=k, chosen=chosen, witness=chosen, probability=1.0, n_candidates=2, top=((chosen, 0.5), ("B", np.inf)),
        transfer="iterated", reg_cost=0.5, bending_f=0.1, bending_g=0.2, trajectory=_traj(rng), status=status,
        fault=fault if fault or status != "sim_fault" else "overstretch", detail=None if status == "ok" else "boom",
        grasps=grasps, slips=tuple(SlipEvent("left", 4, 2.5 + j, 1, 6 - j, 4.5) for j in range(slips)), knot=knot,
        sim_time=3.0, n_cloud=20,
    )  # fmt: skip


def _record(key_index: int, steps: tuple[StepRecord, ...], rng: np.random.Generator, *, success: bool) -> AttemptRecord:
    payload = tuple(
        StepPayload(rng.normal(size=(20, 3)), rng.normal(size=(51, 3)), None, cell_counts=rng.integers(1, 9, 20))
        for _ in steps
    )
    return AttemptRecord(
        identity=AttemptIdentity(train_key("iterated", 0, key_index), "train", "iterated", 0, None, key_index,
                                 "train_00", key_index, burn_in=False),
        seed=(0, 0, 0, key_index), library_size=2, max_steps=5, policy=Policy(), success=success, steps=steps,
        timing={"total": 1.0}, payload=payload,
    )  # fmt: skip


# ------------------------------------------------------------------------------------------------ policies
ROOTS = np.array([0, 1, 0, 1])  # A, B originals; A1 (root A), B1 (root B)
ORIG = np.array([True, True, False, False])


def test_nn_picks_argmin_and_breaks_ties_by_index():
    rng = np.random.default_rng(0)
    c = choose(np.array([5.0, 3.0, 1.0, 4.0]), roots=ROOTS, is_original=ORIG, policy=Policy(), rng=rng)
    assert (c.index, c.witness) == (2, 2)
    c = choose(np.array([2.0, 1.0, 1.0, 1.0]), roots=ROOTS, is_original=ORIG, policy=Policy(), rng=rng)
    assert c.index == 1
    c = choose(np.array([5.0, np.nan, 1.0, 4.0]), roots=ROOTS, is_original=ORIG, policy=Policy(), rng=rng)
    assert c.index == 2


def test_burn_in_and_baseline_select_originals_only():
    rng = np.random.default_rng(0)
    costs = np.array([5.0, 3.0, 1.0, 0.5])
    assert choose(costs, roots=ROOTS, is_original=ORIG, policy=VARIANTS["ucb"].burn_in(), rng=rng).index == 1
    assert choose(costs, roots=ROOTS, is_original=ORIG, policy=Policy(originals_only=True), rng=rng).index == 1


def test_eq2_transfers_the_root_of_the_best_state():
    rng = np.random.default_rng(0)
    costs = np.array([5.0, 3.0, 1.0, 4.0])
    c = choose(costs, roots=ROOTS, is_original=ORIG, policy=VARIANTS["eq2"], rng=rng)
    assert (c.index, c.witness, c.n_candidates) == (0, 2, 2)
    # Greedy Eq. (2) and selection_only pick the same root: argmin over entries then its root.
    nn = choose(costs, roots=ROOTS, is_original=ORIG, policy=VARIANTS["selection_only"], rng=rng)
    assert ROOTS[nn.index] == c.index


def test_softmax_is_deterministic_under_a_seed_and_follows_its_probabilities():
    costs = np.array([1.0, 1.1, 1.5, 3.0])
    pol = replace(VARIANTS["softmax"], temperature=0.2, top_k=3)
    picks = [
        [choose(costs, roots=ROOTS, is_original=ORIG, policy=pol, rng=rng).index for _ in range(400)]
        for rng in (np.random.default_rng(7), np.random.default_rng(7))
    ]
    assert picks[0] == picks[1]
    freq = np.bincount(picks[0], minlength=4) / 400
    rel = costs[:3] / costs[0]
    p = np.exp(-(rel - 1) / 0.2)
    p /= p.sum()
    assert freq[3] == 0  # outside top_k
    np.testing.assert_allclose(freq[:3], p, atol=0.07)
    c = choose(costs, roots=ROOTS, is_original=ORIG, policy=pol, rng=np.random.default_rng(1))
    assert c.probability == pytest.approx(p[c.index])
    cold = replace(pol, temperature=1e-6)
    assert {choose(costs, roots=ROOTS, is_original=ORIG, policy=cold, rng=np.random.default_rng(s)).index
            for s in range(20)} == {0}  # fmt: skip


def test_ucb_prefers_untried_near_ties_and_tried_winners():
    costs = np.array([1.0, 1.3, 3.0, 4.0])
    pol = VARIANTS["ucb"]
    rng = np.random.default_rng(0)
    # Entry 0 chosen 10 times, never in a success; entry 1 untried and 30 % dearer -> explore 1.
    stats = EntryStats(np.array([10.0, 0, 0, 0]), np.zeros(4))
    assert choose(costs, roots=ROOTS, is_original=ORIG, policy=pol, rng=rng, stats=stats).index == 1
    # Entry 0 a proven winner -> exploit it.
    stats = EntryStats(np.array([10.0, 0, 0, 0]), np.array([10.0, 0, 0, 0]))
    assert choose(costs, roots=ROOTS, is_original=ORIG, policy=pol, rng=rng, stats=stats).index == 0
    # No exploration bonus beats a much higher cost.
    far = np.array([1.0, 9.0, 9.0, 9.0])
    assert choose(far, roots=ROOTS, is_original=ORIG, policy=pol, rng=rng, stats=None).index == 0


def test_policy_inputs_are_checked():
    rng = np.random.default_rng(0)
    with pytest.raises(InvalidInputError, match="roots"):
        choose(np.ones(4), roots=np.array([0, 1, 2, 1]), is_original=ORIG, policy=Policy(), rng=rng)
    with pytest.raises(InvalidInputError, match="costs"):
        choose(np.ones(3), roots=ROOTS, is_original=ORIG, policy=Policy(), rng=rng)
    with pytest.raises(InvalidInputError, match="temperature"):
        Policy(temperature=0.0)
    with pytest.raises(
        InvalidInputError, match=r"^cell_weights: expected one of \('uniform', 'samples', 'both'\), got 'c"
    ):
        Policy(cell_weights="count")  # type: ignore[arg-type]
    for weights in ("samples", "both"):
        for bad in ({"registration": "rope"}, {"registration": "known"}, {"grids": 2}):
            with pytest.raises(InvalidInputError, match=f'^cell_weights: "{weights}" needs registration "tps_rpm"'):
                Policy(cell_weights=weights, **bad)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------------ records
def test_record_json_round_trip_and_comparable():
    rng = np.random.default_rng(1)
    staged = replace(_step(1, "B", rng, knot=True), stage_before="loop", stage_after="knot", chosen_stage="loop")
    rec = _record(3, (_step(0, "A", rng, slips=2), staged), rng, success=True)
    line = rec.to_line()
    back = AttemptRecord.from_json(json.loads(line), "test")
    assert back == rec  # trajectories and timings are not compared
    assert back.identity == rec.identity and back.policy == Policy()
    assert back.steps[0].top[1] == ("B", np.inf)
    for a, b in zip(rec.steps, back.steps, strict=True):
        np.testing.assert_allclose(b.trajectory.left.T_world_tool, a.trajectory.left.T_world_tool, atol=2e-6)
        np.testing.assert_array_equal(b.trajectory.right.opening, a.trajectory.right.opening)
    assert "timing" not in comparable(json.loads(line))
    bad = json.loads(line)
    bad["steps"][0]["trajectory"]["left"] = "!!"
    with pytest.raises(FileFormatError, match=r"steps\[0\]\.trajectory"):
        AttemptRecord.from_json(bad, "where")
    with pytest.raises(FileFormatError, match="positive 'n'"):
        trajectory_from_packed({}, "x")
    assert back.steps[0].slips == rec.steps[0].slips and back.steps[1].grasps == rec.steps[1].grasps
    assert back.steps[0].stage_before is None and "stages" not in json.loads(line)["steps"][0]  # older records
    older = json.loads(line)
    del older["policy"]["grids"], older["policy"]["stages"], older["policy"]["cost_grids"]  # before those fields
    del older["policy"]["cell_weights"], older["policy"]["cost_weights"], older["policy"]["stage_reader"]
    assert AttemptRecord.from_json(older, "old").policy == replace(
        Policy(),
        grids=1,
        stages=False,
        cost_grids=1,
        cell_weights="uniform",
        cost_weights="uniform",
    )  # without the stage rule no reader ran: today's default, so the policy equals today's of its variant
    stage_rule = json.loads(replace(rec, policy=Policy(stages=True)).to_line())
    del stage_rule["policy"]["stage_reader"]
    assert AttemptRecord.from_json(stage_rule, "old").policy.stage_reader == "fit"  # what the stage rule read with
    weighted = json.loads(replace(rec, policy=Policy(cell_weights="samples")).to_line())
    assert weighted["policy"]["cell_weights"] == "samples"
    assert AttemptRecord.from_json(weighted, "new").policy.cell_weights == "samples"
    assert (back.steps[1].stage_before, back.steps[1].stage_after, back.steps[1].chosen_stage) == (
        "loop",
        "knot",
        "loop",
    )
    with pytest.raises(InvalidInputError, match="stage_before, stage_after, chosen_stage"):
        replace(staged, chosen_stage=None)
    for path, value, match in (
        (("steps", 0, "status"), "sim_error", r"steps\[0\]: field 'status': expected one of"),
        (("steps", 0, "fault"), "overstretch", r"steps\[0\]: fault: expected one of .* exactly when"),
        (("steps", 0, "slips", 0, "gripper"), "middle", r"slips\[0\]: field 'gripper'"),
        (("outcome",), "no_knot", "field 'outcome': 'no_knot' disagrees with the steps \\('knot'\\)"),
        (("slips",), 5, "field 'slips'"),
        (("steps", 1, "stages", "after"), "tied", r"steps\[1\]: field 'stages.after': expected one of"),
        (("policy", "explore"), "greedy-ish", r"where: field 'policy.explore': expected one of"),
        (("policy", "top_k"), "5", r"where: field 'policy.top_k': expected int, got str"),
        (("policy", "cell_weights"), "count", r"where: field 'policy.cell_weights': expected one of"),
        (("seed",), [0, "1"], r"where: field 'seed': expected a list of non-negative integers"),
        (("steps", 0, "top", 0), ["a", "cheap"], r"steps\[0\]\.top\[0\]: expected \[entry id, cost or null\]"),
        (("steps", 0, "registration"), [], r"steps\[0\]: field 'registration': expected dict, got list"),
        (("set",), "0", r"where: field 'set': expected int or null, got str"),
    ):
        bad = json.loads(line)
        target = bad
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
        with pytest.raises(FileFormatError, match=match):
            AttemptRecord.from_json(bad, "where")


def test_outcomes_by_cause_on_hand_made_records():
    rng = np.random.default_rng(4)
    cases = [
        ((_step(0, "A", rng), _step(1, "B", rng, knot=True, slips=1)), True, "knot", None),
        ((_step(0, "A", rng), _step(1, "A", rng, slips=2)), False, "no_knot", None),
        ((_step(0, "A", rng), _step(1, "B", rng, status="sim_fault", fault="off_table")), False, "sim_fault",
         "off_table"),
        ((_step(0, "A", rng, status="sim_fault", fault="unstable"),), False, "sim_fault", "unstable"),
        ((_step(0, "A", rng), _step(1, "B", rng, status="invalid_transfer")), False, "invalid_transfer", None),
    ]  # fmt: skip
    records = [_record(i, steps, rng, success=ok) for i, (steps, ok, _, _) in enumerate(cases)]
    assert [(r.outcome, r.fault) for r in records] == [(o, f) for _, _, o, f in cases]
    assert [(r.misgrasps, r.slips) for r in records] == [(1, 1), (1, 2), (1, 0), (0, 0), (1, 0)]
    with pytest.raises(InvalidInputError, match="fault"):
        _step(0, "A", rng, status="invalid_transfer", fault="overstretch")
    stats = outcome_stats([r.to_json() for r in records])
    assert stats["outcomes"] == {"knot": 1, "no_knot": 1, "sim_fault": 2, "invalid_transfer": 1}
    assert stats["sim_faults"] == {"overstretch": 0, "off_table": 1, "unstable": 1}
    assert (stats["misgrasps"], stats["misgrasp_attempts"], stats["slips"], stats["slip_attempts"]) == (4, 4, 3, 2)
    assert stats["successes"] == 1 and stats["ci95"] == list(wilson(1, 5))


def test_old_format_records_and_run_directories_are_rejected_naming_the_version(tmp_path):
    rng = np.random.default_rng(5)
    old = _record(0, (_step(0, "A", rng),), rng, success=False).to_json()
    old["version"] = 1
    with pytest.raises(
        FileFormatError, match=r"^where: record version 1, this ttviz reads version 2 only \(version 1 predates"
    ):
        AttemptRecord.from_json(old, "where")
    run = RunDir(tmp_path / "run")
    run.root.mkdir()
    run.results.write_text(json.dumps(old) + "\n")
    with pytest.raises(FileFormatError, match="line 1: record version 1") as info:
        read_results(run)
    assert "\n" not in str(info.value)


# -------------------------------------------------------------------------------------------- library growth
def test_successful_attempts_add_every_executed_step_with_parent_and_root():
    rng = np.random.default_rng(2)
    lib = _library(rng)
    ok = _record(0, (_step(0, "A", rng), _step(1, "B", rng, status="sim_fault"), _step(2, "B", rng, knot=True)), rng,
                 success=True)  # fmt: skip
    new = derived_entries(lib, ok)
    assert [e.id for e in new] == [f"{ok.key}/s0", f"{ok.key}/s2"]  # the faulted step executed nothing
    assert [(e.parent, e.root) for e in new] == [("A", "A"), ("B", "B")]
    np.testing.assert_array_equal(new[0].cloud, ok.payload[0].cloud)
    np.testing.assert_array_equal(new[0].cell_counts, ok.payload[0].cell_counts)  # "both" weighs its cells later
    assert new[1].trajectory is ok.steps[2].trajectory  # exact executed trajectory, not the float32 copy
    lib2 = lib.with_entries(new)
    again = _record(1, (_step(0, new[1].id, rng, knot=True),), rng, success=True)
    (e,) = derived_entries(lib2, again)
    assert (e.parent, e.root, e.step) == (new[1].id, "B", 0)  # root stays the original
    assert derived_entries(lib, _record(2, (_step(0, "A", rng),), rng, success=False)) == ()


def test_progress_growth_keeps_only_the_steps_that_advanced_the_ropes_stage():
    rng = np.random.default_rng(6)
    lib = _library(rng)
    stages = [("straight", "straight"), ("straight", "loop"), ("loop", "loop"), ("loop", "straight"), ("loop", "knot")]
    steps = tuple(
        replace(_step(k, "A", rng, knot=after == "knot"), stage_before=before, stage_after=after, chosen_stage=before)
        for k, (before, after) in enumerate(stages)
    )
    record = _record(0, steps, rng, success=True)
    assert [e.id for e in derived_entries(lib, record)] == [f"{record.key}/s{k}" for k in range(5)]  # Alg. 1
    progress = replace(record, policy=VARIANTS["progress"])
    assert [e.id for e in derived_entries(lib, progress)] == [f"{record.key}/s1", f"{record.key}/s4"]
    # Along the demonstrations' path only: a step into or out of a tucked rope is a detour, however it ranks.
    detours = [("straight", "tucked"), ("tucked", "knot"), ("straight", "loop"), ("loop", "tucked"), ("loop", "knot")]
    detoured = tuple(
        replace(_step(k, "A", rng, knot=after == "knot"), stage_before=before, stage_after=after, chosen_stage=before)
        for k, (before, after) in enumerate(detours)
    )
    path = replace(_record(1, detoured, rng, success=True), policy=VARIANTS["stage_demonstrated"])
    assert [e.id for e in derived_entries(lib, path)] == [f"{path.key}/s2", f"{path.key}/s4"]
    assert [e.id for e in derived_entries(lib, replace(path, policy=VARIANTS["progress"]))] == [
        f"{path.key}/s{k}" for k in range(5)
    ]
    assert VARIANTS["progress"].burn_in().growth == "progress"  # burn-in successes grow the same way
    unstaged = replace(progress, steps=(replace(steps[0], stage_before=None, stage_after=None, chosen_stage=None),))
    with pytest.raises(InvalidInputError, match="stages before and after"):
        derived_entries(lib, replace(unstaged, payload=progress.payload[:1]))


def test_every_variant_is_a_name_the_cli_accepts():
    from typing import get_args

    from ttviz.engine.presets import VARIANT_NAMES, VariantName

    assert set(VARIANTS) == set(VARIANT_NAMES) == set(get_args(VariantName))  # `pooled` once missed the Literal
    assert VARIANTS["stage_progress"].stages and VARIANTS["stage_progress"].growth == "progress"
    assert VARIANTS["stage_demonstrated"].stages and VARIANTS["stage_demonstrated"].growth == "demonstrated"
    assert Preset("p", 1, 0, (1,), 1, ("stage_progress", "progress")).own_baselines == ("stage_progress",)


def test_stats_and_snapshot_schedule():
    rng = np.random.default_rng(3)
    lib = _library(rng)
    stats: dict[str, list[int]] = {}
    update_stats(stats, _record(0, (_step(0, "A", rng), _step(1, "A", rng)), rng, success=True))
    count_choices(stats, ["B"], False)
    s = stats_array(lib, stats)
    np.testing.assert_array_equal(s.chosen, [2, 1])
    np.testing.assert_array_equal(s.succeeded, [2, 0])
    p = PRESETS["paper"]
    due = [i for i in range(p.n_train) if snapshot_after(p.n_burn_in, p.snapshots, i) is not None]
    assert due == [79, 109, 139, 169]
    assert snapshot_after(p.n_burn_in, p.snapshots, 169) == 120


def test_training_loop_burn_in_selects_originals_but_adds_successes(monkeypatch, tmp_path):
    """execute_task's training loop: the policy, stats and growing library each attempt gets (run_attempt faked)."""
    rng = np.random.default_rng(4)
    lib = _library(rng)
    seen = []

    def fake_run_attempt(world, library, nodes, policy, seed, *, identity, stats, **kw):
        seen.append((identity.index, identity.burn_in, policy.originals_only, len(library), stats is not None, seed))
        chosen = library.entries[-1].id
        success = identity.index in (0, 2)
        return replace(_record(identity.index, (_step(0, chosen, rng, knot=success),), rng, success=success),
                       identity=identity)  # fmt: skip

    class Tasks:
        initial_nodes = np.zeros((5, 51, 3))

    monkeypatch.setattr(work, "run_attempt", fake_run_attempt)
    monkeypatch.setattr(work._STATE, "fresh_world", lambda: None)
    monkeypatch.setattr(work._STATE, "taskset", lambda path: Tasks())
    spec = work.RunSpec(seed=9, max_steps=5, record_fps=None, top_k_logged=3, n_burn_in=2)
    task = work.TrainTask("t", "ucb", 0, 0, 4, lib, {}, str(tmp_path / "train_00.npz"), spec)
    records = list(work.execute_task(task))
    assert [r.key for r in records] == [train_key("ucb", 0, i) for i in range(4)]
    assert [s[:5] for s in seen] == [
        (0, True, True, 2, False),  # burn-in: originals only, greedy
        (1, True, True, 3, False),  # the burn-in success was still added
        (2, False, False, 3, True),  # bootstrapping: all entries, ucb with stats
        (3, False, False, 4, True),
    ]
    assert seen[1][5] == work.train_seed(9, 0, 1) == (9, 0, 0, 1)


# ------------------------------------------------------------------------------------------------ deltas
def test_delta_round_trip_and_corrupt_delta(tmp_path):
    rng = np.random.default_rng(5)
    lib = _library(rng)
    corr = np.abs(rng.normal(size=(20, 20)))
    e = LibraryEntry("x/s0", 0, "A", "A", rng.normal(size=(20, 3)), rng.normal(size=(51, 3)), _traj(rng), corr)
    save_delta((e, replace(e, id="x/s1", corr_to_root=None)), tmp_path / "d.npz")
    back = load_delta(tmp_path / "d.npz")
    assert [b.id for b in back] == ["x/s0", "x/s1"]
    np.testing.assert_array_equal(back[0].corr_to_root, corr)
    np.testing.assert_array_equal(back[0].trajectory.left.T_world_tool, e.trajectory.left.T_world_tool)
    assert back[1].corr_to_root is None
    lib.with_entries(back)  # parents resolve
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(FileFormatError, match=r"bad\.npz"):
        load_delta(tmp_path / "bad.npz")


# ------------------------------------------------------------------------------------------------ run directory
def test_results_file_append_resume_and_corruption(tmp_path):
    rng = np.random.default_rng(6)
    run = RunDir(tmp_path / "run")
    w = ResultsWriter(run)
    recs = [_record(i, (_step(0, "A", rng),), rng, success=False) for i in range(3)]
    for r in recs:
        w.append(r.to_line())
    w.close()
    assert list(read_results(run)) == [r.key for r in recs]
    # An interrupted append (no trailing newline) is dropped and the file repaired.
    with open(run.results, "ab") as fh:
        fh.write(recs[0].to_line()[:50].encode())
    assert len(read_results(run)) == 3
    assert run.results.read_bytes().endswith(b"\n")
    # A corrupt line in the middle is an error naming file and line.
    lines = run.results.read_text().splitlines()
    lines[1] = lines[1][:-10]
    run.results.write_text("\n".join(lines) + "\n")
    with pytest.raises(FileFormatError, match=r"results.jsonl: line 2: not valid JSON"):
        read_results(run)
    # A record whose key does not match its fields.
    obj = json.loads(lines[0])
    obj["index"] = 7
    run.results.write_text(json.dumps(obj) + "\n")
    with pytest.raises(FileFormatError, match="line 1: record key"):
        read_results(run)
    run.results.write_text(lines[0] + "\n" + lines[0] + "\n")
    with pytest.raises(FileFormatError, match="duplicate"):
        read_results(run)


def test_config_mismatch_on_resume_is_rejected(tmp_path):
    run = RunDir(tmp_path / "run")
    check_or_write_config(run, {"seed": 1, "preset": {"n_sets": 1}})
    check_or_write_config(run, {"seed": 1, "preset": {"n_sets": 1}})  # same: fine
    with pytest.raises(InvalidInputError, match="field 'seed': 1 there, 2 now"):
        check_or_write_config(run, {"seed": 2, "preset": {"n_sets": 1}})
    run.config.write_text("{not json")
    with pytest.raises(FileFormatError, match=r"config\.json"):
        check_or_write_config(run, {"seed": 1})


# ------------------------------------------------------------------------------------------------ summary
def test_wilson_interval_known_values():
    lo, hi = wilson(5, 10)
    assert (round(lo, 4), round(hi, 4)) == (0.2366, 0.7634)
    assert wilson(0, 10)[0] == 0.0 and round(wilson(0, 10)[1], 4) == 0.2775
    assert wilson(0, 0) == (0.0, 1.0)


def _eval_json(variant, set_index, snap, index, success):
    return {"phase": "eval", "variant": variant, "set": set_index, "snapshot": snap, "index": index,
            "success": success, "outcome": "knot" if success else "no_knot", "fault": None,
            "misgrasps": int(not success), "slips": 0, "steps": [{"status": "ok"}]}  # fmt: skip


def test_summary_rates_mean_best_and_fig3(tmp_path):
    from ttviz.engine.fig3 import plot_fig3

    preset = Preset("t", n_sets=2, n_burn_in=1, snapshots=(1, 2), n_eval=4, variants=("iterated",))
    recs = [_eval_json("baseline", None, None, i, i < 2) for i in range(4)]
    wins = {(0, 1): 1, (0, 2): 2, (1, 1): 3, (1, 2): 4}
    for (s, snap), k in wins.items():
        recs += [_eval_json("iterated", s, snap, i, i < k) for i in range(4)]
    out = summarise(recs, preset, seed=0)
    assert out["baseline"]["rate"] == 0.5 and out["baseline"]["misgrasp_attempts"] == 2
    assert out["version"] == 2 and out["baseline"]["outcomes"] == {"knot": 2, "no_knot": 2, "sim_fault": 0,
                                                                   "invalid_transfer": 0}  # fmt: skip
    snap2 = out["variants"]["iterated"]["snapshots"]["2"]
    assert [p["rate"] for p in snap2["per_set"]] == [0.5, 1.0]
    assert snap2["mean"] == 0.75 and snap2["best"] == 1.0 and snap2["best_set"] == 1
    assert snap2["pooled"]["successes"] == 6 and snap2["std"] == pytest.approx(0.25)
    json.dumps(out, allow_nan=False)
    plot_fig3(out, tmp_path / "fig3.png")
    assert (tmp_path / "fig3.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_shipped_task_sets_cover_every_preset():
    from ttviz import assets
    from ttviz.tasks import load_tasks

    tasks_dir = assets.default_tasks_dir()
    n_eval = len(load_tasks(assets.task_file(tasks_dir, "eval")))
    for preset in PRESETS.values():
        assert preset.n_train == preset.n_burn_in + preset.snapshots[-1]
        assert preset.n_eval <= n_eval, preset.name
        for s in range(preset.n_sets):
            assert preset.n_train <= len(load_tasks(assets.task_file(tasks_dir, f"train_{s:02d}"))), preset.name
    # The paper's comparison needs the three transfer modes side by side.
    assert {"iterated", "warp_root", "selection_only"} <= set(PRESETS["paper"].variants)


def test_presets_reject_bad_sizes():
    with pytest.raises(InvalidInputError, match="variants"):
        Preset("x", 1, 1, (1,), 1, variants=("nope",))  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="snapshots"):
        Preset("x", 1, 1, (2, 1), 1, variants=("iterated",))


# ------------------------------------------------------------------------------------------------ transfer
def test_transfer_variants_on_real_registration():
    from ttviz.engine.transfer import transfer
    from ttviz.registration import EXECUTION, tps_rpm_bij

    rng = np.random.default_rng(8)
    s = np.linspace(0, 1, 30)
    x = np.stack([s - 0.5, 0.1 * np.sin(3 * s), np.zeros_like(s)], axis=1)
    y = x + np.stack([0.05 * s, 0.03 * s**2, np.zeros_like(s)], axis=1) + rng.normal(scale=1e-3, size=x.shape)
    z = x + np.array([0.08, -0.04, 0.0])
    root = LibraryEntry("R", 0, None, "R", x, x, _traj(rng))
    reg = tps_rpm_bij(x, y, settings=EXECUTION)
    derived_traj = Trajectory(*(GripperTrajectory(g.T_world_tool + 0, g.opening) for g in (root.trajectory.left,
                                root.trajectory.right)), root.trajectory.speed)  # fmt: skip
    child = LibraryEntry("C", 0, "R", "R", y, y, derived_traj, reg.corr / reg.corr.sum(axis=1, keepdims=True))
    lib = Library((root, child))
    # From an original all three variants are the same fresh TPS-RPM root -> test.
    outs = [transfer(lib, root, z, mode=m) for m in ("iterated", "warp_root", "selection_only")]
    for o in outs[1:]:
        np.testing.assert_array_equal(o.trajectory.left.T_world_tool, outs[0].trajectory.left.T_world_tool)
    assert outs[0].corr_to_root is None and outs[1].corr_to_root.shape == (30, 30)
    # From a derived entry: selection_only transfers the root; warp_root composes and renormalises.
    sel = transfer(lib, child, z, mode="selection_only")
    assert sel.source == "R"
    np.testing.assert_array_equal(sel.trajectory.left.T_world_tool, outs[0].trajectory.left.T_world_tool)
    it = transfer(lib, child, z, mode="iterated")
    assert it.source == "C"
    wr = transfer(lib, child, z, mode="warp_root")
    assert wr.source == "R" and wr.corr_to_root.shape == (30, 30)
    np.testing.assert_allclose(wr.corr_to_root.sum(axis=1), 1.0)
    # The root's openings (timing) are kept whatever the variant.
    for t in (sel, it, wr):
        np.testing.assert_array_equal(t.trajectory.right.opening, root.trajectory.right.opening)
    # A pure translation test: every variant moves the tool positions by about that translation.
    for t in (sel, it, wr):
        shift = t.trajectory.left.positions - root.trajectory.left.positions
        np.testing.assert_allclose(shift.mean(axis=0), [0.08, -0.04, 0.0], atol=0.03)
    with pytest.raises(InvalidInputError, match="corr_to_root"):
        transfer(Library((root, replace(child, corr_to_root=None))), replace(child, corr_to_root=None), z,
                 mode="warp_root")  # fmt: skip


def test_allowed_restricts_the_candidates_unless_it_leaves_none():
    costs = np.array([0.1, 0.2, 0.3, 0.4])
    roots, rng = np.arange(4), np.random.default_rng(0)

    def pick(allowed, *, is_original=None, roots=roots):
        originals = np.ones(4, dtype=bool) if is_original is None else is_original
        return choose(costs, roots=roots, is_original=originals, policy=BASELINE, rng=rng, allowed=allowed).index

    assert pick(None) == 0 and pick(np.array([False, False, True, True])) == 2
    assert pick(np.zeros(4, dtype=bool)) == 0  # nothing allowed: every entry competes
    half = np.array([True, True, False, False])
    # Allowed only outside the originals (the baseline's candidates): the originals compete.
    assert pick(~half, is_original=half, roots=np.array([0, 1, 0, 1])) == 0
    with pytest.raises(InvalidInputError, match=r"allowed: expected a \(4,\) bool array"):
        pick(np.ones(3, dtype=bool))


def test_cloud_stage_reads_the_library_states():
    from ttviz.engine.attempt import cloud_stage
    from ttviz.sim import RopeConfig

    library = load_library(assets.default_library())
    read = [(e.step, cloud_stage(e.cloud, RopeConfig(), reader="fit")) for e in library.entries[:12]]
    assert read == [(k % 3, ("straight", "loop", None)[k % 3]) for k in range(12)]  # a knot's tangle: no rope fits
    # The traced curve reads every straight and looped state of the library (the walked fit misses one loop).
    before_the_tuck = [e for e in library.entries if e.step < 2]
    read = [cloud_stage(e.cloud, RopeConfig(), reader="order") for e in before_the_tuck]
    assert read == [("straight", "loop")[e.step] for e in before_the_tuck]
    assert cloud_stage(np.zeros((3, 3)), RopeConfig(), reader="order") is None  # too few points for a rope
    with pytest.raises(InvalidInputError, match=r"^stage_reader: expected one of \('order', 'fit'\), got 'walk'"):
        Policy(stages=True, stage_reader="walk")  # type: ignore[arg-type]
