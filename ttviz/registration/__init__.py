"""Registration engine (SPEC §2–4): thin plate splines, bidirectional TPS-RPM, batched scoring, pose transfer."""

from ttviz.registration.batch import PreparedLibrary, prepare_library, registration_costs
from ttviz.registration.known import known_registration, known_targets, nearer_order
from ttviz.registration.rope import RopeRegistration, rope_registration
from ttviz.registration.rope_order import RopeOrder, RopeShapeError, order_from_nodes, order_rope
from ttviz.registration.rpm import IterationInfo, Registration, RegistrationTrace, tps_rpm_bij
from ttviz.registration.settings import EXECUTION, SELECTION, RegistrationSettings
from ttviz.registration.tps import ThinPlateSpline, fit_from_correspondence, fit_tps
from ttviz.registration.transfer import AveragedWarp, ComposedWarp, Warp, compose, warp_poses

__all__ = [
    "EXECUTION",
    "SELECTION",
    "AveragedWarp",
    "ComposedWarp",
    "IterationInfo",
    "PreparedLibrary",
    "Registration",
    "RegistrationSettings",
    "RegistrationTrace",
    "RopeOrder",
    "RopeRegistration",
    "RopeShapeError",
    "ThinPlateSpline",
    "Warp",
    "compose",
    "fit_from_correspondence",
    "fit_tps",
    "known_registration",
    "known_targets",
    "nearer_order",
    "order_from_nodes",
    "order_rope",
    "prepare_library",
    "registration_costs",
    "rope_registration",
    "tps_rpm_bij",
    "warp_poses",
]
