"""Knot detection (SPEC §5): knot determinant of the rope closed over the top, crossings, the paper's rule."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from ttviz import knots
from ttviz.errors import InvalidInputError
from ttviz.geometry import resample_polyline, rot_z
from ttviz.knots import crossings, is_overhand, knot_determinant, paper_pattern_is_knot, rope_stage

RADIUS = 0.008  # rope radius (m): a strand lying on another is 2 radii higher


# ---------------------------------------------------------------- parametric knots, opened at a top point


def _opened(curve: str, *, mirror: bool = False, n: int = 400) -> np.ndarray:
    """A closed parametric knot cut open at its highest point (ends high), flattened to 1-3 cm heights."""
    t = np.linspace(0.0, 2 * np.pi, 4000, endpoint=False)
    if curve == "trefoil":
        p = np.stack([np.sin(t) + 2 * np.sin(2 * t), np.cos(t) - 2 * np.cos(2 * t), -np.sin(3 * t)], axis=1)
    else:  # figure-eight
        p = np.stack([(2 + np.cos(2 * t)) * np.cos(3 * t), (2 + np.cos(2 * t)) * np.sin(3 * t), np.sin(4 * t)], 1)
    top = int(np.argmax(p[:, 2]))
    p = np.roll(p, -top, axis=0)[40:-40]  # remove a short piece around the top point
    p[:, :2] *= 0.04
    p[:, 2] = 0.02 + 0.01 * p[:, 2]
    if mirror:
        p[:, 0] *= -1
    return resample_polyline(p, n)


# ---------------------------------------------------------------- ropes laid on a table along a planar path


def _self_crossings(path: np.ndarray) -> list[tuple[int, float, int, float]]:
    """Brute-force crossings of a dense (n, 2) path: (segment i, t along it, segment j > i + 1, u along it)."""
    a, r = path[:-1], np.diff(path, axis=0)
    qp = a[None, :, :] - a[:, None, :]  # [i, j] = a_j - a_i
    den = r[:, None, 0] * r[None, :, 1] - r[:, None, 1] * r[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qp[..., 0] * r[None, :, 1] - qp[..., 1] * r[None, :, 0]) / den
        u = (qp[..., 0] * r[:, None, 1] - qp[..., 1] * r[:, None, 0]) / den
    hit = np.triu((t >= 0) & (t < 1) & (u >= 0) & (u < 1), 2)
    return [(int(i), float(t[i, j]), int(j), float(u[i, j])) for i, j in zip(*np.nonzero(hit), strict=True)]


def _lay(path: np.ndarray, rule, *, scale: float = 0.03) -> np.ndarray:
    """3-D rope along a dense (n, 2) path: z = radius on the table plus a bump of two radii on each over strand.

    rule(at) -> later_over: at lists each crossing's two passages (arc lengths, first < second) in order of the
    first passage; later_over[k] says the second passage of crossing k is on top.
    """
    path = path * scale
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    at = [(s[i] + t * (s[i + 1] - s[i]), s[j] + u * (s[j + 1] - s[j])) for i, t, j, u in _self_crossings(path)]
    later_over = rule(at)
    passages = sorted(p for pair in at for p in pair)
    sigma = 0.3 * min(np.diff(passages)) if len(passages) > 1 else 0.02
    overs = [b if later else a for (a, b), later in zip(at, later_over, strict=True)]
    z = RADIUS + sum((2 * RADIUS * np.exp(-0.5 * ((s - o) / sigma) ** 2) for o in overs), np.zeros_like(s))
    for (a, b), later in zip(at, later_over, strict=True):
        za, zb = np.interp([a, b], s, z)
        assert (zb - za if later else za - zb) > RADIUS, "bumps overlap: the laid rope is not the intended diagram"
    return np.column_stack([path, z])


def _alternating(*, first_over: bool = True, flip_after: float = np.inf, on_top_after: float = np.inf):
    """Rule for _lay: passages read o, u, o, u, ... along the rope (swapped after arc length flip_after);
    a crossing whose second passage lies after on_top_after has that passage on top and is not counted."""

    def rule(at: list[tuple[float, float]]) -> list[bool]:
        inner = [k for k, (_, b) in enumerate(at) if b <= on_top_after]
        passages = sorted((p, k, which) for k in inner for which, p in enumerate(at[k]))
        later_over = [True] * len(at)
        for rank, (p, k, which) in enumerate(passages):
            if which == 1:
                later_over[k] = ((rank % 2 == 0) == first_over) != (p > flip_after)
        return later_over

    return rule


def _dense(points: list[np.ndarray]) -> np.ndarray:
    return resample_polyline(np.concatenate(points), 1500)


def _line(a, b, n: int = 50) -> np.ndarray:
    return np.linspace(a, b, n)


def _trefoil_body(center: tuple[float, float]) -> np.ndarray:
    """The trefoil shadow cut at its bottom outer point: starts right of the cut, ends left of it."""
    t = np.linspace(np.pi + 0.15, 3 * np.pi - 0.15, 600)
    return np.stack([np.sin(t) + 2 * np.sin(2 * t), np.cos(t) - 2 * np.cos(2 * t)], axis=1) + center


def _long_trefoils(centers: list[float]) -> list[np.ndarray]:
    """Pieces of a path from the right to the left through trefoil shadows centred at x = centers."""
    parts = [_line((centers[0] + 6, -4.5), (centers[0] + 0.45, -4.5))]
    for c in centers:
        body = _trefoil_body((c, 0.0))
        parts += [_line(parts[-1][-1], (body[0, 0], -4.5))[1:], _line((body[0, 0], -4.5), body[0])[1:-1], body]
        parts.append(_line(body[-1], (body[-1, 0], -4.5))[1:])
    parts.append(_line(parts[-1][-1], (centers[-1] - 6, -4.5))[1:])
    return parts


def _arc_length(path: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


@functools.cache
def _shapes() -> dict[str, tuple[np.ndarray, int, int]]:
    """name -> (rope (n, 3), knot determinant, fewest nodes that still resolve it)."""
    out: dict[str, tuple[np.ndarray, int, int]] = {}
    out["trefoil"] = (_opened("trefoil"), 3, 20)
    out["trefoil_mirror"] = (_opened("trefoil", mirror=True), 3, 20)
    out["figure_eight"] = (_opened("figure-eight"), 5, 30)
    out["figure_eight_mirror"] = (_opened("figure-eight", mirror=True), 5, 30)

    out["laid_trefoil"] = (_lay(_dense(_long_trefoils([0.0])), _alternating()), 3, 40)
    two = _dense(_long_trefoils([0.0, -8.0]))
    out["granny"] = (_lay(two, _alternating()), 9, 80)
    middle = 0.5 * _arc_length(two) * 0.03
    out["square"] = (_lay(two, _alternating(flip_after=middle)), 9, 80)

    t = np.linspace(-np.pi, 2 * np.pi * 6 + np.pi, 1500)  # prolate cycloid: one curl per period
    curls = np.stack([t - 2.5 * np.sin(t), -2.5 * np.cos(t)], axis=1) * 0.3
    coins = np.random.default_rng(7).random(len(_self_crossings(curls))) < 0.5
    out["curls"] = (_lay(curls, lambda at: list(coins)), 1, 80)

    t = np.linspace(0.0, 0.9 * 2 * np.pi, 1500)  # open Lissajous curve with 17 crossings
    lissajous = np.stack([5 * np.sin(3 * t + 0.4), 4 * np.sin(5 * t)], axis=1)
    out["laid_over"] = (_lay(lissajous, lambda at: [True] * len(at)), 1, 40)
    out["laid_under"] = (_lay(lissajous, lambda at: [False] * len(at)), 1, 40)

    t = np.linspace(-1.2 * np.pi, 1.2 * np.pi, 1000)
    loop = np.stack([t - 2.5 * np.sin(t), -2.5 * np.cos(t)], axis=1)
    out["loose_loop"] = (_lay(loop, lambda at: [True] * len(at)), 1, 20)
    out["straight"] = (np.column_stack([np.linspace(-0.5, 0.5, 200), np.zeros(200), np.full(200, RADIUS)]), 1, 20)
    return {name: (resample_polyline(rope, 500), det, n_min) for name, (rope, det, n_min) in out.items()}


def _perturbed(rope: np.ndarray, rng: np.random.Generator, n_min: int) -> np.ndarray:
    """Rotated about the vertical, moved, resampled to a random node count, with 0.5 mm noise."""
    n = int(rng.integers(n_min, 501))
    nodes = resample_polyline(rope, n) @ rot_z(rng.uniform(0, 2 * np.pi)).T
    nodes[:, :2] += rng.uniform(-0.3, 0.3, 2)
    return nodes + rng.normal(0.0, 0.0005, nodes.shape)


# ---------------------------------------------------------------- tests


@pytest.mark.parametrize(
    "name",
    [
        "trefoil",
        "trefoil_mirror",
        "figure_eight",
        "figure_eight_mirror",
        "laid_trefoil",
        "granny",
        "square",
        "curls",
        "laid_over",
        "laid_under",
        "loose_loop",
        "straight",
    ],
)
def test_determinant_under_rotations_resampling_and_noise(name: str) -> None:
    rope, det, n_min = _shapes()[name]
    assert knot_determinant(rope) == det
    assert knot_determinant(rope[::-1]) == det
    rng = np.random.default_rng(sum(map(ord, name)))
    for _ in range(25):
        nodes = _perturbed(rope, rng, n_min)
        assert knot_determinant(nodes) == det
        assert is_overhand(nodes) == (det == 3)


def test_shapes_have_the_designed_crossings() -> None:
    shapes = _shapes()
    designed = {"laid_trefoil": 3, "granny": 6, "square": 6, "curls": 7, "laid_over": 17, "loose_loop": 1}
    for name, n in designed.items():
        assert len(crossings(shapes[name][0])) == n, name
    assert crossings(shapes["straight"][0]) == ()
    assert all(c.over_arc > c.under_arc for c in crossings(shapes["laid_over"][0]))
    assert all(c.over_arc < c.under_arc for c in crossings(shapes["laid_under"][0]))


def test_rope_stage_on_the_designed_shapes_and_the_shipped_demonstrations() -> None:
    shapes = _shapes()
    want = {"straight": "straight", "loose_loop": "loop", "laid_trefoil": "knot", "trefoil": "knot"}
    want |= {"granny": "tucked", "curls": "tucked", "laid_over": "tucked", "figure_eight": "tucked"}
    for name, stage in want.items():
        assert rope_stage(shapes[name][0]) == stage, name
    from ttviz import assets
    from ttviz.library import load_library

    stages = {(e.step, rope_stage(e.nodes)) for e in load_library(assets.default_library()).entries}
    assert stages == {(0, "straight"), (1, "loop"), (2, "knot")}


@pytest.mark.parametrize("q", [3, 5, 7])
def test_torus_knots_t2q(q: int) -> None:
    """T(2, q) torus knots, opened at a top point: determinant q (not just a crossing count)."""
    phi = np.linspace(0.0, 2 * np.pi, 3000, endpoint=False)
    r = 2 + np.cos(q * phi)
    p = np.stack([r * np.cos(2 * phi), r * np.sin(2 * phi), -np.sin(q * phi)], axis=1)
    p = np.roll(p, -int(np.argmax(p[:, 2])), axis=0)[20:-20] * [0.04, 0.04, 0.01]
    for n in (60, 300):
        assert knot_determinant(resample_polyline(p, n)) == q


def test_handedness_from_crossing_signs() -> None:
    shapes = _shapes()
    for name, n in (("trefoil", 3), ("laid_trefoil", 3)):
        signs = [c.sign for c in crossings(shapes[name][0])]
        assert len(signs) == n and abs(sum(signs)) == n
    right = sum(c.sign for c in crossings(shapes["trefoil"][0]))
    left = sum(c.sign for c in crossings(shapes["trefoil_mirror"][0]))
    assert right == -left
    assert [c.sign for c in crossings(shapes["figure_eight"][0])].count(1) == 2  # amphichiral: writhe 0
    assert abs(sum(c.sign for c in crossings(shapes["granny"][0]))) == 6
    assert sum(c.sign for c in crossings(shapes["square"][0])) == 0


def test_sign_convention_right_handed_is_positive() -> None:
    """Over strand south-west to north-east, under strand south-east to north-west: a right-handed crossing."""
    low, high = RADIUS, 3 * RADIUS
    rope = np.array([[-0.1, -0.1, high], [0.1, 0.1, high], [0.2, 0.0, high], [0.1, -0.1, low], [-0.1, 0.1, low]])
    (c,) = crossings(rope)
    assert c.sign == 1 and c.over_arc < c.under_arc
    np.testing.assert_allclose(c.position, [0.0, 0.0, 2 * RADIUS], atol=1e-3)
    mirrored = rope * [-1.0, 1.0, 1.0]
    assert [c.sign for c in crossings(mirrored)] == [-1]


def test_crossing_fields_match_the_laid_rope() -> None:
    rope = _shapes()["laid_trefoil"][0]
    found = crossings(rope)
    assert len(found) == 3
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(rope, axis=0), axis=1))]) / _arc_length(rope)
    for c in found:
        assert 0.0 <= c.over_arc <= 1.0 and 0.0 <= c.under_arc <= 1.0
        on_over = np.array([np.interp(c.over_arc, s, rope[:, d]) for d in range(3)])
        on_under = np.array([np.interp(c.under_arc, s, rope[:, d]) for d in range(3)])
        assert np.linalg.norm(on_over[:2] - on_under[:2]) < 1e-3  # same table point, up to the tilt
        assert on_over[2] > on_under[2] + RADIUS
        np.testing.assert_allclose(c.position[:2], 0.5 * (on_over[:2] + on_under[:2]), atol=1e-3)
        assert c.position.shape == (3,)
    firsts = [min(c.over_arc, c.under_arc) for c in found]
    assert firsts == sorted(firsts)


def test_straight_ropes_in_every_direction_including_under_the_tilt() -> None:
    rng = np.random.default_rng(3)
    x = np.linspace(-0.5, 0.5, 51)
    for theta in [0.0, np.pi / 2, np.pi / 4, knots._AZIMUTH, knots._AZIMUTH + np.pi, *rng.uniform(0, 7, 10)]:
        rope = np.stack([x, np.zeros_like(x), np.full_like(x, RADIUS)], axis=1) @ rot_z(theta).T
        assert knot_determinant(rope) == 1
        assert crossings(rope) == ()


def test_rope_doubled_back_on_itself() -> None:
    """Collinear overlap: a rope folded back lies exactly on top of itself along the tilt azimuth."""
    x = np.linspace(0.0, 0.5, 30)
    for theta in [0.0, knots._AZIMUTH, 1.0]:
        out = np.stack([x, np.zeros_like(x), np.full_like(x, RADIUS)], axis=1)
        back = np.stack([x[::-1], np.zeros_like(x), np.full_like(x, 3 * RADIUS)], axis=1)[1:]
        rope = np.concatenate([out, back]) @ rot_z(theta).T
        assert knot_determinant(rope) == 1


def test_vertical_ends_duplicates_and_gripper_held_end() -> None:
    rope = _shapes()["trefoil"][0]
    lifted = np.concatenate([rope, rope[-1] + np.outer(np.linspace(0.01, 0.2, 10), [0.0, 0.0, 1.0])])
    assert knot_determinant(lifted) == 3
    doubled = np.repeat(rope, 2, axis=0)  # zero-length segments everywhere
    assert knot_determinant(doubled) == 3
    assert knot_determinant(rope[[0, -1]]) == 1  # two nodes
    flat = rope.copy()
    flat[:, 2] = np.round(flat[:, 2], 3)  # coarse heights: many exactly equal z
    assert knot_determinant(flat) == 3


def _tangent_pair(gap: float) -> np.ndarray:
    """A rope whose second half lies on its first half (2 radii higher), the two nearly tangent in projection."""
    x = np.linspace(-0.3, 0.3, 121)
    low = np.stack([x, 0.05 * x**2 + gap, np.full_like(x, RADIUS)], axis=1)
    high = np.stack([x[::-1], -0.05 * x[::-1] ** 2, np.full_like(x, 3 * RADIUS)], axis=1)
    return np.concatenate([low, [[0.35, 0.0, 2 * RADIUS]], high])


def test_nearly_tangent_strands_do_not_change_the_verdict() -> None:
    """Bisect the offset where the strands go from 0 to 2 crossings in projection; on both sides of it, down
    to the last bit, the verdict stays unknot (and a trefoil before it stays a trefoil)."""
    lo, hi = -0.002, 0.002  # 2 crossings at lo, none at hi
    assert len(crossings(_tangent_pair(lo))) == 2 and crossings(_tangent_pair(hi)) == ()
    while hi - lo > 4 * abs(np.spacing(hi)):
        mid = 0.5 * (lo + hi)
        if len(crossings(_tangent_pair(mid))) == 2:
            lo = mid
        else:
            hi = mid
    trefoil = _shapes()["trefoil"][0]
    for gap in [lo, hi, np.nextafter(lo, -1), np.nextafter(hi, 1), 0.5 * (lo + hi)]:
        rope = _tangent_pair(gap)
        assert len(crossings(rope)) in (0, 2)
        assert knot_determinant(rope) == 1
        # After a knot, reached by a bridge above everything: still exactly the knot.
        bridge = trefoil[-1] + [0.0, 0.3, 0.05]
        assert knot_determinant(np.concatenate([trefoil, [bridge], bridge + rope - rope[0] - [0, 0, 0.05]])) == 3


def test_deterministic() -> None:
    rope = _perturbed(_shapes()["granny"][0], np.random.default_rng(0), 200)
    assert knot_determinant(rope) == knot_determinant(rope.copy()) == 9
    a, b = crossings(rope), crossings(rope.copy())
    assert [(c.over_arc, c.under_arc, c.sign, *c.position) for c in a] == [
        (c.over_arc, c.under_arc, c.sign, *c.position) for c in b
    ]


def test_paper_rule_agrees_on_plain_trefoils_and_curls() -> None:
    shapes = _shapes()
    for name in ("trefoil", "trefoil_mirror", "laid_trefoil"):
        assert paper_pattern_is_knot(shapes[name][0])
    # Curls read 'ouou...' but each curl's two readings are adjacent: the pairing check rejects them.
    assert not paper_pattern_is_knot(shapes["curls"][0])
    assert not paper_pattern_is_knot(shapes["straight"][0])


def test_paper_rule_misses_a_trefoil_with_its_tail_laid_across() -> None:
    """The tail leaves the knot and lies back across it: still an overhand knot, but the pattern is broken."""
    parts = _long_trefoils([0.0])
    end = parts[-1][-1]
    tail = [_line(end, (end[0], 0.7))[1:], _line((end[0], 0.7), (5.0, 0.7))[1:]]
    rope = _lay(_dense(parts + tail), _alternating(on_top_after=0.03 * _arc_length(np.concatenate(parts))))
    assert len(crossings(rope)) > 3
    assert knot_determinant(rope) == 3 and is_overhand(rope)
    assert not paper_pattern_is_knot(rope)
    assert paper_pattern_is_knot(_shapes()["laid_trefoil"][0])  # the same knot without the tail across


@pytest.mark.parametrize(
    ("nodes", "match"),
    [
        (np.zeros((5, 2)), "shape"),
        (np.zeros((5, 3, 1)), "shape"),
        (np.zeros((1, 3)), "at least 2"),
        (np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [1.0, 0.0, 0.0]]), "NaN"),
        (np.array([[0.0, 0.0, 0.0], [np.inf, 0.0, 0.0]]), "NaN or inf"),
        (np.zeros((4, 3)), "zero length"),
    ],
)
def test_bad_input(nodes: np.ndarray, match: str) -> None:
    for fn in (knot_determinant, is_overhand, crossings, paper_pattern_is_knot):
        with pytest.raises(InvalidInputError, match=match):
            fn(nodes)
