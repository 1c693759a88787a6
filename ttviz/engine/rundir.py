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

import hashlib
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ttviz.atomic import write_bytes_atomic
from ttviz.engine.records import AttemptRecord, check_record_key
from ttviz.errors import FileFormatError, InvalidInputError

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


def check_or_write_config(run: RunDir, config: dict[str, Any]) -> None:
    """First run: write config.json. Resume: it must equal `config`, else a clear error naming the field."""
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
    new = json.loads(json.dumps(config))
    for key in sorted(set(old) | set(new)):
        if old.get(key) != new.get(key):
            raise InvalidInputError(
                f"out: {run.root} holds a run with a different configuration (field {key!r}: {old.get(key)!r} there, "
                f"{new.get(key)!r} now); resume with the same settings or choose another --out"
            )


def slim(obj: dict[str, Any]) -> dict[str, Any]:
    """The fields of a record's JSON the driver keeps in memory (identity, outcome, per-step choice and status)."""
    keep = ("key", "phase", "variant", "set", "snapshot", "index", "success", "burn_in", "library_size")
    steps = [{k: s[k] for k in ("chosen", "status", "misgrasp", "knot")} for s in obj["steps"]]
    return {**{k: obj[k] for k in keep}, "steps": steps}


def _repair_tail(path: Path) -> bytes:
    """The file's bytes without a trailing unterminated line (an interrupted append), truncating it on disk."""
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        cut = data.rfind(b"\n") + 1
        with open(path, "r+b") as fh:
            fh.truncate(cut)
            fh.flush()
            os.fsync(fh.fileno())
        data = data[:cut]
    return data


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


def _parse_all(path: Path, data: bytes) -> Iterator[tuple[AttemptRecord, dict[str, Any]]]:
    """Every complete line of results.jsonl `data`, validated (a trailing unterminated line is left out)."""
    seen: set[str] = set()
    for n, line in enumerate(data.decode("utf-8", errors="replace").split("\n")[:-1], start=1):
        where = f"{path}: line {n}"
        record, obj = _parse_line(line, where)
        if record.key in seen:
            raise FileFormatError(f"{where}: duplicate attempt {record.key!r}")
        seen.add(record.key)
        yield record, obj


def read_results(run: RunDir) -> dict[str, dict[str, Any]]:
    """Completed attempts by key (`slim` JSON form), every line validated. Cuts a trailing unterminated line (the
    run resumes from before the interrupted append)."""
    if not run.results.exists():
        return {}
    return {record.key: slim(obj) for record, obj in _parse_all(run.results, _repair_tail(run.results))}


def read_records(run: RunDir) -> dict[str, AttemptRecord]:
    """Completed attempts by key (full records), without changing the file: a torn last line is skipped."""
    if not run.results.exists():
        return {}
    try:
        data = run.results.read_bytes()
    except OSError as exc:
        raise FileFormatError(f"{run.results}: cannot read results ({exc.strerror or exc})") from exc
    return {record.key: record for record, _ in _parse_all(run.results, data)}


class ResultsWriter:
    """Appends one line per attempt with a single write() + fsync."""

    def __init__(self, run: RunDir) -> None:
        run.root.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(run.results, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def append(self, line: str) -> None:
        data = (line + "\n").encode()
        written = os.write(self._fd, data)
        if written != len(data):
            raise OSError(f"short write to results.jsonl ({written} of {len(data)} bytes)")
        os.fsync(self._fd)

    def close(self) -> None:
        os.close(self._fd)


def rewrite_sorted(run: RunDir) -> None:
    """Replace results.jsonl by its lines sorted by key (atomic): identical content for identical runs."""
    lines = _repair_tail(run.results).decode("utf-8").splitlines()
    keyed = sorted((json.loads(line)["key"], line) for line in lines)
    write_text_atomic(run.results, "".join(line + "\n" for _, line in keyed))
