"""`ttviz bench selection`: the short-listed selection against exhaustive scoring, by library size.

Queries are real observed clouds, from one of two sources. By default, the clouds of the library deltas of run
directories (`--runs`), every executed step of their successful training attempts: one unit (variant, set) of the
first run is held out as queries (`--held-out`, default its last), and the libraries are the originals followed by
every other unit's delta entries (run, variant, set, attempt order). With `--query-states START N`, the observed
cloud of every step of the baseline's attempts on evaluation states START .. START + N - 1 (run seed `--seed`, a
local pool of `--workers`, failed steps included), and the libraries hold every unit's entries. The libraries are
cut at each of `--sizes`. A size beyond the real entries is padded with
synthetic ones, copies of the real entries (cyclically) each moved by a small random rigid motion (rotation about a
random axis, N(0, `--rotation-deg`), and a shift N(0, `--shift`) m), and says how many it holds. Per size and
query both `step_costs` (exhaustive: `shortlist` None; fast: `--shortlist`) feed the greedy policy's
`choose`. Prints one JSON object with, per size: the queries, the fraction where the fast choice equals the
exhaustive one, the largest relative excess of the chosen entry's exhaustive cost over the exhaustive best, whether
every kept cost is bit for bit the exhaustive one, the fraction of queries whose exhaustive top_k all survive the
short list (what exploration ranks), the worst rank of the exhaustive argmin in the first pass's order, and ms per
step of both, wall and this process's CPU time (one thread; on a shared machine the CPU time is the steadier
figure), after one untimed query per size. Costs weigh every cell alike (`Policy.cost_weights` "uniform", the
paper's): the weighted cost takes the same time, and the queries keep no cell counts. `--table` also prints a
summary on stderr.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ttviz import assets


@dataclass(frozen=True)
class BenchSelectionConfig:
    """Queries, library sizes and short list of `ttviz bench selection`."""

    runs: tuple[Path, ...] = ()
    """Run directories with library deltas (the first one's last unit gives the queries)."""
    sizes: tuple[int, ...] = (108, 300, 1000)
    """Library sizes (originals first, then the other units' entries, then synthetic ones)."""
    shortlist: int = 64
    """The fast path's `Policy.shortlist`."""
    variant: str = "iterated"
    """The policy (a variant name), run greedily; its selection rule and top_k apply."""
    queries: int = 200
    """At most this many queries, evenly spread over the held-out unit's steps."""
    held_out: str | None = None
    """The first run's unit giving the queries, "<variant>/set<SS>" (default: its last, which moves as a run goes)."""
    rotation_deg: float = 3.0
    """Synthetic entries: standard deviation of the rotation angle (degrees)."""
    shift: float = 0.01
    """Synthetic entries: standard deviation of the shift per axis (m)."""
    query_states: tuple[int, int] | None = None
    """Queries from the baseline's attempts on evaluation states START N instead of a held-out unit."""
    workers: int = 2
    """Worker processes of the query attempts (`--query-states`)."""
    max_steps: int = 5
    """Step limit of the query attempts."""
    seed: int = 0
    """Seed of the synthetic motions and run seed of the query attempts."""
    table: bool = False
    """Also print a readable summary on stderr."""
    library: Path | None = None
    """Library directory of the originals (default: the shipped demos/default)."""


@dataclass(frozen=True)
class Pool:
    """Delta entries in order: clouds, the index of each one's root among the originals; the queries' clouds and
    the unit directory they come from."""

    clouds: list[np.ndarray]
    roots: list[int]
    queries: list[np.ndarray]
    held_out: Path | None


def load_pool(
    runs: tuple[Path, ...], root_index: dict[str, int], held_out: str | None = None, *, hold_out: bool = True
) -> Pool:
    """The delta entries of every unit of `runs` but the held-out one of the first run (default: its last), whose
    entries' clouds are the queries; with hold_out False, every unit's entries and no queries (held_out: None).
    root_index: original entry id -> its index."""
    from ttviz.engine.library_growth import load_delta
    from ttviz.errors import InvalidInputError

    units = [sorted(p for p in (run / "deltas").glob("*/set*") if p.is_dir()) for run in runs]
    if not units or not units[0]:
        raise InvalidInputError(f"runs: expected run directories with library deltas, got {[str(r) for r in runs]}")
    named = None
    if hold_out:
        named = units[0][-1] if held_out is None else runs[0] / "deltas" / held_out
        if named not in units[0]:
            raise InvalidInputError(f"held_out: {runs[0]} has no unit {held_out!r}")
    clouds, roots, queries = [], [], []
    for unit in (u for run_units in units for u in run_units):
        for path in sorted(unit.glob("a*.npz")):
            for e in load_delta(path):
                if unit == named:
                    queries.append(e.cloud)
                else:
                    clouds.append(e.cloud)
                    roots.append(root_index[e.root])
    if hold_out and not queries:
        raise InvalidInputError(f"runs: the held-out unit {named} has no entries yet")
    return Pool(clouds, roots, queries, named)


def attempt_queries(
    library: Path, eval_file: Path, states: range, *, workers: int, seed: int, max_steps: int
) -> list[np.ndarray]:
    """The (M, 3) observed cloud of every step of the baseline's attempts on evaluation `states`, in state then
    step order (exactly the clouds `ttviz run` scores when it evaluates the baseline with run seed `seed`)."""
    from tqdm import tqdm

    from ttviz.bench.rollout import baseline_records

    by_state = {}
    with tqdm(total=len(states), desc="query attempts", unit="attempt", file=sys.stderr) as bar:
        for record in baseline_records(
            library, eval_file, list(states), workers=workers, seed=seed, max_steps=max_steps, chunk=5
        ):  # fmt: skip
            by_state[record.identity.index] = [p.cloud for p in record.payload]
            bar.update()
    return [cloud for i in states for cloud in by_state[i]]


def rigid_copy(cloud: np.ndarray, rng: np.random.Generator, *, rotation_deg: float, shift: float) -> np.ndarray:
    """The (N, 3) cloud rotated about its centroid (random axis, N(0, rotation_deg) degrees) and shifted."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(rng.normal(0.0, rotation_deg))
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    rot = np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)  # Rodrigues
    centre = cloud.mean(axis=0)
    return (cloud - centre) @ rot.T + centre + rng.normal(0.0, shift, 3)


def measure_size(
    clouds: list[np.ndarray], roots: np.ndarray, is_original: np.ndarray, queries: list[np.ndarray], policy: Any
) -> dict[str, Any]:
    """The figures of one library (see the module docstring) under the greedy `policy` with a short list."""
    from ttviz.engine.policies import choose
    from ttviz.engine.selection import prepare_selection, step_costs
    from ttviz.registration.shortlist import coarse_costs

    exhaustive = replace(policy, shortlist=None)
    table = prepare_selection(clouds, policy=policy)
    rng = np.random.default_rng(0)  # greedy choices never draw from it
    args = {"roots": roots, "is_original": is_original}
    for p in (exhaustive, policy):  # warm-up: compilation, first touch
        step_costs(table, queries[:1], policy=p, **args)
    equal, excess, bitwise, top_kept, best_rank = [], [], [], [], []
    wall, cpu = np.zeros(2), np.zeros(2)  # seconds, exhaustive and fast
    for q in queries:
        w0, c0 = time.perf_counter(), time.process_time()
        full = step_costs(table, (q,), policy=exhaustive, **args)
        w1, c1 = time.perf_counter(), time.process_time()
        fast = step_costs(table, (q,), policy=policy, **args)
        wall += (w1 - w0, time.perf_counter() - w1)
        cpu += (c1 - c0, time.process_time() - c1)
        want = choose(full, policy=exhaustive, rng=rng, **args)
        got = choose(fast, policy=policy, rng=rng, **args)
        equal.append(got.index == want.index)
        best = full[want.witness]
        excess.append(float((full[got.witness] - best) / best))
        kept = np.isfinite(fast)
        bitwise.append(bool(np.array_equal(fast[kept], full[kept])))
        top_kept.append(bool(np.all(kept[np.argsort(full, kind="stable")[: policy.top_k]])))
        cheap = coarse_costs(table.coarse, q)
        best_rank.append(int(np.flatnonzero(np.argsort(cheap, kind="stable") == want.witness)[0]))
    return {
        "queries": len(queries),
        "choice_equal": float(np.mean(equal)),
        "max_relative_excess": max(excess),
        "kept_costs_bitwise_exhaustive": all(bitwise),
        "top_k_kept": float(np.mean(top_kept)),
        "best_rank_in_first_pass_max": max(best_rank),
        "best_rank_in_first_pass_p99": float(np.percentile(best_rank, 99)),
        "ms_per_step_exhaustive": 1000.0 * wall[0] / len(queries),
        "ms_per_step_fast": 1000.0 * wall[1] / len(queries),
        "cpu_ms_per_step_exhaustive": 1000.0 * cpu[0] / len(queries),
        "cpu_ms_per_step_fast": 1000.0 * cpu[1] / len(queries),
    }


def render_table(out: dict[str, Any]) -> str:
    """The bench's figures as readable lines."""
    lines = [
        f"selection: short list {out['shortlist']} vs exhaustive, {out['variant']} (greedy), queries from "
        f"{out['queries_from']}",
        "   size  synth  queries  equal   max excess  top_k kept  worst rank   ms exhaustive   ms fast  (CPU ms)",
    ]
    for size, r in out["sizes"].items():
        cells = (
            f"{size:>5}",
            f"{r['synthetic']:>5}",
            f"{r['queries']:>7}",
            f"{r['choice_equal']:.3f}",
            f"{r['max_relative_excess']:>10.2e}",
            f"{r['top_k_kept']:>10.3f}",
            f"{r['best_rank_in_first_pass_max']:>10}",
            f"{r['ms_per_step_exhaustive']:>13.1f}",
            f"{r['ms_per_step_fast']:>8.1f}",
            f"({r['cpu_ms_per_step_exhaustive']:.1f} / {r['cpu_ms_per_step_fast']:.1f})",
        )
        lines.append("  " + "  ".join(cells))
    return "\n".join(lines)


def main(config: BenchSelectionConfig) -> int:
    from ttviz.engine.presets import VARIANTS
    from ttviz.errors import InvalidInputError
    from ttviz.library import load_library
    from ttviz.registration.batch import set_cache_bytes

    if config.variant not in VARIANTS:
        raise InvalidInputError(f"variant: expected one of {', '.join(VARIANTS)}, got {config.variant!r}")
    # The paper's uniform cells: the queries and the synthetic entries keep no cell counts.
    policy = replace(VARIANTS[config.variant].greedy(), shortlist=config.shortlist, cost_weights="uniform")
    if policy.cost_grids > 1:
        raise InvalidInputError(f"variant: {config.variant!r} pools costs over voxel grids; deltas keep one cloud")
    if config.queries < 1 or not config.sizes or config.rotation_deg < 0 or config.shift < 0:
        raise InvalidInputError("queries, sizes, rotation_deg, shift: expected queries >= 1, sizes, motions >= 0")
    if config.query_states is not None and config.held_out is not None:
        raise InvalidInputError("held_out, query_states: expected one source of queries, got both")
    originals = load_library(config.library if config.library is not None else assets.default_library())
    if min(config.sizes) < len(originals) or list(config.sizes) != sorted(set(config.sizes)):
        raise InvalidInputError(f"sizes: expected increasing sizes >= the {len(originals)} originals")
    root_index = {e.id: i for i, e in enumerate(originals.entries)}
    if config.query_states is None:
        pool = load_pool(config.runs, root_index, config.held_out)
        found, queries_from = pool.queries, str(pool.held_out)
    else:
        from ttviz.bench.transfer import evaluation_inputs

        start, n = config.query_states
        if start < 0 or n < 1 or config.workers < 1 or config.max_steps < 1:
            raise InvalidInputError("query_states, workers, max_steps: expected START >= 0 and N, workers, steps >= 1")
        pool = load_pool(config.runs, root_index, hold_out=False)
        library, eval_file = evaluation_inputs(config.library, None, start, n)
        states = range(start, start + n)
        found = attempt_queries(
            library, eval_file, states, workers=config.workers, seed=config.seed, max_steps=config.max_steps
        )  # fmt: skip
        queries_from = f"baseline attempts on evaluation states {start}..{start + n - 1}, seed {config.seed}"
    picks = np.unique(np.linspace(0, len(found) - 1, min(config.queries, len(found))).astype(int))
    queries = [found[i] for i in picks]
    set_cache_bytes(clouds=512 * 2**20, libraries=64 * 2**20)  # the largest library's operators, prepared once
    rng = np.random.default_rng(config.seed)
    clouds = [e.cloud for e in originals.entries] + pool.clouds
    roots = list(range(len(originals))) + pool.roots
    n_real = len(clouds)
    while len(clouds) < max(config.sizes):
        k = (len(clouds) - n_real) % n_real
        clouds.append(rigid_copy(clouds[k], rng, rotation_deg=config.rotation_deg, shift=config.shift))
        roots.append(roots[k])
    is_original = np.arange(len(clouds)) < len(originals)
    sizes = {}
    for size in config.sizes:
        result = measure_size(clouds[:size], np.array(roots[:size]), is_original[:size], queries, policy)
        sizes[str(size)] = {"synthetic": max(0, size - n_real), **result}
        print(f"size {size}: {json.dumps(sizes[str(size)], sort_keys=True)}", file=sys.stderr, flush=True)
    out = {
        "bench": "selection",
        "shortlist": config.shortlist,
        "variant": config.variant,
        "queries_from": queries_from,
        "real_entries": n_real,
        "cpu_count": os.cpu_count(),
        "sizes": sizes,
    }
    if config.table:
        print(render_table(out), file=sys.stderr)
    print(json.dumps(out, sort_keys=True))
    return 0
