"""A cubic smoothing spline through samples of a curve (Reinsch's banded solve), vectorised over the coordinates."""

from __future__ import annotations

import numpy as np
import scipy.linalg


def smoothing_spline(t: np.ndarray, values: np.ndarray, at: np.ndarray, *, lam: float) -> np.ndarray:
    """(K,D) values at `at` (K,) in [t[0], t[-1]] of the natural cubic smoothing spline through (M,D) values at
    increasing t (M,), M >= 3: the minimiser of Σ ‖values_i − g(t_i)‖² + lam ∫ ‖g''‖² (as scipy's
    `make_smoothing_spline`, which tests pin it to; Reinsch's banded solve, vectorised over D, is ≈ 8× faster).
    """
    h = np.diff(t)
    inv = 1.0 / h
    # Q (M, M-2): column j has 1/h_j, -1/h_j - 1/h_{j+1}, 1/h_{j+1} in rows j, j+1, j+2; Qᵀg = Rγ for the spline's
    # values g and interior second derivatives γ, R tridiagonal.
    qa, qb, qc = inv[:-1], -inv[:-1] - inv[1:], inv[1:]
    band = np.zeros((3, len(t) - 2))  # R + lam QᵀQ (pentadiagonal), upper form
    band[2] = (h[:-1] + h[1:]) / 3.0 + lam * (qa**2 + qb**2 + qc**2)
    band[1, 1:] = h[1:-1] / 6.0 + lam * (qb[:-1] * qc[:-1] + qa[1:] * qb[1:])
    band[0, 2:] = lam * qc[:-2] * qa[2:]
    gamma = scipy.linalg.solveh_banded(
        band, qa[:, None] * values[:-2] + qb[:, None] * values[1:-1] + qc[:, None] * values[2:]
    )
    g = values.astype(np.float64)
    g[:-2] -= lam * qa[:, None] * gamma
    g[1:-1] -= lam * qb[:, None] * gamma
    g[2:] -= lam * qc[:, None] * gamma
    second = np.zeros_like(g)
    second[1:-1] = gamma
    k = np.clip(np.searchsorted(t, at, side="right") - 1, 0, len(t) - 2)
    a, b, hk = (at - t[k])[:, None], (t[k + 1] - at)[:, None], h[k][:, None]
    return (a * g[k + 1] + b * g[k]) / hk - a * b / 6.0 * ((1.0 + a / hk) * second[k + 1] + (1.0 + b / hk) * second[k])
