"""Registration engine: TPS fits, Jacobians, TPS-RPM, batched scoring, pose transfer, bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ttviz.bench.registration import rope_cloud
from ttviz.errors import InvalidInputError
from ttviz.geometry import rot_z
from ttviz.registration import (
    EXECUTION,
    SELECTION,
    AveragedWarp,
    RegistrationSettings,
    ThinPlateSpline,
    compose,
    fit_from_correspondence,
    fit_tps,
    prepare_library,
    registration_costs,
    tps_rpm_bij,
    warp_poses,
)
from ttviz.registration import batch as batch_module
from ttviz.registration.rpm import balance
from ttviz.registration.tps import TpsBasis, UnitBox


def _cloud(rng: np.random.Generator, n: int = 40) -> np.ndarray:
    return rng.uniform(-0.3, 0.3, (n, 3))


def _bend(points: np.ndarray) -> np.ndarray:
    """A smooth nonlinear map (metres): rotation, translation and a few cm of bending."""
    p = points @ rot_z(0.3).T + np.array([0.05, -0.03, 0.0])
    bump = 0.04 * np.sin(3.0 * p[:, 0])[:, None] * np.array([0.0, 1.0, 0.0])
    return p + bump + 0.01 * p[:, [1]] ** 2 * np.array([0.0, 0.0, 1.0])


def _fd_jacobian(warp, points: np.ndarray, h: float = 1e-6) -> np.ndarray:
    J = np.empty((len(points), 3, 3))
    for b in range(3):
        e = np.zeros(3)
        e[b] = h
        J[:, :, b] = (warp.transform(points + e) - warp.transform(points - e)) / (2 * h)
    return J


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b) / np.abs(b)))


# --- thin plate splines ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("bend_coef", [1e-9, 1.0])
def test_affine_map_recovered_exactly(bend_coef: float) -> None:
    rng = np.random.default_rng(1)
    x = _cloud(rng)
    B = np.array([[1.1, 0.2, -0.1], [0.05, 0.9, 0.3], [-0.2, 0.1, 1.2]])
    c = np.array([0.3, -0.2, 0.1])
    f = fit_tps(x, x @ B + c, bend_coef=bend_coef, rot_coef=0.0)
    np.testing.assert_allclose(f.lin, B, atol=1e-9)
    np.testing.assert_allclose(f.trans, c, atol=1e-9)
    np.testing.assert_allclose(f.w, 0.0, atol=1e-9)
    probe = _cloud(rng, 25)
    np.testing.assert_allclose(f.transform(probe), probe @ B + c, atol=1e-9)
    assert abs(f.bending_energy()) < 1e-12


def test_interpolates_as_bend_coef_vanishes_and_side_conditions_hold() -> None:
    rng = np.random.default_rng(2)
    x = _cloud(rng)
    y = x + 0.05 * rng.normal(size=x.shape)
    for lam in (0.0, 1e-10):
        f = fit_tps(x, y, bend_coef=lam, rot_coef=0.0)
        np.testing.assert_allclose(f.transform(x), y, atol=1e-8)
    f = fit_tps(x, y, bend_coef=1e-3, rot_coef=(1e-3, 1e-3, 1e-1))
    np.testing.assert_allclose(f.w.sum(axis=0), 0.0, atol=1e-10)
    np.testing.assert_allclose(x.T @ f.w, 0.0, atol=1e-10)
    assert f.bending_energy() > 0
    # More smoothing: less bending, larger residual.
    f_stiff = fit_tps(x, y, bend_coef=1.0)
    assert f_stiff.bending_energy() < f.bending_energy()
    assert np.linalg.norm(f_stiff.transform(x) - y) > np.linalg.norm(f.transform(x) - y)


def test_identity_when_source_equals_target() -> None:
    rng = np.random.default_rng(3)
    x = _cloud(rng)
    f = fit_tps(x, x, bend_coef=0.1)
    probe = _cloud(rng, 20)
    np.testing.assert_allclose(f.transform(probe), probe, atol=1e-10)
    np.testing.assert_allclose(f.jacobian(probe), np.broadcast_to(np.eye(3), (20, 3, 3)), atol=1e-10)
    reg = tps_rpm_bij(x, x)
    np.testing.assert_allclose(reg.f.transform(x), x, atol=2e-3)
    np.testing.assert_allclose(reg.g.transform(x), x, atol=2e-3)
    assert reg.cost < 1e-3


def test_weights_and_coplanar_points() -> None:
    rng = np.random.default_rng(4)
    x = _cloud(rng, 30)
    y = x + 0.05 * rng.normal(size=x.shape)
    w = rng.uniform(0.5, 2.0, 30)
    # Integer weight 2 on a point is the same as that point listed twice in a (non-duplicated) fit objective.
    f_w = fit_tps(x, y, bend_coef=0.01, weights=w)
    f_1 = fit_tps(x, y, bend_coef=0.01)
    assert not np.allclose(f_w.transform(x), f_1.transform(x))
    np.testing.assert_allclose(fit_tps(x, y, bend_coef=0.01, weights=np.ones(30)).w, f_1.w, atol=1e-10)
    # Rope nodes lying flat: [1 X] is rank 3; the z part of the linear map comes from the rotation penalty.
    flat = np.c_[x[:, :2], np.full(30, 0.01)]
    target = flat + np.c_[0.03 * np.sin(5 * flat[:, :1]), np.zeros((30, 2))]
    f = fit_tps(flat, target, bend_coef=0.0, rot_coef=(1e-10, 1e-10, 1e-3))
    np.testing.assert_allclose(f.transform(flat), target, atol=1e-7)
    np.testing.assert_allclose(f.lin[2], [0.0, 0.0, 1.0], atol=1e-9)


def test_value_space_operators_equal_the_null_space_construction() -> None:
    rng = np.random.default_rng(8)
    x = _cloud(rng, 35)
    basis = TpsBasis(x)
    g, _ = basis.values_operators
    null = basis.null
    np.testing.assert_allclose(g, null @ np.linalg.solve(basis.bend[4:, 4:], null.T), atol=1e-9 * np.abs(g).max())
    values = x + 0.05 * rng.normal(size=x.shape)
    spline = basis.values_spline(values)
    np.testing.assert_allclose(spline.transform(x), values, atol=1e-10)
    np.testing.assert_allclose(np.c_[np.ones(35), x].T @ spline.w, 0.0, atol=1e-10)  # 1ᵀW = 0, XᵀW = 0
    probe = _cloud(rng, 20)
    reference = basis.spline(basis.z_of_values(values))
    np.testing.assert_allclose(spline.transform(probe), reference.transform(probe), atol=1e-10)


@pytest.mark.parametrize("seed", [5, 6, 7])
def test_jacobian_matches_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = _cloud(rng, 30)
    f = fit_tps(x, x + 0.1 * rng.normal(size=x.shape), bend_coef=10 ** rng.uniform(-4, 0))
    probe = _cloud(rng, 15)
    np.testing.assert_allclose(f.jacobian(probe), _fd_jacobian(f, probe), atol=1e-6)
    g = fit_tps(x, _bend(x), bend_coef=0.01)
    h = compose(f, g)
    np.testing.assert_allclose(h.transform(probe), g.transform(f.transform(probe)), atol=1e-12)
    np.testing.assert_allclose(h.jacobian(probe), _fd_jacobian(h, probe), atol=1e-6)
    hh = compose(h, f)
    np.testing.assert_allclose(hh.jacobian(probe), _fd_jacobian(hh, probe), atol=1e-6)
    mean = AveragedWarp((f, g, h))
    np.testing.assert_allclose(
        mean.transform(probe), (f.transform(probe) + g.transform(probe) + h.transform(probe)) / 3
    )
    np.testing.assert_allclose(mean.jacobian(probe), _fd_jacobian(mean, probe), atol=1e-6)
    with pytest.raises(InvalidInputError, match="warps: expected at least one"):
        AveragedWarp(())


def test_unit_box_scaling_gives_world_coordinate_warps() -> None:
    rng = np.random.default_rng(8)
    x = rope_cloud(rng, 60)
    y = _bend(x)
    corr = np.eye(60)
    f = fit_from_correspondence(x, y, corr, bend_coef=0.01)
    assert isinstance(f, ThinPlateSpline)
    box_x, box_y = UnitBox.of(x), UnitBox.of(y)
    inner = fit_tps(box_x.apply(x), box_y.apply(y), bend_coef=0.01)
    probe = x[::5] + 0.01
    expected = inner.transform(box_x.apply(probe)) / box_y.scale + np.asarray(box_y.center)
    np.testing.assert_allclose(f.transform(probe), expected, atol=1e-10)
    np.testing.assert_allclose(f.jacobian(probe), _fd_jacobian(f, probe), atol=1e-6)
    # Rows are normalised: scaling the rows changes the weights, not the targets (x2 weights, λ, ρ: same objective).
    half = 0.5 * np.roll(corr, 1, axis=1) + 0.5 * corr
    f_half = fit_from_correspondence(x, y, half, bend_coef=0.01, rot_coef=1e-3)
    f_twice = fit_from_correspondence(x, y, 2 * half, bend_coef=0.02, rot_coef=2e-3)
    np.testing.assert_allclose(f_half.transform(probe), f_twice.transform(probe), atol=1e-9)


def test_warp_poses_returns_proper_rotations_and_is_exact_for_rigid_warps() -> None:
    rng = np.random.default_rng(9)
    T = np.stack([np.eye(4)] * 6)
    T[:, :3, :3] = [rot_z(a) @ rot_z(0.1).T for a in rng.uniform(0, 6, 6)]
    T[:, :3, 3] = rng.uniform(-0.2, 0.2, (6, 3))
    x = _cloud(rng)
    R, t = rot_z(0.7), np.array([0.1, 0.2, -0.05])
    rigid = fit_tps(x, x @ R.T + t, bend_coef=0.1, rot_coef=0.0)
    out = warp_poses(rigid, T)
    np.testing.assert_allclose(out[:, :3, :3], R @ T[:, :3, :3], atol=1e-9)
    np.testing.assert_allclose(out[:, :3, 3], T[:, :3, 3] @ R.T + t, atol=1e-9)
    np.testing.assert_allclose(out[:, 3], np.broadcast_to([0, 0, 0, 1.0], (6, 4)))
    bent = fit_tps(x, _bend(x) + 0.05 * rng.normal(size=x.shape), bend_coef=1e-3)
    rot = warp_poses(compose(bent, rigid), T)[:, :3, :3]
    np.testing.assert_allclose(np.swapaxes(rot, 1, 2) @ rot, np.broadcast_to(np.eye(3), (6, 3, 3)), atol=1e-10)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-10)
    assert warp_poses(rigid, np.zeros((0, 4, 4))).shape == (0, 4, 4)


# --- TPS-RPM --------------------------------------------------------------------------------------------------


def test_tps_rpm_recovers_a_smooth_warp_of_a_rope() -> None:
    rng = np.random.default_rng(10)
    x = rope_cloud(rng, 120)
    y = _bend(x)[rng.permutation(120)][:110]  # unknown order, some points missing
    infos = []
    reg = tps_rpm_bij(x, y, settings=EXECUTION, iter_callback=infos.append)
    warped = reg.f.transform(x)
    nearest = np.min(np.linalg.norm(warped[:, None] - y[None], axis=2), axis=1)
    assert np.median(nearest) < 3e-3
    truth = np.linalg.norm(warped - _bend(x), axis=1)
    assert np.median(truth) < 5e-3
    back = reg.g.transform(y)
    assert np.median(np.min(np.linalg.norm(back[:, None] - x[None], axis=2), axis=1)) < 3e-3
    assert reg.corr.shape == (120, 110)
    assert len(infos) == EXECUTION.n_iter == len(reg.trace.cost)
    np.testing.assert_allclose(reg.trace.bend_coef[[0, -1]], [EXECUTION.bend_init, EXECUTION.bend_final])
    assert infos[-1].cost == reg.cost
    np.testing.assert_allclose(infos[-1].x_warped, warped, atol=1e-9)
    probe = x[:10] + np.array([3e-3, -2e-3, 1e-3])
    np.testing.assert_allclose(reg.f.jacobian(probe), _fd_jacobian(reg.f, probe), atol=1e-5)
    # The cost ranks a mildly deformed rope below an unrelated one.
    other = rope_cloud(np.random.default_rng(11), 120)
    assert tps_rpm_bij(x, y).cost < tps_rpm_bij(other, y).cost


def test_results_are_deterministic(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(batch_module, "_CHUNK", 1)  # one chunk per entry, so two workers really share them
    rng = np.random.default_rng(12)
    x, y = rope_cloud(rng, 80), rope_cloud(rng, 90)
    a, b = tps_rpm_bij(x, y), tps_rpm_bij(x.copy(), y.copy())
    assert a.cost == b.cost
    np.testing.assert_array_equal(a.corr, b.corr)
    np.testing.assert_array_equal(a.f.w, b.f.w)
    lib = [rope_cloud(rng, 70) for _ in range(3)]
    costs = registration_costs(lib, y)
    np.testing.assert_array_equal(registration_costs([c.copy() for c in lib], y), costs)
    np.testing.assert_array_equal(registration_costs(lib, y, workers=2), costs)


def _balance_unweighted(prob: np.ndarray, *, outlier_prior: float, outlier_frac: float, iters: int) -> np.ndarray:
    """`balance` as it was before column masses, operation for operation (the bit-for-bit pin of mass=None)."""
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
    for _ in range(iters):
        np.divide(b, np.dot(full.T, r, out=col_sum), out=c)
        np.divide(a, np.dot(full, c, out=row_sum), out=r)
    full *= r[:, None]
    full *= c[None, :]
    return full[:n, :m]


def test_column_masses_are_the_sinkhorn_column_targets_and_unit_masses_change_nothing() -> None:
    rng = np.random.default_rng(30)
    prob = np.exp(-rng.uniform(0.0, 5.0, (9, 9)))
    kw = {"outlier_prior": 1e-3, "outlier_frac": 1e-2, "iters": 200}
    plain = balance(prob.copy(), **kw)
    np.testing.assert_array_equal(plain, _balance_unweighted(prob.copy(), **kw))
    np.testing.assert_array_equal(balance(prob.copy(), mass=np.ones(9), **kw), plain)
    mass = rng.uniform(0.5, 2.0, 9)
    mass *= 9 / mass.sum()
    weighted = balance(prob.copy(), mass=mass, **kw)
    # Each column sums to its mass, each row to 1, less the small shares of the outlier row and column.
    np.testing.assert_allclose(weighted.sum(axis=0), mass, atol=1e-2)
    np.testing.assert_allclose(weighted.sum(axis=1), 1.0, atol=1e-2)
    heaviest = np.argmax(mass)
    assert weighted[:, heaviest].sum() > plain[:, heaviest].sum()


def test_row_masses_are_the_sinkhorn_row_targets_beside_column_masses() -> None:
    rng = np.random.default_rng(34)
    prob = np.exp(-rng.uniform(0.0, 5.0, (9, 8)))
    kw = {"outlier_prior": 1e-3, "outlier_frac": 1e-2, "iters": 300}
    plain = balance(prob.copy(), **kw)
    np.testing.assert_array_equal(balance(prob.copy(), row_mass=np.ones(9), **kw), plain)
    rows, cols = rng.uniform(0.5, 2.0, 9), rng.uniform(0.5, 2.0, 8)
    rows *= 9 / rows.sum()
    cols *= 9 / cols.sum()  # the same total on both sides, as a balanced plan needs
    both = balance(prob.copy(), mass=cols, row_mass=rows, **kw)
    np.testing.assert_allclose(both.sum(axis=1), rows, atol=2e-2)
    np.testing.assert_allclose(both.sum(axis=0), cols, atol=2e-2)


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_tps_rpm_with_unit_masses_is_the_unweighted_registration_bit_for_bit(precision: str) -> None:
    rng = np.random.default_rng(31)
    x, y = rope_cloud(rng, 70), rope_cloud(rng, 60)
    settings = dataclasses.replace(EXECUTION, precision=precision)
    plain = tps_rpm_bij(x, y, settings=settings)
    masses = [{"y_mass": m} for m in (np.ones(60), np.full(60, 2.0), [1] * 60)]  # relative: scaled to mean 1
    masses += [{"x_mass": np.full(70, 3.0)}, {"x_mass": np.ones(70), "y_mass": np.ones(60)}]
    for mass in masses:
        weighted = tps_rpm_bij(x, y, settings=settings, **mass)  # type: ignore[arg-type]
        np.testing.assert_array_equal(weighted.corr, plain.corr)
        np.testing.assert_array_equal(weighted.f.w, plain.f.w)
        np.testing.assert_array_equal(weighted.g.lin, plain.g.lin)
        np.testing.assert_array_equal(weighted.trace.cost, plain.trace.cost)


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_a_heavier_target_point_draws_more_correspondence(precision: str) -> None:
    rng = np.random.default_rng(32)
    x = rope_cloud(rng, 70)
    y = _bend(x)[rng.permutation(70)][:60]
    settings = dataclasses.replace(EXECUTION, precision=precision)
    plain = tps_rpm_bij(x, y, settings=settings).corr.sum(axis=0)
    heavy = np.ones(60)
    heavy[:6] = 4.0
    weighted = tps_rpm_bij(x, y, settings=settings, y_mass=heavy).corr.sum(axis=0)
    assert np.all(weighted[:6] > plain[:6])
    assert weighted[6:].mean() < plain[6:].mean()
    np.testing.assert_allclose(weighted.sum(), plain.sum(), rtol=1e-3)  # the total stays about M


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_a_heavier_source_point_draws_more_correspondence(precision: str) -> None:
    rng = np.random.default_rng(35)
    x = rope_cloud(rng, 70)
    y = _bend(x)[rng.permutation(70)][:60]
    settings = dataclasses.replace(EXECUTION, precision=precision)
    plain = tps_rpm_bij(x, y, settings=settings).corr.sum(axis=1)
    heavy = np.ones(70)
    heavy[:7] = 4.0
    weighted = tps_rpm_bij(x, y, settings=settings, x_mass=heavy).corr.sum(axis=1)
    assert np.all(weighted[:7] > plain[:7])
    assert weighted[7:].mean() < plain[7:].mean()


@pytest.mark.parametrize(
    ("mass", "message"),
    [
        (np.ones(5), r"^y_mass: expected shape \(6,\) \(one mass per point of y\), got \(5,\)"),
        (np.ones((6, 1)), r"^y_mass: expected shape \(6,\)"),
        (np.r_[np.ones(5), 0.0], r"^y_mass: expected finite masses > 0"),
        (np.r_[np.ones(5), -1.0], r"^y_mass: expected finite masses > 0"),
        (np.r_[np.ones(5), np.nan], r"^y_mass: expected finite masses > 0"),
        (np.r_[np.ones(5), np.inf], r"^y_mass: expected finite masses > 0"),
        ("heavy", r"^y_mass: expected an \(6,\) array of numbers, got str"),
    ],
)
def test_bad_masses_are_rejected(mass: object, message: str) -> None:
    rng = np.random.default_rng(33)
    with pytest.raises(InvalidInputError, match=message):
        tps_rpm_bij(_cloud(rng, 8), _cloud(rng, 6), y_mass=mass)  # type: ignore[arg-type]


def test_bad_source_masses_are_rejected_by_their_name() -> None:
    rng = np.random.default_rng(36)
    x, y = _cloud(rng, 8), _cloud(rng, 6)
    with pytest.raises(
        InvalidInputError, match=r"^x_mass: expected shape \(8,\) \(one mass per point of x\), got \(6,\)"
    ):
        tps_rpm_bij(x, y, x_mass=np.ones(6))
    with pytest.raises(InvalidInputError, match=r"^x_mass: expected finite masses > 0"):
        tps_rpm_bij(x, y, x_mass=np.r_[np.ones(7), 0.0])


# --- batched scoring ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("cost", ["bending", "objective"])
def test_batched_costs_equal_per_entry_costs(cost: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(batch_module, "_CHUNK", 4)  # several chunks, a partial last one
    rng = np.random.default_rng(13)
    lib = [rope_cloud(rng, int(n)) for n in rng.integers(40, 81, 9)]
    flat = rope_cloud(rng, 50)
    flat[:, 2] = 0.01  # a coplanar entry takes the rank-deficient path
    lib.append(flat)
    test = rope_cloud(rng, 70)
    settings = dataclasses.replace(SELECTION, cost=cost, precision="float64")
    per_entry = np.array([tps_rpm_bij(x, test, settings=settings).cost for x in lib])
    batched = registration_costs(lib, test, settings)
    assert batched.shape == (10,)
    assert _rel(batched, per_entry) <= 1e-9
    prepared = prepare_library(lib, settings=settings)
    np.testing.assert_array_equal(registration_costs(prepared, test, settings), batched)
    other = dataclasses.replace(settings, rot_coef=(1e-3, 1e-3, 1e-2), n_iter=4)
    per_entry = np.array([tps_rpm_bij(x, test, settings=other).cost for x in lib[:3]])
    assert _rel(registration_costs(lib[:3], test, other), per_entry) <= 1e-9


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_batched_costs_with_masses_equal_per_entry_costs(precision: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(batch_module, "_CHUNK", 4)  # several chunks, a partial last one
    rng = np.random.default_rng(37)
    lib = [rope_cloud(rng, int(n)) for n in rng.integers(40, 81, 6)]
    test = rope_cloud(rng, 70)
    x_mass = [rng.integers(1, 60, len(x)).astype(np.float64) for x in lib]
    y_mass = rng.integers(1, 60, len(test)).astype(np.float64)
    settings = dataclasses.replace(SELECTION, precision=precision)
    per_entry = [
        tps_rpm_bij(x, test, settings=settings, x_mass=m, y_mass=y_mass).cost for x, m in zip(lib, x_mass, strict=True)
    ]
    weighted = registration_costs(lib, test, settings, x_mass=x_mass, y_mass=y_mass)
    assert _rel(weighted, np.array(per_entry)) <= (1e-9 if precision == "float64" else 1e-6)
    np.testing.assert_array_equal(
        registration_costs(lib, test, settings, workers=2, x_mass=x_mass, y_mass=y_mass), weighted
    )
    picked = np.array([4, 1])
    np.testing.assert_array_equal(
        registration_costs(lib, test, settings, entries=picked, x_mass=x_mass, y_mass=y_mass), weighted[picked]
    )
    unweighted = registration_costs(lib, test, settings)
    ones = registration_costs(lib, test, settings, x_mass=[np.ones(len(x)) for x in lib], y_mass=np.ones(len(test)))
    np.testing.assert_array_equal(ones, unweighted)  # unit masses: bit for bit the unweighted costs
    assert _rel(weighted, unweighted) > 1e-3


def test_batched_masses_are_checked_by_entry() -> None:
    rng = np.random.default_rng(38)
    lib = [rope_cloud(rng, 40), rope_cloud(rng, 45)]
    test = rope_cloud(rng, 50)
    with pytest.raises(InvalidInputError, match=r"^x_mass: expected one mass array per library cloud \(2\), got 1"):
        registration_costs(lib, test, x_mass=[np.ones(40)])
    with pytest.raises(
        InvalidInputError, match=r"^x_mass\[1\]: expected shape \(45,\) \(one mass per point of library cloud 1\)"
    ):
        registration_costs(lib, test, x_mass=[np.ones(40), np.ones(40)])
    with pytest.raises(InvalidInputError, match=r"^x_mass\[0\]: expected finite masses > 0"):
        registration_costs(lib, test, x_mass=[np.r_[np.ones(39), np.nan], np.ones(45)])
    with pytest.raises(
        InvalidInputError, match=r"^y_mass: expected shape \(50,\) \(one mass per point of test_cloud\)"
    ):
        registration_costs(lib, test, y_mass=np.ones(40))
    with pytest.raises(InvalidInputError, match=r"^y_mass: expected finite masses > 0"):
        registration_costs(lib, test, y_mass=np.r_[np.ones(49), 0.0])


def test_weighted_settings_score_per_entry() -> None:
    rng = np.random.default_rng(14)
    lib = [rope_cloud(rng, 40) for _ in range(2)]
    test = rope_cloud(rng, 45)
    settings = dataclasses.replace(EXECUTION, n_iter=8)
    expected = [tps_rpm_bij(x, test, settings=settings).cost for x in lib]
    np.testing.assert_allclose(registration_costs(lib, test, settings), expected, rtol=1e-12)


# --- bad input ------------------------------------------------------------------------------------------------


def _bad_clouds() -> list[tuple[object, str]]:
    good = _cloud(np.random.default_rng(15), 10)
    nan, inf = good.copy(), good.copy()
    nan[3, 1] = np.nan
    inf[0, 0] = np.inf
    dup = good.copy()
    dup[7] = dup[2]
    return [
        (nan, "NaN or inf"),
        (inf, "NaN or inf"),
        (np.zeros((0, 3)), "at least 2 points"),
        (good[:1], "at least 2 points"),
        (good[:, :2], r"\(N, 3\)"),
        (dup, r"duplicate points \(rows 2 and 7\)"),
    ]


@pytest.mark.parametrize(("cloud", "message"), _bad_clouds())
def test_bad_clouds_are_rejected(cloud: object, message: str) -> None:
    good = _cloud(np.random.default_rng(16), 10)
    with pytest.raises(InvalidInputError, match=rf"^x: .*{message}"):
        fit_tps(cloud, good, bend_coef=0.1)
    with pytest.raises(InvalidInputError, match=rf"^x: .*{message}"):
        tps_rpm_bij(cloud, good)
    with pytest.raises(InvalidInputError, match=rf"^y: .*{message}"):
        tps_rpm_bij(good, cloud)
    with pytest.raises(InvalidInputError, match=rf"^library_clouds\[1\]: .*{message}"):
        registration_costs([good, cloud], good)
    with pytest.raises(InvalidInputError, match=rf"^test_cloud: .*{message}"):
        registration_costs([good], cloud)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"n_iter": 0}, r"settings\.n_iter: expected an integer >= 1"),
        ({"sinkhorn_iters": 2.5}, r"settings\.sinkhorn_iters: expected an integer"),
        ({"bend_init": -1.0}, r"settings\.bend_init: expected a finite number > 0"),
        ({"rad_final": float("nan")}, r"settings\.rad_final: expected a finite number > 0"),
        ({"outlier_prior": 0.0}, r"settings\.outlier_prior"),
        ({"rot_coef": (1e-3, 1e-3)}, r"settings\.rot_coef: expected a scalar or 3 per-axis values"),
        ({"rot_coef": -1e-3}, r"settings\.rot_coef: expected finite values >= 0"),
        ({"cost": "energy"}, r"settings\.cost: expected one of"),
        ({"weighted_fit": 1}, r"settings\.weighted_fit: expected a bool"),
    ],
)
def test_bad_settings_are_rejected(change: dict, message: str) -> None:
    with pytest.raises(InvalidInputError, match=message):
        dataclasses.replace(SELECTION, **change)


def test_other_bad_arguments_are_rejected() -> None:
    rng = np.random.default_rng(17)
    x = _cloud(rng, 10)
    with pytest.raises(InvalidInputError, match=r"^bend_coef: expected a finite number >= 0"):
        fit_tps(x, x, bend_coef=-0.1)
    with pytest.raises(InvalidInputError, match=r"^rot_coef: expected a scalar or 3 per-axis values"):
        fit_tps(x, x, bend_coef=0.1, rot_coef=[1.0, 2.0])
    with pytest.raises(InvalidInputError, match=r"^weights: expected shape \(10,\)"):
        fit_tps(x, x, bend_coef=0.1, weights=np.ones(9))
    with pytest.raises(InvalidInputError, match=r"^weights: expected finite values > 0"):
        fit_tps(x, x, bend_coef=0.1, weights=np.r_[np.ones(9), 0.0])
    with pytest.raises(InvalidInputError, match=r"^y: expected 10 target points"):
        fit_tps(x, x[:9], bend_coef=0.1)
    flat = np.c_[x[:, :2], np.zeros(10)]
    with pytest.raises(InvalidInputError, match=r"^x: points are coplanar or collinear"):
        fit_tps(flat, flat, bend_coef=0.1, rot_coef=0.0)
    with pytest.raises(InvalidInputError, match=r"^corr: expected shape \(10, 9\)"):
        fit_from_correspondence(x, x[:9], np.ones((9, 10)), bend_coef=0.1)
    with pytest.raises(InvalidInputError, match=r"^corr: row 4 has no mass"):
        fit_from_correspondence(x, x, np.where(np.arange(10)[:, None] == 4, 0.0, np.eye(10)), bend_coef=0.1)
    with pytest.raises(InvalidInputError, match=r"^corr: expected finite values >= 0"):
        fit_from_correspondence(x, x, -np.eye(10), bend_coef=0.1)
    f = fit_tps(x, x, bend_coef=0.1)
    with pytest.raises(InvalidInputError, match=r"^T_world_tool: expected a \(T, 4, 4\) array"):
        warp_poses(f, np.eye(4))
    with pytest.raises(InvalidInputError, match=r"^T_world_tool: contains NaN"):
        warp_poses(f, np.full((2, 4, 4), np.nan))
    with pytest.raises(InvalidInputError, match=r"^T_world_tool: last row"):
        warp_poses(f, np.zeros((2, 4, 4)))
    with pytest.raises(InvalidInputError, match=r"^f2: expected a warp"):
        compose(f, "not a warp")  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match=r"^points: expected an \(N, 3\) array"):
        f.transform(np.zeros((3, 2)))
    with pytest.raises(InvalidInputError, match=r"^settings: expected a RegistrationSettings"):
        tps_rpm_bij(x, x, settings={"n_iter": 3})  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match=r"^library_clouds: expected at least one cloud"):
        registration_costs([], x)
    with pytest.raises(InvalidInputError, match=r"^library_clouds\[0\]: contains NaN"):
        registration_costs([np.full((5, 3), np.nan)], x, EXECUTION)
    with pytest.raises(InvalidInputError, match=r"^workers: expected an integer >= 1"):
        registration_costs([x], x, workers=0)
    prepared = prepare_library([x])
    with pytest.raises(InvalidInputError, match=r"^library_clouds: PreparedLibrary was prepared with a different"):
        registration_costs(prepared, x, dataclasses.replace(SELECTION, rot_coef=0.1))
    with pytest.raises(InvalidInputError, match=r"^lin: expected shape \(3, 3\)"):
        ThinPlateSpline(centers=x, w=np.zeros((10, 3)), lin=np.eye(2), trans=np.zeros(3))
    with pytest.raises(AttributeError):
        f.w = np.zeros((10, 3))  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        f.w[0, 0] = 1.0


def test_settings_schedules() -> None:
    s = RegistrationSettings(n_iter=3, bend_init=1, bend_final=0.01, rad_init=0.1, rad_final=0.001, rot_coef=0.5)
    np.testing.assert_allclose(s.bend_schedule(), [1.0, 0.1, 0.01])
    np.testing.assert_allclose(s.radius_schedule(), [0.1, 0.01, 0.001])
    np.testing.assert_array_equal(s.rot_coefs(), [0.5, 0.5, 0.5])
    np.testing.assert_array_equal(EXECUTION.rot_coefs(), [1e-4, 1e-4, 1e-1])
