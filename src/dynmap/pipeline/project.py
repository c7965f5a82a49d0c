"""`dynmap project`: read one scan, write its range images as PNGs and an .npz."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dynmap.errors import DataError
from dynmap.io.atomic import atomic_save_npz
from dynmap.io.kitti import read_bin, read_nuscenes_bin
from dynmap.io.readers import pcd_scan
from dynmap.io.rosbag import detect_ring_order
from dynmap.pipeline.outdir import check_output_folder
from dynmap.projection import CHANNELS, project_scan, ring_problem, rings_from_scan_order
from dynmap.resources import embedded_scan_path
from dynmap.sensors import get_sensor

PNG_CHANNELS = ("range", "intensity", "height", "rangediff")


def read_scan_file(path: Path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """(N, 3) points, (N,) intensity or None, (N,) ring or None (as stored) from a KITTI
    ``.bin``, a nuScenes ``.pcd.bin`` or a ``.pcd`` file."""
    if path.name.endswith(".pcd.bin"):
        points, intensity, ring, _ = read_nuscenes_bin(path)
        return points, intensity, ring
    if path.suffix == ".bin":
        points, intensity, _ = read_bin(path)
        return points, intensity, None
    if path.suffix == ".pcd":
        return pcd_scan(path)[:3]
    raise DataError(path, "unknown scan format (expected .bin, .pcd.bin or .pcd)")


def project_file(scan: Path | None, out: Path, sensor_name: str = "hdl64e",
                 ordered: bool | None = None) -> dict:
    """Project ``scan`` (default: the embedded synthetic scan) and write into ``out``:
    ``<channel>.png`` for range, intensity, height, rangediff and ``channels.npz`` with every
    channel (C, H, W), ``channel_names``, ``valid``, ``point_pixel`` and ``pixel_point``.

    Returns a summary dict (points, shape, fill_ratio, ordered, files).
    """
    from dynmap.viz.range_image import save_channel_png

    out = check_output_folder(out, ())  # its PNGs and .npz are replaced in place
    scan = embedded_scan_path() if scan is None else Path(scan)
    sensor = get_sensor(sensor_name)
    points, intensity, ring = read_scan_file(scan)
    if len(points) == 0:
        raise DataError(scan, "scan holds no finite points")
    if ring is not None and detect_ring_order(points, ring) == "bottom-first":
        ring = (sensor.rows - 1 - ring).astype(np.int16)  # dynmap's rows: 0 = the top beam
    if ring is None:
        use_order = (scan.suffix == ".bin" and sensor.rows == 64) if ordered is None else ordered
        if use_order:
            if scan.suffix != ".bin":
                raise DataError(scan, "the ordered path needs a KITTI-ordered .bin scan")
            ring = rings_from_scan_order(points, sensor)
            if ordered is None and ring_problem(points, ring, sensor) is not None:
                ring = None  # auto: a cropped scan has no beam order, use the elevations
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
