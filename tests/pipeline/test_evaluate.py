"""`dynmap evaluate` end to end, checked against an independent IoU computation."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import dynmap.cli.evaluate  # noqa: F401  (registers the command)
from dynmap.backprojection import KnnBackProjection, knn_back_project_reference
from dynmap.cli.app import app
from dynmap.io.kitti import read_bin, read_object_calib, read_object_labels, read_semantic_label
from dynmap.model.checkpoint import load_checkpoint
from dynmap.projection import project_scan, rings_from_scan_order
from dynmap.segments import SegmentSmoothing, smooth_probabilities
from dynmap.sensors import VLP16


def _independent_iou(model_path, files, labels_of, camera: bool, segments: bool = True):
    """Project, normalise, run the net (its p averaged over the scan's segments and
    back-projected by kNN with ``segments``, as evaluate does by default;
    tests/test_segments.py and tests/test_backprojection.py check those steps) and
    count TP/FP/FN with plain masks; also returns every scan's points, labels, p and which
    points have a pixel."""
    net, meta = load_checkpoint(model_path)
    mean = np.array(meta["means"], dtype=np.float32)[:, None, None]
    std = np.array(meta["stds"], dtype=np.float32)[:, None, None]
    tp = fp = fn = tn = 0
    scans = []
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
        if segments:  # the whole image is segmented; pixels outside the window do not vote
            first, last = (384, 640) if camera else (0, 1024)
            full = np.full(ri.shape, np.nan, dtype=np.float32)
            full[:, first:last] = prob[:, : last - first]
            # then every point the mean of its nearest pixels (tests/test_backprojection.py)
            p[inside] = knn_back_project_reference(
                smooth_probabilities(full, ri, VLP16.mount_height), ri, pts)[inside]
        else:
            p[inside] = prob[row[inside], col[inside]]
        dyn = p > 0.5
        keep = lab != 2
        tp += int((dyn & (lab == 1) & keep).sum())
        fp += int((dyn & (lab == 0) & keep).sum())
        fn += int((~dyn & (lab == 1) & keep).sum())
        tn += int((~dyn & (lab == 0) & keep).sum())
        scans.append({"points": pts, "labels": lab, "p": p, "inside": inside})
    return {"iou_static": tn / (tn + fn + fp), "iou_dynamic": tp / (tp + fp + fn),
            "cm": [[tn, fp], [fn, tp]], "scans": scans}


def test_evaluate_semantickitti_full_view(tiny_model, tiny_seq, tmp_path):
    out = tmp_path / "ev"
    r = CliRunner().invoke(app, ["evaluate", "--model", str(tiny_model), "--data",
                                 str(tiny_seq), "--out", str(out), "--no-progress",
                                 "--threads", "1"])
    assert r.exit_code == 0, r.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["view"] == "full" and m["scans"] == 4 and m["backend"] == "torch"
    assert m["segments"] is True
    assert m["post_processing"] == {
        "segments": dataclasses.asdict(SegmentSmoothing()),
        "knn": dataclasses.asdict(KnnBackProjection())}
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
    # --no-segments: the network's p pixel by pixel
    r = CliRunner().invoke(app, ["evaluate", "--model", str(tiny_model), "--data",
                                 str(tiny_seq), "--out", str(tmp_path / "raw"), "--no-progress",
                                 "--threads", "1", "--no-segments"])
    assert r.exit_code == 0, r.output
    raw = json.loads((tmp_path / "raw" / "metrics.json").read_text())
    assert raw["segments"] is False
    assert raw["post_processing"] == {"segments": None, "knn": None}
    assert raw["confusion_matrix"] == _independent_iou(tiny_model, files, labels_of, camera=False,
                                                       segments=False)["cm"]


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


# ----------------------------------------------------------------------------- breakdowns


def _plain_confusion(scans, select):
    """[[TN, FP], [FN, TP]] of the labelled points where ``select(scan)`` (no pixel: static)."""
    cm = np.zeros((2, 2), int)
    for s in scans:
        sel = select(s) & (s["labels"] != 2)
        dyn = s["p"] > 0.5
        for t in (0, 1):
            for q in (0, 1):
                cm[t, q] += int((sel & (s["labels"] == t) & (dyn == q)).sum())
    return cm.tolist()


def _plain_bands(scans, edges=(0, 10, 20, 40, np.inf)):
    """Confusion per distance band with plain masks."""
    def band(lo, hi):
        def select(s):
            r = np.linalg.norm(s["points"].astype(np.float64), axis=1)
            return (r >= lo) & (r < hi)
        return select
    return [_plain_confusion(scans, band(lo, hi))
            for lo, hi in zip(edges[:-1], edges[1:], strict=True)]


def _plain_sectors(scans):
    """Confusion per azimuth sector (front, left, back, right) with plain masks."""
    def sector(lo):
        def select(s):
            az = np.degrees(np.arctan2(s["points"][:, 1].astype(np.float64),
                                       s["points"][:, 0].astype(np.float64)))
            return ((az >= 135) | (az < -135)) if lo == 135.0 else (az >= lo) & (az < lo + 90)
        return select
    return [_plain_confusion(scans, sector(lo)) for lo in (-45.0, 45.0, 135.0, -135.0)]


def _plain_ece(scans, bins=15):
    """Textbook ECE over labelled points with a pixel; and its tolerance: p agrees with the
    pipeline's to float32 rounding, so a point within 1e-5 of a bin edge may sit in the
    neighbouring bin, which moves the ECE by at most 2 / N."""
    lab = np.concatenate([s["labels"][s["inside"]] for s in scans])
    p = np.concatenate([s["p"][s["inside"]] for s in scans])
    p, lab = p[lab != 2], lab[lab != 2]
    edges = np.linspace(0, 1, bins + 1)
    ece = 0.0
    for b in range(bins):
        sel = (p >= edges[b]) & ((p < edges[b + 1]) if b < bins - 1 else (p <= 1))
        if sel.any():
            ece += sel.sum() / len(p) * abs(p[sel].mean() - lab[sel].mean())
    near = int((np.abs(p[:, None] - edges[None, 1:-1]) < 1e-5).sum())
    return ece, 1e-5 + 2 * near / len(p), len(p)


def test_evaluate_breakdowns_match_plain_computation(tiny_model, tiny_seq, tmp_path):
    from dynmap.model.samples import png_size
    from dynmap.pipeline.evaluate import evaluate_dataset

    out = tmp_path / "ev"
    ev = evaluate_dataset(tiny_model, tiny_seq, out, threads=1, progress=False)
    files = sorted((tiny_seq / "velodyne").glob("*.bin"))
    classes = {}

    def labels_of(scan, pts):
        raw = np.fromfile(scan, dtype="<f4").reshape(-1, 4)
        cls, _ = read_semantic_label(tiny_seq / "labels" / f"{scan.stem}.label", len(raw))
        classes[scan.stem] = cls[np.isfinite(raw).all(1)]
        return np.where(np.isin(classes[scan.stem], [10, 30]), 1, 0)

    ref = _independent_iou(tiny_model, files, labels_of, camera=False)
    assert [[[b.tn, b.fp], [b.fn, b.tp]] for b in ev.per_band] == _plain_bands(ref["scans"])
    assert [[[r.tn, r.fp], [r.fn, r.tp]] for r in ev.per_sector] == _plain_sectors(ref["scans"])
    ece, tol, n = _plain_ece(ref["scans"])
    assert ev.calibration.points == n
    assert ev.calibration.ece == pytest.approx(ece, abs=tol)
    # per type: the tiny world's cars (10) and pedestrians (30)
    cls = np.concatenate([classes[f.stem] for f in files])
    dyn = np.concatenate([s["p"] > 0.5 for s in ref["scans"]])
    rows = {r.name: r for r in ev.per_type}
    assert set(rows) == {"car", "person"}
    for name, cid in (("car", 10), ("person", 30)):
        assert (rows[name].points, rows[name].found) == ((cls == cid).sum(),
                                                        (dyn & (cls == cid)).sum())
    groups = {r.name: r for r in ev.per_class}
    assert groups["vehicle"].points == rows["car"].points and groups["cyclist"].points == 0
    # every scan has one car and one pedestrian instance (id 1 for all of them)
    assert len(ev.objects) == 2 * len(files)
    assert {r.name for r in ev.static_classes} == {"road", "building"}
    assert sum(r.points for r in ev.static_classes) == ev.confusion_matrix[0][0] + \
        ev.confusion_matrix[0][1]
    # files: metrics.json is the returned model, pictures and report beside it
    m = json.loads((out / "metrics.json").read_text())
    assert m == ev.model_dump(mode="json")
    assert m["definitions"]["calibration"].startswith("over labelled points")
    assert len(ev.figures) == 3 and all((out / f).exists() for f in ev.figures)
    assert png_size(out / "reliability.png")[0] > 600
    assert png_size(out / "thresholds.png")[0] > 600
    assert ev.thresholds.at(0.5) == (ev.iou_static, ev.iou_dynamic)
    report = (out / "report.md").read_text()
    assert ev.interval.scans == ev.scans
    assert ev.interval.iou_dynamic[0] <= ev.iou_dynamic <= ev.interval.iou_dynamic[1]
    for heading in ("Per frame", "Per class", "Per distance band", "Per azimuth sector",
                    "Calibration", "ECE",
                    "IoU by decision threshold", "dynamic 95 % (scans)"):
        assert heading in report


def test_evaluate_kitti_camera_figure_and_objects(tiny_model, tiny_kitti, tmp_path):
    """With image_2/ the Fig. 1 picture gets the camera rows; boxes give types and objects."""

    import matplotlib.pyplot as plt

    from dynmap.model.labels import KITTI_IMAGE_SIZE, in_box, kitti_point_labels, velo_to_rect
    from dynmap.model.samples import png_size
    from dynmap.pipeline.evaluate import evaluate_dataset

    data = tmp_path / "training"
    shutil.copytree(tiny_kitti, data)
    (data / "image_2").mkdir()
    w, h = KITTI_IMAGE_SIZE
    for f in sorted((data / "velodyne").glob("*.bin")):
        plt.imsave(data / "image_2" / f"{f.stem}.png", np.full((h, w, 3), 0.5))
    plain = evaluate_dataset(tiny_model, tiny_kitti, tmp_path / "a", figures=1, threads=1,
                             progress=False)
    seen = evaluate_dataset(tiny_model, data, tmp_path / "b", figures=1, threads=1,
                            progress=False)
    assert seen.confusion_matrix == plain.confusion_matrix  # same labels: same image size
    fig_plain = png_size(tmp_path / "a" / plain.figures[0])
    fig_seen = png_size(tmp_path / "b" / seen.figures[0])
    assert fig_seen[1] > fig_plain[1] + 200  # the camera rows
    assert {r.name for r in seen.per_type} <= {"Car", "Pedestrian"}
    (tn, fp), (fn, tp) = seen.confusion_matrix
    assert sum(r.points for r in seen.per_type) == fn + tp  # every dynamic point in a box
    assert sum(o.points for o in seen.objects) == fn + tp
    assert seen.static_classes is None
    labelled_boxes = 0
    for f in sorted((data / "velodyne").glob("*.bin")):
        pts, _, _ = read_bin(f)
        objs = read_object_labels(data / "label_2" / f"{f.stem}.txt")
        calib = read_object_calib(data / "calib" / f"{f.stem}.txt")
        lab = kitti_point_labels(pts, objs, calib)
        rect = velo_to_rect(pts, calib)
        labelled_boxes += sum(bool((in_box(rect, o) & (lab == 1)).any()) for o in objs)
    assert 0 < len(seen.objects) <= labelled_boxes


def test_evaluate_several_datasets(tiny_model, tiny_seq, tiny_kitti, tmp_path):
    from dynmap.pipeline.evaluate import EvaluationSet

    out = tmp_path / "ev"
    r = CliRunner().invoke(app, ["evaluate", "--model", str(tiny_model), "--data",
                                 str(tiny_seq), "--data", str(tiny_kitti), "--out", str(out),
                                 "--no-progress", "--threads", "1", "--figures", "0",
                                 "--threshold", "0.3"])
    assert r.exit_code == 0, r.output
    assert "all (pooled)" in r.output and "per distance band" in r.output
    res = EvaluationSet.model_validate_json((out / "metrics.json").read_text())
    assert list(res.datasets) == ["00", tiny_kitti.parent.name]  # …/NAME/training
    one = {n: json.loads((out / n / "metrics.json").read_text()) for n in res.datasets}
    assert [e.view for e in res.datasets.values()] == ["full", "camera"]
    total = np.sum([m["confusion_matrix"] for m in one.values()], axis=0)
    p = res.pooled.pooled
    assert [[p.tn, p.fp], [p.fn, p.tp]] == total.tolist()
    assert res.pooled.calibration.points == sum(m["calibration"]["points"]
                                                for m in one.values())
    assert sum(b.points for b in res.pooled.per_band) == total.sum()
    assert (out / "report.md").exists() and (out / "reliability.png").exists()
    assert (out / "thresholds.png").exists()
    assert all(e.threshold == 0.3 for e in res.datasets.values())
    assert res.pooled.thresholds.at(0.3) == (p.iou_static, p.iou_dynamic)
    assert all(m["figures"] == [] for m in one.values())


@pytest.mark.realdata
def test_evaluate_shipped_model_on_real_frames(kitti_object_dir, semantickitti_seq, tmp_path):
    """The shipped model on the real samples: every count adds up to the pooled one."""
    from dynmap.pipeline.evaluate import evaluate_datasets

    res = evaluate_datasets("light", {"kitti": kitti_object_dir, "sk": semantickitti_seq},
                            tmp_path / "ev", threads=1, figures=1, progress=False)
    for name, ev in res.datasets.items():
        (tn, fp), (fn, tp) = ev.confusion_matrix
        assert sum(r.points for r in ev.per_type) == fn + tp
        assert sum(r.points for r in ev.per_class) == fn + tp
        assert sum(b.points for b in ev.per_band) == ev.points_evaluated
        assert sum(r.points for r in ev.per_sector) == ev.points_evaluated
        assert ev.calibration.points == ev.points_evaluated - ev.points_without_pixel
        assert 0 <= ev.calibration.ece <= 1
        assert len(ev.figures) == 1 and (tmp_path / "ev" / name / ev.figures[0]).exists()
    kitti, sk = res.datasets["kitti"], res.datasets["sk"]
    assert kitti.static_classes is None
    assert sum(r.points for r in sk.static_classes) == sum(sk.confusion_matrix[0])
    # SemanticKITTI objects: distinct (instance, class) of movable labelled points
    from dynmap.classes import SEMANTICKITTI_MOVABLE

    expected = 0
    for f in sorted((semantickitti_seq / "labels").glob("*.label")):
        cls, inst = read_semantic_label(f)
        mov = np.isin(cls, list(SEMANTICKITTI_MOVABLE)) & (inst > 0)
        expected += len(set(zip(cls[mov].tolist(), inst[mov].tolist(), strict=True)))
    assert len(sk.objects) == expected


def test_dataset_names():
    from dynmap.pipeline.evaluate import _unique_names, dataset_name

    assert dataset_name("x/kitti_object/training") == "kitti_object"
    assert dataset_name("x/semantickitti/sequences/00") == "semantickitti-00"
    assert dataset_name("x/scans") == "scans"
    assert list(_unique_names(["a/training", "b/a/training", "c/a"])) == ["a", "a-2", "a-3"]


def test_evaluate_frame_list_takes_only_the_listed_frames(tiny_model, tiny_kitti, tmp_path):
    from dynmap.pipeline.evaluate import evaluate_dataset

    full = evaluate_dataset(tiny_model, tiny_kitti, tmp_path / "all", figures=0, threads=1,
                            progress=False)
    listed = tmp_path / "heldout.txt"
    listed.write_text("000002\n0\n")  # any order; short ids are zero-padded
    out = tmp_path / "two"
    r = CliRunner().invoke(app, ["evaluate", "--model", str(tiny_model), "--data",
                                 str(tiny_kitti), "--frames", str(listed), "--out", str(out),
                                 "--no-progress", "--threads", "1", "--figures", "0"])
    assert r.exit_code == 0, r.output
    two = json.loads((out / "metrics.json").read_text())
    assert two["scans"] == 2 and two["frames"] == str(listed)
    assert [s["frame_id"] for s in two["per_scan"]] == ["000000", "000002"]
    by_id = {s.frame_id: s for s in full.per_scan}
    assert two["per_scan"] == [by_id[f].model_dump(mode="json") for f in ("000000", "000002")]
    cm = np.sum([[[s.tn, s.fp], [s.fn, s.tp]] for s in (by_id["000000"], by_id["000002"])], 0)
    assert two["confusion_matrix"] == cm.tolist()


def test_evaluate_frame_list_errors(tiny_model, tiny_kitti, tiny_seq, tmp_path):
    from dynmap.errors import DataError
    from dynmap.pipeline.evaluate import evaluate_dataset

    missing = tmp_path / "missing.txt"
    missing.write_text("000001\n000099\n")
    with pytest.raises(DataError, match=r"missing\.txt.*not in"):
        evaluate_dataset(tiny_model, tiny_kitti, tmp_path / "a", frames=missing, progress=False)
    unlabelled = tmp_path / "unlabelled"
    shutil.copytree(tiny_kitti, unlabelled)
    (unlabelled / "label_2" / "000001.txt").unlink()
    listed = tmp_path / "listed.txt"
    listed.write_text("000000\n000001\n")
    with pytest.raises(DataError, match=r"listed\.txt.*1 listed frames have no labels"):
        evaluate_dataset(tiny_model, unlabelled, tmp_path / "b", frames=listed,
                         progress=False)
    r = CliRunner().invoke(app, ["evaluate", "--model", str(tiny_model), "--data",
                                 str(tiny_kitti), "--data", str(tiny_seq), "--frames",
                                 str(listed), "--out", str(tmp_path / "c")])
    assert r.exit_code == 1 and "one --data" in r.output
    assert not (tmp_path / "c").exists()


def test_evaluate_folds_pools_each_fold_model_on_its_frames(tiny_model, tiny_model_noint,
                                                            tiny_kitti, tmp_path):
    import yaml

    from dynmap.pipeline.evaluate import (
        PER_FOLD,
        EvaluationSet,
        evaluate_dataset,
        evaluate_folds,
    )

    (tmp_path / "a.txt").write_text("000001\n")
    (tmp_path / "b.txt").write_text("000000\n000002\n")
    folds = {"fold-0": (tiny_model, tiny_kitti, tmp_path / "a.txt"),
             "fold-1": (tiny_model_noint, tiny_kitti, tmp_path / "b.txt")}
    res = evaluate_folds(folds, tmp_path / "cv", figures=0, threads=1, progress=False)
    assert res.model == PER_FOLD
    assert [e.scans for e in res.datasets.values()] == [1, 2]
    assert res.datasets["fold-1"].channels == ["rangediff", "height"]  # its own model
    for name, (model, data, frames) in folds.items():  # each fold = that model on its list
        alone = evaluate_dataset(model, data, tmp_path / f"alone-{name}", frames=frames,
                                 figures=0, threads=1, progress=False)
        assert res.datasets[name].confusion_matrix == alone.confusion_matrix
    total = np.sum([e.confusion_matrix for e in res.datasets.values()], axis=0)
    p = res.pooled.pooled
    assert [[p.tn, p.fp], [p.fn, p.tp]] == total.tolist()
    saved = EvaluationSet.model_validate_json((tmp_path / "cv" / "metrics.json").read_text())
    assert saved.model == PER_FOLD and list(saved.datasets) == ["fold-0", "fold-1"]
    cfg = yaml.safe_load((tmp_path / "cv" / "config.yaml").read_text())
    assert cfg["folds"]["fold-1"] == {"model": str(tiny_model_noint),
                                      "frames": str(tmp_path / "b.txt")}
    with pytest.raises(ValueError, match="no folds"):
        evaluate_folds({}, tmp_path / "none")
