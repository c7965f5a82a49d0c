"""``simulate``: what it writes is read back by the format readers and agrees with itself."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dynmap.classes import SEMANTICKITTI_MOVABLE
from dynmap.io.kitti import (
    camera_to_lidar_poses,
    read_bin,
    read_object_calib,
    read_object_labels,
    read_odometry_calib,
    read_poses,
    read_semantic_label,
    read_times,
)
from dynmap.pipeline.simulate import PoseNoise, simulate
from dynmap.sensors import HDL32E, HDL64E, SensorModel
from dynmap.sim.camera import label_to_box, points_in_box

MOVABLE = np.array(sorted(SEMANTICKITTI_MOVABLE))
SMALL64 = SensorModel("hdl64e-512", HDL64E.elevations_deg, cols=512)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "lot"
    summary = simulate("parking-lot", 4, 0, out, progress=False)
    return out, summary


def _lidar_poses(seq):
    _, Tr = read_odometry_calib(seq / "calib.txt")
    return camera_to_lidar_poses(read_poses(seq / "poses.txt"), Tr)


def test_layout_is_read_back(run):
    out, summary = run
    seq = out / "sequences" / "00"
    assert summary.scans == 4 and summary.sensor == "hdl64e"
    poses = _lidar_poses(seq)
    assert poses.shape == (4, 4, 4) and np.allclose(poses[0], np.eye(4), atol=1e-9)
    np.testing.assert_allclose(read_times(seq / "times.txt", 4), np.arange(4) / 10.0)
    scene = json.loads((out / "scene.json").read_text())
    npz = np.load(out / "scene.npz")
    np.testing.assert_allclose(poses, npz["lidar_poses"], atol=1e-8)
    assert npz["boxes"].shape == (4, len(scene["objects"]), 8)
    for i in range(4):
        pts, inten, kept = read_bin(seq / "velodyne" / f"{i:06d}.bin")
        assert kept.all() and 100_000 < len(pts) < 131_072
        cls, inst = read_semantic_label(seq / "labels" / f"{i:06d}.label", len(pts))
        assert set(np.unique(cls).tolist()) <= {10, 18, 30, 31, 40, 44, 48, 50, 51, 52, 60, 70,
                                                71, 72, 80, 81, 99, 252, 253, 254, 258}
        assert (inst[np.isin(cls, MOVABLE)] > 0).all() and (inst[~np.isin(cls, MOVABLE)] == 0
                                                            ).all()
        rays = np.load(seq / "rays" / f"{i:06d}.npz")
        assert rays["pixel_state"].shape == (64, 2048)
        assert (rays["pixel_state"] == 0).sum() == len(pts)
    assert (out / "pictures" / "scene_top.png").stat().st_size > 10_000
    assert (out / "pictures" / "range_image.png").stat().st_size > 10_000


def test_labels_agree_with_the_scene_boxes(run):
    out, _ = run
    seq = out / "sequences" / "00"
    scene = json.loads((out / "scene.json").read_text())
    npz = np.load(out / "scene.npz")
    poses = npz["lidar_poses"]
    for i in (0, 3):
        pts, _, _ = read_bin(seq / "velodyne" / f"{i:06d}.bin")
        cls, inst = read_semantic_label(seq / "labels" / f"{i:06d}.label")
        world = pts.astype(np.float64) @ poses[i][:3, :3].T + poses[i][:3, 3]
        for obj in scene["objects"]:
            box = npz["boxes"][i, obj["index"]]
            inner = points_in_box(world, box, grow=-0.08) & (world[:, 2] > box[2] - box[5] + 0.12)
            assert np.isin(cls[inner], MOVABLE).all() and (inst[inner] == obj["instance"]).all()
            own = inst == obj["instance"]
            assert points_in_box(world[own], box, grow=0.15).all()
            want = obj["moving_class"] if npz["moving"][i, obj["index"]] else obj[
                "semantic_class"]
            assert (cls[own] == want).all()


def test_kitti_object_frames(run):
    out, summary = run
    obj = out / "kitti_object" / "training"
    n = 0
    for i in range(4):
        pts, _, _ = read_bin(obj / "velodyne" / f"{i:06d}.bin")
        cal = read_object_calib(obj / "calib" / f"{i:06d}.txt")
        labels = read_object_labels(obj / "label_2" / f"{i:06d}.txt")
        cls, _ = read_semantic_label(out / "sequences" / "00" / "labels" / f"{i:06d}.label")
        for lab in labels:
            box = label_to_box(lab, cal)
            inner = points_in_box(pts.astype(np.float64), box, grow=-0.1) & (
                pts[:, 2] > box[2] - box[5] + 0.15)
            assert np.isin(cls[inner], MOVABLE).all()
            assert 0 <= lab.bbox[0] < lab.bbox[2] <= 1242 and 0 <= lab.bbox[1] < lab.bbox[3] <= 375
        n += len(labels)
    assert n == summary.object_labels and n >= 8


def test_poses_stitch_consecutive_scans(run):
    out, _ = run
    seq = out / "sequences" / "00"
    poses = _lidar_poses(seq)
    for i in range(3):
        a, _, _ = read_bin(seq / "velodyne" / f"{i:06d}.bin")
        b, _, _ = read_bin(seq / "velodyne" / f"{i + 1:06d}.bin")
        a = a[a[:, 2] > -1.2].astype(np.float64)  # above the ground
        b = b[b[:, 2] > -1.2].astype(np.float64)
        aw = a @ poses[i][:3, :3].T + poses[i][:3, 3]
        bw = b @ poses[i + 1][:3, :3].T + poses[i + 1][:3, 3]
        posed = np.median(cKDTree(aw).query(bw)[0])
        unposed = np.median(cKDTree(a).query(b)[0])
        assert posed < 0.06 and posed < 0.6 * unposed, (posed, unposed)


def test_same_seed_same_bytes_and_pose_noise(tmp_path):
    kw = dict(sensor=SMALL64, progress=False, pictures=False)
    simulate("street", 2, 7, tmp_path / "a", **kw)
    simulate("street", 2, 7, tmp_path / "b", **kw)
    simulate("street", 2, 7, tmp_path / "c", pose_noise=(0.1, 0.5), **kw)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*")
                   if p.is_file())
    assert len(files) >= 14
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    assert (tmp_path / "a" / "sequences/00/velodyne/000001.bin").read_bytes() == (
        tmp_path / "c" / "sequences/00/velodyne/000001.bin").read_bytes()
    exact = _lidar_poses(tmp_path / "a" / "sequences" / "00")
    noisy = _lidar_poses(tmp_path / "c" / "sequences" / "00")
    assert np.allclose(noisy[0], exact[0])
    shift = np.linalg.norm(noisy[1][:3, 3] - exact[1][:3, 3])
    assert 0.01 < shift < 0.6
    scene = json.loads((tmp_path / "c" / "scene.json").read_text())
    assert scene["pose_noise"]["translation"] == 0.1
    np.testing.assert_allclose(np.load(tmp_path / "c" / "scene.npz")["lidar_poses"], exact,
                               atol=1e-8)


def test_32_beam_sensor_and_refusals(tmp_path):
    small32 = SensorModel(HDL32E.name, HDL32E.elevations_deg, cols=512,
                          max_range=HDL32E.max_range)
    s = simulate("parking-lot", 1, 0, tmp_path / "h32", sensor=small32, progress=False,
                 pictures=False, kitti_object=False, save_rays=False)
    rays = tmp_path / "h32" / "sequences" / "00" / "rays"
    assert s.sensor == "hdl32e" and not any(rays.iterdir())
    with pytest.raises(ValueError, match="not empty"):
        simulate("parking-lot", 1, 0, tmp_path / "h32", progress=False)
    with pytest.raises(ValueError, match="unknown scene"):
        simulate("moon", 1, 0, tmp_path / "x", progress=False)
    with pytest.raises(ValueError, match="scans"):
        simulate("street", 0, 0, tmp_path / "x", progress=False)


def test_pose_noise_parsing():
    assert PoseNoise.parse(None).is_zero
    assert PoseNoise.parse("0.05,0.2") == PoseNoise(0.05, 0.2)
    assert PoseNoise.parse(0.1) == PoseNoise(0.1)
    assert PoseNoise.parse((0.0, 0.0, 0.01, 0.02)).drift_rotation_deg == 0.02
    with pytest.raises(ValueError):
        PoseNoise.parse("a,b")
    with pytest.raises(ValueError):
        PoseNoise(-1.0)
