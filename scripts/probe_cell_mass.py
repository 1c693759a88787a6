"""Probe: does weighting the test cloud's cells by their sample counts steady the execution warp?

States 0..N-1 of the evaluation set, entry fixed (cheapest original under observation seed 0), four observations
(run seeds 0..3). Grasp-point spread between observation pairs, for masses: uniform (the pipeline today),
count (cell mass proportional to its samples), clipped (min(count / median, 1)).
"""
import sys, itertools, json
from dataclasses import replace
import numpy as np
from ttviz.assets import default_library, default_eval_tasks
from ttviz.library import load_library
from ttviz.tasks import load_tasks
from ttviz.sim import RopeConfig, RopeWorld
from ttviz.sim import observe as _observe
from ttviz.engine.attempt import attempt_generators
from ttviz.engine.work import eval_seed
from ttviz.engine.transfer import selection_costs
from ttviz.bench.stability import grasp_points
from ttviz.registration import EXECUTION, SELECTION
from ttviz.registration import rpm
from ttviz.registration.rpm import augment, pairwise_distance, CORR_FLOOR
from ttviz.registration.tps import TpsBasis, UnitBox, unscale_spline


def cells(points, voxel):
    keys = np.floor(points / voxel).astype(np.int64)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3)); np.add.at(sums, inv.ravel(), points)
    return sums / counts[:, None], counts


def balance_m(prob, mass, *, outlier_prior, outlier_frac, iters):
    n, m = prob.shape
    full = np.empty((n + 1, m + 1)); full[:n, :m] = prob
    full[:n, m] = outlier_prior; full[n, :m] = outlier_prior; full[n, m] = outlier_prior * np.sqrt(n * m)
    a = np.ones(n + 1); a[n] = m * outlier_frac
    b = np.ones(m + 1); b[:m] = mass; b[m] = n * outlier_frac
    r, c = np.ones(n + 1), np.empty(m + 1)
    for _ in range(iters):
        c = b / (full.T @ r); r = a / (full @ c)
    return (full * r[:, None] * c[None, :])[:n, :m]


def register(x, y, mass, settings):
    box_x, box_y = UnitBox.of(x, name="x"), UnitBox.of(y, name="y")
    xs, ys = box_x.apply(x), box_y.apply(y)
    bf, bg = TpsBasis(xs, name="x"), TpsBasis(ys, name="y")
    shift = np.median(ys, axis=0) - np.median(xs, axis=0)
    xw, yw = xs + shift, ys - shift
    rho = settings.rot_coefs()
    xl, yr = augment(xs, side="left"), augment(ys, side="right")
    for lam, rad in zip(settings.bend_schedule(), settings.radius_schedule()):
        d = pairwise_distance(augment(xw, side="left"), yr) + pairwise_distance(xl, augment(yw, side="right"))
        corr = balance_m(np.exp(d * (-0.5 / rad)), mass, outlier_prior=settings.outlier_prior,
                         outlier_frac=settings.outlier_frac, iters=settings.sinkhorn_iters) + CORR_FLOOR
        wn, wm = corr.sum(1), corr.sum(0)
        xt = (corr @ ys) / wn[:, None]; yt = (corr.T @ xs) / wm[:, None]
        wf, wg = (wn, wm) if settings.weighted_fit else (None, None)
        xw, zf = bf.fit(xt, bend_coef=lam, rho=rho, weights=wf, name="x")
        yw, zg = bg.fit(yt, bend_coef=lam, rho=rho, weights=wg, name="y")
    return unscale_spline(bf.spline(zf), box_x, box_y)


def main(n_states=20, seeds=(0, 1, 2, 3)):
    lib = load_library(default_library())
    tasks = load_tasks(default_eval_tasks())
    world = RopeWorld(RopeConfig()); pristine = world.get_state(); c = world.config
    settings = replace(EXECUTION, precision="float64")
    originals = list(lib.entries)
    modes = ("uniform", "count", "clipped")
    spreads = {m: [] for m in modes}
    check = []
    for s in range(n_states):
        obs = []
        for seed in seeds:
            world.set_state(pristine)
            rng, _ = attempt_generators(eval_seed(seed, s))
            world.reset(tasks.initial_nodes[s]); world.move_grippers_away()
            pts = _observe.surface_points(world.rope_nodes(), c.radius, rng, samples=c.surface_samples, noise=c.surface_noise)
            cloud, counts = cells(pts, c.voxel_size)
            if len(counts) > c.max_points:
                continue
            obs.append((cloud, counts))
        costs = selection_costs([e.cloud for e in originals], [obs[0][0]], cost_grids=1, settings=SELECTION)
        entry = originals[int(np.argmin(costs))]
        gp = grasp_points(entry.trajectory)
        for mode in modes:
            warped = []
            for cloud, counts in obs:
                if mode == "uniform":
                    mass = np.ones(len(counts))
                elif mode == "count":
                    mass = counts / counts.mean()
                else:
                    mass = np.minimum(counts / np.median(counts), 1.0)
                    mass *= len(mass) / mass.sum()
                f = register(entry.cloud, cloud, mass, settings)
                warped.append(f.transform(gp))
            if mode == "uniform" and not check:
                ref = rpm.tps_rpm_bij(entry.cloud, obs[0][0], settings=settings).f.transform(gp)
                check.append(float(np.abs(ref - warped[0]).max()))
            for a, b in itertools.combinations(range(len(warped)), 2):
                spreads[mode].extend((1000 * np.linalg.norm(warped[a] - warped[b], axis=1)).tolist())
        print(s, entry.id, {m: round(float(np.median(spreads[m][-6 * len(gp):])), 1) for m in modes}, flush=True)
    out = {m: {"median_mm": float(np.median(v)), "p90_mm": float(np.percentile(v, 90)), "n": len(v)} for m, v in spreads.items()}
    out["uniform_vs_pipeline_max_abs"] = check
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 20)
