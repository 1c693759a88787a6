"""`ttviz transfer`: a scan file in, the library's warped trajectory out (config light: no numpy/mujoco here)."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from ttviz.engine.presets import TransferMode
from ttviz.engine.registrations import RegistrationMethod

Units = Literal["m", "mm"]


@dataclass(frozen=True)
class TransferConfig:
    """Pick the library entry whose cloud registers most cheaply to a scanned rope cloud, warp its bimanual
    trajectory onto the scan and write it as a trajectory file (JSON, format "ttviz-trajectory" v1).

    Cloud files: .ply, .pcd (ascii, binary, binary_compressed), .npy/.npz ((N, 3) array), .xyz/.txt; in metres in
    the world frame of the library (table top at the library's table height).
    """

    cloud: Path
    """scan file of the rope"""
    library: Path | None = None
    """library directory (default: the bundled assets/demos/default)"""
    out: Path | None = None
    """trajectory file to write (default: the cloud's name with .trajectory.json)"""
    rrd: Path | None = None
    """also write a Rerun recording: the cloud, the chosen entry, the warp, the trajectory (and the execution)"""
    simulate: bool = False
    """execute the trajectory in the rope world on a rope fitted to the cloud and report the knot verdict"""
    mode: TransferMode = "iterated"
    """which trajectory is warped (as `ttviz run`'s variants): iterated, warp_root, selection_only"""
    registration: RegistrationMethod = "tps_rpm"
    """the execution registration: tps_rpm (the paper's) or rope (arc-length correspondences); known needs the
    rope's true nodes, which a scan does not have"""
    top_k: int = 5
    """how many of the cheapest entries to list"""
    units: Units = "m"
    """units of the file's coordinates"""
    crop: tuple[float, float, float, float, float, float] | None = None
    """keep only points in the box XMIN YMIN ZMIN XMAX YMAX ZMAX (metres)"""
    min_height: float | None = None
    """keep only points higher than this above the table top (metres): removes a scanned table"""
    drop_nonfinite: bool = False
    """drop NaN/inf points (organised depth clouds mark missing pixels so) instead of rejecting the file"""


def default_out(cloud: Path) -> Path:
    return cloud.with_name(cloud.stem + ".trajectory.json")


def main(config: TransferConfig) -> int:
    from ttviz.assets import default_library
    from ttviz.engine.presets import Policy, cell_weights_for
    from ttviz.errors import InvalidInputError
    from ttviz.library import load_library
    from ttviz.scan.pipeline import library_rope_config
    from ttviz.scan.prepare import CropBox, ObservationDensity, load_test_cloud
    from ttviz.scan.session import run_scan_transfer
    from ttviz.scan.trajectory_file import save_trajectory_file

    if config.top_k < 1:
        raise InvalidInputError(f"--top-k: expected >= 1, got {config.top_k}")
    crop = None if config.crop is None else CropBox(config.crop[:3], config.crop[3:])
    library_dir = default_library() if config.library is None else config.library
    library = load_library(library_dir)
    rope_config = library_rope_config(library)
    weights = cell_weights_for(config.registration, 1)
    policy = Policy(transfer=config.mode, registration=config.registration, cell_weights=weights)
    cloud = load_test_cloud(
        config.cloud,
        ObservationDensity.of(rope_config),
        units=config.units,
        crop=crop,
        min_height=config.min_height,
        drop_nonfinite=config.drop_nonfinite,
        grids=policy.observed_grids,
    )
    print(
        f"{config.cloud}: {cloud.n_read} points read, {cloud.n_cropped} kept, {len(cloud.points)} after the "
        f"{rope_config.voxel_size} m voxel grid (cap {rope_config.max_points})"
    )
    filters = {"units": config.units, "crop": config.crop, "min_height": config.min_height}
    outcome = run_scan_transfer(
        library,
        cloud,
        policy,
        library_info={"path": str(library_dir), "command": library.meta.get("command")},
        filters=filters,
        k=config.top_k,
        simulate=config.simulate,
        rrd=config.rrd,
        progress=sys.stderr.isatty(),
    )
    doc = outcome.document
    for rank, (entry, cost) in enumerate(doc.top, 1):
        print(f"  {rank}. {entry}  cost {cost:.6g}")
    print(
        f"chosen {doc.chosen}; {doc.mode} transfer from {doc.source}: registration cost {doc.reg_cost:.6g}, "
        f"bending {doc.bending_f:.4g} / {doc.bending_g:.4g}, {len(doc.trajectory)} waypoints"
    )
    if outcome.fit is not None and doc.simulation is not None:
        sim = doc.simulation
        verdict = "KNOT (overhand)" if sim.knot else "no knot"
        extra = f" ({sim.sim_error})" if sim.sim_error else ""
        print(
            f"simulated on a rope fitted to the cloud ({len(outcome.fit.order)} of {len(cloud.points)} points "
            f"ordered): {sim.status}, {verdict}, {sim.slips} grasp slip(s){extra}"
        )
    out = default_out(config.cloud) if config.out is None else config.out
    save_trajectory_file(out, doc)
    print(f"wrote {out}" + (f" and {config.rrd}" if config.rrd is not None else ""))
    if outcome.not_simulated is not None:
        print(f"ttviz: error: {outcome.not_simulated}", file=sys.stderr)
        return 1
    return 0
