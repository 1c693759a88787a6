"""The run driver's bookkeeping of its training units (`ttviz.engine.runner`): ids and counts, no arrays.

A unit is one (variant, set) training run; its lineage knows each derived entry's id, step and root only (what
`derived_entries` reads of a parent), since the entries' arrays live in the run's delta files.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from ttviz.library import Library, LibraryEntry


@dataclass(frozen=True)
class EntryRef:
    """What `derived_entries` reads of a parent entry."""

    id: str
    step: int
    root: str


class Lineage:
    """Parents by id (originals, and refs to a unit's derived entries): the driver's whole view of a growing
    library. The entries' arrays live in the delta files; snapshots and resumed units read them from there."""

    def __init__(self, originals: Library) -> None:
        self.originals = originals
        self.derived: dict[str, EntryRef] = {}

    def get(self, entry_id: str) -> LibraryEntry | EntryRef:
        ref = self.derived.get(entry_id)
        return ref if ref is not None else self.originals.get(entry_id)

    def add(self, entries: Iterable[LibraryEntry]) -> None:
        for e in entries:
            self.derived[e.id] = EntryRef(e.id, e.step, e.root)


@dataclass
class Unit:
    """Driver-side state of one (variant, set) training run: counts and ids, no arrays."""

    variant: str
    set_index: int
    lineage: Lineage
    stats: dict[str, list[int]] = field(default_factory=dict)
    successes: list[int] = field(default_factory=list)  # attempts whose delta holds new entries
    done: int = 0


@dataclass
class Rate:
    """Attempts and successes so far (a running success rate)."""

    n: int = 0
    successes: int = 0

    def add(self, success: bool) -> float:
        self.n += 1
        self.successes += int(success)
        return self.successes / self.n


def unit_id(record_key: str) -> str:
    """Recording/unit id of an attempt key: everything but the last path element."""
    return record_key.rsplit("/", 1)[0]
