"""The paper's Fig. 3 for our simulator: evaluation success rate against post-burn-in attempts.

One panel per variant: each training set's rate with its 95 % Wilson interval (thin, side by side), the mean over
sets with ±1 standard deviation error bars (the paper's), the best set, all sets' evaluations pooled with their 95 %
interval (the bar to compare with the baseline's band), the originals-only baseline with its 95 % Wilson band (and a
variant's own baseline, its rule on the originals, where it has one), and the paper's mean, best and baseline at the
snapshots this run shares with the paper's.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def _nan(v: Any) -> float:
    return float("nan") if v is None else float(v)


def plot_fig3(summary: dict[str, Any], path: str | os.PathLike[str]) -> None:
    """Write the figure as PNG to `path` (atomic rename)."""
    variants = summary["variants"]
    n = max(len(variants), 1)
    fig, axes = plt.subplots(1, n, figsize=(max(6.0, 4.2 * n), 4.4), squeeze=False, sharey=True)
    base = summary["baseline"]
    paper = summary.get("paper_fig3", {})
    for ax, (name, v) in zip(axes[0], variants.items(), strict=False):
        snaps = sorted(int(k) for k in v["snapshots"])
        at = {k: v["snapshots"][str(k)] for k in snaps}
        n_sets = len(at[snaps[0]]["per_set"])
        spread = 0.04 * max(snaps[-1], 30)  # sets side by side around their snapshot
        for s in range(n_sets):
            x = [k + spread * (s - (n_sets - 1) / 2) / max(n_sets - 1, 1) for k in snaps]
            sets = [at[k]["per_set"][s] for k in snaps]
            ys = [_nan(p["rate"]) for p in sets]
            err = [[y - _nan(p["ci95"][0]) for y, p in zip(ys, sets, strict=True)],
                   [_nan(p["ci95"][1]) - y for y, p in zip(ys, sets, strict=True)]]  # fmt: skip
            ax.errorbar(x, ys, yerr=err, color="0.55", lw=0.8, marker=".", capsize=2,
                        label="training sets (95 % CI)" if s == 0 else None)  # fmt: skip
        mean = [_nan(at[k]["mean"]) for k in snaps]
        ax.errorbar(snaps, mean, yerr=[_nan(at[k]["std"]) for k in snaps], color="tab:blue", marker="o",
                    capsize=3, lw=2, label="mean ± sd")  # fmt: skip
        ax.plot(snaps, [_nan(at[k]["best"]) for k in snaps], color="tab:green", marker="^", lw=1.5, label="best set")
        pooled = [at[k]["pooled"] for k in snaps]
        lo = [_nan(p["ci95"][0]) for p in pooled]
        hi = [_nan(p["ci95"][1]) for p in pooled]
        ax.vlines([k + 1.6 * spread for k in snaps], lo, hi, color="tab:blue", lw=5, alpha=0.35,
                  label="all sets pooled (95 % CI)")  # fmt: skip
        b = _nan(base["rate"])
        ax.axhline(b, color="tab:red", lw=1.5, label=f"baseline {b:.2f} (95 % CI)")
        ax.axhspan(base["ci95"][0], base["ci95"][1], color="tab:red", alpha=0.12)
        own = v.get("own_baseline")
        if own is not None and own["n"]:  # the variant's own rule on the originals
            ax.axhline(_nan(own["rate"]), color="tab:orange", lw=1.5, label=f"own baseline {_nan(own['rate']):.2f}")
            ax.axhspan(own["ci95"][0], own["ci95"][1], color="tab:orange", alpha=0.12)
        # The paper's Fig. 3 at the snapshots it shares with this run.
        shared = [k for k in snaps if k in paper.get("snapshots", [])]
        if shared:
            idx = [paper["snapshots"].index(k) for k in shared]
            ax.plot(shared, [paper["mean"][i] for i in idx], color="tab:blue", ls="--", marker="o", mfc="none",
                    lw=1, alpha=0.7, label="paper mean")  # fmt: skip
            ax.plot(shared, [paper["best"][i] for i in idx], color="tab:green", ls="--", marker="^", mfc="none",
                    lw=1, alpha=0.7, label="paper best")  # fmt: skip
            ax.axhline(paper["baseline"], color="tab:red", ls="--", lw=1, alpha=0.6,
                       label=f"paper baseline {paper['baseline']:.2f}")  # fmt: skip
        ax.set_title(name)
        ax.set_xlabel("post-burn-in attempts")
        ax.set_xticks(snaps)
        ax.set_xlim(snaps[0] - 3 * spread, snaps[-1] + 3 * spread)
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("success rate (evaluation set)")
    legend: dict[str, Any] = {}  # every panel's entries once (a variant's own baseline is only in its panel)
    for ax in axes[0]:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            legend.setdefault(label, handle)
    columns = 4 if n > 1 else 3  # one panel's figure is too narrow for four columns of entries
    rows = -(-len(legend) // columns)
    fig.legend(list(legend.values()), list(legend), loc="lower center", ncol=columns, fontsize=7, frameon=False)
    fig.suptitle(f"ttviz {summary['preset']} (seed {summary['seed']}): bootstrapped libraries vs baseline", fontsize=10)
    fig.tight_layout(rect=(0, 0.045 * rows + 0.04, 1, 1))
    target = Path(path)
    tmp = target.parent / f".{target.name}.tmp.png"
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    os.replace(tmp, target)
