"""scripts/train_shipped_model.py end to end on tiny data: simulate, train, export, evaluate,
resume without redoing finished steps."""

from __future__ import annotations

import json

import numpy as np
import pytest

from script_modules import load_script


def _module():
    return load_script("train_shipped_model")


def test_recipe_runs_end_to_end_and_resumes(tiny_kitti, tmp_path):
    script = _module()
    out = tmp_path / "shipped"
    argv = ["--out", str(out), "--kitti", str(tiny_kitti), "--sensor", "vlp16",
            "--sim-scans", "2", "--val-scans", "1", "--epochs", "1", "--threads", "1",
            "--name", "tiny", "--channels", "rangediff,height",
            "--set", "training.origin_shifts=0", "--set", "training.augment_per_image=1",
            "--set", "training.model_kwargs={widths: [8, 8, 16, 16]}"]
    assert script.main(argv) == 0
    run = out / "tiny"
    summary = json.loads((run / "summary.json").read_text())
    assert (run / "tiny.pt").exists() and (run / "tiny.onnx").exists()
    assert 0 <= summary["synthetic_heldout"]["iou_static"] <= 1
    # the recipe as configured: real boxes over the image's columns, the synthetic world
    # mixed in at 0.4 and kept out of the object bank, every real frame trained on
    import yaml
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    assert cfg["box_region"] == "columns" and cfg["box_uncertain"] == "ignore"
    assert cfg["val_split"] == 0.0 and cfg["training"]["insert"]["enabled"] is True
    assert cfg["mix"][-1]["ratio"] == 0.4 and cfg["mix"][-1]["bank"] is False
    assert cfg["training"]["channels"] == ["rangediff", "height"]
    assert cfg["training"]["origin_shifts"] == 0  # --set applied
    assert len(list((out / "sim" / "train" / "velodyne").iterdir())) == 2  # every 2nd of 2+2
    # a second call redoes nothing that is finished: same weights, same simulation
    weights = (run / "tiny.pt").read_bytes()
    stamp = (out / "sim" / "street" / "DONE").stat().st_mtime_ns
    assert script.main(argv) == 0
    assert (run / "tiny.pt").read_bytes() == weights
    assert (out / "sim" / "street" / "DONE").stat().st_mtime_ns == stamp
    history = json.loads((run / "history.json").read_text())
    assert [h["epoch"] for h in history] == [1]
    assert np.isfinite(history[0]["loss"])


def test_another_simulation_in_the_folder_is_refused(tiny_kitti, tmp_path):
    script = _module()
    street = tmp_path / "shipped" / "sim" / "street"
    street.mkdir(parents=True)
    (street / "DONE").write_text("street 5 2 vlp16\n")
    with pytest.raises(SystemExit, match="another simulation"):
        script.main(["--out", str(tmp_path / "shipped"), "--kitti", str(tiny_kitti),
                     "--sensor", "vlp16", "--sim-scans", "2"])
