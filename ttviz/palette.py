"""The colours every view shares (the app and the Rerun recordings), so a cloud is the same colour everywhere."""

from __future__ import annotations

RGB = tuple[int, int, int]
DEMO_RGB: RGB = (235, 120, 20)  # source (demonstration) cloud: orange
TEST_RGB: RGB = (30, 110, 230)  # target (test) cloud: blue
WARPED_RGB: RGB = (150, 60, 200)  # demonstration cloud pushed through the warp: purple
CORR_RGB: RGB = (120, 120, 120)
GRID_RGB: RGB = (90, 90, 90)
ROPE_RGB: RGB = (200, 60, 50)
GRIPPER_RGB: dict[str, RGB] = {"left": (40, 160, 70), "right": (200, 150, 20)}
EVENT_RGB: dict[str, RGB] = {
    "grasp": (20, 170, 60),
    "release": (40, 90, 220),
    "misgrasp": (220, 30, 30),
    "slip": (240, 140, 0),
    "fault": (120, 0, 120),
}
TABLE_RGB: RGB = (228, 224, 214)
TABLE_SIZE = (1.6, 1.6)  # x by y, centred on the world origin, top at z = 0 (`ttviz.sim.config.RopeConfig`)
