"""Ray backend: work units as Ray tasks on a local Ray instance or a cluster; the driver alone writes files.

Each unit runs as a streaming Ray generator task that yields its attempt records as they finish, so the driver
receives them exactly as from the local pool. A unit whose worker died (killed, out of memory, node gone) or whose
work raised an exception other than a `TtvizError` is re-executed by Ray itself, up to `max_retries` times (the
run's --unit-retries): a crash comes back wrapped in `UnitCrash`, the one exception retried (`retry_exceptions`).
Ray replays a unit from its start and drops the records the driver has already received (attempts are
deterministic, so the replay is identical; the runner also ignores re-sent keys). A `TtvizError` is not retried,
and a unit whose retries ran out comes back "lost" if it delivered new records meanwhile (the driver then submits
its rest as a new task), else "failed". Task sets and snapshot libraries travel
through Ray's object store, so worker nodes need ttviz installed but no access to the driver's files. Ray is
imported lazily: it is the optional `ttviz[ray]` extra.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Iterator
from typing import Any

from ttviz.engine.backend import _SINGLE_THREAD_ENV, Execute, Message, Task, crash_cause
from ttviz.engine.records import AttemptRecord
from ttviz.engine.work import EvalTask, cache_inputs, execute_task
from ttviz.errors import InvalidInputError, MissingDependencyError, TtvizError
from ttviz.library import Library, load_library
from ttviz.tasks import TaskSet, load_tasks

INSTALL_HINT = "pip install 'ttviz[ray]'"
_ANSI = re.compile(r"\x1b\[[0-9;]*m")  # Ray colours its remote tracebacks


def import_ray() -> Any:
    """The `ray` module, or a one-line MissingDependencyError saying how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise MissingDependencyError(f"backend ray: Ray is not installed; install it with {INSTALL_HINT}") from exc
    return ray


class UnitCrash(Exception):
    """An exception of the work other than a `TtvizError`, as one line (`crash_cause`): Ray retries these."""


def _run_unit(execute: Execute, task: Task, tasks: TaskSet, *libraries: Library) -> Iterator[AttemptRecord]:
    """Worker side (one Ray task): seed this process's caches with the shipped inputs (an evaluation's libraries in
    the order of `EvalTask.libraries`), then run the unit.

    Ray reuses its worker processes, so the process-wide RopeWorld of `ttviz.engine.work` is built once per worker.
    """
    cache_inputs(
        tasks={task.tasks_file: tasks},
        libraries=dict(zip((path for _, path in task.libraries), libraries, strict=True))
        if isinstance(task, EvalTask)
        else {},
    )
    try:
        yield from execute(task)
    except TtvizError:
        raise
    except Exception as exc:
        raise UnitCrash(crash_cause(exc)) from exc


def _failure(exc: Exception, retries: int) -> str:
    """One line for a unit Ray gave up on: the work's own error, or Ray's (worker or node died) after its retries."""
    cause = getattr(exc, "cause", None)  # RayTaskError carries the exception the work raised
    if isinstance(cause, TtvizError):
        return " ".join(f"{type(cause).__name__}: {cause}".split())
    if isinstance(cause, UnitCrash):
        text = str(cause)
    else:
        lines = [line for line in _ANSI.sub("", str(exc)).splitlines() if line.strip()]
        text = f"{type(exc).__name__}: {lines[0].strip() if lines else ''}"
    return f"{text} (after {retries} Ray retries)"


class RayBackend:
    """Work units as Ray tasks, one CPU each.

    address None starts a local Ray instance with `workers` CPUs (no dashboard); "auto" or "HOST:PORT" joins a
    running cluster and uses all its CPUs (`workers` is then ignored). If Ray is already initialised in this process
    (a caller's own `ray.init`) that connection is used and left open on close. `execute` runs one unit on the
    worker (default: the engine's `execute_task`); `max_retries`: re-executions of a unit whose worker died or
    whose work crashed.
    """

    def __init__(
        self, *, workers: int, address: str | None = None, max_retries: int = 2, execute: Execute = execute_task
    ) -> None:
        if workers < 1:
            raise InvalidInputError(f"workers: expected >= 1, got {workers}")
        if max_retries < 0:
            raise InvalidInputError(f"max_retries: expected >= 0, got {max_retries}")
        ray = import_ray()
        self._ray = ray
        self.registration_threads = 1  # a task holds one of the cluster's CPUs
        self._owns = not ray.is_initialized()
        if self._owns:
            if address is None:
                ray.init(num_cpus=workers, include_dashboard=False)
            else:
                try:
                    ray.init(address=address)
                except ConnectionError as exc:
                    raise InvalidInputError(
                        f"address: cannot join a Ray cluster at {address!r} ({exc}); start one with `ray start --head`"
                    ) from exc
        self._remote = ray.remote(
            num_cpus=1,
            max_retries=max_retries,
            retry_exceptions=[UnitCrash],
            # One BLAS thread, as in the local pool: sums then do not depend on the machine's thread count.
            runtime_env={"env_vars": dict.fromkeys(_SINGLE_THREAD_ENV, "1")},
        )(_run_unit)
        self._execute = execute
        self._max_retries = max_retries
        self._streams: dict[Any, str] = {}  # ObjectRefGenerator -> task id
        self._delivered: set[Any] = set()  # streams that delivered a record
        self._inputs: dict[str, Any] = {}  # file path -> object ref of its loaded content, while a unit uses it
        self._users: dict[str, set[str]] = {}  # file path -> ids of the outstanding units using it
        self._paths: dict[str, tuple[str, ...]] = {}  # task id -> the input paths it uses

    def _input(self, path: str, load: Callable[[str], Any], task_id: str) -> Any:
        if path not in self._inputs:
            self._inputs[path] = self._ray.put(load(path))
            self._users[path] = set()
        self._users[path].add(task_id)
        return self._inputs[path]

    def submit(self, task: Task) -> None:
        tasks = self._input(task.tasks_file, load_tasks, task.task_id)
        libraries = [path for _, path in task.libraries] if isinstance(task, EvalTask) else []
        refs = [self._input(path, load_library, task.task_id) for path in libraries]
        self._paths[task.task_id] = (task.tasks_file, *libraries)
        self._streams[self._remote.remote(self._execute, task, tasks, *refs)] = task.task_id

    def _finished(self, stream: Any) -> str:
        """Forget a finished unit and release the inputs no outstanding unit needs any more."""
        task_id = self._streams.pop(stream)
        self._delivered.discard(stream)
        for path in self._paths.pop(task_id):
            self._users[path].discard(task_id)
            if not self._users[path]:
                del self._users[path], self._inputs[path]
        return task_id

    def next_message(self, timeout: float) -> Message | None:
        if not self._streams:
            time.sleep(timeout)
            return None
        ready, _ = self._ray.wait(list(self._streams), num_returns=1, timeout=timeout)
        if not ready:
            return None
        stream = ready[0]
        try:
            ref = next(stream)
        except StopIteration:
            return ("done", self._finished(stream), None)
        try:
            record = self._ray.get(ref)
        except Exception as exc:  # a TtvizError of the work, or Ray's retries ran out
            got_further = stream in self._delivered and not isinstance(getattr(exc, "cause", None), TtvizError)
            return ("lost" if got_further else "failed", self._finished(stream), _failure(exc, self._max_retries))
        self._delivered.add(stream)
        return ("record", self._streams[stream], record)

    def close(self) -> None:
        if self._owns:
            self._ray.shutdown()  # ends this job: Ray stops its running tasks; a cluster itself keeps running
        else:
            for stream in self._streams:
                self._ray.cancel(stream, force=True)
        self._streams.clear()
        self._delivered.clear()
        self._inputs.clear()
        self._users.clear()
        self._paths.clear()
