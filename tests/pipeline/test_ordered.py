"""``--ordered auto|yes|no`` in every command that projects scans: ``auto`` checks the beams
recovered from a scan's point order and takes the unordered projection where they fail (a
scan cropped to the camera's view), saying so once per run."""

from __future__ import annotations

import logging
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

import tiny_lidar
from dynmap.cli import app
from dynmap.io.frame import Frame
from dynmap.io.kitti import read_bin, write_bin
from dynmap.pipeline.beams import BeamOrder
from dynmap.pipeline.evaluate import evaluate_dataset
from dynmap.projection import rings_from_scan_order
from dynmap.sensors import HDL64E, VLP16

runner = CliRunner()


def _crop_in_place(folder, half_angle_deg=45.0):
    """Keep the points of every ``.bin`` in ``folder`` within ±half_angle of +x (a camera
    crop, in the scan's own order), and their SemanticKITTI labels beside it."""
    for scan in sorted(folder.glob("*.bin")):
        pts, inten, _ = read_bin(scan)
        keep = np.abs(np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))) < half_angle_deg
        write_bin(scan, pts[keep], inten[keep])
        label = folder.parent / "labels" / f"{scan.stem}.label"
        if label.exists():
            raw = np.fromfile(label, dtype="<u4")
            raw[keep].tofile(label)


@pytest.fixture(scope="module")
def cropped_seq(tmp_path_factory):
    """A SemanticKITTI sequence of 3 VLP-16 scans cropped to the forward 90 degrees."""
    seq = tiny_lidar.write_semantickitti(tmp_path_factory.mktemp("crop") / "00", 3, seed=6)
    _crop_in_place(seq / "velodyne")
    return seq


def test_beam_order_modes_and_one_warning(cropped_seq, caplog):
    from dynmap.io.readers import open_dataset

    reader = open_dataset(cropped_seq, sensor=VLP16)
    frames = [reader[i] for i in range(len(reader))]
    assert len(np.unique(rings_from_scan_order(frames[0].points, VLP16))) == 1  # one "beam"
    auto = BeamOrder("auto", True, VLP16)
    with caplog.at_level(logging.WARNING, logger="dynmap"):
        assert all(auto.rings(f) is None for f in frames)
    assert auto.fallbacks == 3
    warned = [r for r in caplog.records if "unordered projection" in r.getMessage()]
    assert len(warned) == 1 and str(frames[0].source) in warned[0].getMessage()
    assert BeamOrder("yes", True, VLP16).rings(frames[0]) is not None  # trusted as asked
    assert BeamOrder("no", True, VLP16).rings(frames[0]) is None
    assert BeamOrder("auto", False, VLP16).rings(frames[0]) is None  # not stored in order
    ring = np.zeros(frames[0].num_points, np.int16)
    with_ring = Frame(0, "x", frames[0].points, ring=ring)
    np.testing.assert_array_equal(auto.rings(with_ring), ring)  # a ring field is data
    with pytest.raises(ValueError, match="auto, yes or no"):
        BeamOrder("sometimes", True, VLP16)


def test_full_scans_keep_the_ordered_path(tiny_seq):
    from dynmap.io.readers import open_dataset

    frame = open_dataset(tiny_seq, sensor=VLP16)[1]
    auto = BeamOrder("auto", True, VLP16)
    np.testing.assert_array_equal(auto.rings(frame), rings_from_scan_order(frame.points, VLP16))
    assert auto.fallbacks == 0


def test_map_auto_on_cropped_scans_is_the_unordered_map(cropped_seq, tmp_path):
    def build(mode):
        out = tmp_path / mode
        result = runner.invoke(app, ["map", "--data", str(cropped_seq), "--oracle", "--out",
                                     str(out), "--sensor", "vlp16", "--ordered", mode,
                                     "--no-progress"])
        assert result.exit_code == 0, result.output
        return result.output, np.load(out / "maps" / "oracle.npz")

    text_auto, auto = build("auto")
    _, unordered = build("no")
    _, forced = build("yes")
    assert text_auto.count("unordered projection") == 1  # said once, not per scan
    for key in ("keys", "alpha", "beta"):
        if key in auto:
            np.testing.assert_array_equal(auto[key], unordered[key])
    differs = any(key in auto and (auto[key].shape != forced[key].shape
                                   or not np.array_equal(auto[key], forced[key]))
                  for key in auto.files)
    assert differs  # the one-row image of the point order is another map


def test_every_projecting_command_takes_ordered():
    for command in ("evaluate", "predict", "run", "map", "compare", "project", "train"):
        result = runner.invoke(app, [command, "--help"], env={"COLUMNS": "200"})
        assert "--ordered" in result.output, command


def test_predict_reports_the_fallbacks(cropped_seq, tiny_model, tmp_path):
    import json

    out = tmp_path / "p"
    result = runner.invoke(app, ["predict", "--model", str(tiny_model), "--data",
                                 str(cropped_seq), "--out", str(out), "--no-png",
                                 "--no-progress"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["unordered_fallback_scans"] == 3 and summary["ordered"]


# ----------------------------------------------------------------------------- real data


def _evaluate(data, out, ordered):
    return evaluate_dataset("light", data, out, ordered=ordered, figures=0, progress=False)


def test_evaluate_real_fovcrop_falls_back_to_the_unordered_projection(shared_data, tmp_path):
    data = shared_data / "kitti_object_fovcrop" / "training"
    if not data.exists():
        pytest.skip("kitti_object_fovcrop not present")
    auto = _evaluate(data, tmp_path / "auto", "auto")
    unordered = _evaluate(data, tmp_path / "no", "no")
    forced = _evaluate(data, tmp_path / "yes", "yes")
    assert auto.ordered_fallback_scans == auto.scans == 1
    assert auto.confusion_matrix == unordered.confusion_matrix
    assert auto.iou_dynamic == unordered.iou_dynamic
    assert forced.calibration.brier != auto.calibration.brier  # the one-row image


def test_evaluate_a_real_scan_cropped_here(kitti_object_dir, tmp_path):
    """Frame 000000 of the real KITTI object samples, cropped to the camera's forward view in
    its own point order: auto must give the unordered result; the full scan stays ordered."""
    data = tmp_path / "training"
    for sub in ("velodyne", "label_2", "calib"):
        (data / sub).mkdir(parents=True)
    shutil.copy(kitti_object_dir / "label_2" / "000000.txt", data / "label_2")
    shutil.copy(kitti_object_dir / "calib" / "000000.txt", data / "calib")
    shutil.copy(kitti_object_dir / "velodyne" / "000000.bin", data / "velodyne")
    full = _evaluate(data, tmp_path / "full", "auto")
    assert full.ordered_fallback_scans == 0
    assert full.confusion_matrix == _evaluate(data, tmp_path / "full-yes", "yes").confusion_matrix
    _crop_in_place(data / "velodyne", 45.0)
    pts = read_bin(data / "velodyne" / "000000.bin")[0]
    assert len(np.unique(rings_from_scan_order(pts, HDL64E))) < HDL64E.rows // 2
    auto = _evaluate(data, tmp_path / "auto", "auto")
    unordered = _evaluate(data, tmp_path / "no", "no")
    assert auto.ordered_fallback_scans == 1
    assert auto.confusion_matrix == unordered.confusion_matrix
    # forcing the point order makes another (one-row) image, hence other probabilities; the
    # thresholded counts alone may agree (frame 0's only dynamic object is missed by both)
    forced = _evaluate(data, tmp_path / "yes", "yes")
    assert forced.calibration.brier != auto.calibration.brier
