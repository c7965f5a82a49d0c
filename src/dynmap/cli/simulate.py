"""`dynmap simulate`: record a drive through the synthetic world in the real formats."""

from __future__ import annotations

from pathlib import Path

import typer

from dynmap.cli.app import app, fail


@app.command()
def simulate(
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (created; must be empty "
                             "unless --overwrite)."),
    scene: str = typer.Option("parking-lot", help="Scene: parking-lot (the paper's mapping "
                              "experiment), street, or demo."),
    scans: int = typer.Option(200, min=1, help="Number of scans (10 Hz)."),
    seed: int = typer.Option(0, help="Random seed; the same seed gives the same bytes."),
    sensor: str = typer.Option("hdl64e", help="Sensor model: hdl64e, hdl32e, vlp16, os1-128."),
    pose_noise: str = typer.Option(
        None, help="Errors added to the written poses: 'T,R[,DT,DR]' = per-scan translation "
                   "[m] and rotation [deg] std, plus optional random-walk drift per scan."),
    kitti_object: bool = typer.Option(True, help="Also write KITTI object frames (label_2 "
                                      "boxes, calib) for the network's box-label path."),
    pictures: bool = typer.Option(True, help="Write a top view of the scene and a range image."),
    overwrite: bool = typer.Option(False, help="Replace an earlier simulation in --out."),
    layout: str = typer.Option("semantickitti", "--format", help="Layout: semantickitti (a "
                               "SemanticKITTI sequence and KITTI object frames) or dmb (the "
                               "Dynamic Map Benchmark's: pcd/NNNNNN.pcd in the world frame, "
                               "gt_cloud.pcd, and labels/ for the movable ground truth)."),
) -> None:
    """Simulate a Velodyne drive through a seeded synthetic world with exact ground truth,
    written as a SemanticKITTI sequence (OUT/sequences/00) and KITTI object frames
    (OUT/kitti_object/training), or with --format dmb in the Dynamic Map Benchmark's layout
    (OUT/pcd, OUT/gt_cloud.pcd), that every dynmap command reads."""
    from dynmap.pipeline.simulate import simulate as run_simulation

    try:
        summary = run_simulation(scene, scans, seed, out, kitti_object=kitti_object,
                                 pose_noise=pose_noise, sensor=sensor, pictures=pictures,
                                 overwrite=overwrite, layout=layout)
    except (ValueError, FileExistsError) as exc:
        fail(str(exc))
    for key, value in summary.to_dict().items():
        typer.echo(f"{key}: {value}")
