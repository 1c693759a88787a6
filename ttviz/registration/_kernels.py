"""Compiled (numba) kernels of the float32 fast path; `ttviz.registration.fast` loads them, with a fallback.

Correspondences (distances, exponentials, Sinkhorn, targets) run in float32, TPS fits in float64. One call of
`correspond` is one TPS-RPM iteration's correspondence step; `score_entries` runs every iteration of every
selection fit (unit weights) of a set of library entries against one test cloud. Per-entry work is sequential and
entries are independent, so results do not depend on how entries are split between threads. Kernels compile
lazily on first call and are cached on disk when a cache directory is writable.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic

from ttviz.registration.fast import LANES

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
# Coordinate of padded columns: their weights exp(-d / 2r) underflow to exactly 0.
_FAR = _F32(1e4)


def _jit(**options):
    def wrap(fn):
        try:
            return nb.njit(cache=True, **options)(fn)
        except RuntimeError:  # no writable cache directory (read-only install, no home): compile in each process
            return nb.njit(cache=False, **options)(fn)

    return wrap


@intrinsic
def _float32_from_bits(typingctx, bits):
    """Reinterpret an int32's bits as a float32 (a vectorisable bitcast)."""

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return types.float32(types.int32), codegen


@_jit(inline="always")
def exp32(x):
    """float32 exp: Cephes range reduction x = k ln2 + t and degree-6 polynomial (≈ 1 ulp); 0 below 2^-126."""
    x = min(x, _EXP_HI)
    k = np.floor(x * _LOG2E + _HALF)
    t = x - k * _LN2_HI
    t = t - k * _LN2_LO
    p = ((((_P0 * t + _P1) * t + _P2) * t + _P3) * t + _P4) * t + _P5
    p = p * (t * t) + t + _ONE
    scale = _float32_from_bits((np.int32(max(k, _F32(-126.0))) + np.int32(127)) << np.int32(23))
    return p * scale if x >= _EXP_LO else _ZERO


@_jit(fastmath=_FASTMATH)
def exp32_array(x):
    """Elementwise `exp32` of a float32 array (tests pin it to np.exp)."""
    out = np.empty_like(x)
    flat_in, flat_out = x.ravel(), out.ravel()
    for i in range(flat_in.size):
        flat_out[i] = exp32(flat_in[i])
    return out


@_jit(inline="always")
def padded(count):
    """count rounded up to a multiple of LANES."""
    return -(-count // LANES) * LANES


@_jit(fastmath=_FASTMATH)
def soa(points, width):
    """(3, width) float32 copy of (N, 3) points, unit-stride rows for vector loops; columns N.. sit far away."""
    out = np.full((3, width), _FAR, dtype=np.float32)
    for i in range(points.shape[0]):
        for d in range(3):
            out[d, i] = points[i, d]
    return out


@_jit(fastmath=_FASTMATH, inline="always")
def _axpy(a, x, y):
    """y += a x."""
    for j in range(y.shape[0]):
        y[j] += a * x[j]


@_jit(fastmath=_FASTMATH, inline="always")
def _dot(x, y):
    s = _ZERO
    for j in range(y.shape[0]):
        s += x[j] * y[j]
    return s


@_jit(fastmath=_FASTMATH)
def correspond(xw, xs, ys_t, yw_t, m, inv_2r, prior, frac, iters, floor, prob, c, x_target, y_target, w_n, w_m):
    """One TPS-RPM correspondence step: fills P = prob (n,W) and c (W,), returns r (n,) (float32 scalings).

    xw (n,3) = f(x), xs (n,3) = x, ys_t (3,W) = y, yw_t (3,W) = g(y) in unit-box coordinates, the m real columns
    of ys_t / yw_t padded far away to W = padded(m). Writes the fit targets and weights of corr = r_i P_ij c_j + floor:
    x_target (n,3), y_target (m,3), w_n (n,), w_m (m,), as `balance` and `tps_rpm_bij` compute them (Sinkhorn with
    an outlier row and column). Each Sinkhorn pass reads P once: the row pass accumulates the next column sums.
    """
    n, width = xw.shape[0], ys_t.shape[1]
    col_sum = np.zeros(width, dtype=np.float32)
    new_col = np.empty(width, dtype=np.float32)
    y0, y1, y2 = ys_t[0], ys_t[1], ys_t[2]
    g0, g1, g2 = yw_t[0], yw_t[1], yw_t[2]
    neg = -inv_2r
    for i in range(n):
        a0, a1, a2 = _F32(xw[i, 0]), _F32(xw[i, 1]), _F32(xw[i, 2])
        b0, b1, b2 = _F32(xs[i, 0]), _F32(xs[i, 1]), _F32(xs[i, 2])
        row = prob[i]
        for j in range(width):
            e0, e1, e2 = a0 - y0[j], a1 - y1[j], a2 - y2[j]
            f0, f1, f2 = b0 - g0[j], b1 - g1[j], b2 - g2[j]
            d = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2) + np.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
            p = exp32(d * neg)
            row[j] = p
            col_sum[j] += p
    prior32 = _F32(prior)
    corner = _F32(prior * np.sqrt(n * m))
    a_out, b_out = _F32(m * frac), _F32(n * frac)
    # The first column pass sees scalings 1 (every row and the outlier row).
    for j in range(m):
        col_sum[j] += prior32
    col_out = prior32 * _F32(n) + corner
    c[m:] = _ZERO
    for it in range(iters):
        sum_c = _ZERO
        for j in range(m):
            c[j] = _ONE / col_sum[j]
            sum_c += c[j]
        c_out = b_out / col_out
        if it == iters - 1:
            break
        sum_r = _ZERO
        new_col[:] = _ZERO
        for i in range(n):
            ri = _ONE / (_dot(prob[i], c) + prior32 * c_out)
            sum_r += ri
            _axpy(ri, prob[i], new_col)
        r_out = a_out / (prior32 * sum_c + corner * c_out)
        for j in range(m):
            col_sum[j] = new_col[j] + prior32 * r_out
        col_out = prior32 * sum_r + corner * r_out
    return _last_pass(xs, ys_t, m, prior32 * c_out, floor, prob, c, x_target, y_target, w_n, w_m)


@_jit(fastmath=_FASTMATH)
def _last_pass(xs, ys_t, m, out_mass, floor, prob, c, x_target, y_target, w_n, w_m):
    """The last Sinkhorn row pass, r_i = 1 / (Σ_j P_ij c_j + out_mass), fused with the targets and weights."""
    n, width = prob.shape
    cy0, cy1, cy2 = c * ys_t[0], c * ys_t[1], c * ys_t[2]
    bwd0, bwd1 = np.zeros(width, dtype=np.float32), np.zeros(width, dtype=np.float32)
    bwd2, bwd_w = np.zeros(width, dtype=np.float32), np.zeros(width, dtype=np.float32)
    r = np.empty(n, dtype=np.float32)
    sum_y0, sum_y1, sum_y2 = 0.0, 0.0, 0.0
    for j in range(m):
        sum_y0 += ys_t[0, j]
        sum_y1 += ys_t[1, j]
        sum_y2 += ys_t[2, j]
    sum_x0, sum_x1, sum_x2 = 0.0, 0.0, 0.0
    for i in range(n):
        row = prob[i]
        s, s0, s1, s2 = _ZERO, _ZERO, _ZERO, _ZERO
        for j in range(width):
            p = row[j]
            s += p * c[j]
            s0 += p * cy0[j]
            s1 += p * cy1[j]
            s2 += p * cy2[j]
        ri = _ONE / (s + out_mass)
        r[i] = ri
        sum_x0 += xs[i, 0]
        sum_x1 += xs[i, 1]
        sum_x2 += xs[i, 2]
        # One output per loop, so that each vectorises.
        _axpy(ri, row, bwd_w)
        _axpy(ri * _F32(xs[i, 0]), row, bwd0)
        _axpy(ri * _F32(xs[i, 1]), row, bwd1)
        _axpy(ri * _F32(xs[i, 2]), row, bwd2)
        ri64 = np.float64(ri)
        w = ri64 * s + floor * m
        w_n[i] = w
        x_target[i, 0] = (ri64 * s0 + floor * sum_y0) / w
        x_target[i, 1] = (ri64 * s1 + floor * sum_y1) / w
        x_target[i, 2] = (ri64 * s2 + floor * sum_y2) / w
    for j in range(m):
        cj = np.float64(c[j])
        w = cj * bwd_w[j] + floor * n
        w_m[j] = w
        y_target[j, 0] = (cj * bwd0[j] + floor * sum_x0) / w
        y_target[j, 1] = (cj * bwd1[j] + floor * sum_x1) / w
        y_target[j, 2] = (cj * bwd2[j] + floor * sum_x2) / w
    return r


@_jit(fastmath=_FASTMATH)
def _fit_values(u, scale, h, target, values):
    """Unit-weight TPS fit in a cloud's eigenbasis (see `batch`): returns z (3,Z) f32, writes values = U z (N,3).

    u (N,Z) f32 (zero-padded columns), scale (Z,) = 1 / (1 + λσ), h (Z,3), target (N,3);
    z[d,k] = (Σ_i U_ik target_id + h_kd) scale_k.
    """
    nrow, nz = u.shape
    z = np.zeros((3, nz), dtype=np.float32)
    for d in range(3):
        zd = z[d]
        for i in range(nrow):
            _axpy(_F32(target[i, d]), u[i], zd)
        for k in range(nz):
            zd[k] = (zd[k] + _F32(h[k, d])) * _F32(scale[k])
    for i in range(nrow):
        ui = u[i]
        values[i, 0] = _dot(ui, z[0])
        values[i, 1] = _dot(ui, z[1])
        values[i, 2] = _dot(ui, z[2])
    return z


@_jit(fastmath=_FASTMATH)
def _fit_cost(z, values, target, sigma, lin, rho, lam, objective):
    """tr(WᵀKW) = Σ_k σ_k ‖z_k‖² of a fit (float64 sums), plus residual, λ and rotation terms when objective."""
    bend = 0.0
    for k in range(sigma.shape[0]):
        bend += sigma[k] * (np.float64(z[0, k]) ** 2 + np.float64(z[1, k]) ** 2 + np.float64(z[2, k]) ** 2)
    if not objective:
        return bend
    res = 0.0
    for i in range(values.shape[0]):
        for d in range(3):
            res += (np.float64(values[i, d]) - target[i, d]) ** 2
    rot = 0.0
    for a in range(3):
        for b in range(3):
            lin_ab = 0.0
            for k in range(lin.shape[1]):
                lin_ab += lin[a, k] * z[b, k]
            rot += rho[a] * (lin_ab - (1.0 if a == b else 0.0)) ** 2
    return res + lam * bend + rot


@_jit(fastmath=_FASTMATH, nogil=True)
def score_entries(
    entries, points, sizes, zsizes, u32, u32_offsets, sigma, h, lin, medians,
    ys, test_u32, test_sigma, test_h, test_lin, test_median,
    rho, lams, rads, prior, frac, iters, floor, objective, out,
):  # fmt: skip
    """out[e] = selection cost (unit-weight fits) of library entry e against the test cloud, for each e in entries.

    Library arrays as in `PreparedLibrary` (u32, u32_offsets = `PreparedLibrary.u32`); test cloud ys (M,3) with
    test_u32 (M,padded(Zg)) float32, test_sigma (Zg,), test_h (Zg,3), test_lin (3,Zg).
    """
    m, n_max = ys.shape[0], points.shape[1]
    width = padded(m)
    ys_t = soa(ys, width)
    prob = np.empty((n_max, width), dtype=np.float32)
    c = np.empty(width, dtype=np.float32)
    x_target, y_target = np.empty((n_max, 3)), np.empty((m, 3))
    w_n, w_m = np.empty(n_max), np.empty(m)
    x_warped, y_warped = np.empty((n_max, 3)), np.empty((m, 3))
    zg = test_sigma.shape[0]
    h_g = np.zeros((test_u32.shape[1], 3))
    h_g[:zg] = test_h
    scale_g = np.ones(test_u32.shape[1])
    for e in entries:
        n, nz = sizes[e], zsizes[e]
        nzp = padded(nz)
        xs = points[e, :n]
        uf = u32[u32_offsets[e] : u32_offsets[e] + n * nzp].reshape(n, nzp)
        xw, xt = x_warped[:n], x_target[:n]
        h_f = np.zeros((nzp, 3))
        h_f[:nz] = h[e, :nz]
        scale_f = np.ones(nzp)
        for d in range(3):
            shift = test_median[d] - medians[e, d]
            for i in range(n):
                xw[i, d] = xs[i, d] + shift
            for j in range(m):
                y_warped[j, d] = ys[j, d] - shift
        for it in range(lams.shape[0]):
            correspond(
                xw, xs, ys_t, soa(y_warped, width), m, _F32(0.5 / rads[it]), prior, frac, iters, floor,
                prob[:n], c, xt, y_target, w_n[:n], w_m,
            )  # fmt: skip
            scale_f[:nz] = 1.0 / (1.0 + lams[it] * sigma[e, :nz])
            scale_g[:zg] = 1.0 / (1.0 + lams[it] * test_sigma)
            z_f = _fit_values(uf, scale_f, h_f, xt, xw)
            z_g = _fit_values(test_u32, scale_g, h_g, y_target, y_warped)
        lam = lams[lams.shape[0] - 1]
        out[e] = _fit_cost(z_f[:, :nz], xw, xt, sigma[e, :nz], lin[e, :, :nz], rho, lam, objective) + _fit_cost(
            z_g[:, :zg], y_warped, y_target, test_sigma, test_lin, rho, lam, objective
        )
