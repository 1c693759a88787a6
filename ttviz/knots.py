"""Knot detection on a rope's nodes (the success signal, SPEC §5).

The open rope is closed over the top: a vertical riser at each end up to a height above every node, joined by a
two-segment chord at that height (via an apex off to the side, so that the chord never lies along a straight rope
in projection). The closed polygon is projected along the vertical tilted by a small fixed angle (vertical risers
and any fixed input direction stay generic), its crossings are found with exact orientation predicates (a float
filter, then exact rationals for the uncertain cases; an exact zero counts as positive, a consistent symbolic
perturbation), and the knot determinant |Δ(−1)| is the order of the torsion of the Fox colouring module, computed
with exact integer row reduction. Unknot 1, trefoil (overhand) 3, figure-eight 5, granny and square knots 9.

`paper_pattern_is_knot` is the authors' over/under string rule, kept only for comparison.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Literal

import numpy as np

from ttviz.errors import InvalidInputError
from ttviz.geometry import check_points, cumulative_arclength

# Projection direction: the vertical tilted by _TILT rad towards azimuth _AZIMUTH (neither a multiple of π/4).
_TILT = 0.0137
_AZIMUTH = 0.6931
# Closure height above the top node and apex offset of the chord, as fractions of the rope length.
_CLOSURE_MARGIN = 0.1
_APEX_OFFSET = 0.5
# Shewchuk's a-priori error bound of a float orient2d, (3 + 16ε)ε with ε = 2⁻⁵³.
_ORIENT_ERRBOUND = (3.0 + 16.0 * 2.0**-53) * 2.0**-53


def _projection_frame() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Viewing direction d (up, tilted) and image axes e1, e2 with e1 × e2 = d (the view from above)."""
    ca, sa, cb, sb = math.cos(_TILT), math.sin(_TILT), math.cos(_AZIMUTH), math.sin(_AZIMUTH)
    d = np.array([sa * cb, sa * sb, ca])
    e1 = np.array([ca * cb, ca * sb, -sa])
    return d, e1, np.cross(d, e1)


_D, _E1, _E2 = _projection_frame()


@dataclass(frozen=True)
class Crossing:
    """One crossing of the rope with itself, seen from above.

    over_arc, under_arc: arc-length fractions in [0, 1] along the rope (from node 0) of the strand on top and the
    strand below. position (3,): x, y of the crossing on the table and the mean height of the two strands there.
    sign: +1 (right-handed: walking along the over strand, the under strand passes from right to left), or -1.
    """

    over_arc: float
    under_arc: float
    position: np.ndarray
    sign: int


@dataclass(frozen=True)
class _Diagram:
    """Crossings of the closed polygon. Per crossing k: segments seg_a[k] < seg_b[k], parameters t_a, t_b along them,
    a_over (segment a on top). Encounter order along the closed polygon: enc_cross (crossing index), enc_over."""

    vertices: np.ndarray  # (M, 3) closed polygon: rope nodes then riser top, apex, riser top
    proj: np.ndarray  # (M, 2)
    n_rope_segments: int
    arc_at_vertex: np.ndarray  # (n_rope_segments + 1,) rope arc-length fraction of each rope vertex
    seg_a: np.ndarray
    seg_b: np.ndarray
    t_a: np.ndarray
    t_b: np.ndarray
    a_over: np.ndarray
    enc_cross: np.ndarray
    enc_over: np.ndarray


def _exact_orient(P: np.ndarray, j: int, i: int, M: int) -> Fraction:
    """Exact cross(P[j+1] - P[j], P[i] - P[j]) of the float coordinates (indices mod M)."""
    ax, ay = (Fraction(float(v)) for v in P[j])
    bx, by = (Fraction(float(v)) for v in P[(j + 1) % M])
    cx, cy = (Fraction(float(v)) for v in P[i])
    return (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)


def _diagram(nodes: np.ndarray) -> _Diagram:
    pts = check_points("nodes", nodes, min_points=2)
    seg_len = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], seg_len > 0])  # zero-length segments carry no geometry
    s = cumulative_arclength(pts)
    length = s[-1]
    if length <= 0:
        raise InvalidInputError("nodes: the rope has zero length (all nodes coincide)")
    rope = pts[keep]
    arc = s[keep] / length
    K = len(rope)

    top = float(pts[:, 2].max()) + _CLOSURE_MARGIN * length
    start, end = rope[0, :2], rope[-1, :2]
    gap = end - start
    gap_len = float(np.hypot(*gap))
    side = np.array([-gap[1], gap[0]]) / gap_len if gap_len > 1e-9 * length else np.array([0.6, 0.8])
    apex = 0.5 * (start + end) + _APEX_OFFSET * length * side
    closure = np.array([[*end, top], [*apex, top], [*start, top]])
    V = np.concatenate([rope, closure])
    M = len(V)
    P = V @ np.stack([_E1, _E2], axis=1)
    depth = V @ _D

    # Candidate pairs: non-adjacent segments whose bounding boxes overlap (x for all pairs, then y).
    A, B = P, np.roll(P, -1, axis=0)
    lo, hi = np.minimum(A, B), np.maximum(A, B)
    I, J = np.nonzero(np.triu((lo[:, None, 0] <= hi[None, :, 0]) & (lo[None, :, 0] <= hi[:, None, 0]), 2))
    keep = (lo[I, 1] <= hi[J, 1]) & (lo[J, 1] <= hi[I, 1]) & ~((I == 0) & (J == M - 1))
    I, J = I[keep], J[keep]

    exact: dict[tuple[int, int], Fraction] = {}

    def exact_orient(line: int, vertex: int) -> Fraction:
        key = (line, vertex)
        if key not in exact:
            exact[key] = _exact_orient(P, line, vertex, M)
        return exact[key]

    def orient(line: np.ndarray, vertex: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Orientation of P[vertex] w.r.t. segment `line` (positive = left) and its error bound; values the
        float filter cannot certify are recomputed exactly, so every sign is exact (zero counts as positive)."""
        a, b, c = A[line], B[line], P[vertex]
        left = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1])
        right = (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        o, e = left - right, _ORIENT_ERRBOUND * (np.abs(left) + np.abs(right))
        for k in np.nonzero(np.abs(o) <= e)[0]:
            o[k] = float(exact_orient(int(line[k]), int(vertex[k])))
            e[k] = abs(o[k]) * 2.0**-53
        return o, e

    o_ai, e_ai = orient(J, I)
    o_bi, e_bi = orient(J, (I + 1) % M)
    o_aj, e_aj = orient(I, J)
    o_bj, e_bj = orient(I, (J + 1) % M)
    hit = ((o_ai >= 0) != (o_bi >= 0)) & ((o_aj >= 0) != (o_bj >= 0))
    seg_a, seg_b = I[hit].astype(np.int64), J[hit].astype(np.int64)
    # Where each segment crosses the other's line: orientation is affine along a segment, and its two end values
    # have opposite signs here, so the denominator has no cancellation.
    o_ai, o_bi, o_aj, o_bj = o_ai[hit], o_bi[hit], o_aj[hit], o_bj[hit]
    t_a, t_b = o_ai / (o_ai - o_bi), o_aj / (o_aj - o_bj)
    e_a = (e_ai[hit] + e_bi[hit]) / np.abs(o_ai - o_bi) + 4.0 * 2.0**-53
    e_b = (e_aj[hit] + e_bj[hit]) / np.abs(o_aj - o_bj) + 4.0 * 2.0**-53
    z_a = depth[seg_a] + t_a * (depth[(seg_a + 1) % M] - depth[seg_a])
    z_b = depth[seg_b] + t_b * (depth[(seg_b + 1) % M] - depth[seg_b])
    a_over = z_a > z_b

    n = len(seg_a)
    cid = np.arange(n)
    enc_seg = np.concatenate([seg_a, seg_b])
    enc_t = np.concatenate([t_a, t_b])
    enc_err = np.concatenate([e_a, e_b])
    enc_line = np.concatenate([seg_b, seg_a])
    enc_cross = np.concatenate([cid, cid])
    enc_over = np.concatenate([a_over, ~a_over])
    order = np.lexsort((enc_t, enc_seg))
    enc_seg, enc_t, enc_err, enc_line = enc_seg[order], enc_t[order], enc_err[order], enc_line[order]
    enc_cross, enc_over = enc_cross[order], enc_over[order]

    # Encounters on one segment closer than their error bounds: order that segment exactly.
    close = (enc_seg[1:] == enc_seg[:-1]) & (enc_t[1:] - enc_t[:-1] <= enc_err[1:] + enc_err[:-1])
    for seg in np.unique(enc_seg[1:][close]):
        rows = np.nonzero(enc_seg == seg)[0]

        def exact_t(k: int, seg: int = int(seg)) -> tuple[Fraction, int]:
            line = int(enc_line[k])
            o0, o1 = exact_orient(line, seg), exact_orient(line, (seg + 1) % M)
            return o0 / (o0 - o1), line

        resorted = rows[sorted(range(len(rows)), key=lambda r: exact_t(int(rows[r])))]
        enc_cross[rows], enc_over[rows] = enc_cross[resorted], enc_over[resorted]

    return _Diagram(
        vertices=V,
        proj=P,
        n_rope_segments=K - 1,
        arc_at_vertex=arc,
        seg_a=seg_a,
        seg_b=seg_b,
        t_a=t_a,
        t_b=t_b,
        a_over=a_over,
        enc_cross=enc_cross,
        enc_over=enc_over,
    )


def _lattice_index(rows: list[dict[int, int]], n_cols: int) -> int:
    """Index [Z^n_cols : row lattice] by exact integer row reduction (Euclid per column); 0 if not full rank."""
    rows = [r for r in rows if r]
    index = 1
    for c in range(n_cols):
        active = [r for r in rows if r.get(c)]
        if not active:
            return 0
        while len(active) > 1:
            pivot = min(active, key=lambda r: abs(r[c]))
            p = pivot[c]
            survivors = [pivot]
            for r in active:
                if r is pivot:
                    continue
                q = r[c] // p
                for k, v in pivot.items():
                    nv = r.get(k, 0) - q * v
                    if nv:
                        r[k] = nv
                    else:
                        r.pop(k, None)
                if r.get(c):
                    survivors.append(r)
            active = survivors
        pivot = active[0]
        index *= abs(pivot[c])
        rows = [r for r in rows if r is not pivot and r]
    return index


def _determinant(diagram: _Diagram) -> int:
    """|Δ(−1)|: order of the torsion of Z^arcs / (Fox colouring relations 2·over − in − out)."""
    n = len(diagram.seg_a)
    if n == 0:
        return 1
    under = ~diagram.enc_over
    unders_before = np.cumsum(under) - under  # unders strictly before each encounter
    # Arc k runs from the k-th under-encounter to the next one; encounters before the first belong to arc n - 1.
    arc_of = np.where(under, unders_before, (unders_before - 1) % n)
    in_arc, out_arc, over_arc = np.zeros(n, int), np.zeros(n, int), np.zeros(n, int)
    c = diagram.enc_cross
    in_arc[c[under]] = (arc_of[under] - 1) % n
    out_arc[c[under]] = arc_of[under]
    over_arc[c[~under]] = arc_of[~under]
    rows = []
    for k in range(n):
        row: dict[int, int] = {}
        for a, w in ((int(over_arc[k]), 2), (int(in_arc[k]), -1), (int(out_arc[k]), -1)):
            row[a] = row.get(a, 0) + w
        # Rows sum to zero, so dropping the last arc's column maps the relations into Z^(n-1) isomorphically.
        row.pop(n - 1, None)
        rows.append({a: w for a, w in row.items() if w})
    return _lattice_index(rows, n - 1)


def knot_determinant(nodes: np.ndarray) -> int:
    """|Δ(−1)| of the rope (N, 3) closed over the top: 1 unknot, 3 trefoil, 5 figure-eight, 9 granny/square."""
    return _determinant(_diagram(nodes))


def is_overhand(nodes: np.ndarray) -> bool:
    """True when the rope (N, 3) holds an overhand (trefoil) knot: knot determinant 3."""
    return knot_determinant(nodes) == 3


def _rope_crossings(diagram: _Diagram) -> np.ndarray:
    """Indices of the crossings between two rope segments (closure excluded)."""
    return np.nonzero(diagram.seg_b < diagram.n_rope_segments)[0]


def crossings(nodes: np.ndarray) -> tuple[Crossing, ...]:
    """The rope's (N, 3) crossings with itself, ordered by where the rope first reaches them."""
    dg = _diagram(nodes)
    out = []
    for k in _rope_crossings(dg):
        a, b, ta, tb = int(dg.seg_a[k]), int(dg.seg_b[k]), float(dg.t_a[k]), float(dg.t_b[k])
        (o, to), (u, tu) = ((a, ta), (b, tb)) if dg.a_over[k] else ((b, tb), (a, ta))
        V, P, arc = dg.vertices, dg.proj, dg.arc_at_vertex
        p_over = V[o] + to * (V[o + 1] - V[o])
        p_under = V[u] + tu * (V[u + 1] - V[u])
        d_over, d_under = P[o + 1] - P[o], P[u + 1] - P[u]
        out.append(
            Crossing(
                over_arc=float(arc[o] + to * (arc[o + 1] - arc[o])),
                under_arc=float(arc[u] + tu * (arc[u + 1] - arc[u])),
                position=0.5 * (p_over + p_under),
                sign=1 if d_over[0] * d_under[1] - d_over[1] * d_under[0] > 0 else -1,
            )
        )
    return tuple(sorted(out, key=lambda c: min(c.over_arc, c.under_arc)))


# The authors' patterns (rope reading order, 'o' over / 'u' under) and, per pattern, the offsets of the two
# readings of each crossing; the variations apply only when an end lies inside a loop (odd/even rule broken).
_PAPER_PATTERNS = {"uououo": ((0, 3), (1, 4), (2, 5)), "uoouuoou": ((0, 5), (1, 4), (2, 7), (3, 6))}
_PAPER_VARIATIONS = {"ououuouo": ((0, 4), (1, 5), (2, 6), (3, 7)), "ouoououu": ((0, 4), (1, 5), (2, 6), (3, 7))}


def paper_pattern_is_knot(nodes: np.ndarray) -> bool:
    """The authors' rule, for comparison only: the rope's (N, 3) over/under string matches a knot pattern.

    Reading the crossings along the open rope (no closure) gives a string of 'o'/'u'; a knot is declared when the
    string contains 'uououo' or 'uoouuoou' (or its reversal, or o/u swapped) and the matched readings pair up as
    the same crossings; when some crossing's two readings have positions of equal parity (an end inside a loop),
    the variations 'ououuouo' and 'ouoououu' are tried too. Unlike the original, every occurrence is checked (not
    only the first) and collinear overlaps are not counted as crossings. Blind to extra curls inside the pattern.
    """
    dg = _diagram(nodes)
    rope = _rope_crossings(dg)
    keep = np.isin(dg.enc_cross, rope)
    ids, over = dg.enc_cross[keep], dg.enc_over[keep]
    text = "".join("o" if o else "u" for o in over)
    readings: dict[int, list[int]] = {}
    for pos, cid in enumerate(ids):
        readings.setdefault(int(cid), []).append(pos)
    pairs = {tuple(p) for p in readings.values()}
    parity_ok = all((a - b) % 2 == 1 for a, b in pairs)

    def matches(table: dict[str, tuple[tuple[int, int], ...]]) -> bool:
        for pattern, offsets in table.items():
            flipped = pattern.translate(str.maketrans("ou", "uo"))
            for variant in {pattern, pattern[::-1], flipped, flipped[::-1]}:
                # Reversal reads the pattern backwards, so the pairing offsets mirror.
                offs = (
                    offsets
                    if variant in (pattern, flipped)
                    else tuple((len(pattern) - 1 - b, len(pattern) - 1 - a) for a, b in offsets)
                )
                start = text.find(variant)
                while start >= 0:
                    if all((start + a, start + b) in pairs for a, b in offs):
                        return True
                    start = text.find(variant, start + 1)
        return False

    return matches(_PAPER_PATTERNS) or (not parity_ok and matches(_PAPER_VARIATIONS))


RopeStage = Literal["straight", "loop", "tucked", "knot"]
ROPE_STAGES: tuple[RopeStage, ...] = ("straight", "loop", "tucked", "knot")


def rope_stage(nodes: np.ndarray) -> RopeStage:
    """Where the rope (N, 3) stands on the way to an overhand knot, read off its crossing diagram from above.

    "knot": an overhand knot (determinant 3); "straight": no crossing; "loop": exactly one crossing (the first
    step's result); "tucked": two or more crossings without the knot (an end passed over or under, not through).
    The shipped demonstrations start their steps straight, looped and knotted (the third step tightens).
    """
    dg = _diagram(nodes)
    if _determinant(dg) == 3:
        return "knot"
    n = len(_rope_crossings(dg))
    return "straight" if n == 0 else "loop" if n == 1 else "tucked"
