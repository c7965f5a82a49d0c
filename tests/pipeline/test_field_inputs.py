"""`dynmap run` on data as it comes from the field: a ROS bag, a folder of PCDs without
poses (KISS-ICP), a 32-beam sensor; and the exports users load elsewhere."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from dynmap.cli import app
from dynmap.io.readers import open_dataset
from dynmap.projection import rings_from_scan_order
from dynmap.sensors import HDL32E

runner = CliRunner()


def invoke(*args):
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result.output


@pytest.fixture(scope="module")
def sim32(tmp_path_factory):
    """Six scans of the parking lot seen by a 32-beam HDL-32E."""
    from dynmap.pipeline.simulate import simulate

    out = tmp_path_factory.mktemp("sim32")
    simulate("parking-lot", 6, 3, out, sensor="hdl32e", kitti_object=False, pictures=False,
             progress=False, save_rays=False)
    return out / "sequences" / "00"


def test_run_on_a_32_beam_sequence(sim32, tmp_path):
    out = tmp_path / "run32"
    invoke("run", "--data", sim32, "--sensor", "hdl32e", "--out", out, "--no-progress",
           "--export", "labels,pcd")
    m = json.loads((out / "metrics.json").read_text())
    assert m["scans"] == 6 and m["network_iou"] is not None
    assert m["methods"]["dynmap"]["dynamic_cells_removed"] > 0
    from dynmap.io.kitti import read_semantic_label
    from dynmap.io.pointcloud import read_pcd

    frame = open_dataset(sim32)[0]
    classes, _ = read_semantic_label(out / "labels" / "000000.label")
    assert classes.shape == (frame.num_points,)
    fields, _ = read_pcd(out / "pcd" / "000000.pcd")
    assert set(fields) >= {"x", "y", "z", "intensity", "p_dynamic"}
    assert len(fields["p_dynamic"]) == frame.num_points


def test_run_on_a_ros_bag_with_odometry(sim32, tmp_path):
    from dynmap.io.rosbag import write_rosbag

    frames = list(open_dataset(sim32))[:4]
    scans = [{"points": f.points, "intensity": f.intensity, "pose": f.pose,
              "ring": rings_from_scan_order(f.points, HDL32E), "timestamp": 0.1 * i}
             for i, f in enumerate(frames)]
    bag = write_rosbag(tmp_path / "drive.bag", scans, topic="/velodyne_points",
                       odometry_topic="/odom")
    out = tmp_path / "runbag"
    invoke("run", "--data", bag, "--format", "rosbag", "--topic", "/velodyne_points", "--out",
           out, "--no-progress")
    m = json.loads((out / "metrics.json").read_text())
    assert m["scans"] == 4 and m["labelled_scans"] == 0  # bags carry no labels
    assert (out / "static_map.ply").exists() and m["exports"]["ply"]["points"] > 1000
    cfg = (out / "config.yaml").read_text()
    assert "topic: /velodyne_points" in cfg


def test_run_on_pcds_without_poses_with_kiss_icp(sim32, tmp_path):
    from dynmap.io.kitti import read_poses
    from dynmap.io.pointcloud import write_pcd
    from dynmap.odometry import trajectory_drift

    folder = tmp_path / "pcds"
    frames = list(open_dataset(sim32))
    for f in frames:
        write_pcd(folder / f"{f.frame_id}.pcd", f.points, {"intensity": f.intensity})
    out = tmp_path / "runpcd"
    result = runner.invoke(app, ["run", "--data", str(folder), "--out", str(out),
                                 "--sensor", "hdl32e", "--no-progress"])
    assert result.exit_code == 1 and "no pose" in result.output  # without --poses kiss-icp
    invoke("run", "--data", folder, "--out", out, "--sensor", "hdl32e", "--poses", "kiss-icp",
           "--no-progress")
    est = read_poses(out / "poses_kiss_icp.txt")
    truth = np.stack([f.pose for f in frames])
    truth = np.linalg.inv(truth[0]) @ truth
    drift = trajectory_drift(est, truth)
    assert drift["final_position_error_m"] < 0.3, drift
    assert json.loads((out / "metrics.json").read_text())["scans"] == len(frames)


def test_dmb_export_is_read_by_the_dmb_reader(sim32, tmp_path):
    from dynmap.io.export import write_dmb_sequence
    from dynmap.io.pointcloud import read_pcd

    dmb = tmp_path / "dmb"
    write_dmb_sequence(dmb, list(open_dataset(sim32))[:3])
    out = tmp_path / "rundmb"
    invoke("map", "--data", dmb, "--format", "dmb", "--all-static", "--sensor", "hdl32e",
           "--out", out, "--export", "dmb", "--no-progress")
    m = json.loads((out / "metrics.json").read_text())
    info = m["dmb_outputs"]["files"]["all-static"]
    assert m["dmb_outputs"]["folder"] == str(dmb)  # beside gt_cloud.pcd, where the benchmark looks
    fields, _ = read_pcd(dmb / info["path"])
    assert info["path"] == "dynmap-all-static_output.pcd"
    assert len(fields["x"]) == info["points"] > 1000
