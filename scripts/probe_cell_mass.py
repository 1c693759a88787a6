"""Probe: does weighting voxel cells by their sample counts steady the execution warp? (method §10)

Evaluation states 0..N-1, the entry fixed (the cheapest entry of the shipped library under run seed 0), four
observations (run seeds 0..3), the execution registration alone (float64 reference path, masses in its Sinkhorn).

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
from ttviz.registration.rpm import CORR_FLOOR, augment, pairwise_distance
from ttviz.registration.tps import TpsBasis, UnitBox, unscale_spline
from ttviz.sim import RopeConfig, RopeWorld
from ttviz.sim import observe as _observe
from ttviz.tasks import load_tasks


def balance_masses(prob, x_mass, y_mass, *, outlier_prior, outlier_frac, iters):
    """`rpm.balance` with row masses x_mass (N,) and column masses y_mass (M,)."""
    n, m = prob.shape
    full = np.empty((n + 1, m + 1))
    full[:n, :m] = prob
    full[:n, m] = full[n, :m] = outlier_prior
    full[n, m] = outlier_prior * np.sqrt(n * m)
    a, b = np.append(x_mass, m * outlier_frac), np.append(y_mass, n * outlier_frac)
    r = np.ones(n + 1)
    for _ in range(iters):
        c = b / (full.T @ r)
        r = a / (full @ c)
    return (full * r[:, None] * c[None, :])[:n, :m]


def register(x, y, x_mass, y_mass, settings):
    """f: x (N,3) -> y (M,3) of `rpm._run_numpy` with masses on both sides."""
    box_x, box_y = UnitBox.of(x, name="x"), UnitBox.of(y, name="y")
    xs, ys = box_x.apply(x), box_y.apply(y)
    bf, bg = TpsBasis(xs, name="x"), TpsBasis(ys, name="y")
    shift = np.median(ys, axis=0) - np.median(xs, axis=0)
    xw, yw = xs + shift, ys - shift
    rho = settings.rot_coefs()
    xl, yr = augment(xs, side="left"), augment(ys, side="right")
    for lam, rad in zip(settings.bend_schedule(), settings.radius_schedule(), strict=True):
        d = pairwise_distance(augment(xw, side="left"), yr) + pairwise_distance(xl, augment(yw, side="right"))
        corr = balance_masses(
            np.exp(d * (-0.5 / rad)), x_mass, y_mass, outlier_prior=settings.outlier_prior,
            outlier_frac=settings.outlier_frac, iters=settings.sinkhorn_iters,
        ) + CORR_FLOOR  # fmt: skip
        wn, wm = corr.sum(1), corr.sum(0)
        xw, zf = bf.fit((corr @ ys) / wn[:, None], bend_coef=lam, rho=rho, weights=wn, name="x")
        yw, _ = bg.fit((corr.T @ xs) / wm[:, None], bend_coef=lam, rho=rho, weights=wm, name="y")
    return unscale_spline(bf.spline(zf), box_x, box_y)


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
                w = register(source, cloud, x_mass, y_mass / y_mass.mean(), settings).transform(grasps)
                warped.append(w)
                offset[mode].extend(1e3 * line_distance(w, nodes))
            if mode == "uniform" and not sides and s == 0:  # the probe's registration is the pipeline's
                ref = rpm.tps_rpm_bij(entry.cloud, observations[0][0], settings=settings).f.transform(grasps)
                assert np.array_equal(ref, warped[0]), "the probe's uniform registration differs from tps_rpm_bij"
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
