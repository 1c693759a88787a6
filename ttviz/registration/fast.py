"""Loading the compiled (numba) kernels, once per process: None, with one warning, where they cannot compile.

Anything that stops numba from compiling and running a module's warm-up (numba or llvmlite missing or broken, no
executable memory) sends its callers to their plain paths: slower, never an error. `kernels()` is the float32
registration path's (`_kernels`: else precision="float32" runs the float64 one); `rope_kernels()` the rope reading's
(`_rope_kernels`: else the plain Python reference, with the same results).
"""

from __future__ import annotations

import importlib
import threading
import warnings
from types import ModuleType

# The kernels' vector loops run over rows padded to a multiple of this many floats (no scalar remainder loop).
LANES = 32
_LOCK = threading.Lock()
_LOADED: dict[str, ModuleType | None] = {}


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
