"""Scans without intensity (PCD without the field, the Dynamic Map Benchmark, bags) for a
model that takes intensity: refused with an error naming the scan and the channel, unless
``--missing-intensity zeros`` (then one loud warning per run); a shipped model without
intensity is offered where one is installed."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

import tiny_lidar
from dynmap.cli import app
from dynmap.errors import MissingChannelError
from dynmap.io.kitti import read_bin, write_poses
from dynmap.io.pointcloud import write_pcd
from dynmap.model import resolve
from dynmap.model.predictor import Predictor

runner = CliRunner()


@pytest.fixture(scope="module")
def pcd_folder(tiny_seq, tmp_path_factory):
    """The tiny sequence's scans as PCD files with x, y, z only, and identity poses."""
    folder = tmp_path_factory.mktemp("pcd")
    scans = sorted((tiny_seq / "velodyne").glob("*.bin"))
    for scan in scans:
        write_pcd(folder / f"{scan.stem}.pcd", read_bin(scan)[0])
    write_poses(folder / "poses.txt", np.repeat(np.eye(4)[None], len(scans), 0))
    return folder


def test_predict_refuses_and_names_the_scan_and_channel(pcd_folder, tiny_model, tmp_path):
    result = runner.invoke(app, ["predict", "--model", str(tiny_model), "--data",
                                 str(pcd_folder), "--out", str(tmp_path / "p"), "--sensor",
                                 "vlp16", "--no-png", "--no-progress"])
    assert result.exit_code == 1
    line = result.output.strip().splitlines()[-1]
    assert "000000.pcd" in line and "no intensity" in line and "intensity channel" in line
    assert "--missing-intensity zeros" in line
    assert "Traceback" not in result.output


def test_zeros_on_request_with_one_warning(pcd_folder, tiny_model, tmp_path):
    out = tmp_path / "p"
    result = runner.invoke(app, ["predict", "--model", str(tiny_model), "--data",
                                 str(pcd_folder), "--out", str(out), "--sensor", "vlp16",
                                 "--no-png", "--no-progress", "--missing-intensity", "zeros"])
    assert result.exit_code == 0, result.output
    assert result.output.count("has no intensity") == 1  # once per run, not per scan
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scans_without_intensity"] == summary["scans"] == 4


def test_map_refuses_before_building(pcd_folder, tiny_model, tmp_path):
    out = tmp_path / "m"
    result = runner.invoke(app, ["map", "--data", str(pcd_folder), "--model", str(tiny_model),
                                 "--out", str(out), "--sensor", "vlp16", "--no-progress"])
    assert result.exit_code == 1 and "no intensity" in result.output
    assert not (out / "maps").exists()
    ok = runner.invoke(app, ["map", "--data", str(pcd_folder), "--model", str(tiny_model),
                             "--out", str(tmp_path / "z"), "--sensor", "vlp16",
                             "--no-progress", "--missing-intensity", "zeros"])
    assert ok.exit_code == 0, ok.output
    assert "fed zeros" in ok.output


def test_models_without_intensity_are_offered(tiny_seq, tiny_config, tmp_path, monkeypatch):
    from dynmap.pipeline.train import train_run

    run = tmp_path / "noint"
    train_run(tiny_config(tiny_seq, channels=["rangediff", "height"], epochs=1), run,
              progress=False)
    monkeypatch.setitem(resolve.SHIPPED, "no-intensity", str(run / "best.pt"))
    offered = resolve.shipped_models_without("intensity")  # light-noint too, where installed
    assert "no-intensity" in offered and "light" not in offered
    pts = read_bin(sorted((tiny_seq / "velodyne").glob("*.bin"))[0])[0]
    predictor = Predictor("light")
    with pytest.raises(MissingChannelError, match="(?i)use a model without intensity "
                                                  r"\([^)]*no-intensity\)") as e:
        predictor.predict(pts, None)
    assert e.value.channel == "intensity"
    assert Predictor("no-intensity").check_inputs(None)  # that model needs none
    zeros = Predictor("light", missing_intensity="zeros")
    assert not zeros.check_inputs(None)
    assert zeros.predict(pts, None).p.shape == (len(pts),)


def test_dmb_scans_have_no_intensity(tmp_path, tiny_model):
    """The Dynamic Map Benchmark's intensity field holds labels (1 moving, 0 other): never
    read as intensity."""
    from dynmap.io.readers import DmbReader

    seq = tiny_lidar.write_semantickitti(tmp_path / "00", 1, seed=3)
    pts = read_bin(seq / "velodyne" / "000000.bin")[0]
    label = (np.arange(len(pts)) % 7 == 0).astype(np.float32)
    (tmp_path / "dmb" / "pcd").mkdir(parents=True)
    write_pcd(tmp_path / "dmb" / "pcd" / "000000.pcd", pts, {"intensity": label},
              viewpoint=(0, 0, 0, 1, 0, 0, 0))
    frame = DmbReader(tmp_path / "dmb")[0]
    assert frame.intensity is None
    np.testing.assert_array_equal(frame.moving, label.astype(np.uint8))
    with pytest.raises(MissingChannelError, match="000000.pcd"):
        Predictor(tiny_model).check_inputs(frame.intensity, frame.source)
