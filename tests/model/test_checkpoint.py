"""Checkpoint save / load roundtrips, fp16 weights, atomic writes and bad files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dynmap.errors import DataError
from dynmap.model import build_model
from dynmap.model.checkpoint import load_checkpoint, save_checkpoint

META = {"channels": ["range", "intensity"], "means": np.array([10.5, 0.25]),
        "stds": [7.0, np.float32(0.5)], "train_config": {"lr": 1e-3, "epochs": 3}}


def _model():
    torch.manual_seed(0)
    model = build_model("light", 2, widths=(8, 16, 16, 32), seed=5)
    model.train()
    with torch.no_grad():  # non-trivial batch-norm buffers
        model(torch.randn(2, 2, 32, 64))
    return model.eval()


def test_roundtrip_fp32(tmp_path):
    model = _model()
    path = tmp_path / "ckpt" / "model.pt"
    save_checkpoint(path, model, META)
    loaded, meta = load_checkpoint(path)
    a, b = model.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert meta["channels"] == ["range", "intensity"]
    assert meta["means"] == [10.5, 0.25] and meta["stds"] == [7.0, 0.5]
    assert meta["train_config"] == {"lr": 1e-3, "epochs": 3}
    assert loaded.model_name == "light" and not loaded.training
    x = torch.randn(1, 2, 32, 64)
    with torch.inference_mode():
        assert torch.equal(model(x), loaded(x))
    assert [p.name for p in path.parent.iterdir()] == ["model.pt"]  # no temp file left


def test_roundtrip_fp16_is_smaller_and_close(tmp_path):
    model = _model()
    save_checkpoint(tmp_path / "a.pt", model, META)
    save_checkpoint(tmp_path / "h.pt", model, META, half=True)
    full, half = (tmp_path / "a.pt").stat().st_size, (tmp_path / "h.pt").stat().st_size
    assert half < 0.75 * full
    loaded, _ = load_checkpoint(tmp_path / "h.pt")
    assert all(v.dtype == torch.float32 for v in loaded.state_dict().values()
               if v.is_floating_point())
    x = torch.randn(1, 2, 32, 64)
    with torch.inference_mode():
        pa = torch.softmax(model(x), 1)
        pb = torch.softmax(loaded(x), 1)
    assert (pa - pb).abs().max() < 2e-2
    assert not torch.equal(pa, pb)  # weights really were rounded


def test_model_kwargs_survive(tmp_path):
    model = build_model("light", 3, widths=(8, 8, 16, 16), blocks=(1, 1, 1, 1),
                        full_channels=4, fuse_channels=4, seed=2)
    save_checkpoint(tmp_path / "m.pt", model, {})
    loaded, meta = load_checkpoint(tmp_path / "m.pt")
    assert meta == {}
    assert loaded.model_kwargs["widths"] == [8, 8, 16, 16]
    assert loaded.full is not None and loaded.fuse_full.out_channels == 4
    x = torch.randn(1, 3, 16, 32)
    with torch.inference_mode():
        assert torch.equal(model.eval()(x), loaded(x))


def test_bad_files_and_meta(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00garbage")
    with pytest.raises(DataError, match="cannot read"):
        load_checkpoint(junk)
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(DataError, match="not a dynmap checkpoint"):
        load_checkpoint(other)
    with pytest.raises(ValueError, match="unsupported type"):
        save_checkpoint(tmp_path / "x.pt", _model(), {"bad": object()})
    with pytest.raises(ValueError, match="build_model"):
        save_checkpoint(tmp_path / "x.pt", torch.nn.Linear(2, 2), {})


def test_portable_meta_drops_the_training_machines_folders():
    from dynmap.model.checkpoint import portable_meta

    meta = {"channels": ["range"], "init_from": "/home/me/runs/sim/best.pt",
            "train_config": {"init_from": "/home/me/runs/sim/best.pt", "epochs": 3},
            "training_sources": [{"name": "/data/kitti/object/training", "scans": 18},
                                 {"name": "sim/train", "scans": 90}]}
    out = portable_meta(meta)
    assert out["init_from"] == "sim/best.pt" == out["train_config"]["init_from"]
    assert [s["name"] for s in out["training_sources"]] == ["object/training", "sim/train"]
    assert out["training_sources"][0]["scans"] == 18 and out["train_config"]["epochs"] == 3
    assert meta["init_from"] == "/home/me/runs/sim/best.pt"  # the argument is left as it was
