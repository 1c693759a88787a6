"""Steps shared between one state's attempts against nested libraries (`StepMemo`): every record equals the plain
attempt's, only new entries are scored, and only steps whose choice changed are executed again."""

from __future__ import annotations

import itertools
import json
from dataclasses import replace

import numpy as np
import pytest

from ttviz import assets
from ttviz.engine import attempt as attempt_module
from ttviz.engine.attempt import AttemptIdentity, StepMemo, run_attempt
from ttviz.engine.presets import VARIANTS, Preset
from ttviz.engine.records import comparable
from ttviz.engine.runner import run_experiment, task_file
from ttviz.errors import InvalidInputError
from ttviz.library import Library, load_library
from ttviz.tasks import load_tasks

pytestmark = pytest.mark.slow
POLICY = VARIANTS["iterated"].greedy()


@pytest.fixture(scope="module")
def inputs():
    from ttviz.sim import RopeWorld

    library = load_library(assets.default_library())
    # Nested libraries, as a training set's snapshots are: each extends the one before (whole demonstrations).
    nested = []
    for k in (12, 24, len(library.demos)):
        ids = {i for d in library.demos[:k] for i in d.entry_ids}
        nested.append(Library(tuple(e for e in library.entries if e.id in ids), library.demos[:k], library.meta))
    assert all(a.entries == b.entries[: len(a)] for a, b in itertools.pairwise(nested))
    world = RopeWorld()
    return world, world.get_state(), nested, load_tasks(task_file(assets.default_tasks_dir(), "eval"))


def _run(inputs, library: Library, index: int, memo: StepMemo | None):
    world, pristine, _, tasks = inputs
    world.set_state(pristine)
    ident = AttemptIdentity(f"eval/iterated/e{index:04d}", "eval", "iterated", 0, None, index, "eval", index)
    return run_attempt(
        world, library, tasks.initial_nodes[index], POLICY, (0, 1, 0, index), identity=ident, max_steps=3, memo=memo
    )


def test_shared_steps_give_the_plain_records_scoring_and_executing_only_what_changed(inputs, monkeypatch):
    _, _, nested, _ = inputs
    scored: list[int] = []
    step_costs = attempt_module.step_costs

    def counting(table, observed, **kw):
        scored.append(len(table) if kw.get("entries") is None else len(kw["entries"]))
        return step_costs(table, observed, **kw)

    plain = {(i, len(lib)): _run(inputs, lib, i, None) for i in (3, 7) for lib in nested}
    monkeypatch.setattr(attempt_module, "step_costs", counting)
    reused = 0
    for i in (3, 7):
        memo, before = StepMemo(), 0
        for lib in nested:
            scored.clear()
            got, want = _run(inputs, lib, i, memo), plain[(i, len(lib))]
            assert scored[0] == len(lib) - before  # the first step scores only the entries new to this library
            before = len(lib)
            assert comparable(json.loads(got.to_line())) == comparable(json.loads(want.to_line()))
            for a, b in zip(got.payload, want.payload, strict=True):
                np.testing.assert_array_equal(a.cloud, b.cloud)
                np.testing.assert_array_equal(a.nodes, b.nodes)
                np.testing.assert_array_equal(a.cell_counts, b.cell_counts)
            reused += sum(t["reused"] for t in got.timing["steps"])
        assert memo.nodes[()].costs.keys() == {e.id for e in nested[-1].entries}
    assert reused > 0, "no step was shared: the test's states no longer exercise the memo"


def test_a_memo_refuses_attempts_it_cannot_share(inputs):
    _, _, nested, tasks = inputs
    nodes = tasks.initial_nodes[3]
    ident = AttemptIdentity("eval/x/e0003", "eval", "x", 0, None, 3, "eval", 3)
    with pytest.raises(InvalidInputError, match="memo: shared steps need a greedy policy"):
        run_attempt(None, nested[0], nodes, VARIANTS["softmax"], (0, 1, 0, 3), identity=ident, memo=StepMemo())
    # what an evaluation task asks before it shares (else each attempt runs on its own)
    assert StepMemo.shares(POLICY) and not StepMemo.shares(replace(POLICY, shortlist=8))
    assert not StepMemo.shares(VARIANTS["softmax"])
    memo = StepMemo()
    memo.bind(nested[0], nodes, POLICY, (0, 1, 0, 3), 3, shared=True, stats=None)
    memo.bind(nested[2], nodes, POLICY, (0, 1, 0, 3), 3, shared=True, stats=None)
    memo.bind(nested[1], nodes, POLICY, (0, 1, 0, 3), 3, shared=True, stats=None)  # a prefix of what it saw
    with pytest.raises(InvalidInputError, match="another initial state, policy, seed or max_steps"):
        memo.bind(nested[1], nodes, POLICY, (0, 1, 0, 4), 3, shared=True, stats=None)
    with pytest.raises(InvalidInputError, match="another initial state, policy, seed or max_steps"):
        memo.bind(nested[1], nodes, replace(POLICY, cost_weights="uniform"), (0, 1, 0, 3), 3, shared=True, stats=None)
    shuffled = Library(nested[1].entries[::-1], nested[1].demos, nested[1].meta)
    with pytest.raises(InvalidInputError, match="neither extend nor begin"):
        memo.bind(shuffled, nodes, POLICY, (0, 1, 0, 3), 3, shared=True, stats=None)


def test_a_runs_snapshot_evaluations_are_those_of_plain_attempts(tmp_path, capsys):
    from ttviz.bench.snapshots import BenchSnapshotsConfig, main

    preset = Preset("two", n_sets=1, n_burn_in=1, snapshots=(1, 2), n_eval=2, variants=("iterated",), max_steps=2,
                    rrd="none", eval_chunk=2)  # fmt: skip
    out = tmp_path / "run"
    run_experiment(
        preset, out=out, workers=1, seed=2, library_path=assets.default_library(), tasks_dir=assets.default_tasks_dir(),
        progress=False,
    )  # fmt: skip
    assert main(BenchSnapshotsConfig(out, start=0, n=2)) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["snapshots"].keys() == {"1", "2"} and got["attempts"] == 4
    assert got["records_differ"] == 0 and (got["stored_checked"], got["stored_differ"]) == (4, 0)
    with pytest.raises(InvalidInputError, match="holds no snapshots"):
        main(BenchSnapshotsConfig(out, set_index=3))
