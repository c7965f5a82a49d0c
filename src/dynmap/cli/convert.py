"""`dynmap convert`: a labelled sequence in the Dynamic Map Benchmark's layout."""

from __future__ import annotations

from pathlib import Path

import typer

from dynmap.cli.app import app, fail


@app.command()
def convert(
    data: Path = typer.Option(..., help="Labelled, posed sequence (a SemanticKITTI sequence "
                              "folder: velodyne/, labels/, poses.txt, calib.txt)."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (pcd/, gt_cloud.pcd, "
                             "labels/)."),
    format: str = typer.Option("auto", "--format", help="Input format (semantickitti, or "
                               "auto)."),
    first_scan: int = typer.Option(0, min=0, help="First scan to convert."),
    max_scans: int = typer.Option(None, min=1, help="Convert at most this many scans."),
    max_range: float = typer.Option(50.0, help="Drop points this far from the sensor or "
                                    "farther [m] (the benchmark: 50)."),
    ego_range: float = typer.Option(3.0, help="Unlabelled points closer than this [m] are "
                                    "the ego vehicle and count as dynamic (the benchmark: 3)."),
    labels: bool = typer.Option(True, help="Also write labels/NNNNNN.label (SemanticKITTI "
                                "classes of the written points) so dynmap can score the "
                                "movable objective; the benchmark ignores the folder."),
) -> None:
    """Convert a SemanticKITTI sequence to the Dynamic Map Benchmark's layout, as the
    benchmark's extract_semkitti.py does: pcd/NNNNNN.pcd (world frame, VIEWPOINT = pose,
    intensity 1 on the moving classes 252-259 and on unlabelled points within 3 m, 0
    otherwise; points beyond 50 m dropped) and gt_cloud.pcd (every point stacked)."""
    from dynmap.errors import DataError
    from dynmap.pipeline.convert import convert_to_dmb

    try:
        stats = convert_to_dmb(data, out, format=format, first_scan=first_scan,
                               max_scans=max_scans, max_range=max_range, ego_range=ego_range,
                               labels=labels)
    except (DataError, ValueError) as exc:
        fail(str(exc))
    for key, value in stats.items():
        typer.echo(f"{key}: {value}")
    typer.echo(f"benchmark sequence in {out} (pcd/, gt_cloud.pcd"
               + (", labels/)" if labels else ")"))
