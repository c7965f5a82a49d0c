"""ROS 1 and ROS 2 bags: ``sensor_msgs/msg/PointCloud2`` scans, poses from odometry or TF.

Read with `rosbags <https://pypi.org/project/rosbags/>`_ (pure Python, no ROS install):

* ROS 1: a ``.bag`` file.
* ROS 2: the bag folder holding ``metadata.yaml`` and its ``.db3`` or ``.mcap`` files (a path
  to one of those files is taken as its folder).

**Scans.** One PointCloud2 topic gives the frames, in the bag's order. Fields are decoded from
their ``PointField`` table, so any layout works: any ``point_step`` and field order, either
byte order, padding at the end of rows (``row_step``), organised clouds (``height > 1``).
Coordinates ``x y z`` may be float32 or float64. Intensity comes from ``intensity`` or else
``reflectivity``; the beam index from ``ring`` or else ``channel`` (any integer type). Points
with a non-finite coordinate or intensity are dropped, and so are points exactly at the origin
(Ouster and others fill organised clouds with zeros for "no return"); both are counted in
``Frame.dropped_points`` and ``Frame.kept_mask`` keeps the message's point order.

**Rings and sensor.** ``Frame.ring`` is 0 for the *top* beam (dynmap's convention). Drivers
differ: the Velodyne driver numbers rings from the bottom, Ouster from the top, so the order is
found from the data (the median elevation of each ring must fall with the ring index) unless
``ring_order`` says. The sensor model comes from the ring field (``max ring + 1`` of the first
scans → :func:`dynmap.sensors.sensor_for_beams`, or the smallest registered sensor with at
least that many beams, since sky beams may have no return) unless ``sensor`` is given; without
a ring field and without ``sensor`` the HDL-64E is assumed (``reader.sensor_source`` says which).

**Intensity.** Drivers report 0–1, 0–255 (Velodyne, Hesai, Robosense) or 16-bit counts
(Ouster). Unless ``intensity_scale`` is given it is fixed once from the first scan's largest
value (≤ 1: ×1, ≤ 255: ÷255, else ÷65535) and the result is clipped to [0, 1], so every scan
of a bag is scaled alike. Other sensors' intensities are not KITTI reflectances anyway.

**Poses** (``Frame.pose``, sensor → world, float64):

* ``nav_msgs/msg/Odometry``: the pose of ``child_frame_id`` in ``header.frame_id``;
* ``tf2_msgs/msg/TFMessage`` on ``/tf`` (time-varying) and ``/tf_static`` (fixed), composed
  along the chain from the world frame down to the cloud's ``frame_id``, e.g.
  ``odom → base_link → velodyne``. Odometry edges replace ``/tf`` edges with the same child.

Each scan's pose is taken at its header stamp: interpolated between the two samples around it
(slerp for the rotation) or the nearest sample, and only if the nearest sample used is within
``pose_tolerance`` seconds (no extrapolation beyond that). A scan without a pose gets
``pose=None``; ``has_poses`` is True only when every scan has one. ``Frame.timestamp`` is the
header stamp in seconds since the first scan (absolute stamps: ``reader.stamps_ns``).

**Memory and speed.** Opening the bag reads it once: every cloud message is deserialised to
index it (bag time, header stamp, frame id: a few dozen bytes per scan are kept, no points),
and every TF / odometry sample is kept (7 floats each). ``reader[i]`` then seeks to scan ``i``
by its bag time through rosbags' index (ROS 1 chunk index, ROS 2 SQLite / MCAP), reading
only the chunk that holds it; iterating (``for frame in reader``) streams the bag once. The
bag stays open while the reader lives (``close()`` or ``with`` to release it; a pickled reader
reopens it on demand).

:func:`write_rosbag` writes such bags (tests, examples, converting dynmap data for ROS users).
"""

from dynmap.io.rosbag.messages import ODOMETRY, POINTCLOUD2, TFMESSAGE
from dynmap.io.rosbag.pointcloud2 import (
    INTENSITY_FIELDS,
    POINTFIELD_TYPES,
    RING_FIELDS,
    CloudLayout,
    DecodedCloud,
    decode_pointcloud2,
    encode_pointcloud2,
)
from dynmap.io.rosbag.reader import (
    RosbagReader,
    detect_ring_order,
    is_rosbag,
    sensor_for_ring_count,
)
from dynmap.io.rosbag.tf import TransformBuffer
from dynmap.io.rosbag.writer import write_rosbag

__all__ = [
    "INTENSITY_FIELDS", "ODOMETRY", "POINTCLOUD2", "POINTFIELD_TYPES", "RING_FIELDS",
    "TFMESSAGE", "CloudLayout", "DecodedCloud", "RosbagReader", "TransformBuffer",
    "decode_pointcloud2", "detect_ring_order", "encode_pointcloud2", "is_rosbag",
    "sensor_for_ring_count", "write_rosbag",
]
