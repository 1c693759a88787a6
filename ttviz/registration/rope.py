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

- `order_rope` (`ttviz.registration.rope_order`): read a cloud as one curve; `order_from_nodes`: the exact order
  of a cloud whose rope nodes are known (library entries).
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

The curve reading is `ttviz.registration.rope_order`, the smoothing spline `ttviz.registration.spline`; the
cross-check and the fit live here, their thresholds tuned together with the reading's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from ttviz.errors import InvalidInputError
from ttviz.geometry import arc_positions, check_points
from ttviz.knots import crossings
from ttviz.registration.rope_order import RopeOrder, RopeShapeError, order_rope
from ttviz.registration.rpm import Registration, balance, tps_rpm_bij
from ttviz.registration.settings import EXECUTION, RegistrationSettings
from ttviz.registration.spline import smoothing_spline
from ttviz.registration.tps import ThinPlateSpline, UnitBox, fit_from_correspondence

# Largest x/y path-length ratio for two clouds to count as the same rope seen whole.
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
