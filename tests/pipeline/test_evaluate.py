"""`dynmap evaluate` end to end, checked against an independent IoU computation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import dynmap.cli.evaluate  # noqa: F401  (registers the command)
from dynmap.cli.app import app
from dynmap.io.kitti import read_bin, read_object_calib, read_object_labels, read_semantic_label
from dynmap.model.checkpoint import load_checkpoint
from dynmap.projection import project_scan, rings_from_scan_order
from dynmap.sensors import VLP16


def _independent_iou(model_path, files, labels_of, camera: bool):
    """Project, normalise, run the net and count TP/FP/FN with plain masks."""
    net, meta = load_checkpoint(model_path)
    mean = np.array(meta["means"], dtype=np.float32)[:, None, None]
    std = np.array(meta["stds"], dtype=np.float32)[:, None, None]
    tp = fp = fn = tn = 0
    for scan in files:
        pts, inten, _ = read_bin(scan)
        lab = labels_of(scan, pts)
        ri = project_scan(pts, inten, VLP16, ring=rings_from_scan_order(pts, VLP16))
        x = (np.stack([ri.rangediff, ri.intensity]) - mean) / std
        if camera:  # forward 256 of 1024 columns, as KITTI's 512 of 2048
            x = x[:, :, 384:640]
        with torch.no_grad():
            logits = net(torch.from_numpy(np.ascontiguousarray(x[None], dtype=np.float32)))
            prob = torch.softmax(logits, 1)[0, 1].numpy()
        row, col = np.divmod(ri.point_pixel, 1024)
        if camera:
            inside = (ri.point_pixel >= 0) & (col >= 384) & (col < 640)
            col = col - 384
        else:
            inside = ri.point_pixel >= 0
        p = np.zeros(len(pts))
        p[inside] = prob[row[inside], col[inside]]
        dyn = p > 0.5
        keep = lab != 2
        tp += int((dyn & (lab == 1) & keep).sum())
        fp += int((dyn & (lab == 0) & keep).sum())
        fn += int((~dyn & (lab == 1) & keep).sum())
        tn += int((~dyn & (lab == 0) & keep).sum())
    return {"iou_static": tn / (tn + fn + fp), "iou_dynamic": tp / (tp + fp + fn),
            "cm": [[tn, fp], [fn, tp]]}


def test_evaluate_semantickitti_full_view(tiny_model, tiny_seq, tmp_path):
    out = tmp_path / "ev"
    r = CliRunner().invoke(app, ["evaluate", "--model", str(tiny_model), "--data",
                                 str(tiny_seq), "--out", str(out), "--no-progress",
                                 "--threads", "1"])
    assert r.exit_code == 0, r.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["view"] == "full" and m["scans"] == 4 and m["backend"] == "torch"
    files = sorted((tiny_seq / "velodyne").glob("*.bin"))

    def labels_of(scan, pts):
        raw = np.fromfile(scan, dtype="<f4").reshape(-1, 4)
        cls, _ = read_semantic_label(tiny_seq / "labels" / f"{scan.stem}.label", len(raw))
        cls = cls[np.isfinite(raw).all(1)]
        return np.where(np.isin(cls, [10, 30]), 1, 0)

    ref = _independent_iou(tiny_model, files, labels_of, camera=False)
    assert m["confusion_matrix"] == ref["cm"]
    assert m["iou_static"] == pytest.approx(ref["iou_static"])
    assert m["iou_dynamic"] == pytest.approx(ref["iou_dynamic"])
    assert m["iou_mean"] == pytest.approx((ref["iou_static"] + ref["iou_dynamic"]) / 2)
    assert len(m["per_scan"]) == 4
    assert sum(s["tp"] for s in m["per_scan"]) == ref["cm"][1][1]
    assert (out / "config.yaml").exists()


def test_evaluate_kitti_object_camera_view(tiny_model, tiny_kitti, tmp_path):
    out = tmp_path / "ev"
    r = CliRunner().invoke(app, ["evaluate", "--model", str(tiny_model), "--data",
                                 str(tiny_kitti), "--out", str(out)])  # progress bar on
    assert r.exit_code == 0, r.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["view"] == "camera" and m["label_source"] == "boxes"
    from dynmap.model.labels import kitti_point_labels

    def labels_of(scan, pts):
        fid = scan.stem
        return kitti_point_labels(pts, read_object_labels(tiny_kitti / "label_2" / f"{fid}.txt"),
                                  read_object_calib(tiny_kitti / "calib" / f"{fid}.txt"))

    ref = _independent_iou(tiny_model, sorted((tiny_kitti / "velodyne").glob("*.bin")),
                           labels_of, camera=True)
    assert m["confusion_matrix"] == ref["cm"]
    assert m["iou_dynamic"] == pytest.approx(ref["iou_dynamic"])
    assert m["points_ignored"] > m["points_evaluated"]  # most of 360° is outside the camera
    assert m["points_without_pixel"] == 0


def test_evaluate_refuses_unlabelled_data(tiny_model, tmp_path):
    folder = tmp_path / "scans"
    folder.mkdir()
    (folder / "a.bin").write_bytes(np.zeros((10, 4), "<f4").tobytes())
    r = CliRunner().invoke(app, ["evaluate", "--model", str(tiny_model), "--data",
                                 str(folder), "--out", str(tmp_path / "o"), "--no-progress"])
    assert r.exit_code == 1 and "no labels" in r.output


@pytest.mark.realdata
def test_train_and_evaluate_on_real_kitti_frames(kitti_object_dir, tiny_config, tmp_path):
    """The learned half on real HDL-64E scans: ordered path, KITTI labels with each frame's
    own camera image size, camera view."""
    from dynmap.model.labels import kitti_point_labels
    from dynmap.model.samples import png_size
    from dynmap.pipeline.evaluate import evaluate_run
    from dynmap.pipeline.train import train_run

    cfg = tiny_config(kitti_object_dir, "kitti-object", epochs=1, augment=False)
    cfg = cfg.model_copy(update={"sensor": "hdl64e", "val_split": 0.0})
    train_run(cfg, tmp_path / "run", progress=False)
    m = evaluate_run(tmp_path / "run" / "best.pt", kitti_object_dir, tmp_path / "ev",
                     threads=1, progress=False)
    assert m["view"] == "camera" and m["ordered"] and m["scans"] == 4
    ignored = labelled = 0
    for scan in sorted((kitti_object_dir / "velodyne").glob("*.bin")):
        fid = scan.stem
        pts, _, _ = read_bin(scan)
        lab = kitti_point_labels(
            pts, read_object_labels(kitti_object_dir / "label_2" / f"{fid}.txt"),
            read_object_calib(kitti_object_dir / "calib" / f"{fid}.txt"),
            png_size(kitti_object_dir / "image_2" / f"{fid}.png"))
        ignored += int((lab == 2).sum())
        labelled += int((lab != 2).sum())
    assert m["points_ignored"] == ignored
    assert m["points_evaluated"] == labelled
    # the camera's field of view lies inside the forward 512 columns
    assert m["points_without_pixel"] < 0.001 * labelled
