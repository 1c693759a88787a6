"""Point-cloud files in and out (their preparation into a test cloud: `ttviz.scan.prepare`).

Readers: `.ply` (ASCII and binary, through trimesh; a mesh's vertices count as the points), `.pcd` (PCL's format,
DATA ascii, binary and binary_compressed, read here: trimesh has no PCD reader), `.npy` / `.npz` (one (N, 3)
array; an `.npz` with several arrays must name it `points`) and `.xyz` / `.txt` (whitespace- or comma-separated
rows, the first three columns x y z, `#` comments). Every failure raises `FileFormatError` naming the file and
what was expected.
"""

from __future__ import annotations

import io
import os
import re
import warnings
import zipfile
from pathlib import Path
from typing import Literal

import numpy as np

from ttviz.atomic import write_bytes_atomic
from ttviz.errors import FileFormatError, InvalidInputError

CLOUD_SUFFIXES = (".ply", ".pcd", ".npy", ".npz", ".xyz", ".txt")
_SUFFIX_LIST = ", ".join(CLOUD_SUFFIXES)


# ---------------------------------------------------------------------------------------------------------------
# Reading


def read_cloud(path: str | os.PathLike[str]) -> np.ndarray:
    """(N, 3) float64 points of a cloud file, as stored (no unit conversion, non-finite rows kept)."""
    path = Path(path)
    _check_suffix(path)
    if not path.is_file():
        raise FileFormatError(f"{path}: no such file")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FileFormatError(f"{path}: unreadable ({exc.strerror})") from exc
    return parse_cloud(path, data)


def parse_cloud(name: str | os.PathLike[str], data: bytes) -> np.ndarray:
    """`read_cloud` of bytes already in memory (an upload); `name`'s suffix gives the format."""
    path = Path(name)
    reader = {".ply": _read_ply, ".pcd": _read_pcd, ".npy": _read_npy, ".npz": _read_npz}.get(
        _check_suffix(path), _read_text
    )
    points = reader(path, data)
    if points.ndim != 2 or points.shape[1] != 3:
        raise FileFormatError(f"{path}: expected an (N, 3) array of x y z points, got shape {points.shape}")
    if len(points) == 0:
        raise FileFormatError(f"{path}: the cloud is empty (0 points)")
    return points.astype(np.float64)


def _check_suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise FileFormatError(f"{path}: unknown cloud file type {suffix!r}; expected one of {_SUFFIX_LIST}")
    return suffix


def _read_ply(path: Path, data: bytes) -> np.ndarray:
    import trimesh

    if not data.startswith(b"ply"):
        raise FileFormatError(f"{path}: not a PLY file (expected the magic line 'ply')")
    try:
        geometry = trimesh.load(io.BytesIO(data), file_type="ply", process=False)
    except Exception as exc:  # trimesh raises anything from ValueError to struct.error on corrupt files
        raise FileFormatError(f"{path}: unreadable PLY ({type(exc).__name__}: {exc})") from exc
    vertices = getattr(geometry, "vertices", None)
    if vertices is None:
        raise FileFormatError(f"{path}: expected a PLY with a 'vertex' element holding x y z, found none")
    return np.asarray(vertices, dtype=np.float64).reshape(-1, 3)


def _read_npy(path: Path, data: bytes) -> np.ndarray:
    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except ValueError as exc:
        raise FileFormatError(f"{path}: unreadable .npy ({exc})") from exc
    return _numeric(path, arr)


def _read_npz(path: Path, data: bytes) -> np.ndarray:
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            names = list(npz.files)
            if len(names) == 1:
                return _numeric(path, npz[names[0]], field=names[0])
            if "points" in names:
                return _numeric(path, npz["points"], field="points")
    except (ValueError, zipfile.BadZipFile, OSError) as exc:
        raise FileFormatError(f"{path}: unreadable .npz ({exc})") from exc
    raise FileFormatError(f"{path}: expected one array or an array named 'points', found {names}")


def _numeric(path: Path, arr: np.ndarray, *, field: str | None = None) -> np.ndarray:
    where = f"{path}" if field is None else f"{path}: field {field!r}"
    if arr.dtype.kind not in "iuf":
        raise FileFormatError(f"{where}: expected a numeric (N, 3) array, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise FileFormatError(f"{where}: expected an (N, 3) array of x y z points, got shape {arr.shape}")
    return arr


def _read_text(path: Path, data: bytes) -> np.ndarray:
    try:
        text = data.decode()
    except UnicodeDecodeError as exc:
        raise FileFormatError(f"{path}: expected a text file of x y z rows, found binary data") from exc
    try:  # numpy's C parser first; the line-by-line pass below only finds what is wrong
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": reported as empty below
            table = np.loadtxt(io.StringIO(text.replace(",", " ")), comments="#", ndmin=2, dtype=np.float64)
        if table.shape[1] >= 3 or table.size == 0:
            return table[:, :3].reshape(-1, 3)
    except ValueError:
        pass
    rows = []
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        fields = re.split(r"[,\s]+", line)
        if len(fields) < 3:
            raise FileFormatError(f"{path}: line {lineno}: expected at least 3 columns (x y z), got {len(fields)}")
        try:
            rows.append([float(v) for v in fields[:3]])
        except ValueError as exc:
            raise FileFormatError(f"{path}: line {lineno}: expected numbers in the x y z columns ({exc})") from exc
    return np.array(rows, dtype=np.float64).reshape(-1, 3)


# PCD: https://pointclouds.org/documentation/tutorials/pcd_file_format.html
_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8"}
_PCD_TYPES |= {("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")


def _pcd_header(path: Path, data: bytes) -> tuple[dict[str, list[str]], int]:
    """The header's fields and the byte offset where the data starts."""
    header: dict[str, list[str]] = {}
    pos = 0
    while "DATA" not in header:
        end = data.find(b"\n", pos)
        if end < 0:
            raise FileFormatError(f"{path}: PCD header ends before its DATA line")
        line = data[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        if key not in _PCD_KEYS:
            raise FileFormatError(f"{path}: not a PCD header line: {line[:60]!r}")
        header[key] = values
    for key in ("FIELDS", "SIZE", "TYPE"):
        if key not in header:
            raise FileFormatError(f"{path}: PCD header has no {key} line")
    return header, pos


def _read_pcd(path: Path, data: bytes) -> np.ndarray:
    header, start = _pcd_header(path, data)
    names, sizes, types = header["FIELDS"], header["SIZE"], header["TYPE"]
    counts = header.get("COUNT", ["1"] * len(names))
    if not len(names) == len(sizes) == len(types) == len(counts):
        raise FileFormatError(f"{path}: PCD header: FIELDS, SIZE, TYPE and COUNT must have one value per field")
    missing = [axis for axis in "xyz" if axis not in names]
    if missing:
        raise FileFormatError(f"{path}: field 'FIELDS': expected x y z among {names}, missing {' '.join(missing)}")
    try:
        columns = [(n, _PCD_TYPES[(t, int(s))], int(c)) for n, s, t, c in zip(names, sizes, types, counts, strict=True)]
        n_points = (
            int(header["POINTS"][0]) if "POINTS" in header else int(header["WIDTH"][0]) * int(header["HEIGHT"][0])
        )
    except (KeyError, ValueError, IndexError) as exc:
        raise FileFormatError(f"{path}: PCD header: bad SIZE/TYPE/COUNT/POINTS values ({exc})") from exc
    # Fields are made unique: PCL writes padding fields all named "_".
    dtype = np.dtype([(f"{n}#{i}", "<" + t, (c,)) for i, (n, t, c) in enumerate(columns)])
    xyz = [f"{n}#{i}" for i, (n, _, _) in enumerate(columns) if n in ("x", "y", "z")]
    xyz = sorted(xyz, key=lambda f: "xyz".index(f.split("#")[0]))
    kind = header["DATA"][0] if header["DATA"] else ""
    body = data[start:]
    if n_points == 0:
        return np.zeros((0, 3))
    if kind == "ascii":
        try:
            table = np.loadtxt(io.StringIO(body.decode("ascii")), dtype=np.float64, ndmin=2)
        except ValueError as exc:
            raise FileFormatError(f"{path}: PCD ascii data: expected numbers ({exc})") from exc
        width = sum(c for _, _, c in columns)
        if table.shape != (n_points, width):
            raise FileFormatError(
                f"{path}: PCD ascii data: expected {n_points} rows of {width} numbers, got {table.shape}"
            )
        offsets = np.cumsum([0] + [c for _, _, c in columns])
        return np.stack([table[:, offsets[names.index(a)]] for a in "xyz"], axis=1)
    if kind == "binary":
        need = n_points * dtype.itemsize
        if len(body) < need:
            raise FileFormatError(f"{path}: PCD binary data: {n_points} points need {need} bytes, got {len(body)}")
        rows = np.frombuffer(body, dtype=dtype, count=n_points)
    elif kind == "binary_compressed":
        if len(body) < 8:
            raise FileFormatError(f"{path}: PCD binary_compressed data: missing the two size words")
        packed, unpacked = (int(v) for v in np.frombuffer(body[:8], dtype="<u4"))
        raw = _lzf_decompress(path, body[8 : 8 + packed], unpacked)
        if unpacked != n_points * dtype.itemsize:
            raise FileFormatError(
                f"{path}: PCD binary_compressed data: {unpacked} bytes do not hold {n_points} points of "
                f"{dtype.itemsize} bytes"
            )
        # Compressed data is stored field by field (all x, then all y, ...), not point by point.
        rows = np.empty(n_points, dtype=dtype)
        offset = 0
        for name in dtype.names or ():
            sub = dtype.fields[name][0]
            size = n_points * sub.itemsize
            rows[name] = np.frombuffer(raw[offset : offset + size], dtype=sub.base).reshape(n_points, *sub.shape)
            offset += size
    else:
        raise FileFormatError(f"{path}: field 'DATA': expected ascii, binary or binary_compressed, got {kind!r}")
    return np.stack([rows[f][:, 0].astype(np.float64) for f in xyz], axis=1)


def _lzf_decompress(path: Path, src: bytes, size: int) -> bytes:
    """LZF (liblzf) decompression, as PCL's binary_compressed uses."""
    out = bytearray()
    i, n = 0, len(src)
    while i < n:
        ctrl = src[i]
        i += 1
        if ctrl < 32:  # a literal run of ctrl + 1 bytes
            out += src[i : i + ctrl + 1]
            i += ctrl + 1
            continue
        length = ctrl >> 5
        if length == 7:
            length += src[i]
            i += 1
        ref = len(out) - ((ctrl & 0x1F) << 8) - src[i] - 1
        i += 1
        if ref < 0 or i > n:
            raise FileFormatError(f"{path}: PCD binary_compressed data: corrupt LZF stream")
        length += 2
        if ref + length <= len(out):
            out += out[ref : ref + length]
        else:  # an overlapping reference repeats what it is producing
            for k in range(length):
                out.append(out[ref + k])
    if len(out) != size:
        raise FileFormatError(f"{path}: PCD binary_compressed data: expected {size} bytes, decompressed {len(out)}")
    return bytes(out)


# ---------------------------------------------------------------------------------------------------------------
# Writing (simulated observations to files; every reader's round trip is tested against these)


def save_cloud(
    path: str | os.PathLike[str], points: np.ndarray, *, encoding: Literal["binary", "ascii"] = "binary"
) -> None:
    """Write (N, 3) points in the format of the file's suffix, as float64 (exactly recoverable) in every format
    but ASCII ones, which print 17 significant digits (also exact). Written atomically."""
    path = Path(path)
    pts = np.ascontiguousarray(np.asarray(points, dtype="<f8"))
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InvalidInputError(f"points: expected an (N, 3) array, got shape {pts.shape}")
    suffix = path.suffix.lower()
    n = len(pts)
    # The rows of the ascii formats and of .xyz/.txt, or the little-endian doubles of the binary ones.
    text = encoding == "ascii" or suffix in (".xyz", ".txt")
    body = "".join(f"{x:.17g} {y:.17g} {z:.17g}\n" for x, y, z in pts.tolist()).encode() if text else pts.tobytes()
    if suffix == ".ply":
        fmt = "binary_little_endian" if encoding == "binary" else "ascii"
        head = f"ply\nformat {fmt} 1.0\nelement vertex {n}\nproperty double x\nproperty double y\nproperty double z\n"
        data = (head + "end_header\n").encode() + body
    elif suffix == ".pcd":
        head = (
            "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 8 8 8\nTYPE F F F\n"
            f"COUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {encoding}\n"
        )
        data = head.encode() + body
    elif suffix == ".npy":
        buf = io.BytesIO()
        np.save(buf, pts)
        data = buf.getvalue()
    elif suffix == ".npz":
        buf = io.BytesIO()
        np.savez(buf, points=pts)
        data = buf.getvalue()
    elif suffix in (".xyz", ".txt"):
        data = body
    else:
        raise InvalidInputError(f"path: unknown cloud file type {suffix!r}; expected one of {_SUFFIX_LIST}")
    write_bytes_atomic(path, data)
