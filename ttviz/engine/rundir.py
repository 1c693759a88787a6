"""Run-directory layout and I/O: config, results.jsonl (append + fsync), deltas, snapshots, recordings.

    config.json                                  what the results depend on (preset, variants, seed, input digests)
    inputs.json                                  where the inputs were (library, task directory), for replays
    results.jsonl                                one AttemptRecord per line (appended as attempts finish)
    deltas/<variant>/set<SS>/a<IIII>.npz         new library entries of each successful training attempt
    snapshots/<variant>/set<SS>/after<KKKK>/     library snapshots (save_library, atomic)
    rrd/<phase>/<unit>/.../<attempt>.rrd         Rerun recordings, one per attempt
    summary.json, fig3.png                       written when the run completes

A line of results.jsonl is appended with one write() and fsync'd; a last line without its newline is an
interrupted write and is dropped on resume; any other unreadable line is an error naming file and line.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import sys
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ttviz.atomic import write_bytes_atomic
from ttviz.engine.records import AttemptRecord, check_record_key
from ttviz.errors import FileFormatError, InvalidInputError, OutputError

RESULTS = "results.jsonl"
CONFIG = "config.json"
INPUTS = "inputs.json"  # absolute input paths of the latest invocation (not compared on resume)
RUN_FORMAT = "ttviz-run"
RUN_VERSION = 1


def unit_dir(variant: str, set_index: int) -> str:
    return f"{variant}/set{set_index:02d}"


@dataclass(frozen=True)
class RunDir:
    root: Path

    @property
    def results(self) -> Path:
        return self.root / RESULTS

    @property
    def config(self) -> Path:
        return self.root / CONFIG

    def delta(self, variant: str, set_index: int, index: int) -> Path:
        return self.root / "deltas" / unit_dir(variant, set_index) / f"a{index:04d}.npz"

    def snapshot(self, variant: str, set_index: int, after: int) -> Path:
        return self.root / "snapshots" / unit_dir(variant, set_index) / f"after{after:04d}"

    def rrd(self, key: str) -> Path:
        return self.root / "rrd" / f"{key}.rrd"


def write_text_atomic(path: Path, text: str) -> None:
    write_bytes_atomic(path, text.encode())


def file_digest(path: Path) -> str:
    """sha256 of a file, or of a directory's files (sorted by name, names included)."""
    h = hashlib.sha256()
    if path.is_dir():
        for p in sorted(q for q in path.iterdir() if q.is_file() and not q.name.startswith(".")):
            h.update(p.name.encode() + b"\0" + p.read_bytes())
    else:
        h.update(path.read_bytes())
    return h.hexdigest()


def _differences(old: Any, new: Any, path: str = "") -> list[tuple[str, Any, Any]]:
    """(dotted path, old value, new value) of every leaf where two JSON values differ."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for key in sorted(set(old) | set(new)):
            sub = f"{path}.{key}" if path else key
            if key not in old or key not in new:
                out.append((sub, old.get(key), new.get(key)))
            else:
                out += _differences(old[key], new[key], sub)
        return out
    return [] if old == new else [(path, old, new)]


def check_or_write_config(
    run: RunDir,
    config: dict[str, Any],
    *,
    flags: dict[str, str] | None = None,
    upgrade: Callable[[dict[str, Any]], None] | None = None,
) -> None:
    """First run: write config.json. Resume: it must equal `config`, else one error naming every differing field.

    flags: dotted config path -> the command-line option that sets it, named in the error. upgrade: fills in place
    what a config written before a field existed lacks (the value it then ran with), before comparing.
    """
    config = {"format": RUN_FORMAT, "version": RUN_VERSION, **config}
    if not run.config.exists():
        if run.results.exists() and run.results.stat().st_size > 0:
            raise FileFormatError(f"{run.config}: missing, but {run.results} exists; not a ttviz run directory")
        write_text_atomic(run.config, json.dumps(config, indent=1, sort_keys=True) + "\n")
        return
    try:
        old = json.loads(run.config.read_text())
    except (OSError, ValueError) as exc:
        raise FileFormatError(f"{run.config}: not readable JSON ({exc})") from exc
    if not isinstance(old, dict) or old.get("format") != RUN_FORMAT:
        raise FileFormatError(f"{run.config}: field 'format': expected {RUN_FORMAT!r}; not a ttviz run directory")
    if upgrade is not None:
        upgrade(old)
    diffs = _differences(old, json.loads(json.dumps(config)))
    if diffs:
        flags = flags or {}
        said = "; ".join(
            f"field {path!r}: {a!r} there, {b!r} now" + (f" ({flags[path]})" if path in flags else "")
            for path, a, b in diffs
        )
        raise InvalidInputError(
            f"out: {run.root} holds a run with a different configuration: {said}; resume with the same settings "
            "or choose another --out"
        )


# Fields that only replays and the failure browser read (they re-read the full line): dropping them makes a slim
# record of a 5-step attempt ≈ 2 kB instead of ≈ 13 kB, so the summary of the paper's 68 800 attempts fits the
# driver's memory. Fields not named here (any a later version adds) are kept.
_BULKY_FIELDS = ("timing", "policy", "seed", "task")
_BULKY_STEP_FIELDS = ("trajectory", "top", "grasps", "registration", "witness", "probability", "n_candidates",
                      "n_cloud", "sim_time")  # fmt: skip


def _small(value: Any) -> Any:
    return sys.intern(value) if isinstance(value, str) and len(value) <= 80 else value


def slim(obj: dict[str, Any]) -> dict[str, Any]:
    """A record's JSON without its bulky fields, repeated strings shared: what summaries and resumes read."""
    steps = [{k: _small(v) for k, v in s.items() if k not in _BULKY_STEP_FIELDS} for s in obj["steps"]]
    return {**{k: _small(v) for k, v in obj.items() if k not in _BULKY_FIELDS}, "steps": steps}


def _repair_tail(path: Path) -> None:
    """Drop a trailing unterminated line (an interrupted append) by truncating the file on disk."""
    with open(path, "r+b") as fh:
        size = fh.seek(0, os.SEEK_END)
        if size == 0:
            return
        fh.seek(size - 1)
        if fh.read(1) == b"\n":
            return
        pos = size
        while pos > 0:  # scan back for the last newline, block by block
            start = max(0, pos - 65536)
            fh.seek(start)
            block = fh.read(pos - start)
            nl = block.rfind(b"\n")
            if nl >= 0:
                pos = start + nl + 1
                break
            pos = start
        fh.truncate(pos)
        fh.flush()
        os.fsync(fh.fileno())


def _parse_line(line: str, where: str) -> tuple[AttemptRecord, dict[str, Any]]:
    try:
        obj = json.loads(line)
    except ValueError as exc:
        raise FileFormatError(f"{where}: not valid JSON ({exc}); the results file is corrupt") from exc
    record = AttemptRecord.from_json(obj, where)
    try:
        check_record_key(record)
    except InvalidInputError as exc:
        raise FileFormatError(f"{where}: {exc}") from exc
    return record, obj


def iter_records(
    run: RunDir, *, skip: Callable[[FileFormatError], None] | None = None
) -> Iterator[tuple[AttemptRecord, dict[str, Any]]]:
    """Completed attempts (record and its JSON) in file order, streamed and read-only: every line validated, a
    duplicate key is an error, a trailing unterminated line (an interrupted append) is left out. skip: called with
    the error of each malformed or duplicate line, which is then passed over (default: the error is raised)."""
    path = run.results
    if not path.exists():
        return
    seen: set[str] = set()
    with open(path, encoding="utf-8", errors="replace") as fh:
        for n, line in enumerate(fh, start=1):
            if not line.endswith("\n"):  # only the last line can lack its newline
                return
            where = f"{path}: line {n}"
            try:
                record, obj = _parse_line(line, where)
                if record.key in seen:
                    raise FileFormatError(f"{where}: duplicate attempt {record.key!r}")
            except FileFormatError as exc:
                if skip is None:
                    raise
                skip(exc)
                continue
            seen.add(record.key)
            yield record, obj


def iter_results(run: RunDir) -> Iterator[dict[str, Any]]:
    """Completed attempts (`slim` JSON form) in file order, streamed (see `iter_records`). Cuts a trailing
    unterminated line first: the run resumes from before the interrupted append."""
    if run.results.exists():
        _repair_tail(run.results)
    for _, obj in iter_records(run):
        yield slim(obj)


def read_results(run: RunDir) -> dict[str, dict[str, Any]]:
    """Completed attempts by key (`slim` JSON form); see `iter_results`."""
    return {obj["key"]: obj for obj in iter_results(run)}


def read_record(run: RunDir, key: str) -> AttemptRecord:
    """The full stored record of attempt `key`."""
    needle = json.dumps(key)
    if run.results.exists():
        with open(run.results, encoding="utf-8", errors="replace") as fh:
            for n, line in enumerate(fh, start=1):
                if needle in line and line.endswith("\n"):
                    record, _ = _parse_line(line, f"{run.results}: line {n}")
                    if record.key == key:
                        return record
    raise InvalidInputError(f"key: no attempt {key!r} in {run.results}")


class ResultsWriter:
    """Appends one line per attempt with a single write() + fsync; a line that cannot be written whole (disk full,
    read-only) is cut off again, and the OSError names the file."""

    def __init__(self, run: RunDir) -> None:
        run.root.mkdir(parents=True, exist_ok=True)
        self._path = run.results
        self._fd = os.open(run.results, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def append(self, line: str) -> None:
        data = (line + "\n").encode()
        size = os.fstat(self._fd).st_size
        try:
            written = os.write(self._fd, data)
            if written != len(data):
                raise OSError(errno.ENOSPC, f"short write ({written} of {len(data)} bytes)")
            os.fsync(self._fd)
        except OSError as exc:
            with contextlib.suppress(OSError):  # where truncating fails too, resume drops the unterminated line
                os.ftruncate(self._fd, size)
            raise OSError(exc.errno, exc.strerror or str(exc), str(self._path)) from exc

    def close(self) -> None:
        os.close(self._fd)


def rewrite_sorted(run: RunDir) -> None:
    """Replace results.jsonl by its lines sorted by key (atomic): identical content for identical runs.

    Streams: only (key, offset, length) per line is held, never the lines themselves.
    """
    _repair_tail(run.results)
    index: list[tuple[str, int, int]] = []
    with open(run.results, "rb") as fh:
        offset = 0
        for line in fh:
            index.append((json.loads(line)["key"], offset, len(line)))
            offset += len(line)
        order = sorted(index)
        if order == index:
            return
        tmp = run.results.with_name(f".{RESULTS}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
        try:
            with open(tmp, "wb") as out:
                for _, start, length in order:
                    fh.seek(start)
                    out.write(fh.read(length))
                out.flush()
                os.fsync(out.fileno())
            os.replace(tmp, run.results)
        finally:
            if tmp.exists():
                tmp.unlink()


@contextlib.contextmanager
def run_directory_errors(root: Path) -> Iterator[None]:
    """An OSError while the driver reads and writes its run directory (disk full, read-only, permissions) as one
    `OutputError` line. Every file there is written atomically or appended whole, so nothing is left half-written."""
    try:
        yield
    except OSError as exc:
        where = exc.filename or root
        raise OutputError(
            f"out: cannot write the run directory {root} ({where}: {exc.strerror or exc}); make room or fix its "
            "permissions and re-run the same command to resume"
        ) from exc
