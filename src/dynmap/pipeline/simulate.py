"""``dynmap simulate``: record a simulated drive in the real datasets' formats.

Output folder layout (every file is read by :mod:`dynmap.io.kitti`)::

    OUT/
      sequences/00/velodyne/NNNNNN.bin    KITTI scans (x y z reflectance, KITTI point order)
      sequences/00/labels/NNNNNN.label    SemanticKITTI labels (class | instance << 16)
      sequences/00/poses.txt              camera-0 poses (P = Tr L inv(Tr)), first = identity
      sequences/00/calib.txt              P0-P3, Tr (Velodyne -> rectified camera 0)
      sequences/00/times.txt              seconds
      sequences/00/rays/NNNNNN.npz        per beam: pixel_state (H, W) uint8 (0 return,
                                          1 no hit within max range, 2 dropout, 3 blocked by
                                          the car, 4 too close), column_azimuth (W,) [rad],
                                          elevations (H,) [rad]: the no-return beams' directions
      kitti_object/training/velodyne/     the same scans (hard links where possible)
      kitti_object/training/label_2/      KITTI boxes of the movable objects in image 2's view
      kitti_object/training/calib/        P0-P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo
      scene.json                          scene, sensor, objects (class, instance, role, size)
      scene.npz                           boxes (S, A, 8), moving (S, A), lidar_poses (S, 4, 4)
                                          exact, in the poses' world frame (LiDAR of scan 0)
      pictures/scene_top.png, pictures/range_image.png

With ``layout="dmb"`` the drive is written in the Dynamic Map Benchmark's layout instead of
``sequences/`` and ``kitti_object/`` (:func:`dynmap.io.export.write_dmb_sequence`)::

    OUT/
      pcd/NNNNNN.pcd          world frame, x y z intensity (intensity = 1 on moving points),
                              the scan pose in VIEWPOINT
      gt_cloud.pcd            every point of every scan, intensity 1 = dynamic (moving)
      labels/NNNNNN.label     SemanticKITTI classes of the PCD points (dynmap's addition: the
                              movable objective's ground truth)
      scene.json, scene.npz, pictures/   as above
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from dynmap.classes import SEMANTICKITTI_MOVING_OF
from dynmap.geometry import rotation_from_rotvec
from dynmap.io.atomic import atomic_save_npz, atomic_write_text
from dynmap.io.kitti import (
    lidar_to_camera_poses,
    write_bin,
    write_object_calib,
    write_object_labels,
    write_odometry_calib,
    write_poses,
    write_semantic_label,
    write_times,
)
from dynmap.pipeline.outdir import check_output_folder
from dynmap.pipeline.progress import progress_bar
from dynmap.sensors import SensorModel, get_sensor
from dynmap.sim.camera import boxes_to_sensor, kitti_like_calib, odometry_calib, scan_object_labels
from dynmap.sim.lidar import LidarConfig, SimScan, simulate_scan
from dynmap.sim.scenes import SCENES, build_scene
from dynmap.sim.trajectory import Stationary

log = logging.getLogger(__name__)

FORMAT = "dynmap-sim-1"


@dataclass(frozen=True)
class PoseNoise:
    """Errors added to the *written* poses (the scans themselves are exact), to test how the
    mapping copes with imperfect SLAM.

    Attributes:
        translation: std of an independent per-scan position error [m].
        rotation_deg: std of an independent per-scan rotation error about each axis [deg].
        drift_translation: std of a random-walk position increment per scan [m].
        drift_rotation_deg: std of a random-walk rotation increment per scan [deg].
    """

    translation: float = 0.0
    rotation_deg: float = 0.0
    drift_translation: float = 0.0
    drift_rotation_deg: float = 0.0

    def __post_init__(self) -> None:
        if min(asdict(self).values()) < 0:
            raise ValueError(f"pose noise must be >= 0, got {self}")

    @property
    def is_zero(self) -> bool:
        return not any(asdict(self).values())

    @staticmethod
    def parse(value: PoseNoise | tuple | list | str | float | None) -> PoseNoise:
        """From a PoseNoise, None, a number (translation), ``(translation, rotation_deg[,
        drift_translation, drift_rotation_deg])`` or the same as a comma-separated string."""
        if value is None:
            return PoseNoise()
        if isinstance(value, PoseNoise):
            return value
        if isinstance(value, str):
            try:
                value = [float(v) for v in value.split(",") if v.strip()]
            except ValueError:
                raise ValueError(f"pose noise {value!r}: expected numbers separated by commas"
                                 ) from None
        if isinstance(value, int | float):
            value = [float(value)]
        vals = list(value)
        if not 1 <= len(vals) <= 4:
            raise ValueError(f"pose noise needs 1 to 4 values, got {len(vals)}")
        return PoseNoise(*[float(v) for v in vals])


def _small_rotation(rng: np.random.Generator, sigma_rad: float) -> np.ndarray:
    """Rotation matrix of a random rotation vector with per-axis std ``sigma_rad``."""
    return rotation_from_rotvec(rng.normal(0.0, sigma_rad, 3))


def noisy_poses(poses: np.ndarray, noise: PoseNoise, seed: int) -> np.ndarray:
    """(S, 4, 4) poses with ``noise`` applied (scan 0 stays exact, it defines the world)."""
    if noise.is_zero:
        return poses.copy()
    rng = np.random.default_rng([int(seed), 4242])
    out = poses.copy()
    drift = np.eye(4)
    for i in range(1, len(poses)):
        step = np.eye(4)
        step[:3, :3] = _small_rotation(rng, math.radians(noise.drift_rotation_deg))
        step[:3, 3] = rng.normal(0.0, noise.drift_translation, 3)
        drift = drift @ step
        jit = np.eye(4)
        jit[:3, :3] = _small_rotation(rng, math.radians(noise.rotation_deg))
        jit[:3, 3] = rng.normal(0.0, noise.translation, 3)
        out[i] = drift @ poses[i] @ jit
    return out


@dataclass(frozen=True)
class SimulationSummary:
    """What :func:`simulate` wrote."""

    scene: str
    scans: int
    seed: int
    sensor: str
    out: str
    seconds: float
    seconds_per_scan: float
    points_per_scan: float
    objects: int
    moving_objects: int
    object_labels: int
    pose_noise: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


_OWNED_DIRS = ("sequences/00/velodyne", "sequences/00/labels", "sequences/00/rays",
               "kitti_object/training/velodyne", "kitti_object/training/label_2",
               "kitti_object/training/calib", "pictures")
_OWNED_FILES = ("sequences/00/poses.txt", "sequences/00/calib.txt", "sequences/00/times.txt",
                "scene.json", "scene.npz", "gt_cloud.pcd")
#: what the Dynamic Map Benchmark layout adds (replaced with overwrite=True)
_DMB_DIRS = ("pcd", "labels")
#: the layouts :func:`simulate` writes
LAYOUTS = ("semantickitti", "dmb")


#: share of a scan's range-image pixels with a return (the simulated parking lot: 0.89)
_FILL = 0.9
#: bytes per point on disk: the .bin scan (4 float32) and the .label file (one uint32)
_BYTES_PER_POINT = 16 + 4
#: a reserve kept free beside the estimate [bytes]
_DISK_RESERVE = 1 << 30


def estimated_bytes(scans: int, sensor: SensorModel, save_rays: bool = True) -> int:
    """About how many bytes :func:`simulate` writes for ``scans`` scans of ``sensor``: every
    point's scan and label records, each scan's compressed beam states, and the per-scan
    ground truth (KITTI object frames are hard links where the file system allows)."""
    pixels = sensor.rows * sensor.cols
    per_scan = _FILL * pixels * _BYTES_PER_POINT + (0.2 * pixels if save_rays else 0) + 2000
    return int(scans * per_scan)


def check_disk_space(out: Path, need: int) -> None:
    """Refuse to start when the file system of ``out`` has less than ``need`` bytes (plus a
    reserve) free.

    Raises:
        ValueError: naming the estimate and the free space.
    """
    probe = out
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if need + _DISK_RESERVE > free:
        raise ValueError(f"{out}: the simulation needs about {need / 1e9:.1f} GB but only "
                         f"{free / 1e9:.1f} GB are free there; simulate fewer --scans or "
                         "write elsewhere")


def _prepare_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: output path exists and is not a folder")
    check_output_folder(out, ())  # can be created and written
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise ValueError(f"{out}: output folder is not empty (pass overwrite=True to "
                             "replace a previous simulation there)")
        for d in _OWNED_DIRS + _DMB_DIRS:
            if (out / d).is_dir():
                shutil.rmtree(out / d)
        for f in _OWNED_FILES:
            (out / f).unlink(missing_ok=True)
    for d in _OWNED_DIRS:
        (out / d).mkdir(parents=True, exist_ok=True)


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.unlink(missing_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def simulate(scene: str, scans: int, seed: int, out: str | Path, *, kitti_object: bool = True,
             pose_noise: PoseNoise | tuple | str | float | None = None,
             sensor: SensorModel | str = "hdl64e", lidar: LidarConfig | None = None,
             save_rays: bool = True, pictures: bool = True, progress: bool = True,
             overwrite: bool = False, object_every: int = 1,
             layout: str = "semantickitti") -> SimulationSummary:
    """Simulate ``scans`` scans of ``scene`` with ``seed`` and write them under ``out``.

    Args:
        scene: ``parking-lot``, ``street`` or ``demo``.
        scans: number of scans (10 Hz, or the sensor's rate).
        seed: the same seed gives the same bytes.
        out: output folder (created; must be empty unless ``overwrite``).
        kitti_object: also write the KITTI object layout (velodyne/, label_2/, calib/).
        pose_noise: errors for the written poses (see :class:`PoseNoise`); None = exact.
        sensor: a :class:`~dynmap.sensors.SensorModel` or its name (hdl64e, hdl32e, vlp16,
            os1-128).
        lidar: sensor imperfections (:class:`~dynmap.sim.lidar.LidarConfig`).
        save_rays: write ``rays/NNNNNN.npz`` (beam states and directions).
        pictures: write ``pictures/scene_top.png`` and ``pictures/range_image.png``.
        progress: show a progress bar.
        overwrite: replace the files of an earlier simulation in ``out``.
        object_every: write a KITTI object frame for every n-th scan.
        layout: ``semantickitti`` (the sequence and KITTI object frames) or ``dmb`` (the
            Dynamic Map Benchmark's layout, module docstring; no KITTI object frames and no
            ``rays/``).

    Returns:
        a :class:`SimulationSummary`.
    """
    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}; known: {', '.join(SCENES)}")
    if scans < 1:
        raise ValueError(f"scans must be >= 1, got {scans}")
    if object_every < 1:
        raise ValueError(f"object_every must be >= 1, got {object_every}")
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; known: {', '.join(LAYOUTS)}")
    if layout == "dmb":
        kitti_object = save_rays = False
    sensor = get_sensor(sensor) if isinstance(sensor, str) else sensor
    noise = PoseNoise.parse(pose_noise)
    out = Path(out)
    t_start = time.perf_counter()
    need = estimated_bytes(scans, sensor, save_rays)
    check_disk_space(out, need)
    if need > 1e9:
        log.info("simulating %d scans: about %.1f GB in %s", scans, need / 1e9, out)
    _prepare_out(out, overwrite)
    seq = out / "sequences" / "00"
    obj = out / "kitti_object" / "training"

    rate = sensor.rate_hz
    world = build_scene(scene, seed, duration=scans / rate, rate_hz=rate)
    calib = kitti_like_calib()
    P, Tr = odometry_calib(calib)
    times = np.arange(scans) / rate

    scene_poses = np.zeros((scans, 4, 4))
    n_actors = len(world.actors)
    boxes = np.zeros((scans, n_actors, 8))
    moving = np.zeros((scans, n_actors), dtype=bool)
    total_points = 0
    n_labels = 0
    first_scan: SimScan | None = None
    with progress_bar(progress, "[bold]simulate[/] {task.description}") as bar:
        task = bar.add_task(f"{scene} ({sensor.name}, seed {seed})", total=scans)
        for i, t in enumerate(times):
            scan = simulate_scan(world, float(t), index=i, seed=seed, sensor=sensor,
                                 config=lidar)
            if first_scan is None:
                first_scan = scan
            name = f"{i:06d}"
            write_bin(seq / "velodyne" / f"{name}.bin", scan.points, scan.intensity)
            write_semantic_label(seq / "labels" / f"{name}.label", scan.labels, scan.instances)
            if save_rays:
                atomic_save_npz(seq / "rays" / f"{name}.npz", pixel_state=scan.pixel_state,
                                column_azimuth=scan.column_azimuth,
                                elevations=scan.elevations)
            if kitti_object and i % object_every == 0:
                _link_or_copy(seq / "velodyne" / f"{name}.bin", obj / "velodyne" / f"{name}.bin")
                labels = scan_object_labels(scan, world, calib)
                write_object_labels(obj / "label_2" / f"{name}.txt", labels)
                write_object_calib(obj / "calib" / f"{name}.txt", calib)
                n_labels += len(labels)
            scene_poses[i] = scan.pose
            boxes[i] = world.boxes_at(float(t))
            moving[i] = world.moving_at(float(t))
            total_points += scan.num_points
            bar.advance(task)

    # poses: LiDAR of scan 0 is the world; camera-0 convention in the file
    world_from_scene = np.linalg.inv(scene_poses[0])
    lidar_poses = world_from_scene[None] @ scene_poses
    written = noisy_poses(lidar_poses, noise, seed)
    write_poses(seq / "poses.txt", lidar_to_camera_poses(written, Tr))
    write_odometry_calib(seq / "calib.txt", P, Tr)
    write_times(seq / "times.txt", times)
    boxes_world = np.stack([boxes_to_sensor(b, scene_poses[0]) for b in boxes]) \
        if n_actors else boxes
    _write_scene(out, world, scene, seed, sensor, rate, scene_poses[0], noise, lidar_poses,
                 boxes_world, moving)
    if pictures and first_scan is not None:
        from dynmap.viz.scene import plot_range_image, plot_scene_top_view

        plot_scene_top_view(world, scene_poses, times, out / "pictures" / "scene_top.png")
        plot_range_image(first_scan, out / "pictures" / "range_image.png")
    if layout == "dmb":
        _to_dmb_layout(out)
    seconds = time.perf_counter() - t_start
    return SimulationSummary(
        scene=scene, scans=scans, seed=seed, sensor=sensor.name, out=str(out),
        seconds=round(seconds, 3), seconds_per_scan=round(seconds / scans, 4),
        points_per_scan=round(total_points / scans, 1), objects=n_actors,
        moving_objects=int(moving.any(axis=0).sum()), object_labels=n_labels,
        pose_noise=asdict(noise))


def _write_scene(out: Path, world, scene: str, seed: int, sensor: SensorModel, rate: float,
                 scene_from_world: np.ndarray, noise: PoseNoise, lidar_poses: np.ndarray,
                 boxes_world: np.ndarray, moving: np.ndarray) -> None:
    objects = []
    for k, a in enumerate(world.actors):
        m = a.model
        objects.append({
            "instance": a.instance, "name": a.name, "role": a.role, "category": m.category,
            "kitti_type": m.kitti_type, "semantic_class": m.sem,
            "moving_class": SEMANTICKITTI_MOVING_OF.get(m.sem, m.sem),
            "size_lwh": [round(v, 4) for v in m.size], "static_pose": isinstance(
                a.motion, Stationary), "moves_in_recording": bool(moving[:, k].any()),
            "index": k})
    meta = {
        "format": FORMAT, "scene": scene, "seed": seed, "scans": int(len(lidar_poses)),
        "rate_hz": rate, "sensor": sensor.name, "sensor_rows": sensor.rows,
        "sensor_cols": sensor.cols, "mount_height": sensor.mount_height,
        "max_range": sensor.max_range,
        "world_frame": "LiDAR frame of scan 0 (poses.txt converted with inv(Tr) P Tr)",
        "scene_from_world": np.round(scene_from_world, 12).tolist(),
        "pose_noise": asdict(noise),
        "box_format": "cx cy cz l/2 w/2 h/2 cos(yaw) sin(yaw), world frame [m]",
        "moving_speed_threshold_mps": 0.1,
        "objects": objects,
    }
    atomic_write_text(out / "scene.json", json.dumps(meta, indent=1) + "\n")
    atomic_save_npz(out / "scene.npz", boxes=boxes_world, moving=moving,
                    lidar_poses=lidar_poses,
                    instance=np.array([a.instance for a in world.actors], dtype=np.uint16))


def _to_dmb_layout(out: Path) -> None:
    """Rewrite the simulated sequence in ``out`` as the Dynamic Map Benchmark's layout and
    remove the sequence and the (empty) KITTI object folders."""
    from dynmap.io.export import write_dmb_sequence
    from dynmap.io.readers import SemanticKittiReader

    write_dmb_sequence(out, SemanticKittiReader(out / "sequences" / "00"))
    shutil.rmtree(out / "sequences")
    shutil.rmtree(out / "kitti_object", ignore_errors=True)
