"""The expert's settings, the rope's geometry as the expert reads it, and the loop plan decided once from the
initial rope (which end works, the loop's frame and side, so that every sweep stays on the table).

`xy_crossings` is a second crossing finder beside `ttviz.knots.crossings`, on purpose: the expert needs crossings
of the exact table-plane (xy) projection of the open rope, where it lifts a strand; `knots.crossings` projects a
closed rope along a slightly tilted direction (for generic position), which moves every crossing a little and
would change every demonstration (the shipped library is reproduced bit for bit from its generating command).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from ttviz.geometry import cumulative_arclength, point_at_fraction, polyline_length

if TYPE_CHECKING:
    from ttviz.sim import RopeWorld

N_STEPS = 3
STEP_NAMES = ("loop", "tuck", "tighten")


@dataclass(frozen=True)
class ExpertSettings:
    """Distances in metres (of a rope of length L = the world's rope length), speeds in m/s."""

    pin_fraction: float = 0.2
    end_fraction: float = 0.98  # grasp point of an end: 2 % of the rope from its end
    free_speed: float = 0.5
    work_speed: float = 0.4
    approach_height: float = 0.06  # above the rope before descending to grasp
    drag_height: float = 0.02  # end height while straightening
    straight_fraction: float = 0.97  # straightened pin-to-end distance / rest length of that part
    sweep_height: float = 0.04
    crossing_offset: float = 0.15  # where, from the pin along the standing part, the end crosses over
    lay_offset: float = 0.06  # how far past the standing part the end is laid down
    loop_length: float = 0.32
    pull_increment: float = 0.02
    max_pull: float = 0.5
    tunnel_offset: float = 0.07  # arc length past the crossing of the lifted loop strand
    tunnel_height: float = 0.06
    thread_height: float = 0.012  # tail end height above the table while sliding under the lifted strand
    entry_distance: float = 0.07  # start of the slide, outside the loop
    beyond_distance: float = 0.15  # where past the loop's far side the tail is laid down
    over_height: float = 0.05  # tail end height when passing over the loop's far side
    tighten_fraction: float = 0.96  # grasp points of the ends when tightening (an end slides into the knot)
    tighten_lift: float = 0.03
    tighten_span: float = 0.9  # end-to-end distance / L at which pulling stops
    tighten_increment: float = 0.02
    max_tighten_stretch: float = 1.08  # stop pulling earlier if an edge stretches this much
    table_margin: float = 0.05


DEFAULT_SETTINGS = ExpertSettings()


class ExpertFailure(Exception):
    """The expert could not complete a step (internal control flow; reported in `ExpertRun.failure`)."""


# ---------------------------------------------------------------------------------------------------------------
# Geometry helpers


def up(h: float) -> np.ndarray:
    return np.array([0.0, 0.0, h])


def perp(v: np.ndarray) -> np.ndarray:
    return np.array([-v[1], v[0]])


def unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        raise ExpertFailure("degenerate direction")
    return v / n


def tool_down(tangent_xy: np.ndarray) -> np.ndarray:
    """(3, 3) top-grasp tool rotation: z down, fingers (x) across the rope's horizontal tangent."""
    x = np.append(unit(perp(np.asarray(tangent_xy, dtype=np.float64)[:2])), 0.0)
    z = np.array([0.0, 0.0, -1.0])
    return np.column_stack([x, np.cross(z, x), z])


def tangent_at(nodes: np.ndarray, fraction: float) -> np.ndarray:
    """(2,) unit horizontal tangent (direction of increasing arc length) at an arc-length fraction."""
    d = 0.02
    a = point_at_fraction(nodes, max(0.0, fraction - d))
    b = point_at_fraction(nodes, min(1.0, fraction + d))
    return unit((b - a)[:2])


@dataclass(frozen=True)
class XYCrossing:
    """A crossing of the rope's table-plane projection: arc fractions of both strands, the over strand, position."""

    lower: float  # arc fraction of the strand met first along the rope
    upper: float  # arc fraction of the strand met second
    over: Literal["lower", "upper"]
    position: np.ndarray  # (2,)


def xy_crossings(nodes: np.ndarray) -> list[XYCrossing]:
    """All proper crossings of non-adjacent segments of the (V, 3) rope's xy projection, ordered by `lower`."""
    p = nodes[:, :2]
    a, b = p[:-1], p[1:]
    i, j = np.triu_indices(len(a), k=2)
    d1, d2 = b[i] - a[i], b[j] - a[j]
    denom = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    ok = np.abs(denom) > 1e-15
    r = a[j] - a[i]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (r[:, 0] * d2[:, 1] - r[:, 1] * d2[:, 0]) / denom
        u = (r[:, 0] * d1[:, 1] - r[:, 1] * d1[:, 0]) / denom
    hit = ok & (t > 0) & (t < 1) & (u > 0) & (u < 1)
    s = cumulative_arclength(nodes)
    L = s[-1]
    out = []
    for k in np.flatnonzero(hit):
        ii, jj, tt, uu = i[k], j[k], t[k], u[k]
        z_i = nodes[ii, 2] + tt * (nodes[ii + 1, 2] - nodes[ii, 2])
        z_j = nodes[jj, 2] + uu * (nodes[jj + 1, 2] - nodes[jj, 2])
        fi = (s[ii] + tt * (s[ii + 1] - s[ii])) / L
        fj = (s[jj] + uu * (s[jj + 1] - s[jj])) / L
        out.append(XYCrossing(float(fi), float(fj), "lower" if z_i > z_j else "upper", a[ii] + tt * d1[k]))
    return sorted(out, key=lambda c: c.lower)


# ---------------------------------------------------------------------------------------------------------------
# The rope's frame and the expert's plan


@dataclass(frozen=True)
class LoopPlan:
    """Decided once from the initial rope: which end works (flip) and the loop's frame.

    flip: the working end is node 0 (the rope is read backwards). u: (2,) pin -> straightened end. side: +1 if the
    loop sweeps to the left of u (counter-clockwise seen from above), -1 to the right.
    """

    flip: bool
    u: np.ndarray
    side: int


class Rope:
    """The rope read in the expert's parameterisation (reversed when the plan flips it)."""

    def __init__(self, world: RopeWorld, flip: bool) -> None:
        self.world, self.flip = world, flip

    def nodes(self) -> np.ndarray:
        n = self.world.rope_nodes()
        return n[::-1].copy() if self.flip else n


def _footprint(origin: np.ndarray, u: np.ndarray, side: int, work_len: float, s: ExpertSettings) -> np.ndarray:
    """(K, 2) points the loop step sweeps: the straightened part, the sweep arc, the pulled tail."""
    v = side * perp(u)
    c = s.crossing_offset
    m, R = (work_len + c) / 2, (work_len - c) / 2
    phi = np.linspace(0, math.pi, 13)
    arc = origin + (m + R * np.cos(phi))[:, None] * u + (R * np.sin(phi))[:, None] * v
    line = origin + np.linspace(0, work_len, 9)[:, None] * u
    tail = origin + c * u - np.linspace(0.0, s.lay_offset + 0.25, 6)[:, None] * v
    return np.vstack([arc, line, tail])


def plan_loop(nodes: np.ndarray, half_table: tuple[float, float], s: ExpertSettings) -> LoopPlan:
    """Choose the working end, the straightening direction and the loop side so everything stays on the table.

    Prefers the direction of the rope at the pin (the standing part then continues straight, so straightening does
    not sweep the working part across it), turning away from it only as far as the table requires.
    """
    L = polyline_length(nodes)
    work_len = (1.0 - s.pin_fraction) * L * s.straight_fraction
    hx, hy = half_table
    best: tuple[float, LoopPlan] | None = None
    for flip in (False, True):
        n = nodes[::-1] if flip else nodes
        origin = point_at_fraction(n, s.pin_fraction)[:2]
        t0 = tangent_at(n, s.pin_fraction)
        standing = point_at_fraction(n, np.linspace(0, s.pin_fraction, 5))[:, :2]
        for deg in range(0, 181, 10):
            for sign in (1, -1) if deg else (1,):
                a = math.radians(sign * deg)
                u = np.array([math.cos(a) * t0[0] - math.sin(a) * t0[1], math.sin(a) * t0[0] + math.cos(a) * t0[1]])
                for side in (1, -1):
                    pts = np.vstack([_footprint(origin, u, side, work_len, s), standing])
                    margin = float(np.min(np.minimum(hx - np.abs(pts[:, 0]), hy - np.abs(pts[:, 1]))))
                    # feasible plans: least turning; infeasible ones only by margin (always worse)
                    cost = deg + 0.1 * flip + 0.01 * (side < 0) if margin >= s.table_margin else 1e6 - margin
                    if best is None or cost < best[0]:
                        best = (cost, LoopPlan(flip, u, side))
    assert best is not None
    return best[1]
