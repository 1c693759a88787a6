"""`ttviz figure fig4`: the paper's Fig. 4 rendered offline (matplotlib Agg): one test state warped four ways.

(a) the demonstration state with its grid and trajectory; (b) TPS-RPM from the root; (c) TPS on the true
correspondences of the rope parameterisation; (d) the iterated warp from a nearby bootstrapped (derived) state.
Without a derived entry of that root in the library, (d) uses one made here in simulation: the rope laid halfway
(in arc-length-matched node positions) from the root state to the test state, settled, observed, and the root
trajectory transferred onto it by TPS-RPM; its panel title says so (it is not a training success).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from ttviz import assets, warp_grid
from ttviz.app import compute, scene, scenes
from ttviz.app.config import FigureFig4Config
from ttviz.errors import InvalidInputError
from ttviz.trajectory import GRIPPERS, Trajectory

if TYPE_CHECKING:
    from mpl_toolkits.mplot3d import Axes3D

    from ttviz.library import Library, LibraryEntry
    from ttviz.sim import RopeWorld


@dataclass(frozen=True)
class Fig4Panels:
    """What the four panels show: the entry warped from, the test scene, the three warp views, and how (d)'s
    derived entry was obtained ("library" or "made in simulation")."""

    entry: LibraryEntry
    test: scenes.TestScene
    views: tuple[compute.WarpView, compute.WarpView, compute.WarpView]
    derived_source: Literal["library", "made in simulation"]


def nearest_original(library: Library, test: scenes.TestScene) -> LibraryEntry:
    """The original entry with the lowest selection cost to the test cloud (what the NN baseline would pick)."""
    originals = library.originals()
    return originals[int(np.argmin(scenes.selection_costs(originals, test)))]


def fig4_panels(
    world: RopeWorld,
    library: Library,
    test: scenes.TestScene,
    *,
    entry_id: str | None = None,
    quality: compute.Quality,
) -> Fig4Panels:
    """Compute the three warps of Fig. 4 for `test` (entry: `entry_id` or the nearest original)."""
    entry = library.get(entry_id) if entry_id is not None else nearest_original(library, test)
    root = library.get(entry.root)
    tps = compute.registration_view(library, root, test, "tps_rpm", quality=quality)
    known = compute.registration_view(library, root, test, "known")
    candidates = library.derived_of(root.id)
    if not entry.is_original:
        derived, source = entry, "library"
    elif candidates:
        costs = scenes.selection_costs(candidates, test)
        derived, source = candidates[int(np.argmin(costs))], "library"
    else:
        derived = compute.intermediate_entry(world, library, root, test, quality=quality)
        library = library.with_entries([derived])
        source = "made in simulation"
    boot = compute.bootstrapped_view(library, derived, test, quality=quality)
    return Fig4Panels(root, test, (tps, known, boot), source)


def _draw_panel(
    ax: Axes3D,
    title: str,
    *,
    cloud: np.ndarray,
    rgb: tuple[int, int, int],
    segments: np.ndarray,
    colors: np.ndarray | tuple[int, int, int],
    trajectory: Trajectory,
    extra: np.ndarray | None,
    lo: np.ndarray,
    hi: np.ndarray,
) -> None:
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    seg_colors = np.asarray(colors, dtype=float) / 255.0
    if seg_colors.ndim == 3:
        seg_colors = seg_colors[:, 0]
    ax.add_collection3d(Line3DCollection(segments, colors=seg_colors, linewidths=0.5, alpha=0.8))
    if extra is not None:
        ax.scatter(*extra.T, s=4, c=[np.asarray(scene.WARPED_RGB) / 255], depthshade=False, label="warped demo")
    ax.scatter(*cloud.T, s=5, c=[np.asarray(rgb) / 255], depthshade=False)
    for g in GRIPPERS:
        gt = trajectory.gripper(g)
        # mplot3d does not clip to the axes box: drop the parts of a path outside it (moves to and from parking).
        path = gt.positions.copy()
        path[np.any((path < lo) | (path > hi), axis=1)] = np.nan
        ax.plot(*path.T, color=np.asarray(scene.GRIPPER_RGB[g]) / 255, linewidth=2.2, label=f"{g} gripper")
        grasp = np.flatnonzero(np.diff(gt.closed.astype(int)) == 1) + 1
        ax.scatter(*gt.positions[grasp].T, s=30, c="k", marker="v", depthshade=False)
    ax.set_title(title, fontsize=10)


def render_fig4(panels: Fig4Panels, out: Path) -> None:
    """Write the four panels to `out` (PNG) with a shared 3-D view and equal axis scales."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    entry, test = panels.entry, panels.test
    tps, known, boot = panels.views
    fig = plt.figure(figsize=(14, 10.5), dpi=110)
    grid = warp_grid.grid_around(entry.cloud)
    pts = np.concatenate([grid.polylines.reshape(-1, 3), *(v.grid_segments.reshape(-1, 3) for v in panels.views)])
    lo, hi = pts.min(0) - 0.02, pts.max(0) + 0.02
    lo[2], hi[2] = min(lo[2], -0.02), max(hi[2], 0.2)
    boot_note = (
        " ← ".join(reversed(boot.chain))
        if panels.derived_source == "library"
        else f"{boot.chain[-1]} (made in sim: halfway state, not a training success)"
    )
    specs = [
        ("(a) demonstration state " + entry.id, entry.cloud, scene.DEMO_RGB, grid.segments(), scene.GRID_RGB,
         entry.trajectory, None),
        (f"(b) TPS-RPM from the root\n{compute.figures_text(tps)}", test.cloud, scene.TEST_RGB, tps.grid_segments,
         tps.grid_colors, tps.trajectory, tps.warped_cloud),
        (f"(c) TPS on known correspondences\n{compute.figures_text(known)}", test.cloud, scene.TEST_RGB,
         known.grid_segments, known.grid_colors,
         known.trajectory, known.warped_cloud),
        (f"(d) from a nearby bootstrapped state\n{boot_note}\n{compute.figures_text(boot)}", test.cloud,
         scene.TEST_RGB, boot.grid_segments,
         boot.grid_colors, boot.trajectory, boot.warped_cloud),
    ]  # fmt: skip
    for i, (title, cloud, rgb, segs, colors, traj, extra) in enumerate(specs):
        ax = fig.add_subplot(2, 2, i + 1, projection="3d")
        _draw_panel(
            ax, title, cloud=cloud, rgb=rgb, segments=segs, colors=colors, trajectory=traj, extra=extra, lo=lo, hi=hi
        )
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(tuple(hi - lo), zoom=1.15)
        ax.view_init(elev=32, azim=-62)
        ax.tick_params(labelsize=6)
    fig.legend(*fig.axes[1].get_legend_handles_labels(), loc="lower center", ncol=3, fontsize=9)
    fig.suptitle(
        f"Fig. 4: {test.label} warped four ways (grid coloured by stretch: grey 1× → orange 1.75× → red ≥ 2.5×)",
        fontsize=12,
    )
    fig.tight_layout(rect=(0, 0.04, 1, 0.96))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)


def main(config: FigureFig4Config) -> int:
    from ttviz.library import load_library
    from ttviz.sim import RopeWorld
    from ttviz.tasks import load_tasks

    out = Path(config.out)
    if out.suffix.lower() != ".png":
        raise InvalidInputError(f"--out: expected a .png path, got {out}")
    compute.single_thread_blas()
    library = load_library(config.library if config.library is not None else assets.default_library())
    tasks = load_tasks(config.tasks if config.tasks is not None else assets.default_eval_tasks())
    world = RopeWorld()
    test = scenes.task_scene(world, tasks, config.index, run_seed=config.run_seed)
    panels = fig4_panels(
        world, library, test, entry_id=config.entry, quality="preview" if config.preview else "execution"
    )
    render_fig4(panels, out)
    print(
        f"wrote {out} ({panels.entry.id} → {test.label}; (d) from {panels.views[2].chain[-1]}, {panels.derived_source})"
    )
    return 0
