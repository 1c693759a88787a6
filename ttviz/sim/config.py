"""Frozen configuration of the rope world (no mujoco import here, so the CLI can build it cheaply).

Defaults: a 1-D flexcomp rod of 31 vertices over 1.0 m, radius 8 mm, mass 0.1 kg, Young's modulus 2e4, edge and
contact solref "0.004 1" (MuJoCo raises time constants below 2 dt to 2 dt), friction 1, self-collision on, dt 5 ms,
discrete integrator, Newton solver. The prototype's rope (SPEC §9) had 51 vertices at dt 2 ms; this one ties the
same knots (the expert, `ttviz demos generate`) at 2.7x the simulated seconds per CPU second (measured at dt 4 ms
with `ttviz bench sim`'s dragging scenario: 51 vertices at 2 ms 3.3, 51 at 4 ms 6.1, 31 at 4 ms 9.1 sim s per CPU
s; the CG solver was slower than Newton here, 6.3). At 5 ms the library's replayed steps cost 0.33-0.42 CPU s
each against 0.43-0.47 at 4 ms, with the same demonstrations tied (README, Design decisions).

grip_force_limit (4 N): a held rope pulled harder than this slides through the fingers at slip_speed
(`RopeWorld._slide`). Chosen between what the expert needs and what tears the rope. With the limit off, the
expert's first 8 demonstrations of `ttviz demos generate --seed 0` pulled at most 2.6 to 9.0 N (peak per
demonstration, while tightening; median pull about 0.1 N) and still tied; a slow two-handed pull apart of this rope
reached 5.8 N at an edge stretch of 1.05 and tore it (stretch 1.3) at about 12 N; a lifted rope pulls about 0.2 N.
With 4 N the expert ties 36 of the 37 candidates the shipped library needed. The table is 1.6 x 1.6 m so that a rope
dragged towards a long edge stays on it (initial ropes are drawn inside 1.6 x 1.2 m,
`ttviz.expert.generate.INITIAL_AREA`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ttviz.errors import InvalidInputError


@dataclass(frozen=True)
class RopeConfig:
    """Rope, table, grippers, execution limits, fault thresholds and observation settings.

    Lengths in metres, times in seconds, speeds in m/s and rad/s. The table top is the plane z = table_height;
    the table spans table_size (x, y) centred on the world origin.
    """

    # Rope (flexcomp dim 1).
    n_vertices: int = 31
    length: float = 1.0
    radius: float = 0.008
    mass: float = 0.1
    young: float = 2e4
    poisson: float = 0.3
    damping: float = 0.005
    edge_solref: tuple[float, float] = (0.004, 1.0)
    contact_solref: tuple[float, float] = (0.004, 1.0)
    friction: float = 1.0
    selfcollide: bool = True
    # Physics.
    timestep: float = 0.005
    solver: Literal["Newton", "CG"] = "Newton"
    # Table.
    table_size: tuple[float, float] = (1.6, 1.6)
    table_height: float = 0.0
    # Grippers and execution.
    max_speed: float = 0.5
    max_angular_speed: float = 3.0
    free_speed: float = 6.0  # a gripper holding nothing: it cannot touch the rope, so only time is at stake
    free_angular_speed: float = 36.0
    grip_force_limit: float = 4.0  # N: a held rope pulled harder than this slides through the fingers
    slip_speed: float = 1.0  # m/s: how fast it slides then (above any pull-apart of two grippers at max_speed)
    grasp_timeconst: float = 0.004  # raised to 2 * timestep if smaller (MuJoCo's minimum)
    grasp_reach_approach: float = 0.03  # |z_tool| of rope allowed for a grasp
    grasp_reach_lateral: float = 0.01  # |y_tool| of rope allowed for a grasp
    park_height: float = 0.35  # above the table, beyond its x edges: out of the way and out of the camera
    workspace_margin: float = 0.4  # allowed tool positions: table footprint grown by this much
    workspace_top: float = 1.0  # highest allowed tool position above the table
    # Settling.
    settle_tol: float = 1e-3
    settle_window: float = 0.1
    settle_max_time: float = 5.0
    # Faults and slips (checked every fault_check_steps physics steps).
    fault_check_steps: int = 5
    max_stretch: float = 1.3  # longest edge / rest edge
    off_table_drop: float = 0.1  # a vertex this far below the table top means the rope fell off
    # Observation.
    voxel_size: float = 0.025
    max_points: int = 150
    surface_noise: float = 0.002
    surface_samples: int = 3000
    depth_noise: float = 0.002
    camera_height: float = 1.5  # above the table; raised if the table would not fit in view
    camera_fovy: float = 45.0
    camera_width: int = 480
    camera_height_px: int = 360

    def __post_init__(self) -> None:
        if self.n_vertices < 3:
            raise InvalidInputError(f"n_vertices: expected >= 3, got {self.n_vertices}")
        positive = (
            "length radius mass young timestep max_speed max_angular_speed free_speed free_angular_speed "
            "slip_speed grasp_timeconst grasp_reach_approach grasp_reach_lateral settle_tol settle_window "
            "settle_max_time voxel_size camera_height camera_fovy"
        ).split()
        for name in positive:
            value = getattr(self, name)
            if not (value > 0 and value < float("inf")):
                raise InvalidInputError(f"{name}: expected a positive finite value, got {value}")
        if not self.grip_force_limit > 0:  # inf: grasps never slip
            raise InvalidInputError(f"grip_force_limit: expected a positive force or inf, got {self.grip_force_limit}")
        if self.solver not in ("Newton", "CG"):
            raise InvalidInputError(f'solver: expected "Newton" or "CG", got {self.solver!r}')
        if self.max_stretch <= 1.0:
            raise InvalidInputError(f"max_stretch: expected > 1, got {self.max_stretch}")
        if min(self.table_size) <= 0:
            raise InvalidInputError(f"table_size: expected positive (x, y) extents, got {self.table_size}")
        if self.max_points < 1 or self.surface_samples < 1 or self.fault_check_steps < 1:
            raise InvalidInputError("max_points, surface_samples, fault_check_steps: expected >= 1")
        if self.surface_noise < 0 or self.depth_noise < 0:
            raise InvalidInputError("surface_noise, depth_noise: expected >= 0")

    @property
    def segment_length(self) -> float:
        """Rest length of one rope edge."""
        return self.length / (self.n_vertices - 1)
