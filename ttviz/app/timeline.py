"""A rollout's events as the timeline lists them (no viser): one line per event on the simulator clock, repeated
slips of one gripper collapsed into one line with their span and count, and the line the playback is at.

Every time shown is the simulator's (`GraspEvent.time`: seconds since the attempt's rope was laid), the clock of
`ttviz explain`'s step text, so the step text, the replay and a step played beside its demonstration agree.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ttviz.app import scene

if TYPE_CHECKING:
    from ttviz.app.rollouts import TimelineEvent

COLLAPSED = frozenset({"slip"})  # a slip storm is one line, not 35


@dataclass(frozen=True)
class TimelineLine:
    """Events first..last (indices into the rollout's events) of one kind and gripper, from start to end (s)."""

    kind: str
    gripper: str
    start: float
    end: float
    first: int
    last: int

    @property
    def count(self) -> int:
        return self.last - self.first + 1

    def label(self, n: int) -> str:
        """`n. 3.50 s · grasp · left`, or `n. 3.10–4.20 s · slip ×35 · left` for a collapsed run."""
        if self.count == 1:
            return f"{n}. {self.start:.2f} s · {self.kind} · {self.gripper}"
        return f"{n}. {self.start:.2f}–{self.end:.2f} s · {self.kind} ×{self.count} · {self.gripper}"


def timeline(events: Sequence[TimelineEvent]) -> tuple[TimelineLine, ...]:
    """The events (in time order) as lines; consecutive events of a `COLLAPSED` kind merge into one line, whichever
    gripper slipped (both grippers' slips interleave in a storm): `gripper` then lists them ("left, right")."""
    lines: list[TimelineLine] = []
    for i, ev in enumerate(events):
        prev = lines[-1] if lines else None
        if prev is not None and ev.kind in COLLAPSED and prev.kind == ev.kind:
            grippers = ", ".join(sorted({*prev.gripper.split(", "), ev.gripper}))
            lines[-1] = TimelineLine(prev.kind, grippers, prev.start, float(ev.time), prev.first, i)
        else:
            lines.append(TimelineLine(ev.kind, ev.gripper, float(ev.time), float(ev.time), i, i))
    return tuple(lines)


def line_frames(lines: Sequence[TimelineLine], times: np.ndarray) -> np.ndarray:
    """(L,) the frame each line's first event has happened by (where Jump to event goes)."""
    return np.array([scene.frame_of_event(times, line.start) for line in lines], dtype=np.int64)


def current_line(frames: np.ndarray, frame: int, n_frames: int) -> int:
    """The line playback is at: the last one whose frame is reached (`line_frames`), -1 before the first; at the
    last frame every line has happened (an event after the last recorded frame is reached there too)."""
    if frame >= n_frames - 1:
        return len(frames) - 1
    return int(np.searchsorted(frames, frame, side="right")) - 1
