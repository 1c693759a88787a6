"""Probe: does weighting voxel cells by their sample counts in the *selection* cost steady the first choice?
(method §10)

Evaluation states START..START+N-1, four observations each (run seeds 0..3, the attempt's observation generator),
the first step's selection over the shipped library's 108 originals (greedy argmin of the bidirectional TPS-RPM cost
at the selection settings, one `tps_rpm_bij` per entry on the compiled path): uniform cells (the paper's cost)
against cells weighted on both sides by their counts (`tps_rpm_bij`'s x_mass / y_mass, as the execution warp weighs
them under "both").

  python scripts/probe_selection_mass.py [N] [START]

Prints per state the chosen entries under each weighting and, overall, how often the first choice is the same under
all four observations, how often it changes between two observations, and the top-1 / top-2 cost margin.
"""

import itertools
import json
import sys

import numpy as np

from ttviz.assets import default_eval_tasks, default_library
from ttviz.engine.attempt import attempt_generators
from ttviz.engine.work import eval_seed
from ttviz.library import load_library
from ttviz.registration import SELECTION, rpm
from ttviz.sim import RopeConfig, RopeWorld
from ttviz.tasks import load_tasks


def main(n_states: int, start: int, seeds=(0, 1, 2, 3)) -> None:
    library = load_library(default_library())
    tasks = load_tasks(default_eval_tasks())
    world = RopeWorld(RopeConfig())
    pristine = world.get_state()
    modes = ("uniform", "both")
    choices = {m: [] for m in modes}
    margins = {m: [] for m in modes}
    for s in range(start, start + n_states):
        row = {m: [] for m in modes}
        for seed in seeds:
            world.set_state(pristine)
            rng, _ = attempt_generators(eval_seed(seed, s))
            world.reset(tasks.initial_nodes[s])
            world.move_grippers_away()
            (cloud, *_), counts = world.observe_cells(rng, 1)
            for mode in modes:
                costs = np.array(
                    [
                        rpm.tps_rpm_bij(
                            e.cloud, cloud, settings=SELECTION,
                            x_mass=e.cell_counts if mode == "both" else None,
                            y_mass=counts if mode == "both" else None,
                        ).cost
                        for e in library.entries
                    ]
                )  # fmt: skip
                order = np.argsort(costs)
                row[mode].append(int(order[0]))
                margins[mode].append(float((costs[order[1]] - costs[order[0]]) / abs(costs[order[0]])))
        for mode in modes:
            choices[mode].append(row[mode])
        print(s, {m: [library.entries[i].id for i in row[m]] for m in modes}, flush=True)

    def figures(mode):
        rows = choices[mode]
        same = np.mean([len(set(r)) == 1 for r in rows])
        changes = np.mean([a != b for r in rows for a, b in itertools.combinations(r, 2)])
        return {
            "first_choice_same_all_seeds": float(same),
            "first_choice_changes_between_pairs": float(changes),
            "margin_median": float(np.median(margins[mode])),
            "margin_below_2pct": float(np.mean(np.array(margins[mode]) < 0.02)),
        }

    print(json.dumps({m: figures(m) for m in modes}, indent=1))


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 20, int(sys.argv[2]) if len(sys.argv) > 2 else 0)
