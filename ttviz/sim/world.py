"""`RopeWorld`: a flexcomp rope on a table, two visual mocap grippers that grasp by equality constraints.

Execution drives the mocap bodies along the trajectory (linear positions, slerped rotations, one pose per physics
step), retimed to the speed caps; closes and opens happen on arrival at a waypoint. A hold slides along the rope
when the rope pulls it harder than the grip force limit (`SlipEvent`). Faults are results: the world is restored to
the state at the start of the call that faulted.

One class on purpose (≈ 640 lines): grasping, sliding, releasing, the fault checks and the execution loop all read
and write the same MuJoCo model, data and equality constraints at the same physics step; split apart they would
share that state through a second object and replays would depend on the order of its calls. The model is built
in `ttviz.sim.model`, the observation in `ttviz.sim.observe`, the result types in `ttviz.sim.types`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering without a display; must precede the import

import mujoco
import numpy as np

from ttviz.errors import InvalidInputError
from ttviz.geometry import (
    check_points,
    point_at_fraction,
    polyline_length,
    resample_polyline,
    rotation_to_wxyz,
    voxel_cells_grids,
    wxyz_to_rotation,
)
from ttviz.sim import observe as _observe
from ttviz.sim.config import RopeConfig
from ttviz.sim.model import CAMERA, ROPE, build_mjcf, grasp_eq_names
from ttviz.sim.types import ExecutionResult, Frames, GraspEvent, SettleResult, SimFault, SimState, SlipEvent
from ttviz.trajectory import CLOSED_BELOW, GRIPPERS, Trajectory

_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION | mujoco.mjtState.mjSTATE_PLASTIC
# MuJoCo silently resets the data on any of these; each is a corrupted execution.
_RESET_WARNINGS = {
    int(mujoco.mjtWarning.mjWARN_BADQACC): "mjWARN_BADQACC",
    int(mujoco.mjtWarning.mjWARN_BADQVEL): "mjWARN_BADQVEL",
    int(mujoco.mjtWarning.mjWARN_BADQPOS): "mjWARN_BADQPOS",
}
_LOG = logging.getLogger(__name__)
# Faults are read from d.warning and reported as results; route MuJoCo's own messages to logging instead of its
# default stderr print plus a MUJOCO_LOG.TXT in the working directory (only if nobody installed a handler yet).
if mujoco.get_mju_user_warning() is None:
    mujoco.set_mju_user_warning(lambda msg: _LOG.debug("MuJoCo warning: %s", msg))

_EQUALITY = int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)  # an int: comparing an array with the enum is 200x slower
_R_DOWN = np.diag([1.0, -1.0, -1.0])  # tool +z pointing down, fingers opening along world x


def _slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(n, 4) unit quaternions from q0 to q1 (4,) at fractions s (n,)."""
    dot = float(q0 @ q1)
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0[None] + s[:, None] * (q1 - q0)[None]
    else:
        theta = math.acos(dot)
        q = (np.sin((1.0 - s) * theta)[:, None] * q0 + np.sin(s * theta)[:, None] * q1) / math.sin(theta)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _rotation_angle(R0: np.ndarray, R1: np.ndarray) -> float:
    return math.acos(float(np.clip((np.trace(R0.T @ R1) - 1.0) / 2.0, -1.0, 1.0)))


class RopeWorld:
    """The simulated scene. Grippers are named "left" and "right"; see `ttviz.trajectory` for the tool frame.

    A grasp needs rope between the fingers when a gripper closes: within `grasp_reach_approach` of the tool
    origin along the tool z axis, `grasp_reach_lateral` along y, and inside the open finger gap along x. It
    then holds the two vertices of the nearest rope segment rigidly in the tool frame (two `connect` equalities).
    The hold is friction-limited: see `grip_force_limit` in `RopeConfig` and `_slide`.
    """

    def __init__(self, config: RopeConfig | None = None) -> None:
        self.config = config = RopeConfig() if config is None else config
        xml, self.gripper_geometry = build_mjcf(config)
        self.model = m = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(m)
        flex = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_FLEX, ROPE)
        adr, n = m.flex_vertadr[flex], m.flex_vertnum[flex]
        self._flex_id = flex
        self._vert_body = m.flex_vertbodyid[adr : adr + n].copy()
        qadr = m.jnt_qposadr[m.body_jntadr[self._vert_body]]
        self._vert_qpos = qadr[:, None] + np.arange(3)[None]  # (V, 3): the vertex body's x, y, z slides
        self._vert_body_pos = m.body_pos[self._vert_body].copy()
        self._mocap: dict[str, tuple[int, int, int]] = {}
        for g in GRIPPERS:
            ids = [
                mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{g}_{part}")
                for part in ("tool", "finger_a", "finger_b")
            ]
            self._mocap[g] = tuple(int(m.body_mocapid[i]) for i in ids)  # type: ignore[assignment]
        self._eq = {
            g: [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, e) for e in grasp_eq_names(g)] for g in GRIPPERS
        }
        self._eq_all = np.array([e for g in GRIPPERS for e in self._eq[g]])
        self._held: dict[str, int] = {g: -1 for g in GRIPPERS}
        self._opening: dict[str, float] = {g: 1.0 for g in GRIPPERS}
        self._renderer: _observe.DepthCamera | None = None
        self.last_settle: SettleResult | None = None
        hx, hy = config.table_size[0] / 2, config.table_size[1] / 2
        park_x = hx + 0.15
        self._park = {
            "left": np.array([-park_x, 0.0, config.table_height + config.park_height]),
            "right": np.array([park_x, 0.0, config.table_height + config.park_height]),
        }
        margin = config.workspace_margin
        self._ws_lo = np.array([-hx - margin, -hy - margin, config.table_height - 0.05])
        self._ws_hi = np.array([hx + margin, hy + margin, config.table_height + config.workspace_top])
        mujoco.mj_resetData(m, self.data)
        self._park_grippers()
        mujoco.mj_forward(m, self.data)

    # ----------------------------------------------------------------------------------------------- queries
    @property
    def time(self) -> float:
        """Simulated seconds since the last reset."""
        return float(self.data.time)

    def rope_nodes(self) -> np.ndarray:
        """(V, 3) current vertex positions (from qpos, so exact for the current state)."""
        return self._vert_body_pos + self.data.qpos[self._vert_qpos]

    def gripper_poses(self) -> dict[str, np.ndarray]:
        """Tool pose (4, 4) per gripper name."""
        return {g: self._tool_pose(g) for g in GRIPPERS}

    def gripper_openings(self) -> dict[str, float]:
        """Normalised opening per gripper (1 open, 0 closed)."""
        return dict(self._opening)

    def held_vertices(self) -> dict[str, int | None]:
        """First of the two vertices each gripper holds, or None."""
        return {g: (v if v >= 0 else None) for g, v in self._held.items()}

    def _tool_pose(self, g: str) -> np.ndarray:
        mid = self._mocap[g][0]
        T = np.eye(4)
        T[:3, :3] = wxyz_to_rotation(self.data.mocap_quat[mid])
        T[:3, 3] = self.data.mocap_pos[mid]
        return T

    # ------------------------------------------------------------------------------------------------- state
    def get_state(self) -> SimState:
        m, d = self.model, self.data
        physics = np.empty(mujoco.mj_stateSize(m, _STATE_SPEC))
        mujoco.mj_getState(m, d, physics, _STATE_SPEC)
        return SimState(
            physics=physics,
            eq_obj2id=m.eq_obj2id[self._eq_all].copy(),
            eq_data=m.eq_data[self._eq_all].copy(),
            held=np.array([self._held[g] for g in GRIPPERS]),
            opening=np.array([self._opening[g] for g in GRIPPERS]),
        )

    def set_state(self, state: SimState) -> None:
        m, d = self.model, self.data
        if not isinstance(state, SimState):
            raise InvalidInputError(f"state: expected a SimState from get_state(), got {type(state).__name__}")
        size = mujoco.mj_stateSize(m, _STATE_SPEC)
        if state.physics.shape != (size,) or state.eq_obj2id.shape != self._eq_all.shape:
            raise InvalidInputError(
                f"state: physics has shape {state.physics.shape}, expected ({size},) for this world's model "
                "(was it taken from a world with another RopeConfig?)"
            )
        mujoco.mj_setState(m, d, state.physics, _STATE_SPEC)
        m.eq_obj2id[self._eq_all] = state.eq_obj2id
        m.eq_data[self._eq_all] = state.eq_data
        for k, g in enumerate(GRIPPERS):
            self._held[g] = int(state.held[k])
            self._opening[g] = float(state.opening[k])
        mujoco.mj_forward(m, d)

    # ------------------------------------------------------------------------------------------ reset/settle
    def reset(self, rope_nodes: np.ndarray) -> None:
        """Lay the rope along the (K, 3) polyline (`laid_vertices`), park the grippers open, and settle.

        Raises InvalidInputError for a bad polyline, one off the table, or one that faults while settling.
        """
        verts = self.laid_vertices(rope_nodes)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self._vert_qpos] = verts - self._vert_body_pos
        self._park_grippers()
        mujoco.mj_forward(m, d)
        result = self.settle()
        if result.fault is not None:
            raise InvalidInputError(
                f"rope_nodes: the rope laid along this polyline faulted while settling: {result.fault.message}"
            )
        self.last_settle = result

    def laid_vertices(self, rope_nodes: np.ndarray) -> np.ndarray:
        """(V, 3) vertices `reset` lays the rope at for the (K, 3) polyline: scaled about its arc midpoint to the
        rope's length, resampled to the vertex count, lifted to rest on the table where below it. Raises
        InvalidInputError for a bad polyline or one that does not lie within the table."""
        c = self.config
        nodes = check_points("rope_nodes", rope_nodes, min_points=2)
        length = polyline_length(nodes)
        if length < 1e-6:
            raise InvalidInputError("rope_nodes: the polyline has zero length")
        mid = point_at_fraction(nodes, 0.5)
        verts = resample_polyline(mid + (nodes - mid) * (c.length / length), c.n_vertices)
        verts[:, 2] = np.maximum(verts[:, 2], c.table_height + c.radius)
        hx, hy = c.table_size[0] / 2, c.table_size[1] / 2
        if np.any(np.abs(verts[:, 0]) > hx - c.radius) or np.any(np.abs(verts[:, 1]) > hy - c.radius):
            raise InvalidInputError(
                f"rope_nodes: the rope must lie within the table (|x| < {hx}, |y| < {hy}); scaled to the rope "
                f"length it spans x [{verts[:, 0].min():.3f}, {verts[:, 0].max():.3f}], "
                f"y [{verts[:, 1].min():.3f}, {verts[:, 1].max():.3f}]"
            )
        if verts[:, 2].max() > c.table_height + c.workspace_top:
            raise InvalidInputError(f"rope_nodes: z must stay below table_height + {c.workspace_top} m")
        return verts

    def settle(self) -> SettleResult:
        """Step with the grippers still until the largest vertex motion over `settle_window` is below
        `settle_tol`, or `settle_max_time` passes."""
        c, d = self.config, self.data
        start, t0, warn0 = self.get_state(), d.time, self._warnings()
        window = max(1, round(c.settle_window / c.timestep))
        max_steps = max(1, math.ceil(c.settle_max_time / c.timestep))
        prev, steps, motion = self.rope_nodes(), 0, math.inf
        while steps < max_steps:
            n = min(window, max_steps - steps)
            fault = self._step_still(n, warn0)
            steps += n
            if fault is not None:
                elapsed = d.time - t0
                self.set_state(start)
                return SettleResult(False, math.nan, float(elapsed), fault)
            nodes = self.rope_nodes()
            motion = float(np.linalg.norm(nodes - prev, axis=1).max())
            prev = nodes
            if motion < c.settle_tol:
                return SettleResult(True, motion, float(d.time - t0))
        return SettleResult(False, motion, float(d.time - t0))

    def _step_still(self, n: int, warn0: int) -> SimFault | None:
        check = self.config.fault_check_steps
        done = 0
        while done < n:
            k = min(check, n - done)
            mujoco.mj_step(self.model, self.data, nstep=k)
            done += k
            fault = self._fault(warn0)
            if fault is not None:
                return fault
        return None

    # ----------------------------------------------------------------------------------------------- grippers
    def move_grippers_away(self) -> None:
        """Release any grasp and teleport both grippers, open, to their parking poses off the table."""
        self._park_grippers()
        mujoco.mj_forward(self.model, self.data)

    def _park_grippers(self) -> None:
        for g in GRIPPERS:
            self._release(g)
            self._opening[g] = 1.0
            self._set_mocap(g, self._park[g], rotation_to_wxyz(_R_DOWN), 1.0)

    def _finger_offsets(self, opening: np.ndarray) -> np.ndarray:
        """(n,) opening -> (n,) half gap between the fingertips: closed fingers rest on the rope's surface."""
        r, gmax = self.config.radius, self.gripper_geometry.max_gap
        return 0.5 * (2 * r + np.asarray(opening) * (gmax - 2 * r))

    def _set_mocap(self, g: str, p: np.ndarray, q: np.ndarray, opening: float, R: np.ndarray | None = None) -> None:
        """Tool pose (p, quaternion q) and finger opening of gripper g; R: `wxyz_to_rotation(q)` when known."""
        tool, fa, fb = self._mocap[g]
        x_axis = (wxyz_to_rotation(q) if R is None else R)[:, 0]
        half = float(self._finger_offsets(np.array(opening)))
        d = self.data
        d.mocap_pos[tool], d.mocap_pos[fa], d.mocap_pos[fb] = p, p - half * x_axis, p + half * x_axis
        d.mocap_quat[tool] = d.mocap_quat[fa] = d.mocap_quat[fb] = q

    def _grasp(self, g: str) -> int | None:
        """Close gripper g: hold the rope segment nearest the tool origin within the finger region, if any."""
        c = self.config
        T = self._tool_pose(g)
        nodes = self.rope_nodes()
        # Sub-sample each edge so a coarse rope cannot slip between vertices through the lateral window.
        s = np.linspace(0.0, 1.0, 5)
        pts = nodes[:-1, None] + s[None, :, None] * (nodes[1:] - nodes[:-1])[:, None]  # (V-1, 5, 3)
        local = (pts - T[:3, 3]) @ T[:3, :3]
        inside = (
            (np.abs(local[..., 2]) <= c.grasp_reach_approach)
            & (np.abs(local[..., 1]) <= c.grasp_reach_lateral)
            & (np.abs(local[..., 0]) <= 0.5 * self.gripper_geometry.max_gap)
        )
        # The other gripper's fingers occupy its held edge: two holds sharing a vertex would pin one vertex to two
        # tools, which no slide can relieve.
        for other in GRIPPERS:
            j = self._held[other]
            if other != g and j >= 0:
                inside[max(0, j - 1) : j + 2] = False
        if not inside.any():
            return None
        dist = np.where(inside, np.linalg.norm(local, axis=-1), np.inf)
        i = int(np.unravel_index(np.argmin(dist), dist.shape)[0])
        m, d = self.model, self.data
        for e, v in zip(self._eq[g], (i, i + 1), strict=True):
            m.eq_obj2id[e] = self._vert_body[v]
            m.eq_data[e, :] = 0.0
            m.eq_data[e, 0:3] = (nodes[v] - T[:3, 3]) @ T[:3, :3]  # anchor in the tool frame: no snap on closing
            d.eq_active[e] = 1
        self._held[g] = i
        return i

    def _slide(self, waypoint: int, slips: list[SlipEvent], sliding: dict[str, tuple[int, int]]) -> None:
        """Let every hold the rope pulls harder than `grip_force_limit` slide along the rope by `slip_speed` times
        the check interval.

        The pull is the magnitude of the grasp equalities' constraint force. The rope slides towards the side that
        pulls: the one whose edge next to the held pair is stretched more (beyond an end of the rope nothing pulls);
        a hold pressed on with both neighbouring edges slack does not slide. Sliding moves both anchors (the held
        vertices' places in the tool frame) along the held edge, so the rope passes through the fingers without a
        jerk; once the tool origin has passed a held vertex, the hold moves on to the next vertex pair, whose
        anchors continue the old ones. A hold pulled out past the rope's end lets go. Appends to `slips`: one event
        per gripper, move and direction, tracked in `sliding` (gripper -> (index in slips, direction)).
        """
        c, m, d = self.config, self.model, self.data
        equality = d.efc_type == _EQUALITY
        stretch: np.ndarray | None = None  # (V-1,) edge stretch, read only when some hold is pulled too hard
        last = c.n_vertices - 2
        for g in GRIPPERS:
            i = self._held[g]
            if i < 0:
                continue
            e0, e1 = self._eq[g]
            rows = equality & ((d.efc_id == e0) | (d.efc_id == e1))
            pull = float(np.linalg.norm(d.efc_force[rows].reshape(-1, 3).sum(axis=0)))
            if pull <= c.grip_force_limit:
                continue
            if stretch is None:
                stretch = np.linalg.norm(np.diff(self.rope_nodes(), axis=0), axis=1) / c.segment_length
            lower = stretch[i - 1] if i >= 1 else 0.0
            upper = stretch[i + 1] if i + 1 <= last else 0.0
            if max(lower, upper) <= 1.0:
                continue
            # Pulled from above, the rope moves up through the fingers: the hold moves to lower vertices.
            direction = -1 if upper > lower else 1
            a0, a1 = m.eq_data[e0, 0:3].copy(), m.eq_data[e1, 0:3].copy()
            edge = a1 - a0
            shift = -direction * c.slip_speed * c.fault_check_steps * c.timestep / float(np.linalg.norm(edge))
            a0, a1 = a0 + shift * edge, a1 + shift * edge
            where = -float(a0 @ edge) / float(edge @ edge)  # the tool origin's place along the held edge
            vertex: int | None = i
            crossed = 0
            if (where < 0.0) if direction < 0 else (where > 1.0):
                new = i + direction
                if any(abs(new - j) <= 1 for h, j in self._held.items() if h != g and j >= 0):
                    continue  # the other gripper's fingers stop the rope (see `_grasp`)
                if 0 <= new <= last:
                    a0, a1 = (a0 - edge, a0) if direction < 0 else (a1, a1 + edge)
                    for e, v in zip(self._eq[g], (new, new + 1), strict=True):
                        m.eq_obj2id[e] = self._vert_body[v]
                    self._held[g] = vertex = new
                    crossed = 1
                else:
                    self._release(g)
                    vertex, crossed = None, 1
            if vertex is not None:
                m.eq_data[e0, 0:3], m.eq_data[e1, 0:3] = a0, a1
            k, previous = sliding.get(g, (-1, direction))
            if k >= 0 and previous == direction:
                e = slips[k]
                slips[k] = dataclasses.replace(
                    e, vertices=e.vertices + crossed, vertex=vertex, force=max(e.force, pull)
                )
            else:
                sliding[g] = (len(slips), direction)
                slips.append(SlipEvent(g, waypoint, float(d.time), crossed, vertex, pull))

    def _release(self, g: str) -> int | None:
        held = self._held[g]
        for e in self._eq[g]:
            self.data.eq_active[e] = 0
        self._held[g] = -1
        return held if held >= 0 else None

    # ------------------------------------------------------------------------------------------------- faults
    def _warnings(self) -> int:
        return sum(int(self.data.warning[i].number) for i in _RESET_WARNINGS)

    def _fault(self, warn0: int) -> SimFault | None:
        c, d = self.config, self.data
        if self._warnings() > warn0:
            bad = [name for i, name in _RESET_WARNINGS.items() if d.warning[i].number > 0]
            return SimFault("unstable", f"{', '.join(bad)}: MuJoCo found a bad state and reset the data")
        # A sum is finite exactly when every term is (short of overflow, far beyond MuJoCo's own 1e10 limits).
        if not (math.isfinite(d.qpos.sum()) and math.isfinite(d.qvel.sum())):
            return SimFault("unstable", "NaN or inf in the rope state")
        nodes = self.rope_nodes()
        edges = nodes[1:] - nodes[:-1]
        stretch = math.sqrt((edges * edges).sum(axis=1).max()) / c.segment_length  # the longest edge's norm
        if stretch > c.max_stretch:
            return SimFault(
                "overstretch",
                f"rope overstretched: an edge reached {stretch:.2f}x its rest length (limit {c.max_stretch})",
            )
        if nodes[:, 2].min() < c.table_height - c.off_table_drop:
            return SimFault("off_table", f"rope off the table: a vertex fell {c.off_table_drop} m below the table top")
        return None

    # ---------------------------------------------------------------------------------------------- execution
    def _reachable_positions(self, trajectory: Trajectory) -> dict[str, np.ndarray]:
        """(T, 3) tool positions per gripper, inside the workspace. A waypoint an open gripper moves to holding
        nothing (open there and at the waypoint before) is clamped into it: such a move cannot touch the rope, so
        only reach matters (a warp extrapolates far from the rope, e.g. the idle gripper's parking pose). Any other
        waypoint outside the workspace raises InvalidInputError."""
        if not isinstance(trajectory, Trajectory):
            raise InvalidInputError(
                f"trajectory: expected a ttviz.trajectory.Trajectory, got {type(trajectory).__name__}"
            )
        out = {}
        for g in GRIPPERS:
            p, opening = trajectory.gripper(g).positions, trajectory.gripper(g).opening
            is_open = opening >= CLOSED_BELOW
            open_before = np.concatenate([[self._held[g] < 0 and self._opening[g] >= CLOSED_BELOW], is_open[:-1]])
            outside = np.any((p < self._ws_lo) | (p > self._ws_hi), axis=1)
            bad = np.flatnonzero(outside & ~(is_open & open_before))
            if bad.size:
                k = int(bad[0])
                raise InvalidInputError(
                    f"trajectory.{g}.T_world_tool[{k}]: position {np.round(p[k], 3).tolist()} is outside the "
                    f"workspace {np.round(self._ws_lo, 3).tolist()} .. {np.round(self._ws_hi, 3).tolist()}"
                )
            out[g] = np.clip(p, self._ws_lo, self._ws_hi)
        return out

    def execute(self, trajectory: Trajectory, *, record_fps: float | None = None) -> ExecutionResult:
        """Drive both grippers through the waypoints; close/open on arrival where the opening crosses 0.5.

        The move into waypoint t lasts the longest of each gripper's max(distance / v, rotation angle / w): a
        gripper holding the rope at the start of the move has v = min(max_speed, trajectory.speed[t]) and
        w = max_angular_speed, one holding nothing has free_speed and free_angular_speed (the grippers have no
        contacts, so only a hold can disturb the rope). The first move starts from the grippers' current poses.
        Waypoints outside the workspace: see `_reachable_positions`. Every fault_check_steps physics steps of the
        world's clock the rope is checked for faults and over-pulled holds slide (`_slide`).
        record_fps: also return `Frames` sampled at that rate.
        """
        positions = self._reachable_positions(trajectory)
        if record_fps is not None and not (0 < record_fps < math.inf):
            raise InvalidInputError(f"record_fps: expected a positive frame rate or None, got {record_fps}")
        c, m, d = self.config, self.model, self.data
        wall0, t0 = time.perf_counter(), float(d.time)
        start, warn0 = self.get_state(), self._warnings()
        recorder = _Recorder(self, record_fps) if record_fps is not None else None
        n_way = len(trajectory)
        speed = np.full(n_way, c.max_speed) if trajectory.speed is None else np.minimum(trajectory.speed, c.max_speed)
        targets = {}
        # The tool rotation once waypoint t is set, and the quaternion the move after it starts from, as
        # `_tool_pose` and `rotation_to_wxyz` would give them then (batched: one conversion per waypoint costs more
        # than a physics step, and batched conversions are the same bit for bit).
        settled_rot, start_quat = {}, {}
        for g in GRIPPERS:
            quat = rotation_to_wxyz(trajectory.gripper(g).T_world_tool[:, :3, :3])
            targets[g] = (
                positions[g],
                trajectory.gripper(g).T_world_tool[:, :3, :3],
                quat,
                trajectory.gripper(g).opening,
            )
            settled_rot[g] = wxyz_to_rotation(quat)
            start_quat[g] = rotation_to_wxyz(settled_rot[g])
        events: list[GraspEvent] = []
        slips: list[SlipEvent] = []
        fault: SimFault | None = None
        cur = {g: self._tool_pose(g) for g in GRIPPERS}
        cur_quat = {g: rotation_to_wxyz(cur[g][:3, :3]) for g in GRIPPERS}
        for j in range(n_way):
            if j > 0:  # the tools are where `_set_mocap` put them at waypoint j - 1
                for g in GRIPPERS:
                    cur[g] = np.eye(4)
                    cur[g][:3, :3], cur[g][:3, 3] = settled_rot[g][j - 1], targets[g][0][j - 1]
                    cur_quat[g] = start_quat[g][j - 1]
            holds = {g: self._held[g] >= 0 for g in GRIPPERS}
            duration = 0.0
            for g in GRIPPERS:
                v_cap, w_cap = (speed[j], c.max_angular_speed) if holds[g] else (c.free_speed, c.free_angular_speed)
                dist = float(np.linalg.norm(targets[g][0][j] - cur[g][:3, 3]))
                duration = max(duration, dist / v_cap, _rotation_angle(cur[g][:3, :3], targets[g][1][j]) / w_cap)
            free = not any(holds.values())
            n = math.ceil(duration / c.timestep - 1e-9)
            if n > 0:
                mpos, mquat = self._leg_mocap(cur, cur_quat, targets, j, n)
                sliding: dict[str, tuple[int, int]] = {}
                # Checks fall on multiples of fault_check_steps of the world's step count (time is in the state),
                # so a trajectory executed in parts slides exactly as in one call.
                first_step = round(d.time / c.timestep) + 1
                for k in range(n):
                    d.mocap_pos[:] = mpos[k]
                    d.mocap_quat[:] = mquat[k]
                    mujoco.mj_step(m, d)
                    if (first_step + k) % c.fault_check_steps == 0:
                        fault = self._fault(warn0)
                        if fault is not None:
                            break
                        if not free:
                            self._slide(j, slips, sliding)
                    if recorder is not None:
                        recorder.maybe_add(self._opening_between(targets, j, (k + 1) / n))
                if fault is not None:
                    break
            was_closed = {g: self._opening[g] < CLOSED_BELOW for g in GRIPPERS}
            for g in GRIPPERS:
                self._opening[g] = float(targets[g][3][j])
                self._set_mocap(g, targets[g][0][j], targets[g][2][j], self._opening[g], settled_rot[g][j])
            for g in GRIPPERS:
                want_closed = self._opening[g] < CLOSED_BELOW
                if want_closed and not was_closed[g]:
                    v = self._grasp(g)
                    events.append(GraspEvent(g, j, float(d.time), "grasp" if v is not None else "misgrasp", v))
                elif was_closed[g] and not want_closed:
                    events.append(GraspEvent(g, j, float(d.time), "release", self._release(g)))
        if fault is None:
            fault = self._fault(warn0)
        frames = recorder.frames() if recorder is not None else None
        sim_time = float(d.time) - t0
        if fault is not None:
            self.set_state(start)
        return ExecutionResult(
            fault=fault,
            grasps=tuple(events),
            slips=tuple(slips),
            frames=frames,
            sim_time=sim_time,
            wall_time=time.perf_counter() - wall0,
        )

    def _leg_mocap(
        self, cur: dict[str, np.ndarray], cur_quat: dict[str, np.ndarray], targets: dict, j: int, n: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per-step mocap positions (n, nmocap, 3) and quaternions (n, nmocap, 4) for the move into waypoint j from
        tool poses cur (4, 4) with rotations cur_quat (4,)."""
        s = np.arange(1, n + 1) / n
        mpos = np.repeat(self.data.mocap_pos[None], n, axis=0)
        mquat = np.repeat(self.data.mocap_quat[None], n, axis=0)
        for g in GRIPPERS:
            p0, p1 = cur[g][:3, 3], targets[g][0][j]
            pos = p0[None] + s[:, None] * (p1 - p0)[None]
            quat = _slerp(cur_quat[g], targets[g][2][j], s)
            x_axis = wxyz_to_rotation(quat)[:, :, 0]
            half = self._finger_offsets(self._opening[g] + s * (targets[g][3][j] - self._opening[g]))
            tool, fa, fb = self._mocap[g]
            mpos[:, tool], mpos[:, fa], mpos[:, fb] = pos, pos - half[:, None] * x_axis, pos + half[:, None] * x_axis
            mquat[:, tool] = mquat[:, fa] = mquat[:, fb] = quat
        return mpos, mquat

    def _opening_between(self, targets: dict, j: int, s: float) -> dict[str, float]:
        return {g: self._opening[g] + s * (float(targets[g][3][j]) - self._opening[g]) for g in GRIPPERS}

    # ----------------------------------------------------------------------------------------------- observe
    def observe(self, rng: np.random.Generator, *, mode: _observe.Mode = "surface") -> np.ndarray:
        """(M, 3) rope point cloud, voxel-downsampled to <= max_points.

        "surface": points sampled on the rope's capsules plus Gaussian noise. "depth": the overhead depth camera's
        rope pixels (segmentation), depth noise added, back-projected. Deterministic given rng.
        """
        return self.observe_grids(rng, 1, mode=mode)[0]

    def observe_grids(
        self, rng: np.random.Generator, grids: int, *, mode: _observe.Mode = "surface"
    ) -> tuple[np.ndarray, ...]:
        """One observation downsampled on grids x grids voxel grids offset in x and y by voxel / grids steps:
        grids² (M_k, 3) clouds of the same sensed points, the unshifted grid's first (that is `observe`'s cloud,
        bit for bit, with the same draws from rng)."""
        return self.observe_cells(rng, grids, mode=mode)[0]

    def observe_cells(
        self, rng: np.random.Generator, grids: int, *, mode: _observe.Mode = "surface"
    ) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
        """`observe_grids`' clouds (bit for bit, the same draws from rng) and the first grid's (M_0,) int cell counts:
        how many sensed points (surface samples, or depth pixels) fell in each of its cells."""
        if isinstance(grids, bool) or not isinstance(grids, int) or grids < 1:
            raise InvalidInputError(f"grids: expected an integer >= 1, got {grids!r}")  # before drawing from rng
        if not isinstance(rng, np.random.Generator):
            raise InvalidInputError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
        c = self.config
        if mode == "surface":
            return _observe.surface_cells(self.rope_nodes(), c, rng, grids)
        if mode != "depth":
            raise InvalidInputError(f'mode: expected "surface" or "depth", got {mode!r}')
        if self._renderer is None:
            self._renderer = _observe.DepthCamera(self.model, CAMERA, self._flex_id, c.camera_width, c.camera_height_px)
        points = self._renderer.rope_points(self.data, rng, noise=c.depth_noise)
        clouds, counts = voxel_cells_grids(points, c.voxel_size, c.max_points, grids)
        return clouds, counts[0]

    def close(self) -> None:
        """Free the offscreen renderer (if one was created)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class _Recorder:
    """Samples rope nodes, tool poses and openings at a fixed rate of simulated time."""

    def __init__(self, world: RopeWorld, fps: float) -> None:
        self.world, self.period = world, 1.0 / fps
        self.next = world.time
        self.times: list[float] = []
        self.nodes: list[np.ndarray] = []
        self.poses: dict[str, list[np.ndarray]] = {g: [] for g in GRIPPERS}
        self.openings: dict[str, list[float]] = {g: [] for g in GRIPPERS}
        self.maybe_add(world.gripper_openings())

    def maybe_add(self, openings: dict[str, float]) -> None:
        w = self.world
        if w.time + 1e-9 < self.next:
            return
        self.next += self.period * max(1, math.floor((w.time + 1e-9 - self.next) / self.period) + 1)
        self.times.append(w.time)
        self.nodes.append(w.rope_nodes())
        for g in GRIPPERS:
            self.poses[g].append(w._tool_pose(g))
            self.openings[g].append(openings[g])

    def frames(self) -> Frames:
        return Frames(
            times=np.array(self.times),
            rope_nodes=np.array(self.nodes),
            T_world_tool={g: np.array(self.poses[g]) for g in GRIPPERS},
            opening={g: np.array(self.openings[g]) for g in GRIPPERS},
        )
