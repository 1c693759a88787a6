"""Background jobs of the app: five single-thread workers, each job keyed by a typed key of `ttviz.app.state`.

sim owns the `RopeWorld` (test scenes, states made halfway, rollouts: MuJoCo data is not shared); replay re-runs
a failed attempt in its own world (seconds of MuJoCo, started as soon as the attempt is picked); fit runs
execution-setting TPS-RPM; fast runs previews and known-correspondence fits; score computes every entry's
selection cost (~1 s for 100 entries). Slow work so never delays a preview. A job runs once per key; its result
is kept in its type's `JobCache` under the state's lock, and its failure is shown in the app (it keeps serving).
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from typing import TYPE_CHECKING, Literal, TypeVar

import numpy as np

from ttviz.app import compute, plan, rollouts, scans, scene, scenes
from ttviz.app.state import (
    AppState,
    CostsJob,
    DemoJob,
    DownloadJob,
    ExecuteJob,
    HalfwayJob,
    JobFailure,
    JobKey,
    MadeState,
    ReplayJob,
    SceneJob,
    StepViewJob,
    ViewJob,
)
from ttviz.errors import TtvizError

if TYPE_CHECKING:
    from ttviz.app.compute import WarpView
    from ttviz.app.failures import AttemptReplay, RunContext
    from ttviz.app.rollouts import Rollout
    from ttviz.app.scenes import TestScene
    from ttviz.library import Library, LibraryEntry
    from ttviz.sim import RopeWorld
    from ttviz.tasks import TaskSet

Pool = Literal["sim", "fit", "fast", "score", "replay"]
_T = TypeVar("_T")
RECORD_FPS = 30.0


def pool_for(key: JobKey) -> Pool:
    """The worker a job runs on."""
    if isinstance(key, CostsJob | DownloadJob):
        return "score"
    if isinstance(key, ViewJob):
        return "fit" if key.quality == "execution" and compute.previewed(key.method) else "fast"
    if isinstance(key, StepViewJob):
        return "fit"
    if isinstance(key, ReplayJob):  # a replay builds its own RopeWorld: it never holds up a test scene
        return "replay"
    return "sim"


class Jobs:
    """Submits keyed jobs to the workers; `wanted` (the view fits the current selection draws) is set by the loop."""

    def __init__(self, state: AppState, library: Library | None, tasks: TaskSet | None, run: RunContext | None) -> None:
        self.state = state
        self.library = library
        self.tasks = tasks
        self.run = run
        self.wanted: frozenset[ViewJob] = frozenset()
        self.done_at: dict[int, float] = {}  # id(view) -> when its fit finished (redraw timings)
        self._world: RopeWorld | None = None
        names: tuple[Pool, ...] = ("sim", "fit", "fast", "score", "replay")
        self._pools = {name: ThreadPoolExecutor(1, thread_name_prefix=f"ttviz-{name}") for name in names}

    def shutdown(self) -> None:
        for pool in self._pools.values():
            pool.shutdown(wait=True, cancel_futures=True)

    def world(self) -> RopeWorld:
        """The sim worker's rope world (built on first use)."""
        if self._world is None:
            from ttviz.sim import RopeWorld

            self._world = RopeWorld()
        return self._world

    # ---- the registration view's jobs

    def submit(self, key: SceneJob | CostsJob | HalfwayJob | ViewJob) -> None:
        """Start a job the registration plan asked for (`ttviz.app.plan`)."""
        st = self.state
        if isinstance(key, SceneJob):
            self._submit(key, f"simulating {scenes.scene_label(key.scene, self.state.scans)}", lambda: self._scene(key))
            return
        test = st.jobs.scenes[SceneJob(key.scene)]
        if isinstance(key, CostsJob):
            library = self._library()
            self._submit(key, "scoring library entries", lambda: self._costs(library, test))
        elif isinstance(key, HalfwayJob):
            library = self._library()
            root = library.get(key.root)
            self._submit(
                key,
                f"making a derived state of {root.id} halfway to {test.label}",
                lambda: self._halfway(library, root, test),
            )
        else:
            self._submit(
                key,
                f"{scene.WARP_LABELS[key.method]} ({key.quality}): {key.entry_id} → {test.label}",
                lambda: self._view(key, test),
                stored=lambda v: self.done_at.__setitem__(id(v), time.perf_counter()),
                wanted=lambda: key in self.wanted,
            )

    def _scene(self, key: SceneJob) -> TestScene:
        kind, value = key.scene[:2]
        if kind == "task":
            if self.tasks is None:
                raise TtvizError("test scene: no task set is loaded")
            made = scenes.task_scene(self.world(), self.tasks, value, run_seed=key.scene[-1])
        elif kind == "scan":
            made = scans.scan_test_scene(self._library(), value, self.state.scans[value])
        else:
            made = scenes.seed_scene(self.world(), self._library(), value)
        return made

    def _halfway(self, library: Library, root: LibraryEntry, test: TestScene) -> MadeState:
        made = compute.intermediate_entry(self.world(), library, root, test)
        return MadeState(made, library.with_entries([made]))

    @staticmethod
    def _costs(library: Library, test: TestScene) -> dict[str, float]:
        c = scenes.selection_costs(library.entries, test)
        return {e.id: float(v) for e, v in zip(library.entries, c, strict=True)}

    def _view(self, key: ViewJob, test: TestScene) -> WarpView:
        with self.state.lock:
            library = plan.view_library(key.derived_id, self._library(), self.state.jobs.made.values())
        derived = library.get(key.derived_id) if key.derived_id is not None else None
        entry = library.get(key.entry_id)
        return compute.warp_view(library, entry, test, key.method, derived=derived, quality=key.quality)

    # ---- rollouts

    def execute(self, test: TestScene, view: WarpView) -> None:
        """Execute `view`'s warped trajectory from `test` in MuJoCo; the rollout view shows it when done."""
        self._submit(
            ExecuteJob(view.method, view.chain, test.key, time.monotonic()),
            f"executing {scene.WARP_LABELS[view.method]} transfer in MuJoCo",
            lambda: rollouts.execute_view(self.world(), test, view, record_fps=RECORD_FPS),
            stored=lambda rollout: self._show(rollout, "rollout ready"),
        )

    def replay(self, index: int) -> None:
        """Replay failed attempt `index` of the run exactly (cached in `state.jobs.replays`)."""
        from ttviz.app import failures

        if self.run is None:
            raise TtvizError("replay: no run directory is open")
        run = self.run
        n = len(run.failures[index].record.steps)
        label = f"replaying failed attempt #{index} ({n} step{'s' if n != 1 else ''} in MuJoCo)"
        self._submit(ReplayJob(index), label, lambda: failures.replay(run, index, record_fps=RECORD_FPS))

    def step_view(self, key: StepViewJob, rep: AttemptReplay) -> None:
        """The registration of a replayed attempt's step, or of a runner-up onto its cloud (`state.jobs.step_views`)."""
        from ttviz.app import failures

        step = rep.record.steps[key.step]
        if key.entry is not None:
            step = replace(step, chosen=key.entry)
        self._submit(
            key,
            f"fitting {step.chosen} for step {key.step} of failed attempt #{key.index}",
            lambda: compute.attempt_step_view(rep.library, step, rep.record.policy, failures.step_scene(rep, key.step)),
        )

    def demonstration(self, key: DemoJob, rep: AttemptReplay) -> None:
        """The demonstration's own execution of the step's chosen entry (cached in `state.demos`)."""
        entry = rep.library.get(rep.record.steps[key.step].chosen)
        self._submit(
            key,
            f"executing demonstration {entry.id}",
            lambda: rollouts.demonstration_rollout(self.world(), entry, record_fps=RECORD_FPS),
        )

    def download(self, test: TestScene, send: Callable[[str, bytes], None]) -> None:
        """Transfer onto `test`'s cloud as `ttviz transfer` does and send the trajectory file via `send`."""
        library = self._library()
        scan = self.state.scans[test.key[1]] if test.key[0] == "scan" else None
        self._submit(
            DownloadJob(test.key, time.monotonic()),
            f"transferring onto {test.label} for the download",
            lambda: self._send(scans.trajectory_file(library, test, scan), send),
        )

    @staticmethod
    def _send(file: tuple[str, bytes], send: Callable[[str, bytes], None]) -> str:
        send(*file)
        return file[0]

    def _show(self, rollout: Rollout, what: str) -> None:
        self.state.set_rollout(rollout)
        self.state.select(what, view="rollout")

    # ---- the one submission path

    def _library(self) -> Library:
        if self.library is None:
            raise TtvizError("no library is loaded")
        return self.library

    def _submit(
        self,
        key: JobKey,
        label: str,
        fn: Callable[[], _T],
        *,
        stored: Callable[[_T], None] | None = None,
        wanted: Callable[[], bool] | None = None,
    ) -> None:
        """Run `fn` once per key on its worker; keep its result in the key's cache (then call `stored`); show a
        failure in the app.

        wanted: checked when the job starts; a job nobody needs any more (the selection moved on) is dropped.
        """
        st = self.state
        cache = st.jobs.of(key)
        with st.lock:
            if not cache.claim(key):
                return

        def job() -> None:
            if wanted is not None and not wanted():
                with st.lock:
                    cache.release(key)
                return
            st.set_status(label + " …")
            try:
                result = fn()
            except (TtvizError, ValueError, np.linalg.LinAlgError) as exc:
                self._failed(key, JobFailure(str(exc)), f"{label}: {exc}")
                return
            except Exception as exc:  # an unexpected fault must not kill the app: show it, keep serving
                traceback.print_exc()
                self._failed(key, JobFailure(repr(exc), internal=True), f"{label}: internal error {exc!r}")
                return
            with st.lock:
                cache.put(key, result)
                busy = st.jobs.busy
            if stored is not None:
                stored(result)
            st.set_status("working …" if busy else "ready")

        self._pools[pool_for(key)].submit(job)

    def _failed(self, key: JobKey, failure: JobFailure, message: str) -> None:
        with self.state.lock:
            self.state.jobs.of(key).fail(key, failure)
        self.state.set_status("ready", error=message)
