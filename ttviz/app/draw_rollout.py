"""Drawing the rollout view: the rope as capsules, both grippers (open and closed meshes), paths, grasp events,
and real-time playback of the recorded frames.

A rollout is built once (`_build`); each frame then only moves the capsules and grippers (`_show_frame`), sending
to the browser only what changed: every property update costs it a re-render of that node.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np
import viser

from ttviz.app import scene
from ttviz.app.gui import Gui
from ttviz.app.handles import Camera, HandleSet
from ttviz.app.state import AppState
from ttviz.trajectory import GRIPPERS

if TYPE_CHECKING:
    from ttviz.app.compute import Rollout


class RolloutDrawing:
    """The rollout view and its playback clock. drawn: (rollout version, frame) last drawn."""

    def __init__(self, server: viser.ViserServer, camera: Camera, gui: Gui) -> None:
        self.server = server
        self.camera = camera
        self.gui = gui
        self.handles = HandleSet()
        self.drawn = (-1, -1)
        self.frame_draw_ms: list[float] = []  # viser time of every frame update (scene builds excluded)
        self._playback: list[tuple[float, int]] = []  # (wall time, frame) of every frame drawn while playing
        self._play_clock: float | None = None
        self._view_version = -1
        self._gripper_shown: dict[str, str] = {}  # gripper -> which mesh ("open"/"closed") is visible
        self._rope_scales = np.zeros((0, 3))
        self._mesh_length = 0.0
        self._rope: viser.BatchedGlbHandle | None = None

    def set_visible(self, visible: bool) -> None:
        self.handles.set_visible(visible)
        self._gripper_shown = {}  # both gripper meshes are visible now: the next frame picks one

    def update(self, st: AppState, version: int, hide_registration: HandleSet) -> None:
        """Advance playback and draw the current frame (the loop calls this every tick in the rollout view)."""
        with st.lock:
            rollout, rv, frame, playing = st.rollout, st.rollout_version, st.frame, st.playing
        if rollout is None:
            if version != self._view_version:
                with self.server.atomic():
                    hide_registration.set_visible(False)
                    self.set_visible(True)
                self.gui.verdict.content = "no rollout yet: press *Execute transfer*"
                self._view_version = version
            return
        now = time.perf_counter()
        if playing:
            if self._play_clock is None:
                self._play_clock = now - float(rollout.times[frame] - rollout.times[0]) / st.speed
            new_frame = scene.frame_at_time(rollout.times, rollout.times[0] + (now - self._play_clock) * st.speed)
            with st.lock:
                st.frame = new_frame
                if new_frame >= len(rollout.times) - 1:
                    st.playing = False
            frame = new_frame
        else:
            self._play_clock = None
        if (rv, frame) == self.drawn and version == self._view_version:
            return
        t0 = time.perf_counter()
        built = rv != self.drawn[0]
        with self.server.atomic():
            if built:
                self._build(rollout)
            if built or version != self._view_version:
                hide_registration.set_visible(False)
                self.set_visible(True)
            self._show_frame(rollout, frame)
        t1 = time.perf_counter()
        if not built:
            self.frame_draw_ms.append((t1 - t0) * 1e3)
        if playing:
            self._playback.append((t1, frame))
            st.frames_drawn += 1
        self.drawn = (rv, frame)
        self._view_version = version

    def playback_fps(self) -> float:
        """Frames drawn per second over the last playback (distinct frames shown)."""
        pts = self._playback
        if len(pts) < 2:
            return 0.0
        return (len(pts) - 1) / (pts[-1][0] - pts[0][0])

    def _build(self, rollout: Rollout) -> None:
        sc = self.server.scene
        new: dict[str, viser.SceneNodeHandle] = {}
        self.camera.frame("rollout", 0.7)
        nodes = rollout.rope_nodes[0]
        self._mesh_length = float(np.median(np.linalg.norm(np.diff(nodes, axis=0), axis=1)))
        inst = scene.capsule_instances(nodes, mesh_length=self._mesh_length)
        self._rope_scales = inst.scales
        # No shadows: with software WebGL they cost most of a frame.
        self._rope = new["/rollout/rope"] = sc.add_batched_meshes_trimesh(
            "/rollout/rope",
            scene.capsule_mesh(radius=0.008, length=self._mesh_length),
            inst.wxyzs,
            inst.positions,
            batched_scales=inst.scales,
            lod="off",
            cast_shadow=False,
            receive_shadow=False,
        )
        new["/rollout/start"] = sc.add_line_segments(
            "/rollout/start", scene.polyline_segments(nodes), (180, 180, 180), thickness=0.002
        )
        for g in GRIPPERS:
            for kind, opening in (("open", 1.0), ("closed", 0.0)):
                name = f"/rollout/{g}_{kind}"
                new[name] = sc.add_mesh_trimesh(
                    name,
                    scene.gripper_mesh(rgb=scene.GRIPPER_RGB[g], opening=opening),
                    cast_shadow=False,
                    receive_shadow=False,
                )
            path = rollout.T_world_tool[g][:, :3, 3]
            new[f"/rollout/{g}_path"] = sc.add_line_segments(
                f"/rollout/{g}_path", scene.polyline_segments(path), scene.GRIPPER_RGB[g], thickness=0.0015
            )
        for i, ev in enumerate(rollout.events):
            f = scene.frame_at_time(rollout.times, float(ev.time))
            p = rollout.T_world_tool[ev.gripper][f, :3, 3]
            name = f"/rollout/event_{i}"
            new[name] = sc.add_point_cloud(
                name, p[None], scene.EVENT_RGB.get(ev.kind, (0, 0, 0)), point_size=0.015, point_shape="circle"
            )
            new[name + "_label"] = sc.add_label(
                name + "_label",
                f"{ev.kind} ({ev.gripper}) t={ev.time:.1f}s",
                position=(float(p[0]), float(p[1]), float(p[2]) + 0.03),
            )
        new["/rollout/table"] = sc.add_line_segments(
            "/rollout/table", scene.table_grid_segments(), (200, 200, 200), thickness=1.0, thickness_units="screen"
        )
        self.handles.replace(new)
        n = len(rollout.times)
        self.gui.frame.max = max(n - 1, 1)
        verdict = "**knot** (overhand)" if rollout.knot else "**no knot**"
        ev = ", ".join(f"{e.kind} {e.gripper} {e.time:.1f} s" for e in rollout.events) or "none"
        self.gui.verdict.content = (
            f"{rollout.label}  \nverdict: {verdict}, {rollout.crossings} crossings, status {rollout.status}  \n"
            f"events: {ev}  \n{n} frames, {rollout.times[-1] - rollout.times[0]:.1f} s simulated "
            f"in {rollout.wall_s:.1f} s"
        )

    def _show_frame(self, rollout: Rollout, frame: int) -> None:
        h = self.handles
        inst = scene.capsule_instances(rollout.rope_nodes[frame], mesh_length=self._mesh_length)
        rope = self._rope
        if rope is None:
            return
        rope.batched_positions = inst.positions
        rope.batched_wxyzs = inst.wxyzs
        if np.abs(inst.scales - self._rope_scales).max() > 1e-3:
            rope.batched_scales = inst.scales
            self._rope_scales = inst.scales
        for g in GRIPPERS:
            wxyz, pos = scene.pose_wxyz_position(rollout.T_world_tool[g][frame])
            shown = "closed" if rollout.opening[g][frame] < 0.5 else "open"
            m = h[f"/rollout/{g}_{shown}"]
            m.wxyz, m.position = wxyz, pos
            if self._gripper_shown.get(g) != shown:
                m.visible = True
                h[f"/rollout/{g}_{'open' if shown == 'closed' else 'closed'}"].visible = False
                self._gripper_shown[g] = shown
        if self.gui.frame.value != frame:
            self.gui.frame.value = frame
