"""`dynmap project`: read one scan, write its range images as PNGs and an .npz."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dynmap.errors import DataError
from dynmap.io.atomic import atomic_save_npz
from dynmap.io.kitti import read_bin
from dynmap.io.pointcloud import read_pcd
from dynmap.projection import CHANNELS, project_scan, rings_from_scan_order
from dynmap.resources import embedded_scan_path
from dynmap.sensors import get_sensor

PNG_CHANNELS = ("range", "intensity", "height", "rangediff")


def read_scan_file(path: Path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """(N, 3) points, (N,) intensity or None, (N,) ring or None from a .bin or .pcd file."""
    if path.suffix == ".bin":
        points, intensity, _ = read_bin(path)
        return points, intensity, None
    if path.suffix == ".pcd":
        fields, _ = read_pcd(path)
        xyz = np.stack([fields["x"], fields["y"], fields["z"]], 1).astype(np.float32)
        ok = np.isfinite(xyz).all(1)
        inten = fields.get("intensity")
        ring = fields.get("ring")
        return (np.ascontiguousarray(xyz[ok]),
                None if inten is None else inten[ok].astype(np.float32),
                None if ring is None else ring[ok].astype(np.int16))
    raise DataError(path, "unknown scan format (expected .bin or .pcd)")


def project_file(scan: Path | None, out: Path, sensor_name: str = "hdl64e",
                 ordered: bool | None = None) -> dict:
    """Project ``scan`` (default: the embedded synthetic scan) and write into ``out``:
    ``<channel>.png`` for range, intensity, height, rangediff and ``channels.npz`` with every
    channel (C, H, W), ``channel_names``, ``valid``, ``point_pixel`` and ``pixel_point``.

    Returns a summary dict (points, shape, fill_ratio, ordered, files).
    """
    from dynmap.viz.range_image import save_channel_png

    scan = embedded_scan_path() if scan is None else Path(scan)
    sensor = get_sensor(sensor_name)
    points, intensity, ring = read_scan_file(scan)
    if len(points) == 0:
        raise DataError(scan, "scan holds no finite points")
    if ring is None:
        use_order = (scan.suffix == ".bin" and sensor.rows == 64) if ordered is None else ordered
        if use_order:
            if scan.suffix != ".bin":
                raise DataError(scan, "the ordered path needs a KITTI-ordered .bin scan")
            ring = rings_from_scan_order(points, sensor)
    ri = project_scan(points, intensity, sensor, ring=ring)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for name in PNG_CHANNELS:
        path = out / f"{name}.png"
        save_channel_png(path, ri.channel(name), ri.valid, name,
                         title=f"{scan.name}: {name}")
        files.append(path)
    npz = out / "channels.npz"
    atomic_save_npz(npz, channels=ri.channels(CHANNELS), channel_names=np.array(CHANNELS),
                    valid=ri.valid, point_pixel=ri.point_pixel, pixel_point=ri.pixel_point)
    files.append(npz)
    return {"points": len(points), "shape": ri.shape, "fill_ratio": ri.fill_ratio,
            "ordered": ring is not None, "files": files}
