"""`ttviz bench app`: the inspection app's redraw times and rollout playback rate, measured without a browser.

Starts the app on the shipped library and tasks (or the given ones), changes the selection the way a user would
(method, entries, correspondence threshold and lines, side by side, test scenes), waiting after each change until
the execution fits are drawn, then executes a transfer and plays it back at real time. Prints one JSON object
(times in ms): first and final draw of each change, viser's share, playback frames/s and per-frame push time.
"""

from __future__ import annotations

import contextlib
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ttviz.app.app import App


@dataclass(frozen=True)
class BenchAppConfig:
    """Inputs and port of `ttviz bench app`."""

    library: Path | None = None
    """library directory (default: the shipped demos/default)"""
    tasks: Path | None = None
    """task-set file (default: the shipped tasks/eval.*)"""
    port: int = 8080
    """port to try first (the next free one is used when it is busy)"""
    timeout_s: float = 120.0
    """longest wait for one redraw or the rollout"""


def _wait(app: App, what: str, timeout: float) -> None:
    from ttviz.errors import TtvizError

    if not app.wait_drawn(timeout=timeout):
        raise TtvizError(f"bench app: {what} did not draw in {timeout:.0f} s ({app.state.error})")


def _wait_for(predicate: Callable[[], bool], timeout: float) -> bool:
    import time

    end = time.monotonic() + timeout
    while not predicate() and time.monotonic() < end:
        time.sleep(0.05)
    return predicate()


def measure(app: App, *, timeout: float = 120.0) -> dict[str, object]:
    """Drive `app` (started) through the selection changes and one rollout; the timings as one JSON-able dict."""
    import numpy as np

    from ttviz.app.jobs import RECORD_FPS
    from ttviz.app.state import Execute
    from ttviz.errors import TtvizError

    st = app.state
    if app.library is None:
        raise TtvizError(f"bench app: no library to measure with ({st.error})")
    entries = [e.id for e in app.library.entries]
    plan: list[tuple[str, dict[str, object]]] = [("method", {"method": "known"}), ("method", {"method": "tps_rpm"})]
    plan += [("entry", {"entry_id": e}) for e in entries[1:4]] + [("entry", {"entry_id": entries[0]})]
    plan += [("threshold", {"corr_threshold": 0.5}), ("correspondences", {"show_corr": False})]
    plan += [("side by side", {"side_by_side": True}), ("side by side", {"side_by_side": False})]
    n_tasks = len(app.tasks) if app.tasks is not None else 0
    plan += [("scene", {"scene_key": ("task", i, 0)}) for i in range(1, min(n_tasks, 3))]
    _wait(app, "the first view", timeout)
    changes = []
    for what, change in plan:
        n_before = len(st.timings)
        st.select(what, **change)
        _wait(app, f"the redraw after {what}", timeout)
        got = st.timings[n_before:]
        changes.append(
            {
                "what": what,
                "first_ms": got[0].total_ms,
                "final_ms": got[-1].total_ms,
                "draw_ms": max(t.draw_ms for t in got),
                "first_quality": got[0].quality,
            }
        )
    st.select("method", method="tps_rpm")
    _wait(app, "the TPS-RPM view", timeout)
    st.request(Execute())
    rollout_view = app.rollout_view
    if not _wait_for(lambda: st.rollout is not None and rollout_view.drawn[0] == st.rollout_version, timeout):
        raise TtvizError(f"bench app: the rollout did not finish in {timeout:.0f} s ({st.error})")
    rollout = st.rollout
    if rollout is None:  # narrows the type: the wait above saw it
        raise TtvizError("bench app: no rollout")
    st.toggle_play()
    _wait_for(lambda: not st.playing, timeout)
    reg = [c for c in changes if c["what"] != "scene"]
    scenes = [c for c in changes if c["what"] == "scene"]
    return {
        "bench": "app",
        "changes": changes,
        "registration_first_draw_ms_max": max(c["first_ms"] for c in reg),
        "registration_final_draw_ms_max": max(c["final_ms"] for c in reg),
        "scene_change_first_draw_ms_max": max((c["first_ms"] for c in scenes), default=None),
        "viser_draw_ms_max": max(c["draw_ms"] for c in changes),
        "rollout_frames": len(rollout.times),
        "rollout_sim_s": float(rollout.times[-1] - rollout.times[0]),
        "rollout_compute_s": rollout.wall_s,
        "playback_fps": rollout_view.playback_fps(),
        "record_fps": RECORD_FPS,
        "frame_draw_ms_median": float(np.median(rollout_view.frame_draw_ms)),
        "frame_draw_ms_max": float(np.max(rollout_view.frame_draw_ms)),
    }


def main(config: BenchAppConfig) -> int:
    from ttviz.app.app import App
    from ttviz.app.config import ViewConfig

    # viser's banner and goodbye go to stderr: stdout carries the JSON object alone.
    with contextlib.redirect_stdout(sys.stderr):
        app = App(ViewConfig(library=config.library, tasks=config.tasks, port=config.port)).start()
        try:
            result = measure(app, timeout=config.timeout_s)
        finally:
            app.stop()
    print(json.dumps(result, sort_keys=True))
    return 0
