"""Dataset readers: one class per layout, one registry, one :class:`Frame` type.

| format          | layout                                                                 |
| --------------- | ---------------------------------------------------------------------- |
| `kitti-object`  | `velodyne/NNNNNN.bin`, `label_2/`, `calib/`, `image_2/` (KITTI object)   |
| `semantickitti` | `velodyne/`, `labels/`, `poses.txt`, `calib.txt`, `times.txt` (a sequence) |
| `folder`        | `*.bin` or `*.pcd` scans (sensor frame), optional KITTI-format LiDAR poses |
| `rosbag`        | ROS 1 `.bag` / ROS 2 bag folder, `sensor_msgs/PointCloud2` + odometry/tf  |
| `dmb`           | Dynamic Map Benchmark: `pcd/NNNNNN.pcd` (world frame, pose in the   |
|                 | VIEWPOINT header) and `gt_cloud.pcd`                                 |
| `nuscenes`      | nuScenes `*.pcd.bin` scans (x, y, z, intensity 0–255, ring; HDL-32E), |
|                 | a folder of them or a dataroot with `samples/LIDAR_TOP`              |

Every reader returns :class:`~dynmap.io.frame.Frame` with points in the sensor frame, and
raises :class:`~dynmap.errors.DataError` naming the file for bad input (a missing, empty,
truncated or garbled file; values implausible for the layout). Points with a NaN or
infinite coordinate are dropped (the count is in ``Frame.dropped_points``; per-point arrays
such as labels are dropped with them).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np

from dynmap.classes import semantickitti_to_dynamic
from dynmap.errors import DataError
from dynmap.geometry import pose_from_viewpoint
from dynmap.io import kitti
from dynmap.io.dataset import DatasetReader, layout_hint, scan_files
from dynmap.io.frame import Frame
from dynmap.io.pointcloud import read_pcd
from dynmap.io.rosbag import RosbagReader, detect_ring_order, is_rosbag
from dynmap.sensors import HDL32E, HDL64E, SensorModel

__all__ = ["READERS", "DatasetFormat", "DatasetReader", "DmbReader", "FolderReader",
           "KittiObjectReader", "NuScenesReader", "RosbagReader", "SemanticKittiReader",
           "detect_format", "open_dataset", "pcd_scan", "read_gt_cloud"]

#: ``--format`` values: ``auto`` (detect) or a key of :data:`READERS`
DatasetFormat = Literal["auto", "kitti-object", "semantickitti", "folder", "dmb", "rosbag",
                        "nuscenes"]
NUSCENES_SUFFIX = ".pcd.bin"


def pcd_scan(path: Path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None,
                                  np.ndarray]:
    """A PCD scan in the sensor frame: (N, 3) float32 points, (N,) float32 intensity or None,
    (N,) int16 ring or None (as stored), and the (N_file,) bool mask of the points kept
    (finite coordinates and intensity).

    Raises:
        DataError: unreadable PCD, no x/y/z (see :func:`dynmap.io.pointcloud.read_pcd`).
    """
    fields, _ = read_pcd(path)
    xyz = np.stack([fields["x"], fields["y"], fields["z"]], 1).astype(np.float32)
    inten = fields.get("intensity")
    kept = np.isfinite(xyz).all(1)
    if inten is not None:
        inten = inten.astype(np.float32)
        kept &= np.isfinite(inten)
    ring = fields.get("ring")
    return (np.ascontiguousarray(xyz[kept]),
            None if inten is None else np.ascontiguousarray(inten[kept]),
            None if ring is None else ring[kept].astype(np.int16), kept)


class KittiObjectReader(DatasetReader):
    """KITTI object detection layout (``training/`` or ``testing/``).

    ``velodyne/NNNNNN.bin`` is required; ``label_2/``, ``calib/`` and ``image_2/`` are read
    where present (a frame without a label file has ``objects=None``).
    """

    format = "kitti-object"
    ordered = True

    def __init__(self, root: str | Path, sensor: SensorModel = HDL64E) -> None:
        super().__init__(root, sensor)
        self._scans = self.use_scans(self.root / "velodyne", ".bin")

    def read(self, index: int) -> Frame:
        scan = self._scans[index]
        fid = scan.stem
        points, intensity, kept = kitti.read_bin(scan)
        label_path = self.root / "label_2" / f"{fid}.txt"
        calib_path = self.root / "calib" / f"{fid}.txt"
        image_path = self.root / "image_2" / f"{fid}.png"
        objects = kitti.read_object_labels(label_path) if label_path.exists() else None
        calib = kitti.read_object_calib(calib_path) if calib_path.exists() else None
        if objects is not None and calib is None:
            raise DataError(calib_path, "labels exist but the calibration file is missing")
        return Frame(
            index=index, frame_id=fid, points=points, intensity=intensity, objects=objects,
            calib=calib, image_path=image_path if image_path.exists() else None, source=scan,
            dropped_points=int((~kept).sum()), kept_mask=None if kept.all() else kept)


class SemanticKittiReader(DatasetReader):
    """One SemanticKITTI / KITTI odometry sequence folder (``sequences/NN``).

    ``poses.txt`` holds camera-0 poses; they are turned into LiDAR poses with
    ``inv(Tr) @ P @ Tr`` using ``Tr`` from ``calib.txt``. Frames without a label file have
    ``labels=None``. ``times.txt`` is optional.
    """

    format = "semantickitti"
    ordered = True

    def __init__(self, root: str | Path, sensor: SensorModel = HDL64E,
                 unknown_classes: str = "error") -> None:
        super().__init__(root, sensor)
        self.unknown_classes = unknown_classes
        self._scans = self.use_scans(self.root / "velodyne", ".bin")
        n = len(self._scans)
        self.poses: np.ndarray | None = None
        self.calib_Tr: np.ndarray | None = None
        poses_path = self.root / "poses.txt"
        if poses_path.exists():
            calib_path = self.root / "calib.txt"
            if not calib_path.exists():
                raise DataError(calib_path, "poses.txt exists but calib.txt (with Tr) is missing")
            _, self.calib_Tr = kitti.read_odometry_calib(calib_path)
            cam = kitti.read_poses(poses_path, expected=n)[:n]
            self.poses = kitti.camera_to_lidar_poses(cam, self.calib_Tr)
            self.has_poses = True
        times_path = self.root / "times.txt"
        self.times = kitti.read_times(times_path, expected=n)[:n] if times_path.exists() else None

    def read(self, index: int) -> Frame:
        scan = self._scans[index]
        fid = scan.stem
        points, intensity, kept = kitti.read_bin(scan)
        label_path = self.root / "labels" / f"{fid}.label"
        labels = instances = dynamic = None
        if label_path.exists():
            labels, instances = kitti.read_semantic_label(label_path, num_points=len(kept))
            labels, instances = labels[kept], instances[kept]
            try:
                dynamic = semantickitti_to_dynamic(labels, unknown=self.unknown_classes)
            except ValueError as exc:
                raise DataError(label_path, str(exc)) from None
        return Frame(
            index=index, frame_id=fid, points=points, intensity=intensity, labels=labels,
            instances=instances, dynamic=dynamic,
            pose=None if self.poses is None else self.poses[index],
            timestamp=None if self.times is None else float(self.times[index]), source=scan,
            dropped_points=int((~kept).sum()), kept_mask=None if kept.all() else kept)


class FolderReader(DatasetReader):
    """A plain folder of ``.bin`` (KITTI layout) or ``.pcd`` scans in the sensor frame.

    Poses, if any, come from a KITTI-format file (12 values per line) of *LiDAR* poses
    (sensor → world): ``poses`` if given, else ``poses.txt`` in the folder. A PCD's
    ``intensity`` field is used where present, and its ``ring`` field gives beam indices.
    nuScenes ``*.pcd.bin`` files are read as :class:`NuScenesReader` reads them.
    """

    format = "folder"
    #: which scan files the folder may hold
    suffixes: tuple[str, ...] = (".bin", ".pcd")

    def __init__(self, root: str | Path, sensor: SensorModel = HDL64E,
                 poses: str | Path | None = None) -> None:
        super().__init__(root, sensor)
        folder = self._scan_folder()
        found = {suffix: scan_files(folder, suffix) for suffix in self.suffixes}
        kinds = [k for k, files in found.items() if files]
        if len(kinds) > 1:
            raise DataError(folder, f"holds both {' and '.join(kinds)} scans; keep one kind "
                                    "per folder")
        if not kinds:
            raise DataError(folder, f"no {' or '.join(self.suffixes)} scans found"
                            + layout_hint(folder))
        self._scans = found[kinds[0]]
        self.nuscenes = all(p.name.endswith(NUSCENES_SUFFIX) for p in self._scans)
        self.ordered = kinds[0] == ".bin" and not self.nuscenes
        self.frame_ids = [p.name.removesuffix(NUSCENES_SUFFIX) if self.nuscenes else p.stem
                          for p in self._scans]
        poses_path = Path(poses) if poses is not None else self.root / "poses.txt"
        self.poses = None
        if poses is not None or poses_path.exists():
            self.poses = kitti.read_poses(poses_path, expected=len(self._scans))
            self.has_poses = True
        self.ring_order = "top-first"
        if self.nuscenes:
            probe = kitti.read_nuscenes_bin(self._scans[0])
            self.ring_order = detect_ring_order(probe[0], probe[2])

    def _scan_folder(self) -> Path:
        return self.root / "velodyne" if (self.root / "velodyne").is_dir() else self.root

    def read(self, index: int) -> Frame:
        scan = self._scans[index]
        ring = None
        if self.nuscenes:
            points, intensity, ring, kept = kitti.read_nuscenes_bin(scan)
            if ring.size and ring.max() >= self.sensor.rows:
                raise DataError(scan, f"ring index {int(ring.max())} does not exist on the "
                                      f"{self.sensor.name} ({self.sensor.rows} beams); give "
                                      "the right --sensor")
            if self.ring_order == "bottom-first":
                ring = (self.sensor.rows - 1 - ring).astype(np.int16)
        elif scan.suffix == ".bin":
            points, intensity, kept = kitti.read_bin(scan)
        else:
            points, intensity, ring, kept = pcd_scan(scan)
        if not kept.any():
            raise DataError(scan, "scan holds no points with finite coordinates")
        return Frame(
            index=index, frame_id=self.frame_ids[index], points=points, intensity=intensity,
            ring=ring, pose=None if self.poses is None else self.poses[index], source=scan,
            dropped_points=int((~kept).sum()), kept_mask=None if kept.all() else kept)


class NuScenesReader(FolderReader):
    """nuScenes LiDAR scans: ``*.pcd.bin`` files of float32 x, y, z, intensity (0–255) and
    ring index, from the HDL-32E (the default sensor here), in the sensor frame.

    ``root`` is a folder of such files (e.g. ``samples/LIDAR_TOP``) or a nuScenes dataroot
    holding ``samples/LIDAR_TOP``. Intensity is divided by 255; the ring gives each point's
    beam (its order, bottom or top first, is found from the first scan's elevations), so the
    ordered projection needs no point order. Poses: a KITTI-format ``poses.txt`` of LiDAR
    poses in the folder (or ``poses``), as for ``folder``; nuScenes' own pose tables are not
    read.
    """

    format = "nuscenes"
    suffixes = (NUSCENES_SUFFIX,)

    def __init__(self, root: str | Path, sensor: SensorModel = HDL32E,
                 poses: str | Path | None = None) -> None:
        super().__init__(root, sensor, poses)
        self.sensor_source = "ring"  # the HDL-32E's beams come with every point

    def _scan_folder(self) -> Path:
        lidar = self.root / "samples" / "LIDAR_TOP"
        return lidar if lidar.is_dir() else self.root


class DmbReader(DatasetReader):
    """Dynamic Map Benchmark layout (KTH-RPL/DynamicMap_Benchmark, ``docs/data/creation.md``):
    ``pcd/NNNNNN.pcd`` in the world frame with the scan pose in the PCD ``VIEWPOINT`` header
    (``tx ty tz qw qx qy qz``), and the ground-truth map ``gt_cloud.pcd`` whose ``intensity``
    is 1 on dynamic points.

    Points are returned in the sensor frame (``inv(pose) @ p``). The benchmark's scans carry
    its label in ``intensity`` (1 *moving*, 0 other; SemanticKITTI ids 252–259 only), not
    reflectance: a field holding only 0 and 1 is read as that label (``Frame.moving``) and
    ``Frame.intensity`` is None; any other values are reflectance. dynmap's own layout adds
    ``labels/NNNNNN.label`` (SemanticKITTI classes of the PCD's points, in its order; the
    benchmark ignores the folder): where present, ``Frame.labels`` and the *movable* ground
    truth ``Frame.dynamic`` come from it.
    """

    format = "dmb"
    has_poses = True

    def __init__(self, root: str | Path, sensor: SensorModel = HDL64E) -> None:
        super().__init__(root, sensor)
        self._scans = self.use_scans(self.root / "pcd", ".pcd")

    def read(self, index: int) -> Frame:
        scan = self._scans[index]
        fields, vp = read_pcd(scan)
        try:
            pose = pose_from_viewpoint(vp)
        except ValueError as exc:
            raise DataError(scan, f"VIEWPOINT {' '.join(f'{v:g}' for v in vp)} is not a pose "
                                  f"(tx ty tz qw qx qy qz): {exc}") from None
        xyz = np.stack([fields["x"], fields["y"], fields["z"]], 1).astype(np.float64)
        kept = np.isfinite(xyz).all(1)
        if "intensity" in fields:  # a NaN intensity drops its point, as in pcd_scan
            kept &= np.isfinite(fields["intensity"])
        if not kept.any():
            raise DataError(scan, "scan holds no points with finite coordinates")
        local = (xyz[kept] - pose[:3, 3]) @ pose[:3, :3]  # world → sensor: Rᵀ (p − t)
        intensity = moving = None
        if "intensity" in fields:
            values = fields["intensity"][kept].astype(np.float32)
            if np.isin(values, (0.0, 1.0)).all():
                moving = values.astype(np.uint8)  # the benchmark's label, not reflectance
            else:
                intensity = values
        labels = instances = dynamic = None
        label_path = self.root / "labels" / f"{scan.stem}.label"
        if label_path.exists():
            labels, instances = kitti.read_semantic_label(label_path, num_points=len(kept))
            labels, instances = labels[kept], instances[kept]
            try:
                dynamic = semantickitti_to_dynamic(labels)
            except ValueError as exc:
                raise DataError(label_path, str(exc)) from None
        return Frame(index=index, frame_id=scan.stem, points=local.astype(np.float32),
                     intensity=intensity, labels=labels, instances=instances,
                     dynamic=dynamic, moving=moving, pose=pose, source=scan,
                     dropped_points=int((~kept).sum()), kept_mask=None if kept.all() else kept)

    def gt_cloud(self) -> tuple[np.ndarray, np.ndarray]:
        """The benchmark's ground-truth map (:func:`read_gt_cloud`)."""
        return read_gt_cloud(self.root / "gt_cloud.pcd")


def read_gt_cloud(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A Dynamic Map Benchmark ``gt_cloud.pcd``: (M, 3) float64 world points [m] and (M,)
    uint8 labels (1 dynamic where ``intensity`` is non-zero, as the benchmark's
    ``cnt_staticAdynamic`` counts them; 0 static). Non-finite points are left out.

    Raises:
        DataError: the file is missing or unreadable.
    """
    fields, _ = read_pcd(path)
    xyz = np.stack([fields["x"], fields["y"], fields["z"]], 1).astype(np.float64)
    lab = (fields.get("intensity", np.zeros(len(xyz))) != 0).astype(np.uint8)
    ok = np.isfinite(xyz).all(1)
    return xyz[ok], lab[ok]


READERS: dict[str, type[DatasetReader]] = {
    cls.format: cls for cls in (KittiObjectReader, SemanticKittiReader, FolderReader, DmbReader,
                                RosbagReader, NuScenesReader)
}


def detect_format(path: str | Path) -> str:
    """Guess the layout of a dataset folder (see the module table).

    Raises:
        DataError: the path does not exist, or is a file that is no dataset (with a hint).
    """
    path = Path(path)
    if is_rosbag(path):
        return "rosbag"
    if path.is_file():
        raise DataError(path, "is a file, not a dataset folder: give the folder that holds "
                              "the scans (or a ROS .bag file)")
    if (path / "pcd").is_dir():
        return "dmb"
    if (path / "velodyne").is_dir():
        if (path / "label_2").is_dir() or (path / "calib").is_dir():
            return "kitti-object"
        if (path / "labels").is_dir() or (path / "calib.txt").exists():
            return "semantickitti"
        return "folder"
    if (path / "samples" / "LIDAR_TOP").is_dir() or \
            (path.is_dir() and any(path.glob(f"*{NUSCENES_SUFFIX}"))):
        return "nuscenes"
    if path.is_dir():
        return "folder"
    raise DataError(path, "dataset folder does not exist")


def open_dataset(path: str | Path, format: str = "auto", **options) -> DatasetReader:
    """Open a dataset folder with the reader registered for ``format`` (or detected)."""
    fmt = detect_format(path) if format == "auto" else format
    try:
        cls = READERS[fmt]
    except KeyError:
        raise ValueError(f"unknown dataset format {fmt!r}; known: {', '.join(READERS)}") from None
    if fmt != "rosbag" and Path(path).is_file():
        raise DataError(path, "is a file, not a dataset folder: give the folder that holds "
                              "the scans")
    return cls(path, **options)

