"""One job type's results by key (`JobCache`): each key's value, that it is being computed, or why it failed.

The app holds one per job type (`ttviz.app.state.AppState`); the workers fill them and the redraw loop reads
them, both under the state's lock. A key that failed stays failed (its `JobFailure` is drawn in its panel) so the
loop does not start it again on every tick.
"""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass
from typing import Generic, TypeVar

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")


@dataclass(frozen=True)
class JobFailure:
    """Why a job produced nothing: its one-line reason, drawn where its result would be; internal: an unexpected
    error (a bug), not a user's input."""

    reason: str
    internal: bool = False


class JobCache(Generic[K, V]):
    """Values, pending keys and failures of one job type."""

    def __init__(self) -> None:
        self._values: dict[K, V] = {}
        self._pending: set[K] = set()
        self._failures: dict[K, JobFailure] = {}

    def get(self, key: K) -> V | None:
        return self._values.get(key)

    def __getitem__(self, key: K) -> V:
        return self._values[key]

    def __contains__(self, key: object) -> bool:
        return key in self._values

    def failure(self, key: K) -> JobFailure | None:
        return self._failures.get(key)

    def result(self, key: K) -> V | JobFailure | None:
        """The value, why there is none, or None while unknown."""
        value = self._values.get(key)
        return value if value is not None else self._failures.get(key)

    def values(self) -> list[V]:
        return list(self._values.values())

    @property
    def busy(self) -> bool:
        return bool(self._pending)

    def is_pending(self, key: K) -> bool:
        return key in self._pending

    def claim(self, key: K) -> bool:
        """Mark `key` pending; False when it is pending, done or failed already (nothing to start)."""
        if key in self._pending or key in self._values or key in self._failures:
            return False
        self._pending.add(key)
        return True

    def put(self, key: K, value: V) -> None:
        self._values[key] = value
        self._pending.discard(key)

    def fail(self, key: K, failure: JobFailure) -> None:
        self._failures[key] = failure
        self._pending.discard(key)

    def release(self, key: K) -> None:
        """Forget that `key` is pending (a job dropped before it ran)."""
        self._pending.discard(key)

    def copy(self) -> JobCache[K, V]:
        """A snapshot (take it under the lock) that the workers' later results do not change."""
        new: JobCache[K, V] = JobCache()
        new._values, new._pending, new._failures = dict(self._values), set(self._pending), dict(self._failures)
        return new
