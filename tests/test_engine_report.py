"""`ttviz report`: the paired comparison, step origins and library growth on hand-made records."""

from __future__ import annotations

import numpy as np
import pytest

from ttviz import cli
from ttviz.engine.report import is_derived, load_reading, read_run, stage_table, to_markdown
from ttviz.errors import InvalidInputError


def _rec(phase, variant, set_index, snapshot, index, success, steps, outcome=None):
    return {
        "phase": phase,
        "variant": variant,
        "set": set_index,
        "snapshot": snapshot,
        "index": index,
        "success": success,
        "outcome": outcome or ("knot" if success else "no_knot"),
        "steps": [{"chosen": c, "status": st, "knot": k} for c, st, k in steps],
    }


ORIG, DERIVED = "demo01.step0", "train/iterated/set00/a0003/s0"


def _records():
    base = [_rec("eval", "baseline", None, None, i, s, [(ORIG, "ok", s)]) for i, s in enumerate([1, 1, 0, 0, 0])]
    boot = [
        _rec("eval", "iterated", 0, 120, 0, True, [(DERIVED, "ok", True)]),  # both
        _rec("eval", "iterated", 0, 120, 1, False, [(DERIVED, "sim_fault", False)], "sim_fault"),  # only baseline
        _rec("eval", "iterated", 0, 120, 2, True, [(ORIG, "ok", False), (DERIVED, "ok", True)]),  # only boot
        _rec("eval", "iterated", 0, 120, 3, True, [(DERIVED, "ok", True)]),  # only boot
        _rec("eval", "iterated", 0, 120, 4, False, [(ORIG, "invalid_transfer", False)], "invalid_transfer"),
    ]
    train = [
        _rec("train", "iterated", 0, None, 0, True, [(ORIG, "ok", False), (ORIG, "sim_fault", False), (ORIG, "ok", 1)]),
        _rec("train", "iterated", 0, None, 1, False, [(ORIG, "ok", False)]),
        _rec("train", "iterated", 0, None, 2, True, [(DERIVED, "ok", True)]),
    ]
    return base + boot[::-1] + train  # any order


def test_reading_pairs_states_counts_origins_and_growth():
    reading = read_run(_records())
    assert (reading.baseline_n, reading.baseline_successes) == (5, 2)
    (g,) = reading.groups
    assert (g.variant, g.set_index, g.snapshot, g.n, g.successes) == ("iterated", 0, 120, 5, 3)
    assert (g.paired.both, g.paired.only_baseline, g.paired.only_variant, g.paired.neither) == (1, 1, 2, 1)
    assert g.paired.difference == pytest.approx(0.2)
    assert g.paired.p_value == pytest.approx(1.0)  # 2 of 3 discordant: no evidence
    assert g.origins.steps == {"original": 2, "derived": 4}
    assert g.origins.statuses["derived"] == {"ok": 3, "sim_fault": 1, "invalid_transfer": 0}
    assert g.origins.knots == {"original": 0, "derived": 3}
    assert g.first_step_derived == (3, 2)
    (t,) = reading.training
    assert (t.attempts, t.successes, t.entries_added) == (3, 2, 3)  # the faulted step adds nothing


def test_mcnemar_exact_on_a_lopsided_split():
    base = [_rec("eval", "baseline", None, None, i, False, [(ORIG, "ok", False)]) for i in range(10)]
    boot = [_rec("eval", "ucb", 1, 60, i, True, [(DERIVED, "ok", True)]) for i in range(10)]
    (g,) = read_run(base + boot).groups
    assert g.paired.only_variant == 10 and g.paired.p_value == pytest.approx(2 * 0.5**10)


def test_markdown_names_every_group_and_rate():
    text = to_markdown(read_run(_records()))
    assert "40.0 % [11.8, 76.9]" in text  # baseline 2 of 5, Wilson 95 %
    assert "| iterated | 0 | 120 | 60.0 % [23.1, 88.2] | 1 / 1 / 2 / 1 | +20.0 pts |" in text
    assert "4 of 6 (67 %)" in text


def test_derived_ids():
    assert is_derived(DERIVED) and not is_derived(ORIG)


def test_a_directory_without_results_is_refused(tmp_path):
    with pytest.raises(InvalidInputError, match=r"results\.jsonl not found"):
        load_reading(tmp_path)
    assert cli.main(["report", "--run", str(tmp_path)]) == 2


def _staged(outcome, stages):
    return {"outcome": outcome, "steps": [{"stages": dict(zip(("before", "chosen", "after"), st, strict=True))}
                                          for st in stages]}  # fmt: skip


def test_stage_table_locates_the_first_wrong_stage_choice():
    records = [
        _staged("knot", [("straight", "straight", "loop"), ("loop", "loop", "knot")]),
        _staged("knot", [("straight", "straight", "loop"), ("loop", "loop", "knot")]),
        _staged(
            "no_knot", [("straight", "straight", "loop"), ("loop", "knot", "tucked"), ("tucked", "knot", "tucked")]
        ),
        _staged("sim_fault", [("straight", "straight", "straight")]),
        {"outcome": "no_knot", "steps": [{"chosen": ORIG}]},  # written before stages were kept
    ]
    t = stage_table(records)
    assert t.sequences == {
        "straight loop": {"knot": 2},
        "straight": {"sim_fault": 1},
        "straight knot knot": {"no_knot": 1},
    }
    assert t.failures_first_wrong_stage == {"step 1: loop rope, knot entry": 1, "none": 1}
    assert t.steps["step 1: loop rope, loop entry"] == {"n": 2, "after": {"knot": 2}}
    assert t.steps["step 0: straight rope, straight entry"] == {"n": 4, "after": {"loop": 3, "straight": 1}}
    assert t.unstaged == 1
    reading = read_run([{**_rec("eval", "baseline", None, None, i, r["outcome"] == "knot", []), **r}
                        for i, r in enumerate(records)])  # fmt: skip
    text = to_markdown(reading)
    assert "| baseline | straight loop: knot 2; straight: sim_fault 1; straight knot knot: no_knot 1 (1 records" in text
    assert "step 1: loop rope, knot entry (1); none (1) |" in text


def test_paired_gain_is_the_mean_over_states_of_the_sets_mean_minus_the_baseline():
    from ttviz.engine.summary import Z95, paired_gain

    def recs(outcomes):
        return [{"index": i, "success": bool(o)} for i, o in enumerate(outcomes)]

    base = recs([0, 0, 1, 1])
    sets = [recs([1, 0, 1, 0]), [*recs([1, 1, 1]), {"index": 5, "success": True}]]  # state 3 missing from set 1
    g = paired_gain(base, sets)
    d = np.array([1.0, 0.5, 0.0])  # states 0, 1, 2: (1+1)/2-0, (0+1)/2-0, (1+1)/2-1
    half = Z95 * d.std(ddof=1) / np.sqrt(3)
    assert g["n"] == 3 and g["mean"] == pytest.approx(0.5)
    assert g["ci95"] == pytest.approx([0.5 - half, 0.5 + half])
    assert paired_gain(base, [])["n"] == 0
