"""scripts/cross_validate.py end to end on tiny data: folds, one training per fold on the
other folds' frames, every fold's model measured on its held-out frames, pooled, resumed."""

from __future__ import annotations

import json

import pytest
import yaml

from script_modules import load_script

TINY_RECIPE = ["--sensor", "vlp16", "--sim-scans", "2", "--val-scans", "1", "--epochs", "1",
               "--channels", "rangediff,height", "--set", "training.origin_shifts=0",
               "--set", "training.augment_per_image=1",
               "--set", "training.model_kwargs={widths: [8, 8, 16, 16]}"]


def test_folds_deal_every_frame_to_exactly_one_fold():
    script = load_script("cross_validate")
    ids = [f"{i:06d}" for i in (9, 3, 7, 1, 5)]
    folds = script.fold_ids(ids, 2)
    assert folds == [["000001", "000005", "000009"], ["000003", "000007"]]
    with pytest.raises(SystemExit, match="between 2 and"):
        script.fold_ids(ids, 6)
    with pytest.raises(SystemExit, match="between 2 and"):
        script.fold_ids(ids, 1)


def test_cross_validation_runs_end_to_end_and_resumes(tiny_kitti, tmp_path):
    script = load_script("cross_validate")
    out = tmp_path / "cv"
    argv = ["--out", str(out), "--kitti", str(tiny_kitti), "--folds", "2", "--threads", "1",
            "--name", "tiny", *TINY_RECIPE]
    assert script.main([*argv, "--fold", "1"]) == 0  # one fold alone: trained, not pooled
    assert (out / "fold-1" / "tiny" / "tiny.pt").exists()
    assert not (out / "fold-0" / "tiny").exists() and not (out / "summary.json").exists()
    assert script.main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert [f["frames"] for f in summary["folds"].values()] == [["000000", "000002"],
                                                                 ["000001"]]
    for k, fold in enumerate(summary["folds"].values()):
        d = out / f"fold-{k}"
        held = d.joinpath("heldout.txt").read_text().split()
        train = d.joinpath("train.txt").read_text().split()
        assert held == fold["frames"] and not set(held) & set(train)
        assert sorted(held + train) == ["000000", "000001", "000002"]
        cfg = yaml.safe_load((d / "tiny" / "config.yaml").read_text())
        assert cfg["train_list"] == str((d / "train.txt").resolve())  # trained on the rest
        assert cfg["mix"][-1]["data"] == str(out / "sim" / "train")  # one shared world
        assert not (d / "sim").exists()
        assert fold["heldout"]["scans"] == len(held)
    ev = json.loads((out / "heldout" / "metrics.json").read_text())
    assert ev["model"] == "one per fold"
    assert [e["frames"] for e in ev["datasets"].values()] == [
        str(out / "fold-0" / "heldout.txt"), str(out / "fold-1" / "heldout.txt")]
    assert [e["model"] for e in ev["datasets"].values()] == [
        str(out / f"fold-{k}" / "tiny" / "tiny.pt") for k in (0, 1)]
    assert summary["pooled"]["scans"] == 3
    assert summary["pooled"]["iou_static"] == ev["pooled"]["pooled"]["iou_static"]
    assert "**pooled**" in (out / "table.md").read_text()
    raw = json.loads((out / "heldout-network" / "metrics.json").read_text())
    assert all(d["segments"] is False for d in raw["datasets"].values())
    assert all(d["segments"] is True for d in ev["datasets"].values())
    assert summary["pooled_network"]["iou_dynamic"] == raw["pooled"]["pooled"]["iou_dynamic"]
    assert "network alone" in (out / "table.md").read_text()
    sweep = ev["pooled"]["thresholds"]
    at = dict(zip(sweep["thresholds"], sweep["iou_dynamic"], strict=True))
    assert summary["pooled"]["thresholds"]["iou_dynamic"]["0.3"] == at[0.3]
    assert summary["pooled"]["thresholds"]["iou_dynamic"]["0.5"] == \
        summary["pooled"]["iou_dynamic"]
    assert summary["pooled"]["thresholds"]["best_threshold"] == sweep["best_threshold"]
    assert "best threshold" in (out / "table.md").read_text()
    assert summary["pooled"]["interval_dynamic"] == ev["pooled"]["interval"]["iou_dynamic"]
    # a rerun trains nothing again
    weights = [(out / f"fold-{k}" / "tiny" / "tiny.pt").read_bytes() for k in (0, 1)]
    assert script.main(argv) == 0
    assert [(out / f"fold-{k}" / "tiny" / "tiny.pt").read_bytes() for k in (0, 1)] == weights
    # another split into the same folder is refused, as is a train list of one's own
    with pytest.raises(SystemExit, match="lists other frames"):
        script.main([*argv[:5], "3", *argv[6:]])
    with pytest.raises(SystemExit, match="train_list"):
        script.main([*argv, "--set", "train_list=x.txt"])
    with pytest.raises(SystemExit, match="--fold must be"):
        script.main([*argv, "--fold", "2"])
