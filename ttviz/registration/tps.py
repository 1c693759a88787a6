"""3-D thin plate splines (SPEC §2): kernel −r, exact fit in the null space of the side conditions.

A TPS on source points X is parameterised by z = [c; B; v] with W = N v, where the columns of N span the null space
of [1 X]ᵀ (so 1ᵀW = 0 and XᵀW = 0 hold by construction). With Φ = [1 X K N] the fitted values at X are Φ z and the
fit objective Σᵢ wᵢ‖f(xᵢ) − yᵢ‖² + λ tr(WᵀKW) + Σₐ ρₐ‖B[a,:] − eₐ‖² has the normal equations
(ΦᵀDΦ + λ K̃ + R̃) z = ΦᵀD y + R̃ z₀ (K̃ = NᵀKN on v, R̃ = diag(ρ) on B, z₀ = identity map).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.linalg
import scipy.linalg.lapack
from scipy.spatial.distance import cdist

from ttviz.errors import InvalidInputError
from ttviz.geometry import check_points
from ttviz.registration.settings import check_bend_coef, rot_coefs

# Relative singular value below which [1 X] counts as rank deficient (coplanar / collinear source points).
_RANK_TOL = 1e-9
# Points closer than this fraction of the cloud's extent count as duplicates (the kernel is then numerically singular).
_DUPLICATE_TOL = 1e-8


def _frozen(arr: np.ndarray) -> np.ndarray:
    out = np.array(arr, dtype=np.float64)
    out.flags.writeable = False
    return out


@dataclass(frozen=True, eq=False)
class ThinPlateSpline:
    """f(x) = K(x, X) W + x B + c with K(r) = −r. centers X (N,3), w W (N,3), lin B (3,3), trans c (3,)."""

    centers: np.ndarray
    w: np.ndarray
    lin: np.ndarray
    trans: np.ndarray

    def __post_init__(self) -> None:
        for name in ("centers", "w", "lin", "trans"):
            object.__setattr__(self, name, _frozen(getattr(self, name)))
        n = len(self.centers)
        shapes = {"centers": (n, 3), "w": (n, 3), "lin": (3, 3), "trans": (3,)}
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise InvalidInputError(f"{name}: expected shape {shape}, got {getattr(self, name).shape}")
            if not np.all(np.isfinite(getattr(self, name))):
                raise InvalidInputError(f"{name}: contains NaN or inf")

    def transform(self, points: np.ndarray) -> np.ndarray:
        """(M,3) -> (M,3) warped points."""
        pts = check_points("points", points)
        return -cdist(pts, self.centers) @ self.w + pts @ self.lin + self.trans

    def jacobian(self, points: np.ndarray) -> np.ndarray:
        """(M,3) -> (M,3,3) with J[i, a, b] = ∂f_a/∂x_b at points[i] (∇(−r) taken as 0 at a centre)."""
        pts = check_points("points", points)
        diff = pts[:, None, :] - self.centers[None]  # (M, N, 3)
        r = np.linalg.norm(diff, axis=2)
        inv_r = np.divide(1.0, r, out=np.zeros_like(r), where=r > 0)
        grad = -diff * inv_r[..., None]  # ∇_x K(x, X_n), (M, N, 3)
        return self.lin.T[None] + np.einsum("mnb,na->mab", grad, self.w)

    def bending_energy(self) -> float:
        """tr(WᵀKW) >= 0 (in this warp's own coordinates)."""
        return float(np.sum(self.w * (-cdist(self.centers, self.centers) @ self.w)))


class TpsBasis:
    """Per-source-cloud precomputation shared by every fit on the same points x (N,3); each operator is computed on
    first use (the compiled registration needs only the value-space ones)."""

    def __init__(self, x: np.ndarray, *, name: str = "x") -> None:
        self.name = name
        n = len(x)
        dist = cdist(x, x)
        off = dist + np.diag(np.full(n, np.inf))
        i, j = np.unravel_index(np.argmin(off), off.shape)
        if off[i, j] <= _DUPLICATE_TOL * max(float(np.ptp(x, axis=0).max()), 1e-300):
            raise InvalidInputError(
                f"{name}: duplicate points (rows {min(i, j)} and {max(i, j)}) make the TPS kernel singular; "
                "remove duplicates first"
            )
        self.x = x
        self.kernel = -dist
        self._affine = np.column_stack([np.ones(n), x])  # P = [1 X] (N,4)
        s = np.linalg.svd(self._affine, compute_uv=False)
        self.rank = int(np.sum(s > s[0] * _RANK_TOL))
        self._rot: tuple[bytes, np.ndarray, np.ndarray] | None = None

    @cached_property
    def null(self) -> np.ndarray:
        """(N, N - rank) orthonormal basis of null([1 X]ᵀ)."""
        u = np.linalg.svd(self._affine, full_matrices=True)[0]
        return u[:, self.rank :]

    @cached_property
    def _k_null(self) -> np.ndarray:
        return self.kernel @ self.null

    @cached_property
    def phi(self) -> np.ndarray:
        """Φ = [1 X K N] (N, Z), Z = N + 4 − rank: the fitted values are Φ z."""
        return np.column_stack([self._affine, self._k_null])

    @cached_property
    def bend(self) -> np.ndarray:
        """(Z, Z) with zᵀ bend z = tr(WᵀKW): K̃ = NᵀKN on v, zero on [c; B]."""
        nz = self.phi.shape[1]
        bend = np.zeros((nz, nz))
        k_tilde = self.null.T @ self._k_null
        bend[4:, 4:] = 0.5 * (k_tilde + k_tilde.T)
        return bend

    def check_determined(self, rho: np.ndarray, *, name: str = "x") -> None:
        """Coplanar / collinear points leave the linear part to the rotation penalty: it must be > 0."""
        if self.rank < 4 and np.any(rho == 0):
            raise InvalidInputError(
                f"{name}: points are coplanar or collinear, so the linear part is undetermined; "
                "use rot_coef > 0 on every axis"
            )

    @cached_property
    def gram(self) -> np.ndarray:
        """ΦᵀΦ (Z, Z), the unit-weight data term."""
        return self.phi.T @ self.phi

    @cached_property
    def values_operators(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(G (N,N), A (4,N)) when the source points are not coplanar (Φ square), else None.

        Values u = f(X) = P a + K N v (P = [1 X]) give v = K̃⁻¹Nᵀu, so tr(WᵀKW) = uᵀGu with G = N K̃⁻¹ Nᵀ, and
        a = [c; B] = A u. A weighted fit is then posed on the values directly, (D + λG + AᵀR̃A) u = D y + AᵀR̃A X,
        which needs no (N,N,N) product per fit. G and A are the blocks of the inverse of the interpolation system
        [[K, P], [Pᵀ, 0]] ([W; a] for values u): one (N+4)² inversion, no null-space basis.
        """
        if self.rank < 4:
            return None
        n = len(self.x)
        bordered = np.zeros((n + 4, n + 4))
        bordered[:n, :n] = self.kernel
        bordered[:n, n:] = self._affine
        bordered[n:, :n] = self._affine.T
        try:
            inverse = np.linalg.inv(bordered)
        except np.linalg.LinAlgError:
            raise InvalidInputError(f"{self.name}: the TPS kernel is singular (nearly duplicate points?)") from None
        g = inverse[:n, :n]
        return 0.5 * (g + g.T), inverse[n:, :n].copy()

    @cached_property
    def _bend_chol(self) -> np.ndarray:
        """Lower Cholesky factor of K̃ = NᵀKN (positive definite for distinct points: −r is conditionally PD)."""
        chol, info = scipy.linalg.lapack.dpotrf(self.bend[4:, 4:], lower=True, clean=True)
        if info != 0:
            raise InvalidInputError(f"{self.name}: the TPS kernel is singular (nearly duplicate points?)")
        return chol

    def z_of_values(self, values: np.ndarray) -> np.ndarray:
        """z (Z,3) of the TPS (non-coplanar points) whose values at X are values (N,3): [A u; K̃⁻¹Nᵀu]."""
        a = self.values_operators[1] @ values  # type: ignore[index]
        v = scipy.linalg.cho_solve((self._bend_chol, True), self.null.T @ values, check_finite=False)
        return np.concatenate([a, v])

    def rotation_terms(self, rho: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(AᵀR̃A (N,N), AᵀR̃A X (N,3)) for rho (3,), cached for the last rho (non-coplanar points)."""
        key = rho.tobytes()
        if self._rot is None or self._rot[0] != key:
            rows = self.values_operators[1][1:4]  # type: ignore[index]
            g_rot = rows.T @ (rho[:, None] * rows)
            self._rot = (key, g_rot, g_rot @ self.x)
        return self._rot[1], self._rot[2]

    def fit(
        self, y: np.ndarray, *, bend_coef: float, rho: np.ndarray, weights: np.ndarray | None, name: str = "x"
    ) -> tuple[np.ndarray, np.ndarray]:
        """(f(X) (N,3), z (Z,3)) of the TPS fit to targets y (N,3), unit weights when weights is None."""
        if weights is None or self.values_operators is None:
            z = self._solve_z(y, bend_coef=bend_coef, rho=rho, weights=weights, name=name)
            return self.phi @ z, z
        g, _ = self.values_operators
        g_rot, h = self.rotation_terms(rho)
        lhs = bend_coef * g
        lhs += g_rot
        lhs.flat[:: len(lhs) + 1] += weights
        u = _spd_solve(lhs, weights[:, None] * y + h, name=name)
        return u, self.z_of_values(u)

    def _solve_z(
        self, y: np.ndarray, *, bend_coef: float, rho: np.ndarray, weights: np.ndarray | None, name: str
    ) -> np.ndarray:
        """z (Z,3) from the normal equations in z (works for coplanar / collinear source points too)."""
        self.check_determined(rho, name=name)
        if weights is None:
            lhs = self.gram + bend_coef * self.bend
            rhs = self.phi.T @ y
        else:
            wphi = self.phi * weights[:, None]
            lhs = wphi.T @ self.phi + bend_coef * self.bend
            rhs = wphi.T @ y
        idx = np.arange(1, 4)
        lhs[idx, idx] += rho
        rhs[idx, idx - 1] += rho
        return _spd_solve(lhs, rhs, name=name)

    def bending(self, z: np.ndarray) -> float:
        """tr(WᵀKW) of the fit z."""
        return float(np.sum(z * (self.bend @ z)))

    def objective(
        self,
        z: np.ndarray,
        values: np.ndarray,
        y: np.ndarray,
        *,
        bend_coef: float,
        rho: np.ndarray,
        weights: np.ndarray | None,
    ) -> float:
        """Σᵢ wᵢ‖f(xᵢ) − yᵢ‖² + λ tr(WᵀKW) + Σₐ ρₐ‖B[a,:] − eₐ‖² of the fit z with values f(X) (N,3)."""
        res = np.sum((values - y) ** 2, axis=1)
        data = float(res.sum() if weights is None else res @ weights)
        rot = float(np.sum(rho[:, None] * (z[1:4] - np.eye(3)) ** 2))
        return data + bend_coef * self.bending(z) + rot

    def spline(self, z: np.ndarray) -> ThinPlateSpline:
        """The ThinPlateSpline of z, in the basis's own coordinates."""
        return ThinPlateSpline(centers=self.x, w=self.null @ z[4:], lin=z[1:4], trans=z[0])

    def values_spline(self, values: np.ndarray) -> ThinPlateSpline:
        """The ThinPlateSpline (non-coplanar points) whose values at X are values (N,3): W = G u, [c; B] = A u."""
        g, a = self.values_operators  # type: ignore[misc]
        affine = a @ values
        return ThinPlateSpline(centers=self.x, w=g @ values, lin=affine[1:4], trans=affine[0])


def _spd_solve(lhs: np.ndarray, rhs: np.ndarray, *, name: str) -> np.ndarray:
    """Solve lhs · X = rhs for a symmetric positive definite (Z,Z) lhs (overwritten) by Cholesky."""
    # lhs is C-ordered and symmetric, so its transpose is the same matrix in the Fortran order LAPACK wants (no copy).
    chol, info = scipy.linalg.lapack.dpotrf(lhs.T, lower=True, clean=False, overwrite_a=True)
    if info != 0:
        raise InvalidInputError(f"{name}: the TPS fit is singular (nearly duplicate points?)")
    out, _ = scipy.linalg.lapack.dpotrs(chol, rhs, lower=True)
    if not np.all(np.isfinite(out)):
        raise InvalidInputError(f"{name}: the TPS fit is numerically singular (nearly duplicate points?)")
    return out


@dataclass(frozen=True)
class UnitBox:
    """x -> scale·(x − center): the cloud's bounding box centred at 0 with largest side 1 (SPEC §3)."""

    center: tuple[float, float, float]
    scale: float

    @staticmethod
    def of(points: np.ndarray, *, name: str = "x") -> UnitBox:
        lo, hi = points.min(axis=0), points.max(axis=0)
        extent = float((hi - lo).max())
        if not extent > 0:
            raise InvalidInputError(f"{name}: all points coincide; need at least 2 distinct points")
        return UnitBox(center=tuple(float(v) for v in (lo + hi) / 2), scale=1.0 / extent)

    def apply(self, points: np.ndarray) -> np.ndarray:
        return (points - np.asarray(self.center)) * self.scale


def unscale_spline(tps: ThinPlateSpline, source: UnitBox, target: UnitBox) -> ThinPlateSpline:
    """The world-coordinate TPS equal to target⁻¹ ∘ tps ∘ source (exact: −r is homogeneous of degree 1)."""
    ratio = source.scale / target.scale
    centers = tps.centers / source.scale + np.asarray(source.center)
    lin = ratio * tps.lin
    trans = np.asarray(target.center) + (tps.trans - source.scale * np.asarray(source.center) @ tps.lin) / target.scale
    return ThinPlateSpline(centers=centers, w=ratio * tps.w, lin=lin, trans=trans)


def _check_weights(weights: np.ndarray | None, n: int, name: str = "weights") -> np.ndarray | None:
    if weights is None:
        return None
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (n,):
        raise InvalidInputError(f"{name}: expected shape ({n},), got {w.shape}")
    if not (np.all(np.isfinite(w)) and np.all(w > 0)):
        raise InvalidInputError(f"{name}: expected finite values > 0")
    return w


def _check_pair(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = check_points("x", x, min_points=2)
    y = check_points("y", y, min_points=1)
    if len(y) != len(x):
        raise InvalidInputError(f"y: expected {len(x)} target points (one per row of x), got {len(y)}")
    return x, y


def fit_tps(
    x: np.ndarray,
    y: np.ndarray,
    *,
    bend_coef: float,
    rot_coef: float | tuple[float, float, float] | np.ndarray = 1e-3,
    weights: np.ndarray | None = None,
) -> ThinPlateSpline:
    """TPS f with f(x) ≈ y: x, y (N,3), λ = bend_coef >= 0, ρ = rot_coef (scalar or per axis), weights (N,) > 0.

    Works in the given coordinates (no rescaling): λ and ρ are relative to the data's units.
    """
    x, y = _check_pair(x, y)
    lam = check_bend_coef(bend_coef)
    rho = rot_coefs(rot_coef)
    w = _check_weights(weights, len(x))
    basis = TpsBasis(x)
    return basis.spline(basis.fit(y, bend_coef=lam, rho=rho, weights=w)[1])


def fit_from_correspondence(
    x: np.ndarray,
    y: np.ndarray,
    corr: np.ndarray,
    *,
    bend_coef: float,
    rot_coef: float | tuple[float, float, float] | np.ndarray = 1e-3,
) -> ThinPlateSpline:
    """World-coordinate TPS x (N,3) -> y (M,3) from a soft correspondence corr (N,M) >= 0 (warp-root variant).

    Rows of corr are normalised here: targets = corr_rownorm · y, weights = row sums (rows without mass are an
    error). As in `tps_rpm_bij`, each cloud is first scaled into its unit box, so λ and ρ mean the same as there.
    """
    x = check_points("x", x, min_points=2)
    y = check_points("y", y, min_points=1)
    c = np.asarray(corr, dtype=np.float64)
    if c.shape != (len(x), len(y)):
        raise InvalidInputError(f"corr: expected shape ({len(x)}, {len(y)}), got {c.shape}")
    if not (np.all(np.isfinite(c)) and np.all(c >= 0)):
        raise InvalidInputError("corr: expected finite values >= 0")
    mass = c.sum(axis=1)
    if not np.all(mass > 0):
        raise InvalidInputError(f"corr: row {int(np.argmin(mass))} has no mass; every source point needs a match")
    lam = check_bend_coef(bend_coef)
    rho = rot_coefs(rot_coef)
    box_x, box_y = UnitBox.of(x, name="x"), UnitBox.of(y, name="y")
    basis = TpsBasis(box_x.apply(x))
    targets = (c / mass[:, None]) @ box_y.apply(y)
    _, z = basis.fit(targets, bend_coef=lam, rho=rho, weights=mass)
    return unscale_spline(basis.spline(z), box_x, box_y)
