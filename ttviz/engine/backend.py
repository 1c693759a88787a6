"""Execution backends: ship work units out, bring attempt records back; the driver alone writes files.

A backend implements `submit(task)`, `next_message(timeout) -> Message | None` and `close()`. Messages are
("record", task_id, AttemptRecord), ("done", task_id, None) or ("error", task_id, text). `LocalBackend` is a
spawn-context process pool whose workers stream records through a queue.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import traceback
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any, Protocol

from ttviz.engine.work import EvalTask, TrainTask, execute_task

Message = tuple[str, str, Any]
# BLAS threads would make floating-point sums depend on scheduling; one thread per worker keeps results exact
# across --workers (and the workers are the parallelism).
_SINGLE_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


class Backend(Protocol):
    # Threads each worker may give its registrations: library scoring, execution (`RunSpec.registration_threads`).
    registration_threads: int

    def submit(self, task: TrainTask | EvalTask) -> None: ...

    def next_message(self, timeout: float) -> Message | None: ...

    def close(self) -> None: ...


_QUEUE: Any = None


def _init_worker(q: Any) -> None:
    global _QUEUE
    _QUEUE = q


def _run_streaming(task: TrainTask | EvalTask) -> None:
    try:
        for record in execute_task(task):
            _QUEUE.put(("record", task.task_id, record))
    except Exception:
        _QUEUE.put(("error", task.task_id, traceback.format_exc()))
        return
    _QUEUE.put(("done", task.task_id, None))


def idle_cores_per_worker(workers: int) -> int:
    """The cores of this process's affinity set per worker, at least 1: with fewer workers than cores, each
    worker's selection scoring can use the rest (its costs do not depend on its thread count)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, cores // workers)


class LocalBackend:
    """`workers` spawned processes on this machine."""

    def __init__(self, workers: int) -> None:
        self.registration_threads = idle_cores_per_worker(workers)
        for name in _SINGLE_THREAD_ENV:
            os.environ[name] = "1"
        ctx = mp.get_context("spawn")
        self._queue = ctx.Queue()
        self._pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, initargs=(self._queue,))
        self._futures: dict[Future, str] = {}

    def submit(self, task: TrainTask | EvalTask) -> None:
        self._futures[self._pool.submit(_run_streaming, task)] = task.task_id

    def next_message(self, timeout: float) -> Message | None:
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            pass
        for fut, task_id in list(self._futures.items()):
            if fut.done():
                del self._futures[fut]
                exc = fut.exception()
                if exc is not None:  # e.g. BrokenProcessPool: a worker died (killed, out of memory)
                    return ("error", task_id, f"{type(exc).__name__}: {exc}")
        return None

    def close(self) -> None:
        for fut in self._futures:
            fut.cancel()
        processes = list(getattr(self._pool, "_processes", {}).values())
        self._pool.shutdown(wait=False, cancel_futures=True)
        for p in processes:
            if p.is_alive():
                p.terminate()
        for p in processes:
            p.join(timeout=5)
        self._queue.close()
