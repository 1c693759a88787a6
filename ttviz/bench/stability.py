"""`ttviz bench stability`: is an attempt's outcome a property of the rope's state, or of the sensor's noise?

Runs one policy (the baseline by default) on evaluation states start .. start + n - 1, once per run seed (only the
observation noise differs: the physics is deterministic) and once per rigid shift of the whole rope along x (run
seed `seeds[0]`), in a local pool. It then holds each state's first chosen entry fixed (the one chosen under
`seeds[0]`) and re-runs that first step alone, to attribute the instability to a stage of the pipeline:

- choice: how often the first chosen entry differs from the one under `seeds[0]`, and how often the outcome then
  differs, against when it does not;
- registration: the entry fixed, how far the warped grasp points move between seeds (mm) and how often the rope's
  stage after the step then differs from that under `seeds[0]`;
- execution: the same warped trajectory (seed `seeds[0]`) executed on the rope moved rigidly by each shift,
  trajectory moved with it (physics alone), and how often the stage after the step differs;
- task stage: for every step, the rope's stage before and after and the chosen entry's stage (`rope_stage`),
  tabulated with how attempts end, so that a failure is located at the step and stage where it went wrong.

Prints one JSON object; `--table` also writes a readable summary to stderr. The state's share of outcome variance
is 1 - (mean within-state variance, unbiased over the seeds) / (pooled variance): 1 when every state always ends
the same way, 0 when the state tells nothing.
"""

from __future__ import annotations

import json
import sys
import time
from collections import Counter
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ttviz.engine.report import stage_table

ProbeKind = Literal["attempt", "step"]


@dataclass(frozen=True)
class BenchStabilityConfig:
    """States, seeds and shifts of `ttviz bench stability`."""

    start: int = 0
    """First evaluation state (tune on 0-99, report on 200-299)."""
    n: int = 40
    """Number of evaluation states."""
    seeds: tuple[int, ...] = (0, 1, 2, 3)
    """Run seeds (each gives other observation noise); the first is the reference."""
    shifts: tuple[float, ...] = (0.002,)
    """Rigid shifts of the whole rope along x (m), each run with the first seed."""
    variant: str = "baseline"
    """The policy: "baseline" (originals-only nearest neighbour) or a variant name, run greedily on the library."""
    grids: int | None = None
    """Override the policy's voxel grids of the execution warp (`Policy.grids`; method §10)."""
    cell_weights: str | None = None
    """Override the policy's weights of the observed cells in the execution warp (`Policy.cell_weights`: "uniform",
    "samples" or "both"; method §10; "both" needs a library whose entries keep their cell counts)."""
    cost_weights: str | None = None
    """Override the policy's weights of the cells in the selection cost (`Policy.cost_weights`: "uniform" or
    "both"; method §10, rule 10)."""
    workers: int = 2
    """Worker processes."""
    max_steps: int = 5
    """Step limit per attempt."""
    table: bool = False
    """Also print a readable summary on stderr."""
    library: Path | None = None
    """Library directory (default: the shipped demos/default)."""
    tasks: Path | None = None
    """Task-set directory (default: the shipped tasks/)."""


@dataclass(frozen=True)
class Probe:
    """One unit of work. attempt: a whole attempt on state `state` moved by `shift`, observed with run seed
    `seed`. step: the first step alone from entry `entry`, observed with `seed` on the unmoved rope, the warped
    trajectory then executed on the rope and trajectory both moved by `shift`."""

    kind: ProbeKind
    state: int
    seed: int
    shift: tuple[float, float, float] = (0.0, 0.0, 0.0)
    entry: str | None = None


# ------------------------------------------------------------------------------------------------ worker side
_W: dict[str, Any] = {}


def _init(
    library: str,
    eval_file: str,
    variant: str,
    grids: int | None,
    cell_weights: str | None,
    cost_weights: str | None,
    max_steps: int,
) -> None:
    from ttviz.engine.work import eval_policy
    from ttviz.library import load_library
    from ttviz.sim import RopeConfig, RopeWorld
    from ttviz.tasks import load_tasks

    world = RopeWorld(RopeConfig())
    _W.update(
        world=world,
        pristine=world.get_state(),
        library=load_library(library),
        tasks=load_tasks(eval_file),
        policy=_policy(eval_policy(variant), grids, cell_weights, cost_weights),
        max_steps=max_steps,
    )


def _policy(policy: Any, grids: int | None, cell_weights: str | None, cost_weights: str | None) -> Any:
    """`policy` (a Policy) with the bench's overrides (None: the policy's own; grids alone: with the cell weights
    that apply to them, `cell_weights_for`)."""
    from dataclasses import replace

    from ttviz.engine.presets import cell_weights_for

    if grids is not None and cell_weights is None and policy.cell_weights != "uniform":
        cell_weights = cell_weights_for(policy.registration, grids)
    overrides = (("grids", grids), ("cell_weights", cell_weights), ("cost_weights", cost_weights))
    changes = {k: v for k, v in overrides if v is not None}
    return replace(policy, **changes)


def grasp_points(trajectory: Any) -> np.ndarray:
    """(K, 3) tool positions at every close (opening falling below CLOSED_BELOW), left gripper's first."""
    from ttviz.trajectory import CLOSED_BELOW

    out = []
    for g in (trajectory.left, trajectory.right):
        closed = g.opening < CLOSED_BELOW
        starts = np.flatnonzero(closed & ~np.concatenate([[False], closed[:-1]]))
        out.extend(g.T_world_tool[starts, :3, 3])
    return np.asarray(out, dtype=np.float64).reshape(-1, 3)


def _shifted(trajectory: Any, shift: np.ndarray) -> Any:
    from ttviz.trajectory import GripperTrajectory, Trajectory

    parts = []
    for g in (trajectory.left, trajectory.right):
        T = g.T_world_tool.copy()
        T[:, :3, 3] += shift
        parts.append(GripperTrajectory(T, g.opening))
    return Trajectory(parts[0], parts[1], trajectory.speed)


def run_probe(probe: Probe) -> dict[str, Any]:
    """Worker: run one probe and return its compact result."""
    from ttviz.engine.attempt import attempt_generators, run_attempt
    from ttviz.engine.records import AttemptIdentity
    from ttviz.engine.transfer import transfer
    from ttviz.engine.work import eval_seed
    from ttviz.errors import InvalidInputError
    from ttviz.knots import rope_stage
    from ttviz.registration import EXECUTION

    world, library, policy = _W["world"], _W["library"], _W["policy"]
    world.set_state(_W["pristine"])
    nodes = _W["tasks"].initial_nodes[probe.state]
    shift = np.asarray(probe.shift, dtype=np.float64)
    seed = eval_seed(probe.seed, probe.state)
    if probe.kind == "attempt":
        identity = AttemptIdentity(f"stability/e{probe.state:04d}", "eval", "bench", None, None, probe.state, "eval", 0)
        record = run_attempt(world, library, nodes + shift, policy, seed, identity=identity, max_steps=_W["max_steps"])
        return {
            "success": record.success,
            "outcome": record.outcome,
            "misgrasps": record.misgrasps,
            "chosen": [s.chosen for s in record.steps],
            "steps": [
                {"stages": {"before": s.stage_before, "chosen": s.chosen_stage, "after": s.stage_after}}
                for s in record.steps
            ],
            "margins": [_margin(s.top) for s in record.steps],
        }
    obs_rng, _ = attempt_generators(seed)
    world.reset(nodes)
    world.move_grippers_away()
    test_nodes = world.rope_nodes()
    (cloud, *grid_clouds), counts = world.observe_cells(obs_rng, policy.grids)  # the draws of observe_grids
    entry = library.get(probe.entry)
    tr = transfer(
        library, entry, cloud, mode=policy.transfer, settings=EXECUTION, registration=policy.registration,
        test_nodes=test_nodes, grid_clouds=grid_clouds, cell_weights=policy.cell_weights, test_counts=counts,
    )  # fmt: skip
    if np.any(shift):
        world.set_state(_W["pristine"])
        world.reset(nodes + shift)
        world.move_grippers_away()
    status = "ok"
    try:
        result = world.execute(_shifted(tr.trajectory, shift))
    except InvalidInputError:
        status = "invalid_transfer"
    else:
        if result.fault is None:
            result = world.settle()
        status = "ok" if result.fault is None else "sim_fault"
    return {
        "grasps": grasp_points(tr.trajectory).tolist(),
        "status": status,
        "stage_after": rope_stage(world.rope_nodes()),
    }


def _margin(top: Sequence[tuple[str, float]]) -> float | None:
    """Relative gap between the two cheapest costs, (c2 - c1) / c1 (None with fewer than two finite costs)."""
    if len(top) < 2 or not np.isfinite(top[1][1]) or top[0][1] <= 0:
        return None
    return float((top[1][1] - top[0][1]) / top[0][1])


# ------------------------------------------------------------------------------------------------ analysis
def state_share(successes: np.ndarray) -> float | None:
    """Share of the outcome variance explained by the state: successes (S, R) bool, S states x R >= 2 seeds.

    1 - mean unbiased within-state variance / pooled variance (None when every outcome is the same)."""
    x = np.asarray(successes, dtype=np.float64)
    p = x.mean()
    total = p * (1.0 - p)
    if x.shape[1] < 2 or total == 0.0:
        return None
    within = x.var(axis=1, ddof=1).mean()
    return float(1.0 - within / total)


def _rate(flags: Iterable[bool]) -> float | None:
    values = list(flags)
    return float(np.mean(values)) if values else None


def analyse(
    config: BenchStabilityConfig, attempts: dict[Probe, dict[str, Any]], steps: dict[Probe, dict[str, Any]]
) -> dict[str, Any]:
    """Every figure of the bench from the probes' results."""
    states = list(range(config.start, config.start + config.n))
    ref_seed = config.seeds[0]
    zero = (0.0, 0.0, 0.0)
    by_seed = {s: [attempts[Probe("attempt", i, s)] for i in states] for s in config.seeds}
    success = np.array([[by_seed[s][k]["success"] for s in config.seeds] for k in range(len(states))])
    ref = by_seed[ref_seed]
    firsts = [[by_seed[s][k]["chosen"][0] for s in config.seeds] for k in range(len(states))]
    sequences = [[tuple(by_seed[s][k]["chosen"]) for s in config.seeds] for k in range(len(states))]
    ties = Counter(int(row.sum()) for row in success)

    shift_figures = {}
    for d in config.shifts:
        moved = [attempts[Probe("attempt", i, ref_seed, (d, 0.0, 0.0))] for i in states]
        shift_figures[f"{d:g}"] = {
            "outcome_agreement": _rate(a["success"] == b["success"] for a, b in zip(ref, moved, strict=True)),
            "chance_agreement": _chance(np.array([a["success"] for a in ref]), np.array([b["success"] for b in moved])),
            "first_choice_same": _rate(a["chosen"][0] == b["chosen"][0] for a, b in zip(ref, moved, strict=True)),
            "sequence_same": _rate(a["chosen"] == b["chosen"] for a, b in zip(ref, moved, strict=True)),
        }

    margins: dict[str, list[float]] = {}
    for s in config.seeds:
        for a in by_seed[s]:
            for k, m in enumerate(a["margins"]):
                if m is not None:
                    margins.setdefault(str(k), []).append(m)

    # Choice: the first choice against the reference seed's, and the outcome given a changed / same choice.
    changed, same = [], []
    for k in range(len(states)):
        for j, s in enumerate(config.seeds[1:], start=1):
            differs = by_seed[s][k]["success"] != ref[k]["success"]
            (changed if firsts[k][j] != firsts[k][0] else same).append(differs)

    # Registration and execution: the first step from the reference seed's first entry.
    spread, stage_changed_reg, stage_changed_exe = [], [], []
    for k, i in enumerate(states):
        base = steps[Probe("step", i, ref_seed, zero, firsts[k][0])]
        g0 = np.asarray(base["grasps"])
        for s in config.seeds[1:]:
            other = steps[Probe("step", i, s, zero, firsts[k][0])]
            g = np.asarray(other["grasps"])
            if g.shape == g0.shape and len(g):
                spread.append(1e3 * float(np.linalg.norm(g - g0, axis=1).max()))
            stage_changed_reg.append(other["stage_after"] != base["stage_after"])
        for d in config.shifts:
            moved = steps[Probe("step", i, ref_seed, (d, 0.0, 0.0), firsts[k][0])]
            stage_changed_exe.append(moved["stage_after"] != base["stage_after"])

    return {
        "bench": "stability",
        "start": config.start,
        "n": config.n,
        "seeds": list(config.seeds),
        "shifts": list(config.shifts),
        "variant": config.variant,
        "grids": config.grids,
        "cell_weights": config.cell_weights,
        "cost_weights": config.cost_weights,
        "max_steps": config.max_steps,
        "success_rate": float(success.mean()),
        "misgrasp_attempts": int(sum(a["misgrasps"] > 0 for s in config.seeds for a in by_seed[s])),
        "success_rate_per_seed": {str(s): float(success[:, j].mean()) for j, s in enumerate(config.seeds)},
        "per_state_success": {str(i): float(success[k].mean()) for k, i in enumerate(states)},
        "states_by_successes": {str(t): ties.get(t, 0) for t in range(len(config.seeds) + 1)},
        "state_share_of_variance": state_share(success),
        "first_choice_same_all_seeds": _rate(len(set(f)) == 1 for f in firsts),
        "sequence_same_all_seeds": _rate(len(set(q)) == 1 for q in sequences),
        "shift": shift_figures,
        "margin_top2": {
            k: {"median": float(np.median(v)), "below_2pct": float(np.mean(np.asarray(v) < 0.02)), "n": len(v)}
            for k, v in sorted(margins.items())
        },
        "attribution": {
            "choice": {
                "first_choice_changes": _rate(f[j] != f[0] for f in firsts for j in range(1, len(f))),
                "outcome_changes_if_choice_changed": _rate(changed),
                "outcome_changes_if_choice_same": _rate(same),
                "n_changed": len(changed),
                "n_same": len(same),
            },
            "registration": {
                "grasp_spread_mm_median": float(np.median(spread)) if spread else None,
                "grasp_spread_mm_p90": float(np.percentile(spread, 90)) if spread else None,
                "stage_after_step_changes": _rate(stage_changed_reg),
            },
            "execution": {"stage_after_step_changes": _rate(stage_changed_exe)},
            "task_stage": stage_table([a for s in config.seeds for a in by_seed[s]]).to_json(),
        },
    }


def _chance(a: np.ndarray, b: np.ndarray) -> float:
    """Agreement two independent draws at these two success rates would give."""
    pa, pb = float(a.mean()), float(b.mean())
    return pa * pb + (1 - pa) * (1 - pb)


def render_table(out: dict[str, Any]) -> str:
    """The bench's main figures as readable lines."""
    a = out["attribution"]
    lines = [
        f"stability of {out['variant']} on states {out['start']}..{out['start'] + out['n'] - 1}, seeds {out['seeds']}",
        f"  success {out['success_rate']:.3f}; states by successes {out['states_by_successes']}; "
        f"misgrasping attempts {out['misgrasp_attempts']} of {out['n'] * len(out['seeds'])}",
        f"  state's share of outcome variance {_fmt(out['state_share_of_variance'])}",
        f"  first choice same under all seeds {_fmt(out['first_choice_same_all_seeds'])}, "
        f"whole sequence {_fmt(out['sequence_same_all_seeds'])}",
    ]
    for d, f in out["shift"].items():
        lines.append(
            f"  shift {d} m: outcome agreement {_fmt(f['outcome_agreement'])} (chance {_fmt(f['chance_agreement'])}), "
            f"first choice same {_fmt(f['first_choice_same'])}, sequence same {_fmt(f['sequence_same'])}"
        )
    for k, m in out["margin_top2"].items():
        lines.append(f"  step {k}: top-2 margin median {m['median']:.3f}, below 2 % {m['below_2pct']:.2f} (n {m['n']})")
    c, r = a["choice"], a["registration"]
    lines += [
        f"  choice: first choice changes {_fmt(c['first_choice_changes'])}; outcome changes "
        f"{_fmt(c['outcome_changes_if_choice_changed'])} if it changed, {_fmt(c['outcome_changes_if_choice_same'])} "
        "if not",
        f"  registration (entry fixed): grasp points move {_fmt(r['grasp_spread_mm_median'])} mm median, "
        f"{_fmt(r['grasp_spread_mm_p90'])} p90; stage after step 0 changes {_fmt(r['stage_after_step_changes'])}",
        f"  execution (same trajectory, rope moved): stage after step 0 changes "
        f"{_fmt(a['execution']['stage_after_step_changes'])}",
        "  chosen-stage sequences (outcomes):",
    ]
    for seq, ends in list(a["task_stage"]["sequences"].items())[:8]:
        lines.append(f"    {seq}: {ends}")
    lines.append(f"  failures by their first wrong-stage choice: {a['task_stage']['failures_first_wrong_stage']}")
    return "\n".join(lines)


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def _run(pool: ProcessPoolExecutor, probes: list[Probe], desc: str) -> dict[Probe, dict[str, Any]]:
    from tqdm import tqdm

    results = {}
    with tqdm(total=len(probes), desc=desc, unit="probe", file=sys.stderr) as bar:
        for probe, result in zip(probes, pool.map(run_probe, probes, chunksize=1), strict=True):
            results[probe] = result
            bar.update()
    return results


def main(config: BenchStabilityConfig) -> int:
    import multiprocessing as mp
    import os

    from ttviz.bench.transfer import evaluation_inputs
    from ttviz.engine.backend import _SINGLE_THREAD_ENV
    from ttviz.engine.presets import VARIANTS
    from ttviz.engine.work import eval_policy
    from ttviz.errors import InvalidInputError

    if config.start < 0 or config.n < 1 or config.workers < 1 or config.max_steps < 1:
        raise InvalidInputError("start, n, workers, max_steps: expected start >= 0 and n, workers, max_steps >= 1")
    if len(config.seeds) < 2 or len(set(config.seeds)) != len(config.seeds):
        raise InvalidInputError(f"seeds: expected at least two distinct run seeds, got {list(config.seeds)}")
    if any(not d for d in config.shifts):
        raise InvalidInputError(f"shifts: expected non-zero shifts (m), got {list(config.shifts)}")
    if config.variant != "baseline" and config.variant not in VARIANTS:
        raise InvalidInputError(f'variant: expected "baseline" or one of {", ".join(VARIANTS)}, got {config.variant!r}')
    overrides = (config.grids, config.cell_weights, config.cost_weights)
    _policy(eval_policy(config.variant), *overrides)  # the policy's checks, before any worker
    library, eval_file = evaluation_inputs(config.library, config.tasks, config.start, config.n)
    for name in _SINGLE_THREAD_ENV:  # as in the run's workers: exact, scheduling-independent sums
        os.environ[name] = "1"
    states = range(config.start, config.start + config.n)
    t0 = time.perf_counter()
    initargs = (str(library), str(eval_file), config.variant, *overrides, config.max_steps)
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(config.workers, mp_context=ctx, initializer=_init, initargs=initargs) as pool:
        probes = [Probe("attempt", i, s) for i in states for s in config.seeds]
        probes += [Probe("attempt", i, config.seeds[0], (d, 0.0, 0.0)) for i in states for d in config.shifts]
        attempts = _run(pool, probes, "attempts")
        zero = (0.0, 0.0, 0.0)
        steps_wanted = []
        for i in states:
            entry = attempts[Probe("attempt", i, config.seeds[0])]["chosen"][0]
            steps_wanted += [Probe("step", i, s, zero, entry) for s in config.seeds]
            steps_wanted += [Probe("step", i, config.seeds[0], (d, 0.0, 0.0), entry) for d in config.shifts]
        steps = _run(pool, steps_wanted, "first steps, entry fixed")
    out = analyse(config, attempts, steps)
    out["elapsed_s"] = time.perf_counter() - t0
    if config.table:
        print(render_table(out), file=sys.stderr)
    print(json.dumps(out, sort_keys=True))
    return 0
