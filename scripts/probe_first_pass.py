"""Probe: candidate first passes of the selection short list, ranked against exhaustive scoring (docs/method.md §11).

    python scripts/probe_first_pass.py RUN_DIR HELD_OUT [--queries N]

Queries are the clouds of the held-out unit's library delta (HELD_OUT, e.g. "iterated/set09": every executed step
of its successful training attempts); the libraries are the shipped originals followed by every other unit's
entries, cut at 108, 300 and 1 000. Every query is scored exactly against every entry (`registration_costs`,
uniform cells, the bench's cost), and each first pass ranks the entries:

- coarse: the short list's pass today (TPS-RPM on 48-point farthest-point subsamples, `coarse_costs`);
- anchors: a pivot index. The originals are scored exactly (108 registrations per query, whatever the library's
  size), and the other entries ranked by how near (L2) their profile of square-rooted exact costs onto the
  originals (precomputed once per entry) lies to the query's; the short list keeps the originals and the 64
  nearest others, and its rank counts only those others;
- rope: each cloud read as one curve (`order_rope`), resampled to 24 points; the cost of the thin-plate spline
  fit with known correspondences between the two curves, both directions, the cheaper rope orientation
  (min_u |u - y|² + λ uᵀGu = tr(Yᵀ λG(I + λG)⁻¹ Y), one precomputed 24 × 24 matrix per cloud, λ = 0.01).

- coarse + rope: both passes, each entry ranked by the better of its two ranks.

Prints, per size and pass, the exhaustive argmin's rank in the pass's order (worst, 99th percentile, median) and,
with the pass's `keep` cheapest kept and scored exactly (64; 128 for the pair too), the fraction of queries whose
best kept cost is the exhaustive best and the largest relative excess over it, and each pass's time per query
(this process, one thread). It caches nothing between runs.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ttviz import assets
from ttviz.bench.selection import load_pool
from ttviz.geometry import resample_polyline
from ttviz.library import load_library
from ttviz.registration.batch import prepare_library, registration_costs, set_cache_bytes
from ttviz.registration.rope_order import order_rope
from ttviz.registration.settings import SELECTION
from ttviz.registration.shortlist import coarse_costs, prepare_coarse
from ttviz.registration.tps import TpsBasis

SIZES = (108, 300, 1000)
KEEP = 64
CURVE_POINTS = 24
LAMBDA = 0.01


def curve(cloud: np.ndarray) -> np.ndarray:
    """(CURVE_POINTS, 3) the cloud read as one curve, evenly resampled."""
    return resample_polyline(order_rope(cloud).beads, CURVE_POINTS)


def fit_operator(points: np.ndarray) -> np.ndarray:
    """(P, P) λG(I + λG)⁻¹: the smoothing fit's cost of target values Y is tr(Yᵀ M Y)."""
    g = TpsBasis(points).values_operators[0]
    return LAMBDA * g @ np.linalg.inv(np.eye(len(points)) + LAMBDA * g)


def rope_scores(query_curves: np.ndarray, entry_curves: np.ndarray, m_entry: np.ndarray) -> np.ndarray:
    """(Q, L) known-correspondence TPS cost between every query and entry curve, both directions, the cheaper
    orientation. m_entry (L, P, P): the entries' `fit_operator`s."""
    m_query = np.stack([fit_operator(c) for c in query_curves])
    best = np.full((len(query_curves), len(entry_curves)), np.inf)
    for flip in (False, True):
        y = query_curves[:, ::-1] if flip else query_curves
        x = entry_curves[:, ::-1] if flip else entry_curves
        forward = np.einsum("qid,eij,qjd->qe", y, m_entry, y)
        backward = np.einsum("eid,qij,ejd->qe", x, m_query, x)
        best = np.minimum(best, forward + backward)
    return best


def ranks(score: np.ndarray, exact: np.ndarray, *, always: int = 0, keep: int = KEEP) -> dict[str, float]:
    """The exhaustive argmin's rank under `score` and the short list's agreement, over the (Q, L) queries. always:
    the first entries are scored exactly anyway; the short list keeps them and the `keep` others `score` ranks
    cheapest, and the rank counts only those others (0 when the argmin is one of the first)."""
    order = always + np.argsort(score[:, always:], axis=1, kind="stable")
    best = exact.argmin(axis=1)
    found = order == best[:, None]
    rank = np.where(best < always, 0, np.argmax(found, axis=1) if found.size else 0)
    kept = np.concatenate([np.broadcast_to(np.arange(always), (len(score), always)), order[:, :keep]], axis=1)
    kept_best = np.take_along_axis(exact, kept, axis=1).min(axis=1)
    truth = exact.min(axis=1)
    return {
        "worst": int(rank.max()),
        "p99": float(np.percentile(rank, 99)),
        "median": float(np.median(rank)),
        "equal": float(np.mean(kept_best == truth)),
        "max_excess": float(np.max(kept_best / truth - 1.0)),
    }


def fused(*scores: np.ndarray) -> np.ndarray:
    """(Q, L) each entry's best rank under any of the (Q, L) scores: keeping the k best keeps the entries every
    pass ranks among its first ≈ k / len(scores)."""
    return np.min([np.argsort(np.argsort(s, axis=1, kind="stable"), axis=1) for s in scores], axis=0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("held_out")
    parser.add_argument("--queries", type=int, default=300)
    args = parser.parse_args()
    set_cache_bytes(clouds=512 * 2**20, libraries=256 * 2**20)
    originals = load_library(assets.default_library())
    pool = load_pool((args.run,), {e.id: i for i, e in enumerate(originals.entries)}, args.held_out)
    clouds = ([e.cloud for e in originals.entries] + pool.clouds)[: max(SIZES)]
    picks = np.unique(np.linspace(0, len(pool.queries) - 1, min(args.queries, len(pool.queries))).astype(int))
    queries = [pool.queries[i] for i in picks]
    n_orig = len(originals)
    print(f"{len(queries)} queries from {args.held_out}; {len(clouds)} entries ({len(pool.clouds)} real beyond)")

    exact_lib = prepare_library(clouds, settings=SELECTION)
    exact = np.stack([registration_costs(exact_lib, q, SELECTION) for q in queries])
    # Entry profiles: each entry's cost onto each original, the direction in which queries are scored.
    profiles = np.sqrt(np.stack([registration_costs(exact_lib, clouds[a], SELECTION) for a in range(n_orig)])).T

    coarse_lib = prepare_coarse(clouds)
    t0 = time.process_time()
    coarse = np.stack([coarse_costs(coarse_lib, q) for q in queries])
    coarse_ms = 1000 * (time.process_time() - t0) / len(queries)

    t0 = time.process_time()
    anchors = np.sqrt(exact[:, :n_orig])  # the query's profile: its exact costs to the originals
    anchor_score = np.sqrt(((anchors[:, None, :] - profiles[None]) ** 2).sum(axis=2))
    anchor_ms = 1000 * (time.process_time() - t0) / len(queries)

    entry_curves = np.stack([curve(c) for c in clouds])
    m_entry = np.stack([fit_operator(c) for c in entry_curves])  # once per entry, like the coarse subsamples
    t0 = time.process_time()
    rope = rope_scores(np.stack([curve(q) for q in queries]), entry_curves, m_entry)
    rope_ms = 1000 * (time.process_time() - t0) / len(queries)

    print(f"ms per query (CPU, one thread): coarse {coarse_ms:.1f}, anchors {anchor_ms:.1f} (+ {n_orig} exact), "
          f"rope {rope_ms:.1f} (curve of the query included), at {len(clouds)} entries")  # fmt: skip
    print("size  pass              keep   worst    p99  median  equal  max excess")
    for size in SIZES:
        passes = [("coarse", coarse, KEEP), ("anchors", anchor_score, KEEP), ("rope", rope, KEEP)]
        union = fused(coarse[:, :size], rope[:, :size])
        passes += [("coarse + rope", union, KEEP), ("coarse + rope", union, 2 * KEEP)]
        for name, score, keep in passes:
            r = ranks(score[:, :size], exact[:, :size], always=n_orig if name == "anchors" else 0, keep=keep)
            print(
                f"{size:>4}  {name:<16} {keep:>5} {r['worst']:>7} {r['p99']:>6.0f} {r['median']:>7.1f}"
                f"  {r['equal']:>5.3f}  {r['max_excess']:>10.3f}"
            )


if __name__ == "__main__":
    main()
