"""Typed access to the fields of parsed JSON (library manifests, results.jsonl lines, run files).

Every malformed field becomes a `FileFormatError` naming where it is (file, line or item) and which field:
`<where>: missing field 'step'`, `<where>: field 'n_cloud': expected int, got str`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ttviz.errors import FileFormatError

Kind = type | tuple[type, ...]


def _name(kind: Kind) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    return " or ".join("null" if k is type(None) else k.__name__ for k in kinds)


class Fields:
    """The fields of one JSON object found at `where`; an error if it is not an object."""

    def __init__(self, obj: object, where: str) -> None:
        if not isinstance(obj, dict):
            raise FileFormatError(f"{where}: expected a JSON object, got {type(obj).__name__}")
        self.obj: dict[str, Any] = obj
        self.where = where

    def fail(self, message: str) -> FileFormatError:
        return FileFormatError(f"{self.where}: {message}")

    def get(self, key: str, kind: Kind) -> Any:
        """Field `key`, which must be of `kind` (a bool is never taken for an int or a float)."""
        if key not in self.obj:
            raise self.fail(f"missing field {key!r}")
        value = self.obj[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if (isinstance(value, bool) and bool not in kinds) or not isinstance(value, kinds):
            raise self.fail(f"field {key!r}: expected {_name(kind)}, got {type(value).__name__}")
        return value

    def number(self, key: str) -> float:
        return float(self.get(key, (int, float)))

    def count(self, key: str) -> int:
        """A non-negative integer field."""
        value = self.get(key, int)
        if value < 0:
            raise self.fail(f"field {key!r}: expected a non-negative integer, got {value}")
        return value

    def choice(self, key: str, choices: tuple[str, ...]) -> str:
        """A string field that must be one of `choices`."""
        value = self.get(key, str)
        if value not in choices:
            raise self.fail(f"field {key!r}: expected one of {', '.join(map(repr, choices))}, got {value!r}")
        return value

    def sub(self, key: str) -> Fields:
        """The nested object in field `key`."""
        return Fields(self.get(key, dict), f"{self.where}.{key}")

    def items(self, key: str) -> list[Any]:
        """The list in field `key`."""
        return self.get(key, list)


def read_json_object(path: Path, what: str) -> Fields:
    """The JSON object in file `path` (`what` names it in errors: "library manifest", "run config")."""
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise FileFormatError(f"{path}: cannot read {what} ({exc.strerror or exc})") from exc
    except ValueError as exc:
        raise FileFormatError(f"{path}: not valid JSON ({exc})") from exc
    return Fields(data, str(path))
