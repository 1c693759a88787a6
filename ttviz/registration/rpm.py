"""Bidirectional TPS-RPM (SPEC §3): joint soft correspondence and warps f: x -> y, g: y -> x by annealing.

This is the per-pair reference implementation; `registration_costs` computes the same numbers batched.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import Literal

import numpy as np

from ttviz.errors import InvalidInputError
from ttviz.geometry import check_points
from ttviz.registration.fast import kernels, parallel_threads, single_threaded_blas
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


def balance(
    prob: np.ndarray,
    *,
    outlier_prior: float,
    outlier_frac: float,
    iters: int,
    mass: np.ndarray | None = None,
    row_mass: np.ndarray | None = None,
) -> np.ndarray:
    """Sinkhorn-balanced correspondence (N,M) of prob (N,M) with an outlier row and column.

    Rows sum to row_mass (N,) and columns to mass (M,) (None: 1), the outlier row / column to M·frac / N·frac; the
    corner holds prior·√(NM) (authors).
    """
    n, m = prob.shape
    full = np.empty((n + 1, m + 1))
    full[:n, :m] = prob
    full[:n, m] = outlier_prior
    full[n, :m] = outlier_prior
    full[n, m] = outlier_prior * np.sqrt(n * m)
    a = np.ones(n + 1)
    if row_mass is not None:
        a[:n] = row_mass
    a[n] = m * outlier_frac
    b = np.ones(m + 1)
    if mass is not None:
        b[:m] = mass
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


def check_workers(workers: object) -> None:
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InvalidInputError(f"workers: expected an integer >= 1, got {workers!r}")


def check_clouds(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return check_points("x", x, min_points=2), check_points("y", y, min_points=2)


def check_mass(name: str, value: object, m: int, *, cloud: str | None = None) -> np.ndarray | None:
    """Masses `name` of a cloud of m points (named `cloud`; default: name's first letter) as (m,) float64 scaled to
    mean 1 (the total stays m, as with unit masses), or None; an InvalidInputError unless they are (m,) finite and
    > 0."""
    if value is None:
        return None
    cloud = name[0] if cloud is None else cloud
    try:
        mass = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name}: expected an ({m},) array of numbers, got {type(value).__name__}") from exc
    if mass.shape != (m,):
        raise InvalidInputError(f"{name}: expected shape ({m},) (one mass per point of {cloud}), got {mass.shape}")
    if not np.all(np.isfinite(mass)) or not np.all(mass > 0):
        raise InvalidInputError(f"{name}: expected finite masses > 0")
    return mass / mass.mean()


def _direction_cost(
    basis: TpsBasis,
    z: np.ndarray,
    values: np.ndarray,
    target: np.ndarray,
    *,
    settings: RegistrationSettings,
    bend_coef: float,
    rho: np.ndarray,
    weights: np.ndarray | None,
) -> float:
    if settings.cost == "bending":
        return basis.bending(z)
    return basis.objective(z, values, target, bend_coef=bend_coef, rho=rho, weights=weights)


# on_iteration(i, f(x) (N,3), g(y) (M,3), corr () -> (N,M)), unit-box coordinates.
OnIteration = Callable[[int, np.ndarray, np.ndarray, Callable[[], np.ndarray]], None]


def _run_numpy(
    basis_f: TpsBasis,
    basis_g: TpsBasis,
    settings: RegistrationSettings,
    x_warped: np.ndarray,
    y_warped: np.ndarray,
    costs: np.ndarray,
    on_iteration: OnIteration | None,
    x_mass: np.ndarray | None,
    y_mass: np.ndarray | None,
) -> tuple[ThinPlateSpline, ThinPlateSpline, np.ndarray]:
    """The float64 reference iterations of `tps_rpm_bij`: writes costs (n_iter,), returns (f, g, corr (N,M)), f and g
    in unit-box coordinates; x_mass (N,), y_mass (M,): the row and column masses (None: 1)."""
    xs, ys, rho = basis_f.x, basis_g.x, settings.rot_coefs()
    xs_left, ys_right = augment(xs, side="left"), augment(ys, side="right")
    lams, rads = settings.bend_schedule(), settings.radius_schedule()
    for i, (lam, rad) in enumerate(zip(lams, rads, strict=True)):
        dist = pairwise_distance(augment(x_warped, side="left"), ys_right)
        dist += pairwise_distance(xs_left, augment(y_warped, side="right"))
        corr = balance(
            np.exp(dist * (-0.5 / rad)),
            outlier_prior=settings.outlier_prior,
            outlier_frac=settings.outlier_frac,
            iters=settings.sinkhorn_iters,
            mass=y_mass,
            row_mass=x_mass,
        )
        corr += CORR_FLOOR
        wt_n, wt_m = corr.sum(axis=1), corr.sum(axis=0)
        x_target = (corr @ ys) / wt_n[:, None]
        y_target = (corr.T @ xs) / wt_m[:, None]
        w_f, w_g = (wt_n, wt_m) if settings.weighted_fit else (None, None)
        x_warped, z_f = basis_f.fit(x_target, bend_coef=lam, rho=rho, weights=w_f, name="x")
        y_warped, z_g = basis_g.fit(y_target, bend_coef=lam, rho=rho, weights=w_g, name="y")
        kw = {"settings": settings, "bend_coef": lam, "rho": rho}
        costs[i] = _direction_cost(basis_f, z_f, x_warped, x_target, weights=w_f, **kw) + _direction_cost(
            basis_g, z_g, y_warped, y_target, weights=w_g, **kw
        )
        if on_iteration is not None:
            on_iteration(i, x_warped, y_warped, lambda corr=corr: corr)
    return basis_f.spline(z_f), basis_g.spline(z_g), np.ascontiguousarray(corr)


def _run_compiled(
    compiled: ModuleType,
    workers: int,
    basis_f: TpsBasis,
    basis_g: TpsBasis,
    settings: RegistrationSettings,
    x_warped: np.ndarray,
    y_warped: np.ndarray,
    costs: np.ndarray,
    on_iteration: OnIteration | None,
    x_mass: np.ndarray | None,
    y_mass: np.ndarray | None,
) -> tuple[ThinPlateSpline, ThinPlateSpline, np.ndarray]:
    """`_run_numpy` by the compiled kernel (float32 correspondences, float64 fits on the values; non-coplanar
    clouds), all iterations in one call unless on_iteration wants each; with workers >= 2, f and g fit at once."""
    xs, ys, rho = basis_f.x, basis_g.x, settings.rot_coefs()
    n, m = len(xs), len(ys)
    width = compiled.padded(m)
    prob, c = np.empty((n, width), dtype=np.float32), np.empty(width, dtype=np.float32)
    ops = []
    for basis in (basis_f, basis_g):
        g, a = basis.values_operators  # type: ignore[misc]
        ops.append((g, *basis.rotation_terms(rho), np.ascontiguousarray(a[1:4])))
    x_warped, y_warped = np.ascontiguousarray(x_warped), np.ascontiguousarray(y_warped)
    direction_costs = np.empty((settings.n_iter, 2))
    args = (
        xs, compiled.split_soa(ys, width), x_warped, y_warped, settings.bend_schedule(), settings.radius_schedule(),
        settings.outlier_prior, settings.outlier_frac, settings.sinkhorn_iters, CORR_FLOOR, settings.weighted_fit,
        settings.cost == "objective", ops[0], ops[1], rho, prob, c, direction_costs,
        np.ones(n) if x_mass is None else x_mass, np.ones(m) if y_mass is None else y_mass,
    )  # fmt: skip

    def corr() -> np.ndarray:
        out = r[:, None].astype(np.float64) * prob[:, :m]
        out *= c[:m]
        out += CORR_FLOOR
        return out

    steps = [(i, i + 1) for i in range(settings.n_iter)] if on_iteration else [(0, settings.n_iter)]
    for start, stop in steps:
        with parallel_threads(workers):
            r = compiled.rpm_iterations(start, stop, *args)
        bad = ~np.isfinite(direction_costs[start:stop]).all(axis=0)
        if bad.any():
            raise InvalidInputError(f"{'x' if bad[0] else 'y'}: the TPS fit is singular (nearly duplicate points?)")
        costs[start:stop] = direction_costs[start:stop].sum(axis=1)
        if on_iteration is not None:
            on_iteration(start, x_warped, y_warped, corr)
    return basis_f.values_spline(x_warped), basis_g.values_spline(y_warped), corr()


def tps_rpm_bij(
    x: np.ndarray,
    y: np.ndarray,
    *,
    settings: RegistrationSettings = SELECTION,
    iter_callback: Callable[[IterationInfo], None] | None = None,
    workers: int = 1,
    x_mass: np.ndarray | None = None,
    y_mass: np.ndarray | None = None,
) -> Registration:
    """Register x (N,3) to y (M,3): f: x -> y, g: y -> x, soft correspondence (N,M), cost per `settings.cost`.

    workers: threads; with 2 the compiled path fits f and g at once (the result does not depend on it).
    x_mass (N,), y_mass (M,): finite masses > 0 of x's and y's points, relative (each scaled to mean 1 inside): x_i's
    Sinkhorn row sums to its mass instead of 1 and y_j's column to its, so a heavier point draws more
    correspondence (the outlier row and column unchanged). None, or all ones: unit masses, bit for bit.
    """
    if not isinstance(settings, RegistrationSettings):
        raise InvalidInputError(f"settings: expected a RegistrationSettings, got {type(settings).__name__}")
    check_workers(workers)
    x, y = check_clouds(x, y)
    masses = check_mass("x_mass", x_mass, len(x)), check_mass("y_mass", y_mass, len(y))
    compiled = kernels() if settings.precision == "float32" else None
    with contextlib.nullcontext() if compiled is None else single_threaded_blas():
        return _register(x, y, settings, compiled, iter_callback, workers, *masses)


def _register(
    x: np.ndarray,
    y: np.ndarray,
    settings: RegistrationSettings,
    compiled: ModuleType | None,
    iter_callback: Callable[[IterationInfo], None] | None,
    workers: int,
    x_mass: np.ndarray | None,
    y_mass: np.ndarray | None,
) -> Registration:
    """`tps_rpm_bij` on checked clouds (and masses), by the compiled kernels unless compiled is None."""
    box_x, box_y = UnitBox.of(x, name="x"), UnitBox.of(y, name="y")
    xs, ys = box_x.apply(x), box_y.apply(y)
    basis_f, basis_g = TpsBasis(xs, name="x"), TpsBasis(ys, name="y")
    shift = np.median(ys, axis=0) - np.median(xs, axis=0)
    lams, rads = settings.bend_schedule(), settings.radius_schedule()
    costs = np.empty(settings.n_iter)

    def on_iteration(i: int, x_warped: np.ndarray, y_warped: np.ndarray, corr: Callable[[], np.ndarray]) -> None:
        iter_callback(  # type: ignore[misc]
            IterationInfo(
                index=i,
                bend_coef=float(lams[i]),
                radius=float(rads[i]),
                cost=float(costs[i]),
                x_warped=x_warped / box_y.scale + np.asarray(box_y.center),
                y_warped=y_warped / box_x.scale + np.asarray(box_x.center),
                corr=corr(),
            )
        )

    if basis_f.values_operators is None or basis_g.values_operators is None:
        compiled = None  # coplanar points: only the z-space fits of the float64 path handle them
    run = _run_numpy if compiled is None else functools.partial(_run_compiled, compiled, workers)
    f, g, corr = run(
        basis_f, basis_g, settings, xs + shift, ys - shift, costs, None if iter_callback is None else on_iteration,
        x_mass, y_mass,
    )  # fmt: skip
    for arr in (corr, lams, rads, costs):
        arr.flags.writeable = False
    return Registration(
        f=unscale_spline(f, box_x, box_y),
        g=unscale_spline(g, box_y, box_x),
        corr=corr,
        cost=float(costs[-1]),
        trace=RegistrationTrace(bend_coef=lams, radius=rads, cost=costs),
    )
