"""Writing scans and their poses as ROS 1 ``.bag`` files or ROS 2 bag folders (tests,
examples, converting dynmap data for ROS users)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dynmap.geometry import matrix_to_quat
from dynmap.io.frame import Frame
from dynmap.io.rosbag.messages import ODOMETRY, POINTCLOUD2, TFMESSAGE, default_typestore, header
from dynmap.io.rosbag.pointcloud2 import CloudLayout, encode_pointcloud2


def _as_scan(item: Any) -> dict[str, Any]:
    if isinstance(item, Frame):
        return {"points": item.points, "intensity": item.intensity, "ring": item.ring,
                "pose": item.pose, "timestamp": item.timestamp}
    if isinstance(item, Mapping):
        if "points" not in item:
            raise ValueError("a scan mapping needs 'points'")
        return dict(item)
    arr = np.asarray(item)
    if arr.ndim == 2 and arr.shape[1] in (3, 4):
        return {"points": arr[:, :3], "intensity": arr[:, 3] if arr.shape[1] == 4 else None}
    raise ValueError(f"cannot write {type(item).__name__} as a scan: give a Frame, a mapping "
                     "with 'points' (and optional intensity, ring, pose, timestamp) or an "
                     "(N, 3) / (N, 4) array")


def _tf_typestore(typestore: Any) -> Any:
    if TFMESSAGE not in typestore.types:  # rosbags' ROS 1 store lacks tf2_msgs
        from rosbags.typesys import get_types_from_msg

        typestore.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                              TFMESSAGE))
    return typestore


def _transform_stamped(typestore: Any, T: np.ndarray, stamp_ns: int, parent: str,
                       child: str) -> Any:
    types = typestore.types
    q = matrix_to_quat(T[:3, :3])
    return types["geometry_msgs/msg/TransformStamped"](
        header=header(typestore, stamp_ns, parent), child_frame_id=child,
        transform=types["geometry_msgs/msg/Transform"](
            translation=types["geometry_msgs/msg/Vector3"](*map(float, T[:3, 3])),
            rotation=types["geometry_msgs/msg/Quaternion"](*map(float, q))))


def _odometry(typestore: Any, T: np.ndarray, stamp_ns: int, parent: str, child: str,
              seq: int) -> Any:
    types = typestore.types
    q = matrix_to_quat(T[:3, :3])
    pose = types["geometry_msgs/msg/PoseWithCovariance"](
        pose=types["geometry_msgs/msg/Pose"](
            position=types["geometry_msgs/msg/Point"](*map(float, T[:3, 3])),
            orientation=types["geometry_msgs/msg/Quaternion"](*map(float, q))),
        covariance=np.zeros(36))
    twist = types["geometry_msgs/msg/TwistWithCovariance"](
        twist=types["geometry_msgs/msg/Twist"](
            linear=types["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.0),
            angular=types["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.0)),
        covariance=np.zeros(36))
    return types[ODOMETRY](header=header(typestore, stamp_ns, parent, seq),
                           child_frame_id=child, pose=pose, twist=twist)


def write_rosbag(path: str | Path, scans: Iterable[Any], topic: str = "/points", *,
                 version: Literal[1, 2] = 1, frame_id: str = "velodyne",
                 odometry_topic: str | None = None, tf: bool = False,
                 world_frame: str = "odom", base_frame: str = "base_link",
                 mount: np.ndarray | None = None,
                 pose_samples: tuple[np.ndarray, np.ndarray] | None = None,
                 start_time: float = 1_700_000_000.0, period: float = 0.1,
                 layout: CloudLayout = CloudLayout(),
                 storage: Literal["sqlite3", "mcap"] = "sqlite3") -> Path:
    """Write scans (and their poses) as a ROS 1 ``.bag`` or a ROS 2 bag folder.

    Args:
        path: the ``.bag`` file (version 1) or bag folder (version 2); must not exist.
        scans: :class:`Frame` objects, mappings with ``points`` (N, 3) sensor frame [m] and
            optional ``intensity`` (N,) [0, 1], ``ring`` (N,) (0 = top beam), ``pose``
            (4, 4) sensor → world, ``timestamp`` [s since the first scan], or (N, 3) / (N, 4)
            arrays. Scans without a timestamp are ``period`` apart.
        topic: the PointCloud2 topic.
        frame_id: the clouds' frame.
        odometry_topic: also write ``nav_msgs/msg/Odometry`` there (``world_frame`` →
            ``base_frame`` if ``mount`` is given, else → ``frame_id``).
        tf: also write the same transforms on ``/tf``.
        mount: (4, 4) sensor pose in ``base_frame`` (base_link → velodyne), written on
            ``/tf_static`` (with odometry or TF); None: the odometry / TF child is the sensor
            frame itself.
        pose_samples: ``(times [s since the first scan] (K,), poses (K, 4, 4) sensor →
            world)`` written as the odometry / TF samples instead of the scans' own poses
            (to test interpolation).
        start_time: header stamp of the first scan [s since the epoch].
        layout: the PointCloud2 field layout.
        storage: ROS 2 storage plugin.

    Returns:
        The path written.
    """
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path}: exists already; rosbags writers never overwrite")
    if version not in (1, 2):
        raise ValueError(f"version must be 1 or 2, got {version!r}")
    typestore = _tf_typestore(default_typestore(version))
    base_ns = int(round(start_time * 1e9))
    mount_inv = None if mount is None else np.linalg.inv(np.asarray(mount, np.float64))
    child = frame_id if mount is None else base_frame

    if version == 1:
        from rosbags.rosbag1 import Writer as Writer1

        writer: Any = Writer1(path)
        serialize = typestore.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
        serialize = typestore.serialize_cdr

    messages: list[tuple[int, int, Any]] = []  # (stamp, order, (connection key, msg))
    pose_stream: list[tuple[int, np.ndarray]] = []
    for i, item in enumerate(scans):
        scan = _as_scan(item)
        ts = scan.get("timestamp")
        stamp = base_ns + int(round((i * period if ts is None else float(ts)) * 1e9))
        msg = encode_pointcloud2(typestore, scan["points"], scan.get("intensity"),
                                 scan.get("ring"), stamp, frame_id, layout, seq=i)
        messages.append((stamp, len(messages), ("cloud", msg)))
        if pose_samples is None and scan.get("pose") is not None:
            pose_stream.append((stamp, np.asarray(scan["pose"], np.float64)))
    if pose_samples is not None:
        times, poses = pose_samples
        pose_stream = [(base_ns + int(round(float(t) * 1e9)), np.asarray(P, np.float64))
                       for t, P in zip(times, poses, strict=True)]
    for k, (stamp, P) in enumerate(pose_stream):
        T = P if mount_inv is None else P @ mount_inv  # world ← base = world ← sensor ← base
        if odometry_topic:
            messages.append((stamp, len(messages),
                             ("odom", _odometry(typestore, T, stamp, world_frame, child, k))))
        if tf:
            tfmsg = typestore.types[TFMESSAGE](
                transforms=[_transform_stamped(typestore, T, stamp, world_frame, child)])
            messages.append((stamp, len(messages), ("tf", tfmsg)))
    if mount is not None and (tf or odometry_topic):  # the chain base → sensor
        static = typestore.types[TFMESSAGE](transforms=[_transform_stamped(
            typestore, np.asarray(mount, np.float64), base_ns, base_frame, frame_id)])
        messages.append((base_ns - 1, -1, ("tf_static", static)))
    messages.sort(key=lambda m: (m[0], m[1]))

    specs = {"cloud": (topic, POINTCLOUD2), "odom": (odometry_topic, ODOMETRY),
             "tf": ("/tf", TFMESSAGE), "tf_static": ("/tf_static", TFMESSAGE)}
    with writer:
        conns = {}
        for key in dict.fromkeys(m[2][0] for m in messages):
            name, msgtype = specs[key]
            conns[key] = writer.add_connection(name, msgtype, typestore=typestore)
        for stamp, _, (key, msg) in messages:
            writer.write(conns[key], max(stamp, 0), serialize(msg, specs[key][1]))
    return path
