"""`dynmap evaluate`: IoU of a trained model on labelled scans."""

from __future__ import annotations

from pathlib import Path

import typer

from dynmap.cli.app import app, fail
from dynmap.cli.predict import (
    OPT_DEVICE,
    OPT_INTENSITY_MEAN,
    OPT_SENSOR,
    OPT_THREADS,
    parse_intensity_mean,
)


@app.command()
def evaluate(
    model: str = typer.Option(..., "--model", "-m", help="A checkpoint (e.g. RUN/best.pt), an "
                              ".onnx file, a run folder, or a shipped model name: light, "
                              "adapnet."),
    data: Path = typer.Option(..., "--data", help="Labelled dataset folder: KITTI object "
                              "'training' (label_2/) or a SemanticKITTI sequence (labels/)."),
    out: Path = typer.Option(Path("dynmap-evaluate"), "--out", "-o",
                             help="Folder for metrics.json and config.yaml."),
    format: str = typer.Option("auto", help="kitti-object, semantickitti or auto (detect)."),
    view: str = typer.Option("auto", help="Image window evaluated: auto (camera's forward 90° "
                             "for kitti-object, whose labels exist only there; full 360° for "
                             "semantickitti), camera or full."),
    backend: str = typer.Option("auto", help="onnx, torch, or auto (ONNX where an .onnx file "
                                "sits beside the checkpoint)."),
    device: str = OPT_DEVICE,
    sensor: str = OPT_SENSOR,
    max_scans: int = typer.Option(None, help="Evaluate at most this many scans."),
    threads: int = OPT_THREADS,
    intensity_mean: str = OPT_INTENSITY_MEAN,
    progress: bool = typer.Option(True, "--progress/--no-progress"),
) -> None:
    """Per-class IoU (static, dynamic, mean) of a model on labelled scans, counted on points
    (each point gets its pixel's probability; ignore labels left out), plus the confusion
    matrix, into metrics.json."""
    from dynmap.errors import DataError
    from dynmap.pipeline.evaluate import evaluate_run

    try:
        m = evaluate_run(model, data, out, format=format, view=view, backend=backend,
                         device=device, sensor=sensor, max_scans=max_scans, threads=threads,
                         intensity_mean=parse_intensity_mean(intensity_mean), progress=progress)
    except (DataError, ValueError) as exc:
        fail(str(exc))
    typer.echo(f"{m['scans']} scans, {m['points_evaluated']} labelled points ({m['view']} "
               f"view, {m['backend']}): IoU static {m['iou_static']:.3f}  dynamic "
               f"{m['iou_dynamic']:.3f}  mean {m['iou_mean']:.3f}")
    typer.echo(f"wrote {out / 'metrics.json'}")
