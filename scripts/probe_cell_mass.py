"""Probe: does weighting voxel cells by their sample counts steady the execution warp? (method §10)

Evaluation states 0..N-1, the entry fixed (the cheapest entry of the shipped library under run seed 0), four
observations (run seeds 0..3), the execution registration alone (`tps_rpm_bij` on the float64 reference path, with
its x_mass / y_mass).

  python scripts/probe_cell_mass.py [N]          test-cell masses: uniform (equals the pipeline bit for bit),
                                                 samples, min(samples / median, 1) (scaled to mean 1, as
                                                 tps_rpm_bij scales y_mass); the entry's stored cloud
  python scripts/probe_cell_mass.py [N] --sides  the entry's state observed again so that its cells have counts:
                                                 uniform, test side weighted, both sides weighted

Prints, per state and overall, the grasp-point spread over every pair of observations (mm) and, with --sides, the
warped grasp points' distance from the test rope's centre line (mm).
"""

import itertools
import json
import sys
from dataclasses import replace

import numpy as np

from ttviz.assets import default_eval_tasks, default_library
from ttviz.bench.stability import grasp_points
from ttviz.engine.attempt import attempt_generators
from ttviz.engine.transfer import selection_costs
from ttviz.engine.work import eval_seed
from ttviz.geometry import voxel_cells
from ttviz.library import load_library
from ttviz.registration import EXECUTION, SELECTION, rpm
from ttviz.sim import RopeConfig, RopeWorld
from ttviz.sim import observe as _observe
from ttviz.tasks import load_tasks


def line_distance(points, nodes):
    """(P,) distances of points (P,3) from the polyline nodes (V,3)."""
    a, ab = nodes[:-1], np.diff(nodes, axis=0)
    t = np.clip(np.einsum("pkd,kd->pk", points[:, None] - a[None], ab) / np.sum(ab * ab, 1), 0.0, 1.0)
    return np.linalg.norm(points[:, None] - (a[None] + t[..., None] * ab[None]), axis=2).min(1)


def main(n_states: int, sides: bool, seeds=(0, 1, 2, 3)) -> None:
    library = load_library(default_library())
    tasks = load_tasks(default_eval_tasks())
    world = RopeWorld(RopeConfig())
    pristine, c = world.get_state(), world.config
    settings = replace(EXECUTION, precision="float64")
    modes = ("uniform", "test", "both") if sides else ("uniform", "samples", "clipped")
    spread = {m: [] for m in modes}
    offset = {m: [] for m in modes}

    def observe(nodes, rng):
        points = _observe.surface_points(nodes, c.radius, rng, samples=c.surface_samples, noise=c.surface_noise)
        cloud, counts = voxel_cells(points, c.voxel_size, c.max_points)
        return cloud, counts.astype(np.float64)

    for s in range(n_states):
        observations = []
        for seed in seeds:
            world.set_state(pristine)
            rng, _ = attempt_generators(eval_seed(seed, s))
            world.reset(tasks.initial_nodes[s])
            world.move_grippers_away()
            nodes = world.rope_nodes()
            observations.append((*observe(nodes, rng), nodes))
        costs = selection_costs([e.cloud for e in library.entries], [observations[0][0]], settings=SELECTION)
        entry = library.entries[int(np.argmin(costs))]
        source, source_counts = observe(entry.nodes, np.random.default_rng(1000 + s)) if sides else (entry.cloud, None)
        grasps = grasp_points(entry.trajectory)
        for mode in modes:
            warped = []
            for cloud, counts, nodes in observations:
                x_mass = source_counts / source_counts.mean() if mode == "both" else np.ones(len(source))
                y_mass = {"uniform": np.ones(len(cloud)), "clipped": np.minimum(counts / np.median(counts), 1.0)}.get(
                    mode, counts / counts.mean()
                )
                w = rpm.tps_rpm_bij(source, cloud, settings=settings, x_mass=x_mass, y_mass=y_mass).f.transform(grasps)
                warped.append(w)
                offset[mode].extend(1e3 * line_distance(w, nodes))
            for a, b in itertools.combinations(range(len(warped)), 2):
                spread[mode].extend(1e3 * np.linalg.norm(warped[a] - warped[b], axis=1))
        k = len(grasps)
        per_state = {m: round(float(np.median(spread[m][-6 * k :])), 1) for m in modes}
        print(s, entry.id, "spread mm", per_state, flush=True)

    def figures(v):
        return {"median_mm": float(np.median(v)), "p90_mm": float(np.percentile(v, 90)), "n": len(v)}

    out = {m: {"spread": figures(spread[m])} | ({"offset_from_rope": figures(offset[m])} if sides else {})
           for m in modes}  # fmt: skip
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--sides"]
    main(int(args[0]) if args else 20, "--sides" in sys.argv[1:])
