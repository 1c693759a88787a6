"""Bidirectional TPS-RPM (SPEC §3): joint soft correspondence and warps f: x -> y, g: y -> x by annealing.

This is the per-pair reference implementation; `registration_costs` computes the same numbers batched.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import Literal

import numpy as np

from ttviz.errors import InvalidInputError
from ttviz.geometry import check_points
from ttviz.registration.fast import kernels
from ttviz.registration.settings import SELECTION, RegistrationSettings
from ttviz.registration.tps import ThinPlateSpline, TpsBasis, UnitBox, unscale_spline

# Added to every correspondence so that no point ends up with zero weight (as the authors' code).
CORR_FLOOR = 1e-9


@dataclass(frozen=True, eq=False)
class RegistrationTrace:
    """Per-iteration values: bend_coef (n,), radius (n,), cost (n,) (the `settings.cost` of that iteration's fits)."""

    bend_coef: np.ndarray
    radius: np.ndarray
    cost: np.ndarray


@dataclass(frozen=True, eq=False)
class IterationInfo:
    """Passed to `iter_callback` after each iteration; points in world coordinates."""

    index: int
    bend_coef: float
    radius: float
    cost: float
    x_warped: np.ndarray  # (N,3) f(x)
    y_warped: np.ndarray  # (M,3) g(y)
    corr: np.ndarray  # (N,M)


@dataclass(frozen=True, eq=False)
class Registration:
    """f: x -> y and g: y -> x (world coordinates), final soft correspondence corr (N,M), cost, trace."""

    f: ThinPlateSpline
    g: ThinPlateSpline
    corr: np.ndarray
    cost: float
    trace: RegistrationTrace


def augment(points: np.ndarray, *, side: Literal["left", "right"]) -> np.ndarray:
    """Rows [p, ‖p‖², 1] (left, (..., N, 5)) or columns [−2p, 1, ‖p‖²] (right, (..., 5, M)) of (..., N, 3) points.

    left @ right = squared distances in one matrix product (contiguous operands keep it fast).
    """
    sq = np.sum(points * points, axis=-1, keepdims=True)
    one = np.ones_like(sq)
    if side == "left":
        return np.concatenate((points, sq, one), axis=-1)
    return np.swapaxes(np.concatenate((-2.0 * points, one, sq), axis=-1), -1, -2).copy()


def pairwise_distance(left: np.ndarray, right: np.ndarray, *, out: np.ndarray | None = None) -> np.ndarray:
    """Euclidean distances (..., N, M) from augmented left (..., N, 5) and right (..., 5, M) (see `augment`)."""
    d2 = np.matmul(left, right, out=out)
    np.maximum(d2, 0.0, out=d2)
    return np.sqrt(d2, out=d2)


def balance(prob: np.ndarray, *, outlier_prior: float, outlier_frac: float, iters: int) -> np.ndarray:
    """Sinkhorn-balanced correspondence (N,M) of prob (N,M) with an outlier row and column.

    Rows and columns sum to 1, the outlier row / column to M·frac / N·frac; the corner holds prior·√(NM) (authors).
    """
    n, m = prob.shape
    full = np.empty((n + 1, m + 1))
    full[:n, :m] = prob
    full[:n, m] = outlier_prior
    full[n, :m] = outlier_prior
    full[n, m] = outlier_prior * np.sqrt(n * m)
    a = np.ones(n + 1)
    a[n] = m * outlier_frac
    b = np.ones(m + 1)
    b[m] = n * outlier_frac
    r, c = np.ones(n + 1), np.empty(m + 1)
    col_sum, row_sum = np.empty(m + 1), np.empty(n + 1)
    full_t = full.T
    for _ in range(iters):
        np.divide(b, np.dot(full_t, r, out=col_sum), out=c)
        np.divide(a, np.dot(full, c, out=row_sum), out=r)
    full *= r[:, None]
    full *= c[None, :]
    return full[:n, :m]


def check_clouds(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return check_points("x", x, min_points=2), check_points("y", y, min_points=2)


class _Fitter:
    """One direction's TPS fits in `tps_rpm_bij`: (f(X) (N,3), the fit's `settings.cost` term) per call."""

    def __init__(
        self, basis: TpsBasis, settings: RegistrationSettings, compiled: ModuleType | None, *, name: str
    ) -> None:
        self.basis, self.settings, self.name = basis, settings, name
        self.rho = settings.rot_coefs()
        # The compiled fit works on the values (non-coplanar points); z is only formed at the end.
        self.compiled = compiled if basis.values_operators is not None else None
        self._values: np.ndarray | None = None
        self._z: np.ndarray | None = None

    def __call__(self, target: np.ndarray, *, bend_coef: float, weights: np.ndarray | None) -> tuple[np.ndarray, float]:
        basis, rho = self.basis, self.rho
        if self.compiled is None:
            values, self._z = basis.fit(target, bend_coef=bend_coef, rho=rho, weights=weights, name=self.name)
            if self.settings.cost == "bending":
                return values, basis.bending(self._z)
            return values, basis.objective(self._z, values, target, bend_coef=bend_coef, rho=rho, weights=weights)
        g, a = basis.values_operators  # type: ignore[misc]
        g_rot, h = basis.rotation_terms(rho)
        w = np.ones(len(target)) if weights is None else weights
        values = np.empty_like(target)
        try:
            bend = self.compiled.value_fit(g, g_rot, a[1:4], rho, h, bend_coef, w, target, values)
        except np.linalg.LinAlgError:
            bend = np.nan
        if not (np.isfinite(bend) and np.all(np.isfinite(values))):
            raise InvalidInputError(f"{self.name}: the TPS fit is singular (nearly duplicate points?)")
        self._values, self._z = values, None
        if self.settings.cost == "bending":
            return values, bend
        res = np.sum((values - target) ** 2, axis=1) @ w
        rot = np.sum(rho[:, None] * (a[1:4] @ values - np.eye(3)) ** 2)
        return values, float(res + bend_coef * bend + rot)

    def z(self) -> np.ndarray:
        """z (Z,3) of the last fit."""
        if self._z is None:
            self._z = self.basis.z_of_values(self._values)
        return self._z


class _NumpyStep:
    """The float64 correspondence step of `tps_rpm_bij`: (targets, weights) of f(x) (N,3), g(y) (M,3), radius."""

    def __init__(self, xs: np.ndarray, ys: np.ndarray, settings: RegistrationSettings) -> None:
        self.xs, self.ys, self.settings = xs, ys, settings
        self.xs_left, self.ys_right = augment(xs, side="left"), augment(ys, side="right")
        self._corr = np.empty((len(xs), len(ys)))

    def __call__(
        self, x_warped: np.ndarray, y_warped: np.ndarray, rad: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(x_target (N,3), y_target (M,3), row weights (N,), column weights (M,)) of this iteration's corr."""
        dist = pairwise_distance(augment(x_warped, side="left"), self.ys_right)
        dist += pairwise_distance(self.xs_left, augment(y_warped, side="right"))
        corr = balance(
            np.exp(dist * (-0.5 / rad)),
            outlier_prior=self.settings.outlier_prior,
            outlier_frac=self.settings.outlier_frac,
            iters=self.settings.sinkhorn_iters,
        )
        corr += CORR_FLOOR
        self._corr = corr
        wt_n, wt_m = corr.sum(axis=1), corr.sum(axis=0)
        return (corr @ self.ys) / wt_n[:, None], (corr.T @ self.xs) / wt_m[:, None], wt_n, wt_m

    def corr(self) -> np.ndarray:
        """(N,M) soft correspondence of the last call."""
        return np.ascontiguousarray(self._corr)


class _CompiledStep:
    """`_NumpyStep` by the compiled float32 kernel (same outputs, float32 correspondences)."""

    def __init__(self, compiled: ModuleType, xs: np.ndarray, ys: np.ndarray, settings: RegistrationSettings) -> None:
        self.kernels, self.xs, self.settings = compiled, xs, settings
        self.m = len(ys)
        self.width = compiled.padded(self.m)
        self.ys = compiled.split_soa(ys, self.width)
        self.prob = np.empty((len(xs), self.width), dtype=np.float32)
        self.c = np.empty(self.width, dtype=np.float32)
        self.r = np.zeros(len(xs), dtype=np.float32)

    def __call__(
        self, x_warped: np.ndarray, y_warped: np.ndarray, rad: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        n, m, s = len(self.xs), self.m, self.settings
        x_target, y_target, wt_n, wt_m = np.empty((n, 3)), np.empty((m, 3)), np.empty(n), np.empty(m)
        y_split = self.kernels.split_soa(np.ascontiguousarray(y_warped), self.width)
        self.r = self.kernels.correspond(
            np.ascontiguousarray(x_warped), self.xs, self.ys, y_split, m, np.float32(0.5 / rad),
            s.outlier_prior, s.outlier_frac, s.sinkhorn_iters, CORR_FLOOR,
            self.prob, self.c, x_target, y_target, wt_n, wt_m,
        )  # fmt: skip
        return x_target, y_target, wt_n, wt_m

    def corr(self) -> np.ndarray:
        corr = self.r[:, None].astype(np.float64) * self.prob[:, : self.m]
        corr *= self.c[: self.m]
        corr += CORR_FLOOR
        return corr


def tps_rpm_bij(
    x: np.ndarray,
    y: np.ndarray,
    *,
    settings: RegistrationSettings = SELECTION,
    iter_callback: Callable[[IterationInfo], None] | None = None,
) -> Registration:
    """Register x (N,3) to y (M,3): f: x -> y, g: y -> x, soft correspondence (N,M), cost per `settings.cost`."""
    if not isinstance(settings, RegistrationSettings):
        raise InvalidInputError(f"settings: expected a RegistrationSettings, got {type(settings).__name__}")
    x, y = check_clouds(x, y)
    box_x, box_y = UnitBox.of(x, name="x"), UnitBox.of(y, name="y")
    xs, ys = box_x.apply(x), box_y.apply(y)
    basis_f, basis_g = TpsBasis(xs, name="x"), TpsBasis(ys, name="y")
    shift = np.median(ys, axis=0) - np.median(xs, axis=0)
    x_warped, y_warped = xs + shift, ys - shift
    lams, rads = settings.bend_schedule(), settings.radius_schedule()
    compiled = kernels() if settings.precision == "float32" else None
    step = _NumpyStep(xs, ys, settings) if compiled is None else _CompiledStep(compiled, xs, ys, settings)
    fit_f = _Fitter(basis_f, settings, compiled, name="x")
    fit_g = _Fitter(basis_g, settings, compiled, name="y")
    costs = np.empty(settings.n_iter)
    for i, (lam, rad) in enumerate(zip(lams, rads, strict=True)):
        x_target, y_target, wt_n, wt_m = step(x_warped, y_warped, rad)
        w_f, w_g = (wt_n, wt_m) if settings.weighted_fit else (None, None)
        x_warped, cost_f = fit_f(x_target, bend_coef=lam, weights=w_f)
        y_warped, cost_g = fit_g(y_target, bend_coef=lam, weights=w_g)
        costs[i] = cost_f + cost_g
        if iter_callback is not None:
            iter_callback(
                IterationInfo(
                    index=i,
                    bend_coef=float(lam),
                    radius=float(rad),
                    cost=float(costs[i]),
                    x_warped=x_warped / box_y.scale + np.asarray(box_y.center),
                    y_warped=y_warped / box_x.scale + np.asarray(box_x.center),
                    corr=step.corr(),
                )
            )
    corr = step.corr()
    for arr in (corr, lams, rads, costs):
        arr.flags.writeable = False
    return Registration(
        f=unscale_spline(basis_f.spline(fit_f.z()), box_x, box_y),
        g=unscale_spline(basis_g.spline(fit_g.z()), box_y, box_x),
        corr=corr,
        cost=float(costs[-1]),
        trace=RegistrationTrace(bend_coef=lams, radius=rads, cost=costs),
    )
