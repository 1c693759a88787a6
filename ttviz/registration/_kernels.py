"""Compiled (numba) kernels of precision="float32"; `ttviz.registration.fast` loads them, with a fallback.

The correspondence weights exp(-d / 2r) and the Sinkhorn passes over them run in float32 (distances from hi/lo split
coordinates, a vectorised exp of our own: numba has no SIMD exp here); sums that decide targets, the targets and the
TPS fits run in float64. `correspond` is one TPS-RPM iteration's correspondence step, its passes over the (N, W)
weights by blocks of four rows (shared loads, one float64 widening per block). `first_correspondences` runs the
first iteration of the unit-weight (selection) fits of a set of library entries against one test cloud and
`score_entries` the rest; `rpm_iterations` runs `tps_rpm_bij`'s iterations with Cholesky fits on the values
(`value_fit`), those of f and g in a two-way parallel loop. Per-entry work is sequential and entries are
independent, so results do not depend on how entries are split between threads.
Kernels compile lazily on first call and are cached on disk when a cache directory is writable.

One module on purpose (≈ 600 lines): numba compiles a module's kernels together and they call one another's inlined
helpers (the float32 exp, the distance and Sinkhorn passes); splitting them would duplicate those helpers or add
cross-module compilation for no reader's benefit.
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import prange
from numba.core import types
from numba.extending import intrinsic

from ttviz.registration.fast import LANES, njit_cached

# reassoc lets LLVM vectorise the float32 reductions; no nnan / ninf: inputs may be far-away padding.
_FASTMATH = {"reassoc", "contract", "nsz", "arcp"}

_F32 = np.float32
_LOG2E = _F32(1.4426950408889634)
_LN2_HI = _F32(0.693359375)
_LN2_LO = _F32(-2.12194440e-4)
# exp(x) for x below this is < 2^-126 (smallest normal float32): returned as 0 (no slow subnormal arithmetic).
_EXP_LO = _F32(-87.33)
_EXP_HI = _F32(88.7)
_P0, _P1, _P2 = _F32(1.9875691500e-4), _F32(1.3981999507e-3), _F32(8.3334519073e-3)
_P3, _P4, _P5 = _F32(4.1665795894e-2), _F32(1.6666665459e-1), _F32(5.0000001201e-1)
_ONE, _HALF, _ZERO = _F32(1.0), _F32(0.5), _F32(0.0)
# Rows whose share of a column sum is summed in float32 before it joins the float64 sum (a multiple of 4).
_FLUSH = 16
# Coordinate of padded columns: their weights exp(-d / 2r) underflow to exactly 0.
_FAR = _F32(1e4)


@intrinsic
def _float32_from_bits(typingctx, bits):
    """Reinterpret an int32's bits as a float32 (a vectorisable bitcast)."""

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return types.float32(types.int32), codegen


@njit_cached(inline="always")
def exp32(x):
    """float32 exp: Cephes range reduction x = k ln2 + t and degree-6 polynomial (≤ 3 ulp); 0 below 2^-126."""
    x = min(x, _EXP_HI)
    k = np.floor(x * _LOG2E + _HALF)
    t = x - k * _LN2_HI
    t = t - k * _LN2_LO
    p = ((((_P0 * t + _P1) * t + _P2) * t + _P3) * t + _P4) * t + _P5
    p = p * (t * t) + t + _ONE
    scale = _float32_from_bits((np.int32(max(k, _F32(-126.0))) + np.int32(127)) << np.int32(23))
    return p * scale if x >= _EXP_LO else _ZERO


@njit_cached(fastmath=_FASTMATH)
def exp32_array(x):
    """`exp32` of each element of a (n,) float32 array (tests pin it to np.exp)."""
    out = np.empty_like(x)
    for i in range(x.shape[0]):
        out[i] = exp32(x[i])
    return out


@njit_cached(parallel=True)
def _parallel_sum(x):
    """Σ x (n,), by a parallel loop: its first call starts numba's threading layer."""
    total = 0.0
    for i in prange(x.shape[0]):
        total += x[i]
    return total


def warm_up() -> None:
    """Compile (or load from the cache) a first kernel and a parallel one: `fast` falls back to float64 where this
    fails."""
    exp32_array(np.zeros(1, dtype=np.float32))
    _parallel_sum(np.zeros(2))


@njit_cached(inline="always")
def padded(count):
    """count rounded up to a multiple of LANES."""
    return -(-count // LANES) * LANES


@njit_cached(fastmath=_FASTMATH)
def split_soa(points, width):
    """(hi, lo), each (3, width) float32, hi + lo = the (N, 3) float64 points to ≈ 1e-15; columns N.. sit far away.

    Differences (a_hi − b_hi) + (a_lo − b_lo) are then accurate relative to the difference, not to the coordinates:
    near pairs, whose weights exp(-d / 2r) matter, keep their distances to float32 precision.
    """
    hi = np.full((3, width), _FAR, dtype=np.float32)
    lo = np.zeros((3, width), dtype=np.float32)
    for i in range(points.shape[0]):
        for d in range(3):
            hi[d, i] = points[i, d]
            lo[d, i] = points[i, d] - np.float64(hi[d, i])
    return hi, lo


@njit_cached(fastmath=_FASTMATH, inline="always")
def _axpy(a, x, y):
    """y += a x."""
    for j in range(y.shape[0]):
        y[j] += a * x[j]


@njit_cached(fastmath=_FASTMATH, inline="always")
def _dot(x, y):
    """float32 x · y."""
    s = _ZERO
    for j in range(y.shape[0]):
        s += x[j] * y[j]
    return s


@njit_cached(fastmath=_FASTMATH, inline="always")
def _dot4(p0, p1, p2, p3, c):
    """float32 (p0 · c, p1 · c, p2 · c, p3 · c): four rows share each load of c, four sums hide FMA latency."""
    s0, s1, s2, s3 = _ZERO, _ZERO, _ZERO, _ZERO
    for j in range(c.shape[0]):
        cj = c[j]
        s0 += p0[j] * cj
        s1 += p1[j] * cj
        s2 += p2[j] * cj
        s3 += p3[j] * cj
    return s0, s1, s2, s3


@njit_cached(fastmath=_FASTMATH, inline="always")
def _add4(a0, p0, a1, p1, a2, p2, a3, p3, acc):
    """acc += a0 p0 + a1 p1 + a2 p2 + a3 p3: one load and store of acc per four rows."""
    for j in range(acc.shape[0]):
        acc[j] += a0 * p0[j] + a1 * p1[j] + a2 * p2[j] + a3 * p3[j]


@njit_cached(fastmath=_FASTMATH, inline="always")
def _widen_dot64x4(x, x64, a, b, c, d):
    """x64 = x widened to float64, and (x · a, x · b, x · c, x · d) in float64, in one pass over x."""
    sa, sb, sc, sd = 0.0, 0.0, 0.0, 0.0
    for j in range(x.shape[0]):
        xj = np.float64(x[j])
        x64[j] = xj
        sa += xj * a[j]
        sb += xj * b[j]
        sc += xj * c[j]
        sd += xj * d[j]
    return sa, sb, sc, sd


@njit_cached(fastmath=_FASTMATH, inline="always")
def _flush(part, total):
    """total (float64) += part (float32); part = 0."""
    for j in range(total.shape[0]):
        total[j] += part[j]
        part[j] = _ZERO


@njit_cached(fastmath=_FASTMATH, inline="always")
def _dot64x3(x, a, b, c):
    """float64 (x · a, x · b, x · c) in one pass over x."""
    sa, sb, sc = 0.0, 0.0, 0.0
    for j in range(x.shape[0]):
        xj = x[j]
        sa += xj * a[j]
        sb += xj * b[j]
        sc += xj * c[j]
    return sa, sb, sc


@njit_cached(fastmath=_FASTMATH, inline="always")
def _dot64x2x3(x, y, a, b, c):
    """float64 (x · a, x · b, x · c, y · a, y · b, y · c): two rows share each load of a, b, c."""
    sa, sb, sc, ta, tb, tc = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    for j in range(a.shape[0]):
        xj, yj, aj, bj, cj = x[j], y[j], a[j], b[j], c[j]
        sa += xj * aj
        sb += xj * bj
        sc += xj * cj
        ta += yj * aj
        tb += yj * bj
        tc += yj * cj
    return sa, sb, sc, ta, tb, tc


@njit_cached(fastmath=_FASTMATH, inline="always")
def _add4x3(t, i, u0, u1, u2, u3, z0, z1, z2):
    """z_d += Σ_q t[i+q, d] u_q for d = 0, 1, 2: each load of the four rows u_q serves all three outputs."""
    a0, a1, a2, a3 = t[i, 0], t[i + 1, 0], t[i + 2, 0], t[i + 3, 0]
    b0, b1, b2, b3 = t[i, 1], t[i + 1, 1], t[i + 2, 1], t[i + 3, 1]
    c0, c1, c2, c3 = t[i, 2], t[i + 1, 2], t[i + 2, 2], t[i + 3, 2]
    for j in range(z0.shape[0]):
        v0, v1, v2, v3 = u0[j], u1[j], u2[j], u3[j]
        z0[j] += a0 * v0 + a1 * v1 + a2 * v2 + a3 * v3
        z1[j] += b0 * v0 + b1 * v1 + b2 * v2 + b3 * v3
        z2[j] += c0 * v0 + c1 * v1 + c2 * v2 + c3 * v3


@njit_cached(fastmath=_FASTMATH, inline="always")
def _add4x2(weights, d, p0, p1, p2, p3, acc0, acc1):
    """acc_e += Σ_k weights[d + e, k] p_k for e = 0, 1 (float64 rows p_k)."""
    a0, a1, a2, a3 = weights[d, 0], weights[d, 1], weights[d, 2], weights[d, 3]
    b0, b1, b2, b3 = weights[d + 1, 0], weights[d + 1, 1], weights[d + 1, 2], weights[d + 1, 3]
    for j in range(acc0.shape[0]):
        v0, v1, v2, v3 = p0[j], p1[j], p2[j], p3[j]
        acc0[j] += a0 * v0 + a1 * v1 + a2 * v2 + a3 * v3
        acc1[j] += b0 * v0 + b1 * v1 + b2 * v2 + b3 * v3


@njit_cached(fastmath=_FASTMATH)
def correspond(
    xw, xs, ys, yw, m, inv_2r, prior, frac, iters, floor, prob, c, x_target, y_target, w_n, w_m, x_mass, y_mass
):  # fmt: skip
    """One TPS-RPM correspondence step: fills P = prob (n,W) and c (W,), returns r (n,) (float32 scalings).

    xw (n,3) = f(x), xs (n,3) = x (float64), ys = y, yw = g(y) as `split_soa` pairs of width W = padded(m) (the m
    real columns first), unit-box coordinates; x_mass (n,), y_mass (m,) float64: the rows' and the columns'
    Sinkhorn targets (ones: unit masses). Writes the fit targets and weights of corr = r_i P_ij c_j + floor:
    x_target (n,3), y_target (m,3), w_n (n,), w_m (m,) (float64), as `balance` and `tps_rpm_bij` compute them
    (Sinkhorn with an outlier row and column). Each Sinkhorn pass reads P once: the row pass accumulates the next
    column sums.
    """
    n, width = xw.shape[0], ys[0].shape[1]
    # Column sums accumulate in float64 (float32 over all rows would lose ≈ 1e-6), each `_FLUSH` rows' share summed
    # in float32 first (block_sum): four rows per pass over it, and no float64 widening per row.
    col_sum = np.zeros(width)
    new_col = np.empty(width)
    block_sum = np.zeros(width, dtype=np.float32)
    # Rows by explicit index: unpacking a 2-D array would type them non-contiguous (no vector loads).
    y0, y1, y2, l0, l1, l2 = ys[0][0], ys[0][1], ys[0][2], ys[1][0], ys[1][1], ys[1][2]
    g0, g1, g2, k0, k1, k2 = yw[0][0], yw[0][1], yw[0][2], yw[1][0], yw[1][1], yw[1][2]
    neg = -inv_2r
    for i in range(n):
        a0, a1, a2 = _F32(xw[i, 0]), _F32(xw[i, 1]), _F32(xw[i, 2])
        b0, b1, b2 = _F32(xs[i, 0]), _F32(xs[i, 1]), _F32(xs[i, 2])
        p0, p1, p2 = _F32(xw[i, 0] - a0), _F32(xw[i, 1] - a1), _F32(xw[i, 2] - a2)
        q0, q1, q2 = _F32(xs[i, 0] - b0), _F32(xs[i, 1] - b1), _F32(xs[i, 2] - b2)
        row = prob[i]
        # Two passes over the row, each with few live values: one pass holding all twelve row values and the exp
        # constants spills registers in every iteration.
        for j in range(width):
            e0 = (a0 - y0[j]) + (p0 - l0[j])
            e1 = (a1 - y1[j]) + (p1 - l1[j])
            e2 = (a2 - y2[j]) + (p2 - l2[j])
            row[j] = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        for j in range(width):
            f0 = (b0 - g0[j]) + (q0 - k0[j])
            f1 = (b1 - g1[j]) + (q1 - k1[j])
            f2 = (b2 - g2[j]) + (q2 - k2[j])
            row[j] = (row[j] + np.sqrt(f0 * f0 + f1 * f1 + f2 * f2)) * neg
        for j in range(width):
            row[j] = exp32(row[j])
        # Column sums by blocks of four rows (a separate loop: one output per loop keeps both vectorised).
        if i % 4 == 3:
            _add4(_ONE, prob[i - 3], _ONE, prob[i - 2], _ONE, prob[i - 1], _ONE, row, block_sum)
        if i % _FLUSH == _FLUSH - 1:
            _flush(block_sum, col_sum)
    for i in range(n - n % 4, n):
        _axpy(1.0, prob[i], col_sum)
    _flush(block_sum, col_sum)
    corner = prior * np.sqrt(n * m)
    a_out, b_out = m * frac, n * frac
    # The first column pass sees scalings 1 (every row and the outlier row).
    for j in range(m):
        col_sum[j] += prior
    col_out = prior * n + corner
    c[m:] = _ZERO
    for it in range(iters):
        sum_c = 0.0
        for j in range(m):
            cj = y_mass[j] / col_sum[j]
            c[j] = cj
            sum_c += cj
        c_out = b_out / col_out
        if it == iters - 1:
            break
        sum_r = 0.0
        new_col[:] = 0.0
        out_mass = prior * c_out
        for i in range(0, n - 3, 4):
            p0, p1, p2, p3 = prob[i], prob[i + 1], prob[i + 2], prob[i + 3]
            s0, s1, s2, s3 = _dot4(p0, p1, p2, p3, c)
            r0, r1 = x_mass[i] / (s0 + out_mass), x_mass[i + 1] / (s1 + out_mass)
            r2, r3 = x_mass[i + 2] / (s2 + out_mass), x_mass[i + 3] / (s3 + out_mass)
            sum_r += (r0 + r1) + (r2 + r3)
            _add4(_F32(r0), p0, _F32(r1), p1, _F32(r2), p2, _F32(r3), p3, block_sum)
            if i % _FLUSH == _FLUSH - 4:
                _flush(block_sum, new_col)
        for i in range(n - n % 4, n):
            ri = x_mass[i] / (_dot(prob[i], c) + out_mass)
            sum_r += ri
            _axpy(ri, prob[i], new_col)
        _flush(block_sum, new_col)
        r_out = a_out / (prior * sum_c + corner * c_out)
        for j in range(m):
            col_sum[j] = new_col[j] + prior * r_out
        col_out = prior * sum_r + corner * r_out
    return _last_pass(xs, ys, m, prior * c_out, floor, prob, c, x_target, y_target, w_n, w_m, x_mass)


@njit_cached(fastmath=_FASTMATH)
def _last_pass(xs, ys, m, out_mass, floor, prob, c, x_target, y_target, w_n, w_m, x_mass):
    """The last Sinkhorn row pass, r_i = x_mass_i / (Σ_j P_ij c_j + out_mass), fused with the targets and weights.

    Their sums run in float64: targets are weighted means of points, needed to better than float32 coordinates.
    Rows go by blocks of four: each block's rows are widened to float64 once, and its contribution to the column
    sums is added in one pass.
    """
    n, width = prob.shape
    hi, lo = ys
    y64 = np.empty((3, width))
    for d in range(3):
        for j in range(width):
            y64[d, j] = (np.float64(hi[d, j]) + lo[d, j]) * c[j]  # c = 0 on padding
    c64 = c.astype(np.float64)
    bwd = np.zeros((4, width))
    r = np.empty(n, dtype=np.float32)
    sum_y0, sum_y1, sum_y2 = 0.0, 0.0, 0.0
    for j in range(m):
        sum_y0 += np.float64(hi[0, j]) + lo[0, j]
        sum_y1 += np.float64(hi[1, j]) + lo[1, j]
        sum_y2 += np.float64(hi[2, j]) + lo[2, j]
    sum_x0, sum_x1, sum_x2 = 0.0, 0.0, 0.0
    rows64 = np.zeros((4, width))
    weights = np.zeros((4, 4))  # weights[d, k]: row k's coefficient in bwd[d]
    for block in range(0, n, 4):
        count = min(4, n - block)
        for k in range(count):
            i = block + k
            s, s0, s1, s2 = _widen_dot64x4(prob[i], rows64[k], c64, y64[0], y64[1], y64[2])
            ri64 = x_mass[i] / (s + out_mass)
            r[i] = ri64
            sum_x0 += xs[i, 0]
            sum_x1 += xs[i, 1]
            sum_x2 += xs[i, 2]
            weights[0, k], weights[1, k], weights[2, k] = ri64 * xs[i, 0], ri64 * xs[i, 1], ri64 * xs[i, 2]
            weights[3, k] = ri64
            w = ri64 * s + floor * m
            w_n[i] = w
            x_target[i, 0] = (ri64 * s0 + floor * sum_y0) / w
            x_target[i, 1] = (ri64 * s1 + floor * sum_y1) / w
            x_target[i, 2] = (ri64 * s2 + floor * sum_y2) / w
        for k in range(count, 4):  # a last, short block adds zeros
            weights[:, k] = 0.0
        for d in range(0, 4, 2):  # two outputs per loop: each load of a row serves both, and all stays in registers
            _add4x2(weights, d, rows64[0], rows64[1], rows64[2], rows64[3], bwd[d], bwd[d + 1])
    for j in range(m):
        cj = c64[j]
        w = cj * bwd[3, j] + floor * n
        w_m[j] = w
        y_target[j, 0] = (cj * bwd[0, j] + floor * sum_x0) / w
        y_target[j, 1] = (cj * bwd[1, j] + floor * sum_x1) / w
        y_target[j, 2] = (cj * bwd[2, j] + floor * sum_x2) / w
    return r


@njit_cached(fastmath=_FASTMATH)
def _fit_values(u, nrow, nz, scale, h, target, values):
    """Unit-weight TPS fit in a cloud's eigenbasis (see `batch`): returns z (3,nz), writes values = U z (nrow,3).

    u (≥ nrow, ≥ nz) (columns nz.. zero up to padded(nz)), scale (nz,) = 1 / (1 + λσ), h (nz,3), target (nrow,3):
    z[d,k] = (Σ_i U_ik target_id + h_kd) scale_k. float64; Uᵀ target by blocks of four rows of U and
    U z by pairs of rows: loads, not FMAs, bound both passes.
    """
    nzp = padded(nz)
    z = np.zeros((3, nzp))
    z0, z1, z2 = z[0], z[1], z[2]
    for i in range(0, nrow - 3, 4):
        _add4x3(target, i, u[i, :nzp], u[i + 1, :nzp], u[i + 2, :nzp], u[i + 3, :nzp], z0, z1, z2)
    for i in range(nrow - nrow % 4, nrow):
        for d in range(3):
            _axpy(target[i, d], u[i, :nzp], z[d])
    for d in range(3):
        zd = z[d]
        for k in range(nz):
            zd[k] = (zd[k] + h[k, d]) * scale[k]
    for i in range(0, nrow - 1, 2):
        v0, v1, v2, w0, w1, w2 = _dot64x2x3(u[i, :nzp], u[i + 1, :nzp], z0, z1, z2)
        values[i, 0], values[i, 1], values[i, 2] = v0, v1, v2
        values[i + 1, 0], values[i + 1, 1], values[i + 1, 2] = w0, w1, w2
    if nrow % 2:
        values[nrow - 1, 0], values[nrow - 1, 1], values[nrow - 1, 2] = _dot64x3(u[nrow - 1, :nzp], z0, z1, z2)
    return z[:, :nz]


@njit_cached(fastmath=_FASTMATH)
def _fit_cost(z, values, target, sigma, lin, rho, lam, objective):
    """tr(WᵀKW) = Σ_k σ_k ‖z_k‖² of a fit, plus its residual, λ and rotation terms when objective."""
    bend = 0.0
    for k in range(sigma.shape[0]):
        bend += sigma[k] * (z[0, k] ** 2 + z[1, k] ** 2 + z[2, k] ** 2)
    if not objective:
        return bend
    res = 0.0
    for i in range(values.shape[0]):
        for d in range(3):
            res += (values[i, d] - target[i, d]) ** 2
    rot = 0.0
    for a in range(3):
        for b in range(3):
            lin_ab = 0.0
            for k in range(lin.shape[1]):
                lin_ab += lin[a, k] * z[b, k]
            rot += rho[a] * (lin_ab - (1.0 if a == b else 0.0)) ** 2
    return res + lam * bend + rot


@njit_cached(fastmath=_FASTMATH, nogil=True)
def first_correspondences(
    entries, points, sizes, medians, ys, test_median, rads, prior, frac, iters, floor, x_masses, y_mass,
    x_targets, y_targets,
):  # fmt: skip
    """The first iteration's correspondence step of the selection fits of each library entry e in entries: writes
    its fit targets x_targets[e] (≥ N_e,3), y_targets[e] (M,3).

    It needs no fit operator of the test cloud (both clouds start median-aligned), so it can run while that is
    prepared. Library arrays as in `PreparedLibrary`; ys (M,3) the test cloud in its unit box, test_median (3,);
    x_masses (L, ≥ N_e), y_mass (M,) float64: the entries' row and the test cloud's column masses (ones: unit).
    """
    m, n_max = ys.shape[0], points.shape[1]
    width = padded(m)
    ys_split = split_soa(ys, width)
    prob = np.empty((n_max, width), dtype=np.float32)
    c = np.empty(width, dtype=np.float32)
    w_n, w_m = np.empty(n_max), np.empty(m)
    x_warped, y_warped = np.empty((n_max, 3)), np.empty((m, 3))
    for e in entries:
        n = sizes[e]
        xs, xw = points[e, :n], x_warped[:n]
        for d in range(3):
            shift = test_median[d] - medians[e, d]
            for i in range(n):
                xw[i, d] = xs[i, d] + shift
            for j in range(m):
                y_warped[j, d] = ys[j, d] - shift
        correspond(
            xw, xs, ys_split, split_soa(y_warped, width), m, _F32(0.5 / rads[0]), prior, frac, iters, floor,
            prob[:n], c, x_targets[e, :n], y_targets[e], w_n[:n], w_m, x_masses[e, :n], y_mass,
        )  # fmt: skip


@njit_cached(fastmath=_FASTMATH, nogil=True)
def score_entries(
    entries, points, sizes, zsizes, u, sigma, h, lin, x_targets, y_targets,
    ys, test_u, test_sigma, test_h, test_lin,
    rho, lams, rads, prior, frac, iters, floor, x_masses, y_mass, objective, out,
):  # fmt: skip
    """out[e] = selection cost (unit-weight fits) of library entry e against the test cloud, for each e in entries,
    from the first iteration's targets x_targets[e], y_targets[e] (`first_correspondences`) on.

    Library arrays as in `PreparedLibrary` (entry e uses sizes[e] rows and zsizes[e] basis columns, u zero-padded to
    a multiple of LANES columns); test cloud ys (M,3) with its fit operator test_u (M,Zg'), test_sigma (Zg,),
    test_h (Zg,3), test_lin (3,Zg); x_masses (L, ≥ N_e), y_mass (M,): the Sinkhorn masses, as in
    `first_correspondences`.
    """
    m, n_max = ys.shape[0], points.shape[1]
    zg = test_sigma.shape[0]
    width = padded(m)
    ys_split = split_soa(ys, width)
    prob = np.empty((n_max, width), dtype=np.float32)
    c = np.empty(width, dtype=np.float32)
    x_target, y_target = np.empty((n_max, 3)), np.empty((m, 3))
    w_n, w_m = np.empty(n_max), np.empty(m)
    x_warped, y_warped = np.empty((n_max, 3)), np.empty((m, 3))
    for e in entries:
        n, nz = sizes[e], zsizes[e]
        xs, xw, xt = points[e, :n], x_warped[:n], x_target[:n]
        xt[:] = x_targets[e, :n]
        y_target[:] = y_targets[e]
        for it in range(lams.shape[0]):
            if it > 0:
                correspond(
                    xw, xs, ys_split, split_soa(y_warped, width), m, _F32(0.5 / rads[it]), prior, frac, iters,
                    floor, prob[:n], c, xt, y_target, w_n[:n], w_m, x_masses[e, :n], y_mass,
                )  # fmt: skip
            z_f = _fit_values(u[e], n, nz, 1.0 / (1.0 + lams[it] * sigma[e, :nz]), h[e], xt, xw)
            z_g = _fit_values(test_u, m, zg, 1.0 / (1.0 + lams[it] * test_sigma), test_h, y_target, y_warped)
        lam = lams[lams.shape[0] - 1]
        out[e] = _fit_cost(z_f, xw, xt, sigma[e, :nz], lin[e, :, :nz], rho, lam, objective) + _fit_cost(
            z_g, y_warped, y_target, test_sigma, test_lin, rho, lam, objective
        )


@njit_cached(fastmath=_FASTMATH)
def value_fit(g, g_rot, rot_rows, rho, h, lam, weights, target, values):
    """Weighted TPS fit on the values (see `TpsBasis.values_operators`), float64: returns tr(WᵀKW) = Σ_d u_dᵀ G u_d.

    Solves (diag(w) + λG + R) u = w ∘ target + h by Cholesky, with R = g_rot = rot_rowsᵀ diag(rho) rot_rows (N,N),
    g (N,N), h, target (N,3); writes u to values (N,3). Raises np.linalg.LinAlgError when not positive definite.
    """
    n = g.shape[0]
    lhs = np.empty((n, n))
    for i in range(n):
        gi, ri, li = g[i], g_rot[i], lhs[i]
        for j in range(n):
            li[j] = lam * gi[j] + ri[j]
        li[i] += weights[i]
    chol = np.linalg.cholesky(lhs)
    u = np.empty((3, n))
    u0, u1, u2 = u[0], u[1], u[2]
    for i in range(n):
        u0[i] = weights[i] * target[i, 0] + h[i, 0]
        u1[i] = weights[i] * target[i, 1] + h[i, 1]
        u2[i] = weights[i] * target[i, 2] + h[i, 2]
    for i in range(n):  # L y = b, by rows (dot products)
        row = chol[i]
        s0, s1, s2 = 0.0, 0.0, 0.0
        for k in range(i):
            s0 += row[k] * u0[k]
            s1 += row[k] * u1[k]
            s2 += row[k] * u2[k]
        inv = 1.0 / row[i]
        u0[i] = (u0[i] - s0) * inv
        u1[i] = (u1[i] - s1) * inv
        u2[i] = (u2[i] - s2) * inv
    for i in range(n - 1, -1, -1):  # Lᵀ u = y, by rows of L (axpy)
        row = chol[i]
        inv = 1.0 / row[i]
        a0, a1, a2 = u0[i] * inv, u1[i] * inv, u2[i] * inv
        u0[i], u1[i], u2[i] = a0, a1, a2
        for k in range(i):
            u0[k] -= row[k] * a0
            u1[k] -= row[k] * a1
            u2[k] -= row[k] * a2
    # λ G u = w ∘ (target − u) + h − R u (the normal equations), so uᵀGu needs no (N,N) product; R is rank 3.
    lin = rot_rows @ u.T  # (3,3)
    rot_u = rot_rows.T @ (rho.reshape(3, 1) * lin)  # (N,3)
    bend = 0.0
    for i in range(n):
        ui = (u0[i], u1[i], u2[i])
        for d in range(3):
            bend += ui[d] * (weights[i] * (target[i, d] - ui[d]) + h[i, d] - rot_u[i, d])
        values[i, 0], values[i, 1], values[i, 2] = u0[i], u1[i], u2[i]
    return bend / lam


@njit_cached(fastmath=_FASTMATH)
def _value_fit_cost(ops, rho, lam, weights, target, values, objective):
    """`value_fit` with ops = (G, R, h, rows 1..3 of A); returns its bending energy, or its objective; NaN where
    the system is not positive definite (an exception cannot leave a parallel loop)."""
    g, g_rot, h, rot_rows = ops
    try:
        bend = value_fit(g, g_rot, rot_rows, rho, h, lam, weights, target, values)
    except Exception:
        return np.nan
    if not objective:
        return bend
    res = 0.0
    for i in range(values.shape[0]):
        for d in range(3):
            res += weights[i] * (values[i, d] - target[i, d]) ** 2
    lin = rot_rows @ values  # (3,3): the linear part B
    rot = 0.0
    for a in range(3):
        for b in range(3):
            rot += rho[a] * (lin[a, b] - (1.0 if a == b else 0.0)) ** 2
    return res + lam * bend + rot


@njit_cached(fastmath=_FASTMATH, nogil=True, parallel=True)
def rpm_iterations(
    start, stop, xs, ys, x_warped, y_warped, lams, rads, prior, frac, iters, floor, weighted, objective,
    ops_f, ops_g, rho, prob, c, costs, x_mass, y_mass,
):  # fmt: skip
    """Iterations start..stop-1 of `tps_rpm_bij` (non-coplanar clouds): updates x_warped (n,3), y_warped (m,3),
    prob and c, writes costs[i] = (cost of f, cost of g); returns the row scalings r (n,) of the last one.

    xs (n,3) float64, ys its `split_soa` (width W); ops_f, ops_g as `_value_fit_cost` takes them; unit weights
    unless weighted; x_mass (n,), y_mass (m,): x's row and y's column masses (`tps_rpm_bij`'s, ones without). The
    fits of f and g are independent: with numba's thread count at 2 they run at once, each on one thread with the
    same operations as alone.
    """
    n, m, width = xs.shape[0], y_warped.shape[0], prob.shape[1]
    x_target, y_target = np.empty((n, 3)), np.empty((m, 3))
    w_n, w_m = np.empty(n), np.empty(m)
    weights_f = w_n if weighted else np.ones(n)
    weights_g = w_m if weighted else np.ones(m)
    r = np.empty(n, dtype=np.float32)
    for it in range(start, stop):
        r = correspond(
            x_warped, xs, ys, split_soa(y_warped, width), m, _F32(0.5 / rads[it]), prior, frac, iters, floor,
            prob, c, x_target, y_target, w_n, w_m, x_mass, y_mass,
        )  # fmt: skip
        lam = lams[it]
        for direction in prange(2):
            if direction == 0:
                costs[it, 0] = _value_fit_cost(ops_f, rho, lam, weights_f, x_target, x_warped, objective)
            else:
                costs[it, 1] = _value_fit_cost(ops_g, rho, lam, weights_g, y_target, y_warped, objective)
    return r
