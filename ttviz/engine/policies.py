"""Selection on a cost table: which library entry a step transfers from (numpy only, no I/O).

The table is one registration cost per library entry (lower = better) plus each entry's root index and
whether it is an original. Greedy rules break ties by the lowest entry index so a choice is a pure function of
the table; `softmax` draws from the explicit generator it is given.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ttviz.engine.presets import Policy
from ttviz.errors import InvalidInputError


@dataclass(frozen=True)
class EntryStats:
    """Training statistics per library entry (aligned with the entries): chosen (L,) steps that used the entry,
    succeeded (L,) of those that belonged to a successful attempt."""

    chosen: np.ndarray
    succeeded: np.ndarray


@dataclass(frozen=True)
class Choice:
    """index: the entry whose trajectory is transferred; witness: the entry whose cost won (differs from index
    only under eq2, where index is the witness's root); probability: chance of this pick under softmax (1.0 when
    greedy/ucb); n_candidates: how many candidate groups competed."""

    index: int
    witness: int
    probability: float
    n_candidates: int


def _candidate_groups(costs: np.ndarray, roots: np.ndarray, mask: np.ndarray, policy: Policy) -> tuple[np.ndarray, ...]:
    """(representative, witness, cost) per group: one group per candidate entry (nn) or per root (eq2)."""
    idx = np.flatnonzero(mask)
    if policy.selection == "nn":
        return idx, idx, costs[idx]
    group_roots = np.unique(roots[idx])
    reps, witnesses, group_costs = [], [], []
    for r in group_roots:
        members = idx[roots[idx] == r]
        w = members[np.argmin(costs[members])]
        reps.append(r)
        witnesses.append(w)
        group_costs.append(costs[w])
    return np.asarray(reps), np.asarray(witnesses), np.asarray(group_costs)


def candidate_mask(is_original: np.ndarray, policy: Policy, allowed: np.ndarray | None) -> np.ndarray:
    """(L,) bool: the entries `choose` considers (the originals under originals_only, then those `allowed` where
    that leaves any)."""
    is_original = np.asarray(is_original, dtype=bool)
    n = len(is_original)
    mask = is_original if policy.originals_only else np.ones(n, dtype=bool)
    if allowed is not None:
        allowed = np.asarray(allowed, dtype=bool)
        if allowed.shape != (n,):
            raise InvalidInputError(f"allowed: expected a ({n},) bool array, got shape {allowed.shape}")
        if np.any(mask & allowed):
            mask = mask & allowed
    return mask


def shortlist(cheap: np.ndarray, *, roots: np.ndarray, mask: np.ndarray, policy: Policy) -> np.ndarray:
    """(K,) sorted indices of the candidates (mask (L,) bool) the exact scoring keeps, from the cheap first pass's
    costs cheap (L,): the policy.shortlist cheapest (ties: lowest index), extended in that order until they span
    the candidate groups `choose` ranks (entries under nn, roots under eq2) that it needs, 1 when greedy, top_k when
    exploring. All candidates when policy.shortlist is None or not below their count.
    """
    idx = np.flatnonzero(mask)
    if policy.shortlist is None or len(idx) <= policy.shortlist:
        return idx
    ordered = idx[np.argsort(np.where(np.isnan(cheap[idx]), np.inf, cheap[idx]), kind="stable")]
    groups = ordered if policy.selection == "nn" else np.asarray(roots)[ordered]
    need = 1 if policy.explore == "greedy" else policy.top_k
    _, first = np.unique(groups, return_index=True)  # where each group first appears in the cheap order
    count = max(policy.shortlist, int(np.sort(first)[min(need, len(first)) - 1]) + 1)
    return np.sort(ordered[:count])


def choose(
    costs: np.ndarray,
    *,
    roots: np.ndarray,
    is_original: np.ndarray,
    policy: Policy,
    rng: np.random.Generator,
    stats: EntryStats | None = None,
    allowed: np.ndarray | None = None,
) -> Choice:
    """Pick the entry to transfer from.

    costs (L,): registration cost per entry (NaN counts as +inf). roots (L,) int: index of each entry's root.
    is_original (L,) bool. stats: needed for explore="ucb" (None means no experience yet). allowed (L,) bool:
    restricts the candidates further (the stage-aware extension); ignored where it would leave none.
    """
    costs = np.asarray(costs, dtype=np.float64)
    roots = np.asarray(roots)
    is_original = np.asarray(is_original, dtype=bool)
    n = len(costs)
    if costs.ndim != 1 or n == 0 or roots.shape != (n,) or is_original.shape != (n,):
        raise InvalidInputError(
            f"costs, roots, is_original: expected equal non-empty (L,) arrays, got {costs.shape}, {roots.shape}, "
            f"{is_original.shape}"
        )
    if np.any(roots < 0) or np.any(roots >= n) or not np.all(is_original[roots]):
        raise InvalidInputError("roots: every entry's root must index an original entry")
    costs = np.where(np.isnan(costs), np.inf, costs)
    mask = candidate_mask(is_original, policy, allowed)
    reps, witnesses, group_costs = _candidate_groups(costs, roots, mask, policy)
    order = np.argsort(group_costs, kind="stable")  # ties: lowest entry index first (groups are index-sorted)
    if policy.explore == "greedy" or len(order) == 1:
        k = order[0]
        return Choice(int(reps[k]), int(witnesses[k]), 1.0, len(reps))
    top = order[: policy.top_k]
    c = group_costs[top]
    scale = max(float(c[0]), 1e-12)
    rel = np.where(np.isfinite(c), c / scale, np.inf)
    if policy.explore == "softmax":
        logits = -(rel - 1.0) / policy.temperature
        p = np.exp(logits - logits.max())
        p /= p.sum()
        j = int(rng.choice(len(top), p=p))
        k = top[j]
        return Choice(int(reps[k]), int(witnesses[k]), float(p[j]), len(reps))
    if stats is None:
        chosen = np.zeros(n)
        succeeded = np.zeros(n)
    else:
        chosen = np.asarray(stats.chosen, dtype=np.float64)
        succeeded = np.asarray(stats.succeeded, dtype=np.float64)
        if chosen.shape != (n,) or succeeded.shape != (n,):
            raise InvalidInputError(f"stats: expected ({n},) chosen/succeeded arrays, got {chosen.shape}")
    nk = chosen[reps[top]]
    sk = succeeded[reps[top]]
    total = chosen.sum()
    value = rel - policy.ucb_weight * (sk + 1) / (nk + 2) - policy.ucb_c * np.sqrt(np.log1p(total) / (1 + nk))
    k = top[int(np.argmin(value))]
    return Choice(int(reps[k]), int(witnesses[k]), 1.0, len(reps))


def top_k(costs: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k cheapest entries, cheapest first (stable for ties)."""
    return np.argsort(np.where(np.isnan(costs), np.inf, costs), kind="stable")[:k]
