"""Results -> summary numbers: success rates with 95 % Wilson intervals per variant × snapshot (SPEC §6).

For each variant and snapshot: per training set (rate, interval), the mean and standard deviation over sets (the
paper's error bars), the best set, and the pooled rate over all sets' evaluations; plus the shared baseline,
training success rates, library sizes, and every group's outcomes by cause (knot, no_knot, sim_fault by kind,
invalid_transfer) with its misgrasp and slip counts. The gain is paired: per evaluation state, the mean outcome
over the sets minus the baseline's (and, for a variant with its own rule on the originals, minus that). Summary
version 2; version 1 (no version field) counted invalid transfers as simulator errors.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ttviz.engine.presets import Preset
from ttviz.engine.records import OUTCOMES
from ttviz.sim.types import FAULT_KINDS

SUMMARY_VERSION = 2
Z95 = 1.959963984540054
# Read from the paper's Fig. 3 (SPEC §6): post-burn-in attempts -> success rate.
PAPER_FIG3 = {
    "snapshots": [30, 60, 90, 120],
    "baseline": 0.60,
    "mean": [0.693, 0.710, 0.734, 0.736],
    "best": [0.753, 0.770, 0.803, 0.843],
}


def wilson(successes: int, n: int, *, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion ((0, 1) when n == 0)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def entries_added(record: dict[str, Any]) -> int:
    """Library entries a training record (JSON form) adds (Alg. 1): each executed step of a successful attempt;
    faulted steps are not kept (`ttviz.engine.library_growth.derived_entries`)."""
    return sum(st["status"] == "ok" for st in record["steps"]) if record["success"] else 0


def paired_gain(baseline: list[dict[str, Any]], sets: list[list[dict[str, Any]]]) -> dict[str, Any]:
    """Mean over the states evaluated by the baseline and every set of (mean success over the sets - the
    baseline's), with a normal 95 % interval over states (records in JSON form)."""
    outcome = [{r["index"]: float(bool(r["success"])) for r in recs} for recs in (baseline, *sets)]
    states = sorted(set.intersection(*(set(o) for o in outcome))) if sets else []
    if not states:
        return {"n": 0, "mean": float("nan"), "ci95": [float("nan"), float("nan")]}
    d = np.array([np.mean([o[i] for o in outcome[1:]]) - outcome[0][i] for i in states])
    half = Z95 * float(np.std(d, ddof=1)) / math.sqrt(len(d)) if len(d) > 1 else float("nan")
    return {"n": len(d), "mean": float(d.mean()), "ci95": [float(d.mean()) - half, float(d.mean()) + half]}


def outcome_stats(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Success rate with its 95 % Wilson interval, outcomes by cause, sim faults by kind, misgrasp and slip counts
    (events, and attempts with at least one) of records in JSON form."""
    n = len(records)
    k = sum(bool(r["success"]) for r in records)
    lo, hi = wilson(k, n)
    return {
        "n": n,
        "successes": k,
        "rate": k / n if n else float("nan"),
        "ci95": [lo, hi],
        "outcomes": {o: sum(r["outcome"] == o for r in records) for o in OUTCOMES},
        "sim_faults": {f: sum(r["fault"] == f for r in records) for f in FAULT_KINDS},
        "misgrasps": sum(r["misgrasps"] for r in records),
        "misgrasp_attempts": sum(r["misgrasps"] > 0 for r in records),
        "slips": sum(r["slips"] for r in records),
        "slip_attempts": sum(r["slips"] > 0 for r in records),
        "mean_steps": float(np.mean([len(r["steps"]) for r in records])) if n else float("nan"),
    }


def summarise(records: list[dict[str, Any]], preset: Preset, *, seed: int) -> dict[str, Any]:
    """Summary of a run's records (JSON form); a run with skipped units counts their attempts in n_missing."""
    evals: dict[tuple[str, int | None, int | None], list[dict[str, Any]]] = {}
    train: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for r in records:
        if r["phase"] == "eval":
            evals.setdefault((r["variant"], r["set"], r["snapshot"]), []).append(r)
        else:
            train.setdefault((r["variant"], r["set"]), []).append(r)
    out: dict[str, Any] = {
        "version": SUMMARY_VERSION,
        "preset": preset.name,
        "seed": seed,
        "n_attempts": len(records),
        "n_missing": preset.n_attempts() - len(records),  # attempts of skipped units (see IncompleteRunError)
        "baseline": outcome_stats(evals.get(("baseline", None, None), [])),
        "variants": {},
        "paper_fig3": PAPER_FIG3,
    }
    for v in preset.variants:
        snaps: dict[str, Any] = {}
        for snap in preset.snapshots:
            per_set = [outcome_stats(evals.get((v, s, snap), [])) for s in range(preset.n_sets)]
            rates = np.array([p["rate"] for p in per_set])
            pooled = outcome_stats([r for s in range(preset.n_sets) for r in evals.get((v, s, snap), [])])
            best = int(np.nanargmax(rates)) if np.any(np.isfinite(rates)) else 0
            per_set_records = [evals.get((v, s, snap), []) for s in range(preset.n_sets)]
            snaps[str(snap)] = {
                "per_set": per_set,
                "mean": float(np.nanmean(rates)) if np.any(np.isfinite(rates)) else float("nan"),
                "std": float(np.nanstd(rates)) if np.any(np.isfinite(rates)) else float("nan"),
                "best": float(rates[best]),
                "best_set": best,
                "pooled": pooled,
                "gain": paired_gain(evals.get(("baseline", None, None), []), per_set_records),
            }
            if v in preset.own_baselines:
                snaps[str(snap)]["gain_over_own"] = paired_gain(evals.get((v, None, None), []), per_set_records)
        sets = []
        for s in range(preset.n_sets):
            recs = sorted(train.get((v, s), []), key=lambda r: r["index"])
            burn = [r for r in recs if r["burn_in"]]
            boot = [r for r in recs if not r["burn_in"]]
            sizes = {str(snap): None for snap in preset.snapshots}
            for r in recs:
                done = r["index"] + 1 - preset.n_burn_in
                if str(done) in sizes:
                    sizes[str(done)] = r["library_size"] + entries_added(r)
            sets.append({"burn_in": outcome_stats(burn), "bootstrap": outcome_stats(boot), "library_size": sizes})
        out["variants"][v] = {"snapshots": snaps, "train": sets}
        if v in preset.own_baselines:  # its own rule on the originals
            out["variants"][v]["own_baseline"] = outcome_stats(evals.get((v, None, None), []))
    return _finite(out)


def _finite(obj: Any) -> Any:
    """NaN -> None so the summary is strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj
