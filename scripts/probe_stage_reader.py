"""Probe: how well each stage reader of the stage rule reads observed clouds (docs/method.md §10).

    python scripts/probe_stage_reader.py RUN_DIR [RUN_DIR ...]

Every derived entry of the runs' library deltas keeps the observed cloud at its step's start and the rope's true
nodes there. For each entry, `cloud_stage` under each reader ("fit": the walked rope; "order": the traced curve) is
set against `rope_stage` of the true nodes. Prints, per true stage, how many entries each reader reads right, how
many it cannot read (None: every entry then competes) and how many it reads as another stage, and its time per
cloud (this process, one thread).
"""

from __future__ import annotations

import argparse
import collections
import time
from pathlib import Path

from ttviz.engine.attempt import cloud_stage
from ttviz.engine.library_growth import load_delta
from ttviz.engine.presets import STAGE_READERS
from ttviz.knots import rope_stage
from ttviz.sim import RopeConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", type=Path, nargs="+")
    args = parser.parse_args()
    entries = [
        e
        for run in args.runs
        for unit in sorted(run.glob("deltas/*/set*"))
        for path in sorted(unit.glob("a*.npz"))
        for e in load_delta(path)
    ]
    truth = [rope_stage(e.nodes) for e in entries]
    print(f"{len(entries)} derived entries of {', '.join(map(str, args.runs))}")
    config = RopeConfig()
    for reader in STAGE_READERS:
        t0 = time.process_time()
        read = [cloud_stage(e.cloud, config, reader=reader) for e in entries]
        ms = 1000 * (time.process_time() - t0) / len(entries)
        counts = collections.Counter(zip(truth, read, strict=True))
        print(f"reader {reader!r} ({ms:.1f} ms a cloud): true stage  entries  right  none  wrong")
        for stage in sorted(set(truth)):
            n = truth.count(stage)
            right, none = counts[(stage, stage)], counts[(stage, None)]
            print(f"  {stage:>8}  {n:>7}  {right:>5} ({100 * right / n:5.1f} %)  {none:>4}  {n - right - none:>5}")


if __name__ == "__main__":
    main()
