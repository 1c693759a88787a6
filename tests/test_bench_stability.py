"""`ttviz bench stability`: its figures on hand-made probe results, and its input checks."""

from __future__ import annotations

import numpy as np
import pytest

from ttviz import cli
from ttviz.bench import stability
from ttviz.bench.stability import BenchStabilityConfig, Probe, analyse, grasp_points, state_share
from ttviz.trajectory import GripperTrajectory, Trajectory


def test_state_share_reproduces_the_issue_figure():
    # 60 states tied 0 / 1 / 2 / 3 / 4 times out of 4 by 12 / 18 / 11 / 11 / 8 of them: 26 % (issue 29).
    rows = [[1] * k + [0] * (4 - k) for k, n in enumerate((12, 18, 11, 11, 8)) for _ in range(n)]
    assert state_share(np.array(rows, dtype=bool)) == pytest.approx(0.2607, abs=1e-3)
    assert state_share(np.array([[1, 1], [0, 0]], dtype=bool)) == pytest.approx(1.0)  # the state decides all
    assert state_share(np.array([[1, 0], [1, 0]], dtype=bool)) == pytest.approx(-1.0)  # below chance: negative
    assert state_share(np.ones((3, 2), dtype=bool)) is None


def _attempt(success, chosen, misgrasps=0):
    stages = [{"stages": {"before": "straight", "chosen": "straight", "after": "loop"}} for _ in chosen]
    return {"success": success, "outcome": "knot" if success else "no_knot", "chosen": chosen, "steps": stages,
            "misgrasps": misgrasps,
            "margins": [0.01, 0.5][: len(chosen)]}  # fmt: skip


def test_analyse_attributes_changes_to_choice_registration_and_execution():
    config = BenchStabilityConfig(start=5, n=2, seeds=(0, 1), shifts=(0.002,))
    moved = (0.002, 0.0, 0.0)
    attempts = {
        Probe("attempt", 5, 0): _attempt(True, ["a", "b"]),
        Probe("attempt", 5, 1): _attempt(True, ["a", "b"]),
        Probe("attempt", 6, 0): _attempt(False, ["c"]),
        Probe("attempt", 6, 1): _attempt(True, ["d", "b"], misgrasps=2),
        Probe("attempt", 5, 0, moved): _attempt(False, ["a"], misgrasps=1),  # shifted runs are not counted
        Probe("attempt", 6, 0, moved): _attempt(False, ["c"]),
    }
    g = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]
    step = lambda grasps, after: {"grasps": grasps, "status": "ok", "stage_after": after}  # noqa: E731
    zero = (0.0, 0.0, 0.0)
    steps = {
        Probe("step", 5, 0, zero, "a"): step(g, "loop"),
        Probe("step", 5, 1, zero, "a"): step([[0.003, 0.004, 0.0], [1.0, 0.0, 0.0]], "loop"),  # 5 mm
        Probe("step", 5, 0, moved, "a"): step(g, "loop"),
        Probe("step", 6, 0, zero, "c"): step(g, "loop"),
        Probe("step", 6, 1, zero, "c"): step([[0.0, 0.0, 0.0], [1.0, 0.001, 0.0]], "straight"),  # 1 mm
        Probe("step", 6, 0, moved, "c"): step(g, "straight"),
    }
    out = analyse(config, attempts, steps)
    assert out["per_state_success"] == {"5": 1.0, "6": 0.5}
    assert out["states_by_successes"] == {"0": 0, "1": 1, "2": 1}
    assert out["misgrasp_attempts"] == 1
    assert out["first_choice_same_all_seeds"] == 0.5 and out["sequence_same_all_seeds"] == 0.5
    assert out["shift"]["0.002"]["outcome_agreement"] == 0.5
    assert out["shift"]["0.002"]["first_choice_same"] == 1.0 and out["shift"]["0.002"]["sequence_same"] == 0.5
    assert out["margin_top2"]["0"] == {"median": 0.01, "below_2pct": 1.0, "n": 4}
    choice = out["attribution"]["choice"]
    assert (choice["first_choice_changes"], choice["outcome_changes_if_choice_changed"]) == (0.5, 1.0)
    assert choice["outcome_changes_if_choice_same"] == 0.0
    reg = out["attribution"]["registration"]
    assert reg["grasp_spread_mm_median"] == pytest.approx(3.0) and reg["stage_after_step_changes"] == 0.5
    assert out["attribution"]["execution"]["stage_after_step_changes"] == 0.5
    assert out["attribution"]["task_stage"]["sequences"] == {
        "straight straight": {"knot": 3},
        "straight": {"no_knot": 1},
    }


def test_grasp_points_are_the_closing_waypoints():
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, 0, 3] = np.arange(5)
    left = GripperTrajectory(T, np.array([1.0, 0.0, 0.0, 1.0, 0.0]))
    right = GripperTrajectory(T, np.ones(5))
    np.testing.assert_array_equal(grasp_points(Trajectory(left, right)), [[1, 0, 0], [4, 0, 0]])


@pytest.mark.parametrize(
    "args, match",
    [
        (["--seeds", "0"], "seeds: expected at least two distinct run seeds"),
        (["--shifts", "0"], "shifts: expected non-zero shifts"),
        (["--variant", "nope"], 'variant: expected "baseline" or one of'),
        (["--grids", "5"], "grids: expected an integer from 1 to 4"),
        (["--cell-weights", "count"], "cell_weights: expected one of ('uniform', 'samples', 'both'), got 'count'"),
        (["--variant", "rope", "--cell-weights", "samples"], 'cell_weights: "samples" needs registration "tps_rpm"'),
        (["--cost-weights", "samples"], "cost_weights: expected one of ('uniform', 'both'), got 'samples'"),
        (["--variant", "pooled", "--cost-weights", "both"], 'cost_weights: "both" needs cost_grids 1'),
        (["--start", "299", "--n", "5"], "n: states 299 .. 303 requested"),
    ],
)
def test_bad_input_is_one_line(args, match, capsys):
    assert cli.main(["bench", "stability", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ttviz: error:") and match in err and err.count("\n") == 1


def test_a_step_probe_warps_with_the_policys_cell_weights(monkeypatch):
    from ttviz.assets import default_eval_tasks, default_library
    from ttviz.engine.attempt import attempt_generators
    from ttviz.engine.transfer import transfer
    from ttviz.engine.work import eval_seed

    monkeypatch.setattr(stability, "_W", {})
    grasps = {}
    for weights in ("uniform", "samples"):
        stability._init(str(default_library()), str(default_eval_tasks()), "baseline", None, weights, None, 1)
        assert stability._W["policy"].cell_weights == weights
        entry = stability._W["library"].entries[0].id
        grasps[weights] = stability.run_probe(Probe("step", 2, 0, (0.0, 0.0, 0.0), entry))["grasps"]
    # The probe's warp is the attempt's: its observation's cells weighed by their sample counts.
    world, library = stability._W["world"], stability._W["library"]
    world.set_state(stability._W["pristine"])
    world.reset(stability._W["tasks"].initial_nodes[2])
    world.move_grippers_away()
    (cloud,), counts = world.observe_cells(attempt_generators(eval_seed(0, 2))[0], 1)
    want = transfer(library, library.get(entry), cloud, mode="iterated", cell_weights="samples", test_counts=counts)
    np.testing.assert_array_equal(grasps["samples"], grasp_points(want.trajectory))
    assert not np.array_equal(grasps["samples"], grasps["uniform"])
