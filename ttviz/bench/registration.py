"""`ttviz bench registration`: TPS-RPM timings and library-scoring throughput, printed as one JSON object.

Figures: ms per `tps_rpm_bij` (N = M = points, a fresh pair each repeat, bases included) for SELECTION and EXECUTION,
fast (precision="float32", compiled; 1 thread, and 2: f and g fit at once) and float64; library scoring
(`registration_costs`) in fits/s, one fit being one bidirectional TPS-RPM registration of one entry, for both
precisions, 1 and 2 threads, on a prepared library (each repeat against a fresh test cloud, its preparation included)
and cold (per-cloud caches emptied, the library's preparation included), for `entries` and `big_entries` entries; the
agreement of fast and float64 costs (every scored test cloud); the plain per-pair float64 loop; the compiled kernels'
first call (compilation or cache load). Wall-clock figures are the best repeat; CPU-time ones (this process) are
steadier on a shared machine.
Clouds are deterministic rope-like curves from a seeded generator.
"""

from __future__ import annotations

import os
from dataclasses import dataclass


@dataclass(frozen=True)
class BenchRegistrationConfig:
    """Library sizes, cloud size and repeats of `ttviz bench registration`."""

    entries: int = 150
    """Library entries scored against each test cloud."""
    big_entries: int = 470
    """A second, larger library (bootstrapping grows the library to about this size)."""
    points: int = 150
    """Points per cloud (library clouds have 80-100 % of it, so they differ in size)."""
    repeats: int = 3
    """Timing repeats (the best is reported); each scoring repeat uses a fresh test cloud."""
    plain_entries: int = 30
    """Entries timed in the plain per-pair loop (its fits/s do not depend on the library size)."""
    seed: int = 0
    """Seed of the rope-like cloud generator."""
    task_queries: int = 0
    """Also score this many observed task states per shipped task set against the shipped library, fast and
    float64, and report their agreement (0: skip; 20 gives the tests' 220 queries, minutes of float64)."""


def rope_cloud(rng, n_points: int):
    """(n_points, 3) rope-like surface cloud: a random smooth 1 m curve on a table, points on its upper surface."""
    import numpy as np

    s = np.linspace(0.0, 1.0, 256)
    coef = rng.normal(0.0, 4.0, 3)
    heading = rng.uniform(0, 2 * np.pi) + coef[0] * s + coef[1] * s**2 + coef[2] * np.sin(2 * np.pi * s)
    step = np.diff(s, prepend=0.0)
    center = np.cumsum(np.stack([np.cos(heading) * step, np.sin(heading) * step], axis=1), axis=0)
    along = np.sort(rng.uniform(0.0, 1.0, n_points))
    cx, cy, hd = (np.interp(along, s, v) for v in (center[:, 0], center[:, 1], heading))
    side = rng.uniform(-0.008, 0.008, n_points)
    z = 0.008 + np.sqrt(np.maximum(0.008**2 - side**2, 0.0)) + rng.normal(0.0, 0.001, n_points)
    return np.stack([0.5 + cx - np.sin(hd) * side, cy + np.cos(hd) * side, z], axis=1)


def task_clouds(per_set: int) -> list:
    """Observed clouds of the first `per_set` tasks of every shipped task set, sampled as `RopeWorld.observe` samples
    a settled rope (surface points + noise, voxel-downsampled), each from its task's own seed."""
    import numpy as np

    from ttviz.assets import default_tasks_dir
    from ttviz.sim.config import RopeConfig
    from ttviz.sim.observe import surface_points, voxel_downsample
    from ttviz.tasks import load_tasks

    c = RopeConfig()
    clouds = []
    for path in sorted(default_tasks_dir().glob("*.npz")):
        tasks = load_tasks(path)
        for nodes, seed in zip(tasks.initial_nodes[:per_set], tasks.seeds[:per_set], strict=True):
            rng = np.random.default_rng(int(seed))
            points = surface_points(nodes, c.radius, rng, samples=c.surface_samples, noise=c.surface_noise)
            clouds.append(voxel_downsample(points, c.voxel_size, c.max_points))
    return clouds


def main(config: BenchRegistrationConfig) -> int:
    import dataclasses
    import json
    import time

    import numpy as np

    from ttviz.errors import InvalidInputError
    from ttviz.registration import EXECUTION, SELECTION, batch, prepare_library, registration_costs, tps_rpm_bij
    from ttviz.registration.fast import kernels

    if config.task_queries < 0:
        raise InvalidInputError(f"task_queries: expected >= 0, got {config.task_queries}")
    for name in ("entries", "big_entries", "repeats", "plain_entries"):
        if getattr(config, name) < 1:
            raise InvalidInputError(f"{name}: expected >= 1, got {getattr(config, name)}")
    if config.points < 5:
        raise InvalidInputError(f"points: expected >= 5, got {config.points}")
    rng = np.random.default_rng(config.seed)
    low = max(5, int(0.8 * config.points))
    size = max(config.entries, config.big_entries)
    clouds = [rope_cloud(rng, int(rng.integers(low, config.points + 1))) for _ in range(size)]
    libraries = {"": clouds[: config.entries], "_big": clouds[: config.big_entries]}
    precisions = {"fast": SELECTION, "float64": dataclasses.replace(SELECTION, precision="float64")}
    fresh = iter(rope_cloud(rng, config.points) for _ in range(10**6))

    def timed(fn) -> tuple[float, float]:
        """(wall s, CPU s of this process) of one fn()."""
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        return time.perf_counter() - t0, time.process_time() - c0

    def best(fn, repeats: int) -> tuple[float, float]:
        """Best (wall s, CPU s) of `repeats` calls of fn(), each on fresh inputs."""
        runs = [timed(fn) for _ in range(repeats)]
        return min(w for w, _ in runs), min(c for _, c in runs)

    t0 = time.perf_counter()
    compiled = kernels()
    registration_costs(clouds[:2], clouds[2])
    tps_rpm_bij(clouds[0], clouds[1], settings=EXECUTION)
    first_call_s = time.perf_counter() - t0
    result: dict[str, object] = {
        "benchmark": "registration",
        "compiled_kernels": compiled is not None,
        "kernels_first_call_s": round(first_call_s, 2),
        "entries": config.entries,
        "big_entries": config.big_entries,
        "points": config.points,
        "iterations": SELECTION.n_iter,
    }
    for kind, settings in (("selection", SELECTION), ("execution", EXECUTION)):
        for label, precision, threads in (("fast", "float32", 1), ("fast_2t", "float32", 2), ("float64", "float64", 1)):
            s = dataclasses.replace(settings, precision=precision)
            wall, cpu = best(
                lambda s=s, t=threads: tps_rpm_bij(next(fresh), next(fresh), settings=s, workers=t), config.repeats
            )
            result[f"{kind}_ms_{label}"] = round(wall * 1e3, 2)
            result[f"{kind}_ms_{label}_cpu"] = round(cpu * 1e3, 2)

    def scoring(library, settings, threads: int, tests: list, *, cold: bool) -> tuple[float, float, list]:
        """Best (wall s, CPU s) of scoring `library` against each test cloud, and the costs."""
        costs, runs = [], []
        source = library if cold else prepare_library(library)
        for test in tests:
            if cold:
                batch.clear_caches()
            t0, c0 = time.perf_counter(), time.process_time()
            costs.append(registration_costs(source, test, settings, workers=threads))
            runs.append((time.perf_counter() - t0, time.process_time() - c0))
        return min(w for w, _ in runs), min(c for _, c in runs), costs

    worst, argmin_same, queries = 0.0, 0, 0
    for suffix, lib in libraries.items():
        for threads in (1, 2):
            tests = [next(fresh) for _ in range(config.repeats)]
            costs = {}
            for label, settings in precisions.items():
                wall, cpu, costs[label] = scoring(lib, settings, threads, tests, cold=False)
                result[f"fits_per_s_{label}_{threads}t{suffix}"] = round(len(lib) / wall, 1)
                result[f"fits_per_cpu_s_{label}_{threads}t{suffix}"] = round(len(lib) / cpu, 1)
                wall, _, _ = scoring(lib, settings, threads, [next(fresh)], cold=True)
                result[f"fits_per_s_{label}_{threads}t_cold{suffix}"] = round(len(lib) / wall, 1)
            for fast, exact in zip(costs["fast"], costs["float64"], strict=True):
                worst = max(worst, float(np.max(np.abs(fast - exact) / np.abs(exact))))
                argmin_same += int(np.argmin(fast) == np.argmin(exact))
                queries += 1
            ratio = result[f"fits_per_s_fast_{threads}t{suffix}"] / result[f"fits_per_s_float64_{threads}t{suffix}"]
            result[f"speedup_fast_vs_float64_{threads}t{suffix}"] = round(ratio, 2)
    result["agreement_queries"] = queries
    result["agreement_max_rel_diff"] = worst
    result["agreement_same_argmin"] = argmin_same

    subset, test = clouds[: config.plain_entries], next(fresh)
    plain: list[np.ndarray] = []
    wall, cpu = timed(
        lambda: plain.append(np.array([tps_rpm_bij(x, test, settings=precisions["float64"]).cost for x in subset]))
    )
    batched = registration_costs(subset, test, precisions["float64"])
    result["plain_loop_fits_per_s_float64"] = round(len(subset) / wall, 1)
    result["plain_loop_fits_per_cpu_s_float64"] = round(len(subset) / cpu, 1)
    result["max_rel_diff_batched_vs_plain_float64"] = float(np.max(np.abs(batched - plain[0]) / np.abs(plain[0])))
    if config.task_queries:
        from ttviz.assets import default_library
        from ttviz.library import load_library

        shipped = prepare_library([e.cloud for e in load_library(default_library()).entries], workers=2)
        rel, same = [], 0
        for cloud in task_clouds(config.task_queries):
            exact = registration_costs(shipped, cloud, precisions["float64"], workers=2)
            fast = registration_costs(shipped, cloud, workers=2)
            rel.append(float(np.max(np.abs(fast - exact) / np.abs(exact))))
            same += int(np.argmin(fast) == np.argmin(exact))
        result["task_queries"] = len(rel)
        result["task_max_rel_diff"] = max(rel)
        result["task_median_max_rel_diff"] = float(np.median(rel))
        result["task_queries_within_1e-4"] = int(np.sum(np.array(rel) <= 1e-4))
        result["task_same_argmin"] = same
    result["openblas_num_threads"] = os.environ.get("OPENBLAS_NUM_THREADS")
    result["cpu_count"] = os.cpu_count()
    result["load_average_1min"] = round(os.getloadavg()[0], 2)
    print(json.dumps(result))
    return 0
