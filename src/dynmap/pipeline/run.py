"""``dynmap run`` and ``dynmap demo``: the whole pipeline, its report and its pictures."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

from dynmap.config import save_config
from dynmap.pipeline.mapping import MapRunConfig, RunResults, make_run_config, run_maps
from dynmap.pipeline.report import Section, Table, write_report

log = logging.getLogger(__name__)

PAPER_HZ = 20.0
#: the stages of the online pipeline, in order (map insertion is the dynmap map's)
STAGES = (("read", "read scan"), ("projection", "projection + modalities"),
          ("inference", "network"), ("back-projection", "back-projection"),
          ("normals", "normals + no-return beams"), ("insert dynmap", "map insertion"))


def _results(results: RunResults | dict[str, Any]) -> RunResults:
    return results if isinstance(results, RunResults) else RunResults.model_validate(results)


def timing_table(results: RunResults | dict[str, Any]) -> Table:
    """Per-stage median and 95th percentile ms per scan and the resulting rate."""
    r = _results(results)
    t = r.timing_ms
    rows = []
    for key, label in STAGES:
        if key in t:
            rows.append([label, t[key].median_ms, t[key].p95_ms])
    pipe = r.pipeline_ms_per_scan
    if pipe.median:
        rows.append(["whole scan (sum of the stages)", pipe.median, pipe.p95])
        rows.append(["rate [Hz] from the sum (paper: 20 Hz on a GTX 980)", 1e3 / pipe.median,
                     1e3 / pipe.p95])
    if r.stream_scans_per_second:
        rows.append(["rate [Hz] measured over the whole stream, every map included",
                     r.stream_scans_per_second, None])
    return Table(["stage", "median ms", "p95 ms"], rows,
                 formats={"median ms": "{:.1f}", "p95 ms": "{:.1f}"},
                 caption="Rate rows: scans per second at the median and at the 95th "
                         "percentile; map insertion overlaps the next scan's inference, so the "
                         "stream can run faster than the sum of the stages.")


def write_run_report(out: Path, results: RunResults | dict[str, Any], cfg: MapRunConfig,
                     title: str, intro: list[str]) -> tuple[Path, Path]:
    """``report.md`` and a self-contained ``report.html`` in ``out``."""
    import yaml

    r = _results(results)
    sections = [Section("What this is", text=intro)]
    res = Section("Maps compared")
    if r.labelled_scans:
        res.text.append(
            f"{r.scans} scans, {r.labelled_scans} with ground-truth labels. "
            "**dynamic cells removed**: share of ground-truth dynamic cells (movable objects, "
            "parked or moving) that the static map (m = α/(α+β) ≥ 0.5) does not contain — the "
            "paper's 95.66 % vs 78.25 %. **static cells kept**: share of ground-truth static "
            "cells it keeps (cells holding both kinds of points are left out of both). SA/DA/"
            "AA/HA: the Dynamic Map Benchmark's per-point figures (a point is kept when its "
            "cell is static). ms / scan: time of that method's own work per scan on this "
            "machine (projection and inference are charged to every method that needs them).")
    else:
        res.text.append(f"{r.scans} scans; no labels, so no accuracy figures.")
    res.tables.append(r.comparison_table())
    for name, why in r.skipped.items():
        res.text.append(f"`{name}` skipped: {why}")
    for note in r.notices:
        res.text.append(f"Note: {note}")
    iou = r.network_iou
    if iou:
        res.text.append(
            f"Network IoU on the labelled points (static / dynamic / mean): "
            f"{iou.iou_static:.3f} / {iou.iou_dynamic:.3f} / {iou.iou_mean:.3f} "
            "(paper, KITTI object, rangeDiff+intensity+height: 0.965 / 0.695 / 0.830).")
    sections.append(res)
    tables = r.objective_tables()
    if tables:
        sections.append(Section(
            "Both objectives", text=[
                "A static map can aim at either of two things. **Movable** (the paper's): "
                "every object that can move is dynamic, parked cars too, so the map should "
                "leave them out. **Moving** (the Dynamic Map Benchmark's): only what moved "
                "during the drive is dynamic (SemanticKITTI's moving classes, and the ego "
                "vehicle's own points), so parked cars belong in the map. Each table scores "
                "every map under one objective; the benchmark's **point rule** counts a "
                "labelled point as kept when a point of the map's cleaned cloud lies within "
                "the threshold, as the benchmark's evaluator does; the **cell rule** when "
                "its cell is static. `fused` is the map for the moving objective (EM with "
                "the network's p as each beam's prior); `dynmap` the map for the movable "
                "one."],
            tables=tables, side_by_side=True))
    pics = r.pictures
    fig = Section("Pictures")
    for f in r.figures:
        fig.figures.append((f.path, f"Fig. 1: range image of scan {f.frame} (blue near, "
                                    "red far) and the predicted dynamic probability"))
    if "mean_probability" in pics:
        fig.figures.append((pics["mean_probability"], "Fig. 4: mean predicted probability of the "
                            "highest occupied cell per column, top view (blue dynamic, red "
                            "static)"))
    for objective in ("movable", "moving"):
        if f"dynamic_removal_{objective}" in pics:
            fig.figures.append((pics[f"dynamic_removal_{objective}"], f"Fig. 5, {objective} "
                                "objective: ground-truth dynamic cells, and per map the "
                                "dynamic cells it removed (green) and kept (red)"))
    if "static_map" in pics:
        fig.figures.append((pics["static_map"], "the static map, top view (largest occupancy "
                                                "ratio m = α/(α+β) per column)"))
    scene = _scene_top_view(cfg, out)
    if scene is not None:
        fig.figures.insert(0, (scene, "the simulated drive from above (dynmap simulate): the "
                                      "trajectory, the static world, the parked and the "
                                      "moving objects"))
    sections.append(fig)
    if r.timing_ms:
        sections.append(Section("Speed", text=[
            "Per-stage wall-clock time per scan of the online pipeline (read → projection → "
            "network → back-projection → insertion into the dynmap map), on this machine, "
            f"median and 95th percentile; peak memory of the process "
            f"{r.peak_rss_MB:.0f} MB."], tables=[timing_table(r)]))
    sections.append(Section("Configuration", code=[yaml.safe_dump(
        cfg.model_dump(mode="json"), sort_keys=False)]))
    return write_report(out, title, sections)


def _scene_top_view(cfg: MapRunConfig, out: Path) -> str | None:
    """The simulator's top view of the drive (``pictures/scene_top.png`` beside a simulated
    benchmark sequence, or two levels above a simulated SemanticKITTI sequence), copied into
    ``out/pictures``; None for data that was not simulated."""
    import shutil

    data = Path(cfg.data)
    for folder in (data, *data.parents[:2]):
        src = folder / "pictures" / "scene_top.png"
        if src.is_file() and (folder / "scene.json").is_file():
            rel = "pictures/scene_top.png"
            (out / "pictures").mkdir(parents=True, exist_ok=True)
            if src.resolve() != (out / rel).resolve():
                shutil.copyfile(src, out / rel)
            return rel
    return None


def run_pipeline(cfg: MapRunConfig, out: str | Path, resume: bool = False,
                 progress: bool = True, title: str | None = None,
                 intro: list[str] | None = None, overwrite: bool = False) -> dict[str, Any]:
    """``dynmap run``: stream the scans through projection, network and map, then write the
    maps, per-scan probabilities, ``metrics.json`` and the report (``resume``,
    ``overwrite``: as for :func:`~dynmap.pipeline.mapping.run_maps`)."""
    out = Path(out)
    metrics = run_maps(cfg, out, resume=resume, progress=progress, overwrite=overwrite)
    write_run_report(out, metrics, cfg, title or f"dynmap run: {cfg.data}", intro or [
        f"`dynmap run` on `{cfg.data}` ({cfg.format}) with the `{cfg.model}` model and the "
        f"`{cfg.describe_preset()}` map preset."])
    return metrics


DEMO_METHODS = ["dynmap", "all-static", "em", "fused", "oracle", "paper", "paper-static",
                "octomap", "dufomap"]


def run_demo(out: str | Path, scans: int = 80, seed: int = 7, model: str = "light",
             methods: list[str] | None = None, progress: bool = True) -> dict[str, Any]:
    """``dynmap demo``: simulate the parking lot (a seed the shipped model never saw), map it
    with the shipped model and the baselines, evaluate against the exact ground truth, print
    the table and write the report."""
    from dynmap.pipeline.simulate import simulate

    out = Path(out)
    t0 = time.perf_counter()
    sim_dir = out / "world"
    if not (sim_dir / "scene.json").exists():
        log.info("simulating the parking lot: %d scans, seed %d → %s", scans, seed, sim_dir)
        simulate("parking-lot", scans, seed, sim_dir, kitti_object=False, progress=progress,
                 overwrite=True)
    cfg = make_run_config(data=str(sim_dir / "sequences" / "00"), format="semantickitti",
                          methods=methods or DEMO_METHODS, model=model,
                          save_probabilities=True, figure_scans=2)
    metrics = run_maps(cfg, out, progress=progress, overwrite=True)  # the demo re-runs
    save_config(out / "config.yaml", cfg)
    intro = [
        "The demo simulates a drive through the synthetic parking lot (the paper's mapping "
        f"experiment: parked cars, cars that drive or park, pedestrians, a cyclist; seed "
        f"{seed}, which the shipped model was not trained on), predicts for every point the "
        f"probability that it belongs to a movable object with the shipped `{model}` network, "
        "builds the counting grid map with those probabilities, and builds the baselines on "
        "the same scans: all points static (the paper's comparison map), Hähnel et al.'s EM, "
        "the same two maps with the paper's exact update, OctoMap and DUFOMap, and, as an "
        "upper bound, the map with ground-truth probabilities. Every map is scored against "
        "the simulator's exact labels.",
        f"Total time {time.perf_counter() - t0:.0f} s on this machine.",
    ]
    write_run_report(out, metrics, cfg, "dynmap demo: the synthetic parking lot", intro)
    return metrics


def table_text(results: RunResults | dict[str, Any]) -> str:
    """The comparison table as plain text, and the network's IoU where it was measured."""
    r = _results(results)
    lines = [r.comparison_table().plain()]
    for table in r.objective_tables():
        lines += ["", table.caption, table.plain()]
    for note in r.notices:
        lines.append(f"note: {note}")
    if r.network_iou:
        iou = r.network_iou
        lines.append(f"network IoU static {iou.iou_static:.3f}  dynamic {iou.iou_dynamic:.3f}  "
                     f"mean {iou.iou_mean:.3f}")
    return "\n".join(lines)


__all__ = ["run_demo", "run_pipeline", "table_text", "timing_table", "write_run_report"]
