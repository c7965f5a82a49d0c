"""scripts/moved_objects.py end to end on tiny data: objects cut out, put back, moved."""

from __future__ import annotations

import json

import numpy as np
import pytest

from script_modules import load_script


def _module():
    return load_script("moved_objects")


ARGS = ["--classes", "car,pedestrian", "--azimuths=-30:30:15", "--min-points", "5",
        "--threads", "1"]


def test_moved_objects_with_the_tiny_model(tiny_kitti, tiny_model, tmp_path, capsys):
    out = tmp_path / "moved.json"
    assert _module().main(["--model", str(tiny_model), "--data", str(tiny_kitti),
                           "--out", str(out), *ARGS]) == 0
    res = json.loads(out.read_text())
    rows = res["objects"]
    assert rows and {r["class"] for r in rows} <= {"car", "pedestrian"}
    assert any(r["own_place"] is not None for r in rows)
    assert any(r["other_scan_placements"] > 0 for r in rows)
    for r in rows:
        assert r["frame"] in {"000000", "000001", "000002"}
        assert r["own_scan_placements"] <= 5 and r["other_scan_placements"] <= 2 * 5
        for k in ("own_place", "own_scan_moved", "other_scans"):
            assert r[k] is None or 0.0 <= r[k] <= 1.0
        assert (r["own_scan_moved"] is None) == (r["own_scan_placements"] == 0)
        assert len(r["own_scan_by_azimuth"]) == r["own_scan_placements"]
        if r["own_scan_placements"]:
            assert np.mean([v for _, v in r["own_scan_by_azimuth"]]) == pytest.approx(
                r["own_scan_moved"])
    assert "mean over objects" in capsys.readouterr().out


@pytest.mark.parametrize("p", [0.0, 1.0])
def test_shares_are_the_share_of_points_above_one_half(tiny_kitti, tiny_model, tmp_path,
                                                       monkeypatch, p):
    from dynmap.model.predictor import Predictor

    def constant(self, points, intensity=None, ring=None, ordered=False, view="full"):
        vi, p_img = real(self, points, intensity, ring, ordered, view)
        return vi, np.full_like(p_img, p)

    real = Predictor.predict_view
    monkeypatch.setattr(Predictor, "predict_view", constant)
    out = tmp_path / "moved.json"
    assert _module().main(["--model", str(tiny_model), "--data", str(tiny_kitti),
                           "--out", str(out), *ARGS]) == 0
    rows = json.loads(out.read_text())["objects"]
    values = [r[k] for r in rows for k in ("own_place", "own_scan_moved", "other_scans")
              if r[k] is not None]
    assert values and all(v == p for v in values)


@pytest.mark.parametrize("bad", [["--classes", "tram"], ["--classes", "none"], ["--azimuths=a:b"],
                                 ["--azimuths=10:-10:5"]])
def test_bad_arguments_are_refused(tiny_kitti, bad, capsys):
    with pytest.raises(SystemExit) as e:
        _module().main(["--data", str(tiny_kitti), *bad])
    assert e.value.code == 2 and bad[-1].split("=")[-1] in capsys.readouterr().err


def test_into_puts_the_objects_into_another_folders_scans(tiny_kitti, tiny_model, tmp_path):
    import tiny_lidar

    other = tiny_lidar.write_kitti_object(tmp_path / "other" / "training", 2, seed=7)
    out = tmp_path / "moved.json"
    assert _module().main(["--model", str(tiny_model), "--data", str(tiny_kitti),
                           "--into", str(other), "--out", str(out), *ARGS]) == 0
    res = json.loads(out.read_text())
    assert res["into"] == str(other)
    assert any(r["other_scan_placements"] > 0 for r in res["objects"])
    assert all(r["other_scan_placements"] <= 2 * 5 for r in res["objects"])
