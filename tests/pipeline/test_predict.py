"""`dynmap predict` and `dynmap export` end to end; model names and backends."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

import dynmap.cli.export  # noqa: F401  (registers the commands)
import dynmap.cli.predict  # noqa: F401
from dynmap.backprojection import knn_back_project
from dynmap.cli.app import app
from dynmap.errors import DataError
from dynmap.io.kitti import read_semantic_label
from dynmap.io.readers import open_dataset
from dynmap.model import resolve
from dynmap.model.checkpoint import load_checkpoint
from dynmap.model.predictor import Predictor
from dynmap.projection import back_project
from dynmap.segments import ground_pixels, pixel_segments


def _run(*args):
    return CliRunner().invoke(app, [*map(str, args)])


@pytest.fixture(scope="module")
def torch_prediction(tiny_model, tiny_seq, tmp_path_factory):
    out = tmp_path_factory.mktemp("pred") / "torch"
    r = _run("predict", "--model", tiny_model, "--data", tiny_seq, "--out", out, "--labels",
             "--backend", "torch", "--threads", "1", "--no-progress")
    assert r.exit_code == 0, r.output
    return out


def test_probabilities_in_file_order_with_nan_for_dropped_points(torch_prediction, tiny_seq):
    out = torch_prediction
    for scan in sorted((tiny_seq / "velodyne").glob("*.bin")):
        raw = np.fromfile(scan, dtype="<f4").reshape(-1, 4)
        p = np.load(out / "probabilities" / f"{scan.stem}.npy")
        assert p.dtype == np.float16 and p.shape == (len(raw),)
        dropped = ~np.isfinite(raw).all(1)
        assert np.array_equal(np.isnan(p), dropped)  # every kept point is in the image here
        assert (p[~dropped] >= 0).all() and (p[~dropped] <= 1).all()
        assert p[~dropped].std() > 0  # the net says different things about different points
    p0 = np.load(out / "probabilities" / "000000.npy")
    assert np.isnan(p0).sum() == 5
    s = json.loads((out / "summary.json").read_text())
    assert s["scans"] == 4 and s["backend"] == "torch" and s["points_without_probability"] == 5


def test_label_files_follow_the_probabilities(torch_prediction, tiny_seq):
    out = torch_prediction
    for scan in sorted((tiny_seq / "velodyne").glob("*.bin")):
        n = len(np.fromfile(scan, dtype="<f4")) // 4
        cls, inst = read_semantic_label(out / "labels" / f"{scan.stem}.label", n)
        p = np.load(out / "probabilities" / f"{scan.stem}.npy").astype(np.float32)
        assert set(np.unique(cls)) <= {0, 10} and (inst == 0).all()
        clear = np.isfinite(p) & (np.abs(p - 0.5) > 1e-3)  # float16 rounding at the threshold
        assert np.array_equal(cls[clear] == 10, p[clear] > 0.5)
        assert (cls[np.isnan(p)] == 0).all()
        assert (out / "pictures" / f"{scan.stem}.png").stat().st_size > 1000


def test_export_ship_and_predict_with_both_backends(tiny_model, tiny_seq, tmp_path):
    """One export (they take ~10 s): a float16 checkpoint with its ONNX file beside it, as
    the shipped light.pt / light.onnx; auto picks ONNX, which agrees with torch."""
    ship = tmp_path / "ship"
    r = _run("export", "--model", tiny_model, "--out", ship / "tiny.onnx",
             "--half-checkpoint", ship / "tiny.pt")
    assert r.exit_code == 0, r.output
    assert "max |Δp|" in r.output and (ship / "tiny.onnx").stat().st_size > 0
    assert (ship / "tiny.pt").stat().st_size < 0.7 * tiny_model.stat().st_size
    _, m1 = load_checkpoint(ship / "tiny.pt")
    _, m2 = load_checkpoint(tiny_model)
    assert m1["means"] == m2["means"] and m1["channels"] == m2["channels"]
    # the shipped files name no folder of the machine that trained the model
    assert any(str(tmp_path.parent) in s["name"] for s in m2["training_sources"])
    for f in ("tiny.pt", "tiny.onnx"):
        assert str(tmp_path.parent).encode() not in (ship / f).read_bytes()
    outs = {}
    for backend in ("auto", "torch"):
        out = tmp_path / backend
        r = _run("predict", "--model", ship / "tiny.pt", "--data", tiny_seq, "--out", out,
                 "--backend", backend, "--no-png", "--threads", "1", "--no-progress")
        assert r.exit_code == 0, r.output
        outs[backend] = out
    assert json.loads((outs["auto"] / "summary.json").read_text())["backend"] == "onnx"
    assert json.loads((outs["torch"] / "summary.json").read_text())["backend"] == "torch"
    assert not (outs["auto"] / "pictures").exists() and not (outs["auto"] / "labels").exists()
    for f in sorted((outs["auto"] / "probabilities").glob("*.npy")):
        a = np.load(f).astype(np.float32)
        b = np.load(outs["torch"] / "probabilities" / f.name).astype(np.float32)
        assert np.array_equal(np.isnan(a), np.isnan(b))
        assert np.nanmax(np.abs(a - b)) < 2e-3  # float16 storage
    lm = resolve.open_model(tiny_model)  # no .onnx beside best.pt: torch
    assert lm.backend == "torch" and lm.channels == ("rangediff", "intensity")
    assert lm.sensor.name == "vlp16" and lm.sensor.cols == 1024
    with pytest.raises(DataError, match="dynmap export"):
        resolve.open_model(tiny_model, backend="onnx")  # no sibling, no export_to


def test_model_names(tiny_model, tmp_path, monkeypatch):
    monkeypatch.setattr(resolve, "data_path", lambda name: tmp_path / "data" / name)
    with pytest.raises(DataError, match="dynmap train"):
        resolve.resolve_model("adapnet")
    r = _run("predict", "--model", "light", "--data", tmp_path, "--out", tmp_path / "o")
    assert r.exit_code == 1 and "not installed" in r.output and "train_shipped_model.py" in r.output
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "light.pt").write_bytes(tiny_model.read_bytes())
    assert resolve.resolve_model("light") == tmp_path / "data" / "light.pt"
    assert resolve.resolve_model(tiny_model.parent) == tiny_model  # a run folder
    with pytest.raises(DataError, match="does not exist"):
        resolve.resolve_model(tmp_path / "nothing.pt")
    with pytest.raises(ValueError, match="backend"):
        resolve.open_model(tiny_model, backend="tensorrt")


def test_intensity_mean_override(tiny_model, tiny_seq, tmp_path):
    from dynmap.io.kitti import read_bin
    from dynmap.projection import project_scan, rings_from_scan_order
    from dynmap.sensors import VLP16

    _, meta = load_checkpoint(tiny_model)
    for value in ("0.25", "auto"):
        out = tmp_path / value
        r = _run("predict", "--model", tiny_model, "--data", tiny_seq, "--out", out,
                 "--backend", "torch", "--no-png", "--max-scans", "1", "--intensity-mean",
                 value, "--threads", "1", "--no-progress")
        assert r.exit_code == 0, r.output
        s = json.loads((out / "summary.json").read_text())
        assert s["means"][0] == meta["means"][0]  # rangediff untouched
        if value == "auto":
            vals = []
            for scan in sorted((tiny_seq / "velodyne").glob("*.bin")):
                pts, inten, _ = read_bin(scan)
                ri = project_scan(pts, inten, VLP16, ring=rings_from_scan_order(pts, VLP16))
                vals.append(ri.intensity[ri.valid])
            expected = float(np.concatenate(vals).astype(np.float64).mean())
        else:
            expected = 0.25
        assert s["means"][1] == pytest.approx(expected, rel=1e-6)
        assert s["intensity_mean_override"] == pytest.approx(expected, rel=1e-6)
    r = _run("predict", "--model", tiny_model, "--data", tiny_seq, "--out", tmp_path / "x",
             "--intensity-mean", "bright")
    assert r.exit_code == 1 and "number or auto" in r.output


def test_segments_average_the_network_p_and_no_segments_gives_it_raw(torch_prediction, tiny_model,
                                                                      tiny_seq, tmp_path):
    raw_out = tmp_path / "raw"
    r = _run("predict", "--model", tiny_model, "--data", tiny_seq, "--out", raw_out,
             "--backend", "torch", "--threads", "1", "--no-progress", "--no-png",
             "--no-segments")
    assert r.exit_code == 0, r.output
    assert json.loads((torch_prediction / "summary.json").read_text())["segments"] is True
    assert json.loads((raw_out / "summary.json").read_text())["segments"] is False
    assert json.loads((torch_prediction / "summary.json").read_text())["post_processing"] == {
        "segments": {"angle_deg": 5.0, "ground_m": 0.1, "max_length_m": None,
                     "max_height_m": None},
        "knn": {"k": 5, "window": 5, "sigma": 1.0, "cutoff_m": 1.0, "everywhere": False}}
    assert json.loads((raw_out / "summary.json").read_text())["post_processing"] == {
        "segments": None, "knn": None}
    frame = open_dataset(tiny_seq, "semantickitti")[0]
    plain = Predictor(str(tiny_model), backend="torch", segments=None, knn=None)
    averaged = Predictor(str(tiny_model), backend="torch")
    got = averaged.predict(frame.points, frame.intensity, ordered=True)
    net = plain.predict(frame.points, frame.intensity, ordered=True)
    written = np.load(raw_out / "probabilities" / "000000.npy").astype(np.float32)
    np.testing.assert_allclose(written[np.isfinite(written)], net.p, atol=1e-3)  # float16
    # within every segment one p, the mean of the network's; elsewhere the network's own
    settings = averaged.segments
    ground = ground_pixels(got.image, averaged.sensor.mount_height, settings.ground_m)
    labels = pixel_segments(got.image.xyz, got.image.valid & ~ground, settings.angle_deg)
    for s in np.unique(labels[labels >= 0]):
        m = labels == s
        np.testing.assert_allclose(got.p_image[m], net.p_image[m].mean(), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(got.p_image[labels < 0], net.p_image[labels < 0])
    assert not np.array_equal(got.p, net.p)
    # points take the mean of their nearest pixels (kNN), not their own pixel's p
    np.testing.assert_array_equal(got.p, knn_back_project(got.p_image, got.image, frame.points))
    pixel_only = Predictor(str(tiny_model), backend="torch", knn=None)
    np.testing.assert_array_equal(
        pixel_only.predict(frame.points, frame.intensity, ordered=True).p,
        back_project(got.p_image, got.image.point_pixel, fill=0.0))
    vi, p_window = averaged.predict_view(frame.points, frame.intensity, ordered=True)
    np.testing.assert_allclose(averaged.view_point_values(vi, p_window, frame.points), got.p,
                               atol=1e-6)  # the full view
    np.testing.assert_allclose(pixel_only.view_point_values(vi, p_window, frame.points),
                               vi.point_values(p_window))
    with pytest.raises(TypeError, match="SegmentSmoothing"):
        Predictor(str(tiny_model), backend="torch", segments=True)
    with pytest.raises(TypeError, match="KnnBackProjection"):
        Predictor(str(tiny_model), backend="torch", knn=True)
