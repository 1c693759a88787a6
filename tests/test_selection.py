"""The selection short list: a coarse first pass, then exact TPS-RPM on the kept entries, pinned to exhaustive."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from ttviz.assets import default_eval_tasks, default_library
from ttviz.engine.policies import candidate_mask, choose, shortlist
from ttviz.engine.presets import VARIANTS, Policy
from ttviz.engine.records import AttemptRecord
from ttviz.engine.selection import cost_counts, prepare_selection, step_costs
from ttviz.engine.transfer import selection_costs
from ttviz.errors import InvalidInputError
from ttviz.library import Library, load_library
from ttviz.registration import SELECTION, registration_costs
from ttviz.registration.shortlist import COARSE, coarse_costs, prepare_coarse, subsample
from ttviz.sim import RopeWorld
from ttviz.tasks import load_tasks


@pytest.fixture(scope="module")
def real() -> tuple[list[np.ndarray], np.ndarray, np.ndarray, list[np.ndarray]]:
    """(the shipped library's clouds, roots, is_original, observations of evaluation states 0-5 on 2 x 2 voxel
    grids, the test cloud first)."""
    library = load_library(default_library())
    index = {e.id: i for i, e in enumerate(library.entries)}
    roots = np.array([index[e.root] for e in library.entries])
    is_original = np.array([e.is_original for e in library.entries])
    world = RopeWorld()
    queries = []
    for nodes in load_tasks(default_eval_tasks()).initial_nodes[:6]:
        world.reset(nodes)
        world.move_grippers_away()
        queries.append(world.observe_grids(np.random.default_rng(len(queries)), 2))
    world.close()
    return [e.cloud for e in library.entries], roots, is_original, queries


def test_scoring_some_entries_gives_their_costs_of_the_full_call_bit_for_bit(real) -> None:
    clouds, _, _, observed = real
    clouds, queries = clouds[:14], [o[0] for o in observed]
    picked = np.array([9, 2, 13, 5, 6])
    for settings in (SELECTION, replace(SELECTION, precision="float64")):
        for workers in (1, 2):
            full = registration_costs(clouds, queries[0], settings, workers=workers)
            part = registration_costs(clouds, queries[0], settings, workers=workers, entries=picked)
            np.testing.assert_array_equal(part, full[picked])
    with pytest.raises(InvalidInputError, match="entries: expected a non-empty"):
        registration_costs(clouds, queries[0], entries=np.array([14]))


def test_subsample_is_deterministic_spread_and_in_cloud_order() -> None:
    t = np.linspace(0.0, 1.0, 200)
    cloud = np.stack([t, np.sin(6 * t), 0.1 * t**2], axis=1)
    small = subsample(cloud, 24)
    assert small.shape == (24, 3) and np.array_equal(small, subsample(cloud.copy(), 24))
    rows = [int(np.flatnonzero((cloud == p).all(axis=1))[0]) for p in small]
    assert rows == sorted(rows) and rows[0] == 0 and rows[-1] == 199  # both ends of the curve, in order
    gaps = np.linalg.norm(cloud[:, None] - small[None], axis=2).min(axis=1)
    assert gaps.max() < 0.2  # spread along the curve (≈ 4 long): every point near a kept one
    assert subsample(cloud[:10], 24).shape == (10, 3)
    with pytest.raises(InvalidInputError, match="points: expected an integer >= 4"):
        subsample(cloud, 3)


def test_coarse_costs_compiled_follow_the_numpy_reference(real) -> None:
    clouds, _, _, observed = real
    queries = [o[0] for o in observed]
    picked = np.array([0, 9, 18])
    fast = coarse_costs(prepare_coarse(clouds[:24]), queries[1], entries=picked)
    numpy = replace(COARSE, precision="float64")
    reference = coarse_costs(prepare_coarse(clouds[:24], settings=numpy), queries[1], entries=picked, settings=numpy)
    np.testing.assert_allclose(fast, reference, rtol=1e-3)


def _table(n: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """(roots, is_original) of n entries: originals 0 and 1, entries 2.. derived alternately from them."""
    roots = np.array([0, 1] + [k % 2 for k in range(n - 2)])
    return roots, np.arange(n) < 2


def test_shortlist_keeps_the_cheapest_candidates_and_the_groups_choose_needs() -> None:
    roots, is_original = _table()
    cheap = np.array([5.0, 6.0, 1.0, 3.0, 2.0, 4.0, 0.5, 7.0])
    everyone = np.ones(8, dtype=bool)
    nn = Policy(shortlist=3)
    assert shortlist(cheap, roots=roots, mask=everyone, policy=nn).tolist() == [2, 4, 6]
    assert shortlist(cheap, roots=roots, mask=everyone, policy=replace(nn, shortlist=None)).tolist() == list(range(8))
    originals = candidate_mask(is_original, nn.burn_in(), None)
    assert shortlist(cheap, roots=roots, mask=originals, policy=nn).tolist() == [0, 1]  # fewer than 3: all of them
    # eq2 exploring over the top 2 roots: the cheap order 6, 2, 4 covers root 0 alone, so it reaches entry 3 (root 1)
    eq2 = Policy(selection="eq2", explore="softmax", top_k=2, shortlist=3)
    assert shortlist(cheap, roots=roots, mask=everyone, policy=eq2).tolist() == [2, 3, 4, 6]
    allowed = np.array([True, True, False, True, False, True, False, True])
    mask = candidate_mask(is_original, nn, allowed)
    assert shortlist(cheap, roots=roots, mask=mask, policy=nn).tolist() == [0, 3, 5]  # filtered first
    assert np.all(candidate_mask(is_original, nn, np.zeros(8, dtype=bool)))  # a mask leaving none is ignored


def test_policy_shortlist_is_checked_and_older_records_read_as_exhaustive() -> None:
    assert Policy().shortlist is None and all(p.shortlist is None for p in VARIANTS.values())  # exhaustive
    for bad in (0, -3, 2.5, True):
        with pytest.raises(InvalidInputError, match="shortlist: expected None or an integer >= 1"):
            Policy(shortlist=bad)
    record = AttemptRecord.from_json(_record_json(Policy(shortlist=32)), "r")
    assert record.policy.shortlist == 32
    older = _record_json(Policy(shortlist=32))
    del older["policy"]["shortlist"]
    assert AttemptRecord.from_json(older, "old").policy.shortlist is None
    older["policy"]["shortlist"] = None
    assert AttemptRecord.from_json(older, "old").policy.shortlist is None


def _record_json(policy: Policy) -> dict:
    from ttviz.engine.records import AttemptIdentity

    identity = AttemptIdentity("eval/baseline/s0000", "eval", "baseline", None, None, 0, "t", 0)
    record = AttemptRecord(identity, (0, 1), 108, 5, policy, False, (), {"total": 0.0, "steps": []})
    return json.loads(record.to_line())


@pytest.mark.parametrize("variant", ["iterated", "eq2", "ucb", "stage", "pooled"])
def test_short_list_choice_and_cost_equal_exhaustive_on_real_clouds(real, variant: str) -> None:
    clouds, roots, is_original, queries = real
    exhaustive = replace(VARIANTS[variant], cost_weights="uniform")  # the paper's cost: these queries keep no counts
    policy = replace(exhaustive, shortlist=32)
    table = prepare_selection(clouds, policy=policy)
    allowed = np.arange(len(clouds)) % 3 != 0 if policy.stages else None  # some stage mask
    args = {"roots": roots, "is_original": is_original, "allowed": allowed}
    for i, q in enumerate(queries):
        full = step_costs(table, q, policy=exhaustive, **args)
        np.testing.assert_array_equal(full, selection_costs(clouds, q, cost_grids=policy.cost_grids))  # as before
        fast = step_costs(table, q, policy=policy, **args)
        kept = np.isfinite(fast)
        assert kept.sum() >= policy.shortlist and np.array_equal(fast[kept], full[kept])
        if allowed is not None:
            assert not np.any(kept & ~allowed)
        want = choose(full, policy=exhaustive, rng=np.random.default_rng(i), **args)
        got = choose(fast, policy=policy, rng=np.random.default_rng(i), **args)
        assert got == want
        assert fast[got.witness] == full[want.witness]


def test_an_attempt_with_a_short_list_makes_the_exhaustive_choice(real) -> None:
    from conftest import ObserveOnly

    from ttviz.engine.attempt import run_attempt
    from ttviz.engine.records import AttemptIdentity

    library = load_library(default_library())
    nodes = load_tasks(default_eval_tasks()).initial_nodes[7]
    identity = AttemptIdentity("eval/baseline/s0007", "eval", "baseline", None, None, 7, "eval", 7)
    world = RopeWorld()
    records = [
        run_attempt(ObserveOnly(world), library, nodes, p, (0, 1, 0, 7), identity=identity, max_steps=1)
        for p in (Policy(), Policy(shortlist=32))
    ]
    world.close()
    exhaustive, fast = (r.steps[0] for r in records)
    assert fast.chosen == exhaustive.chosen and fast.reg_cost == exhaustive.reg_cost
    assert fast.top[0] == exhaustive.top[0] and fast.n_candidates == exhaustive.n_candidates == len(library)
    assert records[1].policy.shortlist == 32 and records[0].policy.shortlist is None


def test_bench_selection_reports_each_size_against_exhaustive(tmp_path, capsys) -> None:
    from ttviz.bench.selection import BenchSelectionConfig, main
    from ttviz.engine.library_growth import save_delta
    from ttviz.library import LibraryEntry

    library = load_library(default_library())
    for s, picks in (("set00", (0, 4, 8)), ("set01", (1, 5))):
        originals = [library.entries[i] for i in picks]
        entries = tuple(
            LibraryEntry(f"train/iterated/{s}/a0000/s{k}", e.step, e.id, e.root, e.cloud + 0.001, e.nodes, e.trajectory)
            for k, e in enumerate(originals)
        )
        save_delta(entries, tmp_path / "deltas" / "iterated" / s / "a0000.npz")
    config = BenchSelectionConfig(runs=(tmp_path,), sizes=(110, 113), queries=2)
    assert main(config) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["real_entries"] == 111 and out["queries_from"].endswith("iterated/set01")
    assert [out["sizes"][k]["synthetic"] for k in ("110", "113")] == [0, 2]
    for r in out["sizes"].values():
        assert r["queries"] == 2 and r["kept_costs_bitwise_exhaustive"] and 0.0 <= r["choice_equal"] <= 1.0
    with pytest.raises(InvalidInputError, match="held_out"):
        main(replace(config, held_out="stage/set00"))


def test_bench_selection_takes_queries_from_the_baselines_attempts(tmp_path, capsys) -> None:
    from ttviz.bench.selection import BenchSelectionConfig, attempt_queries, main
    from ttviz.engine.attempt import run_attempt
    from ttviz.engine.library_growth import save_delta
    from ttviz.engine.records import AttemptIdentity
    from ttviz.engine.work import eval_policy, eval_seed
    from ttviz.library import LibraryEntry

    library = load_library(default_library())
    entries = tuple(
        LibraryEntry(f"train/iterated/set00/a0000/s{k}", e.step, e.id, e.root, e.cloud + 0.001, e.nodes, e.trajectory)
        for k, e in enumerate(library.entries[:3])
    )
    save_delta(entries, tmp_path / "deltas" / "iterated" / "set00" / "a0000.npz")
    queries = attempt_queries(default_library(), default_eval_tasks(), range(7, 8), workers=1, seed=0, max_steps=1)
    identity = AttemptIdentity("eval/baseline/e0007", "eval", "baseline", None, None, 7, "eval", 7)
    nodes = load_tasks(default_eval_tasks()).initial_nodes[7]
    world = RopeWorld()
    here = run_attempt(world, library, nodes, eval_policy("baseline"), eval_seed(0, 7), identity=identity, max_steps=1)
    world.close()
    assert len(queries) == 1 and np.array_equal(queries[0], here.payload[0].cloud)

    config = BenchSelectionConfig(runs=(tmp_path,), sizes=(111,), query_states=(7, 1), max_steps=1, workers=1)
    assert main(config) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["real_entries"] == 111 and out["queries_from"].startswith("baseline attempts on evaluation states 7..7")
    assert out["sizes"]["111"]["queries"] == 1 and out["sizes"]["111"]["synthetic"] == 0
    with pytest.raises(InvalidInputError, match="held_out, query_states"):
        main(replace(config, held_out="iterated/set00"))
    with pytest.raises(InvalidInputError, match="query_states"):
        main(replace(config, query_states=(7, 0)))


@pytest.fixture(scope="module")
def counted() -> tuple[Library, list[tuple[np.ndarray, np.ndarray]]]:
    """(the shipped library, which keeps its clouds' cell counts; observations of evaluation states 0-2 as
    (cloud, cell counts))."""
    world = RopeWorld()
    observations = []
    for i, nodes in enumerate(load_tasks(default_eval_tasks()).initial_nodes[:3]):
        world.reset(nodes)
        world.move_grippers_away()
        (cloud,), counts = world.observe_cells(np.random.default_rng(i), 1)
        observations.append((cloud, counts))
    world.close()
    return load_library(default_library()), observations


def test_cost_weights_weigh_both_clouds_cells_in_every_exact_cost(counted) -> None:
    library, observations = counted
    clouds, counts = [e.cloud for e in library.entries], [e.cell_counts for e in library.entries]
    index = {e.id: i for i, e in enumerate(library.entries)}
    args = {
        "roots": np.array([index[e.root] for e in library.entries]),
        "is_original": np.array([e.is_original for e in library.entries]),
    }
    weighted, short = Policy(cost_weights="both"), Policy(cost_weights="both", shortlist=32)
    assert cost_counts(library, Policy(cost_weights="uniform")) is None and cost_counts(library, weighted) == counts
    table = prepare_selection(clouds, policy=short, cell_counts=cost_counts(library, short))
    for cloud, cloud_counts in observations:
        full = step_costs(table, (cloud,), policy=weighted, counts=cloud_counts, **args)
        np.testing.assert_array_equal(full, registration_costs(clouds, cloud, x_mass=counts, y_mass=cloud_counts))
        uniform = step_costs(table, (cloud,), policy=Policy(cost_weights="uniform"), counts=cloud_counts, **args)
        np.testing.assert_array_equal(uniform, registration_costs(clouds, cloud))  # the paper's cost ignores counts
        assert not np.allclose(full, uniform)
        fast = step_costs(table, (cloud,), policy=short, counts=cloud_counts, **args)
        kept = np.isfinite(fast)
        assert kept.sum() >= 32 and np.array_equal(fast[kept], full[kept])  # the exact pass weighs the cells


def test_cost_weights_need_counts_on_both_sides(counted) -> None:
    library, observations = counted
    cloud, cloud_counts = observations[0]
    clouds = [e.cloud for e in library.entries]
    weighted = Policy(cost_weights="both")
    args = {"roots": np.arange(len(clouds)), "is_original": np.ones(len(clouds), dtype=bool), "policy": weighted}
    with pytest.raises(InvalidInputError, match=r'^cell_counts: cost_weights "both" needs the library clouds'):
        prepare_selection(clouds, policy=weighted)
    table = prepare_selection(clouds, policy=weighted, cell_counts=cost_counts(library, weighted))
    with pytest.raises(
        InvalidInputError, match=r"^counts: cost_weights \"both\" needs the observed cloud's cell counts"
    ):
        step_costs(table, (cloud,), **args)
    with pytest.raises(InvalidInputError, match=r"^library: prepared without cell counts"):
        unweighted = prepare_selection(clouds, policy=Policy(cost_weights="uniform"))
        step_costs(unweighted, (cloud,), counts=cloud_counts, **args)
    bare = Library((replace(library.entries[0], cell_counts=None), *library.entries[1:]), library.demos, library.meta)
    with pytest.raises(InvalidInputError, match=f"entry {library.entries[0].id!r} keeps none"):
        cost_counts(bare, weighted)


def test_policy_cost_weights_are_checked_and_older_records_read_as_uniform() -> None:
    assert Policy().cost_weights == "both"  # rule 10 (method §10)
    assert {n for n, p in VARIANTS.items() if p.cost_weights == "uniform"} == {"pooled"}  # costs pooled over grids
    with pytest.raises(InvalidInputError, match=r"^cost_weights: expected one of \('uniform', 'both'\), got 'samples'"):
        Policy(cost_weights="samples")  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match=r'^cost_weights: "both" needs cost_grids 1'):
        Policy(cost_weights="both", cost_grids=2)
    older = _record_json(Policy(cost_weights="both"))
    assert AttemptRecord.from_json(older, "r").policy.cost_weights == "both"
    del older["policy"]["cost_weights"]
    assert AttemptRecord.from_json(older, "old").policy.cost_weights == "uniform"


def test_an_attempt_with_cost_weights_chooses_the_weighted_argmin(counted) -> None:
    from conftest import ObserveOnly

    from ttviz.engine.attempt import attempt_generators, run_attempt
    from ttviz.engine.records import AttemptIdentity

    library, _ = counted
    nodes = load_tasks(default_eval_tasks()).initial_nodes[7]
    identity = AttemptIdentity("eval/baseline/s0007", "eval", "baseline", None, None, 7, "eval", 7)
    world = RopeWorld()
    policy = Policy(originals_only=True, cost_weights="both")
    first, again = (
        run_attempt(ObserveOnly(world), library, nodes, policy, (0, 1, 0, 7), identity=identity, max_steps=1)
        for _ in range(2)
    )
    world.reset(nodes)
    world.move_grippers_away()
    (cloud,), counts = world.observe_cells(attempt_generators((0, 1, 0, 7))[0], 1)
    world.close()
    costs = registration_costs(
        [e.cloud for e in library.entries], cloud, x_mass=[e.cell_counts for e in library.entries], y_mass=counts
    )
    step = first.steps[0]
    best = library.entries[int(np.argmin(costs))].id
    assert step.chosen == best and step.top[0] == (best, float(costs.min()))
    assert again.steps[0].chosen == step.chosen and again.steps[0].top == step.top  # deterministic
    assert first.policy.cost_weights == "both"
