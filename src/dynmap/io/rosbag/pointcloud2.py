"""``sensor_msgs/msg/PointCloud2``: decoding any field layout into arrays, and encoding
arrays into a message of a chosen layout (:class:`CloudLayout`, to test readers on many).

Fields are decoded from their ``PointField`` table: any ``point_step`` and field order,
either byte order, padding at the end of rows (``row_step``), organised clouds
(``height > 1``); ``x y z`` float32 or float64; intensity from ``intensity`` or else
``reflectivity``; the beam index from ``ring`` or else ``channel``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dynmap.errors import DataError
from dynmap.io.rosbag.messages import POINTCLOUD2, header, stamp_ns

#: PointField datatype code → numpy type (without byte order).
POINTFIELD_TYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4",
                                    7: "f4", 8: "f8"}
_POINTFIELD_CODES = {v: k for k, v in POINTFIELD_TYPES.items()}

INTENSITY_FIELDS = ("intensity", "reflectivity")
RING_FIELDS = ("ring", "channel")

#: Scans probed at open time for the ring count, ring order and intensity scale.
_PROBE_SCANS = 5




@dataclass(frozen=True, eq=False)
class DecodedCloud:
    """Arrays of one PointCloud2 message, non-finite / origin points removed.

    Attributes:
        points: (N, 3) float32 in the message's frame [m].
        intensity: (N,) float32 as stored (not scaled), or None.
        ring: (N,) int64 beam index as stored (driver's numbering), or None.
        kept: (height * width,) bool, which of the message's points were kept (row-major).
        stamp_ns: header stamp [ns].
        frame_id: header frame id.
        intensity_field: name of the field the intensity came from, or None.
        ring_field: name of the field the ring came from, or None.
    """

    points: np.ndarray
    intensity: np.ndarray | None
    ring: np.ndarray | None
    kept: np.ndarray
    stamp_ns: int
    frame_id: str
    intensity_field: str | None = None
    ring_field: str | None = None

    @property
    def dropped(self) -> int:
        return int((~self.kept).sum())


def decode_pointcloud2(msg: Any, source: str | Path | None = None, *,
                       drop_origin: bool = True) -> DecodedCloud:
    """Decode a ``sensor_msgs/msg/PointCloud2`` (as deserialised by rosbags, or any object
    with the same attributes).

    Args:
        msg: the message: ``header``, ``height``, ``width``, ``fields`` (``name``, ``offset``,
            ``datatype``, ``count``), ``is_bigendian``, ``point_step``, ``row_step``, ``data``.
        source: named in errors (the bag).
        drop_origin: also drop points exactly at (0, 0, 0) ("no return" in organised clouds).

    Raises:
        DataError: no x/y/z fields, a field outside the point, an unknown datatype on a field
            that is used, truncated data, or a non-integral ring.
    """
    height, width = int(msg.height), int(msg.width)
    step, row_step = int(msg.point_step), int(msg.row_step)
    n = height * width
    fields: dict[str, tuple[int, str]] = {}
    for f in msg.fields:
        fields.setdefault(str(f.name), (int(f.offset), int(f.datatype)))
    missing = [c for c in "xyz" if c not in fields]
    if missing:
        raise DataError(source, f"PointCloud2 has no {', '.join(missing)} field "
                                f"(fields: {', '.join(fields) or 'none'})")
    inten_name = next((k for k in INTENSITY_FIELDS if k in fields), None)
    ring_name = next((k for k in RING_FIELDS if k in fields), None)
    used = ["x", "y", "z"] + [k for k in (inten_name, ring_name) if k is not None]
    order = ">" if msg.is_bigendian else "<"
    formats = []
    for name in used:
        offset, code = fields[name]
        if code not in POINTFIELD_TYPES:
            raise DataError(source, f"PointCloud2 field {name!r} has unknown datatype {code}")
        fmt = np.dtype(order + POINTFIELD_TYPES[code])
        if offset < 0 or offset + fmt.itemsize > step:
            raise DataError(source, f"PointCloud2 field {name!r} (offset {offset}, "
                                    f"{fmt.itemsize} bytes) lies outside point_step {step}")
        formats.append(fmt)
    if n and row_step < width * step:
        raise DataError(source, f"PointCloud2 row_step {row_step} < width {width} × "
                                f"point_step {step}")
    data = np.frombuffer(msg.data, dtype=np.uint8) if not isinstance(msg.data, np.ndarray) \
        else msg.data.view(np.uint8).reshape(-1)
    if n and data.size < (height - 1) * row_step + width * step:
        raise DataError(source, f"PointCloud2 data has {data.size} bytes, expected "
                                f"{height} rows × {row_step} bytes (truncated message)")
    if n == 0:
        empty = np.zeros(0, np.float32)
        return DecodedCloud(np.zeros((0, 3), np.float32), empty if inten_name else None,
                            np.zeros(0, np.int64) if ring_name else None, np.zeros(0, bool),
                            stamp_ns(msg.header.stamp), str(msg.header.frame_id),
                            inten_name, ring_name)
    if row_step != width * step:
        # Rows carry padding after the last point: drop it so points are evenly spaced.
        rows = np.lib.stride_tricks.as_strided(data, shape=(height, width * step),
                                               strides=(row_step, 1))
        buf = np.ascontiguousarray(rows).reshape(-1)
    else:
        buf = data[: n * step]
    dtype = np.dtype({"names": used, "formats": formats,
                      "offsets": [fields[k][0] for k in used], "itemsize": step})
    rec = np.frombuffer(buf, dtype=dtype, count=n)
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float32)
    kept = np.isfinite(xyz).all(axis=1)
    intensity = None
    if inten_name is not None:
        intensity = rec[inten_name].astype(np.float32)
        kept &= np.isfinite(intensity)
    if drop_origin:
        kept &= np.any(xyz != 0, axis=1)
    ring = None
    if ring_name is not None:
        raw = rec[ring_name]
        if raw.dtype.kind == "f":
            ok = raw[kept]
            if not (np.isfinite(ok).all() and np.all(ok == np.round(ok))):
                raise DataError(source, f"PointCloud2 field {ring_name!r} holds non-integral "
                                        "values; it cannot be a beam index")
        ring = raw[kept].astype(np.int64)
    all_kept = bool(kept.all())
    return DecodedCloud(
        points=xyz if all_kept else np.ascontiguousarray(xyz[kept]),
        intensity=None if intensity is None else (intensity if all_kept else intensity[kept]),
        ring=ring, kept=kept, stamp_ns=stamp_ns(msg.header.stamp),
        frame_id=str(msg.header.frame_id), intensity_field=inten_name, ring_field=ring_name)


@dataclass(frozen=True)
class CloudLayout:
    """How :func:`encode_pointcloud2` lays out points (to test readers on many layouts).

    Attributes:
        intensity_field: name of the intensity field (``intensity``, ``reflectivity``) or None.
        intensity_dtype: numpy type of it (``f4``, ``u1``, ``u2``, …); integer types store
            ``round(intensity * intensity_max)``.
        intensity_max: full-scale value for integer intensity types.
        ring_field: ``ring``, ``channel`` or None.
        ring_dtype: ``u1``, ``u2``, ``i4``, …
        ring_order: ``top-first`` (Ouster) or ``bottom-first`` (Velodyne driver); the
            latter stores ``rows - 1 - ring``.
        rows: number of beams, needed for ``bottom-first``.
        xyz_dtype: ``f4`` or ``f8``.
        big_endian: byte order of every field.
        point_padding: extra bytes after the last field of every point.
        row_padding: extra bytes at the end of every row (row_step > width × point_step).
        height: rows of an organised cloud; points are padded with NaN to fill it.
        reverse_fields: put the fields in the reverse order in each point.
    """

    intensity_field: str | None = "intensity"
    intensity_dtype: str = "f4"
    intensity_max: float = 255.0
    ring_field: str | None = "ring"
    ring_dtype: str = "u2"
    ring_order: Literal["top-first", "bottom-first"] = "top-first"
    rows: int | None = None
    xyz_dtype: str = "f4"
    big_endian: bool = False
    point_padding: int = 0
    row_padding: int = 0
    height: int = 1
    reverse_fields: bool = False


def encode_pointcloud2(typestore: Any, points: np.ndarray, intensity: np.ndarray | None,
                       ring: np.ndarray | None, stamp_ns: int, frame_id: str,
                       layout: CloudLayout = CloudLayout(), seq: int = 0) -> Any:
    """Build a ``sensor_msgs/msg/PointCloud2`` for ``typestore`` from (N, 3) points, (N,)
    intensity in [0, 1] and (N,) int ring (0 = top beam), laid out as ``layout`` says."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(points)
    order = ">" if layout.big_endian else "<"
    specs: list[tuple[str, str]] = [(c, layout.xyz_dtype) for c in "xyz"]
    if layout.intensity_field and intensity is not None:
        specs.append((layout.intensity_field, layout.intensity_dtype))
    if layout.ring_field and ring is not None:
        specs.append((layout.ring_field, layout.ring_dtype))
    if layout.reverse_fields:
        specs = specs[::-1]
    offsets, off = [], 0
    for _, t in specs:
        size = np.dtype(t).itemsize
        off = -(-off // size) * size  # natural alignment, as C structs do
        offsets.append(off)
        off += size
    step = -(-off // 4) * 4 + layout.point_padding
    height = max(1, int(layout.height))
    width = -(-n // height) if n else 0
    total = height * width
    dtype = np.dtype({"names": [s[0] for s in specs],
                      "formats": [order + s[1] for s in specs], "offsets": offsets,
                      "itemsize": step})
    rec = np.zeros(total, dtype=dtype)
    for i, c in enumerate("xyz"):
        col = np.full(total, np.nan)
        col[:n] = points[:, i]
        rec[c] = col
    if layout.intensity_field and intensity is not None:
        vals = np.asarray(intensity, dtype=np.float64)
        if np.dtype(layout.intensity_dtype).kind in "iu":
            vals = np.round(np.clip(vals, 0, 1) * layout.intensity_max)
        col = np.zeros(total)
        col[:n] = vals
        rec[layout.intensity_field] = col
    if layout.ring_field and ring is not None:
        r = np.asarray(ring, dtype=np.int64)
        if layout.ring_order == "bottom-first":
            if layout.rows is None:
                raise ValueError("CloudLayout.rows is needed for ring_order='bottom-first'")
            r = layout.rows - 1 - r
        col = np.zeros(total, np.int64)
        col[:n] = r
        rec[layout.ring_field] = col
    rows = rec.view(np.uint8).reshape(height, width * step)
    if layout.row_padding:
        rows = np.hstack([rows, np.full((height, layout.row_padding), 0xAB, np.uint8)])
    PointField = typestore.types["sensor_msgs/msg/PointField"]
    fields = [PointField(name=name, offset=o, datatype=_POINTFIELD_CODES[t], count=1)
              for (name, t), o in zip(specs, offsets, strict=True)]
    return typestore.types[POINTCLOUD2](
        header=header(typestore, stamp_ns, frame_id, seq), height=height, width=width,
        fields=fields, is_bigendian=layout.big_endian, point_step=step,
        row_step=width * step + layout.row_padding,
        data=np.ascontiguousarray(rows).reshape(-1), is_dense=total == n)
