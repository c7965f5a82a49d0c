"""``dynmap calibrate``: fit a temperature on held-out labelled scans and fold it into a model.

The model predicts every labelled scan of the given datasets (each in its evaluation view,
as ``dynmap evaluate`` does), the temperature minimising the negative log-likelihood of the
labelled points is fitted (:func:`dynmap.model.temperature.fit_temperature`), and a new
checkpoint is written whose last layer divides the logits by it. The scans must be held out
from the model's training (a training run's validation frames, say): calibrating on the
training scans themselves makes an over-confident model look calibrated.

Writes ``OUT`` (the checkpoint; ``meta["temperature"]`` is the total temperature folded in
so far, ``meta["calibration"]`` says on what and with which result) and ``OUT`` with suffix
``.json`` (the same record).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dynmap.errors import DataError
from dynmap.evaluation.calibration import reliability_counts
from dynmap.io.atomic import atomic_write_text
from dynmap.model.checkpoint import load_checkpoint, save_checkpoint
from dynmap.model.samples import view_for
from dynmap.model.temperature import fit_temperature, nll, scale_logits, scaled_p
from dynmap.pipeline.outdir import check_output_file
from dynmap.pipeline.predict import open_inference
from dynmap.pipeline.train import FORMAT_KINDS, labelled_ids, make_labeler, read_id_list

log = logging.getLogger(__name__)


def held_out_points(model: str | Path, data: str | Path, frames: Sequence[str] | None = None,
                    box_grow: float = 0.4, threads: int | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """p(dynamic) and labels of every labelled point of ``data`` (or of its ``frames``).

    Returns:
        p: (M,) float32 (NaN: the point has no pixel in the view); labels: (M,) uint8 0/1/2.
    """
    # the temperature scales the network's logits: fit it on the network's own p
    setup = open_inference(model, data, backend="torch", threads=threads, segments=False)
    if setup.format not in FORMAT_KINDS:
        raise DataError(Path(data), f"format {setup.format!r} has no labels to calibrate on")
    view = view_for(FORMAT_KINDS[setup.format], training=False)
    ids = labelled_ids(setup.reader, setup.format)
    if frames is not None:
        wanted = {f.zfill(6) if f.isdigit() else f for f in frames}
        ids = [i for i in ids if setup.reader.frame_ids[i] in wanted]
    if not ids:
        raise DataError(Path(data), "no labelled scans to calibrate on")
    labeler = make_labeler(box_grow)
    ps, ys = [], []
    for i in ids:
        frame = setup.reader[i]
        vi, p_win = setup.run(frame, view)
        ps.append(setup.point_values(frame, vi, p_win))
        ys.append(labeler(frame))
    return np.concatenate(ps), np.concatenate(ys)


def calibrate_run(model: str | Path, data: Sequence[str | Path], out: str | Path,
                  frames: Sequence[str] | None = None, box_grow: float = 0.4,
                  threads: int | None = None) -> dict:
    """Fit a temperature for ``model`` on ``data`` and write the calibrated checkpoint ``out``.

    Args:
        model: a checkpoint (``.pt``).
        data: labelled dataset folders held out from the model's training.
        frames: only these frame ids (of every folder); None = all labelled frames.

    Returns:
        the calibration record (also ``meta["calibration"]`` of the new checkpoint).
    """
    out = Path(out)
    if out.suffix != ".pt":
        raise ValueError(f"--out must name a .pt checkpoint, got {out}")
    if Path(model).resolve() == out.resolve():
        raise ValueError("--out must differ from --model (the uncalibrated model is kept)")
    check_output_file(out, "calibrated checkpoint")  # before any work
    net, meta = load_checkpoint(model)
    parts = [held_out_points(model, d, frames, box_grow, threads) for d in data]
    p = np.concatenate([a for a, _ in parts])
    labels = np.concatenate([b for _, b in parts])
    t = fit_temperature(p, labels)
    has = np.isfinite(p)  # points without a pixel are left out, as evaluate does
    before = reliability_counts(labels[has], p[has])
    after = reliability_counts(labels[has], scaled_p(p[has], t))
    record = {
        "temperature": t, "data": [str(d) for d in data],
        "frames": None if frames is None else list(frames),
        "points": int(((labels != 2) & has).sum()),
        "nll_before": nll(p, labels), "nll_after": nll(p, labels, t),
        "ece_before": float(before.ece()), "ece_after": float(after.ece()),
    }
    scale_logits(net, 1.0 / t)
    meta = dict(meta)
    meta["temperature"] = float(meta.get("temperature", 1.0)) * t
    meta["calibration"] = record
    half = any(v.dtype.is_floating_point and v.dtype.itemsize == 2
               for v in _weights(model).values())
    out.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(out, net, meta, half=half)
    atomic_write_text(out.with_suffix(".json"), json.dumps(record, indent=1))
    log.info(f"temperature {t:.3f} on {record['points']} points: NLL {record['nll_before']:.4f}"
             f" → {record['nll_after']:.4f}, ECE {record['ece_before']:.4f} → "
             f"{record['ece_after']:.4f}; wrote {out}")
    return record


def _weights(path: str | Path) -> dict:
    import torch

    return torch.load(path, map_location="cpu", weights_only=True)["state_dict"]


def frames_from_file(path: str | Path) -> list[str]:
    """Frame ids, one per line (the first word of each), from a list file."""
    return read_id_list(str(path))
