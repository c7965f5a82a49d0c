"""The inference backends' shared part and the ONNX Runtime backend, without torch (so
ONNX inference never imports it; :mod:`dynmap.model.predict` adds the torch backend).

Both predictors take raw (un-normalised) range-image channels, normalise them with the
per-channel means / stds they were given (``(x - mean) / std`` on every pixel, empty ones
included, exactly as :func:`normalize_channels` does for training), pad the image with zeros
at the bottom and right to the network's size multiple, run the network and crop back::

    p = predictor(channels)        # (C, H, W) -> (H, W), or (N, C, H, W) -> (N, H, W)

:class:`OnnxPredictor` runs an ONNX file (:func:`dynmap.model.export.export_onnx`) with
onnxruntime's CPU provider; means / stds default to the ones stored in the file.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dynmap.errors import DataError
from dynmap.resources import available_cores

#: Key of the ONNX metadata entry that :func:`dynmap.model.export.export_onnx` writes.
ONNX_META_KEY = "dynmap"


def normalize_channels(channels: np.ndarray, means: Sequence[float] | np.ndarray | None,
                       stds: Sequence[float] | np.ndarray | None = None) -> np.ndarray:
    """``(channels - mean) / std`` per channel, over every pixel; float32.

    Args:
        channels: (C, H, W) or (N, C, H, W) float array.
        means, stds: (C,) per-channel values; None = 0 / 1 (no change).
    """
    x = np.asarray(channels, dtype=np.float32)
    if x.ndim not in (3, 4):
        raise ValueError(f"channels must be (C, H, W) or (N, C, H, W), got shape {x.shape}")
    c = x.shape[-3]
    shape = (c, 1, 1)
    if means is not None:
        m = np.asarray(means, dtype=np.float32)
        if m.shape != (c,):
            raise ValueError(f"{m.size} means for {c} channels")
        x = x - m.reshape(shape)
    if stds is not None:
        s = np.asarray(stds, dtype=np.float32)
        if s.shape != (c,) or not (s > 0).all():
            raise ValueError(f"need {c} positive stds, got {s.tolist()}")
        x = x / s.reshape(shape)
    return x


def pad_to_multiple(x: np.ndarray, multiple: tuple[int, int]) -> np.ndarray:
    """Zero-pad (..., H, W) at the bottom and right so H, W are multiples of ``multiple``."""
    h, w = x.shape[-2:]
    ph, pw = (-h) % multiple[0], (-w) % multiple[1]
    if ph == 0 and pw == 0:
        return x
    pad = [(0, 0)] * (x.ndim - 2) + [(0, ph), (0, pw)]
    return np.pad(x, pad)


def probability_from_logits(logits: np.ndarray) -> np.ndarray:
    """(N, classes, H, W) logits -> (N, H, W) float32 softmax probability of class 1."""
    x = np.asarray(logits, dtype=np.float64)
    e = np.exp(x - x.max(axis=1, keepdims=True))  # shifted: no overflow for large logits
    return (e[:, 1] / e.sum(axis=1)).astype(np.float32)


def _as_batch(channels: np.ndarray, in_channels: int | None) -> tuple[np.ndarray, bool]:
    x = np.asarray(channels)
    single = x.ndim == 3
    if single:
        x = x[None]
    if x.ndim != 4:
        raise ValueError(f"channels must be (C, H, W) or (N, C, H, W), got shape {x.shape}")
    if in_channels is not None and x.shape[1] != in_channels:
        raise ValueError(f"the network takes {in_channels} channels, got {x.shape[1]}")
    if x.shape[2] == 0 or x.shape[3] == 0:
        raise ValueError(f"empty image {x.shape[2]}x{x.shape[3]}")
    return x, single


def _network_input(channels: np.ndarray, predictor) -> tuple[np.ndarray, bool, int, int]:
    """The batch a predictor runs: normalised with its means / stds and zero-padded to its
    size multiple; whether the input was one image, and the unpadded height and width."""
    x, single = _as_batch(channels, predictor.in_channels)
    h, w = x.shape[-2:]
    x = pad_to_multiple(normalize_channels(x, predictor.means, predictor.stds),
                        predictor.size_multiple)
    return x, single, h, w


class OnnxPredictor:
    """Run an exported ONNX network with onnxruntime (CPU) and return the dynamic probability.

    Args:
        path: ONNX file written by :func:`dynmap.model.export.export_onnx`.
        threads: intra-op threads (None: the cores this process may use).
        means, stds: override the normalisation stored in the file (e.g. an intensity mean
            recomputed for another sensor, METHOD.md §1); None: use the file's values.
        optimization: onnxruntime graph optimisation level name: "all", "extended", "basic",
            "disable".
    """

    def __init__(self, path: str | Path, threads: int | None = None,
                 means: Sequence[float] | None = None, stds: Sequence[float] | None = None,
                 optimization: str = "all") -> None:
        import onnxruntime as ort

        path = Path(path)
        if not path.exists():
            raise DataError(path, "ONNX model file does not exist")
        levels = {"all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
                  "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
                  "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
                  "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL}
        if optimization not in levels:
            raise ValueError(f"unknown optimization {optimization!r}; known: {list(levels)}")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads) if threads else available_cores()
        opts.inter_op_num_threads = 1
        # Idle pool threads would spin for the next call and take the core that map
        # insertion runs on (2 threads: 46 ms CPU per 64 x 2048 scan spinning, 25 not).
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        opts.graph_optimization_level = levels[optimization]
        try:
            self.session = ort.InferenceSession(str(path), opts,
                                                providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for bad files
            raise DataError(path, f"cannot load ONNX model: {e}") from None
        raw = self.session.get_modelmeta().custom_metadata_map.get(ONNX_META_KEY)
        self.info: dict[str, Any] = json.loads(raw) if raw else {}
        meta = self.info.get("meta", {})
        self.means = means if means is not None else meta.get("means")
        self.stds = stds if stds is not None else meta.get("stds")
        self.size_multiple = tuple(self.info.get("size_multiple", (16, 16)))
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        self.in_channels = inp.shape[1] if isinstance(inp.shape[1], int) else None
        self.output_name = self.session.get_outputs()[0].name
        self.output_kind = self.info.get("output", "probability")

    def __call__(self, channels: np.ndarray) -> np.ndarray:
        return self.predict(channels)

    def predict(self, channels: np.ndarray) -> np.ndarray:
        """(C, H, W) or (N, C, H, W) raw channels -> (H, W) or (N, H, W) float32 p(dynamic)."""
        x, single, h, w = _network_input(channels, self)
        out = self.session.run([self.output_name],
                               {self.input_name: np.ascontiguousarray(x, dtype=np.float32)})[0]
        if self.output_kind == "logits":
            out = probability_from_logits(out)
        # onnxruntime's fast sigmoid can overshoot 1 by an ulp
        p = np.clip(np.ascontiguousarray(out[:, :h, :w], dtype=np.float32), 0.0, 1.0)
        return p[0] if single else p
