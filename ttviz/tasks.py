"""The initial-state distribution of SPEC §6 and task-set files.

A task is a settled rope state drawn by: pick one demonstration's initial rope uniformly; displace 7 evenly spaced
control points (arc-length fractions 0, 1/6, ..., 1) by 10 cm each in a uniformly random horizontal direction with
a tent falloff of half-width 1/6 of the rope (the tents then sum to one everywhere, so the displacement field is the
piecewise-linear interpolation of the 7 displacements along the rope); scale about the median in the table plane to
restore the rope's length; reject and redraw from the unperturbed rope (never accumulating) while the table-plane
projection self-intersects; rotate about the vertical axis through the median by θ ~ U[0, π/4]; settle in the
simulator. *ttviz choice*: θ is one-way (counter-clockwise) like the authors by default; `rotation="both_ways"`
draws θ ~ U[-π/4, π/4]. A settled rope whose projection crosses itself (strands rolled over while settling) is
also rejected and redrawn from the same task's generator, and so is one that settled so near the table's edge that
`RopeWorld.reset` would refuse it as an attempt's initial state.

Each task i draws from its own generator `rng.spawn(n)[i]` (for `rng = default_rng(S)` these are the children of
`SeedSequence(S)`), so a task set does not depend on the number of worker processes.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shlex
import sys
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from ttviz.atomic import write_bytes_atomic
from ttviz.errors import FileFormatError, InvalidInputError
from ttviz.geometry import check_points, cumulative_arclength, polyline_length

if TYPE_CHECKING:
    from ttviz.library import Library

TASKS_FORMAT = "ttviz-tasks"
TASKS_VERSION = 1
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed member timestamps: identical bytes for identical content


@dataclass(frozen=True)
class PerturbationSettings:
    """SPEC §6 perturbation parameters (defaults = the paper's)."""

    n_points: int = 7
    displacement: float = 0.10  # metres, each control point
    halfwidth_fraction: float = 1.0 / 6.0  # tent half-width as a fraction of the rope length
    max_rotation: float = np.pi / 4
    rotation: Literal["one_way", "both_ways"] = "one_way"
    max_draws: int = 1000  # redraws allowed per task before giving up


@dataclass(frozen=True)
class Perturbation:
    """nodes (V, 3): perturbed, length-kept, rotated rope (not settled); theta: rotation (rad); draws: tries used."""

    nodes: np.ndarray
    theta: float
    draws: int


def xy_self_intersects(nodes: np.ndarray, *, tol: float = 1e-9) -> bool:
    """True if the table-plane projection of the (V, 3) polyline crosses or touches itself (adjacent segments aside).

    Proper crossings by orientation tests; touching and collinear overlaps by segment-segment distance below tol;
    a 180° turn between adjacent segments counts as an overlap.
    """
    p = np.asarray(nodes, dtype=np.float64)[:, :2]
    a, b = p[:-1], p[1:]
    n = len(a)
    i, j = np.triu_indices(n, k=2)
    if len(i) == 0:
        return False
    a1, b1, a2, b2 = a[i], b[i], a[j], b[j]

    def cross(o: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return (u[:, 0] - o[:, 0]) * (v[:, 1] - o[:, 1]) - (u[:, 1] - o[:, 1]) * (v[:, 0] - o[:, 0])

    # Adjacent segments only meet at their shared node, unless the rope doubles straight back on itself.
    u = b - a
    turn = (u[:-1] * u[1:]).sum(1) / np.maximum(np.linalg.norm(u[:-1], axis=1) * np.linalg.norm(u[1:], axis=1), 1e-300)
    if np.any(turn < -1.0 + 1e-9):
        return True
    d1, d2 = cross(a1, b1, a2), cross(a1, b1, b2)
    d3, d4 = cross(a2, b2, a1), cross(a2, b2, b1)
    if np.any((d1 * d2 < 0) & (d3 * d4 < 0)):
        return True

    def point_segment(q: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> np.ndarray:
        d = s1 - s0
        t = np.clip(((q - s0) * d).sum(1) / np.maximum((d * d).sum(1), 1e-300), 0.0, 1.0)
        return np.linalg.norm(q - (s0 + t[:, None] * d), axis=1)

    dist = np.minimum.reduce(
        [point_segment(a1, a2, b2), point_segment(b1, a2, b2), point_segment(a2, a1, b1), point_segment(b2, a1, b1)]
    )
    return bool(np.any(dist < tol))


def _rotate_about_median(nodes: np.ndarray, theta: float) -> np.ndarray:
    med = np.median(nodes, axis=0)
    c, s = np.cos(theta), np.sin(theta)
    R = np.array([[c, -s], [s, c]])
    out = nodes.copy()
    out[:, :2] = (nodes[:, :2] - med[:2]) @ R.T + med[:2]
    return out


def perturb_rope(
    nodes: np.ndarray, rng: np.random.Generator, *, settings: PerturbationSettings = PerturbationSettings()
) -> Perturbation:
    """Draw one SPEC §6 perturbation of the (V, 3) rope `nodes` (before settling)."""
    nodes = check_points("nodes", nodes, min_points=3)
    length = polyline_length(nodes)
    if length <= 0:
        raise InvalidInputError("nodes: rope has zero length")
    s = cumulative_arclength(nodes) / length
    ctrl = np.linspace(0.0, 1.0, settings.n_points)
    tent = np.maximum(0.0, 1.0 - np.abs(s[:, None] - ctrl[None, :]) / settings.halfwidth_fraction)  # (V, P)
    length_xy = polyline_length(nodes[:, :2])
    for draw in range(1, settings.max_draws + 1):
        angle = rng.uniform(0.0, 2.0 * np.pi, settings.n_points)
        disp = settings.displacement * np.stack([np.cos(angle), np.sin(angle)], axis=1)  # (P, 2)
        moved = nodes.copy()
        moved[:, :2] += tent @ disp
        # Scale about the median in the table plane (heights kept) so the projected length, hence the
        # length of a rope lying flat, is unchanged.
        med = np.median(moved[:, :2], axis=0)
        moved[:, :2] = med + (moved[:, :2] - med) * (length_xy / polyline_length(moved[:, :2]))
        if xy_self_intersects(moved):
            continue
        lo = -settings.max_rotation if settings.rotation == "both_ways" else 0.0
        theta = float(rng.uniform(lo, settings.max_rotation))
        return Perturbation(_rotate_about_median(moved, theta), theta, draw)
    raise InvalidInputError(
        f"nodes: no self-intersection-free perturbation in {settings.max_draws} draws (rope too tangled to perturb)"
    )


# ---------------------------------------------------------------------------------------------------------------
# Task sets


@dataclass(frozen=True, eq=False)
class TaskSet:
    """n settled initial rope states.

    initial_nodes: (n, V, 3) settled rope nodes. seeds: (n,) uint64, the seed of each task's attempt generator
    (`np.random.default_rng(seeds[i])`: observation noise and any other randomness of the attempt). source_demo:
    (n,) index of the demonstration perturbed. theta: (n,) rotation applied (rad). draws: (n,) perturbations drawn
    (rejections + 1). meta: format, settings, library hash and the generating command.
    """

    initial_nodes: np.ndarray
    seeds: np.ndarray
    source_demo: np.ndarray
    theta: np.ndarray
    draws: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        nodes = np.asarray(self.initial_nodes, dtype=np.float64)
        if nodes.ndim != 3 or nodes.shape[2] != 3 or nodes.shape[1] < 2:
            raise InvalidInputError(f"initial_nodes: expected an (n, V, 3) array, got shape {nodes.shape}")
        if not np.all(np.isfinite(nodes)):
            raise InvalidInputError("initial_nodes: contains NaN or inf")
        n = len(nodes)
        cols = {
            "seeds": np.asarray(self.seeds),
            "source_demo": np.asarray(self.source_demo),
            "theta": np.asarray(self.theta, dtype=np.float64),
            "draws": np.asarray(self.draws),
        }
        for name, arr in cols.items():
            if arr.shape != (n,):
                raise InvalidInputError(f"{name}: expected shape ({n},), got {arr.shape}")
        for name in ("seeds", "source_demo", "draws"):
            if not np.issubdtype(cols[name].dtype, np.integer):
                raise InvalidInputError(f"{name}: expected integers, got dtype {cols[name].dtype}")
        if not np.all(np.isfinite(cols["theta"])):
            raise InvalidInputError("theta: contains NaN or inf")
        object.__setattr__(self, "initial_nodes", nodes)
        object.__setattr__(self, "seeds", cols["seeds"].astype(np.uint64))
        object.__setattr__(self, "source_demo", cols["source_demo"].astype(np.int64))
        object.__setattr__(self, "theta", cols["theta"])
        object.__setattr__(self, "draws", cols["draws"].astype(np.int64))
        object.__setattr__(self, "meta", dict(self.meta))

    def __len__(self) -> int:
        return len(self.initial_nodes)


_TASK_ARRAYS = ("initial_nodes", "seeds", "source_demo", "theta", "draws")
_TASK_DTYPES = {
    "initial_nodes": "float64",
    "seeds": "uint64",
    "source_demo": "int64",
    "theta": "float64",
    "draws": "int64",
}


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    return buf.getvalue()


def tasks_bytes(taskset: TaskSet) -> bytes:
    """The exact bytes `save_tasks` writes: a stored (uncompressed) zip with fixed timestamps."""
    meta = {**taskset.meta, "format": TASKS_FORMAT, "version": TASKS_VERSION}
    try:
        meta_text = json.dumps(meta, indent=1, sort_keys=True, allow_nan=False) + "\n"
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"taskset.meta: must be JSON-serialisable without NaN ({exc})") from exc
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        members = [("meta.json", meta_text.encode())]
        members += [(f"{name}.npy", _npy(getattr(taskset, name))) for name in _TASK_ARRAYS]
        for name, data in members:
            info = zipfile.ZipInfo(name, date_time=_ZIP_DATE)
            info.external_attr = 0o644 << 16
            zf.writestr(info, data)
    return buf.getvalue()


def save_tasks(taskset: TaskSet, path: str | os.PathLike[str]) -> None:
    """Write `taskset` to `path` atomically (temporary file beside it, fsync, rename)."""
    write_bytes_atomic(path, tasks_bytes(taskset))


def load_tasks(path: str | os.PathLike[str]) -> TaskSet:
    """Read and validate a task-set file written by `save_tasks`."""
    path = Path(path)
    try:
        zf = zipfile.ZipFile(path)
    except OSError as exc:
        raise FileFormatError(f"{path}: cannot read task set ({exc.strerror or exc})") from exc
    except zipfile.BadZipFile as exc:
        raise FileFormatError(f"{path}: not a ttviz task-set file (not a zip archive: {exc})") from exc
    with zf:
        names = set(zf.namelist())

        def member(name: str) -> bytes:
            if name not in names:
                raise FileFormatError(f"{path}: missing member {name!r}")
            try:
                return zf.read(name)
            except (zipfile.BadZipFile, OSError) as exc:
                raise FileFormatError(f"{path}: member {name!r} is corrupt ({exc})") from exc

        try:
            meta = json.loads(member("meta.json"))
        except ValueError as exc:
            raise FileFormatError(f"{path}: member 'meta.json' is not valid JSON ({exc})") from exc
        if not isinstance(meta, dict) or meta.get("format") != TASKS_FORMAT:
            raise FileFormatError(f"{path}: meta.json field 'format': expected {TASKS_FORMAT!r}")
        if meta.get("version") != TASKS_VERSION:
            raise FileFormatError(
                f"{path}: meta.json field 'version': this ttviz reads version {TASKS_VERSION}, "
                f"got {meta.get('version')!r}"
            )
        arrays = {}
        for name in _TASK_ARRAYS:
            try:
                arr = np.load(io.BytesIO(member(f"{name}.npy")), allow_pickle=False)
            except (ValueError, OSError, EOFError) as exc:
                raise FileFormatError(f"{path}: field {name!r}: not a readable .npy array ({exc})") from exc
            if arr.dtype != np.dtype(_TASK_DTYPES[name]):
                raise FileFormatError(f"{path}: field {name!r}: expected dtype {_TASK_DTYPES[name]}, got {arr.dtype}")
            arrays[name] = arr
    try:
        return TaskSet(**arrays, meta=meta)
    except InvalidInputError as exc:
        raise FileFormatError(f"{path}: field {exc}") from exc


def library_digest(library: Library) -> str:
    """sha256 of the library's initial ropes (what the task distribution depends on)."""
    h = hashlib.sha256()
    for d in library.demos:
        h.update(d.id.encode() + b"\0")
        h.update(np.ascontiguousarray(d.initial_nodes).tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------------------------
# Generation (needs the simulator)

_WORKER: dict[str, Any] = {}


def _init_worker(world_config: Any, demo_nodes: list[np.ndarray], settings: PerturbationSettings) -> None:
    from ttviz.sim import RopeWorld

    _WORKER["world"] = RopeWorld(world_config) if world_config is not None else RopeWorld()
    _WORKER["demos"] = demo_nodes
    _WORKER["settings"] = settings


def _make_task(index: int, rng: np.random.Generator) -> tuple[int, np.ndarray, int, int, float, int]:
    world, demos, settings = _WORKER["world"], _WORKER["demos"], _WORKER["settings"]
    seed = int(rng.integers(0, 2**63))
    demo = int(rng.integers(len(demos)))
    draws = 0
    while draws < settings.max_draws:
        pert = perturb_rope(demos[demo], rng, settings=settings)
        draws += pert.draws
        try:
            world.reset(pert.nodes)
        except InvalidInputError:
            continue  # rotated or pushed off the table: redraw
        settled = world.rope_nodes()
        if np.all(np.isfinite(settled)) and not xy_self_intersects(settled):
            try:
                world.laid_vertices(settled)  # an attempt resets the world to this state: it must be accepted
            except InvalidInputError:
                continue  # settled against the table's edge: redraw
            return index, settled, seed, demo, pert.theta, draws
    raise InvalidInputError(f"task {index}: no settled rope free of self-crossings in {settings.max_draws} draws")


def generate_tasks(
    library: Library,
    n: int,
    rng: np.random.Generator,
    *,
    settings: PerturbationSettings = PerturbationSettings(),
    world_config: Any = None,
    workers: int = 2,
    command: str | None = None,
    progress: bool = False,
) -> TaskSet:
    """Draw n settled initial states from `library`'s demonstrations (SPEC §6).

    Task i uses generator `rng.spawn(n)[i]`; `workers` processes settle ropes in parallel (1 = in this process);
    the result does not depend on `workers`. world_config: a `ttviz.sim.RopeConfig` (None = defaults).
    command: recorded in meta (defaults to this process's command line).
    """
    if not isinstance(n, int) or n < 1:
        raise InvalidInputError(f"n: expected a positive integer, got {n!r}")
    if not library.demos:
        raise InvalidInputError("library: has no demonstrations to draw initial ropes from")
    if workers < 1:
        raise InvalidInputError(f"workers: expected >= 1, got {workers}")
    demo_nodes = [d.initial_nodes for d in library.demos]
    children = rng.spawn(n)
    results: list[Any] = [None] * n
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, desc="tasks", unit="state")
    if workers == 1:
        _init_worker(world_config, demo_nodes, settings)
        try:
            for i, child in enumerate(children):
                results[i] = _make_task(i, child)
                if bar is not None:
                    bar.update()
        finally:
            _WORKER.clear()
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(workers, ctx, _init_worker, (world_config, demo_nodes, settings)) as pool:
            futures = [pool.submit(_make_task, i, child) for i, child in enumerate(children)]
            for fut in as_completed(futures):
                res = fut.result()
                results[res[0]] = res
                if bar is not None:
                    bar.update()
    if bar is not None:
        bar.close()
    meta = {
        "command": command if command is not None else shlex.join(["ttviz", *sys.argv[1:]]),
        "n": n,
        "library_demos": len(library.demos),
        "library_initial_nodes_sha256": library_digest(library),
        "library_meta_command": library.meta.get("command"),
        "settings": {k: getattr(settings, k) for k in PerturbationSettings.__dataclass_fields__},
        "world_config": repr(world_config) if world_config is not None else "RopeConfig()",
    }
    return TaskSet(
        initial_nodes=np.stack([r[1] for r in results]),
        seeds=np.array([r[2] for r in results], dtype=np.uint64),
        source_demo=np.array([r[3] for r in results], dtype=np.int64),
        theta=np.array([r[4] for r in results]),
        draws=np.array([r[5] for r in results], dtype=np.int64),
        meta=meta,
    )
