"""`dynmap evaluate`: how well a trained model segments labelled scans."""

from __future__ import annotations

from pathlib import Path

import typer

from dynmap.cli.app import app, fail
from dynmap.cli.predict import (
    OPT_DEVICE,
    OPT_INTENSITY_MEAN,
    OPT_MISSING_INTENSITY,
    OPT_ORDERED,
    OPT_OVERWRITE,
    OPT_SEGMENTS,
    OPT_SENSOR,
    OPT_THREADS,
    interrupted_without_checkpoint,
    parse_intensity_mean,
)


@app.command()
def evaluate(
    model: str = typer.Option(..., "--model", "-m", help="A checkpoint (e.g. RUN/best.pt), an "
                              ".onnx file, a run folder, or a shipped model name: light, "
                              "adapnet."),
    data: list[Path] = typer.Option(..., "--data", help="Labelled dataset folder: KITTI object "
                                    "'training' (label_2/) or a SemanticKITTI sequence "
                                    "(labels/). Repeat for several datasets: each is "
                                    "reported on its own (OUT/NAME/) and all pooled."),
    out: Path = typer.Option(Path("dynmap-evaluate"), "--out", "-o",
                             help="Folder for metrics.json, report.md, reliability.png, "
                             "figures/ and config.yaml."),
    format: str = typer.Option("auto", help="kitti-object, semantickitti or auto (detect)."),
    view: str = typer.Option("auto", help="Image window evaluated: auto (camera's forward 90° "
                             "for kitti-object, whose labels exist only there; full 360° for "
                             "semantickitti), camera or full."),
    backend: str = typer.Option("auto", help="onnx, torch, or auto (ONNX where an .onnx file "
                                "sits beside the checkpoint)."),
    device: str = OPT_DEVICE,
    sensor: str = OPT_SENSOR,
    ordered: str = OPT_ORDERED,
    max_scans: int = typer.Option(None, help="Evaluate at most this many scans per dataset."),
    frames: Path = typer.Option(None, help="Text file of frame ids (one per line, e.g. 000042):"
                                " evaluate only those frames, e.g. the ones a model was not "
                                "trained on. One --data only."),
    figures: int = typer.Option(3, help="Fig. 1 pictures per dataset (camera image with p, "
                                "range image with p, ground truth), frames evenly spread; "
                                "0 = none."),
    threshold: float = typer.Option(0.5, help="A point counts as predicted dynamic where "
                                    "p > threshold (0.5: the argmax of the two classes). "
                                    "metrics.json has the IoU at every threshold besides."),
    threads: int = OPT_THREADS,
    intensity_mean: str = OPT_INTENSITY_MEAN,
    missing_intensity: str = OPT_MISSING_INTENSITY,
    segments: bool = OPT_SEGMENTS,
    overwrite: bool = OPT_OVERWRITE,
    progress: bool = typer.Option(True, "--progress/--no-progress"),
) -> None:
    """IoU (static, dynamic, mean) of a model on labelled scans, counted on points (each point
    gets the probability of its nearest pixels, averaged over the scan's segments, unless
    --no-segments: then its own pixel's;
    ignore labels left out), per frame, per distance band, the
    share of each movable class found, and the calibration of p (ECE, reliability diagram),
    into metrics.json and report.md, with Fig. 1 pictures."""
    from dynmap.errors import DataError
    from dynmap.pipeline.evaluate import evaluate_dataset, evaluate_datasets, summary_tables

    options = dict(format=format, view=view, backend=backend, device=device, sensor=sensor,
                   ordered=ordered, max_scans=max_scans, threads=threads, figures=figures,
                   intensity_mean=parse_intensity_mean(intensity_mean), progress=progress,
                   missing_intensity=missing_intensity, overwrite=overwrite,
                   segments=segments, threshold=threshold)
    if frames is not None and len(data) > 1:
        fail("--frames lists the frames of one dataset: give one --data with it")
    try:
        if len(data) == 1:
            result = evaluate_dataset(model, data[0], out, frames=frames, **options)
            typer.echo(f"{result.scans} scans, {result.points_evaluated} labelled points "
                       f"({result.view} view, {result.backend})")
        else:
            result = evaluate_datasets(model, data, out, **options)
    except (DataError, ValueError) as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        interrupted_without_checkpoint(out)
    for title, table in summary_tables(result):
        typer.echo(f"\n{title}\n{table.plain()}")
    typer.echo(f"\nwrote {out / 'metrics.json'} and {out / 'report.md'}")
