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

from ttviz import warp_grid
from ttviz.app import scene, timeline
from ttviz.app.gui import Gui
from ttviz.app.handles import Camera, HandleSet
from ttviz.app.scene import CameraPreset
from ttviz.app.state import AppState
from ttviz.trajectory import GRIPPERS

if TYPE_CHECKING:
    from ttviz.app.rollouts import Rollout, TimelineEvent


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
        self._actors: list[_Actors] = []
        self._box: tuple[np.ndarray, np.ndarray] | None = None
        self._event_label: viser.LabelHandle | None = None
        self._current_event: tuple[int, bool] = (-2, False)
        self._lines: tuple[timeline.TimelineLine, ...] = ()
        self._line_frames = np.zeros(0, dtype=np.int64)
        self._speed = 1.0
        self._playable = False  # as the GUI builds the playback controls

    def set_visible(self, visible: bool) -> None:
        self.handles.set_visible(visible)
        for actor in self._actors:
            actor.shown = {}  # both gripper meshes are visible now: the next frame picks one
        if visible and self._event_label is not None:
            self._current_event = (-2, False)  # re-decide the label's visibility

    def update(self, st: AppState, version: int, hide_registration: HandleSet) -> None:
        """Advance playback and draw the current frame (the loop calls this every tick in the rollout view)."""
        with st.lock:
            rollout, rv, frame, playing, speed = st.rollout, st.rollout_version, st.frame, st.playing, st.speed
        camera = st.selection.camera
        if rollout is None:
            if (rv, version) != (self.drawn[0], self._view_version):
                with self.server.atomic():
                    hide_registration.set_visible(False)
                    self.handles.replace({})
                    self._actors, self._event_label, self._box = [], None, None
                self.clear_panel(NO_ROLLOUT)
                self.drawn = (rv, -1)
                self._view_version = version
            return
        now = time.perf_counter()
        if speed != self._speed:  # re-anchor the clock at the current frame
            self._play_clock, self._speed = None, speed
        if playing:
            if self._play_clock is None:
                self._play_clock = now - float(rollout.times[frame] - rollout.times[0]) / speed
            new_frame = scene.frame_at_time(rollout.times, rollout.times[0] + (now - self._play_clock) * speed)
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
                self._build(rollout, camera)
            if built or version != self._view_version:
                hide_registration.set_visible(False)
                self.set_visible(True)
                if self._box is not None:
                    self.camera.frame(*self._box, camera)
            self._show_frame(rollout, frame)
        t1 = time.perf_counter()
        if not built:
            self.frame_draw_ms.append((t1 - t0) * 1e3)
        if playing:
            self._playback.append((t1, frame))
            st.frames_drawn += 1
        self.drawn = (rv, frame)
        self._view_version = version

    def enable_playback(self, has_rollout: bool) -> None:
        """Play, step and the frame slider act on a rollout: enabled while there is one; when it goes (in any
        view), nothing of it stays in the Rollout panel."""
        if has_rollout == self._playable:
            return
        self._playable = has_rollout
        for control in (*self.gui.playback, self.gui.frame):
            control.disabled = not has_rollout
        if not has_rollout:
            self.clear_panel(NO_ROLLOUT)

    def clear_panel(self, verdict: str) -> None:
        """The Rollout panel with nothing of an earlier rollout left in it."""
        self.gui.verdict.content = verdict
        self.gui.frame.value = 0
        self.gui.frame.max = 1
        self.gui.jump.options = (NO_EVENTS,)
        self.gui.jump.value = NO_EVENTS
        self.gui.jump.disabled = True
        self.gui.events.content = ""
        self.gui.outcome.content = ""
        self.gui.diagram.visible = False
        self._lines, self._line_frames = (), np.zeros(0, dtype=np.int64)

    def playback_fps(self) -> float:
        """Frames drawn per second over the last playback (distinct frames shown)."""
        pts = self._playback
        if len(pts) < 2:
            return 0.0
        return (len(pts) - 1) / (pts[-1][0] - pts[0][0])

    def _build(self, rollout: Rollout, camera: CameraPreset) -> None:
        sc = self.server.scene
        new: dict[str, viser.SceneNodeHandle] = {}
        self._actors = [_Actors(sc, new, "/rollout/main", rollout, np.zeros(3))]
        lo, hi = _extent(rollout)
        if rollout.beside is not None:  # the demonstration's execution, to the right of the attempt's
            b_lo, b_hi = _extent(rollout.beside)
            shift = np.array([hi[0] - b_lo[0] + 0.25, (lo[1] + hi[1] - b_lo[1] - b_hi[1]) / 2, 0.0])
            self._actors.append(_Actors(sc, new, "/rollout/beside", rollout.beside, shift))
            for name, text, corner in (("main", "the attempt", lo), ("beside", "the demonstration", b_lo + shift)):
                top = (float(corner[0]), float(max(hi[1], b_hi[1] + shift[1]) + 0.05), 0.0)
                new[f"/rollout/{name}/title"] = sc.add_label(f"/rollout/{name}/title", text, position=top)
            lo, hi = np.minimum(lo, b_lo + shift), np.maximum(hi, b_hi + shift)
        self._box = (lo, hi)
        self.camera.frame(lo, hi, camera)
        for i, ev in enumerate(rollout.events):  # small marks; only the current event is labelled
            name = f"/rollout/event_{i}"
            new[name] = sc.add_point_cloud(
                name,
                _event_position(rollout, ev)[None],
                scene.EVENT_RGB.get(ev.kind, (0, 0, 0)),
                point_size=0.012,
                point_shape="circle",
            )
        if rollout.fault is not None:  # where it happened: the overstretched edge, the vertex off the table
            site = rollout.fault
            nodes = rollout.rope_nodes[site.frame]
            rgb = scene.EVENT_RGB["fault"]
            if len(site.vertices) == 2:
                new["/rollout/fault/edge"] = sc.add_line_segments(
                    "/rollout/fault/edge", nodes[list(site.vertices)][None], rgb, thickness=6.0,
                    thickness_units="screen",
                )  # fmt: skip
            new["/rollout/fault/site"] = sc.add_point_cloud(
                "/rollout/fault/site", site.position[None], rgb, point_size=0.03, point_shape="circle"
            )
            new["/rollout/fault/label"] = sc.add_label(
                "/rollout/fault/label",
                f"{site.kind} at {site.time:.2f} s",
                position=(float(site.position[0]), float(site.position[1]), float(site.position[2]) + 0.04),
            )
        self._event_label = new["/rollout/event_label"] = sc.add_label(
            "/rollout/event_label", "", position=(0.0, 0.0, 0.0), visible=False
        )
        new["/rollout/table"] = sc.add_line_segments(
            "/rollout/table", scene.table_grid_segments(), (200, 200, 200), thickness=1.0, thickness_units="screen"
        )
        self.handles.replace(new)
        n = len(rollout.times)
        self.gui.frame.max = max(n - 1, 1)
        self._current_event = (-2, False)
        self._lines = timeline.timeline(rollout.events)
        self._line_frames = timeline.line_frames(self._lines, rollout.times)
        labels = tuple(line.label(i + 1) for i, line in enumerate(self._lines)) or (NO_EVENTS,)
        self.gui.jump.options = labels
        self.gui.jump.value = labels[0]
        self.gui.jump.disabled = not self._lines
        self.gui.diagram.image = rollout.diagram if rollout.diagram is not None else np.full((8, 8, 3), 255, np.uint8)
        self.gui.diagram.visible = False
        self.gui.verdict.content = (
            f"{rollout.label}  \n{n} frames, {rollout.times[-1] - rollout.times[0]:.1f} s simulated "
            f"in {rollout.wall_s:.1f} s{'; right: the demonstration' if rollout.beside is not None else ''}"
        )

    def _show_frame(self, rollout: Rollout, frame: int) -> None:
        t = float(rollout.times[frame] - rollout.times[0])
        for actor in self._actors:
            actor.show(t)
        if self.gui.frame.value != frame:
            self.gui.frame.value = frame
        current = timeline.current_line(self._line_frames, frame, len(rollout.times))
        last = frame >= len(rollout.times) - 1
        if (current, last) != self._current_event:
            self._current_event = (current, last)
            self._write_timeline(rollout, current, last)

    def _write_timeline(self, rollout: Rollout, current: int, last: bool) -> None:
        """The events list with the current line marked (the list keeps its length: no scroll jump), Jump to event
        following it, its label in the scene; the verdict at the end."""
        lines = [line.label(i + 1).replace(". ", "\\. ", 1) for i, line in enumerate(self._lines)]  # not a list
        if current >= 0:
            lines[current] = f"**▶ {lines[current]}**"
        self.gui.events.content = "  \n".join(lines) or "no events"
        label = self._event_label
        if current >= 0:
            line = self._lines[current]
            ev = rollout.events[line.last]
            p = _event_position(rollout, ev)
            label.text = line.label(current + 1).split(". ", 1)[1]
            label.position = (float(p[0]), float(p[1]), float(p[2]) + 0.03)
            if self.gui.jump.value != self.gui.jump.options[current]:
                self.gui.jump.value = self.gui.jump.options[current]
        if label is not None:
            label.visible = current >= 0
        if last:
            verdict = "**knot** (overhand)" if rollout.knot else "**no knot**"
            self.gui.outcome.content = f"verdict: {verdict}, {rollout.crossings} crossings, status {rollout.status}"
        else:
            self.gui.outcome.content = "verdict: at the last frame"
        self.gui.diagram.visible = last and rollout.diagram is not None


NO_EVENTS = "(no events)"
NO_ROLLOUT = "no rollout yet: press *Execute transfer* or *Replay attempt*"


def _event_position(rollout: Rollout, ev: TimelineEvent) -> np.ndarray:
    """Where an event is marked: its gripper's tool point, a fault's site, else the rope's centre."""
    f = scene.frame_of_event(rollout.times, float(ev.time))
    if ev.gripper in GRIPPERS:
        return np.asarray(rollout.T_world_tool[ev.gripper][f, :3, 3])
    if ev.kind == "fault" and rollout.fault is not None:
        return np.asarray(rollout.fault.position)
    return np.asarray(rollout.rope_nodes[f].mean(0))


def _extent(rollout: Rollout) -> tuple[np.ndarray, np.ndarray]:
    """Box of the rope over the whole rollout (what the camera frames; the grippers come and go above it)."""
    nodes = rollout.rope_nodes.reshape(-1, 3)
    return nodes.min(0), nodes.max(0) + np.array([0.0, 0.0, 0.05])


class _Actors:
    """One rollout's rope (capsules) and grippers (open and closed meshes), shifted by `shift`; `show(t)` moves
    them to the frame at `t` s after the rollout's start, sending only what changed."""

    def __init__(
        self, sc: viser.SceneApi, new: dict[str, viser.SceneNodeHandle], root: str, rollout: Rollout, shift: np.ndarray
    ) -> None:
        self.rollout, self.shift = rollout, shift
        nodes = rollout.rope_nodes[0]
        self.mesh_length = float(np.median(np.linalg.norm(np.diff(nodes, axis=0), axis=1)))
        inst = scene.capsule_instances(nodes + shift, mesh_length=self.mesh_length)
        self.scales = inst.scales
        # No shadows: with software WebGL they cost most of a frame.
        self.rope = new[root + "/rope"] = sc.add_batched_meshes_trimesh(
            root + "/rope",
            scene.capsule_mesh(radius=0.008, length=self.mesh_length),
            inst.wxyzs,
            inst.positions,
            batched_scales=inst.scales,
            lod="off",
            cast_shadow=False,
            receive_shadow=False,
        )
        new[root + "/start"] = sc.add_line_segments(
            root + "/start", warp_grid.polyline_segments(nodes + shift), (180, 180, 180), thickness=0.002
        )
        self.meshes: dict[tuple[str, str], viser.MeshHandle] = {}
        for g in GRIPPERS:
            for kind, opening in (("open", 1.0), ("closed", 0.0)):
                name = f"{root}/{g}_{kind}"
                self.meshes[g, kind] = new[name] = sc.add_mesh_trimesh(
                    name,
                    scene.gripper_mesh(rgb=scene.GRIPPER_RGB[g], opening=opening),
                    cast_shadow=False,
                    receive_shadow=False,
                )
            path = rollout.T_world_tool[g][:, :3, 3] + shift
            new[f"{root}/{g}_path"] = sc.add_line_segments(
                f"{root}/{g}_path", warp_grid.polyline_segments(path), scene.GRIPPER_RGB[g], thickness=0.0015
            )
        self.shown: dict[str, str] = {}  # gripper -> which mesh ("open"/"closed") is visible

    def show(self, t: float) -> None:
        r = self.rollout
        frame = scene.frame_at_time(r.times, float(r.times[0]) + t)
        inst = scene.capsule_instances(r.rope_nodes[frame] + self.shift, mesh_length=self.mesh_length)
        self.rope.batched_positions = inst.positions
        self.rope.batched_wxyzs = inst.wxyzs
        if np.abs(inst.scales - self.scales).max() > 1e-3:
            self.rope.batched_scales = inst.scales
            self.scales = inst.scales
        for g in GRIPPERS:
            wxyz, pos = scene.pose_wxyz_position(r.T_world_tool[g][frame])
            shown = "closed" if r.opening[g][frame] < 0.5 else "open"
            m = self.meshes[g, shown]
            m.wxyz, m.position = wxyz, pos + self.shift
            if self.shown.get(g) != shown:
                m.visible = True
                self.meshes[g, "open" if shown == "closed" else "closed"].visible = False
                self.shown[g] = shown
