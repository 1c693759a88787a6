"""`ttviz bench correspondence`: how far registrations put the rope's material points, against ground truth.

Rope nodes are material points: node i of one state is node i of any other state of the same rope. Pairs (source
entry -> test state), at each step of the knot:

- `perturbed` (step 0, straight): a demonstration's initial entry -> a settled task state perturbed from that very
  rope (SPEC §6), observed like the engine observes (surface samples + voxel filter, seeded). Same rope, so the
  node order is the truth.
- `step0`, `step1`, `step2` (straight, looped, tucked): the pairs the engine poses, chosen entry -> observed cloud.
  step0: each task state against the library entry of least selection cost; step1 / step2: each library entry of
  that step against the least-cost entry of another demonstration. Different ropes: the truth holds up to the
  rope's end-to-end symmetry, so each method is scored against the better of the two node orders.

Methods, at the execution settings, through the engine's registration methods (`ttviz.engine.registrations`) and
its warp_root fit: `tps_rpm` (registration="tps_rpm"), `rope` (`rope_registration` with both clouds ordered from
the points alone), `rope_nodes` (registration="rope": the source entry's order from its rope nodes),
`warp_root` (perturbed pairs only: the bootstrapped chain root -> derived -> test of SPEC §4 (b), where the derived
entry is another task state of the same rope, the one of least selection cost, with its TPS-RPM correspondence
from the root as its corr_to_root; `ttviz.engine.transfer.fit_composed`), `true_tps` (registration="known": a TPS
on the true correspondences, each source cloud point to the test rope's centreline point at the same arc-length
fraction, raised by the point's height above its own centreline; the app's "known" warp).

Errors (mm) are pooled over pairs: material = ‖f(node_i of source) − node_i of test‖ over every node; grasp =
‖f(p) − p*‖ for every gripper close in the source entry's trajectory, p the tool position at the close, p* the
test rope's point at the same arc-length fraction, raised by p's height above the source rope there. time: median
ms per registration. Selection (`--selection-tests` tests per engine step): the entry chosen by TPS-RPM selection
cost against the one chosen by the rope-aware cost (`rope_registration` with selection settings), each then
registered rope-aware with execution settings: material error and how often the chosen entry is at the test's step.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

# Candidate derived entries per perturbed pair (task states of the same rope).
_SIBLINGS = 8


@dataclass(frozen=True)
class BenchCorrespondenceConfig:
    """Pairs, observation seed and the optional selection measurement of `ttviz bench correspondence`."""

    library: Path | None = None
    """Demonstration library (entries carry their rope nodes; default: the shipped demos/default)."""
    tasks: Path | None = None
    """Settled task states perturbed from the library's demonstrations (default: the shipped eval set)."""
    n_tasks: int = 30
    """Task states used (the first n_tasks): the perturbed pairs and the step-0 pairs."""
    n_entries: int = 36
    """Library entries per step (the first n_entries of step 1 and of step 2) used as step-1 / step-2 tests."""
    seed: int = 0
    """Seed of the observation noise of the task clouds."""
    selection_tests: int = 0
    """Tests per engine step for the selection measurement (0: skip it; each costs one rope-aware selection
    registration per library entry)."""


@dataclass(frozen=True)
class _Pair:
    group: str
    source_cloud: object
    source_nodes: object
    source_traj: object
    test_cloud: object
    test_nodes: object
    symmetric: bool
    chain: tuple | None = None  # (derived cloud, derived nodes, derived corr_to_root) for warp_root
    candidates: object = None  # (L,) bool: library entries the engine could choose from (engine pairs)


def _observe(nodes, rng, config):
    from ttviz.sim.observe import surface_points, voxel_downsample

    pts = surface_points(nodes, config.radius, rng, samples=config.surface_samples, noise=config.surface_noise)
    return voxel_downsample(pts, config.voxel_size, config.max_points)


def _grasps(trajectory):
    """(G,3) tool positions where a gripper closes."""
    import numpy as np

    out = []
    for g in (trajectory.left, trajectory.right):
        closing = np.flatnonzero(g.opening[1:] < g.opening[:-1]) + 1
        out.extend(g.T_world_tool[closing, :3, 3])
    return np.array(out).reshape(-1, 3)


def _errors(warp, pair):
    """(material (V,), grasp (G,)) errors in metres, the better node order when the pair is symmetric."""
    import numpy as np

    from ttviz.registration import known_targets

    warped = warp.transform(pair.source_nodes)
    grasp = _grasps(pair.source_traj)
    warped_grasp = warp.transform(grasp) if len(grasp) else grasp
    best = None
    for nodes in (pair.test_nodes, pair.test_nodes[::-1]) if pair.symmetric else (pair.test_nodes,):
        mat = np.linalg.norm(warped - nodes, axis=1)
        gr = np.linalg.norm(warped_grasp - known_targets(grasp, pair.source_nodes, nodes), axis=1)
        if best is None or mat.mean() < best[0].mean():
            best = (mat, gr)
    return best


def _run_methods(pair, methods):
    import time

    out = {}
    for name, fn in methods.items():
        if name == "warp_root" and pair.chain is None:
            continue
        t0 = time.perf_counter()
        warp = fn(pair)
        dt = time.perf_counter() - t0
        out[name] = (*_errors(warp, pair), dt)
    return out


def _methods():
    from ttviz.engine.registrations import method_named
    from ttviz.engine.transfer import fit_composed
    from ttviz.registration import EXECUTION, rope_registration

    def registered(name):
        def fit(p):
            return (
                method_named(name)
                .register(p.source_cloud, p.source_nodes, p.test_cloud, settings=EXECUTION, y_nodes=p.test_nodes)
                .f
            )

        return fit

    def warp_root(pair):
        derived_cloud, derived_nodes, corr_to_root = pair.chain
        reg = method_named("tps_rpm").register(derived_cloud, derived_nodes, pair.test_cloud, settings=EXECUTION)
        return fit_composed(pair.source_cloud, pair.test_cloud, corr_to_root @ reg.corr, settings=EXECUTION)

    return {
        "tps_rpm": registered("tps_rpm"),
        "rope": lambda p: rope_registration(p.source_cloud, p.test_cloud, settings=EXECUTION).f,
        "rope_nodes": registered("rope"),
        "warp_root": warp_root,
        "true_tps": registered("known"),
    }


def _summary(results):
    import numpy as np

    def stats(values):
        v = 1e3 * np.concatenate(values) if values else np.zeros(0)
        if len(v) == 0:
            return None
        return {"median_mm": round(float(np.median(v)), 2), "p90_mm": round(float(np.percentile(v, 90)), 2)}

    out = {}
    for name in dict.fromkeys(k for r in results for k in r):
        rows = [r[name] for r in results if name in r]
        out[name] = {
            "pairs": len(rows),
            "material": stats([r[0] for r in rows]),
            "grasp": stats([r[1] for r in rows]),
            "time_ms_median": round(1e3 * float(np.median([r[2] for r in rows])), 1),
        }
    return out


def _selection(library, tests):
    """For each test: the entry TPS-RPM selection costs choose and the one rope-aware costs choose, each then
    registered rope-aware (execution, entry order from its nodes): material error and whether it is at the test's
    step (the step of the entry TPS-RPM chose for the benchmark pair stands in for the test's own at step 0)."""
    import numpy as np
    from tqdm import tqdm

    from ttviz.registration import (
        EXECUTION,
        SELECTION,
        order_from_nodes,
        order_rope,
        registration_costs,
        rope_registration,
    )

    entries = library.entries
    orders = [order_from_nodes(e.cloud, e.nodes) for e in entries]
    out = {"tests": len(tests)}
    rows = {"tps_rpm": [], "rope": []}
    for pair in tqdm(tests, desc="selection", disable=None):
        allowed = np.asarray(pair.candidates)
        y_order = order_rope(pair.test_cloud)
        tps = np.where(allowed, registration_costs([e.cloud for e in entries], pair.test_cloud, SELECTION), np.inf)
        rope = np.array(
            [
                rope_registration(e.cloud, pair.test_cloud, settings=SELECTION, x_order=o, y_order=y_order).cost
                if ok
                else np.inf
                for e, o, ok in zip(entries, orders, allowed, strict=True)
            ]
        )
        step = entries[int(np.argmin(tps))].step if pair.group == "step0" else int(pair.group[-1])
        for name, costs in (("tps_rpm", tps), ("rope", rope)):
            k = int(np.argmin(costs))
            e = entries[k]
            reg = rope_registration(e.cloud, pair.test_cloud, settings=EXECUTION, x_order=orders[k], y_order=y_order)
            chosen = _Pair(pair.group, e.cloud, e.nodes, e.trajectory, pair.test_cloud, pair.test_nodes, True)
            rows[name].append((_errors(reg.f, chosen)[0], e.step == step))
    for name, r in rows.items():
        errs = 1e3 * np.concatenate([m for m, _ in r])
        out[f"{name}_costs"] = {
            "material_median_mm": round(float(np.median(errs)), 2),
            "material_p90_mm": round(float(np.percentile(errs, 90)), 2),
            "same_step_rate": round(float(np.mean([same for _, same in r])), 3),
        }
    return out


def build_pairs(config: BenchCorrespondenceConfig):
    """(pairs, library): the benchmark's pairs (module docstring) and the library they were drawn from."""
    import numpy as np

    from ttviz.assets import default_eval_tasks, default_library
    from ttviz.engine.registrations import method_named
    from ttviz.engine.transfer import normalise_rows
    from ttviz.errors import InvalidInputError
    from ttviz.library import load_library
    from ttviz.registration import EXECUTION, SELECTION, prepare_library, registration_costs
    from ttviz.scan.pipeline import library_rope_config
    from ttviz.tasks import load_tasks

    library = load_library(config.library or default_library())
    tasks_path = config.tasks or default_eval_tasks()
    tasks = load_tasks(tasks_path)
    if not 1 <= config.n_tasks <= len(tasks):
        raise InvalidInputError(f"n_tasks: expected 1..{len(tasks)} (tasks in {tasks_path}), got {config.n_tasks}")
    rope = library_rope_config(library)
    rngs = np.random.default_rng(config.seed).spawn(config.n_tasks)
    test_nodes = [tasks.initial_nodes[i] for i in range(config.n_tasks)]
    test_clouds = [_observe(n, rng, rope) for n, rng in zip(test_nodes, rngs, strict=True)]
    entries = library.entries
    prepared = prepare_library([e.cloud for e in entries], settings=SELECTION)
    demo_by_entry = {eid: d.id for d in library.demos for eid in d.entry_ids}
    demo_of = np.array([demo_by_entry.get(e.root, e.root) for e in entries])
    pairs = []
    for i in range(config.n_tasks):
        demo = library.demos[int(tasks.source_demo[i])]
        root = library.get(demo.entry_ids[0])
        # The derived entry of the chain: another task state perturbed from the same rope (from the whole file).
        siblings = [j for j in np.flatnonzero(tasks.source_demo == tasks.source_demo[i]) if j != i][:_SIBLINGS]
        chain = None
        if siblings:
            clouds = [
                _observe(tasks.initial_nodes[j], np.random.default_rng([config.seed, int(j)]), rope) for j in siblings
            ]
            k = int(np.argmin(registration_costs(clouds, test_clouds[i], SELECTION)))
            mid = clouds[k]
            corr = method_named("tps_rpm").register(root.cloud, root.nodes, mid, settings=EXECUTION).corr
            chain = (mid, tasks.initial_nodes[siblings[k]], normalise_rows(corr))
        pair = _Pair("perturbed", root.cloud, root.nodes, root.trajectory, test_clouds[i], test_nodes[i], False, chain)
        pairs.append(pair)
    every = np.ones(len(entries), dtype=bool)
    for i in range(config.n_tasks):
        e = entries[int(np.argmin(registration_costs(prepared, test_clouds[i], SELECTION)))]
        pairs.append(_Pair("step0", e.cloud, e.nodes, e.trajectory, test_clouds[i], test_nodes[i], True, None, every))
    for step in (1, 2):
        for i in [i for i, e in enumerate(entries) if e.step == step and e.is_original][: config.n_entries]:
            t = entries[i]
            allowed = demo_of != demo_of[i]
            costs = np.where(allowed, registration_costs(prepared, t.cloud, SELECTION), np.inf)
            e = entries[int(np.argmin(costs))]
            pairs.append(_Pair(f"step{step}", e.cloud, e.nodes, e.trajectory, t.cloud, t.nodes, True, None, allowed))
    return pairs, library


def main(config: BenchCorrespondenceConfig) -> int:
    import json
    import os

    from tqdm import tqdm

    from ttviz.errors import InvalidInputError

    if config.selection_tests < 0 or config.n_entries < 1:
        raise InvalidInputError(
            f"selection_tests, n_entries: expected >= 0 and >= 1, got {config.selection_tests}, {config.n_entries}"
        )
    pairs, library = build_pairs(config)
    methods = _methods()
    by_group: dict[str, list] = {}
    for pair in tqdm(pairs, desc="pairs", disable=None):
        by_group.setdefault(pair.group, []).append(_run_methods(pair, methods))
    selection = {}
    if config.selection_tests:
        for group in ("step0", "step1", "step2"):
            tests = [p for p in pairs if p.group == group][: config.selection_tests]
            selection[group] = _selection(library, tests)
    result = {
        "benchmark": "correspondence",
        "library": str(config.library or "shipped demos/default"),
        "tasks": str(config.tasks or "shipped eval"),
        "n_tasks": config.n_tasks,
        "n_entries": config.n_entries,
        "seed": config.seed,
        "groups": {g: _summary(r) for g, r in by_group.items()},
        "selection": selection,
        "cpu_count": os.cpu_count(),
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    print(json.dumps(result))
    return 0
