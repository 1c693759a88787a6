"""Scene-node handle sets and the camera, shared by the two views' drawing (viser only, no computation)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Literal

import numpy as np
import viser

from ttviz.app import scene
from ttviz.app.scene import CameraPreset


class HandleSet:
    """The scene nodes one view owns, by name: replaced as a whole when the view is rebuilt."""

    def __init__(self) -> None:
        self.nodes: dict[str, viser.SceneNodeHandle] = {}

    def __getitem__(self, name: str) -> viser.SceneNodeHandle:
        return self.nodes[name]

    def __contains__(self, name: object) -> bool:
        return name in self.nodes

    def __iter__(self) -> Iterator[str]:
        return iter(self.nodes)

    def replace(self, new: dict[str, viser.SceneNodeHandle]) -> None:
        """Remove the nodes `new` does not re-use; keep `new`."""
        for name, handle in self.nodes.items():
            if name not in new:
                handle.remove()
        self.nodes = dict(new)

    def set_visible(self, visible: bool) -> None:
        for handle in self.nodes.values():
            handle.visible = visible


class Camera:
    """Frames every client's camera on what a view shows, from a preset (top, side; free leaves it alone).

    A view calls `frame` on every draw with the box it shows; the camera moves only when the box or the preset
    changed, so a user's own orbiting is kept while nothing new is shown. A client that connects later is framed
    on the current box once its camera (image size) is known.
    """

    PANEL_PX = 340  # the control panel's width: it covers the right of the canvas

    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        self.shown: tuple[object, ...] = ()
        self._box: tuple[np.ndarray, np.ndarray, CameraPreset] | None = None
        server.initial_camera.up = (0.0, 0.0, 1.0)
        server.on_client_connect(self._on_connect)

    def frame(self, lo: np.ndarray, hi: np.ndarray, preset: CameraPreset) -> None:
        key = (tuple(np.round(lo, 2)), tuple(np.round(hi, 2)), preset)
        if preset == "free" or key == self.shown:
            return
        self.shown = key
        self._box = (np.asarray(lo), np.asarray(hi), preset)
        default = scene.camera_framing(lo, hi, preset, fov=np.deg2rad(50), aspect=1400 / 900, covered=0.24)
        self.server.initial_camera.position = tuple(default.position)
        self.server.initial_camera.look_at = tuple(default.look_at)
        for client in self.server.get_clients().values():
            self._aim(client)

    def _on_connect(self, client: viser.ClientHandle) -> None:
        for _ in range(100):  # the client reports its camera (and image size) shortly after connecting
            if client.camera.update_timestamp != 0.0:
                self._aim(client)
                return
            time.sleep(0.05)

    def eye(self, lo: np.ndarray, hi: np.ndarray, preset: CameraPreset) -> np.ndarray | None:
        """Where a camera framing [lo, hi] from `preset` will be (the first client's; free: where it is now), to
        clip what it shows; None when no client is known (a free camera)."""
        clients = [c for c in self.server.get_clients().values() if c.camera.update_timestamp != 0.0]
        if preset == "free":
            return np.asarray(clients[0].camera.position) if clients else None
        if clients:
            return self._pose(clients[0], lo, hi, preset).position
        return scene.camera_framing(lo, hi, preset, fov=np.deg2rad(50), aspect=1400 / 900, covered=0.24).position

    def _pose(
        self, client: viser.ClientHandle, lo: np.ndarray, hi: np.ndarray, preset: Literal["top", "side"]
    ) -> scene.CameraPose:
        cam = client.camera
        width = int(cam.image_width or 0)
        covered = min(self.PANEL_PX / width, 0.5) if width else 0.24
        return scene.camera_framing(lo, hi, preset, fov=float(cam.fov), aspect=float(cam.aspect), covered=covered)

    def _aim(self, client: viser.ClientHandle) -> None:
        if self._box is None or client.camera.update_timestamp == 0.0:
            return
        lo, hi, preset = self._box
        if preset == "free":
            return
        cam = client.camera
        pose = self._pose(client, lo, hi, preset)
        with client.atomic():
            cam.up_direction = (0.0, 0.0, 1.0)
            cam.position = tuple(pose.position)  # moves look_at along; then look_at turns the camera
            cam.look_at = tuple(pose.look_at)
