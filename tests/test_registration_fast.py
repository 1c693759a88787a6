"""The compiled float32 registration path pinned to the float64 numpy path: exp, costs, argmin on task clouds, fits,
thread-count independence, and the fallback without numba."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

from ttviz.bench.registration import rope_cloud, task_clouds
from ttviz.errors import InvalidInputError
from ttviz.registration import (
    EXECUTION,
    SELECTION,
    RegistrationSettings,
    prepare_library,
    registration_costs,
    tps_rpm_bij,
)
from ttviz.registration import fast as fast_module
from ttviz.registration.tps import TpsBasis, UnitBox

F64_SELECTION = dataclasses.replace(SELECTION, precision="float64")
F64_EXECUTION = dataclasses.replace(EXECUTION, precision="float64")


@pytest.fixture(scope="module")
def compiled():
    module = fast_module.kernels()
    assert module is not None, "numba is a dependency: the compiled kernels must load here"
    return module


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(a) - b) / np.abs(b)))


def test_exp32_matches_np_exp(compiled) -> None:
    rng = np.random.default_rng(0)
    x = np.concatenate(
        [np.linspace(-87.33, 0.0, 200_001), rng.uniform(-87.33, 0.0, 100_000), [0.0, -0.0, -1e-8, -87.3, 1.0, 10.0]]
    ).astype(np.float32)
    ref = np.exp(x.astype(np.float64))
    assert _rel(compiled.exp32_array(x), ref) <= 4e-7  # ≈ 3 float32 ulp
    # Below 2^-126 (where float32 turns subnormal) the kernel returns exactly 0.
    tiny = np.array([-87.34, -88.0, -1e4, -np.inf], dtype=np.float32)
    np.testing.assert_array_equal(compiled.exp32_array(tiny), 0.0)
    assert np.all(np.exp(tiny.astype(np.float64)) < np.finfo(np.float32).tiny)


def _library_and_tests(seed: int, entries: int, tests: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    lib = [rope_cloud(rng, int(n)) for n in rng.integers(40, 81, entries)]
    flat = rope_cloud(rng, 50)
    flat[:, 2] = 0.01  # coplanar: the rank-deficient fit operator
    return [*lib, flat], [rope_cloud(rng, int(n)) for n in rng.integers(50, 91, tests)]


@pytest.mark.parametrize("cost", ["bending", "objective"])
def test_fast_scoring_matches_float64(compiled, cost: str) -> None:
    lib, tests = _library_and_tests(20, 9, 3)
    fast = dataclasses.replace(SELECTION, cost=cost)
    exact = dataclasses.replace(F64_SELECTION, cost=cost)
    prepared = prepare_library(lib, settings=fast)
    for test in tests:
        expected = registration_costs(prepared, test, exact)
        costs = registration_costs(prepared, test, fast)
        assert costs.shape == (10,)
        assert _rel(costs, expected) <= 1e-4
        assert np.argmin(costs) == np.argmin(expected)


def test_fast_costs_do_not_depend_on_threads(compiled) -> None:
    lib, (test, *_) = _library_and_tests(21, 7, 1)
    costs = registration_costs(lib, test)
    for workers in (2, 3, 8):
        np.testing.assert_array_equal(registration_costs(lib, test, workers=workers), costs)
    np.testing.assert_array_equal(registration_costs([c.copy() for c in lib], test.copy()), costs)


def test_a_test_cloud_without_a_fit_operator_is_rejected_alike_by_every_thread_count(compiled) -> None:
    lib, (test, *_) = _library_and_tests(25, 5, 1)
    flat = np.c_[test[:, :2], np.zeros(len(test))]  # coplanar, and no rotation penalty on z
    settings = dataclasses.replace(SELECTION, rot_coef=(1e-3, 1e-3, 0.0))
    for workers in (1, 2, 3):
        with pytest.raises(InvalidInputError, match=r"^test_cloud: points are coplanar or collinear"):
            registration_costs(lib[:-1], flat, settings, workers=workers)  # (the last entry is coplanar too)


@pytest.mark.parametrize("settings", [SELECTION, EXECUTION], ids=["selection", "execution"])
def test_fast_pair_registration_matches_float64(compiled, settings) -> None:
    rng = np.random.default_rng(22)
    x, y = rope_cloud(rng, 90), rope_cloud(rng, 80)
    exact = tps_rpm_bij(x, y, settings=dataclasses.replace(settings, precision="float64"))
    infos = []
    reg = tps_rpm_bij(x, y, settings=settings, iter_callback=infos.append)
    assert _rel(reg.cost, exact.cost) <= 1e-4
    assert _rel(reg.trace.cost, exact.trace.cost) <= 1e-4
    np.testing.assert_allclose(reg.corr, exact.corr, atol=1e-4)
    np.testing.assert_allclose(reg.f.transform(x), exact.f.transform(x), atol=1e-5)  # metres
    np.testing.assert_allclose(reg.g.transform(y), exact.g.transform(y), atol=1e-5)
    np.testing.assert_allclose(infos[-1].x_warped, reg.f.transform(x), atol=1e-9)
    np.testing.assert_array_equal(infos[-1].corr, reg.corr)
    again = tps_rpm_bij(x, y, settings=settings)
    assert again.cost == reg.cost
    np.testing.assert_array_equal(again.corr, reg.corr)


@pytest.mark.parametrize("sides", ["y", "both"])
@pytest.mark.parametrize("settings", [SELECTION, EXECUTION], ids=["selection", "execution"])
def test_fast_pair_registration_with_masses_matches_float64(compiled, settings, sides) -> None:
    rng = np.random.default_rng(27)
    x, y = rope_cloud(rng, 90), rope_cloud(rng, 80)
    counts = {"y_mass": rng.integers(1, 40, 80)}  # a voxel cloud's sample counts
    if sides == "both":
        counts["x_mass"] = rng.integers(1, 40, 90)
    exact = tps_rpm_bij(x, y, settings=dataclasses.replace(settings, precision="float64"), **counts)
    reg = tps_rpm_bij(x, y, settings=settings, **counts)
    assert _rel(reg.cost, exact.cost) <= 1e-4
    assert _rel(reg.trace.cost, exact.trace.cost) <= 1e-4
    np.testing.assert_allclose(reg.corr, exact.corr, atol=1e-4)
    np.testing.assert_allclose(reg.f.transform(x), exact.f.transform(x), atol=1e-5)  # metres
    np.testing.assert_allclose(reg.g.transform(y), exact.g.transform(y), atol=1e-5)
    # The masses matter (so the agreement above is not that of two unweighted fits).
    plain = tps_rpm_bij(x, y, settings=settings)
    assert np.abs(plain.corr - reg.corr).max() > 1e-2
    for workers in (2, 3):
        again = tps_rpm_bij(x, y, settings=settings, workers=workers, **counts)
        np.testing.assert_array_equal(again.corr, reg.corr)


@pytest.mark.parametrize("settings", [SELECTION, EXECUTION], ids=["selection", "execution"])
def test_pair_registration_does_not_depend_on_threads(compiled, settings) -> None:
    rng = np.random.default_rng(26)
    x, y = rope_cloud(rng, 90), rope_cloud(rng, 80)
    reg = tps_rpm_bij(x, y, settings=settings)
    for workers, callback in ((2, None), (3, None), (2, lambda info: None)):
        again = tps_rpm_bij(x, y, settings=settings, workers=workers, iter_callback=callback)
        for a, b in ((again.f.w, reg.f.w), (again.g.lin, reg.g.lin), (again.corr, reg.corr)):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(again.trace.cost, reg.trace.cost)


def test_a_fit_that_is_not_positive_definite_is_rejected_by_every_thread_count(
    compiled, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(27)
    x, y = rope_cloud(rng, 60), rope_cloud(rng, 60)
    schedule = RegistrationSettings.bend_schedule
    monkeypatch.setattr(RegistrationSettings, "bend_schedule", lambda self: -schedule(self))  # λ < 0: indefinite
    for workers in (1, 2):
        with pytest.raises(InvalidInputError, match=r"^x: the TPS fit is singular"):
            tps_rpm_bij(x, y, settings=EXECUTION, workers=workers)


_CONCURRENT_REGISTRATIONS = """
import threading
import numba
import numpy as np
from ttviz.bench.registration import rope_cloud
from ttviz.registration import EXECUTION, tps_rpm_bij
rng = np.random.default_rng(29)
x, y = rope_cloud(rng, 60), rope_cloud(rng, 60)
reference = tps_rpm_bij(x, y, settings=EXECUTION).cost
costs = []
def register(workers):
    for _ in range(5):
        costs.append(tps_rpm_bij(x, y, settings=EXECUTION, workers=workers).cost)
threads = [threading.Thread(target=register, args=(w,)) for w in (1, 2, 2, 1)]
for t in threads:
    t.start()
for t in threads:
    t.join()
print(numba.threading_layer(), len(costs), all(c == reference for c in costs))
"""


@pytest.mark.parametrize("layer", ["omp", "workqueue"])
def test_registrations_from_several_threads_at_once(compiled, layer: str) -> None:
    # workqueue aborts the process on concurrent parallel launches unless they take turns (`fast.parallel_threads`)
    env = {**os.environ, "NUMBA_THREADING_LAYER": layer}
    proc = subprocess.run(
        [sys.executable, "-c", _CONCURRENT_REGISTRATIONS], env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == [layer, "20", "True"]


@pytest.mark.parametrize("workers", [0, True, 1.5])
def test_bad_worker_counts_are_rejected(workers) -> None:
    x = rope_cloud(np.random.default_rng(28), 20)
    with pytest.raises(InvalidInputError, match=r"^workers: expected an integer >= 1"):
        tps_rpm_bij(x, x, workers=workers)


def test_compiled_value_fit_matches_numpy_fit(compiled) -> None:
    rng = np.random.default_rng(23)
    x = rope_cloud(rng, 70)
    basis = TpsBasis(UnitBox.of(x).apply(x))
    rho = EXECUTION.rot_coefs()
    target = basis.x + rng.normal(0.0, 0.01, basis.x.shape)
    weights = rng.uniform(1e-3, 1.0, len(x))
    g, a = basis.values_operators
    g_rot, h = basis.rotation_terms(rho)
    for lam in (10.0, 0.01):
        values, z = basis.fit(target, bend_coef=lam, rho=rho, weights=weights)
        out = np.empty_like(target)
        bend = compiled.value_fit(g, g_rot, np.ascontiguousarray(a[1:4]), rho, h, lam, weights, target, out)
        np.testing.assert_allclose(out, values, rtol=0, atol=1e-12)
        assert bend == pytest.approx(basis.bending(z), rel=1e-10)
        np.testing.assert_allclose(basis.z_of_values(out), z, atol=1e-9)


def test_bad_precision_is_rejected() -> None:
    with pytest.raises(InvalidInputError, match=r"settings\.precision: expected one of \('float32', 'float64'\)"):
        dataclasses.replace(SELECTION, precision="float16")


def test_without_numba_float32_falls_back_to_float64_with_one_warning(monkeypatch: pytest.MonkeyPatch) -> None:
    lib, (test, *_) = _library_and_tests(24, 3, 1)
    expected = registration_costs(lib, test, F64_SELECTION)
    monkeypatch.setitem(sys.modules, "numba", None)  # `import numba` raises ImportError
    monkeypatch.delitem(sys.modules, "ttviz.registration._kernels", raising=False)
    monkeypatch.setattr(fast_module, "_LOADED", {})
    with pytest.warns(
        RuntimeWarning, match=r'compiled kernels _kernels unavailable \(ModuleNotFoundError.*precision="float32" runs'
    ):
        costs = registration_costs(lib, test)
    np.testing.assert_array_equal(costs, expected)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        reg = tps_rpm_bij(lib[0], test, settings=EXECUTION)
        np.testing.assert_array_equal(registration_costs(lib, test), expected)
    assert reg.cost == tps_rpm_bij(lib[0], test, settings=F64_EXECUTION).cost


@pytest.mark.slow
def test_fast_scoring_agrees_with_float64_on_task_clouds_against_the_shipped_library(compiled) -> None:
    from ttviz.assets import default_library
    from ttviz.library import load_library

    library = prepare_library([e.cloud for e in load_library(default_library()).entries])
    queries = task_clouds(per_set=20)
    assert len(queries) >= 200
    worst = []
    for i, cloud in enumerate(queries):
        expected = registration_costs(library, cloud, F64_SELECTION, workers=2)
        costs = registration_costs(library, cloud, workers=2)
        worst.append(_rel(costs, expected))
        assert np.argmin(costs) == np.argmin(expected), f"query {i}"
    # The last annealing iterations (radius 0.005, λ = 1e-3) amplify any perturbation ~1e5-fold on some of these
    # clouds (moving the test points of query 8 by 10 nm changes its float64 costs by up to 8.9e-4), so float32
    # rounding passes 1e-4 on a few queries: most are far below.
    assert max(worst) <= 2e-3  # measured: 6.6e-4
    assert np.median(worst) <= 1e-5  # measured: 2.1e-6
    assert np.mean(np.array(worst) <= 1e-4) >= 0.95  # measured: 218 of 220


def _blas_threads() -> list[int]:
    from threadpoolctl import threadpool_info

    return [info["num_threads"] for info in threadpool_info() if info["user_api"] == "blas"]


def test_compiled_paths_run_blas_single_threaded_and_restore_it(compiled) -> None:
    from threadpoolctl import threadpool_limits

    x, y = (rope_cloud(np.random.default_rng(s), 40) for s in (31, 32))
    seen: list[list[int]] = []
    with threadpool_limits(limits=2, user_api="blas"):
        before = _blas_threads()
        assert before and all(n == 2 for n in before)
        tps_rpm_bij(x, y, settings=SELECTION, iter_callback=lambda info: seen.append(_blas_threads()))
        with fast_module.single_threaded_blas():
            with fast_module.single_threaded_blas():  # nested blocks share one limit
                registration_costs([x], y, workers=2)
            inner = _blas_threads()
        assert _blas_threads() == before  # restored by the outermost block only
        tps_rpm_bij(x, y, settings=F64_SELECTION, iter_callback=lambda info: seen.append(_blas_threads()))
    assert all(n == 1 for threads in seen[: SELECTION.n_iter] for n in threads)
    assert all(n == 1 for n in inner)
    assert seen[SELECTION.n_iter :] == [before] * SELECTION.n_iter  # the float64 path keeps BLAS as it is


_COSTS_AND_MISSES = """
import numpy as np
from ttviz.assets import default_library
from ttviz.library import load_library
from ttviz.registration import EXECUTION, registration_costs, tps_rpm_bij
from ttviz.registration import _kernels, fast
clouds = [e.cloud for e in load_library(default_library()).entries]
test = clouds[5] + np.random.default_rng(0).normal(0.0, 0.003, clouds[5].shape)
costs = [*registration_costs(clouds, test, workers=2), tps_rpm_bij(clouds[0], test, settings=EXECUTION).cost]
print(sum(sum(d.stats.cache_misses.values()) for d in fast._dispatchers(_kernels)), np.array(costs).tobytes().hex())
"""


@pytest.mark.slow
def test_the_process_that_finds_the_cache_cold_gets_the_costs_every_later_process_gets(tmp_path) -> None:
    # numba's fresh fastmath code and the code it loads from its cache differ in some costs' last bit: the first
    # process has the kernels compiled in a child and loads them from the cache, compiling nothing itself.
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    runs = [
        subprocess.run([sys.executable, "-c", _COSTS_AND_MISSES], env=env, capture_output=True, text=True, timeout=900)
        for _ in range(2)
    ]
    assert all(p.returncode == 0 for p in runs), runs[0].stderr[-2000:] + runs[1].stderr[-2000:]
    (cold_misses, cold), (warm_misses, warm) = (p.stdout.split() for p in runs)
    assert cold_misses == warm_misses == "0"
    assert cold == warm


def test_a_failed_warming_child_warns_and_the_kernels_still_load(compiled, monkeypatch: pytest.MonkeyPatch) -> None:
    def failing_run(args, **kwargs):
        return subprocess.CompletedProcess(args, 1, "", "boom")

    monkeypatch.setattr(fast_module, "_cache_warm", lambda module: False)
    monkeypatch.setattr(fast_module.subprocess, "run", failing_run)
    with pytest.warns(RuntimeWarning, match=r"child process failed \(exit status 1: boom\).*differ in the last bit"):
        assert fast_module._load("_kernels", "unused") is compiled
