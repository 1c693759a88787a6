"""MJCF of the rope world: table, 1-D flexcomp rope, two visual mocap grippers, pre-declared grasp equalities.

Equalities cannot be added at run time in MuJoCo, so each gripper owns two `connect` equalities (inactive,
placeholder target "rope_0") that the world retargets to the grasped vertices (SPEC §8).
"""

from __future__ import annotations

import copy
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

from ttviz.assets import gripper_xml
from ttviz.sim.config import RopeConfig
from ttviz.trajectory import GRIPPERS

ROPE = "rope"
CAMERA = "overhead"
GRASP_EQ_PER_GRIPPER = 2


@dataclass(frozen=True)
class GripperGeometry:
    """From assets/gripper/gripper.xml: finger length (palm to tip) and the fingertip gap when fully open."""

    finger_length: float
    max_gap: float


def _fmt(*values: float) -> str:
    return " ".join(f"{v:.9g}" for v in values)


def _load_gripper() -> tuple[ET.Element, GripperGeometry]:
    root = ET.parse(gripper_xml()).getroot()
    numeric = {n.get("name"): float(n.get("data", "nan")) for n in root.iter("numeric")}
    return root.find("worldbody"), GripperGeometry(numeric["finger_length"], numeric["max_gap"])


def grasp_eq_names(gripper: str) -> list[str]:
    return [f"{gripper}_grasp{k}" for k in range(GRASP_EQ_PER_GRIPPER)]


def build_mjcf(config: RopeConfig) -> tuple[str, GripperGeometry]:
    """The world's MJCF text and the gripper geometry it was built with."""
    gripper_bodies, geometry = _load_gripper()
    c = config
    top = c.table_height
    grasp_tc = max(c.grasp_timeconst, 2.0 * c.timestep)
    root = ET.Element("mujoco", model="ttviz_rope_world")
    ET.SubElement(root, "compiler", autolimits="true")
    ET.SubElement(root, "option", timestep=_fmt(c.timestep), integrator="discrete", solver=c.solver)
    visual = ET.SubElement(root, "visual")
    ET.SubElement(visual, "global", offwidth=str(max(c.camera_width, 640)), offheight=str(max(c.camera_height_px, 480)))
    ET.SubElement(visual, "map", znear="0.01", zfar="20")
    asset = ET.SubElement(root, "asset")
    ET.SubElement(asset, "texture", name="grid", type="2d", builtin="checker", width="256", height="256",
                  rgb1="0.82 0.78 0.70", rgb2="0.76 0.72 0.64")  # fmt: skip
    ET.SubElement(asset, "material", name="table", texture="grid", texrepeat="8 6")
    world = ET.SubElement(root, "worldbody")
    ET.SubElement(world, "light", pos=_fmt(0, 0, top + 2.5), dir="0 0 -1", diffuse="0.8 0.8 0.8")
    half_x, half_y = c.table_size[0] / 2, c.table_size[1] / 2
    ET.SubElement(world, "geom", name="table", type="box", size=_fmt(half_x, half_y, 0.025),
                  pos=_fmt(0, 0, top - 0.025), material="table", friction=_fmt(c.friction, 0.005, 0.0001))  # fmt: skip
    # The overhead camera is raised if needed so the whole table top stays in view.
    tan_half = math.tan(math.radians(c.camera_fovy) / 2)
    needed = max(half_y, half_x * c.camera_height_px / c.camera_width) / tan_half
    ET.SubElement(world, "camera", name=CAMERA, pos=_fmt(0, 0, top + max(c.camera_height, needed)),
                  xyaxes="1 0 0 0 1 0", fovy=_fmt(c.camera_fovy))  # fmt: skip
    flex = ET.SubElement(world, "flexcomp", name=ROPE, type="grid", dim="1", count=f"{c.n_vertices} 1 1",
                         spacing=_fmt(c.segment_length, 1, 1), pos=_fmt(0, 0, top + c.radius),
                         radius=_fmt(c.radius), mass=_fmt(c.mass), rgba="0.15 0.35 0.85 1")  # fmt: skip
    ET.SubElement(flex, "edge", equality="true", solref=_fmt(*c.edge_solref))
    ET.SubElement(flex, "elasticity", young=_fmt(c.young), poisson=_fmt(c.poisson), damping=_fmt(c.damping))
    ET.SubElement(flex, "contact", selfcollide="auto" if c.selfcollide else "none", solref=_fmt(*c.contact_solref),
                  friction=_fmt(c.friction, 0.005, 0.0001))  # fmt: skip
    for name in GRIPPERS:
        for body in gripper_bodies.findall("body"):
            clone = copy.deepcopy(body)
            clone.set("name", f"{name}_{body.get('name')}")
            clone.set("mocap", "true")
            for geom in clone.iter("geom"):
                if geom.get("name"):
                    geom.set("name", f"{name}_{geom.get('name')}")
                geom.set("contype", "0")
                geom.set("conaffinity", "0")
            world.append(clone)
    equality = ET.SubElement(root, "equality")
    for name in GRIPPERS:
        for eq_name in grasp_eq_names(name):
            ET.SubElement(equality, "connect", name=eq_name, body1=f"{name}_tool", body2=f"{ROPE}_0", anchor="0 0 0",
                          active="false", solref=_fmt(grasp_tc, 1.0))  # fmt: skip
    return ET.tostring(root, encoding="unicode"), geometry
