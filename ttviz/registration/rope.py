"""Rope-aware registration: thin plate splines x -> y whose correspondences do not slide along the rope.

TPS-RPM (SPEC §3) matches points by proximity only; on a rope every point of the tube is close to many points of
the other cloud, so the correspondence slides along the rope and a grasp lands centimetres from the material point
it was meant for. Both clouds here are one curve of the same length, so each point has an arc-length fraction s in
[0, 1], and a material point keeps its fraction. `rope_registration` reads that fraction off each cloud and fits
the TPS on it: point n of x goes to y's centre line at fraction s_n (`curve_points`: a smoothing spline through y's
points in the order of their fractions), and the returned correspondence matches it to the points of y near s_n (a
Gaussian of `prior_width` metres in arc length).

The paper's (Gupta et al. 2014, SPEC §2–3): the TPS model and its fit (`fit_from_correspondence`: unit boxes,
λ = the execution λ_final, per-axis ρ), the bidirectional pair f: x -> y and g: y -> x, the cost (bending of f plus
that of g, or the fit objectives), the Sinkhorn balancing of the returned correspondence. Ours (*ttviz*), replacing
the annealed soft matching:

- `order_rope`: read a cloud as one curve. Beads by farthest-point sampling (radius 2 median neighbour spacings,
  one Lloyd step), then a beam search for the open path through the beads that is short and turns little, keeping
  one state per head bead (direction continuity carries the path straight through a self-crossing, where the
  nearest bead often belongs to the other strand; the per-head beam keeps a path round a loop alive against the
  locally cheaper shortcut), started from the ends of the beads' minimum-spanning-tree diameter and its leaves;
  gaps up to 5 bead spacings (occlusion, the voxel filter) are bridged at a price. A short 2-opt pass and dropping
  sparse beads the path detours to keep the arc length honest. Each point gets the fraction of its projection onto
  the path segments beside its own bead, past the end beads included. The sampling, beam search and 2-opt run
  as numba kernels (`_rope_kernels`) that tests pin bit for bit to the plain code here, which runs where numba
  cannot compile. `order_from_nodes`: the exact order of a cloud whose rope nodes are known (library entries).
- Cross-check: TPS-RPM (the paper's, same settings) slides along the rope but keeps its topology, so x's curve
  warped by it lies along y, and arc length along that warped curve (not its slid parameter: the rope is
  inextensible) reads y's fractions to within a few centimetres (`curve_reading`). That reading fixes the
  orientation (which end of y's order is x's first end); where y's own order disagrees with it by more than
  `TEMPLATE_TOL` (a stretch misread) the reading is taken instead, and where the two agree to within `prior_width`
  their mean (y's order read off the cloud is no better than the warp's reading there). When x's curve crosses
  itself `KNOTTED_CROSSINGS` times or more (a knot, where the beam search switches strands), y's own order counts
  only within `prior_width`. When one cloud lies flat and the other crosses itself (`crosses_itself`: points raised
  on top of other strands), the warp maps between different shapes of the rope and its reading of fractions is not
  trusted: y's own order is used throughout (the mean still where the two agree; the warp still sets the
  orientation). This costs one `tps_rpm_bij`.
- Fallback: a cloud that cannot be read as one curve (fewer than `MIN_POINTS` points, more than `MAX_MISSED` of
  its beads off the path, x and y path lengths more than `MAX_LENGTH_RATIO` apart) is registered by plain
  `tps_rpm_bij`, and the result says why in `fallback`; with `on_failure="raise"` it raises `RopeShapeError`.

Limits: an order misread inside a tight knot (after the tuck) misplaces that stretch; a missing rope end compresses
the fractions of the rest (a missing stretch inside the rope is bridged by the centre line's spline).

One module on purpose (≈ 500 lines): reading a cloud as a curve, the cross-check and the fit are one method whose
thresholds are tuned together; the docstring above is its only description.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import Literal

import numpy as np
import scipy.linalg
from scipy.sparse.csgraph import minimum_spanning_tree, shortest_path
from scipy.spatial import cKDTree

from ttviz.errors import InvalidInputError
from ttviz.geometry import arc_fractions, arc_positions, check_points, cumulative_arclength, polyline_length
from ttviz.knots import crossings
from ttviz.registration.fast import rope_kernels
from ttviz.registration.rpm import Registration, balance, tps_rpm_bij
from ttviz.registration.settings import EXECUTION, RegistrationSettings
from ttviz.registration.tps import ThinPlateSpline, UnitBox, fit_from_correspondence

# Fewest points a cloud needs to be read as a curve.
MIN_POINTS = 10
# Bead radius in median nearest-neighbour spacings; path links and bridged gaps in median bead spacings.
_BEAD_RADIUS = 2.0
_LINK = 2.0
_GAP = 5.0
# Beam search: states kept, children per state, price of a unit turn (1 − cos) relative to one bead spacing, of a
# bridged gap and of each bead left off the path.
_BEAM = 8
_STARTS = 4
_BRANCH = 3
_TURN = 3.0
_GAP_PRICE = 2.0
_MISS_PRICE = 10.0
# Longest stretch of beads `_untangle` may reverse; detour (in bead spacings) that takes a bead off the path.
_WINDOW = 4
_DETOUR = 0.6
# Fraction of beads the path may leave off and the largest x/y path-length ratio for the cloud to count as a rope.
MAX_MISSED = 0.1
MAX_LENGTH_RATIO = 1.35
# Arc length (metres) by which y's own order may disagree with TPS-RPM's reading before the reading wins; inside a
# knot (x's curve crosses itself at least KNOTTED_CROSSINGS times) only the prior's width, as the beam search
# switches strands there.
TEMPLATE_TOL = 0.08
KNOTTED_CROSSINGS = 2
# A point lies on a strand that crosses over another when its height above the cloud's low end exceeds this many
# times the median point's (a strand lying on another sits one rope diameter higher).
RAISED_HEIGHT = 2.5
# Smoothing (m³) of the curve through a cloud's points in the order read (`smoothing_spline`'s λ on arc length in
# metres): a loop of radius 4 cm sampled every 2.5 cm comes 0.4 mm inside, against 2 mm for the chords.
CURVE_SMOOTHING = 1e-6

OnFailure = Literal["tps_rpm", "raise"]


class RopeShapeError(InvalidInputError):
    """A cloud cannot be read as one curve (too few points, separate pieces, lengths that do not match)."""


@dataclass(frozen=True, eq=False)
class RopeOrder:
    """A cloud read as one curve. beads (K,3) ordered end to end; fraction (N,) in [0, 1] per point; length: the
    rope's length along the bead path, out to the points past its end beads; missed: beads the path left off
    (their points are projected onto the nearest segment); bead_fraction (K,): each bead's fraction; exact: from
    the rope's nodes (`order_from_nodes`), not read off the cloud."""

    beads: np.ndarray
    fraction: np.ndarray
    length: float
    missed: int
    bead_fraction: np.ndarray
    exact: bool = False


@dataclass(frozen=True, eq=False)
class RopeRegistration(Registration):
    """`Registration` plus how it was obtained. flipped: y's order runs against x's. fallback: None, or why plain
    TPS-RPM was used instead (then the orders may be None). agreement: share of y's points whose own order agreed
    with TPS-RPM's warp of x's order (the rest took the warp's). y_fraction (M,): the fractions of y fitted on."""

    flipped: bool = False
    fallback: str | None = None
    x_order: RopeOrder | None = None
    y_order: RopeOrder | None = None
    agreement: float = 1.0
    y_fraction: np.ndarray | None = None


def _beads(points: np.ndarray, radius: float, kernels: ModuleType | None) -> tuple[np.ndarray, np.ndarray]:
    """(K,3) bead centres covering the (N,3) points within radius, and each point's bead (N,)."""
    first = int(np.argmax(np.linalg.norm(points - points.mean(axis=0), axis=1)))
    if kernels is not None:
        seeds = kernels.farthest_seeds(np.ascontiguousarray(points), first, radius)
    else:
        seeds = [first]
        dist = np.linalg.norm(points - points[first], axis=1)
        while dist.max() > radius:
            k = int(np.argmax(dist))
            seeds.append(k)
            np.minimum(dist, np.linalg.norm(points - points[k], axis=1), out=dist)
    label = cKDTree(points[seeds]).query(points)[1]
    counts = np.bincount(label, minlength=len(seeds))
    sums = np.zeros((len(seeds), 3))
    np.add.at(sums, label, points)
    owned = counts > 0  # a seed duplicating another point may own nothing
    centres = sums[owned] / counts[owned, None]
    return centres, cKDTree(centres).query(points)[1]


def _links(beads: np.ndarray, dist: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The beam search's graph over (K,3) beads with distances (K,K): reach (K,K) bool, link price (K,K) and
    unit[i, j] (K,K,3), the direction i -> j."""
    reach = dist < _GAP * spacing
    np.fill_diagonal(reach, False)
    link_price = dist / spacing + np.where(dist > _LINK * spacing, _GAP_PRICE, 0.0)
    unit = (beads[None] - beads[:, None]) / np.maximum(dist, 1e-300)[..., None]
    return reach, link_price, unit


def _starts(dist: np.ndarray) -> list[int]:
    """Up to `_STARTS` beads to start the beam search from, of the beads' (K,K) distances: the ends of their
    minimum spanning tree's longest path, then its leaves."""
    tree = minimum_spanning_tree(dist).toarray()
    tree = tree + tree.T
    hops = shortest_path(tree, directed=False)
    a, b = np.unravel_index(np.argmax(hops), hops.shape)
    leaves = np.flatnonzero((tree > 0).sum(axis=1) == 1)
    return list(dict.fromkeys([int(a), int(b), *leaves.tolist()]))[:_STARTS]


def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a (..., 3) · b (3,) summed in plain order (BLAS kernels round differently), as the compiled kernels sum."""
    return a[..., 0] * b[0] + a[..., 1] * b[1] + a[..., 2] * b[2]


def _trace(beads: np.ndarray, dist: np.ndarray, spacing: float, kernels: ModuleType | None) -> Sequence[int]:
    """Bead indices of the cheapest open path found by beam search over (K,3) beads with distances dist (K,K) and
    median spacing; the compiled `trace` where there is one (this plain code is its reference)."""
    reach, link_price, unit = _links(beads, dist, spacing)
    if kernels is not None:
        return kernels.trace(beads, dist, reach, link_price, unit, _STARTS, _BEAM, _BRANCH, _TURN, _MISS_PRICE)
    k = len(beads)
    starts = _starts(dist)
    best: tuple[float, list[int]] = (np.inf, [starts[0]])
    for start in starts:
        visited = np.zeros(k, dtype=bool)
        visited[start] = True
        beam: list[tuple[float, list[int], np.ndarray]] = [(0.0, [start], visited)]
        while beam:
            children = []
            for price, path, seen in beam:
                head = path[-1]
                cand = np.flatnonzero(reach[head] & ~seen)
                if len(cand) == 0:
                    total = price + _MISS_PRICE * float(np.count_nonzero(~seen))
                    if total < best[0]:
                        best = (total, path)
                    continue
                step = link_price[head, cand]
                if len(path) > 1:
                    # Heading over the last two links: one jittery bead does not turn the path.
                    heading = beads[head] - beads[path[max(len(path) - 3, 0)]]
                    heading /= np.sqrt(_dot3(heading, heading))
                    step = step + _TURN * (1.0 - _dot3(unit[head, cand], heading))
                for j in np.argsort(step, kind="stable")[:_BRANCH]:
                    now = seen.copy()
                    now[cand[j]] = True
                    children.append((price + float(step[j]), [*path, int(cand[j])], now))
            children.sort(key=lambda c: c[0])
            # One state per head bead: near-duplicates of the locally cheapest path would crowd out a path that
            # is dearer now (round a loop) but not doomed to leave beads off later.
            unique: dict[int, tuple[float, list[int], np.ndarray]] = {}
            for child in children:
                unique.setdefault(child[1][-1], child)
            beam = list(unique.values())[:_BEAM]
    return best[1]


def _untangle(
    dist: np.ndarray, path: Sequence[int], spacing: float, sparse: np.ndarray, kernels: ModuleType | None
) -> Sequence[int]:
    """The path with short stretches reversed while that shortens it (2-opt within `_WINDOW` beads: the beam takes
    two beads side by side across the rope in either order), then without the sparse beads (K,) bool it detours to
    by more than `_DETOUR` spacings (stray points beside the rope): both would inflate the arc length. dist (K,K):
    bead distances; the compiled `untangle` where there is one."""
    if kernels is not None:
        return kernels.untangle(dist, np.asarray(path), sparse, spacing, _WINDOW, _DETOUR)
    p = list(path)
    improved = True
    while improved:
        improved = False
        for i in range(1, len(p) - 1):
            for j in range(i + 1, min(i + _WINDOW, len(p) - 1)):
                if dist[p[i - 1], p[j]] + dist[p[i], p[j + 1]] < dist[p[i - 1], p[i]] + dist[p[j], p[j + 1]] - 1e-12:
                    p[i : j + 1] = p[i : j + 1][::-1]
                    improved = True
    keep = [p[0]]
    for i in range(1, len(p) - 1):
        a, b, c = keep[-1], p[i], p[i + 1]
        if not sparse[b] or dist[a, b] + dist[b, c] - dist[a, c] <= _DETOUR * spacing:
            keep.append(b)
    keep.append(p[-1])
    return keep


def order_rope(points: np.ndarray, *, name: str = "points") -> RopeOrder:
    """Read an (N,3) cloud as one curve (see the module docstring); RopeShapeError when it is not one."""
    pts = check_points(name, points)
    if len(pts) < MIN_POINTS:
        raise RopeShapeError(f"{name}: {len(pts)} points; a rope needs at least {MIN_POINTS} to be ordered")
    point_spacing = float(np.median(cKDTree(pts).query(pts, k=2)[0][:, 1]))
    if not point_spacing > 0:
        raise RopeShapeError(f"{name}: most points coincide; cannot read the cloud as a curve")
    kernels = rope_kernels()
    beads, label = _beads(pts, _BEAD_RADIUS * point_spacing, kernels)
    if len(beads) < 3:
        raise RopeShapeError(f"{name}: the cloud spans only {len(beads)} beads; too short to order as a rope")
    dist = np.linalg.norm(beads[:, None] - beads[None], axis=2)
    spacing = float(np.median(np.partition(dist + np.diag(np.full(len(beads), np.inf)), 1, axis=1)[:, 0]))
    path = _trace(beads, dist, spacing, kernels)
    missed = len(beads) - len(path)
    if missed > MAX_MISSED * len(beads):
        raise RopeShapeError(
            f"{name}: not one curve: the rope path reaches {len(path)} of {len(beads)} beads "
            f"(separate pieces, or a gap wider than {_GAP:g} bead spacings)"
        )
    counts = np.bincount(label, minlength=len(beads))
    path = _untangle(dist, path, spacing, counts < 0.5 * np.median(counts), kernels)
    ordered = beads[path]
    seg = np.diff(ordered, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    # Each point is projected onto the two segments beside its own bead (not the nearest segment overall: at a
    # crossing that may belong to the other strand); points of beads off the path onto every segment.
    position = np.full(len(beads), -1)
    position[path] = np.arange(len(path))
    pos = position[label]
    on = pos >= 0
    cands = np.where(on[:, None], np.stack([pos - 1, pos], axis=1), -1)
    cands = np.clip(cands, 0, len(seg) - 1)
    rel = pts[:, None, :] - ordered[cands]
    # Past the end beads the projection runs on (beads sit inside the rope's ends, their points beyond them).
    lo = np.where(cands == 0, -np.inf, 0.0)
    hi = np.where(cands == len(seg) - 1, np.inf, 1.0)
    t = np.clip(np.einsum("nkd,nkd->nk", rel, seg[cands]) / np.maximum(seg_len[cands] ** 2, 1e-300), lo, hi)
    d2 = np.sum((rel - t[..., None] * seg[cands]) ** 2, axis=2)
    pick = np.argmin(d2, axis=1)
    rows = np.arange(len(pts))
    s = cum[cands[rows, pick]] + t[rows, pick] * seg_len[cands[rows, pick]]
    if not np.all(on):
        off = ~on
        rel = pts[off, None, :] - ordered[None, :-1]
        t_all = np.clip(np.einsum("nkd,kd->nk", rel, seg) / np.maximum(seg_len**2, 1e-300), 0.0, 1.0)
        d2_all = np.sum((rel - t_all[..., None] * seg[None]) ** 2, axis=2)
        k = np.argmin(d2_all, axis=1)
        s[off] = cum[k] + t_all[np.arange(len(k)), k] * seg_len[k]
    length = float(s.max() - s.min())
    fraction = (s - s.min()) / length
    bead_fraction = (cum - s.min()) / length
    for arr in (ordered, fraction, bead_fraction):
        arr.flags.writeable = False
    return RopeOrder(beads=ordered, fraction=fraction, length=length, missed=missed, bead_fraction=bead_fraction)


def order_from_nodes(points: np.ndarray, nodes: np.ndarray, *, name: str = "points") -> RopeOrder:
    """The order of an (N,3) cloud of a rope whose (V,3) nodes are known (a library entry): exact fractions."""
    pts = check_points(name, points)
    nd = check_points(f"{name} nodes", nodes, min_points=2)
    length = polyline_length(nd)
    if not length > 0:
        raise InvalidInputError(f"{name} nodes: the rope has zero length")
    fraction = arc_fractions(pts, nd)
    beads = nd.copy()
    bead_fraction = cumulative_arclength(nd) / length
    for arr in (beads, fraction, bead_fraction):
        arr.flags.writeable = False
    return RopeOrder(beads=beads, fraction=fraction, length=length, missed=0, bead_fraction=bead_fraction, exact=True)


def _given_order(order: RopeOrder | None, points: np.ndarray, name: str) -> RopeOrder:
    if order is None:
        return order_rope(points, name=name)
    if not isinstance(order, RopeOrder) or order.fraction.shape != (len(points),):
        raise InvalidInputError(f"{name}_order: expected the RopeOrder of {name}'s {len(points)} points")
    return order


def _check_width(width: object) -> float:
    if isinstance(width, bool) or not isinstance(width, int | float | np.floating | np.integer):
        raise InvalidInputError(f"prior_width: expected a number, got {width!r}")
    if not (np.isfinite(width) and width > 0):
        raise InvalidInputError(f"prior_width: expected a finite length > 0 (metres), got {width!r}")
    return float(width)


def arc_prior(s_x: np.ndarray, s_y: np.ndarray, *, length: float, width: float) -> np.ndarray:
    """(N,M) exp(−(length·(s_x − s_y))² / (2 width²)) for fractions s_x (N,), s_y (M,): the correspondence a
    `RopeRegistration` returns (balanced); a row whose fraction no point of y comes near (missing in y) has little
    mass."""
    diff = (s_x[:, None] - s_y[None, :]) * (length / width)
    # The floor keeps every row's mass > 0 (balancing divides by it) without weighing in.
    return np.exp(-0.5 * diff * diff) + 1e-12


def _box_cost(
    f: ThinPlateSpline,
    x: np.ndarray,
    targets: np.ndarray,
    box_x: UnitBox,
    box_t: UnitBox,
    *,
    settings: RegistrationSettings,
) -> float:
    """`settings.cost` of the world-coordinate fit f: x (N,3) -> targets (N,3) (unit weights), in the unit-box
    coordinates TPS-RPM uses."""
    ratio = box_x.scale / box_t.scale
    bending = f.bending_energy() * box_x.scale / ratio**2  # −r is homogeneous: tr(WᵀKW) scales with W² and 1/scale
    if settings.cost == "bending":
        return bending
    residual = float(np.sum((f.transform(x) - targets) ** 2)) * box_t.scale**2
    rot = float(np.sum(settings.rot_coefs()[:, None] * (f.lin / ratio - np.eye(3)) ** 2))
    return residual + settings.bend_final * bending + rot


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


def curve_points(fraction: np.ndarray, points: np.ndarray, at: np.ndarray, *, length: float) -> np.ndarray:
    """(K,3) points at fractions `at` (K,) of the smoothing spline through (M,3) points taken in the order of their
    fractions (M,) (`CURVE_SMOOTHING`, arc length = fraction · length metres; `at` clipped to the points' range).

    The rope's centre line read off its cloud: a voxel-filtered cloud has a point every 1–2.5 cm, and a weighted
    mean of neighbouring points lies on their chord, inside every bend.
    """
    order = np.argsort(fraction, kind="stable")
    arc, pts = fraction[order] * length, points[order]
    first = np.concatenate([[True], np.diff(arc) > 1e-9 * length])  # a spline needs distinct abscissae
    arc, pts = arc[first], pts[first]
    return smoothing_spline(arc, pts, np.clip(at * length, arc[0], arc[-1]), lam=CURVE_SMOOTHING)


def fit_to_targets(x: np.ndarray, targets: np.ndarray, settings: RegistrationSettings) -> tuple[ThinPlateSpline, float]:
    """The TPS x (N,3) -> targets (N,3) (unit weights), and its unit-box cost."""
    f = fit_from_correspondence(x, targets, np.eye(len(x)), bend_coef=settings.bend_final, rot_coef=settings.rot_coef)
    box_x, box_t = UnitBox.of(x, name="x"), UnitBox.of(targets, name="targets")
    return f, _box_cost(f, x, targets, box_x, box_t, settings=settings)


def curve_reading(points: np.ndarray, curve: np.ndarray) -> np.ndarray:
    """(M,) fraction of each of (M,3) points read along the (K,3) polyline: the arc length of its closest point on
    the curve (the end segments extended past the ends), rescaled so that the points' extremes read 0 and 1.

    A rope is inextensible, so a material point's fraction is its share of the arc length along the rope. Read
    off a curve that lies along the rope (x's order warped by TPS-RPM), the arc length is right even where the
    warp slid the curve's own parameter along the rope, and the rescaling puts the ends where the cloud ends.
    """
    arc = arc_positions(points, curve, extend_ends=True)
    span = arc.max() - arc.min()
    return (arc - arc.min()) / span if span > 0 else np.zeros(len(points))


def crosses_itself(points: np.ndarray) -> bool:
    """Whether a rope cloud (N,3) lying on a table (z up) crosses itself: some point is raised more than
    `RAISED_HEIGHT` times the median point's height above the cloud's low end (its 5th percentile)."""
    z = points[:, 2]
    low = np.percentile(z, 5)
    return bool(np.max(z) - low > RAISED_HEIGHT * (np.median(z) - low))


def rope_registration(
    x: np.ndarray,
    y: np.ndarray,
    *,
    settings: RegistrationSettings = EXECUTION,
    prior_width: float = 0.01,
    on_failure: OnFailure = "tps_rpm",
    x_order: RopeOrder | None = None,
    y_order: RopeOrder | None = None,
    workers: int = 1,
) -> RopeRegistration:
    """Register rope cloud x (N,3) to rope cloud y (M,3) without sliding correspondences (module docstring).

    prior_width: σ of the arc-length correspondence in world units (metres). on_failure: what to do when a cloud
    is not one curve: "tps_rpm" = plain `tps_rpm_bij` (the result's `fallback` names the reason), "raise" =
    RopeShapeError. x_order, y_order: `order_rope` / `order_from_nodes` of x / y when already known (a library
    cloud is ordered once, or exactly from its nodes). Returns f: x -> y, g: y -> x (λ = settings.bend_final,
    ρ = settings.rot_coef), corr (N,M) the balanced arc-length correspondence, cost per `settings.cost` in unit-box
    coordinates (comparable with `tps_rpm_bij`'s), and the cross-check's TPS-RPM trace. workers: threads of its
    `tps_rpm_bij` (the result does not depend on it).
    """
    if not isinstance(settings, RegistrationSettings):
        raise InvalidInputError(f"settings: expected a RegistrationSettings, got {type(settings).__name__}")
    if on_failure not in ("tps_rpm", "raise"):
        raise InvalidInputError(f'on_failure: expected "tps_rpm" or "raise", got {on_failure!r}')
    width = _check_width(prior_width)
    x = check_points("x", x, min_points=2)
    y = check_points("y", y, min_points=2)
    try:
        x_order = _given_order(x_order, x, "x")
        y_order = _given_order(y_order, y, "y")
        ratio = max(x_order.length, y_order.length) / min(x_order.length, y_order.length)
        if ratio > MAX_LENGTH_RATIO:
            raise RopeShapeError(
                f"x, y: rope paths of {x_order.length:.3f} and {y_order.length:.3f} differ by more than "
                f"{MAX_LENGTH_RATIO:g}x; not the same rope seen whole"
            )
    except RopeShapeError as exc:
        if on_failure == "raise":
            raise
        reg = tps_rpm_bij(x, y, settings=settings, workers=workers)
        return RopeRegistration(reg.f, reg.g, reg.corr, reg.cost, reg.trace, fallback=str(exc))
    # Cross-check: TPS-RPM slides along the rope but keeps its topology, so x's curve warped by it lies along y, and
    # arc length along it reads y's fractions to a few centimetres (`curve_reading`). It sets the orientation; where
    # y's own order disagrees by more than `TEMPLATE_TOL` (by the prior's width inside a knot) the warp's reading is
    # taken, and where the two agree to within the prior's width their mean (an exact y_order is kept as it is).
    # A flat cloud against one that crosses itself: y's own order throughout (the warp still sets the orientation).
    rpm = tps_rpm_bij(x, y, settings=settings, workers=workers)
    s_warp = curve_reading(y, rpm.f.transform(x_order.beads))
    s_own = y_order.fraction
    flipped = bool(np.mean(np.abs(1.0 - s_own - s_warp)) < np.mean(np.abs(s_own - s_warp)))
    if flipped:
        s_own = 1.0 - s_own
    length = 0.5 * (x_order.length + y_order.length)
    gap = np.abs(s_own - s_warp) * length
    knotted = len(crossings(x_order.beads)) >= KNOTTED_CROSSINGS
    if crosses_itself(x) != crosses_itself(y):
        agree = np.ones(len(y), dtype=bool)
    else:
        agree = gap < (width if knotted else TEMPLATE_TOL)
    s_y = np.where(agree, s_own, s_warp)
    if not y_order.exact:
        s_y = np.where(gap < width, 0.5 * (s_own + s_warp), s_y)
    # Each point's target: the other cloud's centre line at the point's fraction.
    f, cost_f = fit_to_targets(x, curve_points(s_y, y, x_order.fraction, length=length), settings)
    g, cost_g = fit_to_targets(y, curve_points(x_order.fraction, x, s_y, length=length), settings)
    prior = arc_prior(x_order.fraction, s_y, length=length, width=width)
    corr = balance(
        prior,
        outlier_prior=settings.outlier_prior,
        outlier_frac=settings.outlier_frac,
        iters=settings.sinkhorn_iters,
    )
    corr.flags.writeable = False
    s_y.flags.writeable = False
    return RopeRegistration(
        f,
        g,
        corr,
        cost_f + cost_g,
        rpm.trace,
        flipped=flipped,
        x_order=x_order,
        y_order=y_order,
        agreement=float(np.mean(agree)),
        y_fraction=s_y,
    )
