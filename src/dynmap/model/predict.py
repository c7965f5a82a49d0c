"""Inference backends with one interface: channels in, dynamic probability out.

* :class:`TorchPredictor` (here): a ``torch.nn.Module`` under ``torch.inference_mode()``
  (CPU or CUDA).
* :class:`~dynmap.model.inference.OnnxPredictor`: an ONNX file run with onnxruntime's CPU
  provider. It and the shared helpers (normalisation, padding) live in
  :mod:`dynmap.model.inference`, which does not import torch; they are re-exported here.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dynmap.model.inference import (
    ONNX_META_KEY,
    OnnxPredictor,
    _network_input,
    normalize_channels,
    pad_to_multiple,
    probability_from_logits,
)
from dynmap.model.layers import dynamic_probability
from dynmap.resources import available_cores

__all__ = ["ONNX_META_KEY", "OnnxPredictor", "TorchPredictor", "available_cores",
           "normalize_channels", "pad_to_multiple", "probability_from_logits"]


class TorchPredictor:
    """Run a PyTorch network and return the dynamic probability.

    Args:
        model: a network from :func:`dynmap.model.build_model` (put into eval mode).
        means, stds: per-channel normalisation (None: input already normalised).
        device: "cpu", "cuda", ...; default: the model's device.
        threads: torch intra-op threads to set (None: leave torch's setting alone).
    """

    def __init__(self, model: nn.Module, means: Sequence[float] | None = None,
                 stds: Sequence[float] | None = None, device: str | torch.device | None = None,
                 threads: int | None = None) -> None:
        if threads is not None:
            torch.set_num_threads(int(threads))
        if device is None:
            device = next(model.parameters()).device
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.means, self.stds = means, stds
        self.in_channels = getattr(model, "in_channels", None)
        self.size_multiple = tuple(getattr(model, "size_multiple", (1, 1)))

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device = "cpu",
                        threads: int | None = None, means: Sequence[float] | None = None,
                        stds: Sequence[float] | None = None) -> TorchPredictor:
        """Load a checkpoint; means / stds default to the checkpoint's ``meta``."""
        from dynmap.model.checkpoint import load_checkpoint

        model, meta = load_checkpoint(path, device=device)
        return cls(model, means if means is not None else meta.get("means"),
                   stds if stds is not None else meta.get("stds"), device, threads)

    def __call__(self, channels: np.ndarray) -> np.ndarray:
        return self.predict(channels)

    def predict(self, channels: np.ndarray) -> np.ndarray:
        """(C, H, W) or (N, C, H, W) raw channels -> (H, W) or (N, H, W) float32 p(dynamic)."""
        x, single, h, w = _network_input(channels, self)
        with torch.inference_mode():
            logits = self.model(torch.from_numpy(np.ascontiguousarray(x)).to(self.device))
            p = dynamic_probability(logits)[:, :h, :w].float().cpu().numpy()
        return p[0] if single else p
