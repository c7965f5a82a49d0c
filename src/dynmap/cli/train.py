"""`dynmap train`: train a dynamic-probability network on labelled scans."""

from __future__ import annotations

from pathlib import Path

import typer

from dynmap.cli.app import app, fail

#: CLI option name -> field of TrainConfig (the ``training`` section)
TRAINING_OPTIONS = {
    "model": "model", "channels": "channels", "epochs": "epochs", "batch_size": "batch_size",
    "lr": "lr", "weight_decay": "weight_decay", "class_weights": "class_weights",
    "seed": "seed", "device": "device", "workers": "workers", "threads": "threads",
    "normalize": "normalize",
    "augment": "augment", "origin_shifts": "origin_shifts",
    "augment_per_image": "augment_per_image", "crop_width": "crop_width",
    "model_kwargs": "model_kwargs",
    "insert_objects": "insert",  # --insert-objects sets insert.enabled
    "init_from": "init_from", "loss": "loss", "object_balance": "object_balance",
    "channel_dropout": "channel_dropout", "column_mix": "column_mix",
    "camera_shift": "camera_shift",
}
#: CLI option name -> field of TrainRunConfig
RUN_OPTIONS = {name: name for name in (
    "data", "format", "val_data", "val_split", "train_list", "val_list", "max_scans",
    "max_val_scans", "sensor", "ordered", "box_grow", "box_region", "box_uncertain", "mix")}
RUN_OPTIONS["mix_synthetic"] = "mix"
#: options that are not configuration
NON_CONFIG_OPTIONS = ("out", "model_arg", "resume", "progress", "config")
_MAY_CHANGE_ON_RESUME = {"device", "workers", "threads"}


def _mix_sources(values: list[str] | None, bank: bool = True) -> list[dict]:
    """``PATH`` or ``PATH:RATIO`` items → MixSource dicts (format detected from the folder)."""
    from dynmap.io.readers import detect_format

    out = []
    for item in values or []:
        path, ratio = item, None
        head, sep, tail = item.rpartition(":")
        if sep and head:
            try:
                path, ratio = head, float(tail)
            except ValueError:
                path, ratio = item, None
        fmt = detect_format(path)
        if fmt not in ("kitti-object", "semantickitti"):
            fail(f"--mix {item}: training needs labelled data (kitti-object or semantickitti), "
                 f"the folder looks like {fmt!r}")
        out.append({"data": path, "format": fmt, "ratio": ratio, "bank": bank})
    return out


def _channel_dropout(values: list[str] | None) -> dict | None:
    """``NAME:P`` items (e.g. ``intensity:0.3``) → {name: probability}."""
    if not values:
        return None
    out = {}
    for item in values:
        name, _, raw = item.rpartition(":")
        try:
            probability = float(raw)
        except ValueError:
            probability = None
        if not name.strip() or probability is None:
            fail(f"--channel-dropout must look like CHANNEL:PROBABILITY, got {item!r}")
        out[name.strip()] = probability
    return out


def _model_args(values: list[str] | None) -> dict | None:
    """``KEY=VALUE`` pairs (VALUE in YAML: 3, [8,8,16,16], true) → dict."""
    if not values:
        return None
    import yaml

    out = {}
    for item in values:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            fail(f"--model-arg must look like KEY=VALUE, got {item!r}")
        out[key.strip()] = yaml.safe_load(raw)
    return out


@app.command()
def train(
    data: Path = typer.Option(None, "--data", help="Training dataset folder: a KITTI object "
                              "'training' folder (velodyne/, label_2/, calib/) or a "
                              "SemanticKITTI sequence folder (velodyne/, labels/). Not needed "
                              "with --resume."),
    format: str = typer.Option(None, "--format", help="kitti-object (3D boxes: trains on the "
                               "camera's forward 90°) or semantickitti (per-point classes: "
                               "trains on random 90° windows of the 360° image). Default: "
                               "detected from the folder."),
    out: Path = typer.Option(..., "--out", "-o", help="Run folder for config.yaml, last.pt, "
                             "best.pt, history.json and curve.png."),
    channels: str = typer.Option(None, help="Input modalities, comma-separated, from range, "
                                 "intensity, height, rangediff, x, y, z. "
                                 "(default: rangediff,intensity,height — the paper's best)"),
    model: str = typer.Option(None, help="Network: light (small, real-time on a CPU) or "
                              "adapnet (the paper's, 23.5 M parameters, wants a GPU). "
                              "(default: light)"),
    model_arg: list[str] = typer.Option(None, "--model-arg", help="Extra network argument "
                                        "KEY=VALUE, repeatable, e.g. --model-arg "
                                        "widths=[8,16,32,64] for a smaller light net."),
    init_from: str = typer.Option(None, "--init-from", help="Start from this model's "
                                  "weights and channel normalisation (fine-tuning): light, "
                                  "light-noint, a run folder or a .pt file. --model, "
                                  "--model-arg, --channels and --normalize default to its "
                                  "own; a lower --lr (e.g. 2e-4) keeps what it learnt."),
    mix: list[str] = typer.Option(None, "--mix", help="Another labelled dataset to mix into "
                                  "the training, as PATH (every scan every epoch) or "
                                  "PATH:RATIO (RATIO × as many scans per epoch as the main "
                                  "data has, e.g. sim/train:0.5 for the synthetic world beside "
                                  "real KITTI labels); repeatable. Format detected per folder."),
    mix_synthetic: list[str] = typer.Option(None, "--mix-synthetic", help="As --mix, for "
                                            "simulated data: its objects stay out of the bank "
                                            "of real objects that --insert-objects copies."),
    val_data: Path = typer.Option(None, help="Separate validation folder (same format). "
                                  "Default: hold out the last --val-split of --data."),
    val_split: float = typer.Option(None, help="Share of the scans (the last ones, so "
                                    "neighbouring scans of a drive stay on one side) kept for "
                                    "validation; 0 = no validation. (default: 0.2)"),
    train_list: Path = typer.Option(None, help="Text file of frame ids (one per line, e.g. "
                                    "the KITTI train split of Chen et al.) to train on."),
    val_list: Path = typer.Option(None, help="Text file of frame ids to validate on."),
    max_scans: int = typer.Option(None, help="Train on at most this many scans, evenly spread "
                                  "(for quick experiments)."),
    max_val_scans: int = typer.Option(None, help="Validate on at most this many scans."),
    epochs: int = typer.Option(None, help="Passes over the training scans. (default: 30)"),
    batch_size: int = typer.Option(None, help="Images per optimisation step (per GPU under "
                                   "torchrun). (default: 8)"),
    lr: float = typer.Option(None, help="Initial learning rate of Adam; decays polynomially "
                             "(power 0.9) to 0 at the last step. (default: 1e-3)"),
    weight_decay: float = typer.Option(None, help="L2 weight decay. (default: 5e-4)"),
    loss: str = typer.Option(None, help="cross-entropy (the paper) or cross-entropy+lovasz "
                             "(plus the Lovász-softmax surrogate of 1 − IoU). "
                             "(default: cross-entropy)"),
    channel_dropout: list[str] = typer.Option(None, help="CHANNEL:P, repeatable: each "
                                              "training image shows CHANNEL as its mean with "
                                              "probability P (modality dropout), e.g. "
                                              "intensity:0.3. (default: none)"),
    column_mix: float = typer.Option(None, help="Chance that a training image takes a "
                                     "span of 64–256 columns (an azimuth sector) from "
                                     "another scan's image, labels alike (RangeMix), so "
                                     "objects are seen beside other places' surroundings. "
                                     "(default: 0)"),
    camera_shift: int = typer.Option(None, help="Box-labelled scans: move each training "
                                     "image's camera window by a random whole number of "
                                     "columns in [-N, N], so the labelled view sits anywhere "
                                     "in the window beside the scan's real (ignored) sides. "
                                     "(default: 0)"),
    object_balance: float = typer.Option(None, help="Share the dynamic pixels' loss weight "
                                         "out among each image's objects as size^-x: 0 per "
                                         "pixel (the paper), 1 every object alike. "
                                         "(default: 0)"),
    class_weights: str = typer.Option(None, help="Loss weights of static/dynamic: none, auto "
                                      "(inverse pixel frequency) or two numbers 'w0,w1'. "
                                      "(default: none)"),
    seed: int = typer.Option(None, help="Seed of weights, scan order, origin shifts and "
                             "augmentations. (default: 0)"),
    device: str = typer.Option(None, help="cpu, cuda, cuda:N or auto. Multi-GPU: launch with "
                               "torchrun --nproc_per_node N -m dynmap train ... "
                               "(default: cpu)"),
    augment: bool = typer.Option(None, "--augment/--no-augment", help="Data augmentation: "
                                 "origin shifts and image augmentations (20 images per scan "
                                 "with the defaults); --no-augment trains on each scan's "
                                 "plain range image only. (default: --augment)"),
    origin_shifts: int = typer.Option(None, help="Extra range images per scan from origins "
                                      "moved up to 1 m horizontally. (default: 3)"),
    augment_per_image: int = typer.Option(None, help="Augmented copies of every range image "
                                          "(rotate, scale, translate, flip, crop, skew). "
                                          "(default: 4)"),
    crop_width: int = typer.Option(None, help="Columns of the training window. (default: a "
                                   "quarter of the sensor's columns, 512 of 2048)"),
    normalize: str = typer.Option(None, help="mean-std (subtract the training means, divide by "
                                  "the stds) or mean (subtract only, as the paper). "
                                  "(default: mean-std)"),
    sensor: str = typer.Option(None, help="Sensor model of the scans: hdl64e, hdl32e, vlp16, "
                               "os1-128. (default: hdl64e)"),
    ordered: str = typer.Option(None, help="Rows of the un-shifted image from the beam order "
                                "(yes), from elevation (no), or as the format allows (auto). "
                                "(default: auto)"),
    box_grow: float = typer.Option(None, help="Grow KITTI boxes by this much in length and "
                                   "width, in metres. (default: 0.4)"),
    box_region: str = typer.Option(None, help="Points KITTI boxes label: image (those in the "
                                   "camera image, as the paper) or columns (also the ground "
                                   "below the image, between its left and right edges). "
                                   "(default: image)"),
    box_uncertain: str = typer.Option(None, help="Misc boxes and DontCare regions: static (as "
                                      "the paper) or ignore (left out of the loss). "
                                      "(default: static)"),
    insert_objects: bool = typer.Option(
        None, "--insert-objects/--no-insert-objects", help="Insert simulated vehicles, "
        "people and cyclists and real objects cut from the other training scans into the "
        "training scans, ray-cast along their own beams (training.insert in config.yaml "
        "holds the settings). (default: --no-insert-objects)"),
    workers: int = typer.Option(None, help="Data-loader worker processes making the images "
                                "(0 = in the training process). (default: 0)"),
    threads: int = typer.Option(None, help="Torch CPU threads. On a machine whose cores are "
                                "busy with other work, 1 can be much faster than the default "
                                "(one per core). (default: torch's)"),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its "
                                "last finished epoch (last.pt) with its saved configuration; "
                                "only --device, --workers and --threads may be changed."),
    progress: bool = typer.Option(True, "--progress/--no-progress",
                                  help="Show a progress bar."),
    config: Path = typer.Option(None, "--config", help="Start from the config.yaml a previous "
                                "training run wrote; options given here replace its values."),
) -> None:
    """Train a network that predicts, per range-image pixel, the probability that it shows a
    movable object. Writes checkpoints after every epoch (last.pt to resume, best.pt for
    evaluate/predict/export), the history and a training-curve picture."""
    from pydantic import ValidationError

    from dynmap.errors import DataError
    from dynmap.io.readers import detect_format
    from dynmap.model.samples import parse_channels
    from dynmap.pipeline.train import (
        MixSource,
        TrainRunConfig,
        init_from_architecture,
        load_run_config,
        train_run,
    )

    given = dict(model=model, epochs=epochs, batch_size=batch_size, lr=lr,
                 weight_decay=weight_decay, class_weights=class_weights, seed=seed, loss=loss,
                 object_balance=object_balance,
                 channel_dropout=_channel_dropout(channel_dropout), column_mix=column_mix,
                 camera_shift=camera_shift,
                 device=device, workers=workers, threads=threads, normalize=normalize,
                 augment=augment,
                 origin_shifts=origin_shifts, augment_per_image=augment_per_image,
                 crop_width=crop_width, model_kwargs=_model_args(model_arg),
                 init_from=init_from)
    try:
        if channels is not None:
            given["channels"] = list(parse_channels(channels))
        run = dict(data=None if data is None else str(data), format=format,
                   val_data=None if val_data is None else str(val_data), val_split=val_split,
                   train_list=None if train_list is None else str(train_list),
                   val_list=None if val_list is None else str(val_list), max_scans=max_scans,
                   max_val_scans=max_val_scans, sensor=sensor, ordered=ordered,
                   box_grow=box_grow, box_region=box_region, box_uncertain=box_uncertain,
                   mix=(_mix_sources(mix) + _mix_sources(mix_synthetic, bank=False)) or None)
        training = {k: v for k, v in given.items() if v is not None}
        run = {k: v for k, v in run.items() if v is not None}
        if config is not None and not resume:
            base = load_run_config(config)
            run = {**base.model_dump(exclude={"training"}), **run}
            training = {**base.training.model_dump(), **training}
        elif init_from is not None and not resume:
            # a fine-tune's network and inputs are its checkpoint's unless given otherwise
            training = {**init_from_architecture(init_from), **training}
        if resume:
            saved = load_run_config(out)
            diff = [k for k, v in run.items() if getattr(saved, k) != v and k != "mix"]
            if "mix" in run and [MixSource(**m) for m in run["mix"]] != saved.mix:
                diff.append("mix")
            diff += [k for k, v in training.items() if k not in _MAY_CHANGE_ON_RESUME
                     and getattr(saved.training, TRAINING_OPTIONS[k]) != v]
            if insert_objects is not None and saved.training.insert.enabled != insert_objects:
                diff.append("insert_objects")
            if diff:
                fail(f"--resume continues {out} with its saved configuration; these options "
                     f"differ from it: {', '.join(sorted(diff))}")
            summary = train_run(None, out, resume=True, device=training.get("device"),
                                workers=training.get("workers"),
                                threads=training.get("threads"), progress=progress)
        else:
            if "data" not in run:
                fail("--data is required (the folder of labelled scans to train on), or "
                     "--config FILE of a previous run")
            if "format" not in run:
                run["format"] = detect_format(run["data"])
            if run["format"] not in ("kitti-object", "semantickitti"):
                fail(f"training needs labelled data: --format kitti-object or semantickitti "
                     f"(the folder looks like {run['format']!r})")
            if insert_objects is not None:
                training["insert"] = {"enabled": insert_objects}
            cfg = TrainRunConfig(**run, training=training)
            summary = train_run(cfg, out, progress=progress)
    except ValidationError as exc:
        fail("invalid option: " + "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}"
                                            for e in exc.errors()))
    except (DataError, ValueError) as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        from dynmap.cli.mapping import interrupted

        interrupted(out, out / "last.pt", f"dynmap train --out {out} --resume")
    if not summary["main"]:
        return
    best = summary["best_epoch"]
    typer.echo(f"trained {summary['epochs']} epochs; best epoch {best}; files in {out} "
               f"(best.pt for dynmap evaluate / predict / export)")
