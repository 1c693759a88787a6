"""The app's state: what is selected, what has been computed (typed cache keys), what is playing, and timings.

GUI callbacks only call the setters here (cheap, under the lock); the redraw loop reads snapshots and the
background jobs (`ttviz.app.jobs`) fill the caches. Nothing here touches viser.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Literal

from ttviz.app.compute import Quality
from ttviz.app.jobcache import JobCache
from ttviz.app.jobcache import JobFailure as JobFailure  # re-exported: the panels import it with the job keys
from ttviz.app.scene import CameraPreset, WarpMethod
from ttviz.app.scenes import SceneKey

if TYPE_CHECKING:
    from ttviz.app.compute import WarpView
    from ttviz.app.failures import AttemptReplay
    from ttviz.app.rollouts import Rollout
    from ttviz.app.scenes import TestScene
    from ttviz.library import Library, LibraryEntry

ViewName = Literal["registration", "rollout", "step"]  # step: a failed attempt's step as the attempt saw it


# ------------------------------------------------------------------------------------------- cache / job keys
@dataclass(frozen=True)
class SceneJob:
    """Simulate test scene `scene` (sim worker)."""

    scene: SceneKey


@dataclass(frozen=True)
class CostsJob:
    """Every library entry's selection cost to the scene's cloud (score worker)."""

    scene: SceneKey


@dataclass(frozen=True)
class HalfwayJob:
    """Make a derived state of `root` in simulation, halfway to the scene (sim worker)."""

    root: str
    scene: SceneKey


@dataclass(frozen=True)
class ViewJob:
    """One warp of `entry_id` onto the scene at `quality`; derived_id: the bootstrapped method's derived entry."""

    entry_id: str
    scene: SceneKey
    method: WarpMethod
    derived_id: str | None
    quality: Quality


@dataclass(frozen=True)
class ExecuteJob:
    """Execute a view's warped trajectory in MuJoCo; `started` makes every request its own job."""

    method: WarpMethod
    chain: tuple[str, ...]
    scene: SceneKey
    started: float


@dataclass(frozen=True)
class DownloadJob:
    """Transfer onto the scene's cloud and send the trajectory file to a browser; `started` as for ExecuteJob."""

    scene: SceneKey
    started: float


@dataclass(frozen=True)
class ReplayJob:
    """Replay failed attempt `index` of the run exactly (once: the replay is cached)."""

    index: int


@dataclass(frozen=True)
class StepViewJob:
    """The registration of step `step` of replayed failed attempt `index`, as the attempt saw it; entry: a
    runner-up's warp onto the same cloud instead of the chosen entry's (None: the chosen, what ran)."""

    index: int
    step: int
    entry: str | None = None


@dataclass(frozen=True)
class DemoJob:
    """The demonstration's own execution of the entry chosen at step `step` of failed attempt `index`."""

    index: int
    step: int


JobKey = SceneJob | CostsJob | HalfwayJob | ViewJob | ExecuteJob | ReplayJob | StepViewJob | DemoJob | DownloadJob


@dataclass(frozen=True)
class MadeState:
    """A derived entry made in simulation halfway to a test scene, and the library extended with it."""

    entry: LibraryEntry
    library: Library


@dataclass(frozen=True)
class JobCaches:
    """One keyed cache per job type (read and written under `AppState.lock`)."""

    scenes: JobCache[SceneJob, TestScene] = field(default_factory=JobCache)
    costs: JobCache[CostsJob, dict[str, float]] = field(default_factory=JobCache)
    made: JobCache[HalfwayJob, MadeState] = field(default_factory=JobCache)
    views: JobCache[ViewJob, WarpView] = field(default_factory=JobCache)
    executions: JobCache[ExecuteJob, Rollout] = field(default_factory=JobCache)
    downloads: JobCache[DownloadJob, str] = field(default_factory=JobCache)  # the file name sent
    replays: JobCache[ReplayJob, AttemptReplay] = field(default_factory=JobCache)
    step_views: JobCache[StepViewJob, WarpView] = field(default_factory=JobCache)
    demos: JobCache[DemoJob, Rollout] = field(default_factory=JobCache)

    def of(self, key: JobKey) -> JobCache[Any, Any]:
        """The cache of `key`'s job type."""
        return getattr(self, _CACHE_OF[type(key)])  # type: ignore[no-any-return]

    @property
    def busy(self) -> bool:
        return any(getattr(self, name).busy for name in _CACHE_OF.values())

    def copy(self) -> JobCaches:
        return JobCaches(**{name: getattr(self, name).copy() for name in _CACHE_OF.values()})


_CACHE_OF: dict[type, str] = {
    SceneJob: "scenes",
    CostsJob: "costs",
    HalfwayJob: "made",
    ViewJob: "views",
    ExecuteJob: "executions",
    DownloadJob: "downloads",
    ReplayJob: "replays",
    StepViewJob: "step_views",
    DemoJob: "demos",
}


# ------------------------------------------------------------------------------------------- requests
@dataclass(frozen=True)
class Execute:
    """Execute the selected method's warp (waits for its execution-quality fit)."""


@dataclass(frozen=True)
class Replay:
    """Replay failed attempt `index` of the run and play it whole."""

    index: int


@dataclass(frozen=True)
class PlayStep:
    """Play step `step` of failed attempt `index` beside the demonstration's own execution of its chosen entry."""

    index: int
    step: int


@dataclass(frozen=True)
class OpenRecording:
    """Open the Rerun recording of failed attempt `index` in the Rerun viewer."""

    index: int


@dataclass(frozen=True)
class Download:
    """Send the selected scene's trajectory file through `send(file name, bytes)` (a browser's download)."""

    send: Callable[[str, bytes], None]


Request = Execute | Replay | PlayStep | OpenRecording | Download


@dataclass(frozen=True)
class ScanFile:
    """An uploaded (or `--cloud`) cloud file: its name, bytes and the units of its coordinates."""

    name: str
    data: bytes
    units: Literal["m", "mm"] = "m"


@dataclass(frozen=True)
class FailureFilter:
    """Which failed attempts are listed; None: any."""

    cause: str | None = None
    variant: str | None = None
    snapshot: str | None = None
    set: str | None = None


# ------------------------------------------------------------------------------------------- the state
@dataclass(frozen=True)
class Selection:
    """Everything the registration view depends on. derived_id None = the nearest derived entry."""

    entry_id: str | None = None
    scene_key: SceneKey = ("task", 0, 0)
    method: WarpMethod = "tps_rpm"
    side_by_side: bool = False
    derived_id: str | None = None
    show_corr: bool = True
    corr_threshold: float = 0.2
    view: ViewName = "registration"
    camera: CameraPreset = "top"
    attempt: int | None = None  # the failed attempt picked (index into the run's failures)
    step: int = 0  # its step shown by the step view
    shown: str | None = None  # the step view's runner-up whose warp is drawn (None: the chosen entry)


@dataclass(frozen=True)
class RedrawTiming:
    """One selection change: from the callback to the end of the redraw that showed it.

    total_ms includes waiting for the worker's computation (compute_ms: the slowest fit drawn); draw_ms is viser's.
    """

    what: str
    quality: Quality  # "preview" (first draw, fast fits) or "execution" (the fits a transfer applies)
    total_ms: float
    compute_ms: float
    draw_ms: float


@dataclass
class AppState:
    selection: Selection = field(default_factory=Selection)
    version: int = 0  # bumped by every selection change
    changed_at: float = field(default_factory=time.perf_counter)
    changed_what: str = "start"
    jobs: JobCaches = field(default_factory=JobCaches)  # filled by the background jobs
    scans: list[ScanFile] = field(default_factory=list)  # ("scan", i) is scans[i]
    requests: list[Request] = field(default_factory=list)
    failure_filter: FailureFilter = field(default_factory=FailureFilter)
    # Rollout playback.
    rollout: Rollout | None = None
    rollout_version: int = 0
    frame: int = 0
    playing: bool = False
    speed: float = 1.0
    # Messages shown in the GUI. A failure's error stays shown until the selection changes (a later job that
    # succeeds does not clear it); load_errors stay shown while nothing else is wrong.
    status: str = "starting"
    error: str = ""
    load_errors: str = ""
    timings: list[RedrawTiming] = field(default_factory=list)
    frames_drawn: int = 0
    lock: threading.RLock = field(default_factory=threading.RLock)

    def select(self, what: str, **changes: object) -> None:
        """Change the selection (from a GUI callback); the loop redraws."""
        with self.lock:
            old = self.selection
            new = replace(old, **changes)  # type: ignore[arg-type]
            if new == old:
                return
            if (new.attempt, new.step) != (old.attempt, old.step):
                new = replace(new, shown=changes.get("shown"))  # type: ignore[arg-type]
                # The failure browser owns its context: a rollout of another attempt (or step) is not shown.
                r = self.rollout
                if r is not None and (new.attempt != old.attempt or (r.step is not None and r.step != new.step)):
                    self.clear_rollout()
            self.selection = new
            self.version += 1
            self.changed_at = time.perf_counter()
            self.changed_what = what
            self.error = self.load_errors

    def set_filter(self, **changes: str | None) -> None:
        with self.lock:
            self.failure_filter = replace(self.failure_filter, **changes)  # type: ignore[arg-type]

    def snapshot(self) -> tuple[Selection, int]:
        with self.lock:
            return self.selection, self.version

    def add_scan(self, scan: ScanFile) -> SceneKey:
        """Keep an uploaded cloud file; its scene key (select it to show it)."""
        with self.lock:
            self.scans.append(scan)
            return ("scan", len(self.scans) - 1)

    def request(self, request: Request) -> None:
        """Ask the loop for work that is more than a selection change (execute, replay, download, ...)."""
        with self.lock:
            self.requests.append(request)

    def set_frame(self, frame: int) -> None:
        with self.lock:
            if self.rollout is not None:
                self.frame = max(0, min(int(frame), len(self.rollout.times) - 1))

    def step(self, delta: int) -> None:
        with self.lock:
            self.playing = False
            self.set_frame(self.frame + delta)

    def toggle_play(self) -> None:
        with self.lock:
            if self.rollout is None:
                return
            if not self.playing and self.frame >= len(self.rollout.times) - 1:
                self.frame = 0
            self.playing = not self.playing

    def set_rollout(self, rollout: Rollout) -> None:
        with self.lock:
            self.rollout = rollout
            self.rollout_version += 1
            self.frame = 0
            self.playing = False

    def clear_rollout(self) -> None:
        with self.lock:
            self.rollout = None
            self.rollout_version += 1
            self.frame = 0
            self.playing = False

    def set_status(self, status: str, *, error: str | None = None) -> None:
        with self.lock:
            self.status = status
            if error is not None:
                self.error = error
