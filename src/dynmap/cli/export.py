"""`dynmap export`: a checkpoint to ONNX, checked against torch."""

from __future__ import annotations

from pathlib import Path

import typer

from dynmap.cli.app import app, fail


def export_checkpoint(model: str | Path, out: Path, half_checkpoint: Path | None = None,
                      height: int | None = None, width: int = 512,
                      opset: int | None = None) -> dict:
    """Export ``model`` to ONNX at ``out`` and compare it with torch on a random input.

    With ``half_checkpoint``, also write a float16 copy of the checkpoint (weights and meta,
    no training state, no folder of the training machine:
    :func:`dynmap.model.checkpoint.portable_meta`) there, and
    export the ONNX file from those rounded weights so that the two files predict the same.

    Returns:
        dict: onnx, checkpoint, max_abs_diff (probabilities), shape, bytes of each file.
    """
    import numpy as np

    from dynmap.model.checkpoint import load_checkpoint, portable_meta, save_checkpoint
    from dynmap.model.export import OnnxPredictor, TorchPredictor, export_onnx
    from dynmap.model.resolve import SOURCE_KEY, file_sha256, resolve_model, sensor_from_meta
    from dynmap.pipeline.outdir import check_output_file

    if Path(out).suffix != ".onnx":
        raise ValueError(f"{out}: the ONNX file to write must end in .onnx")
    for value, name in ((width, "width"), (height, "height"), (opset, "opset")):
        if value is not None and value < 1:
            raise ValueError(f"--{name} must be a positive number, got {value}")
    check_output_file(out, "ONNX file")
    if half_checkpoint is not None:
        check_output_file(half_checkpoint, "float16 checkpoint")
    src = resolve_model(model)
    if src.suffix == ".onnx":
        raise ValueError(f"{src} is already an ONNX file; give a .pt checkpoint")
    net, meta = load_checkpoint(src)
    result: dict = {"source": str(src)}
    exported = src
    if half_checkpoint is not None:
        save_checkpoint(half_checkpoint, net, portable_meta(meta), half=True)
        net, meta = load_checkpoint(half_checkpoint)
        exported = Path(half_checkpoint)
        result["checkpoint"] = str(half_checkpoint)
        result["checkpoint_bytes"] = Path(half_checkpoint).stat().st_size
    mult = tuple(getattr(net, "size_multiple", (16, 16)))
    if height is None:
        sensor = sensor_from_meta(meta)
        rows = sensor.rows if sensor is not None else 64
        height = -(-rows // mult[0]) * mult[0]
    height = -(-height // mult[0]) * mult[0]
    if width < 2 * mult[1]:
        # a dynamic size of a single step is specialised away by the exporter
        raise ValueError(f"--width must be at least {2 * mult[1]} (two of the network's "
                         f"{mult[1]}-column steps; the exported file takes any width "
                         f"anyway), got {width}")
    width = -(-width // mult[1]) * mult[1]
    try:
        export_onnx(net, out, height=height, width=width, opset=opset,
                    meta={**meta, SOURCE_KEY: file_sha256(exported)})
    except Exception as exc:  # torch.export fails in many ways; one line is enough here
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"ONNX export of {src} at {height}x{width} failed: {reason}") from None
    # check on an input that looks like data: N(mean, std) per channel, a third empty pixels
    c = net.in_channels
    rng = np.random.default_rng(0)
    means = np.asarray(meta.get("means") or [0.0] * c, dtype=np.float32).reshape(-1, 1, 1)
    stds = np.asarray(meta.get("channel_stds") or meta.get("stds") or [1.0] * c,
                      dtype=np.float32).reshape(-1, 1, 1)
    x = (rng.normal(size=(2, c, height, width)) * stds + means).astype(np.float32)
    x *= rng.random((2, 1, height, width)) > 0.33
    a = OnnxPredictor(out)(x)
    b = TorchPredictor(net, meta.get("means"), meta.get("stds"))(x)
    result.update(onnx=str(out), onnx_bytes=Path(out).stat().st_size,
                  max_abs_diff=float(np.abs(a - b).max()), shape=[2, c, height, width])
    return result


@app.command()
def export(
    model: str = typer.Option(..., "--model", "-m", help="Checkpoint to export (e.g. "
                              "RUN/best.pt), or a shipped model name."),
    out: Path = typer.Option(..., "--out", "-o", help="The .onnx file to write. Batch, height "
                             "and width stay dynamic (multiples of the network's size step)."),
    half_checkpoint: Path = typer.Option(None, help="Also write a float16 copy of the "
                                         "checkpoint here (weights and meta only: half the "
                                         "size, for shipping, e.g. src/dynmap/data/light.pt); "
                                         "the ONNX file is then made from the same weights."),
    height: int = typer.Option(None, help="Height of the example input used to trace "
                               "(default: the sensor's rows)."),
    width: int = typer.Option(512, help="Width of the example input used to trace."),
    opset: int = typer.Option(None, help="ONNX opset (default: the exporter's)."),
    tolerance: float = typer.Option(1e-3, help="Fail if ONNX and torch probabilities differ "
                                    "by more than this."),
) -> None:
    """Export a trained model to ONNX (for the fast CPU backend), check it against torch on a
    random input right away and print the largest difference of the probabilities."""
    from dynmap.errors import DataError

    try:
        r = export_checkpoint(model, out, half_checkpoint, height, width, opset)
    except (DataError, ValueError) as exc:
        fail(str(exc))
    if "checkpoint" in r:
        typer.echo(f"wrote {r['checkpoint']} (float16, {r['checkpoint_bytes'] / 1e6:.2f} MB)")
    typer.echo(f"wrote {r['onnx']} ({r['onnx_bytes'] / 1e6:.2f} MB); ONNX vs torch on a "
               f"{'x'.join(map(str, r['shape']))} input: max |Δp| = {r['max_abs_diff']:.2e}")
    if r["max_abs_diff"] > tolerance:
        fail(f"ONNX and torch differ by {r['max_abs_diff']:.2e} > {tolerance}")
