"""`ttviz bench ropefit`: how often a rope fitted to an observed cloud is the rope that was observed.

Every library entry's rope state (straight, looped, knotted: steps 0, 1, 2) is laid in the rope world, observed
once per observation mode, and a rope is fitted to the cloud (`ttviz.rope_fit`). The fit counts as right
when, laid and settled in the world, it has the true rope's knot determinant and crossing count; otherwise it
was rejected (an error saying why) or is wrong. Also the median time per fit. With `--simulate`, each loop-step
state's cloud also goes through `ttviz transfer --simulate`'s path (selection over the whole library, execution
registration, execution on the fitted rope) and the knot verdicts are counted.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class BenchRopeFitConfig:
    """library: whose entries' states are observed (default: the bundled one). n_demos: the first n demos' entries
    (all when None). seed: observation noise. simulate: also execute the transfers from the loop-step states."""

    library: Path | None = None
    n_demos: int | None = None
    seed: int = 1
    simulate: bool = False


def main(config: BenchRopeFitConfig) -> int:
    import sys
    import time

    import numpy as np
    from tqdm import tqdm

    from ttviz.assets import default_library
    from ttviz.engine.presets import Policy
    from ttviz.errors import InvalidInputError
    from ttviz.knots import crossings, knot_determinant
    from ttviz.library import load_library
    from ttviz.rope_fit import fit_rope_to_cloud
    from ttviz.scan.pipeline import execute_on_rope, library_rope_config, transfer_to_cloud
    from ttviz.sim import RopeWorld

    library = load_library(default_library() if config.library is None else config.library)
    demos = library.demos if config.n_demos is None else library.demos[: config.n_demos]
    if not demos:
        raise InvalidInputError("n_demos: expected at least one demonstration")
    rope_config = library_rope_config(library)
    world, check = RopeWorld(rope_config), RopeWorld(rope_config)
    counts: dict[str, dict[str, dict[str, int]]] = {}
    times: list[float] = []
    verdicts: dict[str, dict[str, int]] = {}
    entries = [library.get(e) for d in demos for e in d.entry_ids]
    for entry in tqdm(entries, desc="ropefit", unit="state", file=sys.stderr, disable=not sys.stderr.isatty()):
        world.reset(entry.nodes)
        truth = world.rope_nodes()
        want = (knot_determinant(truth), len(crossings(truth)))
        rng = np.random.default_rng(config.seed)
        for mode in ("surface", "depth"):
            (cloud,), cell_counts = world.observe_cells(rng, 1, mode=mode)
            t0 = time.perf_counter()
            try:
                fit = fit_rope_to_cloud(cloud, rope_config)
            except InvalidInputError:
                outcome = "rejected"
            else:
                times.append(time.perf_counter() - t0)
                check.reset(fit.nodes)
                got = check.rope_nodes()
                outcome = "right" if (knot_determinant(got), len(crossings(got))) == want else "wrong"
                if config.simulate and entry.step == 1:
                    tr = transfer_to_cloud(library, cloud, Policy(), cell_counts=cell_counts).transfer
                    sim, _ = execute_on_rope(check, fit.nodes, tr.trajectory)
                    verdict = "knot" if sim.knot else sim.status
                    verdicts.setdefault(mode, {}).setdefault(verdict, 0)
                    verdicts[mode][verdict] += 1
            per = counts.setdefault(f"step{entry.step}", {}).setdefault(mode, {"right": 0, "rejected": 0, "wrong": 0})
            per[outcome] += 1
    world.close()
    out = {"states": len(entries), "seed": config.seed, "outcomes": counts,
           "fit_ms_median": 1e3 * float(np.median(times)) if times else None}  # fmt: skip
    if config.simulate:
        out["loop_step_simulated"] = verdicts  # fitted ropes only: rejected clouds are not simulated
    print(json.dumps(out))
    return 0
