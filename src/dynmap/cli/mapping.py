"""`dynmap map`, `dynmap compare` and `dynmap run`: counting grid maps of the static world.

The three commands share their options (:data:`RUN_OPTIONS`), generated from the fields of
:class:`~dynmap.pipeline.mapping.config.MapRunConfig` (defaults and help text), so the
command line and the configuration cannot drift apart. ``--config FILE`` starts from the
``config.yaml`` a previous run wrote; options given on the command line replace its values.
"""

from __future__ import annotations

import functools
import inspect
from pathlib import Path
from typing import Any

import typer

from dynmap.cli.app import app, fail

_DATA_HELP = "Dataset folder (a SemanticKITTI sequence, KITTI object, a folder of scans with poses, a Dynamic Map Benchmark folder, or a ROS bag)."  # noqa: E501


def _field(path: str):
    """The pydantic field behind ``path`` (``"stride"``, ``"mapping.voxel_size"``)."""
    from dynmap.mapping.config import MapConfig
    from dynmap.pipeline.mapping.config import MapRunConfig

    section, _, name = path.rpartition(".")
    model = MapConfig if section == "mapping" else MapRunConfig
    return model.model_fields[name]


#: option name -> (type, the config field it sets, extra help); default and help come from
#: the field. ``export`` is the comma-separated ``exports`` list.
CONFIG_OPTIONS: dict[str, tuple[Any, str, str]] = {
    "format": (str, "format", "semantickitti, kitti-object, folder, dmb, rosbag, nuscenes, "
               "or auto."),
    "preset": (str, "preset", "dynmap (stops clearing near the surface a beam hit, hits "
               "win within a scan) or paper (eqs. 2-4 exactly)."),
    "voxel_size": (float, "mapping.voxel_size", ""),
    "max_range": (float, "mapping.max_range", ""),
    "no_return_range": (float, "mapping.no_return_range", "Default: the preset's (30 m "
                        "for dynmap)."),
    "first_scan": (int, "first_scan", ""),
    "max_scans": (int, "max_scans", ""),
    "stride": (int, "stride", ""),
    "checkpoint_every": (int, "checkpoint_every", "For --resume."),
    "segments": (bool, "segments", ""),
    "backend": (str, "backend", ""),
    "sensor": (str, "sensor", "hdl64e, hdl32e, vlp16, os1-128."),
    "ordered": (str, "ordered", ""),
    "threads": (int, "threads", ""),
    "insert_threads": (int, "insert_threads", ""),
    "poses": (str, "poses", "data or kiss-icp."),
    "topic": (str, "topic", "Needed when the bag has several."),
    "missing_intensity": (str, "missing_intensity", ""),
    "export": (str, "exports", "Comma-separated: labels, pcd, dmb (every method's kept "
               "points as the Dynamic Map Benchmark's <name>_output.pcd)."),
    "dmb_out": (str, "dmb_folder", ""),
    "point_threshold": (float, "point_threshold", ""),
    "model_without_intensity": (str, "model_without_intensity", ""),
}

#: options that are not configuration: how and where a run goes
RUN_ONLY_OPTIONS: dict[str, tuple[Any, Any]] = {
    "config": (Path, typer.Option(None, "--config", help="Start from the config.yaml a "
                                  "previous run wrote; options given here replace its "
                                  "values.")),
    "resume": (bool, typer.Option(False, "--resume", help="Continue a killed run in --out "
                                  "from its last checkpoint (same options).")),
    "overwrite": (bool, typer.Option(False, "--overwrite", help="Replace the results of an "
                                     "earlier run in --out (without it such a folder is "
                                     "refused, so that two runs never mix).")),
    "progress": (bool, typer.Option(True, "--progress/--no-progress",
                                    help="Show a progress bar.")),
    "ray": (bool, typer.Option(False, "--ray", help="Build the maps on Ray: chunks of scans "
                               "in parallel tasks, partial maps summed in a tree. Starts a "
                               "local Ray with --workers CPUs unless --ray-address is given.")),
    "ray_address": (str, typer.Option(None, "--ray-address", help="Ray cluster to run on "
                                      "(e.g. auto, ray://head:10001); implies --ray. Every "
                                      "node must see --data and --out at the same paths.")),
    "workers": (int, typer.Option(2, help="With --ray: chunk tasks at once (CPUs of a local "
                                  "Ray).")),
    "chunk_size": (int, typer.Option(None, help="With --ray: scans per task (default: about "
                                     "4 chunks per worker, at most 100).")),
    "shards": (int, typer.Option(1, help="With --ray: split the maps by block over N "
                                 "reducers, each writing maps/METHOD/shard_KK.npz (for maps "
                                 "too large for one process); 1 writes maps/METHOD.npz.")),
}

OPT_RAY_ADDRESS = RUN_ONLY_OPTIONS["ray_address"][1]
OPT_WORKERS = RUN_ONLY_OPTIONS["workers"][1]
OPT_CHUNK = RUN_ONLY_OPTIONS["chunk_size"][1]


def _config_option(name: str, annotation: Any, path: str, extra: str):
    field = _field(path)
    default = None if name == "export" else field.default
    help_text = " ".join(t for t in (field.description or "", extra) if t)
    return typer.Option(default, help=help_text)


def run_options(command):
    """Give a command function the shared options (config-backed and run-only) after its
    own; the function receives them all as keyword arguments."""
    own = [p for p in inspect.signature(command).parameters.values()
           if p.kind is not inspect.Parameter.VAR_KEYWORD]
    shared = [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, annotation=ann,
                                default=_config_option(name, ann, path, extra))
              for name, (ann, path, extra) in CONFIG_OPTIONS.items()]
    shared += [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, annotation=ann,
                                 default=opt) for name, (ann, opt) in RUN_ONLY_OPTIONS.items()]
    # typer passes the click context here: which options the user gave
    shared.append(inspect.Parameter("ctx", inspect.Parameter.KEYWORD_ONLY,
                                    annotation=typer.Context))

    @functools.wraps(command)
    def wrapper(**kwargs):
        return command(**kwargs)

    wrapper.__signature__ = inspect.Signature(own + shared)
    return wrapper


def _given(options: dict[str, Any], name: str) -> bool:
    """The user gave option ``name`` on the command line (or in the environment)."""
    source = options["ctx"].get_parameter_source(name)
    # typer brings its own click: compare by name, not with click's enum
    return source is not None and source.name not in ("DEFAULT", "DEFAULT_MAP")


def make_config(options: dict[str, Any], command_fields: dict[str, Any]):
    """The run's :class:`MapRunConfig`: ``--config`` FILE (if given) under the options given
    on the command line; without a file, every option with its default, and the command's
    own settings (``command_fields``: methods, model, …) on top.

    ``command_fields`` values are applied only when given (a None value means "not given")
    where a file is used."""
    from dynmap.mapping.config import MapConfig, map_config
    from dynmap.pipeline.mapping.config import load_run_config, make_run_config

    file = options.get("config")
    top: dict[str, Any] = {}
    mapping: dict[str, Any] = {}
    for name, (_, path, _) in CONFIG_OPTIONS.items():
        if file is not None and not _given(options, name):
            continue
        value = options[name]
        if name == "export":
            value = [e.strip() for e in (value or "").split(",") if e.strip()]
        if path.startswith("mapping."):
            if value is not None or file is not None:
                mapping[path.split(".", 1)[1]] = value
        else:
            top[path] = value
    if options.get("data") is not None:
        top["data"] = str(options["data"])
    for key, value in command_fields.items():
        if value is not None or file is None:
            top[key] = str(value) if isinstance(value, Path) else value
    if file is not None:
        saved = load_run_config(file)
        if mapping or "preset" in top:
            # a new --preset starts the mapping section from that preset
            base = map_config(top["preset"]) if "preset" in top else saved.mapping
            top["mapping"] = MapConfig(**{**base.model_dump(), **mapping})
        return load_run_config(file, **top)
    if "data" not in top:
        fail("--data is required (or --config FILE of a previous run)")
    return make_run_config(**top, mapping=map_config(top["preset"], **mapping))


def _ray_options(options: dict[str, Any]):
    """RayOptions when --ray or --ray-address is given, else None (Ray is not imported)."""
    if not (options["ray"] or options["ray_address"]):
        return None
    if options["resume"]:
        fail("--resume is for single-process runs; a Ray run retries failed workers instead")
    from dynmap.pipeline.distributed import RayOptions

    try:
        return RayOptions(address=options["ray_address"], workers=options["workers"],
                          chunk_size=options["chunk_size"], shards=options["shards"])
    except ValueError as exc:
        fail(str(exc))


def interrupted(out: Path, checkpoint: Path, resume_hint: str) -> None:
    """Ctrl-C: say what is left and how to go on (exit status 130)."""
    if checkpoint.exists():
        typer.secho(f"interrupted: the last checkpoint is in {checkpoint.parent}; continue "
                    f"with {resume_hint}", fg=typer.colors.YELLOW, err=True)
    else:
        typer.secho(f"interrupted before the first checkpoint: nothing in {out} to resume; "
                    "start the command again (with --overwrite)", fg=typer.colors.YELLOW,
                    err=True)
    raise typer.Exit(130)


def _run(cfg, options: dict[str, Any], report: bool) -> dict:
    from dynmap.errors import DataError
    from dynmap.pipeline.run import run_pipeline, table_text, write_run_report

    out, resume, progress = options["out"], options["resume"], options["progress"]
    overwrite = options["overwrite"]
    if resume and overwrite:
        fail("--resume continues the run in --out, --overwrite replaces it: give one")
    ray_opts = _ray_options(options)
    try:
        if ray_opts is not None:
            from dynmap.pipeline.distributed import run_maps_ray, run_pipeline_ray

            if report:
                metrics = run_pipeline_ray(cfg, out, ray_opts, progress=progress,
                                           overwrite=overwrite)
            else:
                metrics = run_maps_ray(cfg, out, options=ray_opts, progress=progress,
                                       overwrite=overwrite)
                write_run_report(out, metrics, cfg, f"dynmap map: {cfg.data}",
                                 [f"Map of `{cfg.data}` built with {', '.join(cfg.methods)} "
                                  "on Ray."])
        elif report:
            metrics = run_pipeline(cfg, out, resume=resume, progress=progress,
                                   overwrite=overwrite)
        else:
            from dynmap.pipeline.mapping import run_maps

            metrics = run_maps(cfg, out, resume=resume, progress=progress, overwrite=overwrite)
            write_run_report(out, metrics, cfg, f"dynmap map: {cfg.data}",
                             [f"Map of `{cfg.data}` built with {', '.join(cfg.methods)}."])
    except (DataError, ValueError, FileExistsError, FileNotFoundError) as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        interrupted(out, out / "checkpoint" / "state.json", "the same command and --resume")
    typer.echo(table_text(metrics))
    typer.echo(f"results in {out} (metrics.json, comparison.md, static_map.ply/.pcd, "
               "maps/, pictures/, report.html)")
    return metrics


def _config(options: dict[str, Any], command_fields: dict[str, Any]):
    from pydantic import ValidationError

    from dynmap.errors import DataError

    try:
        return make_config(options, command_fields)
    except ValidationError as exc:
        fail("invalid option: " + "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}"
                                            for e in exc.errors()))
    except (DataError, ValueError) as exc:
        fail(str(exc))


def _run_command(options: dict[str, Any], out: Path, data: Path | None, model: str,
                 methods: list[str], methods_option: str, save_probabilities: bool) -> None:
    """``compare`` and ``run``: with ``--config``, the model and methods only where given
    (``methods_option`` is the option that chooses them)."""
    options.update(out=out, data=data)
    file = options["config"] is not None
    fields = {"model": model if not file or _given(options, "model") else None,
              "methods": methods if not file or _given(options, methods_option) else None,
              "save_probabilities": None if file else save_probabilities}
    _run(_config(options, fields), options, report=True)


@app.command("map")
@run_options
def map_command(
    out: Path = typer.Option(..., "--out", "-o", help="Output folder."),
    data: Path = typer.Option(None, help=_DATA_HELP),
    model: str = typer.Option(None, help="Predict p with this network: light, adapnet, or a "
                              "checkpoint / ONNX path."),
    probabilities: Path = typer.Option(None, help="Folder of per-scan probabilities "
                                       "(NNNNNN.npy, as `dynmap predict` writes)."),
    all_static: bool = typer.Option(False, "--all-static", help="p = 0 for every point: the "
                                    "paper's comparison map."),
    em: bool = typer.Option(False, "--em", help="Hähnel et al.'s EM instead of p."),
    oracle: bool = typer.Option(False, "--oracle", help="p from the ground-truth labels."),
    **options: Any,
) -> None:
    """Build one counting grid map of the static world (α/β per cell, the paper's eqs. 2-4)
    with probabilities from a network (--model), from files (--probabilities), all static
    (--all-static), from EM (--em) or from labels (--oracle). Writes the map (maps/*.npz),
    static_map.ply/.pcd, pictures, and metrics.json where the data has labels."""
    chosen = [name for name, on in (("model", model is not None),
                                    ("probabilities", probabilities is not None),
                                    ("all-static", all_static), ("em", em),
                                    ("oracle", oracle)) if on]
    options.update(out=out, data=data)
    fields: dict[str, Any] = {"model": model, "probabilities": probabilities,
                              "methods": None, "save_probabilities": False}
    if options["config"] is None or chosen:
        if len(chosen) != 1:
            fail("give exactly one of --model, --probabilities, --all-static, --em, --oracle")
        fields["methods"] = [{"model": "dynmap", "probabilities": "dynmap"}.get(chosen[0],
                                                                                chosen[0])]
    elif options["config"] is not None:
        fields["save_probabilities"] = None
    _run(_config(options, fields), options, report=False)


@app.command()
@run_options
def compare(
    out: Path = typer.Option(..., "--out", "-o", help="Output folder."),
    data: Path = typer.Option(None, help=_DATA_HELP),
    model: str = typer.Option("light", help="Network for the predicted p."),
    methods: str = typer.Option(
        "dynmap,all-static,em,fused,oracle,paper,paper-static,octomap,dufomap",
        help="Comma-separated: dynmap, all-static, em, fused (EM with the network's p as "
             "prior: the map of the moving objective), oracle (needs labels), paper, "
             "paper-static, octomap, dufomap (peers are skipped when not installed)."),
    **options: Any,
) -> None:
    """Run several mapping methods on the same scans in one pass and print and save one
    table: method, dynamic cells removed, static cells kept, SA, DA, AA, HA, ms per scan,
    map memory (comparison.md, comparison.csv, metrics.json, report.html)."""
    names = [m.strip() for m in methods.split(",") if m.strip()]
    _run_command(options, out, data, model, names, "methods", save_probabilities=False)


@app.command()
@run_options
def run(
    out: Path = typer.Option(..., "--out", "-o", help="Output folder."),
    data: Path = typer.Option(None, help=_DATA_HELP),
    model: str = typer.Option("light", help="Network: light (ships with dynmap), adapnet, or "
                              "a checkpoint / ONNX path."),
    baselines: bool = typer.Option(False, help="Also build the all-static, EM and fused maps "
                                   "(and OctoMap/DUFOMap where installed) for comparison."),
    **options: Any,
) -> None:
    """The whole pipeline: stream the scans once through projection, the network,
    back-projection and map insertion; write the static map and its exports, per-scan
    probabilities (probabilities/NNNNNN.npy), metrics.json (network IoU and map figures
    where labels exist), and report.md / report.html with pictures and per-stage timing."""
    names = ["dynmap"] + (["all-static", "em", "fused", "octomap", "dufomap"] if baselines
                          else [])
    _run_command(options, out, data, model, names, "baselines", save_probabilities=True)
