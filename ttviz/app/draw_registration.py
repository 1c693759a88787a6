"""Drawing the registration view: clouds, warped grids, correspondences, trajectories and the panel texts.

Alone, one warp is drawn in world coordinates with the demonstration cloud beside the test cloud; side by side,
the four panels of Fig. 4 ((a) the demonstration, (b)-(d) the three warps) and (e) the rope-aware warp, three to
a row, each centred on its own cloud on its own piece of table, clipped to it and captioned inside it
(`ttviz.app.panels` lays them out).
"""

from __future__ import annotations

import string
from typing import TYPE_CHECKING

import numpy as np
import viser

from ttviz import warp_grid
from ttviz.app import scene
from ttviz.app.compute import figures_text
from ttviz.app.gui import NEAREST, Gui
from ttviz.app.handles import Camera, HandleSet
from ttviz.app.panels import Cell, clip_to_cell, panel_grid, points_in_cell
from ttviz.app.plan import Panel, methods
from ttviz.app.state import JobFailure, Selection
from ttviz.trajectory import GRIPPERS

if TYPE_CHECKING:
    from ttviz.app.compute import WarpView
    from ttviz.app.scenes import TestScene
    from ttviz.library import Library, LibraryEntry
    from ttviz.trajectory import Trajectory

LETTERS = {"demo": "(a)", "tps_rpm": "(b)", "known": "(c)", "bootstrapped": "(d)", "rope": "(e)"}
# Every glyph Fig. 4's titles and captions use (ids, figures, separators). viser rasterises label glyphs into an
# atlas per font size, within a few ms a frame, and shows a size's new text only once all its glyphs are in: the
# panels' scene-sized labels have an atlas of their own, so on their first draw (software WebGL, a loaded
# machine) they stayed blank for up to a minute, but for the one title migrating from the single view's atlas.
FIG4_GLYPHS = string.ascii_letters + string.digits + "()+-.,:;_/'≤×·→"


class RegistrationDrawing:
    def __init__(self, server: viser.ViserServer, camera: Camera) -> None:
        self.scene = server.scene
        self.camera = camera
        self.handles = HandleSet()
        # Hidden: every client fills that atlas from when it connects, before Fig. 4 is asked for.
        self.glyphs = self.scene.add_label(
            "/fig4_glyphs", FIG4_GLYPHS, visible=False, font_size_mode="scene", font_scene_height=0.01
        )

    def draw(self, sel: Selection, entry: LibraryEntry, test: TestScene, panels: tuple[Panel, ...]) -> None:
        """Rebuild the view (call inside `server.atomic()`)."""
        if sel.side_by_side:
            new, (lo, hi) = self._draw_panels(sel, entry, test, panels)
        else:
            new, (lo, hi) = self._draw_one(sel, entry, test, panels[0])
        self.handles.replace(new)
        self.camera.frame(lo, hi, sel.camera)

    def _draw_one(
        self, sel: Selection, entry: LibraryEntry, test: TestScene, view: Panel
    ) -> tuple[dict[str, viser.SceneNodeHandle], tuple[np.ndarray, np.ndarray]]:
        """One warp in world coordinates, the demonstration cloud beside the test cloud, titled above them."""
        sc = self.scene
        (name,) = methods(sel)
        root = f"/reg/{name}"
        new: dict[str, viser.SceneNodeHandle] = {"/reg/table": _add_table(sc, "/reg/table", scene.TABLE_SIZE, (0, 0))}
        shown = [entry.cloud, test.cloud]
        title, subtitle = _title(name, view, entry, letter=""), _subtitle(name, view, entry)
        new[root + "/test"] = sc.add_point_cloud(root + "/test", test.cloud, scene.TEST_RGB, point_size=0.008)
        if view is not None and not isinstance(view, JobFailure):
            shown += [view.warped_cloud, view.grid_segments.reshape(-1, 3)]
            self._add_warp(new, root, sel, view, origin=np.zeros(3), clip=None)
            new[root + "/source"] = sc.add_point_cloud(
                root + "/source", view.source_cloud, scene.DEMO_RGB, point_size=0.007
            )
        cloud = test.cloud
        corner = (cloud[:, 0].min(), cloud[:, 1].max() + 0.06, 0.0)
        text = f"{title} ({subtitle})" if subtitle else title
        new[root + "/label"] = sc.add_label(root + "/label", text, position=corner, anchor="bottom-left")
        box = np.concatenate([np.atleast_2d(p) for p in shown])
        return new, (box.min(0), box.max(0))

    def _draw_panels(
        self, sel: Selection, entry: LibraryEntry, test: TestScene, panels: tuple[Panel, ...]
    ) -> tuple[dict[str, viser.SceneNodeHandle], tuple[np.ndarray, np.ndarray]]:
        """Fig. 4 side by side: (a) the demonstration, (b)-(e) the warps, each on its own piece of table with its
        content clipped to it as the camera sees it, titled at its top-left and captioned at its bottom-left."""
        sc = self.scene
        new: dict[str, viser.SceneNodeHandle] = {}
        named: list[tuple[str, Panel]] = [("demo", None), *zip(methods(sel), panels, strict=True)]
        extent = np.maximum(np.ptp(test.cloud, axis=0), np.ptp(entry.cloud, axis=0))
        layout = panel_grid(
            (float(extent[0]), float(extent[1])),
            tuple(_title(name, view, entry, letter=LETTERS[name]) for name, view in named),
            tuple(_subtitle(name, view, entry) for name, view in named),
        )
        lo, hi = layout.box
        eye = self.camera.eye(lo, hi, sel.camera)
        for i, (name, view) in enumerate(named):
            root, cell = f"/reg/{name}", layout.cells[i]
            cloud = entry.cloud if name == "demo" else test.cloud
            # The panel's content is drawn in its own frame, centred on its cloud, at its place in the grid.
            origin = layout.content[i] - [*(cloud.min(0) + cloud.max(0))[:2] / 2, 0.0]
            clip = (cell, eye)
            centre = ((cell.lo[0] + cell.hi[0]) / 2, (cell.lo[1] + cell.hi[1]) / 2)
            size = (cell.hi[0] - cell.lo[0], cell.hi[1] - cell.lo[1])
            new[root + "/table"] = _add_table(sc, root + "/table", size, centre)
            pos = tuple(origin)
            if name == "demo":
                new[root + "/cloud"] = sc.add_point_cloud(
                    root + "/cloud", _clip_points(entry.cloud, origin, clip), scene.DEMO_RGB, point_size=0.008,
                    position=pos,
                )  # fmt: skip
                segs = warp_grid.grid_around(entry.cloud).segments()
                cut = clip_to_cell(segs + origin, cell, eye=eye)
                new[root + "/grid"] = sc.add_line_segments(
                    root + "/grid", cut.segments - origin, scene.GRID_RGB, thickness=0.0015, position=pos
                )
                self._add_trajectory(new, root, entry.trajectory, origin, clip)
            else:
                new[root + "/test"] = sc.add_point_cloud(
                    root + "/test", _clip_points(test.cloud, origin, clip), scene.TEST_RGB, point_size=0.008,
                    position=pos,
                )  # fmt: skip
                if view is not None and not isinstance(view, JobFailure):
                    self._add_warp(new, root, sel, view, origin=origin, clip=clip)
            for part, lines, at, anchor in (
                ("label", layout.titles[i], layout.title_at[i], "top-left"),
                ("chain", layout.captions[i], layout.caption_at[i], "bottom-left"),
            ):
                new[f"{root}/{part}"] = sc.add_label(
                    f"{root}/{part}", "\n".join(lines), position=tuple(at), anchor=anchor,  # type: ignore[arg-type]
                    font_size_mode="scene", font_scene_height=layout.font_height,
                )  # fmt: skip
        return new, (lo, hi)

    def _add_warp(
        self,
        new: dict[str, viser.SceneNodeHandle],
        root: str,
        sel: Selection,
        view: WarpView,
        *,
        origin: np.ndarray,
        clip: Clip | None,
    ) -> None:
        """A fit's warped cloud, its grid coloured by stretch, its warped trajectory and its correspondences (side
        by side from the warped cloud, alone from the source cloud), drawn at `origin`, clipped by `clip`."""
        sc = self.scene
        pos = tuple(origin)
        new[root + "/warped"] = sc.add_point_cloud(
            root + "/warped", _clip_points(view.warped_cloud, origin, clip), scene.WARPED_RGB, point_size=0.007,
            position=pos,
        )  # fmt: skip
        segs, colors = view.grid_segments, view.grid_colors
        if clip is not None:
            cut = clip_to_cell(segs + origin, clip[0], eye=clip[1])
            segs, colors = cut.segments - origin, colors[cut.source]
        new[root + "/grid"] = sc.add_line_segments(root + "/grid", segs, colors, thickness=0.0015, position=pos)
        self._add_trajectory(new, root, view.trajectory, origin, clip)
        if sel.show_corr:
            lines = scene.select_correspondences(
                view.source_cloud if clip is None else view.warped_cloud,
                view.corr_targets,
                view.corr,
                threshold=sel.corr_threshold,
            )
            segs = lines.segments
            if clip is not None:
                segs = clip_to_cell(segs + origin, clip[0], eye=clip[1]).segments - origin
            if len(segs):
                new[root + "/corr"] = sc.add_line_segments(
                    root + "/corr", segs, scene.CORR_RGB, thickness=0.001, position=pos
                )

    def _add_trajectory(
        self,
        new: dict[str, viser.SceneNodeHandle],
        root: str,
        traj: Trajectory,
        origin: np.ndarray,
        clip: Clip | None,
    ) -> None:
        """The grippers' paths with their grasp and release marks, drawn at `origin`, clipped by `clip`."""
        sc = self.scene
        pos = tuple(origin)
        for g in GRIPPERS:
            gt = traj.gripper(g)
            name = f"{root}/traj_{g}"
            segs = warp_grid.polyline_segments(gt.positions)
            if clip is not None:
                segs = clip_to_cell(segs + origin, clip[0], eye=clip[1]).segments - origin
            new[name] = sc.add_line_segments(name, segs, scene.GRIPPER_RGB[g], thickness=0.003, position=pos)
            closed = gt.closed.astype(int)
            grasp = np.flatnonzero(np.diff(closed) == 1) + 1
            release = np.flatnonzero(np.diff(closed) == -1) + 1
            marks = np.concatenate([gt.positions[grasp], gt.positions[release]])
            if clip is not None:
                keep = points_in_cell(marks + origin, clip[0], eye=clip[1])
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


Clip = tuple[Cell, "np.ndarray | None"]  # a panel's cell and the camera's eye it is seen from


def _clip_points(points: np.ndarray, origin: np.ndarray, clip: Clip | None) -> np.ndarray:
    """The (N, 3) points (drawn at `origin`) seen inside the clip's cell."""
    return points if clip is None else points[points_in_cell(points + origin, clip[0], eye=clip[1])]


def _title(name: str, view: Panel, entry: LibraryEntry, *, letter: str) -> str:
    """A panel's title: its letter, what it shows, and a fit's figures (cost, stretch, grasp offset)."""
    if name == "demo":
        return f"{letter} demonstration"
    title = f"{letter} {scene.WARP_LABELS[name]}".strip()  # type: ignore[index]
    return f"{title} · {figures_text(view)}" if view is not None and not isinstance(view, JobFailure) else title


def _subtitle(name: str, view: Panel, entry: LibraryEntry) -> str:
    """A panel's caption: the demonstration's state, a fit's chain of states, or why there is no fit."""
    if name == "demo":
        return f"state {entry.id}"
    if isinstance(view, JobFailure):
        return view.reason
    if view is None:
        return ""
    text = " → ".join(view.chain) + " → test"
    return text + " (derived state made in simulation)" if view.chain[-1].endswith("+halfway") else text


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
        gui.derived.options = options  # the loop enables it when there is a derived entry to choose
