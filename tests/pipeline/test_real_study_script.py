"""scripts/real_study.py end to end on tiny data: rows train, evaluate, resume, tabulate."""

from __future__ import annotations

import json

import yaml

from script_modules import load_script


def _module():
    return load_script("real_study")


def test_rows_train_evaluate_and_are_skipped_when_done(tiny_kitti, tiny_seq, tmp_path):
    rows = {
        "base": {"data": str(tiny_kitti), "format": "kitti-object", "val_split": 0.34,
                 "sensor": "vlp16",
                 "training": {"epochs": 1, "threads": 1, "origin_shifts": 0,
                              "augment_per_image": 1, "model_kwargs": {"widths": [8, 8, 16, 16]},
                              "channels": ["range"]}},
        "evaluate": {"seq": str(tiny_seq)},
        "plain": {},
        "mixed": {"mix": [{"data": str(tiny_seq), "format": "semantickitti", "ratio": 0.5,
                           "bank": False}],
                  "training": {"channels": ["rangediff", "intensity"]}},
    }
    spec = tmp_path / "rows.yaml"
    spec.write_text(yaml.safe_dump(rows, sort_keys=False))
    out = tmp_path / "study"
    study = _module()
    assert study.main(["--out", str(out), "--rows", str(spec), "--threads", "1"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert [r["name"] for r in results] == ["plain", "mixed"]
    assert results[1]["config"]["training"]["channels"] == ["rangediff", "intensity"]
    assert results[1]["config"]["training"]["epochs"] == 1  # merged from base
    for r in results:
        assert set(r["datasets"]) == {"seq"} and 0 <= r["datasets"]["seq"]["iou_static"] <= 1
    table = (out / "table.md").read_text()
    assert "| plain |" in table and "| mixed |" in table
    stamp = (out / "runs" / "plain" / "result.json").stat().st_mtime_ns
    assert study.main(["--out", str(out), "--rows", str(spec), "--only", "plain"]) == 0
    assert (out / "runs" / "plain" / "result.json").stat().st_mtime_ns == stamp  # skipped
