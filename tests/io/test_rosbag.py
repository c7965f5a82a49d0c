"""ROS bags: PointCloud2 decoding on many layouts (against a struct-by-struct reference),
ROS 1 / ROS 2 round trips, poses from odometry and TF chains (against scipy's slerp), sensor
detection from the ring field, and range images of 32-beam scans."""

from __future__ import annotations

import pickle
import struct
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from dynmap.errors import DataError
from dynmap.io.frame import Frame
from dynmap.io.rosbag import (
    POINTCLOUD2,
    CloudLayout,
    RosbagReader,
    TransformBuffer,
    decode_pointcloud2,
    detect_ring_order,
    encode_pointcloud2,
    is_rosbag,
    sensor_for_ring_count,
    write_rosbag,
)
from dynmap.projection import project_scan
from dynmap.sensors import HDL32E, HDL64E, OS1_128, VLP16, SensorModel

# ----------------------------------------------------------------------------- test scans


def beam_scan(sensor: SensorModel = HDL32E, n_az: int = 360, wall: float = 15.0,
              height: float = 1.73, seed: int = 0) -> dict[str, np.ndarray]:
    """One sweep of azimuths per beam of ``sensor``: downward beams hit the ground at
    ``-height`` unless a round wall ``wall`` m away (horizontally) comes first; the others hit
    the wall. Returns points (N, 3) float32, intensity (N,) in [0, 1], ring (N,) (0 = top)."""
    el = np.radians(np.asarray(sensor.elevations_deg))
    az = (np.arange(n_az) + 0.5) / n_az * 2 * np.pi - np.pi
    E, A = np.meshgrid(el, az, indexing="ij")
    with np.errstate(divide="ignore"):
        ground = np.where(E < 0, height / np.tan(-E), np.inf)
    horiz = np.minimum(ground, wall)
    pts = np.stack([horiz * np.cos(A), horiz * np.sin(A), horiz * np.tan(E)], -1)
    ring = np.repeat(np.arange(sensor.rows), n_az)
    rng = np.random.default_rng(seed)
    return {"points": pts.reshape(-1, 3).astype(np.float32),
            "intensity": rng.random(ring.size).astype(np.float32), "ring": ring}


def yaw_pose(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T[:3, 3] = (x, y, z)
    return T


def trajectory(t: np.ndarray) -> np.ndarray:
    """Constant velocity (2 m/s along x, 0.5 m/s along y) and yaw rate (0.3 rad/s): linear
    interpolation and slerp are exact on it."""
    return np.stack([yaw_pose(2.0 * s, 0.5 * s, 0.3 * s, 0.1 * s) for s in t])


def make_scans(n: int = 5, sensor: SensorModel = HDL32E, n_az: int = 120) -> list[dict]:
    scans = []
    for i in range(n):
        s = beam_scan(sensor, n_az=n_az, seed=i)
        s["timestamp"] = 0.1 * i
        s["pose"] = trajectory(np.array([0.1 * i]))[0]
        scans.append(s)
    return scans


# ----------------------------------------------------------------------------- decoding


_STRUCT = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f",
           "f8": "d"}
_CODES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def reference_decode(msg) -> tuple[list, list, list]:
    """Plain loop over rows and points with struct.unpack_from: (xyz, intensity, ring) of
    every point of the message, in row-major order, nothing dropped."""
    order = ">" if msg.is_bigendian else "<"
    fields = {f.name: (f.offset, _STRUCT[_CODES[f.datatype]]) for f in msg.fields}
    data = bytes(msg.data)

    def get(name, base):
        off, code = fields[name]
        return struct.unpack_from(order + code, data, base + off)[0]

    xyz, inten, ring = [], [], []
    for r in range(msg.height):
        for c in range(msg.width):
            base = r * msg.row_step + c * msg.point_step
            xyz.append([get("x", base), get("y", base), get("z", base)])
            for name in ("intensity", "reflectivity"):
                if name in fields:
                    inten.append(get(name, base))
                    break
            for name in ("ring", "channel"):
                if name in fields:
                    ring.append(get(name, base))
                    break
    return xyz, inten, ring


def _typestore(version: int):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if version == 1 else Stores.ROS2_HUMBLE)


LAYOUTS = [
    CloudLayout(),
    CloudLayout(big_endian=True),
    CloudLayout(intensity_dtype="u1", ring_dtype="u1", ring_field="channel"),
    CloudLayout(intensity_field="reflectivity", intensity_dtype="u2", intensity_max=65535,
                ring_dtype="i4", xyz_dtype="f8", big_endian=True),
    CloudLayout(point_padding=7, row_padding=5, height=7, reverse_fields=True),
    CloudLayout(intensity_field=None, ring_field=None, height=3, xyz_dtype="f8"),
    CloudLayout(ring_dtype="i2", ring_order="bottom-first", rows=32, height=16,
                row_padding=3, big_endian=True),
]


@pytest.mark.parametrize("layout", LAYOUTS, ids=range(len(LAYOUTS)))
def test_decode_matches_struct_reference(layout):
    scan = beam_scan(n_az=37, seed=3)  # 32 x 37 points: organised heights need NaN padding
    pts = scan["points"].astype(np.float64)
    pts[5] = np.nan  # a NaN point, an infinite one and a "no return" at the origin
    pts[9, 1] = np.inf
    pts[11] = 0.0
    msg = encode_pointcloud2(_typestore(2), pts, scan["intensity"], scan["ring"], 123, "lidar",
                             layout)
    assert msg.height == layout.height
    cloud = decode_pointcloud2(msg)
    xyz, inten, ring = reference_decode(msg)
    xyz = np.array(xyz, dtype=np.float64)
    keep = np.isfinite(xyz).all(1) & np.any(xyz != 0, axis=1)
    if inten:
        keep &= np.isfinite(inten)
    np.testing.assert_array_equal(cloud.kept, keep)
    assert cloud.dropped == msg.height * msg.width - len(pts) + 3
    np.testing.assert_array_equal(cloud.points, xyz[keep].astype(np.float32))
    if layout.intensity_field:
        np.testing.assert_array_equal(cloud.intensity, np.array(inten, np.float32)[keep])
        assert cloud.intensity_field == layout.intensity_field
    else:
        assert cloud.intensity is None and cloud.intensity_field is None
    if layout.ring_field:
        np.testing.assert_array_equal(cloud.ring, np.array(ring)[keep])
        stored = scan["ring"] if layout.ring_order == "top-first" else 31 - scan["ring"]
        np.testing.assert_array_equal(cloud.ring, np.delete(stored, [5, 9, 11]))
    else:
        assert cloud.ring is None
    assert cloud.stamp_ns == 123 and cloud.frame_id == "lidar"


def _msg(**kw):
    base = dict(header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=2), frame_id="f"),
                height=1, width=2, is_bigendian=False, point_step=12, row_step=24,
                data=np.zeros(24, np.uint8),
                fields=[SimpleNamespace(name=c, offset=4 * i, datatype=7, count=1)
                        for i, c in enumerate("xyz")])
    base.update(kw)
    return SimpleNamespace(**base)


def test_decode_rejects_bad_clouds():
    fields = [SimpleNamespace(name=c, offset=4 * i, datatype=7, count=1) for i, c in
              enumerate("xy")]
    with pytest.raises(DataError, match="no z field"):
        decode_pointcloud2(_msg(fields=fields), "bag")
    bad = _msg().fields[:2] + [SimpleNamespace(name="z", offset=10, datatype=7, count=1)]
    with pytest.raises(DataError, match="outside point_step"):
        decode_pointcloud2(_msg(fields=bad))
    bad = _msg().fields[:2] + [SimpleNamespace(name="z", offset=8, datatype=42, count=1)]
    with pytest.raises(DataError, match="unknown datatype 42"):
        decode_pointcloud2(_msg(fields=bad))
    with pytest.raises(DataError, match="truncated"):
        decode_pointcloud2(_msg(data=np.zeros(20, np.uint8)))
    with pytest.raises(DataError, match="row_step"):
        decode_pointcloud2(_msg(row_step=20))
    ring = _msg().fields + [SimpleNamespace(name="ring", offset=12, datatype=7, count=1)]
    data = np.zeros(2, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("ring", "<f4")])
    data["x"] = 1.0
    data["ring"] = [1.0, 2.5]
    with pytest.raises(DataError, match="non-integral"):
        decode_pointcloud2(_msg(fields=ring, point_step=16, row_step=32,
                                data=data.view(np.uint8)))
    # an unknown datatype on a field nobody uses is fine
    extra = _msg().fields + [SimpleNamespace(name="t", offset=0, datatype=99, count=1)]
    assert decode_pointcloud2(_msg(fields=extra)).points.shape == (0, 3)  # all at the origin


def test_decode_empty_cloud():
    cloud = decode_pointcloud2(_msg(width=0, row_step=0, data=np.zeros(0, np.uint8)))
    assert cloud.points.shape == (0, 3) and cloud.kept.shape == (0,)


# ----------------------------------------------------------------------------- transforms


def test_transform_buffer_chain_and_errors():
    buf = TransformBuffer()
    buf.add("map", "odom", 0, np.array([1.0, 0, 0]), np.array([0, 0, 0, 1.0]), static=True)
    for k in range(3):
        buf.add("odom", "base", k * 10, np.array([k, 0.0, 0]), np.array([0, 0, 0, 1.0]))
    buf.add("base", "lidar", 0, np.array([0, 0, 2.0]), np.array([0, 0, 0, 1.0]), static=True)
    assert buf.chain("lidar") == ["lidar", "base", "odom", "map"]
    T, ok = buf.lookup("lidar", "map", np.array([5, 15, 40]), tolerance_s=10e-9)
    assert ok.tolist() == [True, True, False]
    np.testing.assert_allclose(T[0, :3, 3], [1.5, 0, 2])
    np.testing.assert_allclose(T[1, :3, 3], [2.5, 0, 2])
    np.testing.assert_allclose(T[2], np.eye(4))
    with pytest.raises(LookupError, match="no TF chain from 'world'"):
        buf.chain("lidar", "world")
    with pytest.raises(ValueError, match="two parents"):
        buf.add("map", "base", 0, np.zeros(3), np.array([0, 0, 0, 1.0]))
    with pytest.raises(ValueError, match="interpolation"):
        buf.lookup("lidar", "map", np.array([0]), interpolation="cubic")


# ----------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("version,storage", [(1, "sqlite3"), (2, "sqlite3"), (2, "mcap")])
def test_round_trip_points_rings_intensity_times(tmp_path, version, storage):
    scans = make_scans(4)
    layout = CloudLayout(intensity_dtype="u1", ring_order="bottom-first", rows=32,
                         height=8, row_padding=2)
    path = write_rosbag(tmp_path / ("s.bag" if version == 1 else "s"), scans, "/velodyne_points",
                        version=version, odometry_topic="/odom", storage=storage, layout=layout)
    assert is_rosbag(path)
    with RosbagReader(path) as rd:
        assert rd.version == version and rd.format == "rosbag" and len(rd) == 4
        assert rd.topic == "/velodyne_points"
        assert rd.sensor is HDL32E and rd.sensor_source == "ring"
        assert rd.ring_order == "bottom-first"
        assert rd.intensity_scale == pytest.approx(1 / 255)
        assert rd.pose_source == "odometry" and rd.world_frame == "odom" and rd.has_poses
        streamed = list(rd)
        for i, s in enumerate(scans):
            f = rd[i]
            assert isinstance(f, Frame) and f.frame_id == f"{i:06d}" and f.index == i
            np.testing.assert_array_equal(f.points, s["points"])
            np.testing.assert_array_equal(f.ring, s["ring"])  # back to 0 = top beam
            assert f.ring.dtype == np.int16
            np.testing.assert_allclose(f.intensity, s["intensity"], atol=0.5 / 255 + 1e-6)
            assert f.timestamp == pytest.approx(0.1 * i, abs=1e-9)
            np.testing.assert_allclose(f.pose, s["pose"], atol=1e-9)
            np.testing.assert_array_equal(streamed[i].points, f.points)
            assert f.dropped_points == 0 and f.kept_mask is None
        np.testing.assert_array_equal(rd[-1].points, scans[-1]["points"])
        with pytest.raises(IndexError):
            rd[4]
        assert rd.stamps_ns[1] - rd.stamps_ns[0] == 100_000_000


def test_organised_cloud_with_nan_padding_counts_dropped_points(tmp_path):
    s = beam_scan(n_az=50)
    pts = s["points"].copy()
    pts[[3, 4]] = np.nan
    pts[7] = 0.0
    path = write_rosbag(tmp_path / "o.bag", [{"points": pts, "ring": s["ring"]}],
                        layout=CloudLayout(height=64, intensity_field=None))
    f = RosbagReader(path)[0]
    n_file = 64 * 25  # 1600 points fill 64 rows of 25
    assert f.kept_mask.shape == (n_file,) and f.dropped_points == 3
    assert f.num_points == len(pts) - 3 and f.intensity is None
    np.testing.assert_array_equal(f.points, np.delete(pts, [3, 4, 7], axis=0))
    np.testing.assert_array_equal(f.ring, np.delete(s["ring"], [3, 4, 7]))


def test_poses_from_tf_chain_with_static_mount(tmp_path):
    scans = make_scans(5)
    mount = yaw_pose(1.2, 0.0, 0.05, 1.73)  # base_link -> velodyne
    path = write_rosbag(tmp_path / "tf", scans, version=2, tf=True, mount=mount)
    rd = RosbagReader(path)
    assert rd.pose_source == "tf" and rd.world_frame == "odom" and rd.has_poses
    for i, s in enumerate(scans):
        np.testing.assert_allclose(rd[i].pose, s["pose"], atol=1e-9)
    # poses in the base frame are the mount itself, at every scan
    rd_base = RosbagReader(path, world_frame="base_link")
    np.testing.assert_allclose(rd_base.poses, np.broadcast_to(mount, (5, 4, 4)), atol=1e-9)
    with pytest.raises(DataError, match="no TF chain from 'map'"):
        RosbagReader(path, world_frame="map")


@pytest.mark.parametrize("interpolation", ["linear", "nearest"])
def test_pose_interpolation_between_offset_samples(tmp_path, interpolation):
    scans = make_scans(6)
    for s in scans:
        del s["pose"]
    # odometry at 20 Hz from 25 ms after the first scan to 0.375 s; scans at 0, 0.1, .. 0.5 s
    times = 0.025 + 0.05 * np.arange(8)
    path = write_rosbag(tmp_path / "i.bag", scans, odometry_topic="/odom",
                        pose_samples=(times, trajectory(times)))
    rd = RosbagReader(path, pose_tolerance=0.03, pose_interpolation=interpolation)
    # scan 0 (25 ms before the first sample) and scan 4 (25 ms after the last) take the
    # nearest sample (no extrapolation); scan 5 is 125 ms past the last: no pose
    assert not rd.has_poses
    assert rd.pose_valid.tolist() == [True, True, True, True, True, False]
    assert rd[5].pose is None and "1 of 6 scans" in rd.pose_note
    stamps = 0.1 * np.arange(5)
    for i in range(5):
        k = int(np.argmin(np.abs(times - stamps[i])))
        if interpolation == "nearest" or i in (0, 4):
            expect = trajectory(times[k:k + 1])[0]
        else:
            expect = trajectory(stamps[i:i + 1])[0]  # exact on constant velocity and yaw rate
        np.testing.assert_allclose(rd[i].pose, expect, atol=1e-9)
    tight = RosbagReader(path, pose_tolerance=0.02, pose_interpolation=interpolation)
    assert not tight.pose_valid.any()  # every scan is 25 ms from its nearest sample


def test_interpolated_rotation_matches_scipy_slerp(tmp_path):
    rng = np.random.default_rng(5)
    times = np.array([0.0, 0.13, 0.31, 0.52])
    rots = Rotation.random(4, random_state=rng)
    poses = np.stack([np.eye(4)] * 4)
    poses[:, :3, :3] = rots.as_matrix()
    poses[:, :3, 3] = rng.normal(size=(4, 3))
    scans = [{"points": beam_scan(n_az=8)["points"], "timestamp": t} for t in (0.05, 0.2, 0.5)]
    path = write_rosbag(tmp_path / "r.bag", scans, tf=True, pose_samples=(times, poses))
    rd = RosbagReader(path, pose_tolerance=0.2)
    ref = Slerp(times, rots)
    for i, t in enumerate((0.05, 0.2, 0.5)):
        np.testing.assert_allclose(rd[i].pose[:3, :3], ref(t).as_matrix(), atol=1e-9)
        j = np.searchsorted(times, t)
        s = (t - times[j - 1]) / (times[j] - times[j - 1])
        np.testing.assert_allclose(rd[i].pose[:3, 3],
                                   (1 - s) * poses[j - 1, :3, 3] + s * poses[j, :3, 3],
                                   atol=1e-9)


def test_bag_without_poses(tmp_path):
    scans = make_scans(2)
    path = write_rosbag(tmp_path / "n.bag", scans)
    rd = RosbagReader(path)
    assert rd.pose_source == "none" and not rd.has_poses and rd.poses is None
    assert rd[0].pose is None and rd.pose_note
    with pytest.raises(DataError, match="needs odometry_topic"):
        RosbagReader(path, poses="odometry")
    with pytest.raises(DataError, match="not a nav_msgs/msg/Odometry topic"):
        RosbagReader(path, odometry_topic="/points")


def test_tf_that_does_not_reach_the_cloud_frame(tmp_path):
    from rosbags.rosbag2 import Writer

    ts = _typestore(2)
    T = ts.types
    bag = tmp_path / "h"
    with Writer(bag, version=9) as w:
        c = w.add_connection("/points", POINTCLOUD2, typestore=ts)
        t = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=ts)
        for k in range(2):
            stamp = T["builtin_interfaces/msg/Time"](sec=10 + k, nanosec=0)
            msg = encode_pointcloud2(ts, beam_scan(n_az=8)["points"], None, None,
                                     (10 + k) * 10**9, "elsewhere")
            w.write(c, (10 + k) * 10**9, ts.serialize_cdr(msg, POINTCLOUD2))
            tf = T["tf2_msgs/msg/TFMessage"](transforms=[T["geometry_msgs/msg/TransformStamped"](
                header=T["std_msgs/msg/Header"](stamp=stamp, frame_id="odom"),
                child_frame_id="base_link",
                transform=T["geometry_msgs/msg/Transform"](
                    translation=T["geometry_msgs/msg/Vector3"](x=1.0 * k, y=0.0, z=0.0),
                    rotation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))])
            w.write(t, (10 + k) * 10**9, ts.serialize_cdr(tf, "tf2_msgs/msg/TFMessage"))
    auto = RosbagReader(bag)
    assert auto.pose_source == "tf" and not auto.has_poses and auto[0].pose is None
    assert "'elsewhere' is not in the TF tree" in auto.pose_note
    with pytest.raises(DataError, match="not in the TF tree"):
        RosbagReader(bag, poses="tf")
    with pytest.raises(DataError, match="no TF chain from 'odom' to 'elsewhere'"):
        RosbagReader(bag, world_frame="odom")  # naming a world frame asks for poses


# ----------------------------------------------------------------------------- topics


def _two_topic_bag(path):
    from rosbags.rosbag1 import Writer

    ts = _typestore(1)
    scan = beam_scan(n_az=10)
    with Writer(path) as w:
        for topic in ("/front", "/rear"):
            c = w.add_connection(topic, POINTCLOUD2, typestore=ts)
            msg = encode_pointcloud2(ts, scan["points"], None, None, 10**9, topic[1:])
            w.write(c, 10**9, ts.serialize_ros1(msg, POINTCLOUD2))
        c = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
        w.write(c, 10**9, ts.serialize_ros1(ts.types["std_msgs/msg/String"]("hi"),
                                            "std_msgs/msg/String"))
    return path


def test_topic_choice(tmp_path):
    path = _two_topic_bag(tmp_path / "two.bag")
    with pytest.raises(DataError, match=r"2 PointCloud2 topics \(/front, /rear\)"):
        RosbagReader(path)
    assert RosbagReader(path, topic="/rear")[0].num_points == 320
    with pytest.raises(DataError, match="no topic '/side'.*/front"):
        RosbagReader(path, topic="/side")
    with pytest.raises(DataError, match="std_msgs/msg/String, not"):
        RosbagReader(path, topic="/chatter")


def test_bad_paths(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        RosbagReader(tmp_path / "missing.bag")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="not a ROS bag"):
        RosbagReader(tmp_path / "empty")
    (tmp_path / "junk.bag").write_bytes(b"not a bag at all")
    with pytest.raises(DataError, match="cannot open bag"):
        RosbagReader(tmp_path / "junk.bag")
    assert not is_rosbag(tmp_path / "empty")


def test_ros2_storage_file_path_opens_its_folder(tmp_path):
    path = write_rosbag(tmp_path / "b2", make_scans(2), version=2)
    db = next(path.glob("*.db3"))
    assert len(RosbagReader(db)) == 2


def test_index_access_reads_one_message_and_pickles(tmp_path):
    path = write_rosbag(tmp_path / "p.bag", make_scans(6), odometry_topic="/odom")
    rd = RosbagReader(path)
    inner = rd._open()
    calls = []
    original = inner.messages

    def counting(*args, **kwargs):
        for item in original(*args, **kwargs):
            calls.append(item[1])
            yield item

    inner.messages = counting
    f4 = rd[4]
    assert calls == [int(rd.stamps_ns[4])]  # only scan 4 was read
    clone = pickle.loads(pickle.dumps(rd))
    np.testing.assert_array_equal(clone[4].points, f4.points)
    np.testing.assert_allclose(clone[4].pose, f4.pose)
    rd.close()
    np.testing.assert_array_equal(rd[2].points, clone[2].points)  # reopens on demand


# ----------------------------------------------------------------------------- sensors


@pytest.mark.parametrize("sensor", [VLP16, HDL32E, HDL64E, OS1_128], ids=lambda s: s.name)
def test_sensor_detected_from_ring_field(tmp_path, sensor):
    scan = beam_scan(sensor, n_az=12)
    path = write_rosbag(tmp_path / "d.bag", [scan], layout=CloudLayout(
        ring_order="bottom-first", rows=sensor.rows))
    rd = RosbagReader(path)
    assert rd.sensor is sensor and rd.sensor_source == "ring"
    assert rd.ring_order == "bottom-first"
    np.testing.assert_array_equal(rd[0].ring, scan["ring"])


def test_sensor_detection_rounds_up_missing_top_beams_and_obeys_given_sensor(tmp_path):
    scan = beam_scan(HDL64E, n_az=12)
    low = scan["ring"] >= 4  # top four beams saw only sky
    path = write_rosbag(tmp_path / "m.bag", [{k: v[low] for k, v in scan.items()}],
                        layout=CloudLayout(ring_order="bottom-first", rows=64))
    rd = RosbagReader(path)
    assert rd.sensor is HDL64E  # 60 rings -> the smallest sensor with at least 60 beams
    np.testing.assert_array_equal(rd[0].ring, scan["ring"][low])
    with pytest.raises(DataError, match="has 32 beams"):
        RosbagReader(path, sensor=HDL32E)
    assert RosbagReader(path, sensor=OS1_128, ring_order="top-first").sensor is OS1_128
    no_ring = write_rosbag(tmp_path / "r.bag", [{"points": scan["points"]}])
    rd = RosbagReader(no_ring)
    assert rd.sensor is HDL64E and rd.sensor_source == "default" and rd[0].ring is None
    assert sensor_for_ring_count(30) is HDL32E and sensor_for_ring_count(16) is VLP16
    with pytest.raises(DataError, match="more than any registered sensor"):
        sensor_for_ring_count(200)


def test_ring_order_detection():
    s = beam_scan(VLP16, n_az=30)
    assert detect_ring_order(s["points"], s["ring"]) == "top-first"
    assert detect_ring_order(s["points"], 15 - s["ring"]) == "bottom-first"
    assert detect_ring_order(s["points"], np.zeros_like(s["ring"])) == "top-first"


def test_intensity_scale_from_the_data(tmp_path):
    s = beam_scan(n_az=20)
    for dtype, full, scale in [("f4", 1.0, 1.0), ("u1", 255, 1 / 255), ("u2", 65535, 1 / 65535)]:
        path = write_rosbag(tmp_path / f"i{dtype}.bag", [s], layout=CloudLayout(
            intensity_dtype=dtype, intensity_max=full))
        rd = RosbagReader(path)
        assert rd.intensity_scale == pytest.approx(scale)
        np.testing.assert_allclose(rd[0].intensity, s["intensity"], atol=0.5 / full + 1e-6)
    assert RosbagReader(path, intensity_scale=1e-3)[0].intensity.max() == 1.0  # clipped


# ----------------------------------------------------------------------------- range images


def test_32_beam_scan_projects_row_per_beam_with_and_without_ring(tmp_path):
    scan = beam_scan(HDL32E, n_az=2048)
    pts, ring = scan["points"], scan["ring"]
    with_ring = project_scan(pts, scan["intensity"], sensor=HDL32E, ring=ring)
    without = project_scan(pts, scan["intensity"], sensor=HDL32E)
    for img in (with_ring, without):
        assert img.shape == (32, 2048)
        rows = img.point_pixel // 2048
        np.testing.assert_array_equal(rows, ring)  # every point in its beam's row
        assert img.valid.all()  # one azimuth per column, every beam hits something
    np.testing.assert_array_equal(with_ring.range, without.range)
    # through a Velodyne-style bag: rings come back top-first and project the same
    path = write_rosbag(tmp_path / "v.bag", [scan], layout=CloudLayout(
        ring_order="bottom-first", rows=32))
    f = RosbagReader(path)[0]
    img = project_scan(f.points, f.intensity, sensor=RosbagReader(path).sensor, ring=f.ring)
    np.testing.assert_array_equal(img.range, with_ring.range)


def test_simulated_street_through_a_velodyne_style_bag(tmp_path):
    try:
        from dynmap.sim.lidar import simulate_scan
        from dynmap.sim.scenes import build_scene
    except ImportError:
        pytest.skip("dynmap.sim is not available")
    world = build_scene("street", seed=0, duration=1.0)
    scans = [simulate_scan(world, 0.1 * i, index=i, sensor=HDL32E) for i in range(2)]
    mount = yaw_pose(0.0, 0.0, 0.0, 1.73)
    path = write_rosbag(
        tmp_path / "street", [{"points": s.points, "intensity": s.intensity, "ring": s.ring,
                               "pose": s.pose, "timestamp": s.time} for s in scans],
        version=2, tf=True, mount=mount, layout=CloudLayout(
            ring_order="bottom-first", rows=32, intensity_dtype="u1", point_padding=4))
    rd = RosbagReader(path)
    assert rd.sensor is HDL32E and rd.ring_order == "bottom-first" and rd.has_poses
    for f, s in zip(rd, scans, strict=True):
        np.testing.assert_array_equal(f.points, s.points)
        np.testing.assert_array_equal(f.ring, s.ring)
        np.testing.assert_allclose(f.pose, s.pose, atol=1e-9)
        img = project_scan(f.points, f.intensity, sensor=rd.sensor, ring=f.ring)
        # every return lands in the pixel the simulator fired it from
        np.testing.assert_array_equal(img.point_pixel, s.ring.astype(np.int64) * 2048 + s.column)


def test_open_dataset_once_registered(tmp_path):
    from dynmap.io.readers import READERS, detect_format, open_dataset

    if "rosbag" not in READERS:
        pytest.skip("RosbagReader is not registered in dynmap.io.readers yet")
    path = write_rosbag(tmp_path / "reg.bag", make_scans(2), odometry_topic="/odom")
    assert detect_format(path) == "rosbag"
    rd = open_dataset(path, topic="/points", pose_tolerance=0.05)
    assert isinstance(rd, RosbagReader) and rd.has_poses and len(rd) == 2


def test_odometry_of_the_base_frame_with_the_mount_from_tf_static(tmp_path):
    scans = make_scans(3)
    mount = yaw_pose(0.5, 0.2, -0.1, 1.9)
    path = write_rosbag(tmp_path / "om.bag", scans, odometry_topic="/odom", mount=mount)
    rd = RosbagReader(path)  # odometry odom -> base_link, /tf_static base_link -> velodyne
    assert rd.pose_source == "odometry" and rd.has_poses and "/tf" not in rd.topics
    for i, s in enumerate(scans):
        np.testing.assert_allclose(rd[i].pose, s["pose"], atol=1e-9)
    with pytest.raises(ValueError, match="pose_tolerance"):
        RosbagReader(path, pose_tolerance=-1)
