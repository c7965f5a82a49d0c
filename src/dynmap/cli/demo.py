"""`dynmap demo`: the main job on the embedded default data."""

from __future__ import annotations

from pathlib import Path

import typer

from dynmap.cli.app import app, fail


@app.command()
def demo(
    out: Path = typer.Option(Path("demo-output"), "--out", "-o", help="Output folder."),
    scans: int = typer.Option(80, min=5, help="Scans to simulate (10 Hz)."),
    seed: int = typer.Option(7, help="Seed of the simulated parking lot (the shipped model "
                             "was trained on seed 0)."),
    model: str = typer.Option("light", help="Network: light (ships with dynmap), adapnet, or "
                              "a checkpoint path."),
    methods: str = typer.Option(
        "dynmap,all-static,em,fused,oracle,paper,paper-static,octomap,dufomap",
        help="Maps to build and compare (see `dynmap compare --help`)."),
    progress: bool = typer.Option(True, help="Show progress bars."),
) -> None:
    """Simulate the synthetic parking lot, predict dynamic-object probabilities with the
    shipped network, build the static map and the baselines (all static, EM, OctoMap,
    DUFOMap), score them against the exact ground truth, print the table and write
    report.md / report.html into --out."""
    from dynmap.errors import DataError
    from dynmap.pipeline.run import run_demo, table_text

    try:
        metrics = run_demo(out, scans=scans, seed=seed, model=model,
                           methods=[m.strip() for m in methods.split(",") if m.strip()],
                           progress=progress)
    except (DataError, ValueError, FileExistsError) as exc:
        fail(str(exc))
    typer.echo(table_text(metrics))
    typer.echo(f"report: {out / 'report.html'} (and report.md)")
