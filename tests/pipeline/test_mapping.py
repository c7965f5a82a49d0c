"""`dynmap map` / `compare` / `run` end to end on tiny generated data, and resume after a
real kill."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from dynmap.cli import app
from dynmap.io.mapfiles import load_map
from dynmap.io.pointcloud import read_ply
from dynmap.pipeline.mapping import make_run_config, run_maps
from dynmap.pipeline.mapping.state import Checkpoint

runner = CliRunner()


def invoke(*args):
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result.output


def test_map_all_static(tiny_seq, tmp_path):
    out = tmp_path / "map"
    text = invoke("map", "--data", tiny_seq, "--all-static", "--out", out, "--sensor", "vlp16",
                  "--no-progress")
    assert "all static" in text
    m = json.loads((out / "metrics.json").read_text())
    assert m["scans"] == 4 and m["labelled_scans"] == 4 and m["main_method"] == "all-static"
    row = m["methods"]["all-static"]
    for key in ("dynamic_cells_removed", "static_cells_kept", "SA", "DA", "AA", "HA"):
        assert 0.0 <= row[key] <= 100.0
    grid = load_map(out / "maps" / "all-static.npz")
    fields = read_ply(out / "static_map.ply")
    assert len(fields["x"]) == len(grid.static_cells()) == m["exports"]["ply"]["points"] > 0
    assert (out / "static_map.pcd").exists() and (out / "config.yaml").exists()
    assert (out / "pictures" / "fig5_dynamic_removal_movable.png").exists()
    assert not (out / "checkpoint").exists()  # removed once the run finished


def test_map_needs_exactly_one_source(tiny_seq, tmp_path):
    result = runner.invoke(app, ["map", "--data", str(tiny_seq), "--out", str(tmp_path)])
    assert result.exit_code == 1 and "exactly one of" in result.output


def test_compare_every_method(tiny_seq, tiny_model, tmp_path):
    out = tmp_path / "cmp"
    text = invoke("compare", "--data", tiny_seq, "--model", tiny_model, "--out", out,
                  "--backend", "torch", "--no-progress")
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["methods"]) == {"dynmap", "all-static", "em", "fused", "oracle", "paper",
                                 "paper-static", "octomap", "dufomap"}
    for label in ("dynmap (predicted p)", "EM (Hähnel et al.)", "fused (EM, network prior)",
                  "OctoMap", "DUFOMap"):
        assert label in text and label in (out / "comparison.md").read_text()
    # ground-truth probabilities remove every dynamic cell; p = 0 removes fewer
    assert m["methods"]["oracle"]["dynamic_cells_removed"] == 100.0
    assert m["methods"]["all-static"]["dynamic_cells_removed"] < 100.0
    assert m["network_iou"]["tn"] + m["network_iou"]["tp"] > 0
    assert m["methods"]["em"]["iterations"] >= 1
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and "Maps compared" in html


def test_run_writes_probabilities_in_file_order(tiny_seq, tiny_model, tmp_path):
    from dynmap.io.kitti import read_bin

    out = tmp_path / "run"
    invoke("run", "--data", tiny_seq, "--model", tiny_model, "--out", out, "--backend",
           "torch", "--no-progress")
    for scan in sorted((tiny_seq / "velodyne").glob("*.bin")):
        p = np.load(out / "probabilities" / f"{scan.stem}.npy")
        _, _, kept = read_bin(scan)
        assert p.dtype == np.float16 and p.shape == kept.shape
        assert np.isnan(p[~kept]).all()  # the reader dropped NaN points: no prediction
        assert ((p[kept] >= 0) & (p[kept] <= 1)).all()
    m = json.loads((out / "metrics.json").read_text())
    assert m["dropped_points"] == 5 and "inference" in m["timing_ms"]
    # the ground-truth scoring is timed once per labelled scan
    assert m["timing_ms"]["ground truth"]["count"] == m["labelled_scans"] > 0
    report = (out / "report.md").read_text()
    assert "Speed" in report and "paper: 20 Hz" in report and "Configuration" in report


def test_probabilities_folder_is_used_as_p(tiny_seq, tmp_path):
    probs = tmp_path / "probs"
    probs.mkdir()
    for scan in sorted((tiny_seq / "velodyne").glob("*.bin")):
        n = scan.stat().st_size // 16
        np.save(probs / f"{scan.stem}.npy", np.ones(n, np.float16))  # everything dynamic
    out = tmp_path / "map"
    invoke("map", "--data", tiny_seq, "--probabilities", probs, "--out", out, "--sensor",
           "vlp16", "--no-progress")
    grid = load_map(out / "maps" / "dynmap.npz")
    assert len(grid.static_cells()) == 0 and grid.num_cells > 0
    bad = tmp_path / "bad"
    bad.mkdir()
    for scan in sorted((tiny_seq / "velodyne").glob("*.bin")):
        np.save(bad / f"{scan.stem}.npy", np.ones(3, np.float16))
    result = runner.invoke(app, ["map", "--data", str(tiny_seq), "--probabilities", str(bad),
                                 "--out", str(tmp_path / "m2"), "--no-progress"])
    assert result.exit_code == 1 and "holds 3 values but the scan has" in result.output


KILL_SCRIPT = """
import json, os, signal, sys
from dynmap.pipeline.mapping import MapRunConfig, run_maps
from dynmap.pipeline.mapping.state import Checkpoint

write = Checkpoint.write

def write_then_die(self, folder):
    write(self, folder)
    if self.state["next_position"] == 2:
        os.kill(os.getpid(), signal.SIGKILL)  # no clean-up, as a crash or an OOM kill

Checkpoint.write = write_then_die
run_maps(MapRunConfig(**json.loads(sys.argv[1])), sys.argv[2], progress=False)
"""


def test_resume_after_a_real_kill_gives_the_uninterrupted_map(tiny_seq, tmp_path):
    cfg = make_run_config(data=str(tiny_seq), methods=["all-static", "oracle", "em"],
                          sensor="vlp16", checkpoint_every=1)
    killed = tmp_path / "killed"
    p = subprocess.run([sys.executable, "-c", KILL_SCRIPT, cfg.model_dump_json(), str(killed)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == -signal.SIGKILL, p.stderr
    state = json.loads((killed / "checkpoint" / "state.json").read_text())
    assert state["next_position"] == 2  # at most checkpoint_every scans of work lost
    with pytest.raises(FileExistsError, match="--resume"):
        run_maps(cfg, killed, progress=False)
    resumed = run_maps(cfg, killed, resume=True, progress=False)
    straight = run_maps(cfg, tmp_path / "straight", progress=False)
    for name in ("all-static", "oracle", "em"):
        a = load_map(killed / "maps" / f"{name}.npz").to_cells()
        b = load_map(tmp_path / "straight" / "maps" / f"{name}.npz").to_cells()
        np.testing.assert_array_equal(a.keys, b.keys)
        np.testing.assert_array_equal(a.alpha, b.alpha)
        np.testing.assert_array_equal(a.beta, b.beta)
        for key in ("dynamic_cells_removed", "static_cells_kept", "SA", "DA", "map_MB"):
            assert resumed["methods"][name][key] == straight["methods"][name][key]
    assert resumed["labelled_scans"] == straight["labelled_scans"] == 4


class _Stopped(Exception):
    """Raised right after a checkpoint, to stop a run as a kill would (in this process)."""


def test_resume_refuses_other_settings(tiny_seq, tmp_path, monkeypatch):
    cfg = make_run_config(data=str(tiny_seq), methods=["all-static"], sensor="vlp16",
                          checkpoint_every=1)
    write = Checkpoint.write

    def write_then_stop(self, folder):
        write(self, folder)
        if self.state["next_position"] == 2:
            raise _Stopped  # in the checkpoint thread: the run stops at its next checkpoint

    with monkeypatch.context() as m:
        m.setattr(Checkpoint, "write", write_then_stop)
        with pytest.raises(_Stopped):
            run_maps(cfg, tmp_path, progress=False)
    state = json.loads((tmp_path / "checkpoint" / "state.json").read_text())
    assert state["next_position"] == 2  # stopped at scan 2, checkpointed
    other = make_run_config(data=str(tiny_seq), methods=["all-static"], sensor="vlp16",
                            checkpoint_every=1, stride=2)
    with pytest.raises(ValueError, match="other settings"):
        run_maps(other, tmp_path, resume=True, progress=False)


def test_unknown_method_and_missing_poses(tiny_seq, tmp_path):
    with pytest.raises(ValueError, match="unknown method"):
        make_run_config(data=str(tiny_seq), methods=["slam"])
    (tiny_seq.parent / "nopose").mkdir()
    import shutil

    shutil.copytree(tiny_seq / "velodyne", tiny_seq.parent / "nopose" / "velodyne")
    result = runner.invoke(app, ["map", "--data", str(tiny_seq.parent / "nopose"),
                                 "--all-static", "--out", str(tmp_path), "--no-progress"])
    assert result.exit_code == 1 and "no pose" in result.output


def test_every_command_has_help():
    import typer.main

    group = typer.main.get_command(app)
    for name in group.commands:
        text = invoke(name, "--help")
        assert "Usage" in text and len(text) > 200, name


def test_overlapped_insertion_gives_the_sequential_maps(tiny_seq, tiny_model, tmp_path):
    maps = {}
    for overlap in (False, True):
        cfg = make_run_config(data=str(tiny_seq), methods=["dynmap", "all-static"],
                              model=str(tiny_model), backend="torch", overlap=overlap)
        run_maps(cfg, tmp_path / str(overlap), progress=False)
        maps[overlap] = {m: load_map(tmp_path / str(overlap) / "maps" / f"{m}.npz").to_cells()
                         for m in ("dynmap", "all-static")}
    for m in ("dynmap", "all-static"):
        a, b = maps[False][m], maps[True][m]
        np.testing.assert_array_equal(a.keys, b.keys)
        np.testing.assert_array_equal(a.alpha, b.alpha)
        np.testing.assert_array_equal(a.beta, b.beta)


NO_TORCH_SCRIPT = """
import sys
from dynmap.cli import app
try:
    app(sys.argv[1:], standalone_mode=False)
finally:
    print("torch imported" if "torch" in sys.modules else "no torch")
"""


def test_run_with_the_onnx_backend_never_imports_torch(tiny_seq, tmp_path):
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-c", NO_TORCH_SCRIPT, "run", "--data", str(tiny_seq),
                        "--model", "light", "--backend", "onnx", "--sensor", "vlp16",
                        "--out", str(out), "--no-progress"],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip().splitlines()[-1] == "no torch", p.stdout
    assert (out / "metrics.json").exists()


def test_a_checkpoint_lists_only_pictures_that_are_drawn(tiny_seq, tiny_model, tmp_path,
                                                         monkeypatch):
    """Fig. 1 pictures are drawn off the scan loop, but those of the scans a checkpoint
    covers are drawn before it is written: a run stopped right after a checkpoint has every
    picture its state lists, and the finished run every picture."""
    cfg = make_run_config(data=str(tiny_seq), model=str(tiny_model), backend="torch",
                          sensor="vlp16", threads=1, checkpoint_every=1, figure_scans=4,
                          methods=["dynmap"])
    write = Checkpoint.write

    def write_then_stop(self, folder):
        write(self, folder)
        if self.state["next_position"] == 2:
            raise _Stopped

    with monkeypatch.context() as m:
        m.setattr(Checkpoint, "write", write_then_stop)
        with pytest.raises(_Stopped):
            run_maps(cfg, tmp_path / "stopped", progress=False)
    state = json.loads((tmp_path / "stopped" / "checkpoint" / "state.json").read_text())
    listed = [f["path"] for _, f in state["figures"]]
    assert len(listed) == 2  # the pictures of scans 0 and 1
    assert all((tmp_path / "stopped" / p).is_file() for p in listed)
    done = run_maps(cfg, tmp_path / "whole", progress=False)
    assert len(done["figures"]) == 4
    assert all((tmp_path / "whole" / f["path"]).is_file() for f in done["figures"])
