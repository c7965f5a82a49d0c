"""`dynmap calibrate`: fit a temperature on held-out labelled scans (calibrated p)."""

from __future__ import annotations

from pathlib import Path

import typer

from dynmap.cli.app import app, fail
from dynmap.cli.predict import OPT_THREADS


@app.command()
def calibrate(
    model: Path = typer.Option(..., "--model", "-m", help="The checkpoint (.pt) to calibrate."),
    data: list[Path] = typer.Option(..., "--data", help="Labelled dataset folder held out "
                                    "from the model's training (KITTI object or SemanticKITTI); "
                                    "repeatable."),
    out: Path = typer.Option(..., "--out", "-o", help="The calibrated checkpoint to write "
                             "(.pt), with OUT.json beside it."),
    frames: Path = typer.Option(None, "--frames", help="Text file of frame ids (one per line): "
                                "calibrate on these frames of --data only."),
    box_grow: float = typer.Option(0.4, help="Grow KITTI boxes by this much in length and "
                                   "width [m], as the labels of evaluate."),
    threads: int = OPT_THREADS,
) -> None:
    """Fit one temperature T that divides the network's logits so that p(dynamic) matches the
    observed frequency on held-out labelled points (minimum negative log-likelihood; Guo et
    al. 2017), and write a checkpoint with T folded into its last layer. Decisions at p = 0.5,
    hence IoU, do not change."""
    from dynmap.errors import DataError
    from dynmap.pipeline.calibrate import calibrate_run, frames_from_file

    try:
        ids = frames_from_file(frames) if frames is not None else None
        calibrate_run(model, data, out, frames=ids, box_grow=box_grow, threads=threads)
    except (DataError, ValueError) as exc:
        fail(str(exc))
