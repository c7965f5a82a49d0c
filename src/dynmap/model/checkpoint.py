"""Model checkpoints: one ``torch.save`` file holding everything needed to rebuild and run a net.

Contents (a plain dict, loadable with ``torch.load(..., weights_only=True)``)::

    format        "dynmap-checkpoint"        version  1
    model_name    "adapnet" | "light"        model_kwargs  constructor arguments
    state_dict    weights (float16 when saved with half=True; loaded back as float32)
    weights_dtype "float32" | "float16"
    meta          caller's dict: channel names, per-channel means / stds, training config, ...

``meta`` must hold only plain values (str, int, float, bool, None, lists, dicts); numpy arrays
and scalars are converted to lists / Python numbers on saving. Recommended keys: ``channels``
(list of modality names), ``means``, ``stds`` (lists, one per channel), ``train_config``.
The file is written atomically, so a killed run never leaves half a checkpoint behind.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from dynmap.errors import DataError
from dynmap.io.atomic import atomic_write_bytes
from dynmap.model.registry import build_model

FORMAT = "dynmap-checkpoint"
VERSION = 1


def to_plain(value: Any, where: str) -> Any:
    """Convert numpy values to Python ones; reject anything torch's safe loader would refuse."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {str(k): to_plain(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if value is None or isinstance(value, str | int | float | bool):
        return value
    if isinstance(value, Path):
        return str(value)
    raise ValueError(f"checkpoint meta {where} has unsupported type {type(value).__name__}")


def _short_path(value: str, parts: int = 2) -> str:
    """An absolute path cut to its last ``parts`` components (``.../kitti_object/training``)."""
    path = Path(value)
    return str(Path(*path.parts[-parts:])) if path.is_absolute() else value


def portable_meta(meta: dict[str, Any]) -> dict[str, Any]:
    """``meta`` without the training machine's folders, for a checkpoint that is shipped:
    the training sources and ``init_from`` (also inside ``train_config``) keep only their
    last two path components."""
    out = dict(meta)
    if out.get("training_sources"):
        out["training_sources"] = [{**s, "name": _short_path(s["name"])}
                                   if isinstance(s.get("name"), str) else s
                                   for s in out["training_sources"]]
    if isinstance(out.get("init_from"), str):
        out["init_from"] = _short_path(out["init_from"])
    cfg = out.get("train_config")
    if isinstance(cfg, dict) and isinstance(cfg.get("init_from"), str):
        out["train_config"] = {**cfg, "init_from": _short_path(cfg["init_from"])}
    return out


def save_checkpoint(path: str | Path, model: nn.Module, meta: dict[str, Any] | None = None,
                    half: bool = False) -> None:
    """Save ``model`` (built by :func:`dynmap.model.build_model`) and ``meta`` to ``path``.

    Args:
        half: store floating-point weights as float16 (half the size, for shipping); batch-norm
            statistics are stored the same way, which changes outputs by about 1e-3 relative.
    """
    if not hasattr(model, "model_name") or not hasattr(model, "model_kwargs"):
        raise ValueError("model has no model_name/model_kwargs: build it with "
                         "dynmap.model.build_model")
    state = {}
    for k, v in model.state_dict().items():
        v = v.detach().cpu()
        state[k] = v.half() if (half and v.is_floating_point()) else v.clone()
    payload = {
        "format": FORMAT, "version": VERSION, "model_name": model.model_name,
        "model_kwargs": to_plain(dict(model.model_kwargs), "model_kwargs"), "state_dict": state,
        "weights_dtype": "float16" if half else "float32",
        "meta": to_plain(dict(meta or {}), "meta"),
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu"
                    ) -> tuple[nn.Module, dict[str, Any]]:
    """Load a checkpoint written by :func:`save_checkpoint`.

    Returns:
        model: rebuilt network, float32 weights, in eval mode, on ``device``.
        meta: the saved meta dict.

    Raises:
        DataError: missing file, not a dynmap checkpoint, or weights that do not fit the model.
    """
    path = Path(path)
    payload = read_checkpoint_file(path)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise DataError(path, "not a dynmap checkpoint (no 'format: dynmap-checkpoint' entry)")
    if payload.get("version", 0) > VERSION:
        raise DataError(path, f"checkpoint version {payload['version']} is newer than this "
                              f"dynmap understands ({VERSION})")
    missing = [k for k in ("model_name", "model_kwargs", "state_dict", "meta")
               if k not in payload]
    if missing:
        raise DataError(path, f"incomplete dynmap checkpoint: no {', '.join(missing)}")
    try:
        model = build_model(payload["model_name"], **dict(payload["model_kwargs"]))
    except (ValueError, TypeError) as e:
        raise DataError(path, f"cannot build model {payload['model_name']!r} from the "
                              f"checkpoint's arguments: {e}") from None
    try:
        state = {k: (v.float() if v.is_floating_point() else v)
                 for k, v in dict(payload["state_dict"]).items()}
        model.load_state_dict(state)
    except (RuntimeError, AttributeError, TypeError, ValueError) as e:
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise DataError(path, f"weights do not fit model {payload['model_name']}: "
                              f"{reason}") from None
    return model.to(device).eval(), payload["meta"]


def read_checkpoint_file(path: Path) -> Any:
    """What a torch checkpoint file holds, read with torch's safe loader (plain values and
    tensors only; nothing in the file can run code).

    Raises:
        DataError: missing, empty, not a torch file, corrupt, or holding other objects.
    """
    if not path.exists():
        raise DataError(path, "checkpoint file does not exist")
    if path.is_dir():
        raise DataError(path, "is a folder, not a checkpoint file")
    with open(path, "rb") as fh:
        head = fh.read(4)
    if not head:
        raise DataError(path, "cannot read checkpoint: empty file (0 bytes)")
    if not (head.startswith(b"PK") or head[:1] == b"\x80"):
        # torch.save writes a zip archive (older versions a pickle stream)
        raise DataError(path, "cannot read checkpoint: not a file torch.save wrote (a "
                              "dynmap checkpoint is, e.g. a run's best.pt)")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several unrelated types for a bad file
        if "Weights only load failed" in str(e):
            # never suggest the unsafe loader: this file holds more than weights
            raise DataError(path, "cannot read checkpoint: it holds objects other than "
                                  "tensors and plain values, which a dynmap checkpoint never "
                                  "does (only files of dynmap.model.checkpoint.save_checkpoint "
                                  "are read)") from None
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise DataError(path, f"cannot read checkpoint: corrupt or truncated ({reason})"
                        ) from None
