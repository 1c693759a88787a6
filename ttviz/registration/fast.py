"""Loading the compiled (numba) kernels, once per process: None, with one warning, where they cannot compile.

Anything that stops numba from compiling and running a module's warm-up (numba or llvmlite missing or broken, no
executable memory) sends its callers to their plain paths: slower, never an error. `kernels()` is the float32
registration path's (`_kernels`: else precision="float32" runs the float64 one); `rope_kernels()` the rope reading's
(`_rope_kernels`: else the plain Python reference, with the same results).
"""

from __future__ import annotations

import contextlib
import functools
import importlib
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
        compiled.warm_up()
    except Exception as exc:  # whatever broke, the plain path still works
        warnings.warn(
            f"ttviz.registration: compiled kernels {name} unavailable ({type(exc).__name__}: {exc}); {fallback}",
            RuntimeWarning,
            stacklevel=5,
        )
        return None
    return compiled
