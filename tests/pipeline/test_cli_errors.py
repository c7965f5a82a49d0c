"""Mistakes end in one line that says what is wrong, before any work: invalid option values,
bad model files, garbled inputs, nonsense numbers, missing poses, a ``--data`` that is a file
or the folder above the data; Ctrl-C says how to go on; ``simulate`` checks the disk; help
text and progress bars show what they should."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

import tiny_lidar
from dynmap.cli import app
from dynmap.io.pointcloud import write_pcd
from dynmap.model import resolve

runner = CliRunner()


def one_line_error(args, env=None):
    """Run a command that must fail: exit status 1, one ``error:`` line, no traceback."""
    result = runner.invoke(app, [str(a) for a in args], env=env)
    assert result.exit_code == 1, result.output
    lines = [ln for ln in result.output.strip().splitlines() if ln.strip()]
    assert "Traceback" not in result.output and not isinstance(result.exception,
                                                                 AssertionError)
    assert lines and lines[-1].startswith("error: "), result.output
    assert sum(ln.startswith("error: ") for ln in lines) == 1
    return lines[-1]


@pytest.mark.parametrize(("option", "value", "says"), [
    ("--max-scans", "0", "max_scans"), ("--stride", "0", "stride"),
    ("--voxel-size", "0", "voxel_size"), ("--checkpoint-every", "0", "checkpoint_every"),
    ("--max-range", "-1", "max_range"), ("--export", "foo", "exports"),
    ("--poses", "foo", "poses"), ("--preset", "foo", "preset"), ("--format", "kitty", "format"),
    ("--backend", "onyx", "backend"), ("--ordered", "maybe", "ordered"),
    ("--sensor", "hdl65", "sensor"), ("--missing-intensity", "foo", "missing_intensity"),
    ("--threads", "0", "threads")])
@pytest.mark.parametrize("command", ["map", "compare", "run"])
def test_invalid_mapping_options(command, option, value, says, tiny_seq, tmp_path):
    source = ["--all-static"] if command == "map" else []
    line = one_line_error([command, "--data", tiny_seq, *source, "--out", tmp_path / "o",
                           option, value, "--no-progress"])
    assert says in line or value in line
    assert not (tmp_path / "o").exists()  # nothing written


def test_invalid_methods(tiny_seq, tmp_path):
    line = one_line_error(["compare", "--data", tiny_seq, "--methods", "foo", "--out",
                           tmp_path / "o"])
    assert "unknown method(s) foo" in line


@pytest.mark.parametrize(("args", "says"), [
    (["predict", "--max-scans", "-1"], "max scans must be at least 1"),
    (["predict", "--threshold", "2"], "threshold 2.0 is not a probability"),
    (["predict", "--view", "side"], "view must be"),
    (["predict", "--ordered", "maybe"], "ordered must be"),
    (["evaluate", "--max-scans", "0"], "max scans must be at least 1"),
    (["evaluate", "--figures", "-1"], "figures must be 0 or more"),
    (["evaluate", "--threshold", "-0.1"], "threshold -0.1 is not a probability"),
])
def test_nonsense_values_are_refused_before_any_work(args, says, tiny_seq, tmp_path,
                                                     no_work):
    line = one_line_error([*args, "--model", "light", "--data", tiny_seq, "--out",
                           tmp_path / "o"])
    assert says in line


def _garbage_models(folder):
    folder.mkdir()
    rng = np.random.default_rng(0)
    files = {"text.pt": b"hello\n", "empty.pt": b"", "random.pt": rng.bytes(3000),
             "text.onnx": b"hello\n", "empty.onnx": b"", "random.onnx": rng.bytes(3000)}
    for name, data in files.items():
        (folder / name).write_bytes(data)
    import torch

    torch.save({"format": "dynmap-checkpoint", "version": 1, "model_name": "light",
                "model_kwargs": {}, "state_dict": {}, "meta": {"x": np.float64(1)}},
               folder / "objects.pt")  # not loadable without running code: refused
    torch.save({"format": "dynmap-checkpoint", "version": 1}, folder / "keys.pt")
    return sorted(folder.iterdir())


def test_bad_model_files_give_one_line_without_unsafe_advice(tiny_seq, tmp_path):
    for model in _garbage_models(tmp_path / "models"):
        line = one_line_error(["predict", "--model", model, "--data", tiny_seq, "--out",
                               tmp_path / model.stem, "--no-progress"])
        assert str(model) in line, line
        assert "weights_only" not in line and "pop from empty list" not in line
        assert not line.endswith(": "), line  # a reason is given


def test_export_width_and_bad_model(tmp_path):
    line = one_line_error(["export", "--model", "light", "--out", tmp_path / "x.onnx",
                           "--width", "7"])
    assert "--width must be at least 32" in line
    (tmp_path / "e.pt").write_bytes(b"")
    line = one_line_error(["export", "--model", tmp_path / "e.pt", "--out",
                           tmp_path / "y.onnx"])
    assert "cannot read checkpoint: empty file" in line


def test_an_explicit_checkpoint_is_not_replaced_by_a_stale_onnx(tiny_model, tmp_path):
    """best.pt with an .onnx of the same name beside it that was exported from another
    checkpoint: the checkpoint named is what runs; an export of it is used."""
    import shutil

    folder = tmp_path / "run"
    folder.mkdir()
    ckpt = folder / "best.pt"
    shutil.copy(tiny_model, ckpt)
    shutil.copy(resolve.data_path("light.onnx"), folder / "best.onnx")  # another model
    lm = resolve.open_model(ckpt)
    assert lm.backend == "torch" and lm.channels == ("rangediff", "intensity")
    r = runner.invoke(app, ["export", "--model", str(ckpt), "--out", str(folder / "best.onnx")])
    assert r.exit_code == 0, r.output
    lm = resolve.open_model(ckpt)  # now the ONNX file is this checkpoint's export
    assert lm.backend == "onnx" and lm.channels == ("rangediff", "intensity")
    assert resolve.open_model("light").backend == "onnx"  # shipped names keep their export


def test_garbled_pcd_header_in_commands(tmp_path):
    bad = tmp_path / "scan.pcd"
    bad.write_text("VERSION 0.7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\n"
                   "HEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3\n")
    line = one_line_error(["project", bad, "--out", tmp_path / "p"])
    assert "scan.pcd: PCD header has 2 SIZE entries for 3 FIELDS" in line


def test_missing_poses_are_found_before_any_scan_is_read(tmp_path, monkeypatch):
    from dynmap.io.readers import FolderReader

    folder = tmp_path / "scans"
    folder.mkdir()
    pts, inten, _ = tiny_lidar.cast_scan([], seed=1)
    for i in range(3):
        write_pcd(folder / f"{i:06d}.pcd", pts, {"intensity": inten})

    def no_read(self, index):
        raise AssertionError("a scan was read")

    monkeypatch.setattr(FolderReader, "read", no_read)
    line = one_line_error(["map", "--data", folder, "--all-static", "--out", tmp_path / "o",
                           "--sensor", "vlp16", "--no-progress"])
    assert "the scans have no poses" in line and "--poses kiss-icp" in line


def test_data_that_is_a_file_or_the_folder_above(tmp_path):
    data = tiny_lidar.write_kitti_object(tmp_path / "kitti_object" / "training", 1)
    line = one_line_error(["predict", "--data", data / "velodyne" / "000000.bin", "--out",
                           tmp_path / "p"])
    assert "is a file, not a dataset folder" in line
    line = one_line_error(["evaluate", "--model", "light", "--data", tmp_path / "kitti_object",
                           "--out", tmp_path / "e"])
    assert f"give {data}" in line


def test_ctrl_c_says_how_to_resume(tiny_seq, tmp_path, monkeypatch):
    import dynmap.pipeline.mapping as mapping

    out = tmp_path / "o"

    def interrupted_after_a_checkpoint(cfg, out, **kwargs):
        (out / "checkpoint").mkdir(parents=True)
        (out / "checkpoint" / "state.json").write_text("{}")
        raise KeyboardInterrupt

    monkeypatch.setattr(mapping, "run_maps", interrupted_after_a_checkpoint)
    result = runner.invoke(app, ["map", "--data", str(tiny_seq), "--all-static", "--out",
                                 str(out), "--no-progress"])
    assert result.exit_code == 130
    assert "interrupted" in result.output and "--resume" in result.output
    assert "Traceback" not in result.output


def test_simulate_estimates_the_size_and_checks_the_disk(tmp_path, monkeypatch):
    import shutil as sh

    from dynmap.pipeline import simulate as sim
    from dynmap.sensors import HDL64E

    gb = sim.estimated_bytes(100_000, HDL64E) / 1e9
    assert 200 < gb < 260  # the issue measured about 230 GB for 100,000 scans
    real = sh.disk_usage
    monkeypatch.setattr(sim.shutil, "disk_usage",
                        lambda p: real(p)._replace(free=int(5e9)))
    line = one_line_error(["simulate", "--scans", "100000", "--out", tmp_path / "big"])
    assert "needs about" in line and "GB but only 5.0 GB are free" in line
    assert not (tmp_path / "big").exists()  # refused before writing anything


# ----------------------------------------------------------------------------- help, progress


def test_help_has_no_bool_placeholders_and_keeps_angle_words():
    import typer.main

    group = typer.main.get_command(app)
    for name in group.commands:
        text = runner.invoke(app, [name, "--help"], env={"COLUMNS": "200"}).output
        assert "<bool>" not in text, name
    text = runner.invoke(app, ["run", "--help"], env={"COLUMNS": "200"}).output
    assert "maps/METHOD/shard_KK.npz" in text and "maps//" not in text
    assert "<bool>" not in runner.invoke(app, ["--help"], env={"COLUMNS": "200"}).output


def test_long_labels_keep_the_rate_and_time_columns(capsys, monkeypatch):
    from dynmap.pipeline.progress import SCANS_PER_S, progress_bar

    monkeypatch.setenv("COLUMNS", "80")
    with progress_bar(True, "[bold]evaluate[/] {task.description}", SCANS_PER_S) as bar:
        task = bar.add_task("/a/very/long/path/" * 8 + "training", total=3, rate=0.0)
        for _ in range(3):
            bar.update(task, advance=1, rate=2.5)
    last = [ln for ln in capsys.readouterr().out.splitlines() if ln.strip()][-1]
    assert "3/3" in last and "2.5 scans/s" in last and last.count("0:00:0") == 2, last


def test_evaluate_shows_its_rate(tiny_seq, tiny_model, tmp_path):
    result = runner.invoke(app, ["evaluate", "--model", str(tiny_model), "--data",
                                 str(tiny_seq), "--out", str(tmp_path / "e"), "--figures", "0"],
                           env={"COLUMNS": "160"})
    assert result.exit_code == 0, result.output
    rates = [float(ln.split(" scans/s")[0].split()[-1]) for ln in result.output.splitlines()
             if " scans/s" in ln]
    assert rates and rates[-1] > 0


def test_train_bar_ends_full_and_a_finished_run_resumes_to_nothing(tiny_seq, tmp_path):
    out = tmp_path / "t"
    args = ["train", "--data", str(tiny_seq), "--format", "semantickitti", "--out", str(out),
            "--epochs", "1", "--channels", "rangediff,intensity", "--model-arg",
            "widths=[8,8,16,16]", "--origin-shifts", "1", "--augment-per-image", "1",
            "--threads", "1", "--sensor", "vlp16"]
    result = runner.invoke(app, args, env={"COLUMNS": "160"})
    assert result.exit_code == 0, result.output
    bars = [ln for ln in result.output.splitlines() if "img/s" in ln and "loss" in ln
            and "/" in ln.split("loss")[0]]
    assert bars and " 0/" not in bars[-1], result.output
    again = runner.invoke(app, ["train", "--out", str(out), "--resume"],
                          env={"COLUMNS": "160"})
    assert again.exit_code == 0, again.output
    assert "epoch 2/1" not in again.output and "nan" not in again.output
    assert "nothing to resume" in again.output
    assert json.loads((out / "history.json").read_text())[-1]["epoch"] == 1
