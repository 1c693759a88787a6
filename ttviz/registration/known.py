"""Registration on the known correspondences of two ropes whose nodes are known: the oracle of the paper's Fig. 4(c).

A rope's node i is the same material point in every state (the simulator's rope, a library entry's stored nodes),
so with both ropes' nodes a cloud point's true image is known up to the rope's end-to-end symmetry: the other rope's
centre line at the point's arc-length fraction. `known_registration` fits the TPS on those images; it needs the test
rope's nodes, which only a simulator has, so it is a benchmark of what perfect correspondences would give, not a
policy for real scans.
"""

from __future__ import annotations

import numpy as np

from ttviz.geometry import arc_fractions, check_points, point_at_fraction, polyline_length
from ttviz.registration.rope import arc_prior, fit_to_targets
from ttviz.registration.rpm import Registration, RegistrationTrace, balance
from ttviz.registration.settings import EXECUTION, RegistrationSettings


def known_targets(x: np.ndarray, x_nodes: np.ndarray, y_nodes: np.ndarray) -> np.ndarray:
    """(N,3) true images on rope y of the (N,3) points x of rope x (nodes (V,3) and (W,3), in material order).

    Each point gets its arc-length fraction along x's nodes; its image is y's centre line at that fraction, raised
    by the point's height above its own centre-line point. The horizontal surface offset (≤ the rope radius) is
    dropped: its direction has no meaning once the rope bends.
    """
    pts = check_points("x", x)
    nx = check_points("x_nodes", x_nodes, min_points=2)
    ny = check_points("y_nodes", y_nodes, min_points=2)
    return _images(pts, arc_fractions(pts, nx), nx, ny)


def _images(pts: np.ndarray, frac: np.ndarray, nx: np.ndarray, ny: np.ndarray) -> np.ndarray:
    """`known_targets` of points (N,3) at their fractions (N,) along nodes nx."""
    targets = point_at_fraction(ny, frac)
    targets[:, 2] += pts[:, 2] - point_at_fraction(nx, frac)[:, 2]
    return targets


def nearer_order(x_nodes: np.ndarray, y_nodes: np.ndarray) -> np.ndarray:
    """y's (W,3) nodes in the end-to-end order that lies closer to x's (V,3): node by node when V == W, else by the
    ends. A rope has no preferred end: a demonstration whose rope is numbered from the other end is the same one."""
    nx = check_points("x_nodes", x_nodes, min_points=2)
    ny = check_points("y_nodes", y_nodes, min_points=2)
    if len(nx) == len(ny):
        flipped = np.linalg.norm(nx - ny[::-1], axis=1).mean() < np.linalg.norm(nx - ny, axis=1).mean()
    else:
        flipped = (
            np.linalg.norm(nx[[0, -1]] - ny[[-1, 0]], axis=1).sum()
            < np.linalg.norm(nx[[0, -1]] - ny[[0, -1]], axis=1).sum()
        )
    return ny[::-1] if flipped else ny


def known_registration(
    x: np.ndarray,
    x_nodes: np.ndarray,
    y: np.ndarray,
    y_nodes: np.ndarray,
    *,
    settings: RegistrationSettings = EXECUTION,
    prior_width: float = 0.01,
) -> Registration:
    """Register rope cloud x (N,3) to rope cloud y (M,3) on their known correspondences (nodes (V,3) and (W,3)).

    y's nodes are taken in the order that lies closer to x's (`nearer_order`). f: x -> `known_targets`, g: y -> the
    images of y on x, both fitted as `rope_registration` fits (unit weights, λ = settings.bend_final, ρ =
    settings.rot_coef, cost in the same unit-box terms); corr (N,M): the balanced arc-length prior of width
    prior_width (metres). The trace is empty: nothing is iterated.
    """
    x = check_points("x", x, min_points=2)
    y = check_points("y", y, min_points=2)
    nx = check_points("x_nodes", x_nodes, min_points=2)
    ny = check_points("y_nodes", y_nodes, min_points=2)
    ny = nearer_order(nx, ny)
    s_x, s_y = arc_fractions(x, nx), arc_fractions(y, ny)
    f, cost_f = fit_to_targets(x, _images(x, s_x, nx, ny), settings)
    g, cost_g = fit_to_targets(y, _images(y, s_y, ny, nx), settings)
    length = 0.5 * (polyline_length(nx) + polyline_length(ny))
    prior = arc_prior(s_x, s_y, length=length, width=prior_width)
    corr = balance(
        prior, outlier_prior=settings.outlier_prior, outlier_frac=settings.outlier_frac, iters=settings.sinkhorn_iters
    )
    corr.flags.writeable = False
    empty = np.zeros(0)
    return Registration(f, g, corr, cost_f + cost_g, RegistrationTrace(empty, empty, empty))
