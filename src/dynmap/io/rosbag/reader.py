"""The ROS bag reader (see :mod:`dynmap.io.rosbag` for what it reads and how)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dynmap.errors import DataError
from dynmap.io.dataset import DatasetReader
from dynmap.io.frame import Frame
from dynmap.io.rosbag.messages import (
    ODOMETRY,
    POINTCLOUD2,
    TFMESSAGE,
    default_typestore,
    stamp_ns,
)
from dynmap.io.rosbag.pointcloud2 import DecodedCloud, decode_pointcloud2
from dynmap.io.rosbag.tf import TransformBuffer
from dynmap.sensors import HDL64E, SENSORS, SensorModel, sensor_for_beams

#: Scans probed at open time for the ring count, ring order and intensity scale.
_PROBE_SCANS = 5


def _bag_paths(root: Path) -> tuple[Path, int]:
    """The path rosbags opens and the ROS version (1 or 2)."""
    if root.is_file() and root.suffix == ".bag":
        return root, 1
    if root.is_file() and root.suffix in (".db3", ".mcap"):
        if (root.parent / "metadata.yaml").exists():
            return root.parent, 2
        raise DataError(root, "a ROS 2 storage file needs its bag folder with metadata.yaml "
                              "beside it")
    if root.is_dir():
        if (root / "metadata.yaml").exists():
            return root, 2
        bags = sorted(root.glob("*.bag"))
        if len(bags) == 1:
            return bags[0], 1
        raise DataError(root, "not a ROS bag: expected a .bag file or a ROS 2 bag folder with "
                              "metadata.yaml" + (f" (folder holds {len(bags)} .bag files; "
                                                 "name one)" if bags else ""))
    raise DataError(root, "bag does not exist")


def is_rosbag(path: str | Path) -> bool:
    """True for a ``.bag`` file or a folder with ``metadata.yaml`` (for format detection)."""
    path = Path(path)
    return (path.is_file() and path.suffix == ".bag") or (path / "metadata.yaml").exists()


@dataclass(frozen=True)
class _ScanIndex:
    bag_time: int  # [ns] the bag's receive time, the key for seeking
    occurrence: int  # among cloud messages with the same bag time
    stamp_ns: int
    frame_id: str


class RosbagReader(DatasetReader):
    """PointCloud2 scans from a ROS 1 ``.bag`` or a ROS 2 bag folder (see the module doc).

    Args:
        root: the ``.bag`` file or ROS 2 bag folder.
        sensor: sensor model; None picks it from the ring field (HDL-64E without one).
        topic: PointCloud2 topic; None takes the only one (error listing them otherwise).
        poses: ``auto`` (``odometry_topic`` if given, else ``/tf`` if present, else the only
            Odometry topic, else none), ``tf``, ``odometry`` or ``none``.
        odometry_topic: ``nav_msgs/msg/Odometry`` topic (implies ``poses="odometry"``).
        world_frame: frame the poses are expressed in; None: the odometry's
            ``header.frame_id``, or the root of the TF tree above the cloud's frame.
        pose_tolerance: largest time [s] from a scan's stamp to the pose sample used.
        pose_interpolation: ``linear`` (translation lerp, rotation slerp) or ``nearest``.
        ring_order: ``auto`` (from the elevations), ``top-first`` or ``bottom-first``.
        intensity_scale: multiply intensities by this; None decides from the first scan.
        drop_origin: drop points at exactly (0, 0, 0).

    Attributes (besides :class:`DatasetReader`'s): ``topic``, ``version`` (1 or 2),
    ``topics`` (name → message type), ``stamps_ns`` (M,) int64 header stamps,
    ``poses`` (M, 4, 4) (identity where ``pose_valid`` is False) or None, ``pose_valid``
    (M,) bool, ``pose_source`` (``tf``,
    ``odometry`` or ``none``), ``pose_note`` (why there are no poses, or None),
    ``sensor_source`` (``given``, ``ring`` or ``default``), ``ring_order``,
    ``intensity_scale``, ``world_frame``.
    """

    format = "rosbag"

    def __init__(self, root: str | Path, sensor: SensorModel | None = None, *,
                 topic: str | None = None,
                 poses: Literal["auto", "tf", "odometry", "none"] = "auto",
                 odometry_topic: str | None = None, world_frame: str | None = None,
                 pose_tolerance: float = 0.1,
                 pose_interpolation: Literal["linear", "nearest"] = "linear",
                 ring_order: Literal["auto", "top-first", "bottom-first"] = "auto",
                 intensity_scale: float | None = None, drop_origin: bool = True) -> None:
        super().__init__(root, sensor if sensor is not None else HDL64E)
        if poses not in ("auto", "tf", "odometry", "none"):
            raise ValueError(f"poses must be auto, tf, odometry or none, got {poses!r}")
        if ring_order not in ("auto", "top-first", "bottom-first"):
            raise ValueError(f"ring_order must be auto, top-first or bottom-first, "
                             f"got {ring_order!r}")
        if not pose_tolerance >= 0:
            raise ValueError(f"pose_tolerance must be >= 0 seconds, got {pose_tolerance}")
        if pose_interpolation not in ("linear", "nearest"):
            raise ValueError(f"pose_interpolation must be linear or nearest, "
                             f"got {pose_interpolation!r}")
        requested_poses, odometry_topic_arg = poses, odometry_topic
        self._path, self.version = _bag_paths(self.root)
        self.drop_origin = drop_origin
        self._reader: Any = None
        reader = self._open()
        self.topics = {name: info.msgtype for name, info in reader.topics.items()}
        self.topic = self._pick_topic(topic)
        self._cloud_conns = [c for c in reader.connections if c.topic == self.topic]

        if odometry_topic is not None and poses == "auto":
            poses = "odometry"
        if poses == "auto":
            odo = [t for t, m in self.topics.items() if m == ODOMETRY]
            if any(m == TFMESSAGE and not t.endswith("tf_static") for t, m in self.topics.items()):
                poses = "tf"
            elif len(odo) == 1:
                poses, odometry_topic = "odometry", odo[0]
            else:
                poses = "none"
        if poses == "odometry":
            if odometry_topic is None:
                odo = [t for t, m in self.topics.items() if m == ODOMETRY]
                if len(odo) != 1:
                    raise DataError(self.root, "poses='odometry' needs odometry_topic= (Odometry "
                                               f"topics: {', '.join(odo) or 'none'})")
                odometry_topic = odo[0]
            if self.topics.get(odometry_topic) != ODOMETRY:
                raise DataError(self.root, f"topic {odometry_topic!r} is not a {ODOMETRY} topic "
                                           f"({self._topic_list()})")
        self.pose_source = poses
        self.odometry_topic = odometry_topic
        self._pose_explicit = (requested_poses != "auto" or odometry_topic_arg is not None
                               or world_frame is not None)

        self._odometry_world: str | None = None  # the odometry's header frame, once read
        index, probes, tfbuf, odo_frames = self._index(reader, poses, odometry_topic)
        if not index:
            raise DataError(self.root, f"topic {self.topic!r} has no messages")
        self._index_entries = index
        self.stamps_ns = np.array([e.stamp_ns for e in index], dtype=np.int64)
        self.frame_ids = [f"{i:06d}" for i in range(len(index))]
        self._setup_rings_and_sensor(probes, sensor, ring_order)
        self.intensity_scale = intensity_scale if intensity_scale is not None else \
            _intensity_scale(probes)
        self._setup_poses(tfbuf, odo_frames, world_frame, pose_tolerance, pose_interpolation)

    # -- opening and indexing

    def _open(self) -> Any:
        if self._reader is None:
            from rosbags.highlevel import AnyReader

            try:
                reader = AnyReader([self._path],
                                   default_typestore=default_typestore(self.version))
                reader.open()
            except Exception as exc:  # rosbags raises several error types for bad bags
                raise DataError(self.root, f"cannot open bag: {exc}") from None
            self._reader = reader
        return self._reader

    def close(self) -> None:
        """Release the bag's files (a later read reopens it)."""
        if self._reader is not None:
            self._reader.close()
            self._reader = None
            self._cloud_conns = None  # connections belong to the closed reader

    def __enter__(self) -> RosbagReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: nothing left to release
            pass

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_reader"] = None
        state["_cloud_conns"] = None  # connections belong to the open reader
        return state

    def _connections(self) -> list:
        reader = self._open()
        if not self._cloud_conns:
            self._cloud_conns = [c for c in reader.connections if c.topic == self.topic]
        return self._cloud_conns

    def _topic_list(self) -> str:
        return ", ".join(f"{t} ({m})" for t, m in sorted(self.topics.items())) or "none"

    def _pick_topic(self, topic: str | None) -> str:
        clouds = sorted(t for t, m in self.topics.items() if m == POINTCLOUD2)
        if topic is None:
            if len(clouds) == 1:
                return clouds[0]
            if not clouds:
                raise DataError(self.root, f"bag has no {POINTCLOUD2} topic; topics: "
                                           f"{self._topic_list()}")
            raise DataError(self.root, f"bag has {len(clouds)} PointCloud2 topics "
                                       f"({', '.join(clouds)}); choose one with topic=")
        if topic not in self.topics:
            raise DataError(self.root, f"bag has no topic {topic!r}; topics: {self._topic_list()}")
        if self.topics[topic] != POINTCLOUD2:
            raise DataError(self.root, f"topic {topic!r} is {self.topics[topic]}, not "
                                       f"{POINTCLOUD2}; PointCloud2 topics: "
                                       f"{', '.join(clouds) or 'none'}")
        return topic

    def _index(self, reader: Any, poses: str, odometry_topic: str | None
               ) -> tuple[list[_ScanIndex], list[DecodedCloud], TransformBuffer, set[str]]:
        """One pass over the bag: cloud index, the first clouds decoded, TF / odometry."""
        tf_conns = [c for c in reader.connections if c.msgtype == TFMESSAGE] \
            if poses in ("tf", "odometry") else []
        odo_conns = [c for c in reader.connections if c.topic == odometry_topic] \
            if poses == "odometry" else []
        cloud_ids = {id(c) for c in self._cloud_conns}
        tfbuf = TransformBuffer()
        odo_frames: set[str] = set()
        odo_samples = []
        index: list[_ScanIndex] = []
        probes: list[DecodedCloud] = []
        last_time, occurrence = None, 0
        for conn, bag_time, raw in reader.messages(
                connections=self._cloud_conns + tf_conns + odo_conns):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as exc:
                raise DataError(self.root, f"topic {conn.topic}: cannot deserialise a message "
                                           f"at bag time {bag_time} ns: {exc}") from None
            if id(conn) in cloud_ids:
                occurrence = occurrence + 1 if bag_time == last_time else 0
                last_time = bag_time
                stamp = stamp_ns(msg.header.stamp) or int(bag_time)  # unset stamp: bag time
                index.append(_ScanIndex(int(bag_time), occurrence, stamp,
                                        str(msg.header.frame_id).lstrip("/")))
                if len(probes) < _PROBE_SCANS:
                    probes.append(decode_pointcloud2(msg, self.root,
                                                     drop_origin=self.drop_origin))
            elif conn.msgtype == TFMESSAGE:
                static = conn.topic.endswith("tf_static")
                for tr in msg.transforms:
                    t, r = tr.transform.translation, tr.transform.rotation
                    try:
                        tfbuf.add(tr.header.frame_id, tr.child_frame_id,
                                  stamp_ns(tr.header.stamp), np.array([t.x, t.y, t.z]),
                                  np.array([r.x, r.y, r.z, r.w]), static=static)
                    except ValueError as exc:
                        raise DataError(self.root, f"topic {conn.topic}: {exc}") from None
            else:
                p, o = msg.pose.pose.position, msg.pose.pose.orientation
                odo_samples.append((str(msg.header.frame_id) or "odom",
                                    str(msg.child_frame_id), stamp_ns(msg.header.stamp),
                                    np.array([p.x, p.y, p.z]), np.array([o.x, o.y, o.z, o.w])))
        cloud_frames = {e.frame_id for e in index}
        for parent, child, stamp, t, q in odo_samples:
            # An empty child frame: the odometry is the cloud's own pose (LiDAR odometry).
            child = child.lstrip("/") or (next(iter(cloud_frames)) if len(cloud_frames) == 1
                                          else "")
            if not child:
                raise DataError(self.root, f"topic {odometry_topic}: Odometry has no "
                                           "child_frame_id and the clouds use several frames")
            if child not in odo_frames:
                tfbuf.drop_dynamic(child)  # odometry replaces /tf for this edge
                odo_frames.add(child)
            try:
                tfbuf.add(parent, child, stamp, t, q)
            except ValueError as exc:
                raise DataError(self.root, f"topic {odometry_topic}: {exc}") from None
        if odo_samples:
            self._odometry_world = odo_samples[0][0].lstrip("/")
        return index, probes, tfbuf, odo_frames

    def _setup_rings_and_sensor(self, probes: list[DecodedCloud], sensor: SensorModel | None,
                                ring_order: str) -> None:
        rings = [p.ring for p in probes if p.ring is not None and p.ring.size]
        self.has_ring = any(p.ring is not None for p in probes)
        if sensor is not None:
            self.sensor, self.sensor_source = sensor, "given"
        elif rings:
            self.sensor, self.sensor_source = sensor_for_ring_count(
                int(max(r.max() for r in rings)) + 1, source=self.root), "ring"
        else:
            self.sensor, self.sensor_source = HDL64E, "default"
        if rings and int(min(r.min() for r in rings)) < 0:
            raise DataError(self.root, "ring field holds negative beam indices")
        if rings and int(max(r.max() for r in rings)) >= self.sensor.rows:
            raise DataError(self.root, f"ring field goes up to {max(r.max() for r in rings)} but "
                                       f"sensor {self.sensor.name} has {self.sensor.rows} beams")
        if ring_order == "auto":
            ring_order = "top-first"
            if rings:
                pts = np.concatenate([p.points for p in probes if p.ring is not None])
                ring_order = detect_ring_order(pts, np.concatenate(rings))
        self.ring_order = ring_order

    def _setup_poses(self, tfbuf: TransformBuffer, odo_frames: set[str],
                     world_frame: str | None, tolerance: float, interpolation: str) -> None:
        m = len(self._index_entries)
        self.poses: np.ndarray | None = None
        self.pose_valid = np.zeros(m, bool)
        self.pose_note: str | None = None
        self.world_frame = world_frame
        if self.pose_source == "none":
            self.pose_note = ("poses='none' was asked for" if self._pose_explicit else
                              "no pose source (no /tf and no single Odometry topic in the bag)")
            return
        if world_frame is None and self.pose_source == "odometry":
            world_frame = self._odometry_world
        poses = np.broadcast_to(np.eye(4), (m, 4, 4)).copy()
        frames = [e.frame_id for e in self._index_entries]
        for frame in sorted(set(frames)):
            sel = np.flatnonzero([f == frame for f in frames])
            try:
                chain = tfbuf.chain(frame, world_frame)
                if len(chain) < 2:
                    raise LookupError(f"cloud frame {frame!r} is not in the TF tree (known "
                                      f"frames: {', '.join(sorted(tfbuf.frames)) or 'none'})")
                T, ok = tfbuf.lookup(frame, chain[-1], self.stamps_ns[sel], tolerance,
                                     interpolation)
                world_frame = chain[-1]
            except LookupError as exc:
                if self._pose_explicit:
                    raise DataError(self.root, f"poses from {self.pose_source}: {exc}") from None
                self.pose_note = f"no poses from {self.pose_source}: {exc}"
                return
            poses[sel] = T
            self.pose_valid[sel] = ok
        self.world_frame = world_frame
        self.poses = poses
        self.has_poses = bool(self.pose_valid.all())
        if not self.has_poses:
            self.pose_note = (f"{int((~self.pose_valid).sum())} of {m} scans have no "
                              f"{self.pose_source} pose within {tolerance} s")

    # -- reading

    def _frame(self, index: int, msg: Any) -> Frame:
        cloud = decode_pointcloud2(msg, self.root, drop_origin=self.drop_origin)
        ring = None
        if cloud.ring is not None:
            if cloud.ring.size and (cloud.ring.min() < 0 or cloud.ring.max() >= self.sensor.rows):
                raise DataError(self.root, f"scan {index}: ring values outside 0.."
                                           f"{self.sensor.rows - 1} ({self.sensor.name})")
            r = cloud.ring if self.ring_order == "top-first" else self.sensor.rows - 1 - cloud.ring
            ring = r.astype(np.int16)
        intensity = None
        if cloud.intensity is not None:
            intensity = np.clip(cloud.intensity * np.float32(self.intensity_scale), 0, 1)
            intensity = intensity.astype(np.float32)
        pose = None
        if self.poses is not None and self.pose_valid[index]:
            pose = self.poses[index].copy()
        return Frame(index=index, frame_id=self.frame_ids[index], points=cloud.points,
                     intensity=intensity, ring=ring, pose=pose,
                     timestamp=float(self.stamps_ns[index] - self.stamps_ns[0]) * 1e-9,
                     source=self.root, dropped_points=cloud.dropped,
                     kept_mask=None if cloud.kept.all() else cloud.kept)

    def read(self, index: int) -> Frame:
        entry = self._index_entries[index]
        reader = self._open()
        seen = 0
        for conn, _, raw in reader.messages(connections=self._connections(),
                                            start=entry.bag_time, stop=entry.bag_time + 1):
            if seen == entry.occurrence:
                return self._frame(index, reader.deserialize(raw, conn.msgtype))
            seen += 1
        raise DataError(self.root, f"scan {index} (bag time {entry.bag_time} ns) vanished from "
                                   "the bag since it was indexed")

    def __iter__(self) -> Iterator[Frame]:
        """Stream the scans in order, reading the bag once."""
        reader = self._open()
        for i, (conn, _, raw) in enumerate(reader.messages(connections=self._connections())):
            if i >= len(self):
                break
            yield self._frame(i, reader.deserialize(raw, conn.msgtype))


def sensor_for_ring_count(n_rings: int, source: str | Path | None = None) -> SensorModel:
    """The registered sensor with ``n_rings`` beams, else the smallest with more (the top or
    bottom beams may have returned nothing in the scans looked at).

    Raises:
        DataError: more rings than any registered sensor has beams.
    """
    try:
        return sensor_for_beams(n_rings)
    except ValueError:
        bigger = sorted((s for s in SENSORS.values() if s.rows >= n_rings), key=lambda s: s.rows)
        if not bigger:
            raise DataError(source, f"ring field has {n_rings} beams, more than any registered "
                                    "sensor (" + ", ".join(f"{s.name} {s.rows}" for s in
                                                            SENSORS.values())
                                    + "); pass sensor=") from None
        return bigger[0]


def detect_ring_order(points: np.ndarray, ring: np.ndarray, min_points: int = 10) -> str:
    """``top-first`` if the beams' median elevation falls as the ring index grows (Ouster,
    dynmap), ``bottom-first`` if it rises (Velodyne driver). Rings with fewer than
    ``min_points`` points are left out; with fewer than two rings, ``top-first``."""
    pts = np.asarray(points, dtype=np.float64)
    elev = np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1]))
    ids, counts = np.unique(ring, return_counts=True)
    ids = ids[counts >= min_points]
    if len(ids) < 2:
        return "top-first"
    med = np.array([np.median(elev[ring == r]) for r in ids])
    slope = np.polyfit(ids.astype(np.float64), med, 1)[0]
    return "bottom-first" if slope > 0 else "top-first"


def _intensity_scale(probes: list[DecodedCloud]) -> float:
    vals = [p.intensity for p in probes if p.intensity is not None and p.intensity.size]
    if not vals:
        return 1.0
    top = float(max(v.max() for v in vals))
    if top <= 1.0:
        return 1.0
    return 1.0 / 255.0 if top <= 255.0 else 1.0 / 65535.0
