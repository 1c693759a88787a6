"""Library growth (Alg. 1, SPEC §6): successful attempts become new entries; per-attempt deltas on disk.

Every executed step of a successful training attempt (burn-in included) adds the entry (observed cloud and its
cells' sample counts, true nodes, executed warped trajectory) with parent = the chosen entry and root = its root;
steps that faulted in the simulator (state restored, nothing executed) are skipped. Under the extension
`Policy.growth` = "progress" a step that did not advance the rope's stage is skipped too, and under "demonstrated"
one that did not advance it along the demonstrations' path (straight -> loop -> knot). Entry ids are
"<attempt key>/s<step>", so the library at any training attempt is the originals plus the deltas of earlier
successful attempts, in attempt order.

A delta file (`.npz`, no pickles) holds one attempt's new entries; it is written atomically (temporary file,
fsync, rename) before the attempt's line is appended to results.jsonl, so a results line always has its delta.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from ttviz.atomic import write_bytes_atomic
from ttviz.codec import ENTRY_ROWS, entry_arrays, entry_header
from ttviz.engine.policies import EntryStats
from ttviz.engine.presets import Growth
from ttviz.engine.records import AttemptRecord, StepRecord
from ttviz.errors import FileFormatError, InvalidInputError
from ttviz.jsonfields import Fields
from ttviz.knots import ROPE_STAGES
from ttviz.library import Library, LibraryEntry

DELTA_FORMAT = "ttviz-library-delta"
DELTA_VERSION = 1


def derived_entries(library: Library, record: AttemptRecord) -> tuple[LibraryEntry, ...]:
    """The entries a training record adds to `library` (the library it ran with): none unless it succeeded; under
    the policy's growth "progress" only the steps that advanced the rope's stage, under "demonstrated" only those
    that advanced it along the demonstrations' path."""
    if record.phase != "train" or not record.success:
        return ()
    if record.payload is None or len(record.payload) != len(record.steps):
        raise InvalidInputError(f"record {record.key!r}: needs its in-memory payload to derive library entries")
    out = []
    for step, extra in zip(record.steps, record.payload, strict=True):
        if step.status != "ok" or not grows(step, record.policy.growth):
            continue
        parent = library.get(step.chosen)
        out.append(
            LibraryEntry(
                id=f"{record.key}/s{step.step}",
                step=parent.step,
                parent=parent.id,
                root=parent.root,
                cloud=extra.cloud,
                nodes=extra.nodes,
                trajectory=step.trajectory,
                corr_to_root=extra.corr_to_root,
                cell_counts=extra.cell_counts,
            )
        )
    return tuple(out)


def advanced(step: StepRecord) -> bool:
    """Whether the step left the rope at a later stage (`ROPE_STAGES` order) than it found it."""
    if step.stage_before is None or step.stage_after is None:
        raise InvalidInputError(f"step {step.step}: needs the rope's stages before and after it (a current record)")
    return ROPE_STAGES.index(step.stage_after) > ROPE_STAGES.index(step.stage_before)


def grows(step: StepRecord, growth: Growth) -> bool:
    """Whether `growth` makes an executed step of a successful attempt an entry."""
    if growth == "progress":
        return advanced(step)
    if growth == "demonstrated":
        return advanced_as_demonstrated(step)
    return True


def advanced_as_demonstrated(step: StepRecord) -> bool:
    """Whether the step advanced the rope along the demonstrations' path (straight -> loop -> knot): `advanced`,
    with no tucked rope before or after it (a tucked rope is a detour the demonstrations never take)."""
    return advanced(step) and "tucked" not in (step.stage_before, step.stage_after)


def snapshot_after(n_burn_in: int, snapshots: Iterable[int], index: int) -> int | None:
    """The snapshot (post-burn-in attempt count) frozen once training attempt `index` (0-based) finishes."""
    done = index + 1 - n_burn_in
    return done if done in set(snapshots) else None


def count_choices(stats: dict[str, list[int]], chosen: Iterable[str], success: bool) -> None:
    """Count the chosen entries of one training attempt's steps: [chosen, succeeded] per entry id."""
    for entry_id in chosen:
        c = stats.setdefault(entry_id, [0, 0])
        c[0] += 1
        c[1] += int(success)


def update_stats(stats: dict[str, list[int]], record: AttemptRecord) -> None:
    """`count_choices` for a training record."""
    count_choices(stats, (step.chosen for step in record.steps), record.success)


def stats_array(library: Library, stats: dict[str, list[int]]) -> EntryStats:
    """`EntryStats` aligned with `library.entries`."""
    chosen = np.array([stats.get(e.id, (0, 0))[0] for e in library.entries], dtype=np.float64)
    succeeded = np.array([stats.get(e.id, (0, 0))[1] for e in library.entries], dtype=np.float64)
    return EntryStats(chosen, succeeded)


# ---------------------------------------------------------------------------------------------------------------
# Delta files


# Array names in a delta file where they differ from `ttviz.codec.ENTRY_ROWS`' (each prefixed "{k}_", k the entry).
_DELTA_NAMES = {"left_T_world_tool": "left_T", "right_T_world_tool": "right_T", "corr_to_root": "corr"}


def save_delta(entries: tuple[LibraryEntry, ...], path: str | os.PathLike[str]) -> None:
    """Write one attempt's new entries to `path` atomically."""
    meta = []
    arrays: dict[str, np.ndarray] = {}
    for k, e in enumerate(entries):
        has = {"has_speed": e.trajectory.speed is not None, "has_corr": e.corr_to_root is not None}
        if e.cell_counts is not None:  # absent otherwise, as in deltas written before entries kept counts
            has["has_cell_counts"] = True
        meta.append(entry_header(e) | has)
        arrays |= {f"{k}_{_DELTA_NAMES.get(name, name)}": arr for name, arr in entry_arrays(e).items()}
    header = json.dumps({"format": DELTA_FORMAT, "version": DELTA_VERSION, "entries": meta}, sort_keys=True)
    buf = io.BytesIO()
    np.savez(buf, header=np.array(header), **arrays)
    write_bytes_atomic(Path(path), buf.getvalue())


def load_delta(path: str | os.PathLike[str]) -> tuple[LibraryEntry, ...]:
    """Read a delta file written by `save_delta`; FileFormatError names the file, the entry and the field."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise FileFormatError(f"{path}: not a readable library delta ({exc})") from exc
    try:
        header = json.loads(str(data["header"]))
    except (KeyError, ValueError) as exc:
        raise FileFormatError(f"{path}: field 'header': missing or not JSON") from exc
    if not isinstance(header, dict) or header.get("format") != DELTA_FORMAT or header.get("version") != DELTA_VERSION:
        raise FileFormatError(f"{path}: field 'header': expected format {DELTA_FORMAT!r} version {DELTA_VERSION}")
    out = []
    for k, obj in enumerate(Fields(header, f"{path}: header").items("entries")):
        raw = Fields(obj, f"{path}: entry {k}")
        present = {
            "speed": raw.get("has_speed", bool),
            "corr_to_root": raw.get("has_corr", bool),
            "cell_counts": raw.optional("has_cell_counts", bool, False),
        }
        arrays = {}
        for name in ENTRY_ROWS:
            if not present.get(name, True):
                continue
            stored = f"{k}_{_DELTA_NAMES.get(name, name)}"
            if stored not in data:
                raise raw.fail(f"missing array {stored!r} (field {name!r})")
            arrays[name] = data[stored]
        out.append(LibraryEntry.read(raw, arrays))
    return tuple(out)
