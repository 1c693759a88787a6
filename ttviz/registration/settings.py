"""Parameter sets of bidirectional TPS-RPM (SPEC §3): `SELECTION` (score every library entry), `EXECUTION`."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ttviz.errors import InvalidInputError

CostKind = Literal["bending", "objective"]
COST_KINDS: tuple[str, ...] = ("bending", "objective")
Precision = Literal["float32", "float64"]
PRECISIONS: tuple[str, ...] = ("float32", "float64")


@dataclass(frozen=True)
class RegistrationSettings:
    """One TPS-RPM parameter set; derive variants with `dataclasses.replace` (validated on construction).

    λ and radius follow geometric schedules over `n_iter` iterations. All lengths are in unit-box coordinates (each
    cloud is scaled by 1 / its largest range). `rot_coef` penalises the linear part's departure from identity, per
    input axis (x, y, z). `cost`: "bending" = tr(WᵀKW) of f plus that of g (the authors' code, default);
    "objective" = the value of both final fit objectives (residual + λ·bending + rotation penalty, the paper's Eq. 1).
    `weighted_fit`: weight each point's fit term by its correspondence mass (the authors' CPU code); False fits with
    unit weights, which lets `registration_costs` precompute each cloud's fit operator (the authors' GPU code).
    `precision`: "float32" (default) runs compiled kernels: correspondences (distances, exponentials, Sinkhorn
    weights) in float32, their sums and the TPS fits in float64; costs match "float64", the numpy reference path, to
    ≈ 2e-6 relative typically, 7e-4 at worst on the shipped task clouds (the last annealing iterations amplify
    rounding). Without a working numba, "float32" runs "float64" (with one warning).
    """

    n_iter: int
    bend_init: float
    bend_final: float
    rad_init: float
    rad_final: float
    rot_coef: float | tuple[float, float, float] = 1e-3
    outlier_prior: float = 0.1
    outlier_frac: float = 1e-2
    sinkhorn_iters: int = 10
    cost: CostKind = "bending"
    weighted_fit: bool = False
    precision: Precision = "float32"

    def __post_init__(self) -> None:
        for name in ("n_iter", "sinkhorn_iters"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise InvalidInputError(f"settings.{name}: expected an integer >= 1, got {value!r}")
        for name in ("bend_init", "bend_final", "rad_init", "rad_final", "outlier_prior", "outlier_frac"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
                raise InvalidInputError(f"settings.{name}: expected a positive number, got {value!r}")
            if not (math.isfinite(value) and value > 0):
                raise InvalidInputError(f"settings.{name}: expected a finite number > 0, got {value!r}")
        coefs = rot_coefs(self.rot_coef, name="settings.rot_coef")
        if np.ndim(self.rot_coef) != 0:  # a list or array: stored as a tuple, so that settings stay hashable
            object.__setattr__(self, "rot_coef", tuple(coefs.tolist()))
        if self.cost not in COST_KINDS:
            raise InvalidInputError(f"settings.cost: expected one of {COST_KINDS}, got {self.cost!r}")
        if not isinstance(self.weighted_fit, bool):
            raise InvalidInputError(f"settings.weighted_fit: expected a bool, got {self.weighted_fit!r}")
        if self.precision not in PRECISIONS:
            raise InvalidInputError(f"settings.precision: expected one of {PRECISIONS}, got {self.precision!r}")

    # The three below are read-only and cached: a registration asks for them several times (≈ 0.1 ms each).
    def bend_schedule(self) -> np.ndarray:
        """(n_iter,) λ per iteration, geometric from bend_init to bend_final."""
        return _geometric(self.bend_init, self.bend_final, self.n_iter)

    def radius_schedule(self) -> np.ndarray:
        """(n_iter,) correspondence radius per iteration, geometric from rad_init to rad_final."""
        return _geometric(self.rad_init, self.rad_final, self.n_iter)

    def rot_coefs(self) -> np.ndarray:
        """(3,) per-axis rotation penalty."""
        return _validated_rot_coefs(self.rot_coef)


@functools.lru_cache(maxsize=64)
def _geometric(start: float, stop: float, count: int) -> np.ndarray:
    out = np.geomspace(start, stop, count)
    out.flags.writeable = False
    return out


@functools.lru_cache(maxsize=64)
def _validated_rot_coefs(rot_coef: float | tuple[float, float, float]) -> np.ndarray:
    out = rot_coefs(rot_coef, name="settings.rot_coef")
    out.flags.writeable = False
    return out


def rot_coefs(rot_coef: object, *, name: str = "rot_coef") -> np.ndarray:
    """Validate a scalar or 3 per-axis values >= 0 and return them as a (3,) float64 array."""
    try:
        arr = np.asarray(rot_coef, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name}: expected a number or 3 numbers >= 0, got {rot_coef!r}") from None
    if arr.ndim == 0:
        arr = np.full(3, float(arr))
    if arr.shape != (3,):
        raise InvalidInputError(f"{name}: expected a scalar or 3 per-axis values, got shape {arr.shape}")
    if not (np.all(np.isfinite(arr)) and np.all(arr >= 0)):
        raise InvalidInputError(f"{name}: expected finite values >= 0, got {arr.tolist()}")
    return arr


def check_bend_coef(bend_coef: object) -> float:
    """Validate λ: a finite number >= 0."""
    if isinstance(bend_coef, bool) or not isinstance(bend_coef, int | float | np.floating | np.integer):
        raise InvalidInputError(f"bend_coef: expected a number >= 0, got {bend_coef!r}")
    if not (math.isfinite(bend_coef) and bend_coef >= 0):
        raise InvalidInputError(f"bend_coef: expected a finite number >= 0, got {bend_coef!r}")
    return float(bend_coef)


SELECTION = RegistrationSettings(
    n_iter=10, bend_init=0.1, bend_final=1e-3, rad_init=0.1, rad_final=0.005, rot_coef=1e-3, weighted_fit=False
)
EXECUTION = RegistrationSettings(
    n_iter=50,
    bend_init=10.0,
    bend_final=0.01,
    rad_init=0.1,
    rad_final=0.005,
    rot_coef=(1e-4, 1e-4, 1e-1),
    weighted_fit=True,
)
