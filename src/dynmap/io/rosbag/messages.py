"""ROS message types and header helpers shared by the bag reader and writer."""

from __future__ import annotations

from typing import Any

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
TFMESSAGE = "tf2_msgs/msg/TFMessage"


def stamp_ns(stamp: Any) -> int:
    """A ``builtin_interfaces/msg/Time`` as integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def to_stamp(typestore: Any, stamp_ns: int) -> Any:
    """Integer nanoseconds as a ``builtin_interfaces/msg/Time`` of ``typestore``."""
    Time = typestore.types["builtin_interfaces/msg/Time"]
    return Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))


def header(typestore: Any, stamp_ns: int, frame_id: str, seq: int = 0) -> Any:
    """A ``std_msgs/msg/Header`` (with ``seq`` where the store is ROS 1's)."""
    Header = typestore.types["std_msgs/msg/Header"]
    stamp = to_stamp(typestore, stamp_ns)
    if "seq" in Header.__dataclass_fields__:  # ROS 1 headers carry a sequence number
        return Header(seq=seq, stamp=stamp, frame_id=frame_id)
    return Header(stamp=stamp, frame_id=frame_id)


def default_typestore(version: int) -> Any:
    """rosbags' message types of ROS 1 Noetic (``version`` 1) or ROS 2 Humble (2)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if version == 1 else Stores.ROS2_HUMBLE)
