"""Scene-node handle sets and the camera, shared by the two views' drawing (viser only, no computation)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import viser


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
    """Aims every client's camera when the layout changes (single view, side by side, rollout)."""

    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        self.layout = ""

    def frame(self, layout: str, distance: float, *, look_at: np.ndarray | None = None) -> None:
        """Point new clients' and every connected client's camera at the scene from the front, above."""
        if layout == self.layout:
            return
        self.layout = layout
        target = np.zeros(3) if look_at is None else look_at
        position = target + distance * np.array([0.0, -1.0, 1.1])
        self.server.initial_camera.position = tuple(position)
        self.server.initial_camera.look_at = tuple(target)
        for client in self.server.get_clients().values():
            client.camera.position = tuple(position)
            client.camera.look_at = tuple(target)
