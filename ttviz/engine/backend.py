"""Execution backends: ship work units out, bring attempt records back; the driver alone writes files.

A backend implements `submit(task)`, `next_message(timeout) -> Message | None` and `close()`. Messages are
("record", task_id, AttemptRecord), ("done", task_id, None), ("lost", task_id, cause): the unit stopped early and
re-running it from its first unrecorded attempt may finish it (its worker died, or the work raised an exception
that is not a `TtvizError`; Ray: its retries ran out after it delivered new records), and ("failed", task_id,
cause): it will not finish (a `TtvizError`, which says what is wrong with the run's inputs, or a Ray unit whose
retries ran out without new records). A cause is one line.

`LocalBackend` is a pool of spawned processes on this machine, each with its own pipe to the driver, so a worker
that dies (killed, segfault, out of memory) breaks only its own pipe: the driver reads the records it sent before
dying, reports its unit lost and starts a replacement.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import signal
import threading
import traceback
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from typing import Any, Protocol

from ttviz.engine.records import AttemptRecord
from ttviz.engine.work import EvalTask, TrainTask, execute_task
from ttviz.errors import InvalidInputError, TtvizError

Message = tuple[str, str, Any]
Task = TrainTask | EvalTask
Execute = Callable[[Task], Iterable[AttemptRecord]]
# BLAS threads would make floating-point sums depend on scheduling; one thread per worker keeps results exact
# across --workers (and the workers are the parallelism).
_SINGLE_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


class Backend(Protocol):
    # Threads each worker may give its registrations: library scoring, execution (`RunSpec.registration_threads`).
    registration_threads: int

    def submit(self, task: Task) -> None: ...

    def next_message(self, timeout: float) -> Message | None: ...

    def close(self) -> None: ...


def crash_cause(exc: BaseException) -> str:
    """One line for an exception the work raised: type, message and the innermost frame it came from."""
    frames = traceback.extract_tb(exc.__traceback__)
    where = f" (at {os.path.basename(frames[-1].filename)}:{frames[-1].lineno})" if frames else ""
    return " ".join(f"{type(exc).__name__}: {exc}{where}".split())


def unit_messages(task: Task, execute: Execute) -> Iterator[Message]:
    """A unit's messages, as a worker sends them: its records, then done, lost or failed."""
    try:
        for record in execute(task):
            yield ("record", task.task_id, record)
    except TtvizError as exc:
        yield ("failed", task.task_id, " ".join(f"{type(exc).__name__}: {exc}".split()))
        return
    except Exception as exc:
        yield ("lost", task.task_id, crash_cause(exc))
        return
    yield ("done", task.task_id, None)


def _send_all(conn: Connection, outbox: queue.SimpleQueue) -> None:
    while (message := outbox.get()) is not None:
        conn.send(message)


def _serve(conn: Connection, execute: Execute) -> None:
    """A pool process: say ready, then run each unit the driver sends; a sender thread ships the messages, so the
    work goes on while the driver is busy with another worker's record."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the driver, which stops the pool
    outbox: queue.SimpleQueue = queue.SimpleQueue()
    sender = threading.Thread(target=_send_all, args=(conn, outbox), daemon=True)
    sender.start()
    outbox.put(("ready", "", None))
    while (task := conn.recv()) is not None:
        for message in unit_messages(task, execute):
            outbox.put(message)
    outbox.put(None)
    sender.join()


def idle_cores_per_worker(workers: int) -> int:
    """The cores of this process's affinity set per worker, at least 1: with fewer workers than cores, each
    worker's selection scoring can use the rest (its costs do not depend on its thread count)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, cores // workers)


def exit_cause(exitcode: int | None) -> str:
    """How a worker process ended, in words (multiprocessing's exit code: -N for signal N)."""
    if exitcode is not None and exitcode < 0:
        try:
            return f"worker died ({signal.Signals(-exitcode).name})"
        except ValueError:
            return f"worker died (signal {-exitcode})"
    return f"worker exited with status {exitcode}"


@dataclass
class _Worker:
    process: BaseProcess
    conn: Connection
    ready: bool = False
    task_id: str | None = None  # the unit it runs


class LocalBackend:
    """`workers` spawned processes on this machine; a dead one is replaced and its unit reported lost.

    execute: runs one unit in a worker (default: the engine's `execute_task`; must pickle by reference).
    """

    def __init__(self, workers: int, *, execute: Execute = execute_task) -> None:
        self.registration_threads = idle_cores_per_worker(workers)
        for name in _SINGLE_THREAD_ENV:
            os.environ[name] = "1"
        self._ctx = mp.get_context("spawn")
        self._execute = execute
        self._pending: deque[Task] = deque()
        self._lost: set[str] = set()  # units reported lost and not yet submitted again
        self._workers = [self._start() for _ in range(workers)]

    def _start(self) -> _Worker:
        ours, theirs = self._ctx.Pipe()
        process = self._ctx.Process(target=_serve, args=(theirs, self._execute), daemon=True)
        process.start()
        theirs.close()  # else the driver's copy keeps the pipe open and a dead worker's end-of-file never comes
        return _Worker(process, ours)

    def submit(self, task: Task) -> None:
        if task.task_id in self._lost:
            # A re-run goes first: a training set is sequential and its snapshots' evaluations wait for it.
            self._lost.discard(task.task_id)
            self._pending.appendleft(task)
        else:
            self._pending.append(task)
        self._dispatch()

    def _dispatch(self) -> None:
        for worker in self._workers:
            if not self._pending:
                return
            if worker.ready and worker.task_id is None:
                task = self._pending.popleft()
                try:
                    worker.conn.send(task)
                except OSError:  # it died since its last message: its end-of-file comes next
                    self._pending.appendleft(task)
                    continue
                worker.task_id = task.task_id

    def _replace(self, worker: _Worker) -> Message | None:
        """A worker's pipe ended: it died. Start another; report the unit it held lost."""
        worker.process.join(timeout=5)
        if worker.process.is_alive():
            worker.process.kill()
            worker.process.join()
        cause = exit_cause(worker.process.exitcode)
        worker.conn.close()
        if not worker.ready:  # dying before its first message is not a fault of any unit: an import or setup error
            raise RuntimeError(f"a pool worker process {cause} before it started")
        self._workers[self._workers.index(worker)] = self._start()
        if worker.task_id is None:
            return None
        self._lost.add(worker.task_id)
        return ("lost", worker.task_id, cause)

    def next_message(self, timeout: float) -> Message | None:
        by_conn = {w.conn: w for w in self._workers}
        for conn in wait(list(by_conn), timeout):
            worker = by_conn[conn]
            try:
                kind, task_id, body = conn.recv()
            except (EOFError, OSError):  # end of file, or a message cut short by the worker's death
                message = self._replace(worker)
                if message is not None:
                    return message
                continue
            if kind == "ready":
                worker.ready = True
                self._dispatch()
                continue
            if kind != "record":
                worker.task_id = None
                self._dispatch()
            return (kind, task_id, body)
        return None

    def close(self) -> None:
        for worker in self._workers:
            if worker.process.is_alive():
                worker.process.terminate()
        for worker in self._workers:
            worker.process.join(timeout=5)
            if worker.process.is_alive():
                worker.process.kill()
                worker.process.join()
            worker.conn.close()
        self._pending.clear()


def make_backend(kind: str, workers: int, address: str | None, unit_retries: int, execute: Execute) -> Any:
    """The backend `ttviz run --backend kind` names: "local" (`LocalBackend`) or "ray" (`RayBackend`, imported
    only then); unit_retries: Ray's task retries."""
    if kind == "local":
        return LocalBackend(workers, execute=execute)
    if kind == "ray":
        from ttviz.engine.ray_backend import RayBackend

        return RayBackend(workers=workers, address=address, max_retries=unit_retries, execute=execute)
    raise InvalidInputError(f"backend: expected 'local' or 'ray', got {kind!r}")
