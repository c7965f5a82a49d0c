"""Point-cloud files: PLY through `plyfile`, PCD through `pypcd4` (maintained parsers; we do
not hand-parse either format).

One convention for both formats: a cloud is (N, 3) coordinates plus named (N,) scalar fields
(float32/64, (u)int8/16/32; int64 is stored as int32 and bool as uint8). Writers are atomic
(a killed job never leaves half a file):

* :func:`write_ply` / :func:`read_ply` — binary little-endian (default) or ASCII;
* :func:`write_pcd` / :func:`read_pcd` — ``DATA binary`` (default), ``ascii`` or
  ``binary_compressed``, with the ``VIEWPOINT`` header (``tx ty tz qw qx qy qz``; see
  :func:`dynmap.geometry.pose_from_viewpoint`);
* :func:`write_cloud_stream` — the same files from chunks of points, for clouds larger than
  one process should hold: the records go to a scratch file first and the libraries write
  the header (which needs the total count) and stream the body from it.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Literal

import numpy as np

from dynmap.errors import DataError
from dynmap.io.atomic import atomic_write_stream

__all__ = ["cloud_columns", "read_pcd", "read_ply", "write_cloud_stream", "write_pcd",
           "write_ply"]

#: dtypes a field may have in a written file
_FIELD_DTYPES = {np.dtype(t) for t in ("float32", "float64", "int8", "uint8", "int16",
                                       "uint16", "int32", "uint32")}
PcdEncoding = Literal["binary", "ascii", "binary_compressed"]


def cloud_columns(points, fields: dict[str, np.ndarray] | None = None,
                  xyz_dtype=np.float32) -> dict[str, np.ndarray]:
    """``x``, ``y``, ``z`` (``xyz_dtype``) and the fields as (N,) arrays of writable dtypes.

    Raises:
        ValueError: points not (N, 3), a field of another length, a bad or duplicate name,
            an unsupported dtype.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    cols = {"x": pts[:, 0].astype(xyz_dtype), "y": pts[:, 1].astype(xyz_dtype),
            "z": pts[:, 2].astype(xyz_dtype)}
    for name, arr in (fields or {}).items():
        a = np.asarray(arr)
        if a.shape != (len(pts),):
            raise ValueError(f"field {name!r} has shape {a.shape}, expected ({len(pts)},)")
        if not name.isidentifier() or name in cols:
            raise ValueError(f"invalid or duplicate field name {name!r}")
        if a.dtype == np.int64:
            a = a.astype(np.int32)
        elif a.dtype == np.bool_:
            a = a.astype(np.uint8)
        if a.dtype not in _FIELD_DTYPES:
            raise ValueError(f"field {name!r}: unsupported dtype {a.dtype}")
        cols[name] = a
    return cols


def _records(cols: dict[str, np.ndarray]) -> np.ndarray:
    n = len(cols["x"])
    rec = np.empty(n, dtype=[(name, a.dtype.newbyteorder("<")) for name, a in cols.items()])
    for name, a in cols.items():
        rec[name] = a
    return rec


# ----------------------------------------------------------------------------- PLY


def _ply_data(rec: np.ndarray, binary: bool):
    from plyfile import PlyData, PlyElement

    return PlyData([PlyElement.describe(rec, "vertex")], text=not binary, byte_order="<",
                   comments=["written by dynmap"])


def write_ply(path: str | Path, points, fields: dict[str, np.ndarray] | None = None,
              binary: bool = True, xyz_dtype=np.float32) -> None:
    """Write points and per-point scalar fields as a PLY file (atomic).

    Args:
        points: (N, 3) coordinates [m].
        fields: name -> (N,) array (see the module docstring for the dtypes).
        binary: binary little-endian (default) or ASCII.
        xyz_dtype: float32 (default) or float64 for the coordinates.
    """
    data = _ply_data(_records(cloud_columns(points, fields, xyz_dtype)), binary)
    atomic_write_stream(path, data.write)  # streamed: no copy of the file in memory


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """The ``vertex`` element of a PLY file: property name -> (N,) array.

    Raises:
        DataError: missing file, not PLY, no vertex element, list properties, truncated data.
    """
    from plyfile import PlyData

    path = Path(path)
    if not path.exists():
        raise DataError(path, "PLY file does not exist")
    if not path.read_bytes()[:4].startswith(b"ply"):
        raise DataError(path, "not a PLY file (no 'ply' magic)")
    try:
        ply = PlyData.read(str(path), mmap=False)
    except Exception as exc:  # plyfile raises PlyParseError, ValueError, … on bad files
        problem = "truncated" if "end-of-file" in str(exc) or "early end" in str(exc) \
            else "unreadable"
        raise DataError(path, f"{problem} PLY file ({exc})") from None
    if "vertex" not in ply:
        raise DataError(path, "no vertex element")
    data = ply["vertex"].data
    names = data.dtype.names or ()
    if any(data.dtype[n].kind == "O" for n in names):
        raise DataError(path, "list properties are not supported")
    return {n: np.ascontiguousarray(data[n]).astype(data.dtype[n].newbyteorder("="))
            for n in names}


# ----------------------------------------------------------------------------- PCD


def _encoding(encoding: PcdEncoding):
    from pypcd4 import Encoding

    try:
        return {"binary": Encoding.BINARY, "ascii": Encoding.ASCII,
                "binary_compressed": Encoding.BINARY_COMPRESSED}[encoding]
    except KeyError:
        raise ValueError(f"unknown PCD encoding {encoding!r}; use binary, ascii or "
                         "binary_compressed") from None


def write_pcd(path: str | Path, points, fields: dict[str, np.ndarray] | None = None, *,
              viewpoint: np.ndarray | tuple | None = None, encoding: PcdEncoding = "binary",
              xyz_dtype=np.float32) -> None:
    """Write points and per-point scalar fields as a PCD file with pypcd4 (atomic).

    Args:
        points: (N, 3) coordinates [m].
        fields: name -> (N,) array.
        viewpoint: ``tx ty tz qw qx qy qz`` for the header (default identity).
        encoding: ``binary`` (default), ``ascii`` or ``binary_compressed``.
        xyz_dtype: float32 (default) or float64 for the coordinates.
    """
    from pypcd4 import PointCloud

    cols = cloud_columns(points, fields, xyz_dtype)
    pc = PointCloud.from_points(list(cols.values()), tuple(cols),
                                tuple(a.dtype.type for a in cols.values()))
    if viewpoint is not None:
        pc.metadata.viewpoint = tuple(float(v) for v in viewpoint)
    enc = _encoding(encoding)
    atomic_write_stream(path, lambda f: pc.save(f, encoding=enc))  # no in-memory copy


#: header keys every PCD file has (VERSION and VIEWPOINT are optional)
_PCD_KEYS = ("FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "POINTS", "DATA")
#: PCD value types: size in bytes allowed per TYPE letter
_PCD_SIZES = {"F": (4, 8), "I": (1, 2, 4, 8), "U": (1, 2, 4, 8)}


def _check_pcd_header(path: Path, head: bytes) -> tuple[dict[str, list[str]], int]:
    """The header entries of a PCD file and its length in bytes, checked so that pypcd4 only
    ever sees a well-formed header.

    Raises:
        DataError: empty file, no text header, a missing key or an inconsistent entry.
    """
    if not head:
        raise DataError(path, "empty PCD file")
    entries: dict[str, list[str]] = {}
    pos = 0
    while "DATA" not in entries:
        end = head.find(b"\n", pos)
        if end < 0:
            missing = [k for k in _PCD_KEYS if k not in entries]
            raise DataError(path, "not a PCD file: the header ends before its DATA line "
                                  f"(missing {', '.join(missing)})")
        try:
            line = head[pos:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise DataError(path, "not a PCD file (its header is not text)") from None
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        entries[key.upper()] = values
    missing = [k for k in _PCD_KEYS if k not in entries]
    if missing:
        raise DataError(path, f"PCD header lacks {', '.join(missing)}")
    fields = entries["FIELDS"]
    if not fields:
        raise DataError(path, "PCD header names no FIELDS")
    for key in ("SIZE", "TYPE", "COUNT"):
        if len(entries[key]) != len(fields):
            raise DataError(path, f"PCD header has {len(entries[key])} {key} entries for "
                                  f"{len(fields)} FIELDS")
    try:
        sizes = [int(v) for v in entries["SIZE"]]
        counts = [int(v) for v in entries["COUNT"]]
        width, height, points = (int(entries[k][0]) for k in ("WIDTH", "HEIGHT", "POINTS"))
    except (ValueError, IndexError):
        raise DataError(path, "PCD header: SIZE, COUNT, WIDTH, HEIGHT and POINTS must be "
                              "whole numbers") from None
    for name, t, size, count in zip(fields, entries["TYPE"], sizes, counts, strict=True):
        if size not in _PCD_SIZES.get(t.upper(), ()) or count < 1:
            raise DataError(path, f"PCD field {name!r}: TYPE {t} with SIZE {size} and COUNT "
                                  f"{count} is not a valid PCD type")
    if min(width, height, points) < 0 or points != width * height:
        raise DataError(path, f"PCD header: POINTS {points} is not WIDTH {width} × HEIGHT "
                              f"{height}")
    if "VIEWPOINT" in entries:
        try:
            if len([float(v) for v in entries["VIEWPOINT"]]) != 7:
                raise ValueError
        except ValueError:
            raise DataError(path, "PCD header: VIEWPOINT must be 7 numbers (tx ty tz qw qx "
                                  "qy qz)") from None
    if not entries["DATA"] or entries["DATA"][0].lower() not in (
            "ascii", "binary", "binary_compressed"):
        raise DataError(path, f"PCD header: unknown DATA {' '.join(entries['DATA'])!r}")
    entries["_record_bytes"] = [str(sum(a * b for a, b in zip(sizes, counts, strict=True)))]
    return entries, pos


def read_pcd(path: str | Path) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Read a PCD file.

    Returns:
        fields: name -> (N,) array for every field (``x``, ``y``, ``z``, ``intensity``, …).
        viewpoint: (7,) float64 ``tx ty tz qw qx qy qz`` from the VIEWPOINT header.

    Raises:
        DataError: missing file, a header that is not PCD, data shorter than the header's
            POINTS (a truncated file), or no x/y/z fields.
    """
    from pypcd4 import PointCloud

    path = Path(path)
    if not path.exists():
        raise DataError(path, "PCD file does not exist")
    if path.is_dir():
        raise DataError(path, "is a folder, not a PCD file")
    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
    entries, header_bytes = _check_pcd_header(path, head)
    points = int(entries["POINTS"][0])
    encoding = entries["DATA"][0].lower()
    if encoding == "binary":
        need = points * int(entries["_record_bytes"][0])
        have = path.stat().st_size - header_bytes
        if have < need:
            raise DataError(path, f"truncated PCD file: the header says {points:,} points "
                                  f"({need:,} bytes) but the file holds "
                                  f"{have // max(int(entries['_record_bytes'][0]), 1):,}")
    try:
        pc = PointCloud.from_path(path)
    except Exception as exc:  # pypcd4 raises assorted errors on bad data
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DataError(path, f"unreadable PCD data ({encoding}): {reason}") from None
    data = pc.pc_data
    if len(data) != points:
        raise DataError(path, f"truncated PCD file: the header says {points:,} points but the "
                              f"file holds {len(data):,}")
    names = data.dtype.names or ()
    if not {"x", "y", "z"} <= set(names):
        raise DataError(path, f"PCD has no x, y, z fields (fields: {', '.join(names)})")
    fields = {n: np.ascontiguousarray(data[n]) for n in names}
    return fields, np.asarray(pc.metadata.viewpoint, dtype=np.float64)


# ----------------------------------------------------------------------------- streamed


def write_cloud_stream(path: str | Path,
                       chunks: Iterable[tuple[np.ndarray, dict[str, np.ndarray]]]) -> int:
    """Write a ``.ply`` or ``.pcd`` (binary, chosen by the suffix) from chunks of
    ``(points (N_i, 3), fields)``, holding one chunk at a time; atomic.

    Every chunk must have the same fields in the same order. Returns the number of points.

    Raises:
        ValueError: unknown suffix, no chunks. DataError: a chunk's fields differ.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".ply", ".pcd"):
        raise ValueError(f"{path}: unknown point-cloud suffix {path.suffix!r} (use .ply or "
                         ".pcd)")
    path.parent.mkdir(parents=True, exist_ok=True)
    body = path.with_name(f".{path.name}.body.tmp")
    final = path.with_name(f".{path.name}.tmp")
    total = 0
    dtype: np.dtype | None = None
    try:
        with open(body, "wb") as fh:
            for k, (points, fields) in enumerate(chunks):
                rec = _records(cloud_columns(points, fields))
                if dtype is None:
                    dtype = rec.dtype
                elif rec.dtype != dtype:
                    raise DataError(path, f"chunk {k}: fields {rec.dtype.names} differ from "
                                          f"the first chunk's {dtype.names}")
                fh.write(rec.tobytes())
                total += len(rec)
        if dtype is None:
            raise ValueError(f"{path}: nothing to write (no chunks)")
        with open(final, "wb") as out:
            if suffix == ".ply":
                # plyfile writes the header and the body from a memory map of the records
                records = np.memmap(body, dtype=dtype, mode="r", shape=(total,)) if total \
                    else np.zeros(0, dtype)
                _ply_data(records, binary=True).write(out)
                del records
            else:
                out.write(_pcd_header(dtype, total).encode("ascii"))
                with open(body, "rb") as src:
                    shutil.copyfileobj(src, out, 1 << 24)
        os.replace(final, path)
    finally:
        body.unlink(missing_ok=True)
        final.unlink(missing_ok=True)
    return total


def _pcd_header(dtype: np.dtype, points: int) -> str:
    """pypcd4's header for ``points`` records of ``dtype`` (binary data)."""
    from pypcd4 import PointCloud

    empty = PointCloud.from_points([np.zeros(0, dtype[n]) for n in dtype.names], dtype.names,
                                   tuple(dtype[n].type for n in dtype.names))
    meta = empty.metadata.model_copy(update={"points": points, "width": points})
    return meta.compose_header(data=_encoding("binary"))
