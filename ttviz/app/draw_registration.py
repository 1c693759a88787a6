"""Drawing the registration view: clouds, warped grids, correspondences, trajectories and the panel texts.

Alone, one warp is drawn in world coordinates with the demonstration cloud beside the test cloud; side by side,
the four panels of Fig. 4 ((a) the demonstration, (b)-(d) the three warps) and (e) the rope-aware warp, three to
a row, each centred on its own cloud on its own piece of table and titled inside it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import viser

from ttviz import warp_grid
from ttviz.app import scene
from ttviz.app.compute import figures_text
from ttviz.app.gui import NEAREST, Gui
from ttviz.app.handles import Camera, HandleSet
from ttviz.app.plan import Panel, methods
from ttviz.app.state import JobFailure, Selection
from ttviz.trajectory import GRIPPERS

if TYPE_CHECKING:
    from ttviz.app.scenes import TestScene
    from ttviz.library import Library, LibraryEntry
    from ttviz.trajectory import Trajectory

LETTERS = {"tps_rpm": "(b)", "known": "(c)", "bootstrapped": "(d)", "rope": "(e)"}


class RegistrationDrawing:
    def __init__(self, server: viser.ViserServer, camera: Camera) -> None:
        self.scene = server.scene
        self.camera = camera
        self.handles = HandleSet()

    def draw(self, sel: Selection, entry: LibraryEntry, test: TestScene, panels: tuple[Panel, ...]) -> None:
        """Rebuild the view (call inside `server.atomic()`)."""
        sc = self.scene
        new: dict[str, viser.SceneNodeHandle] = {}
        extent = np.maximum(np.ptp(test.cloud, axis=0), np.ptp(entry.cloud, axis=0))
        spacing = (float(extent[0]) + 0.3, float(extent[1]) + 0.3)
        named: list[tuple[str, Panel]] = [("demo", None)] if sel.side_by_side else []
        named += list(zip(methods(sel), panels, strict=True))
        offsets = (
            scene.side_by_side_offsets(len(named), spacing=spacing, columns=3) if sel.side_by_side else np.zeros((1, 3))
        )
        shown: list[np.ndarray] = []  # what the camera frames
        if not sel.side_by_side:
            new["/reg/table"] = _add_table(sc, "/reg/table", scene.TABLE_SIZE, (0.0, 0.0))
        tile = (spacing[0] - 0.05, spacing[1] - 0.05)
        half = np.array([tile[0] / 2, tile[1] / 2, 0.0])
        for (name, view), offset in zip(named, offsets, strict=True):
            root = f"/reg/{name}"
            cloud = entry.cloud if name == "demo" else test.cloud
            centre = (cloud.min(0) + cloud.max(0)) / 2 if sel.side_by_side else np.zeros(3)
            shift = offset - [centre[0], centre[1], 0.0]
            pos = tuple(shift)
            # Side by side, each panel's content is kept inside its own piece of table (its cell).
            cell = (centre - half, centre + half) if sel.side_by_side else None
            if sel.side_by_side:
                new[root + "/table"] = _add_table(sc, root + "/table", tile, (offset[0], offset[1]))
                shown += [offset - half, offset + half]
            else:
                shown += [entry.cloud, test.cloud]
            subtitle = ""
            if name == "demo":
                title, subtitle = "(a) demonstration", f"state {entry.id}"
                new[root + "/cloud"] = sc.add_point_cloud(
                    root + "/cloud", entry.cloud, scene.DEMO_RGB, point_size=0.008, position=pos
                )
                grid = warp_grid.grid_around(entry.cloud)
                new[root + "/grid"] = sc.add_line_segments(
                    root + "/grid", grid.segments(), scene.GRID_RGB, thickness=0.0015, position=pos
                )
                self._add_trajectory(new, root, entry.trajectory, pos, cell)
            else:
                letter = LETTERS[name] if sel.side_by_side else ""
                title = f"{letter} {scene.WARP_LABELS[name]}".strip()  # type: ignore[index]
                new[root + "/test"] = sc.add_point_cloud(
                    root + "/test", test.cloud, scene.TEST_RGB, point_size=0.008, position=pos
                )
                if isinstance(view, JobFailure):
                    subtitle = view.reason
                elif view is not None:
                    title += f" · {figures_text(view)}"
                    subtitle = " → ".join(view.chain) + " → test"
                    if view.chain[-1].endswith("+halfway"):
                        subtitle += " (derived state made in simulation)"
                    if not sel.side_by_side:
                        shown += [view.warped_cloud, view.grid_segments.reshape(-1, 3)]
                    warped = view.warped_cloud if cell is None else _inside(view.warped_cloud, *cell)
                    new[root + "/warped"] = sc.add_point_cloud(
                        root + "/warped", warped, scene.WARPED_RGB, point_size=0.007, position=pos
                    )
                    segs, colors = view.grid_segments, view.grid_colors
                    if cell is not None:
                        segs, colors = warp_grid.clip_segments(segs, colors, *cell)
                    new[root + "/grid"] = sc.add_line_segments(
                        root + "/grid", segs, colors, thickness=0.0015, position=pos
                    )
                    self._add_trajectory(new, root, view.trajectory, pos, cell)
                    if not sel.side_by_side:
                        new[root + "/source"] = sc.add_point_cloud(
                            root + "/source", view.source_cloud, scene.DEMO_RGB, point_size=0.007, position=pos
                        )
                    if sel.show_corr:
                        lines = scene.select_correspondences(
                            view.source_cloud if not sel.side_by_side else view.warped_cloud,
                            view.corr_targets,
                            view.corr,
                            threshold=sel.corr_threshold,
                        )
                        if len(lines.pairs):
                            new[root + "/corr"] = sc.add_line_segments(
                                root + "/corr", lines.segments, scene.CORR_RGB, thickness=0.001, position=pos
                            )
            if sel.side_by_side:
                # One caption style: the title at the cell's top-left corner, the chain at its bottom-left.
                x = offset[0] - tile[0] / 2 + 0.01
                new[root + "/label"] = sc.add_label(
                    root + "/label", title, position=(x, offset[1] + tile[1] / 2 - 0.01, 0.01), anchor="top-left"
                )
                new[root + "/chain"] = sc.add_label(
                    root + "/chain",
                    subtitle,
                    position=(x, offset[1] - tile[1] / 2 + 0.01, 0.01),
                    anchor="bottom-left",
                    font_screen_scale=0.85,
                )
            else:
                corner = (shift[0] + cloud[:, 0].min(), shift[1] + cloud[:, 1].max() + 0.06, 0.0)
                text = f"{title} ({subtitle})" if subtitle else title
                new[root + "/label"] = sc.add_label(root + "/label", text, position=corner, anchor="bottom-left")
        self.handles.replace(new)
        box = np.concatenate([np.atleast_2d(p) for p in shown])
        self.camera.frame(box.min(0), box.max(0), sel.camera)

    def _add_trajectory(
        self,
        new: dict[str, viser.SceneNodeHandle],
        root: str,
        traj: Trajectory,
        pos: tuple[float, ...],
        cell: tuple[np.ndarray, np.ndarray] | None,
    ) -> None:
        """The grippers' paths with their grasp and release marks (inside `cell` when given)."""
        sc = self.scene
        for g in GRIPPERS:
            gt = traj.gripper(g)
            name = f"{root}/traj_{g}"
            segs = warp_grid.polyline_segments(gt.positions)
            if cell is not None:
                segs, _ = warp_grid.clip_segments(segs, segs, *cell)
            new[name] = sc.add_line_segments(name, segs, scene.GRIPPER_RGB[g], thickness=0.003, position=pos)
            closed = gt.closed.astype(int)
            grasp = np.flatnonzero(np.diff(closed) == 1) + 1
            release = np.flatnonzero(np.diff(closed) == -1) + 1
            marks = np.concatenate([gt.positions[grasp], gt.positions[release]])
            if cell is not None:
                keep = _inside_mask(marks, *cell)
                grasp, release = grasp[keep[: len(grasp)]], release[keep[len(grasp) :]]
                marks = marks[keep]
            if len(marks):
                colors = np.concatenate(
                    [
                        scene.solid_colors(len(grasp), scene.EVENT_RGB["grasp"]),
                        scene.solid_colors(len(release), scene.EVENT_RGB["release"]),
                    ]
                )
                new[name + "_events"] = sc.add_point_cloud(
                    name + "_events", marks, colors, point_size=0.02, point_shape="circle", position=pos
                )


def _inside_mask(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.all((points[:, :2] >= lo[:2]) & (points[:, :2] <= hi[:2]), axis=1)


def _inside(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return points[_inside_mask(points, lo, hi)]


def _add_table(sc: viser.SceneApi, name: str, size: tuple[float, float], xy: tuple[float, float]) -> viser.BoxHandle:
    """The table top (z = 0) under a view or a panel: a thin slab just below the rope's resting height."""
    return sc.add_box(
        name,
        scene.TABLE_RGB,
        (size[0], size[1], 0.01),
        position=(xy[0], xy[1], -0.005),
        cast_shadow=False,
        receive_shadow=False,
    )


def write_panel_text(
    gui: Gui,
    library: Library,
    entry: LibraryEntry,
    test: TestScene,
    panels: tuple[Panel, ...],
    costs: dict[str, float] | None,
) -> None:
    """The chain, each warp's cost and fit time, the entry's selection cost and rank; the derived-entry choices."""
    chain = library.chain(entry.id)
    gui.chain.content = "chain: " + " → ".join(chain) + f"  \ntest: {test.label}, {len(test.cloud)} points"
    lines = []
    for v in panels:
        if isinstance(v, JobFailure):
            lines.append(f"- {v.reason}")
        elif v is not None:
            lines.append(f"- {scene.WARP_LABELS[v.method]}: {figures_text(v)}; fit {v.compute_s * 1e3:.0f} ms")
    if costs is not None:
        rank = 1 + sum(c < costs[entry.id] for c in costs.values())
        lines.append(f"- selection cost of {entry.id}: {costs[entry.id]:.4g} (rank {rank} of {len(costs)})")
    gui.cost.content = "\n".join(lines)
    options = (NEAREST, *[e.id for e in library.derived_of(entry.root)])
    if tuple(gui.derived.options) != options:
        gui.derived.options = options
