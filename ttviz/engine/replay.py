"""Replay a stored attempt of a run directory exactly (for checking a run; the app replays through the same
`ttviz.engine.context.attempt_context`)."""

from __future__ import annotations

from pathlib import Path

from ttviz.engine.attempt import replay_attempt
from ttviz.engine.context import attempt_context, open_run
from ttviz.engine.records import AttemptRecord


def replay_from_run(
    run_dir: str | Path, key: str, *, record_fps: float | None = 10.0, world: object = None
) -> AttemptRecord:
    """Re-run attempt `key` of a run with the inputs it recorded; returns the fresh `AttemptRecord` (payload:
    clouds, nodes, frames). Raises SimulationError if it does not reproduce the stored outcome."""
    ctx = attempt_context(open_run(run_dir), key)
    if world is None:
        from ttviz.sim import RopeWorld

        world = RopeWorld()
    return replay_attempt(world, ctx.library, ctx.initial_nodes, ctx.record, stats=ctx.stats, record_fps=record_fps)
