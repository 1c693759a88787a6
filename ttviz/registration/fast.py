"""Loading the compiled (numba) kernels, once per process: None, with one warning, where they cannot compile.

Anything that stops numba from compiling and running a module's warm-up (numba or llvmlite missing or broken, no
executable memory) sends its callers to their plain paths: slower, never an error. `kernels()` is the float32
registration path's (`_kernels`: else precision="float32" runs the float64 one); `rope_kernels()` the rope reading's
(`_rope_kernels`: else the plain Python reference, with the same results).

The float32 kernels are compiled with fastmath, and numba's freshly compiled code and the code it later loads from
its on-disk cache round some sums differently (a cost's last bit, measured on 4 of 108 library entries). So that a
process's results never depend on whether it was the one that compiled them, a process that finds those kernels'
cache cold compiles them in a child process first (`warm_paths`), and then loads them from the cache like every later
process: a run's workers, a replay and the app agree bit for bit.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import os
import subprocess
import sys
import threading
import warnings
from collections.abc import Iterator
from types import ModuleType

# The kernels' vector loops run over rows padded to a multiple of this many floats (no scalar remainder loop).
LANES = 32
_LOCK = threading.Lock()
_LOADED: dict[str, ModuleType | None] = {}
# numba's "workqueue" threading layer (the one left where neither OpenMP nor TBB loads) aborts the process when two
# threads launch parallel kernels at once; its launches take turns here.
_WORKQUEUE_TURN = threading.Lock()
# Set in the child that warms the kernels' cache (`_warm_in_child`): it compiles in-process.
_WARMING = "TTVIZ_WARMING_KERNELS"


def njit_cached(**options):
    """`numba.njit(**options)` with the on-disk cache, where a cache directory is writable (a read-only install
    with no home compiles in each process instead). For the kernel modules; numba is imported only here."""
    import numba

    def wrap(fn):
        try:
            return numba.njit(cache=True, **options)(fn)
        except RuntimeError:
            return numba.njit(cache=False, **options)(fn)

    return wrap


@contextlib.contextmanager
def parallel_threads(count: int) -> Iterator[None]:
    """Parallel kernels called from this thread inside the block use `count` threads (at most numba's pool)."""
    import numba

    previous = numba.get_num_threads()
    numba.set_num_threads(max(1, min(count, numba.config.NUMBA_NUM_THREADS)))
    turn = _WORKQUEUE_TURN if numba.threading_layer() == "workqueue" else contextlib.nullcontext()
    try:
        with turn:
            yield
    finally:
        numba.set_num_threads(previous)


_BLAS_LOCK = threading.Lock()
_blas_users = 0
_blas_limit: object = None


@functools.cache
def _blas_controller() -> object:
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """BLAS and LAPACK (every loaded library) run on one thread while any thread is inside such a block.

    For the compiled paths: their BLAS work (N ≈ 150: bases, Cholesky factorisations) gains nothing from BLAS's own
    threads, and those threads, spinning between calls, starve numba's (an execution registration with its two fits
    at once: 25 ms with BLAS threads, 11.7 ms without). Nested and concurrent blocks share one limit, restored when
    the last one leaves.
    """
    global _blas_users, _blas_limit
    with _BLAS_LOCK:
        if _blas_users == 0:
            _blas_limit = _blas_controller().limit(limits=1, user_api="blas")  # type: ignore[attr-defined]
        _blas_users += 1
    try:
        yield
    finally:
        with _BLAS_LOCK:
            _blas_users -= 1
            if _blas_users == 0:
                _blas_limit.restore_original_limits()  # type: ignore[attr-defined]
                _blas_limit = None


def kernels() -> ModuleType | None:
    """The `_kernels` module, or None where it cannot compile (warned once per process)."""
    return _compiled("_kernels", 'precision="float32" runs the float64 path instead')


def rope_kernels() -> ModuleType | None:
    """The `_rope_kernels` module, or None where it cannot compile (warned once per process)."""
    return _compiled("_rope_kernels", "order_rope runs its plain Python path instead (same results, slower)")


def _compiled(name: str, fallback: str) -> ModuleType | None:
    with _LOCK:
        if name not in _LOADED:
            _LOADED[name] = _load(name, fallback)
        return _LOADED[name]


def _load(name: str, fallback: str) -> ModuleType | None:
    try:
        compiled = importlib.import_module(f"ttviz.registration.{name}")
        if name == "_kernels" and not os.environ.get(_WARMING) and not _cache_warm(compiled):
            _warm_in_child()
        compiled.warm_up()
    except Exception as exc:  # whatever broke, the plain path still works
        warnings.warn(
            f"ttviz.registration: compiled kernels {name} unavailable ({type(exc).__name__}: {exc}); {fallback}",
            RuntimeWarning,
            stacklevel=5,
        )
        return None
    return compiled


def _dispatchers(module: ModuleType) -> list[object]:
    import numba

    return [f for f in vars(module).values() if isinstance(f, numba.core.registry.CPUDispatcher)]


def _cache_warm(module: ModuleType) -> bool:
    """Whether every cached kernel of `module` that is not inlined into the others has a current on-disk index with
    at least one signature (numba empties an index whose source changed; True where caching is off: every process
    then compiles, all alike)."""
    for dispatcher in _dispatchers(module):
        index = getattr(getattr(dispatcher, "_cache", None), "_cache_file", None)
        inlined = dispatcher.targetoptions.get("inline") == "always"  # type: ignore[attr-defined]
        if index is not None and not inlined and not index._load_index():
            return False
    return True


def _warm_in_child() -> None:
    """Compile and cache the float32 kernels in a child process (`warm_paths`). Where the child fails, this process
    compiles them itself, with a warning: its costs may then differ in the last bit from other processes'."""
    code = "from ttviz.registration.fast import warm_paths; warm_paths()"
    try:
        proc = subprocess.run(
            [sys.executable, "-c", code], env=os.environ | {_WARMING: "1"}, capture_output=True, text=True, timeout=900
        )
        failure = None if proc.returncode == 0 else f"exit status {proc.returncode}: {proc.stderr[-500:]}"
    except (OSError, subprocess.TimeoutExpired) as exc:
        failure = f"{type(exc).__name__}: {exc}"
    if failure is not None:
        warnings.warn(
            f"ttviz.registration: compiling the float32 kernels in a child process failed ({failure}); this process "
            "compiles them itself, and its costs may differ in the last bit from those of processes that load them "
            "from numba's cache",
            RuntimeWarning,
            stacklevel=6,
        )


def warm_paths() -> None:
    """Run every compiled float32 registration path once on a toy problem (selection scoring with and without
    masses, a short list, 1 and 2 threads; both-way fits with the selection and execution settings), so that each
    kernel signature the engine calls is compiled and cached. Inputs come read-only and writable, as the engine's do."""
    import numpy as np

    from ttviz.registration.batch import prepare_library, registration_costs
    from ttviz.registration.rpm import tps_rpm_bij
    from ttviz.registration.settings import EXECUTION, SELECTION

    rng = np.random.default_rng(0)
    clouds = [0.1 * rng.normal(size=(n, 3)) for n in (12, 15, 18)]
    test = 0.1 * rng.normal(size=(14, 3))
    frozen_x, frozen_y = clouds[0].copy(), test.copy()
    frozen_x.flags.writeable = frozen_y.flags.writeable = False
    x_mass, y_mass = [np.ones(len(c)) for c in clouds], np.ones(len(test))
    library = prepare_library(clouds)
    for workers in (1, 2):
        for y in (test, frozen_y):
            registration_costs(library, y, workers=workers)
            registration_costs(library, y, workers=workers, entries=np.array([0, 2]), x_mass=x_mass, y_mass=y_mass)
            for x in (clouds[0], frozen_x):
                for settings in (SELECTION, EXECUTION):
                    tps_rpm_bij(x, y, settings=settings, workers=workers)
                    tps_rpm_bij(x, y, settings=settings, workers=workers, x_mass=x_mass[0], y_mass=y_mass)
