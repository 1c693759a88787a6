"""The MuJoCo rope world (SPEC §4, §8): `RopeWorld`, its `RopeConfig` and result types.

Importing this package imports mujoco (with MUJOCO_GL defaulting to egl); `ttviz.sim.config` alone does not.
"""

from ttviz.sim.config import RopeConfig
from ttviz.sim.types import (
    FAULT_KINDS,
    ExecutionResult,
    FaultKind,
    Frames,
    GraspEvent,
    SettleResult,
    SimFault,
    SimState,
    SlipEvent,
)
from ttviz.sim.world import RopeWorld

__all__ = [
    "FAULT_KINDS",
    "ExecutionResult",
    "FaultKind",
    "Frames",
    "GraspEvent",
    "RopeConfig",
    "RopeWorld",
    "SettleResult",
    "SimFault",
    "SimState",
    "SlipEvent",
]
