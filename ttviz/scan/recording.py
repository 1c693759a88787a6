"""Rerun recording of one scan transfer (consumes results; computes nothing but the drawing of the warp).

Entities: `scan/cloud` (the prepared test cloud), `scan/chosen_cloud` (the chosen entry's cloud), `scan/source_cloud`
and `scan/warped_cloud` (the cloud whose trajectory was warped, before and after the warp), `scan/warp_grid`
(a lattice around the source cloud pushed through the warp, coloured by stretch), `scan/trajectory/<gripper>`
(warped tool path, each waypoint's approach axis), `scan/selection` (the top-k as text), and with a
simulation `scan/fitted_rope`, `sim/rope` and `sim/grippers/<gripper>` over the "sim_time" timeline and
`scan/verdict`.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from ttviz.engine.rerun_log import new_recording
from ttviz.palette import CORR_RGB, DEMO_RGB, GRIPPER_RGB, ROPE_RGB, TEST_RGB, WARPED_RGB
from ttviz.registration.transfer import Warp
from ttviz.scan.trajectory_file import TrajectoryDocument
from ttviz.trajectory import GRIPPERS
from ttviz.warp_grid import grid_around, warped_grid_segments


def log_transfer(
    rec: rr.RecordingStream,
    doc: TrajectoryDocument,
    *,
    entry_cloud: np.ndarray,
    source_cloud: np.ndarray,
    warp: Warp,
    fitted_rope: np.ndarray | None,
    frames: Any,
) -> None:
    """Log one transfer to `rec`. frames: the simulation's `Frames` or None."""
    rec.set_time("sim_time", duration=0.0)
    rec.log("scan/cloud", rr.Points3D(doc.cloud, radii=0.004, colors=TEST_RGB))
    rec.log("scan/chosen_cloud", rr.Points3D(entry_cloud, radii=0.004, colors=DEMO_RGB))
    rec.log("scan/source_cloud", rr.Points3D(source_cloud, radii=0.003, colors=DEMO_RGB))
    rec.log("scan/warped_cloud", rr.Points3D(warp.transform(source_cloud), radii=0.004, colors=WARPED_RGB))
    segments, colors = warped_grid_segments(warp, grid_around(source_cloud))
    rec.log("scan/warp_grid", rr.LineStrips3D(segments, radii=0.0008, colors=colors[:, 0]))
    for g in GRIPPERS:
        path = doc.trajectory.gripper(g)
        rec.log(f"scan/trajectory/{g}", rr.LineStrips3D([path.positions], radii=0.002, colors=GRIPPER_RGB[g]))
        # Each waypoint's approach axis (tool +z), 3 cm long.
        axes = rr.Arrows3D(origins=path.positions, vectors=0.03 * path.T_world_tool[:, :3, 2], colors=GRIPPER_RGB[g])
        rec.log(f"scan/trajectory/{g}/approach", axes)
    lines = [f"{rank}. {entry}  cost {cost:.6g}" for rank, (entry, cost) in enumerate(doc.top, 1)]
    rec.log(
        "scan/selection", rr.TextDocument(f"chosen {doc.chosen} ({doc.mode} from {doc.source})\n" + "\n".join(lines))
    )
    if fitted_rope is not None:
        rec.log("scan/fitted_rope", rr.LineStrips3D([fitted_rope], radii=0.004, colors=CORR_RGB))
    if frames is not None and len(frames.times):
        t0 = float(frames.times[0])
        for f in range(len(frames.times)):
            rec.set_time("sim_time", duration=float(frames.times[f]) - t0)
            rec.log("sim/rope", rr.LineStrips3D([frames.rope_nodes[f]], radii=0.008, colors=ROPE_RGB))
            for g in GRIPPERS:
                T = frames.T_world_tool[g][f]
                rec.log(f"sim/grippers/{g}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
    if doc.simulation is not None:
        sim = doc.simulation
        text = f"{sim.status}: {'knot' if sim.knot else 'no knot'}" + (f" ({sim.sim_error})" if sim.sim_error else "")
        rec.log("scan/verdict", rr.TextLog(text, level="INFO" if sim.knot else "WARN"))


def write_transfer_rrd(path: str | os.PathLike[str], doc: TrajectoryDocument, **parts: Any) -> None:
    """Write the recording of `doc` (see `log_transfer` for `parts`) to `path` atomically."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}.rrd"
    rec = new_recording(f"transfer-{uuid.uuid4().hex[:12]}")
    try:
        rec.save(tmp)
        log_transfer(rec, doc, **parts)
        rec.flush()
        rec.disconnect()
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
