"""Typed access to the fields of parsed JSON (library manifests, results.jsonl lines, run files).

Every malformed field becomes a `FileFormatError` naming where it is (file, line or item) and which field, nested
fields by their dotted path: `<where>: missing field 'step'`, `<where>: field 'n_cloud': expected int, got str`,
`<where>: field 'grippers.left.opening': expected a 7 array of numbers, got shape (1,)`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ttviz.errors import FileFormatError

Kind = type | tuple[type, ...]


def _name(kind: Kind) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    return " or ".join("null" if k is type(None) else k.__name__ for k in kinds)


class Fields:
    """The fields of one JSON object found at `where`; an error if it is not an object. path: the object's own
    dotted path inside the document ("" at the top), which prefixes the field names in errors."""

    def __init__(self, obj: object, where: str, path: str = "") -> None:
        if not isinstance(obj, dict):
            field = f"field {path!r}: " if path else ""
            raise FileFormatError(f"{where}: {field}expected a JSON object, got {type(obj).__name__}")
        self.obj: dict[str, Any] = obj
        self.where = where
        self.path = path

    def name(self, key: str) -> str:
        """The dotted path of field `key`."""
        return f"{self.path}.{key}" if self.path else key

    def fail(self, message: str) -> FileFormatError:
        return FileFormatError(f"{self.where}: {message}")

    def field_error(self, key: str, expected: str) -> FileFormatError:
        return self.fail(f"field {self.name(key)!r}: expected {expected}")

    def get(self, key: str, kind: Kind) -> Any:
        """Field `key`, which must be of `kind` (a bool is never taken for an int or a float)."""
        if key not in self.obj:
            raise self.fail(f"missing field {self.name(key)!r}")
        value = self.obj[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if (isinstance(value, bool) and bool not in kinds) or not isinstance(value, kinds):
            raise self.field_error(key, f"{_name(kind)}, got {type(value).__name__}")
        return value

    def optional(self, key: str, kind: Kind, default: Any = None) -> Any:
        """Field `key` if present and not null (then of `kind`), else `default`."""
        return default if self.obj.get(key) is None else self.get(key, kind)

    def array(self, key: str, shape: tuple[int | None, ...]) -> np.ndarray:
        """Field `key` as a float64 array of `shape` (None: any length) of finite numbers."""
        dims = " x ".join("N" if d is None else str(d) for d in shape)
        try:
            arr = np.asarray(self.get(key, list), dtype=np.float64)
        except (TypeError, ValueError):
            raise self.field_error(key, f"a {dims} array of numbers") from None
        if arr.ndim != len(shape) or any(d is not None and d != s for d, s in zip(shape, arr.shape, strict=True)):
            raise self.field_error(key, f"a {dims} array of numbers, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise self.field_error(key, "finite numbers")
        return arr

    def number(self, key: str) -> float:
        return float(self.get(key, (int, float)))

    def count(self, key: str) -> int:
        """A non-negative integer field."""
        value = self.get(key, int)
        if value < 0:
            raise self.field_error(key, f"a non-negative integer, got {value}")
        return value

    def choice(self, key: str, choices: tuple[str, ...]) -> str:
        """A string field that must be one of `choices`."""
        value = self.get(key, str)
        if value not in choices:
            raise self.field_error(key, f"one of {', '.join(map(repr, choices))}, got {value!r}")
        return value

    def sub(self, key: str) -> Fields:
        """The nested object in field `key`."""
        return Fields(self.get(key, dict), self.where, self.name(key))

    def subs(self, key: str) -> list[Fields]:
        """The objects of the list in field `key` (`key[0]`, `key[1]`, ... in errors)."""
        return [Fields(item, self.where, f"{self.name(key)}[{i}]") for i, item in enumerate(self.items(key))]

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
