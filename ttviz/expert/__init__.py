"""A scripted overhand-knot expert that reads the privileged rope state (SPEC §9), and the demonstrations it makes.

The expert ties the knot in three steps, each one library entry:

1. loop: pin the rope at 20 % of its length (left gripper), take the working end (right gripper), straighten the
   working part by dragging the end away from the pin, sweep the end low round a wide arc in the rope's own frame
   (origin at the pin, axis pin -> end), cross over the standing part, lay it down, and pull the tail until the
   loop (the rope between the two passes of the crossing) is about 25 cm long.
2. tuck: lift the loop strand just past the crossing (left) to open a tunnel, slide the tail end at table height
   under it through the loop (right) and lay it down beyond the loop's far side.
3. tighten: take both ends, lift them 3 cm and pull them radially apart from the knot until they are 0.9 L apart.

Grasp points are arc-length fractions and waypoints are placed in the rope's frame, so the script adapts to the
rope's shape, position and orientation. Inside a step the expert executes short segments and reads the state
between them (feedback); the step's stored trajectory is the concatenation of what it executed. Each step follows
the protocol shared with `ttviz demos verify` and the engine: `move_grippers_away(); cloud = observe(rng);
execute(...); settle()`.

The package, in the order a reader meets it: `plan` (settings, the rope's geometry, the loop plan decided once
from the initial rope), `segments` (executing short segments with feedback), `steps` (the three steps, sharing
one `StepContext`, and running them: `tie_overhand`, `replay`), `generate` (the demonstrations' initial ropes,
library generation and verification).
"""

from ttviz.expert.generate import (
    INITIAL_KINDS,
    Candidate,
    DemoCheck,
    GenerationReport,
    InitialKind,
    generate_library,
    initial_rope,
    make_candidate,
    verify_library,
    with_original_counts,
)
from ttviz.expert.plan import (
    N_STEPS,
    STEP_NAMES,
    ExpertFailure,
    ExpertSettings,
    LoopPlan,
    XYCrossing,
    plan_loop,
    tangent_at,
    tool_down,
    xy_crossings,
)
from ttviz.expert.steps import DemoReplay, ExpertRun, ExpertStep, StepContext, replay, tie_overhand

__all__ = [
    "INITIAL_KINDS",
    "N_STEPS",
    "STEP_NAMES",
    "Candidate",
    "DemoCheck",
    "DemoReplay",
    "ExpertFailure",
    "ExpertRun",
    "ExpertSettings",
    "ExpertStep",
    "GenerationReport",
    "InitialKind",
    "LoopPlan",
    "StepContext",
    "XYCrossing",
    "generate_library",
    "initial_rope",
    "make_candidate",
    "plan_loop",
    "replay",
    "tangent_at",
    "tie_overhand",
    "tool_down",
    "verify_library",
    "with_original_counts",
    "xy_crossings",
]
