"""The models inside the package: within the size limit, float16, their ONNX export agrees
with the checkpoint, and the one without intensity really has no intensity channel."""

from __future__ import annotations

import numpy as np
import pytest

from dynmap.model.checkpoint import load_checkpoint
from dynmap.model.export import OnnxPredictor, TorchPredictor
from dynmap.model.resolve import SHIPPED, WITHOUT_INTENSITY
from dynmap.resources import data_path

INSTALLED = [name for name in ("light", "light-noint") if data_path(SHIPPED[name]).exists()]


def test_the_light_model_and_its_counterpart_without_intensity_are_installed():
    assert INSTALLED == ["light", "light-noint"]
    assert WITHOUT_INTENSITY["light"] == "light-noint"


@pytest.mark.parametrize("name", INSTALLED)
def test_shipped_model_size_channels_and_onnx_agreement(name):
    pt = data_path(SHIPPED[name])
    onnx = pt.with_suffix(".onnx")
    assert pt.stat().st_size + onnx.stat().st_size <= 10 * 2**20  # the 10 MB limit, both files
    net, meta = load_checkpoint(pt)
    channels = meta["channels"]
    assert all(not s["name"].startswith("/") for s in meta["training_sources"])  # portable
    assert ("intensity" in channels) == (name == "light")
    # what the ONNX file computes is what the float16 checkpoint computes (float32 rounding
    # through ~20 layers: 1e-3 in probability is far above it and far below any decision)
    rng = np.random.default_rng(0)
    c = net.in_channels
    means = np.asarray(meta["means"], dtype=np.float32).reshape(-1, 1, 1)
    stds = np.asarray(meta.get("channel_stds") or meta.get("stds") or [1.0] * c,
                      dtype=np.float32).reshape(-1, 1, 1)
    x = (rng.normal(size=(1, c, 64, 256)) * stds + means).astype(np.float32)
    x *= rng.random((1, 1, 64, 256)) > 0.3
    a = OnnxPredictor(onnx)(x)
    b = TorchPredictor(net, meta.get("means"), meta.get("stds"))(x)
    assert np.abs(a - b).max() < 1e-3
