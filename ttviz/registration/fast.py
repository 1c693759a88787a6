"""The compiled kernels behind `precision="float32"`, loaded once per process (None, with one warning, without numba).

Anything that stops numba from compiling and running a probe kernel (numba or llvmlite missing or broken, no
executable memory) sends the float32 path to the float64 one: slower, never an error.
"""

from __future__ import annotations

import importlib
import threading
import warnings
from types import ModuleType

import numpy as np

# The kernels' vector loops run over rows padded to a multiple of this many floats (no scalar remainder loop).
LANES = 32
_LOCK = threading.Lock()
_LOADED: dict[str, ModuleType | None] = {}


def kernels() -> ModuleType | None:
    """The `_kernels` module, or None where it cannot compile (warned once per process)."""
    with _LOCK:
        if "kernels" not in _LOADED:
            _LOADED["kernels"] = _load()
        return _LOADED["kernels"]


def _load() -> ModuleType | None:
    try:
        compiled = importlib.import_module("ttviz.registration._kernels")
        compiled.exp32_array(np.zeros(1, dtype=np.float32))
    except Exception as exc:  # whatever broke, the float64 path still works
        warnings.warn(
            f"ttviz.registration: compiled kernels unavailable ({type(exc).__name__}: {exc}); "
            'precision="float32" runs the float64 path instead',
            RuntimeWarning,
            stacklevel=4,
        )
        return None
    return compiled
