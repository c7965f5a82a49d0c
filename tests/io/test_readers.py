"""Readers on the real KITTI / SemanticKITTI samples (skipped without them) and on small
files written here, including every kind of bad input."""

from __future__ import annotations

from typing import get_args

import numpy as np
import pytest

from dynmap.classes import DYNAMIC, IGNORE, STATIC
from dynmap.errors import DataError
from dynmap.geometry import pose_from_viewpoint, viewpoint_from_pose
from dynmap.io import kitti
from dynmap.io.frame import Frame
from dynmap.io.pointcloud import write_pcd
from dynmap.io.readers import (
    READERS,
    DatasetFormat,
    DmbReader,
    FolderReader,
    KittiObjectReader,
    SemanticKittiReader,
    detect_format,
    open_dataset,
)
from dynmap.projection import project_scan, rings_from_scan_order
from dynmap.sensors import HDL64E

# ----------------------------------------------------------------------------- real samples


def test_kitti_object_reads_every_real_frame(kitti_object_dir):
    ds = open_dataset(kitti_object_dir)
    assert isinstance(ds, KittiObjectReader) and len(ds) == 4
    types = set()
    for frame in ds:
        assert isinstance(frame, Frame)
        assert 100_000 < frame.num_points < 130_000
        assert frame.points.dtype == np.float32 and frame.intensity.dtype == np.float32
        assert frame.objects and frame.calib is not None and frame.image_path.exists()
        assert frame.calib.P.shape == (4, 3, 4) and frame.calib.Tr_imu_to_velo.shape == (3, 4)
        types |= {o.type for o in frame.objects}
        for o in frame.objects:
            assert isinstance(o.occluded, int) and len(o.bbox) == 4 and len(o.location) == 3
    assert {"Pedestrian", "Car", "Truck", "Cyclist", "DontCare"} <= types


def test_kitti_calibration_projects_boxes_into_their_2d_boxes(kitti_object_dir):
    frame = open_dataset(kitti_object_dir)[1]
    car = next(o for o in frame.objects if o.type == "Car")
    # bottom centre of the box, lifted by half its height (camera y points down)
    centre = np.array(car.location) - np.array([0, car.dimensions[0] / 2, 0])
    uv = frame.calib.P2 @ np.append(centre, 1)
    u, v = uv[:2] / uv[2]
    left, top, right, bottom = car.bbox
    assert left < u < right and top < v < bottom


def test_semantickitti_reads_real_sequence(semantickitti_seq):
    ds = open_dataset(semantickitti_seq)
    assert isinstance(ds, SemanticKittiReader) and len(ds) == 16 and ds.has_poses
    labelled = [f for f in ds if f.labels is not None]
    assert [f.frame_id for f in labelled] == ["000000", "000001", "000002"]
    assert ds[5].labels is None and ds[5].dynamic is None
    f0 = ds[0]
    np.testing.assert_allclose(f0.pose, np.eye(4), atol=1e-6)
    assert f0.timestamp == 0.0 and ds[1].timestamp == pytest.approx(0.1037359)
    classes = set(np.unique(f0.labels).tolist())
    assert {10, 255} <= classes
    assert (f0.dynamic[f0.labels == 10] == DYNAMIC).all()
    assert (f0.dynamic[f0.labels == 40] == STATIC).all()
    assert (f0.dynamic[f0.labels == 0] == IGNORE).all()
    assert 72 <= int((f0.labels == 255).sum()) <= 88


def test_semantickitti_posed_scans_overlap(semantickitti_seq):
    from scipy.spatial import cKDTree

    ds = open_dataset(semantickitti_seq)

    def above_ground(frame):
        return frame.points[frame.points[:, 2] > -1.0].astype(np.float64)

    ref = ds[0]
    tree = cKDTree(above_ground(ref) @ ref.pose[:3, :3].T + ref.pose[:3, 3])
    medians = {}
    for j in (1, 4):
        other = ds[j]
        local = above_ground(other)[::5]
        posed = np.median(tree.query(local @ other.pose[:3, :3].T + other.pose[:3, 3])[0])
        medians[j] = (posed, np.median(tree.query(local)[0]))
    assert medians[1][0] < 0.12  # the data's README: about 0.07 m for scan 1
    assert medians[1][0] < medians[1][1] / 2
    assert medians[4][0] < medians[4][1] / 2.5, medians  # 3.4 m of driving apart


def test_real_kitti_range_image_fill_and_pixel_roundtrip(kitti_object_dir):
    for frame in open_dataset(kitti_object_dir):
        ring = rings_from_scan_order(frame.points, HDL64E)
        ri = project_scan(frame.points, frame.intensity, HDL64E, ring=ring)
        assert ri.fill_ratio > 0.80
        pp = ri.point_pixel
        assert (pp >= 0).all()  # the ordered path places every point
        row, col = np.divmod(pp, HDL64E.cols)
        np.testing.assert_array_equal(row, ring)
        az = np.arctan2(frame.points[:, 1].astype(np.float64), frame.points[:, 0])
        np.testing.assert_array_equal(col, np.floor((0.5 - az / (2 * np.pi)) * 2048) % 2048)
        # the pixel's representative point lies in the same pixel and is the closest one
        rep = ri.pixel_point.ravel()[pp]
        np.testing.assert_array_equal(pp[rep], pp)
        r = np.linalg.norm(frame.points, axis=1)
        assert (r[rep] <= r + 1e-5).all()


def test_real_semantickitti_rings_are_64_monotonic_beams(semantickitti_seq):
    for frame in list(open_dataset(semantickitti_seq))[::5]:
        ring = rings_from_scan_order(frame.points, HDL64E)
        assert ring.max() == 63
        el = np.degrees(np.arctan2(frame.points[:, 2], np.hypot(*frame.points[:, :2].T)))
        med = np.array([np.median(el[ring == k]) for k in range(64)])
        assert (np.diff(med) < 0).all()


# ----------------------------------------------------------------------------- small files


def _scan(n=50, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-20, 20, (n, 3)).astype(np.float32), rng.uniform(0, 1, n).astype(np.float32)


def _tr():
    tr = np.eye(4)
    tr[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]  # LiDAR x forward → camera z forward
    tr[:3, 3] = [0.0, -0.08, -0.27]
    return tr


def _write_sequence(root, n=3, labels=(0, 1), poses=True):
    (root / "velodyne").mkdir(parents=True)
    tr = _tr()
    lidar_poses = []
    for i in range(n):
        pts, inten = _scan(seed=i)
        kitti.write_bin(root / "velodyne" / f"{i:06d}.bin", pts, inten)
        if i in labels:
            cls = np.where(pts[:, 0] > 0, 10, 40).astype(np.uint16)
            kitti.write_semantic_label(root / "labels" / f"{i:06d}.label", cls,
                                       np.full(len(pts), i + 1, np.uint16))
        T = np.eye(4)
        c, s = np.cos(0.1 * i), np.sin(0.1 * i)
        T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        T[:3, 3] = [i * 1.0, 0.5 * i, 0]
        lidar_poses.append(T)
    P = np.zeros((4, 3, 4))
    P[:, :3, :3] = np.eye(3)
    kitti.write_odometry_calib(root / "calib.txt", P, tr)
    if poses:
        kitti.write_poses(root / "poses.txt", kitti.lidar_to_camera_poses(np.stack(lidar_poses),
                                                                          tr))
    kitti.write_times(root / "times.txt", np.arange(n) * 0.1)
    return np.stack(lidar_poses)


def test_semantickitti_poses_are_lidar_poses(tmp_path):
    truth = _write_sequence(tmp_path)
    ds = open_dataset(tmp_path, "semantickitti")
    for i, f in enumerate(ds):
        np.testing.assert_allclose(f.pose, truth[i], atol=1e-6)
    assert ds[2].labels is None
    f = ds[0]
    assert f.instances[0] == 1 and set(np.unique(f.labels)) <= {10, 40}
    assert detect_format(tmp_path) == "semantickitti"


def test_bin_size_not_multiple_of_16(tmp_path):
    path = tmp_path / "velodyne" / "000000.bin"
    path.parent.mkdir()
    path.write_bytes(np.zeros(10, np.float32).tobytes()[:-2])
    with pytest.raises(DataError, match=r"000000\.bin.*not a multiple of 16"):
        open_dataset(tmp_path, "folder")[0]


def test_nan_points_are_dropped_and_counted_with_their_labels(tmp_path):
    _write_sequence(tmp_path, n=1, labels=(0,), poses=False)
    path = tmp_path / "velodyne" / "000000.bin"
    raw = np.fromfile(path, np.float32).reshape(-1, 4)
    raw[3, 0] = np.nan
    raw[7, 2] = np.inf
    raw.tofile(path)
    f = open_dataset(tmp_path, "semantickitti")[0]
    assert f.dropped_points == 2 and f.num_points == len(raw) - 2
    assert len(f.labels) == f.num_points and not f.kept_mask[3] and not f.kept_mask[7]
    assert np.isfinite(f.points).all()


def test_label_count_mismatch(tmp_path):
    _write_sequence(tmp_path, n=1, labels=(0,))
    kitti.write_semantic_label(tmp_path / "labels" / "000000.label", np.zeros(7, np.uint16))
    with pytest.raises(DataError, match=r"000000\.label.*7 labels but the scan has 50 points"):
        open_dataset(tmp_path, "semantickitti")[0]


def test_unknown_semantic_class(tmp_path):
    _write_sequence(tmp_path, n=1, labels=(0,))
    kitti.write_semantic_label(tmp_path / "labels" / "000000.label",
                               np.full(50, 12345, np.uint16))
    with pytest.raises(DataError, match=r"000000\.label.*unknown SemanticKITTI class ids"):
        open_dataset(tmp_path, "semantickitti")[0]
    f = SemanticKittiReader(tmp_path, unknown_classes="ignore")[0]
    assert (f.dynamic == IGNORE).all()


def test_poses_file_with_fewer_lines_than_scans(tmp_path):
    _write_sequence(tmp_path, n=3)
    lines = (tmp_path / "poses.txt").read_text().splitlines()
    (tmp_path / "poses.txt").write_text("\n".join(lines[:2]) + "\n")
    with pytest.raises(DataError, match=r"poses\.txt.*2 poses but there are 3 scans"):
        open_dataset(tmp_path, "semantickitti")


def test_non_rigid_pose(tmp_path):
    _write_sequence(tmp_path, n=2)
    lines = (tmp_path / "poses.txt").read_text().splitlines()
    vals = lines[1].split()
    vals[0] = "2.0"  # scale the x axis: not a rotation
    lines[1] = " ".join(vals)
    (tmp_path / "poses.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"poses\.txt: line 2: pose is not a rigid transform"):
        open_dataset(tmp_path, "semantickitti")


def test_pose_line_with_wrong_value_count(tmp_path):
    _write_sequence(tmp_path, n=1)
    (tmp_path / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(DataError, match="line 1: 11 values, expected 12"):
        open_dataset(tmp_path, "semantickitti")


def _write_object_frame(root, fid="000000", calib_lines=None):
    pts, inten = _scan(200)
    kitti.write_bin(root / "velodyne" / f"{fid}.bin", pts, inten)
    P = np.zeros((4, 3, 4))
    P[:, :3, :3] = [[700, 0, 600], [0, 700, 180], [0, 0, 1]]
    calib = kitti.KittiCalib(P=P, R0_rect=np.eye(3), Tr_velo_to_cam=_tr()[:3],
                             Tr_imu_to_velo=np.eye(4)[:3])
    kitti.write_object_calib(root / "calib" / f"{fid}.txt", calib)
    obj = kitti.ObjectLabel("Car", 0.0, 1, -1.5, (100.0, 150.0, 300.0, 250.0),
                            (1.5, 1.7, 4.2), (1.0, 1.6, 12.0), 0.2)
    kitti.write_object_labels(root / "label_2" / f"{fid}.txt", [obj])
    return obj, calib


def test_kitti_object_roundtrip_and_missing_calib_key(tmp_path):
    obj, calib = _write_object_frame(tmp_path)
    f = open_dataset(tmp_path)[0]
    assert f.objects == (obj,)
    np.testing.assert_allclose(f.calib.P, calib.P)
    assert f.image_path is None
    text = (tmp_path / "calib" / "000000.txt").read_text()
    lines = [ln for ln in text.splitlines() if not ln.startswith("R0_rect")]
    (tmp_path / "calib" / "000000.txt").write_text("\n".join(lines))
    with pytest.raises(DataError, match=r"000000\.txt: missing calibration key R0_rect"):
        open_dataset(tmp_path)[0]


def test_kitti_label_with_bad_line(tmp_path):
    _write_object_frame(tmp_path)
    (tmp_path / "label_2" / "000000.txt").write_text("Car 0 0 1.0 2.0\n")
    with pytest.raises(DataError, match=r"label_2/000000\.txt: line 1: 5 fields"):
        open_dataset(tmp_path)[0]


def test_folder_of_bins_with_lidar_poses(tmp_path):
    poses = []
    for i in range(3):
        pts, inten = _scan(seed=i)
        kitti.write_bin(tmp_path / f"{i:06d}.bin", pts, inten)
        T = np.eye(4)
        T[0, 3] = i
        poses.append(T)
    kitti.write_poses(tmp_path / "poses.txt", np.stack(poses))
    ds = open_dataset(tmp_path)
    assert isinstance(ds, FolderReader) and ds.ordered and ds.has_poses
    assert ds[2].pose[0, 3] == 2.0
    np.testing.assert_array_equal(ds[1].points, _scan(seed=1)[0])


def test_folder_of_pcds_with_ring_and_intensity(tmp_path):
    pts, inten = _scan(30)
    ring = np.arange(30, dtype=np.uint16) % 16
    write_pcd(tmp_path / "a.pcd", pts, {"intensity": inten, "ring": ring})
    ds = open_dataset(tmp_path, "folder")
    f = ds[0]
    assert not ds.ordered and not ds.has_poses and f.pose is None
    np.testing.assert_allclose(f.points, pts)
    np.testing.assert_array_equal(f.ring, ring)


def test_folder_mixing_bin_and_pcd_is_an_error(tmp_path):
    pts, inten = _scan(5)
    kitti.write_bin(tmp_path / "a.bin", pts, inten)
    write_pcd(tmp_path / "b.pcd", pts)
    with pytest.raises(DataError, match="both .bin and .pcd"):
        open_dataset(tmp_path, "folder")


def test_dmb_layout_points_back_in_sensor_frame(tmp_path):
    rng = np.random.default_rng(1)
    local, _ = _scan(40)
    T = np.eye(4)
    c, s = np.cos(0.7), np.sin(0.7)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [5.0, -2.0, 1.0]
    world = local.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    flag = (rng.uniform(size=40) > 0.8).astype(np.float32)
    world32 = world.astype(np.float32)
    write_pcd(tmp_path / "pcd" / "000000.pcd", world32, {"intensity": flag},
              viewpoint=viewpoint_from_pose(T))
    write_pcd(tmp_path / "gt_cloud.pcd", world32, {"intensity": flag})
    ds = open_dataset(tmp_path)
    assert isinstance(ds, DmbReader)
    f = ds[0]
    np.testing.assert_allclose(f.pose, T, atol=1e-6)
    np.testing.assert_allclose(f.points, local, atol=1e-4)
    np.testing.assert_array_equal(f.moving, flag.astype(np.uint8))
    assert f.intensity is None and f.dynamic is None and f.labels is None
    xyz, lab = ds.gt_cloud()
    assert xyz.shape == (40, 3) and lab.sum() == flag.sum()
    # an intensity field with other values than 0 and 1 is reflectance, not the label
    reflectance = rng.uniform(0.0, 0.9, 40).astype(np.float32)
    write_pcd(tmp_path / "pcd" / "000000.pcd", world32, {"intensity": reflectance},
              viewpoint=viewpoint_from_pose(T))
    f = ds[0]
    assert f.moving is None
    np.testing.assert_array_equal(f.intensity, reflectance)


def test_viewpoint_pose_roundtrip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        vp = np.concatenate([rng.normal(size=3), q])
        T = pose_from_viewpoint(vp)
        np.testing.assert_allclose(pose_from_viewpoint(viewpoint_from_pose(T)), T, atol=1e-9)


def test_registry_and_unknown_format(tmp_path):
    assert set(READERS) == {"kitti-object", "semantickitti", "folder", "dmb", "rosbag",
                            "nuscenes"}
    assert set(get_args(DatasetFormat)) == {"auto", *READERS}  # one list of formats
    with pytest.raises(ValueError, match="unknown dataset format"):
        open_dataset(tmp_path, "waymo")
    with pytest.raises(DataError, match="does not exist"):
        open_dataset(tmp_path / "nope")


def test_frames_are_frozen(tmp_path):
    pts, inten = _scan(5)
    kitti.write_bin(tmp_path / "a.bin", pts, inten)
    f = open_dataset(tmp_path)[0]
    with pytest.raises(ValueError):
        f.points[0, 0] = 1.0
    with pytest.raises(AttributeError):
        f.pose = np.eye(4)
