"""The demonstrations: their initial ropes, library generation (each candidate tied, replayed open-loop and kept
only if the replay ties the same knot from the same states) and verification of a stored library."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from ttviz.errors import InvalidInputError
from ttviz.expert.plan import DEFAULT_SETTINGS, N_STEPS, ExpertSettings
from ttviz.expert.steps import DemoReplay, ExpertRun, replay, tie_overhand

if TYPE_CHECKING:
    from ttviz.library import Library, LibraryEntry
    from ttviz.sim import RopeWorld


InitialKind = Literal["straight", "curved", "s_shape", "u_shape"]
INITIAL_KINDS: tuple[InitialKind, ...] = ("straight", "curved", "s_shape", "u_shape")


# Initial ropes are drawn inside this half-extent (x, y) of the table centre, the whole 1.6 x 1.2 m table of earlier
# versions: the table now has room around them, so a rope dragged towards an edge stays on it.
INITIAL_AREA = (0.8, 0.6)


def initial_rope(
    kind: InitialKind,
    rng: np.random.Generator,
    *,
    length: float = 1.0,
    n_nodes: int = 51,
    half_table: tuple[float, float] = INITIAL_AREA,
    margin: float = 0.15,
    max_offset: tuple[float, float] = (0.2, 0.15),
    height: float = 0.008,
) -> np.ndarray:
    """(n_nodes, 3) rope of `kind` with random bends, rotation and position, `margin` inside the table.

    The shape comes from a curvature profile along the rope (straight 0; curved: one bend of 60-180°; s_shape: two
    opposite bends of 60-135° each; u_shape: a 180° turn over 20-45 cm between straight arms) plus smooth noise
    (random low-frequency curvature); it is rotated uniformly and its centre placed within `max_offset` of the
    table centre.
    """
    if kind not in INITIAL_KINDS:
        raise InvalidInputError(f"kind: expected one of {INITIAL_KINDS}, got {kind!r}")
    s = np.linspace(0.0, length, n_nodes)
    f = s / length
    if kind == "straight":
        kappa = np.zeros_like(s)
    elif kind == "curved":
        kappa = np.full_like(s, rng.uniform(math.pi / 3, math.pi) / length)
    elif kind == "s_shape":
        turn = rng.uniform(math.pi / 3, 0.75 * math.pi, 2) / (length / 2)
        kappa = np.where(f < 0.5, turn[0], -turn[1])
    else:
        arc = rng.uniform(0.2, 0.45) * length
        mid = rng.uniform(0.4, 0.6) * length
        kappa = np.where(np.abs(s - mid) < arc / 2, math.pi / arc, 0.0)
    kappa = kappa * rng.choice([-1.0, 1.0])
    for k in range(1, 4):  # smooth noise: a few low-frequency curvature waves
        kappa = kappa + rng.normal(0.0, 0.8 / k) * np.sin(k * math.pi * f + rng.uniform(0, 2 * math.pi))
    ds = np.diff(s)
    heading = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    seg = np.stack([np.cos(heading[:-1] + 0.5 * np.diff(heading)), np.sin(heading[:-1] + 0.5 * np.diff(heading))], 1)
    xy = np.vstack([[0.0, 0.0], np.cumsum(seg * ds[:, None], axis=0)])
    xy -= 0.5 * (xy.min(axis=0) + xy.max(axis=0))
    hx, hy = half_table
    for _ in range(1000):
        a = rng.uniform(0, 2 * math.pi)
        R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        p = xy @ R.T
        p -= 0.5 * (p.min(axis=0) + p.max(axis=0))
        room = np.array([hx, hy]) - margin - 0.5 * (p.max(axis=0) - p.min(axis=0))
        if np.all(room >= 0):
            lim = np.minimum(room, max_offset)
            p += rng.uniform(-lim, lim)
            return np.column_stack([p, np.full(n_nodes, height)])
    raise InvalidInputError(f"kind: no rotation of this {kind} rope fits on the table with margin {margin}")


# ---------------------------------------------------------------------------------------------------------------
# Demonstration libraries


@dataclass(frozen=True)
class Candidate:
    """One initial state offered to the expert: index (its SeedSequence child), kind, outcome.

    outcome: "accepted" (tied, and the open-loop replay tied too), "expert_failed" or "replay_failed".
    identical: the replay reproduced the expert's rope states bit for bit (only meaningful when both ran).
    """

    index: int
    kind: InitialKind
    outcome: Literal["accepted", "expert_failed", "replay_failed"]
    detail: str | None
    initial_nodes: np.ndarray
    run: ExpertRun
    replay: DemoReplay | None
    identical: bool


def make_candidate(
    world: RopeWorld, seed: int, index: int, *, settings: ExpertSettings = DEFAULT_SETTINGS
) -> Candidate:
    """Draw initial state `index` of `seed` (kind cycles through INITIAL_KINDS), let the expert tie it, and replay
    the executed trajectories open-loop from the same state (exactly as `ttviz demos verify` does)."""
    shape_seq, replay_seq = _candidate_seeds(seed, index)
    rng = np.random.default_rng(shape_seq)
    kind = INITIAL_KINDS[index % len(INITIAL_KINDS)]
    c = world.config
    shape = initial_rope(kind, rng, length=c.length, n_nodes=c.n_vertices, half_table=INITIAL_AREA)
    # The demonstration starts from reset(initial_nodes), so replays start from exactly the same state.
    world.reset(shape)
    initial = world.rope_nodes()
    run = tie_overhand(world, initial, rng, settings=settings)
    if not run.tied:
        detail = run.failure or f"determinant {run.steps[-1].determinant_after} after the last step"
        return Candidate(index, kind, "expert_failed", detail, initial, run, None, False)
    rp = replay(world, initial, [st.trajectory for st in run.steps], np.random.default_rng(replay_seq))
    identical = (
        rp.sim_error is None
        and all(np.array_equal(a, st.nodes) for a, st in zip(rp.nodes, run.steps, strict=True))
        and np.array_equal(rp.final_nodes, run.final_nodes)
    )
    if not rp.tied:
        detail = rp.sim_error or f"determinants {list(rp.determinants)} in the open-loop replay"
        return Candidate(index, kind, "replay_failed", detail, initial, run, rp, identical)
    return Candidate(index, kind, "accepted", None, initial, run, rp, identical)


def _candidate_seeds(seed: int, index: int) -> list[np.random.SeedSequence]:
    """[the initial shape's and the expert's, the replay's observations'] seeds of candidate `index` of `seed`."""
    return np.random.SeedSequence(seed).spawn(index + 1)[index].spawn(2)


def with_original_counts(library: Library, *, world_config: object = None) -> Library:
    """`library` with every original entry's `cell_counts` (as `generate_library` now records them): the
    observations its demonstration's replay made when the library was generated, drawn again from the same
    generator at the entry's stored rope (the observation depends on nothing else), each checked to give the stored
    cloud bit for bit. Derived entries are kept as they are. Raises InvalidInputError naming the entry if a cloud
    differs (a library generated by other code or another world configuration) or the meta lacks the generation
    seeds."""
    from dataclasses import replace

    from ttviz.library import Library
    from ttviz.sim import RopeConfig
    from ttviz.sim.observe import surface_cells

    config = RopeConfig() if world_config is None else world_config
    meta = library.meta
    demos = meta.get("demos")
    if not isinstance(meta.get("seed"), int) or not isinstance(demos, list):
        raise InvalidInputError(
            "library meta: fields 'seed' and 'demos': expected the generation seed and the demonstrations' candidates "
            "(only a generated library's observations can be drawn again)"
        )
    candidates = {d.get("id"): d.get("candidate") for d in demos if isinstance(d, dict)}
    seed = meta["seed"]
    counted: dict[str, LibraryEntry] = {}
    for demo in library.demos:
        if not isinstance(candidates.get(demo.id), int):
            raise InvalidInputError(f"library meta: field 'demos': no candidate index for demo {demo.id!r}")
        rng = np.random.default_rng(_candidate_seeds(seed, candidates[demo.id])[1])
        for entry_id in demo.entry_ids:
            entry = library.get(entry_id)
            (cloud,), counts = surface_cells(entry.nodes, config, rng, 1)
            if not np.array_equal(cloud, entry.cloud):
                raise InvalidInputError(
                    f"entry {entry_id!r}: field 'cloud': the replay's observation drawn again is not the stored cloud "
                    "(a library from other code or another world configuration)"
                )
            counted[entry_id] = replace(entry, cell_counts=counts)
    return Library(tuple(counted.get(e.id, e) for e in library.entries), library.demos, library.meta)


_WORKER: dict[str, object] = {}


def _init_worker(world_config: object, settings: ExpertSettings) -> None:
    from ttviz.sim import RopeWorld

    _WORKER["world"] = RopeWorld(world_config)  # type: ignore[arg-type]
    _WORKER["settings"] = settings


def _run_job(fn: Callable[..., Any], args: tuple) -> Any:
    return fn(_WORKER["world"], _WORKER["settings"], *args)


def _pool_map(
    fn: Callable[..., Any], jobs: list[tuple], world_config: object, settings: ExpertSettings, workers: int
) -> Iterator[Any]:
    """Yield fn(world, settings, *job) for each job in order, up to 2 * workers in flight in worker processes
    (each with its own world); workers <= 1 runs in this process."""
    if workers <= 1:
        _init_worker(world_config, settings)
        try:
            for job in jobs:
                yield _run_job(fn, job)
        finally:
            _WORKER.clear()
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(workers, ctx, _init_worker, (world_config, settings)) as pool:
        pending = [pool.submit(_run_job, fn, job) for job in jobs[: 2 * workers]]
        nxt = len(pending)
        while pending:
            result = pending.pop(0).result()
            if nxt < len(jobs):
                pending.append(pool.submit(_run_job, fn, jobs[nxt]))
                nxt += 1
            yield result


def _candidate_job(world: RopeWorld, settings: ExpertSettings, seed: int, index: int) -> Candidate:
    return make_candidate(world, seed, index, settings=settings)


@dataclass(frozen=True)
class GenerationReport:
    """Candidates tried in order until n were accepted (expert success = tied / tried)."""

    candidates: tuple[Candidate, ...]

    @property
    def expert_tied(self) -> int:
        return sum(c.outcome != "expert_failed" for c in self.candidates)

    @property
    def accepted(self) -> int:
        return sum(c.outcome == "accepted" for c in self.candidates)


def generate_library(
    n: int,
    seed: int,
    *,
    settings: ExpertSettings = DEFAULT_SETTINGS,
    world_config: object = None,
    workers: int = 2,
    max_candidates: int | None = None,
    command: str | None = None,
    progress: bool = False,
) -> tuple[Library, GenerationReport]:
    """Demonstrate on initial states 0, 1, 2, ... of `seed` until n are accepted; the result (and its bytes on
    disk) depends only on n, seed, settings and the world configuration, not on `workers`."""
    from ttviz.library import Demonstration, Library, LibraryEntry
    from ttviz.sim import RopeConfig

    if not isinstance(n, int) or n < 1:
        raise InvalidInputError(f"n: expected a positive integer, got {n!r}")
    world_config = RopeConfig() if world_config is None else world_config
    limit = max_candidates if max_candidates is not None else 2 * n + 10
    jobs = [(seed, i) for i in range(limit)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, desc="demonstrations", unit="demo")
    tried: list[Candidate] = []
    for cand in _pool_map(_candidate_job, jobs, world_config, settings, workers):
        tried.append(cand)
        if bar is not None:
            bar.set_postfix_str(f"tried {len(tried)}")
            if cand.outcome == "accepted":
                bar.update()
        if sum(c.outcome == "accepted" for c in tried) == n:
            break
    if bar is not None:
        bar.close()
    report = GenerationReport(tuple(tried))
    if report.accepted < n:
        raise InvalidInputError(f"n: only {report.accepted} of {len(tried)} initial states gave a demonstration")
    entries, demos, demo_meta = [], [], []
    for k, cand in enumerate(c for c in tried if c.outcome == "accepted"):
        assert cand.replay is not None
        demo_id = f"demo{k:02d}"
        ids = tuple(f"{demo_id}.step{j}" for j in range(N_STEPS))
        for j, (eid, st) in enumerate(zip(ids, cand.run.steps, strict=True)):
            rp = cand.replay
            entries.append(
                LibraryEntry(eid, j, None, eid, rp.clouds[j], rp.nodes[j], st.trajectory, cell_counts=rp.cell_counts[j])
            )
        demos.append(Demonstration(demo_id, cand.initial_nodes, ids))
        dets = list(cand.replay.determinants)
        demo_meta.append(
            {
                "id": demo_id,
                "candidate": cand.index,
                "kind": cand.kind,
                "determinants": dets,
                "tied_after_step": next(j for j, d in enumerate(dets) if d == 3),
                "replay_identical": cand.identical,
            }
        )
    import dataclasses

    import mujoco

    meta = {
        "command": command if command is not None else f"ttviz demos generate --n {n} --seed {seed}",
        "generator": "ttviz.expert.generate_library",
        "n": n,
        "seed": seed,
        "mujoco": mujoco.__version__,
        "expert_settings": dataclasses.asdict(settings),
        "rope_config": dataclasses.asdict(world_config),
        "candidates_tried": len(tried),
        "expert_tied": report.expert_tied,
        "replay_rejected": sum(c.outcome == "replay_failed" for c in tried),
        "failures": [
            {"candidate": c.index, "kind": c.kind, "outcome": c.outcome, "detail": c.detail}
            for c in tried
            if c.outcome != "accepted"
        ],
        "demos": demo_meta,
    }
    return Library(tuple(entries), tuple(demos), meta), report


@dataclass(frozen=True)
class DemoCheck:
    """`ttviz demos verify` result of one demonstration: the open-loop replay, and whether its rope states at each
    step start equal the stored entry nodes bit for bit."""

    demo_id: str
    replay: DemoReplay
    identical: bool

    @property
    def tied(self) -> bool:
        return self.replay.tied


def _verify_job(
    world: RopeWorld, settings: ExpertSettings, demo_id: str, initial: np.ndarray, entries: list, seed: int
) -> DemoCheck:
    rp = replay(world, initial, [e.trajectory for e in entries], np.random.default_rng(seed))
    identical = rp.sim_error is None and all(np.array_equal(a, e.nodes) for a, e in zip(rp.nodes, entries, strict=True))
    return DemoCheck(demo_id, rp, identical)


def verify_library(library: Library, *, world_config: object = None, workers: int = 2) -> Iterator[DemoCheck]:
    """Replay every demonstration of `library` open-loop from its initial rope; yields results in demo order."""
    from ttviz.sim import RopeConfig

    world_config = RopeConfig() if world_config is None else world_config
    jobs = [(d.id, d.initial_nodes, [library.get(e) for e in d.entry_ids], k) for k, d in enumerate(library.demos)]
    return _pool_map(_verify_job, jobs, world_config, ExpertSettings(), workers)
