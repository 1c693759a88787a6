"""`ttviz run`: the command line's sizes applied to the chosen preset, the run, and its results printed."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

from ttviz import assets
from ttviz.engine.config import RunConfig
from ttviz.engine.presets import PRESETS, VARIANTS, Preset
from ttviz.engine.runner import run_experiment
from ttviz.errors import InvalidInputError

_MINIMA = {"sets": 1, "burn_in": 0, "eval_states": 1, "eval_first": 0, "max_steps": 1}
_PRESET_FIELD = {
    "sets": "n_sets",
    "burn_in": "n_burn_in",
    "snapshots": "snapshots",
    "eval_states": "n_eval",
    "eval_first": "eval_first",
    "variants": "variants",
    "max_steps": "max_steps",
}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def resolve_preset(config: RunConfig) -> Preset:
    """The chosen preset with the command line's size overrides applied; a bad value is a one-line error."""
    changes: dict[str, Any] = {}
    for name, attr in _PRESET_FIELD.items():
        value = getattr(config, name)
        if value is None:
            continue
        if name in _MINIMA and (isinstance(value, bool) or not isinstance(value, int) or value < _MINIMA[name]):
            raise InvalidInputError(f"{_flag(name)}: expected an integer >= {_MINIMA[name]}, got {value!r}")
        changes[attr] = tuple(value) if isinstance(value, list | tuple) else value
    snaps = changes.get("snapshots")
    if snaps is not None and (not snaps or list(snaps) != sorted(set(snaps)) or snaps[0] < 1):
        raise InvalidInputError(f"--snapshots: expected increasing positive attempt counts, got {list(snaps)}")
    variants = changes.get("variants")
    if variants is not None:
        unknown = [v for v in variants if v not in VARIANTS]
        if unknown:
            raise InvalidInputError(f"--variants: unknown {unknown}; expected some of {', '.join(VARIANTS)}")
        if not variants or len(set(variants)) != len(variants):
            raise InvalidInputError(f"--variants: expected a non-empty list without repeats, got {list(variants)}")
    return replace(PRESETS[config.preset], **changes)


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def _gain(g: dict) -> str:
    """A paired gain in points with its interval."""
    if g["mean"] is None:
        return "n/a"
    lo, hi = g["ci95"]
    return f"{100 * g['mean']:+.1f} pts" + ("" if lo is None else f" [{100 * lo:+.1f}, {100 * hi:+.1f}]")


def main(config: RunConfig) -> int:
    preset = resolve_preset(config)
    out = config.out if config.out is not None else Path("recordings") / preset.name
    summary = run_experiment(
        preset,
        out=out,
        workers=config.workers,
        seed=config.seed,
        library_path=config.library if config.library is not None else assets.default_library(),
        tasks_dir=config.tasks if config.tasks is not None else assets.default_tasks_dir(),
        backend=config.backend,
        address=config.address,
        progress=config.progress,
        cache_mb=config.cache_mb,
        unit_retries=config.unit_retries,
    )
    base = summary["baseline"]
    print(f"baseline: {_pct(base['rate'])} [{_pct(base['ci95'][0])}, {_pct(base['ci95'][1])}] (n={base['n']})")
    for variant, v in summary["variants"].items():
        if (own := v.get("own_baseline")) is not None:
            print(f"{variant} on the originals: {_pct(own['rate'])} [{_pct(own['ci95'][0])}, {_pct(own['ci95'][1])}]")
        for snap in preset.snapshots:
            s = v["snapshots"][str(snap)]
            print(
                f"{variant} after {snap}: mean {_pct(s['mean'])} ± {_pct(s['std'])}, best {_pct(s['best'])}, "
                f"pooled {_pct(s['pooled']['rate'])} [{_pct(s['pooled']['ci95'][0])}, {_pct(s['pooled']['ci95'][1])}], "
                f"paired gain {_gain(s['gain'])}"
                + (f", over its own baseline {_gain(s['gain_over_own'])}" if "gain_over_own" in s else "")
            )
    print(f"outputs: {out}/results.jsonl, summary.json, fig3.png")
    return 0
