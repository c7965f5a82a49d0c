"""`dynmap train` end to end: run folder, checkpoints, curve, resume after a real kill."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from typer.testing import CliRunner

import dynmap.cli.train  # noqa: F401  (registers the command)
from dynmap.cli.app import app
from dynmap.model.checkpoint import load_checkpoint

REPO = Path(__file__).resolve().parents[2]
BASE = ["--sensor", "vlp16", "--channels", "rangediff,intensity", "--model-arg",
        "widths=[8,8,16,16]", "--lr", "3e-3", "--threads", "1", "--no-progress"]
TINY = [*BASE, "--origin-shifts", "1", "--augment-per-image", "1"]


def _cli(*args):
    return CliRunner().invoke(app, ["train", *map(str, args)])


def test_train_kitti_object_writes_the_run_folder(tiny_kitti, tmp_path):
    run = tmp_path / "run"
    r = _cli("--data", tiny_kitti, "--format", "kitti-object", "--out", run, "--epochs", 2,
             "--val-split", "0.34", *TINY)
    assert r.exit_code == 0, r.output
    assert "2 training scans" in r.output and "1 validation scans" in r.output
    for name in ("config.yaml", "last.pt", "best.pt", "history.json", "curve.png"):
        assert (run / name).stat().st_size > 0, name
    hist = json.loads((run / "history.json").read_text())
    assert [h["epoch"] for h in hist] == [1, 2] and hist[1]["loss"] < hist[0]["loss"]
    assert all("val_iou_mean" in h for h in hist)
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    assert cfg["format"] == "kitti-object" and cfg["training"]["epochs"] == 2
    model, meta = load_checkpoint(run / "best.pt")
    assert meta["label_kind"] == "boxes" and meta["crop_width"] == 256
    assert meta["channels"] == ["rangediff", "intensity"] and model.in_channels == 2
    # a second fresh run into the same folder is refused
    r = _cli("--data", tiny_kitti, "--out", run, *TINY)
    assert r.exit_code == 1 and "--resume" in r.output


def test_train_on_boxes_mixed_with_a_360_degree_source(tiny_kitti, tiny_seq, tmp_path):
    run = tmp_path / "mixed"
    r = _cli("--data", tiny_kitti, "--format", "kitti-object", "--out", run, "--epochs", 1,
             "--val-split", "0.34", "--mix", f"{tiny_seq}:1.5", "--object-balance", 0.5,
             "--channel-dropout", "intensity:0.25", "--column-mix", 0.5, "--camera-shift", 16,
             *TINY)
    assert r.exit_code == 0, r.output
    # 2 box-labelled scans per epoch, and 1.5 x 2 = 3 of the 4 simulated-format scans
    assert f"2 + 3 of {tiny_seq} training scans per epoch" in r.output
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    assert cfg["mix"] == [{"data": str(tiny_seq), "format": "semantickitti", "ratio": 1.5,
                           "ordered": "auto", "max_scans": None, "bank": True}]
    assert cfg["training"]["object_balance"] == 0.5
    assert cfg["training"]["channel_dropout"] == {"intensity": 0.25}
    assert cfg["training"]["column_mix"] == 0.5
    assert cfg["training"]["camera_shift"] == 16
    hist = json.loads((run / "history.json").read_text())
    per = 2 * 2  # (1 + 1 origin shift) x (1 + 1 augmentation)
    assert hist[0]["images"] == (2 + 3) * per
    _, meta = load_checkpoint(run / "best.pt")
    assert meta["label_kind"] == "boxes"  # the main data's view describes the model
    assert [s["kind"] for s in meta["training_sources"]] == ["boxes", "semantic"]
    r = _cli("--data", tiny_kitti, "--out", tmp_path / "bad", "--mix", tmp_path, *TINY)
    assert r.exit_code == 1 and "--mix" in r.output
    r = _cli("--out", run, "--resume", "--mix", f"{tiny_seq}:0.5", *TINY)
    assert r.exit_code == 1 and "differ from it: mix" in r.output


def test_user_errors_are_clean(tiny_seq, tmp_path):
    for args, msg in [
        (["--data", tiny_seq, "--out", tmp_path / "a", "--channels", "range,colour"],
         "unknown channel"),
        (["--data", tiny_seq, "--out", tmp_path / "b", "--class-weights", "heavy"],
         "class weights"),
        (["--data", tmp_path / "nowhere", "--format", "semantickitti", "--out", tmp_path / "c"],
         "does not exist"),
        (["--out", tmp_path / "d", "--resume"], "config.yaml"),
        (["--data", tiny_seq, "--out", tmp_path / "e", "--sensor", "hdl65e"], "sensor"),
        (["--data", tiny_seq, "--out", tmp_path / "f", "--device", "gpu"], "device"),
        (["--data", tiny_seq, "--out", tmp_path / "g", "--box-region", "all"], "box_region"),
        (["--data", tiny_seq, "--out", tmp_path / "h", "--init-from", tmp_path / "no.pt"],
         "no.pt"),
        (["--data", tiny_seq, "--out", tmp_path / "i", "--object-balance", 2], "object_balance"),
        (["--data", tiny_seq, "--out", tmp_path / "j", "--channel-dropout", "height"],
         "--channel-dropout"),
        (["--data", tiny_seq, "--out", tmp_path / "k", "--channel-dropout", "colour:0.5"],
         "channel_dropout"),
        (["--data", tiny_seq, "--out", tmp_path / "l", "--column-mix", 2], "column_mix"),
    ]:
        r = _cli(*args)
        assert r.exit_code == 1, r.output
        assert msg in r.output and "Traceback" not in r.output


KILL_SCRIPT = """
import os, signal, sys
from dynmap.pipeline.train import TrainRunConfig, train_run
cfg = TrainRunConfig.model_validate_json(sys.argv[1])
def kill(trainer, rec):
    if rec.epoch == 1:
        os.kill(os.getpid(), signal.SIGKILL)  # no clean-up, as a crash or an OOM kill
train_run(cfg, sys.argv[2], progress=False, on_epoch_end=kill)
"""


def test_resume_after_a_real_kill_ends_as_an_uninterrupted_run(tiny_seq, tiny_config,
                                                               tmp_path):
    cfg = tiny_config(tiny_seq, epochs=3)
    killed = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"), "OMP_NUM_THREADS": "1"}
    p = subprocess.run([sys.executable, "-c", KILL_SCRIPT, cfg.model_dump_json(), str(killed)],
                       env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == -signal.SIGKILL, p.stderr
    state = torch.load(killed / "last.pt", weights_only=True)
    assert state["training"]["epoch"] == 1
    # options that would change the run are refused, --device / --workers are not
    r = _cli("--out", killed, "--resume", "--epochs", "5")
    assert r.exit_code == 1 and "epochs" in r.output
    r = _cli("--out", killed, "--resume", "--device", "cpu")  # with the progress bar
    assert r.exit_code == 0, r.output
    assert "resuming at epoch 2/3" in r.output and "epoch 3/3" in r.output

    from dynmap.pipeline.train import train_run

    whole = tmp_path / "whole"
    train_run(cfg, whole, progress=False)
    a = torch.load(whole / "last.pt", weights_only=True)
    b = torch.load(killed / "last.pt", weights_only=True)
    assert b["training"]["epoch"] == 3
    for k, v in a["state_dict"].items():
        assert torch.equal(v, b["state_dict"][k]), k
    drop = ("seconds", "images_per_s")
    ha = [{k: v for k, v in h.items() if k not in drop} for h in a["training"]["history"]]
    hb = [{k: v for k, v in h.items() if k not in drop} for h in b["training"]["history"]]
    assert ha == hb


@pytest.mark.slow
def test_torchrun_two_cpu_processes(tiny_seq, tmp_path):
    """DistributedDataParallel over gloo: two processes train one model, rank 0 writes."""
    run = tmp_path / "ddp"
    code = ("import sys; import dynmap.cli.train; from dynmap.cli.app import app; "
            "sys.argv[0] = 'dynmap'; app()")
    script = tmp_path / "dm.py"
    script.write_text(code)
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_port", str(29400 + os.getpid() % 500), str(script), "train", "--data",
           str(tiny_seq), "--out", str(run), "--epochs", "2", *BASE,
           "--augment-per-image", "0", "--origin-shifts", "1"]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "× 2 processes" in p.stdout and p.stdout.count("trained 2 epochs") == 1
    hist = json.loads((run / "history.json").read_text())
    # 3 training scans padded to 2 per process, 2 images each, summed over both processes
    assert [h["images"] for h in hist] == [8, 8]
    assert hist[1]["loss"] < hist[0]["loss"]
    load_checkpoint(run / "best.pt")


def test_train_with_inserted_objects(tiny_kitti, tmp_path):
    run = tmp_path / "run"
    r = _cli("--data", tiny_kitti, "--format", "kitti-object", "--out", run, "--epochs", 1,
             "--val-split", "0.34", "--insert-objects", *TINY)
    assert r.exit_code == 0, r.output
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    assert cfg["training"]["insert"]["enabled"] is True
    assert (30.0, 60.0) in [tuple(b) for b in cfg["training"]["insert"]["range_bands_m"]]
    r = _cli("--out", run, "--resume", "--no-insert-objects", "--epochs", 1, *TINY)
    assert r.exit_code == 1 and "insert_objects" in r.output


def test_fine_tune_takes_the_network_and_inputs_of_its_checkpoint(tiny_kitti, tiny_seq,
                                                                   tmp_path):
    pre = tmp_path / "pre"
    r = _cli("--data", tiny_seq, "--out", pre, "--epochs", 1, *TINY)
    assert r.exit_code == 0, r.output
    # no --channels / --model-arg: the run folder's best.pt gives them
    tuned = tmp_path / "tuned"
    r = _cli("--data", tiny_kitti, "--out", tuned, "--epochs", 1, "--init-from", pre,
             "--sensor", "vlp16", "--lr", "1e-4", "--threads", "1", "--no-progress")
    assert r.exit_code == 0, r.output
    cfg = yaml.safe_load((tuned / "config.yaml").read_text())["training"]
    assert cfg["init_from"] == str(pre) and cfg["channels"] == ["rangediff", "intensity"]
    assert cfg["model_kwargs"] == {"widths": [8, 8, 16, 16]}
    _, meta = load_checkpoint(tuned / "best.pt")
    _, pre_meta = load_checkpoint(pre / "best.pt")
    assert meta["means"] == pre_meta["means"]  # the checkpoint's normalisation, not its own
    # the shipped model by name
    light = tmp_path / "light"
    r = _cli("--data", tiny_kitti, "--out", light, "--epochs", 1, "--init-from", "light",
             "--max-scans", 1, "--sensor", "vlp16", "--lr", "1e-4", "--threads", "1",
             "--origin-shifts", "0", "--augment-per-image", "1", "--no-progress")
    assert r.exit_code == 0, r.output
    cfg = yaml.safe_load((light / "config.yaml").read_text())["training"]
    assert cfg["channels"] == ["rangediff", "intensity", "height"] and cfg["model"] == "light"
    # what cannot start a fine-tune says so
    for bad, says in (("nonsense-model", "does not exist"), (pre / "best.onnx", "ONNX")):
        if str(bad).endswith(".onnx"):
            bad.write_bytes(b"not read")
        r = _cli("--data", tiny_kitti, "--out", tmp_path / "bad", "--init-from", bad,
                 *BASE)
        assert r.exit_code == 1 and says in r.output, r.output
    r = _cli("--data", tiny_kitti, "--out", tmp_path / "bad", "--init-from", pre,
             "--channels", "range", "--sensor", "vlp16", "--no-progress")
    assert r.exit_code == 1 and "channels" in r.output, r.output


def test_resume_with_the_configuration_takes_other_threads_and_devices(tiny_seq, tiny_config,
                                                                       tmp_path):
    """A run started with a thread override (saved in its config.yaml) resumes when given the
    same configuration without it, as a script that rebuilds its configuration does; a change
    to what it learns is still refused."""
    from dynmap.pipeline.train import load_run_config, train_run

    cfg = tiny_config(tiny_seq, epochs=2, threads=None)
    out = tmp_path / "run"

    def stop(trainer, rec):
        raise KeyboardInterrupt  # killed after its first epoch's files are written

    with pytest.raises(KeyboardInterrupt):
        train_run(cfg, out, threads=1, progress=False, on_epoch_end=stop)
    assert load_run_config(out).training.threads == 1
    changed = cfg.model_copy(update={"training": cfg.training.model_copy(update={"lr": 1e-2})})
    with pytest.raises(ValueError, match="configuration differs"):
        train_run(changed, out, resume=True, threads=1, progress=False)
    summary = train_run(cfg, out, resume=True, threads=1, device="cpu", progress=False)
    assert summary["epochs"] == 2
    assert [h["epoch"] for h in json.loads((out / "history.json").read_text())] == [1, 2]
