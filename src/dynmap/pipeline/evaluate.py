"""``dynmap evaluate``: how well a trained model segments labelled scans (METHOD.md §5).

IoU is computed on **points**, not pixels: each scan is projected, the network predicts a
probability per pixel, and every point gets a probability from the pixels: by default the
pixels are averaged over the scan's segments (:mod:`dynmap.segments`) and each point takes
the mean of its nearest pixels in range (:mod:`dynmap.backprojection`); with
``segments=False`` each point takes its own pixel's (so several points sharing a pixel share
its prediction). A point counts as dynamic when
p > 0.5; points labelled 2 (ignore: unlabeled classes, KITTI points outside the camera
image) are left out; points with no pixel in the view (beyond the vertical field of view, or
outside the camera window) count as predicted static and are reported.

Views: the camera window for ``kitti-object`` data (its labels exist only there), the full
360° image for ``semantickitti`` data.

Besides the pooled IoU (static, dynamic, mean) it reports, with the definitions of
:data:`dynmap.evaluation.results.DEFINITIONS` (also written into ``metrics.json``): the IoU of
every scan, per movable class and type the share of points found (recall; a binary network
predicts no class, so there is no per-class IoU) and the share of objects found (≥ 50 % of
their points), the pooled false-positive rate (and, for SemanticKITTI, per static class), the
IoU per distance band from the sensor (0–10, 10–20, 20–40, > 40 m), and the calibration of p
(ECE over 15 equal-width bins, Brier score, reliability diagram). A point's class comes from
the grown KITTI box it lies in (its ``type``) or from its SemanticKITTI class id.

Output of one dataset (``OUT``)::

    metrics.json        :class:`Evaluation`: the pooled IoU (``iou_static``, ``iou_dynamic``,
                        ``iou_mean``, ``confusion_matrix`` [[TN, FP], [FN, TP]] with rows =
                        true class), per scan, per class/type/band, calibration, objects
    report.md/.html     the tables and pictures
    reliability.png     the reliability diagram
    thresholds.png      the pooled IoU against the decision threshold on p
    figures/NNNNNN.png  the paper's Fig. 1 for a few frames: camera image (where present)
                        with the points' p and their ground truth, range image, p, truth
    config.yaml         what was evaluated, with which settings

Several datasets (:func:`evaluate_datasets`): one such folder per dataset under ``OUT/NAME``,
and in ``OUT`` a ``metrics.json`` (:class:`EvaluationSet`: every dataset's results and the
counts of all of them pooled), ``report.md``/``.html`` and the pooled reliability diagram.
A cross-validation (:func:`evaluate_folds`) has the same layout, one folder per fold: each
fold's model on the frames it was not trained on (``frames``: a frame-id list), all pooled.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from pydantic import Field

from dynmap.config import Strict, save_config
from dynmap.errors import DataError
from dynmap.evaluation.calibration import DEFAULT_BINS
from dynmap.evaluation.objects import (
    kitti_box_objects,
    semantickitti_objects,
    semantickitti_static_index,
    semantickitti_type_index,
)
from dynmap.evaluation.results import (
    DEFINITIONS,
    BandIoU,
    Breakdown,
    Calibration,
    ClassRecall,
    EvaluationTally,
    IoUInterval,
    ObjectFound,
    ScanIoU,
    SectorIoU,
    StaticClassFP,
    ThresholdSweep,
)
from dynmap.io.atomic import atomic_write_text
from dynmap.io.frame import Frame
from dynmap.model.labels import pixel_labels
from dynmap.model.samples import ViewInput, view_for
from dynmap.pipeline.outdir import EVALUATE_OUTPUTS, check_output_folder
from dynmap.pipeline.predict import InferenceSetup, check_inference_options, open_inference
from dynmap.pipeline.progress import SCANS_PER_S, progress_bar, short_label
from dynmap.pipeline.report import Section, Table, write_report
from dynmap.pipeline.train import FORMAT_KINDS, labelled_ids, make_labeler, select_frames

COMPUTED_ON = ("points: every point gets its pixel's p(dynamic) by back-projection; "
               "dynamic where p > threshold; label 2 (ignore) left out; points without a "
               "pixel in the view count as static")
#: ``EvaluationSet.model`` of a cross-validation (each fold has its own model)
PER_FOLD = "one per fold"
#: Fig. 1 pictures drawn per dataset by default (frames evenly spread over the evaluated).
DEFAULT_FIGURES = 3


class Evaluation(Strict):
    """The results of one model on one dataset (``metrics.json``); see DEFINITIONS."""

    name: str = Field(description="Short name of the dataset (the folder's, by default).")
    iou_static: float | None = Field(description="Pooled static IoU (None: undefined).")
    iou_dynamic: float | None = Field(description="Pooled dynamic IoU.")
    iou_mean: float | None = Field(description="Mean of the defined IoUs.")
    confusion_matrix: list[list[int]] = Field(description="[[TN, FP], [FN, TP]].")
    confusion_matrix_layout: str
    computed_on: str
    threshold: float = Field(description="Dynamic where p > threshold.")
    points_evaluated: int = Field(description="Labelled points (label 0 or 1).")
    points_ignored: int = Field(description="Points labelled 2 (ignore).")
    points_without_pixel: int = Field(description="Labelled points with no pixel in view.")
    scans: int
    format: str
    view: str = Field(description="camera or full.")
    label_source: str = Field(description="boxes (KITTI object) or semantic.")
    model: str
    backend: str
    channels: list[str]
    means: list[float]
    intensity_mean_override: float | None
    sensor: str
    segments: bool = Field(description="p averaged over each scan's segments after the "
                           "network (dynmap.segments), points given the mean p of their "
                           "nearest pixels (dynmap.backprojection); False: the network's p "
                           "per pixel.")
    post_processing: dict | None = Field(None, description="The settings of those two "
                                         "steps: {segments: {angle_deg, ground_m, "
                                         "max_length_m, max_height_m}, knn: {k, window, "
                                         "sigma, cutoff_m, everywhere}}, null for a step "
                                         "that is off.")
    ordered: bool
    ordered_fallback_scans: int = Field(0, description="Scans whose beams could not be "
                                        "recovered from the point order (e.g. cropped to the "
                                        "camera's view) and took the unordered projection.")
    data: str
    frames: str | None = Field(None, description="The frame-id list evaluated (all labelled "
                               "frames when None).")
    per_scan: list[ScanIoU]
    false_positive_rate: float | None = Field(description="FP / (TN + FP).")
    per_class: list[ClassRecall]
    per_type: list[ClassRecall]
    per_band: list[BandIoU]
    per_sector: list[SectorIoU] | None = Field(None, description="IoU per azimuth sector "
                                               "(None in results written before it "
                                               "existed).")
    calibration: Calibration
    thresholds: ThresholdSweep | None = Field(None, description="The pooled IoU at every "
                                              "decision threshold (None in results written "
                                              "before it existed).")
    interval: IoUInterval | None = Field(None, description="Bootstrap interval of the "
                                         "pooled IoUs over the scans.")
    static_classes: list[StaticClassFP] | None
    objects: list[ObjectFound]
    figures: list[str] = Field(description="Fig. 1 pictures, relative to the folder.")
    definitions: dict[str, str]


class EvaluationSet(Strict):
    """One model on several datasets (``OUT/metrics.json`` of :func:`evaluate_datasets`), or
    one model per fold of a cross-validation (:func:`evaluate_folds`)."""

    model: str = Field(description="The model; for a cross-validation the words 'one per "
                       "fold' (each fold's entry in ``datasets`` names its own).")
    datasets: dict[str, Evaluation] = Field(description="Per dataset, by name.")
    pooled: Breakdown = Field(description="The counts of all datasets added up.")
    definitions: dict[str, str]


# ----------------------------------------------------------------------------- per frame


def _frame_classes(frame: Frame, labels: np.ndarray, box_grow: float) -> dict:
    """Per-point type, object and static-class indices of a frame (what is known)."""
    if frame.objects is not None and frame.calib is not None:
        owner, types = kitti_box_objects(frame.points, frame.objects, frame.calib, box_grow)
        point_type = np.full(len(owner), -1, dtype=np.int64)
        typed = (owner >= 0) & (labels == 1)
        point_type[typed] = types[owner[typed]]
        return {"point_type": point_type, "object_of_point": owner, "object_type": types}
    if frame.labels is not None:
        out = {"point_type": semantickitti_type_index(frame.labels),
               "static_class": semantickitti_static_index(frame.labels)}
        if frame.instances is not None:
            out["object_of_point"], out["object_type"] = semantickitti_objects(
                frame.labels, frame.instances)
        return out
    return {}


def _draw_frame(path: Path, frame: Frame, vi: ViewInput, p_win: np.ndarray, p: np.ndarray,
                labels: np.ndarray, title: str) -> None:
    """Fig. 1 of one frame (:func:`dynmap.viz.evaluation.save_frame_figure`)."""
    from dynmap.viz.evaluation import save_frame_figure

    crop = vi.crop
    h, w = vi.image.shape[0], crop.width
    truth = crop.apply(pixel_labels(labels, vi.image.pixel_point), 2)[:h, :w]
    camera = uv = point_p = point_truth = None
    if frame.image_path is not None and frame.calib is not None:
        import matplotlib.image as mpimg

        try:
            camera = mpimg.imread(frame.image_path)
        except (OSError, ValueError, SyntaxError) as exc:  # PIL's errors for broken PNGs
            raise DataError(frame.image_path, f"unreadable camera image ({exc})") from None
        uv_all, depth = frame.calib.project_velo_to_image(frame.points)
        with np.errstate(invalid="ignore"):
            seen = ((depth > 0) & (uv_all[:, 0] >= 0) & (uv_all[:, 0] < camera.shape[1])
                    & (uv_all[:, 1] >= 0) & (uv_all[:, 1] < camera.shape[0]))
        uv, point_p, point_truth = uv_all[seen], p[seen], labels[seen]
    save_frame_figure(path, title, crop.apply(vi.image.range)[:h, :w],
                      crop.apply(vi.image.valid, False)[:h, :w], p_win[:h, :w], truth, camera,
                      uv, point_p, point_truth)


# ----------------------------------------------------------------------------- one dataset


def _check_options(view: str, threshold: float, max_scans: int | None, threads: int | None,
                   ordered: str, figures: int, bins: int, box_grow: float) -> None:
    """Refuse nonsense option values before any work (ValueError naming the option)."""
    check_inference_options(view=view, threshold=threshold, max_scans=max_scans,
                            threads=threads, ordered=ordered, views=("auto", "camera", "full"))
    if figures < 0:
        raise ValueError(f"figures must be 0 or more, got {figures}")
    if bins < 1:
        raise ValueError(f"bins must be at least 1, got {bins}")
    if box_grow < 0:
        raise ValueError(f"box grow must be 0 m or more, got {box_grow}")


def _pick(ids: list[int], n: int) -> list[int]:
    """At most ``n`` of ``ids``, evenly spread (all of them when n >= len(ids))."""
    if n is None or n >= len(ids):
        return list(ids)
    if n <= 0:
        return []
    return [ids[i] for i in np.unique(np.linspace(0, len(ids) - 1, n).round().astype(int))]


def _listed(setup: InferenceSetup, ids: list[int], frames: str | Path) -> list[int]:
    """The labelled ``ids`` listed in the frame-id file ``frames`` (DataError where a listed
    frame is missing or has no labels: a held-out list must be evaluated whole)."""
    listed = select_frames(setup.reader, list(range(len(setup.reader))), str(frames))
    labelled = set(ids)
    unlabelled = [setup.reader.frame_ids[i] for i in listed if i not in labelled]
    if unlabelled:
        raise DataError(Path(frames), f"{len(unlabelled)} listed frames have no labels in "
                                      f"{setup.reader.root}, e.g. {unlabelled[:3]}")
    return listed


def _evaluate(setup: InferenceSetup, data: Path, out: Path, name: str, view: str,
              threshold: float, box_grow: float, max_scans: int | None, figures: int,
              bins: int, progress: bool, frames: str | Path | None = None
              ) -> tuple[Evaluation, EvaluationTally]:
    if setup.format not in FORMAT_KINDS:
        raise DataError(data, f"format {setup.format!r} has no labels to evaluate "
                              f"against; use {' or '.join(FORMAT_KINDS)}")
    kind = FORMAT_KINDS[setup.format]
    if view == "auto":
        view = view_for(kind, training=False)
    if view not in ("camera", "full"):
        raise ValueError(f"view must be auto, camera or full, not {view!r}")
    ids = labelled_ids(setup.reader, setup.format)
    if not ids:
        raise DataError(data, "no labelled scans to evaluate")
    if frames is not None:
        ids = _listed(setup, ids, frames)
    ids = _pick(ids, max_scans)
    drawn = set(_pick(ids, figures))
    labeler = make_labeler(box_grow)
    tally = EvaluationTally(threshold, bins)
    ignored = 0
    figure_files = []
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with progress_bar(progress, "[bold]evaluate[/] {task.description}", SCANS_PER_S) as bar:
        task = bar.add_task(short_label(data), total=len(ids), rate=0.0)
        for done, i in enumerate(ids, 1):
            frame = setup.reader[i]
            labels = labeler(frame)
            vi, p_win = setup.run(frame, view)
            p = setup.point_values(frame, vi, p_win)
            ignored += int((labels == 2).sum())
            tally.add_scan(frame.frame_id, labels, p, np.linalg.norm(frame.points, axis=1),
                           xy=frame.points[:, :2], **_frame_classes(frame, labels, box_grow))
            if i in drawn:
                rel = f"figures/{frame.frame_id}.png"
                (out / "figures").mkdir(exist_ok=True)
                _draw_frame(out / rel, frame, vi, p_win, p, labels,
                            f"{name} {frame.frame_id}  ({setup.model.path.name}, {view} view)")
                figure_files.append(rel)
            bar.update(task, advance=1, rate=done / max(time.perf_counter() - start, 1e-9))
    b = tally.summary()
    lm = setup.model
    ev = Evaluation(
        name=name, iou_static=b.pooled.iou_static, iou_dynamic=b.pooled.iou_dynamic,
        iou_mean=b.pooled.iou_mean, confusion_matrix=tally.confusion.tolist(),
        confusion_matrix_layout="rows: true static, dynamic; columns: predicted static, "
                                "dynamic ([[TN, FP], [FN, TP]])",
        computed_on=COMPUTED_ON, threshold=threshold, points_evaluated=b.points_evaluated,
        points_ignored=ignored, points_without_pixel=b.points_without_prediction,
        scans=len(ids), format=setup.format, view=view, label_source=kind,
        model=str(lm.path), backend=lm.backend, channels=list(lm.channels),
        means=list(map(float, lm.predictor.means or [])),
        intensity_mean_override=lm.meta.get("intensity_mean_override"),
        sensor=setup.sensor.name, segments=setup.segments,
        post_processing=setup.post_processing, ordered=setup.ordered,
        ordered_fallback_scans=setup.beams.fallbacks, data=str(data),
        frames=None if frames is None else str(frames), per_scan=tally.per_scan(),
        false_positive_rate=b.false_positive_rate,
        per_class=b.per_class, per_type=b.per_type, per_band=b.per_band,
        per_sector=b.per_sector, calibration=b.calibration, thresholds=b.thresholds,
        interval=b.interval,
        static_classes=b.static_classes,
        objects=b.objects, figures=figure_files, definitions=DEFINITIONS)
    atomic_write_text(out / "metrics.json", ev.model_dump_json(indent=1))
    _reliability_png(out / "reliability.png", b.calibration, f"{name}: {lm.path.name}")
    _thresholds_png(out / "thresholds.png", b.thresholds, threshold, f"{name}: {lm.path.name}")
    write_report(out, f"Evaluation of {lm.path.name} on {name}", _dataset_sections(ev))
    return ev, tally


def _reliability_png(path: Path, cal: Calibration, title: str) -> None:
    from dynmap.viz.evaluation import save_reliability_diagram

    save_reliability_diagram(path, np.array(cal.bin_edges), np.array(cal.count), cal.mean_p,
                             cal.observed_dynamic, cal.ece, title)


def _thresholds_png(path: Path, sweep: ThresholdSweep, used: float, title: str) -> None:
    from dynmap.viz.evaluation import save_threshold_curve

    save_threshold_curve(path, np.array(sweep.thresholds),
                         {k: getattr(sweep, k) for k in ("iou_static", "iou_dynamic",
                                                         "iou_mean")},
                         used, None if sweep.best_threshold is None
                         else (sweep.best_threshold, sweep.best_iou_dynamic), title)


def dataset_name(data: str | Path) -> str:
    """A short name for a dataset folder: ``kitti_object`` for ``…/kitti_object/training``,
    ``semantickitti-00`` for ``…/semantickitti/sequences/00``, else the folder's name."""
    path = Path(data).resolve()
    if path.name in ("training", "testing") and path.parent.name:
        return path.parent.name
    if path.parent.name == "sequences":
        return f"{path.parent.parent.name}-{path.name}"
    return path.name or "data"


def _options(model, format, backend, device, threshold, sensor, ordered, box_grow, max_scans,
             threads, intensity_mean, figures, bins, segments) -> dict:
    return {"model": str(model), "format": format, "backend": backend, "device": device,
            "threshold": threshold, "sensor": sensor, "ordered": ordered, "box_grow": box_grow,
            "max_scans": max_scans, "threads": threads, "intensity_mean": intensity_mean,
            "figures": figures, "bins": bins, "segments": segments}


def evaluate_dataset(model: str | Path, data: str | Path, out: str | Path,
                     format: str = "auto", view: str = "auto", backend: str = "auto",
                     device: str = "cpu", threshold: float = 0.5, sensor: str | None = None,
                     ordered: str = "auto", box_grow: float = 0.4,
                     max_scans: int | None = None, threads: int | None = None,
                     intensity_mean: float | str | None = None,
                     figures: int = DEFAULT_FIGURES, bins: int = DEFAULT_BINS,
                     name: str | None = None, progress: bool = True,
                     missing_intensity: str = "error", overwrite: bool = False,
                     frames: str | Path | None = None, segments: bool = True) -> Evaluation:
    """Evaluate ``model`` on the labelled scans of ``data`` into ``out`` (module docstring).

    Args:
        view: ``auto`` (camera for kitti-object, full for semantickitti), ``camera``, ``full``.
        max_scans: evaluate at most this many labelled scans (evenly spread).
        intensity_mean: replace the model's intensity mean (a number or ``"auto"``, see
            :func:`dynmap.pipeline.predict.open_inference`).
        figures: Fig. 1 pictures to draw (frames evenly spread); 0 = none.
        bins: reliability bins for the ECE.
        name: the dataset's name in reports (default :func:`dataset_name`).
        missing_intensity: see :func:`dynmap.pipeline.predict.open_inference`.
        overwrite: replace an earlier evaluation in ``out`` (else refused).
        frames: a file of frame ids (one per line): evaluate only those (e.g. the frames a
            model was not trained on); every listed frame must exist and have labels.
        segments: average p over each scan's segments after the network and back-project
            it by kNN (the default, as ``dynmap run`` does); False measures the network's p
            pixel by pixel.

    Raises:
        DataError: unreadable or unlabelled data, a bad frame list, ``out`` unusable.
        ValueError: bad options.
    """
    _check_options(view, threshold, max_scans, threads, ordered, figures, bins, box_grow)
    out = check_output_folder(out, EVALUATE_OUTPUTS, overwrite=overwrite)
    setup = open_inference(model, data, format, backend, device, sensor, ordered, threads,
                           export_to=out / "model.onnx" if backend == "onnx" else None,
                           intensity_mean=intensity_mean, missing_intensity=missing_intensity,
                           segments=segments)
    ev, _ = _evaluate(setup, Path(data), out, name or dataset_name(data), view, threshold,
                      box_grow, max_scans, figures, bins, progress, frames)
    save_config(out / "config.yaml", {
        **_options(model, setup.format, setup.model.backend, device, threshold,
                   setup.sensor.name, ordered, box_grow, max_scans, threads, intensity_mean,
                   figures, bins, segments), "data": str(data), "view": ev.view,
        "ordered": setup.ordered, "frames": ev.frames})
    return ev


def evaluate_run(model: str | Path, data: str | Path, out: str | Path, **options) -> dict:
    """:func:`evaluate_dataset` with its results as a plain dict (``metrics.json``)."""
    return evaluate_dataset(model, data, out, **options).model_dump(mode="json")


def _unique_names(datasets: Sequence[str | Path] | Mapping[str, str | Path],
                  ) -> dict[str, Path]:
    if isinstance(datasets, Mapping):
        return {str(k): Path(v) for k, v in datasets.items()}
    names: dict[str, Path] = {}
    for d in datasets:
        base = name = dataset_name(d)
        k = 2
        while name in names:
            name, k = f"{base}-{k}", k + 1
        names[name] = Path(d)
    return names


def evaluate_datasets(model: str | Path,
                      datasets: Sequence[str | Path] | Mapping[str, str | Path],
                      out: str | Path, format: str = "auto", view: str = "auto",
                      backend: str = "auto", device: str = "cpu", threshold: float = 0.5,
                      sensor: str | None = None, ordered: str = "auto",
                      box_grow: float = 0.4, max_scans: int | None = None,
                      threads: int | None = None, intensity_mean: float | str | None = None,
                      figures: int = DEFAULT_FIGURES, bins: int = DEFAULT_BINS,
                      progress: bool = True, missing_intensity: str = "error",
                      overwrite: bool = False, segments: bool = True) -> EvaluationSet:
    """Evaluate one model on several datasets in one call, each on its own and all pooled.

    Args:
        datasets: dataset folders (named by :func:`dataset_name`, made unique) or a mapping
            name → folder. Each gets its own view (``auto``: by its format) and results in
            ``out/NAME``.
        max_scans, figures: per dataset. Other options: :func:`evaluate_dataset`.

    Returns:
        every dataset's :class:`Evaluation` and the pooled counts; also written to
        ``out/metrics.json`` with ``out/report.md`` and ``out/reliability.png``.
    """
    named = _unique_names(datasets)
    if not named:
        raise ValueError("no datasets to evaluate")
    options = dict(format=format, view=view, backend=backend, device=device,
                   threshold=threshold, sensor=sensor, ordered=ordered, box_grow=box_grow,
                   max_scans=max_scans, threads=threads, intensity_mean=intensity_mean,
                   figures=figures, bins=bins, progress=progress,
                   missing_intensity=missing_intensity, overwrite=overwrite, segments=segments)
    return _evaluate_set({k: (model, v, None) for k, v in named.items()}, out, False,
                         **options)


def evaluate_folds(folds: Mapping[str, tuple[str | Path, str | Path, str | Path]],
                   out: str | Path, **options) -> EvaluationSet:
    """A cross-validation's evaluation: every fold's model on the frames it was not trained
    on, each fold on its own and all pooled (the pooled counts are the cross-validated
    figure: every listed frame measured by a model that never saw it).

    Args:
        folds: name → (model, dataset folder, frame-id file of the fold's held-out frames).
        options: as for :func:`evaluate_datasets` (``max_scans``, ``figures`` per fold).

    Returns:
        as :func:`evaluate_datasets` (``model`` is ``"one per fold"``).
    """
    if not folds:
        raise ValueError("no folds to evaluate")
    items = {str(name): (m, Path(d), f) for name, (m, d, f) in folds.items()}
    return _evaluate_set(items, out, True, **options)


def _evaluate_set(items: Mapping[str, tuple[str | Path, Path, str | Path | None]],
                  out: str | Path, per_fold: bool, format: str = "auto", view: str = "auto",
                  backend: str = "auto", device: str = "cpu", threshold: float = 0.5,
                  sensor: str | None = None, ordered: str = "auto", box_grow: float = 0.4,
                  max_scans: int | None = None, threads: int | None = None,
                  intensity_mean: float | str | None = None, figures: int = DEFAULT_FIGURES,
                  bins: int = DEFAULT_BINS, progress: bool = True,
                  missing_intensity: str = "error", overwrite: bool = False,
                  segments: bool = True) -> EvaluationSet:
    """name → (model, data, frames or None) evaluated one by one into ``out/NAME``, pooled
    in ``out``; ``per_fold``: the models differ (a cross-validation), else all are one."""
    _check_options(view, threshold, max_scans, threads, ordered, figures, bins, box_grow)
    out = check_output_folder(out, EVALUATE_OUTPUTS + tuple(items), overwrite=overwrite)
    results: dict[str, Evaluation] = {}
    pooled: EvaluationTally | None = None
    set_model = PER_FOLD if per_fold else ""
    for name, (model, data, frames) in items.items():
        setup = open_inference(model, data, format, backend, device, sensor, ordered, threads,
                               export_to=out / name / "model.onnx" if backend == "onnx"
                               else None, intensity_mean=intensity_mean,
                               missing_intensity=missing_intensity, segments=segments)
        if not per_fold:
            set_model = str(setup.model.path)
        ev, tally = _evaluate(setup, data, out / name, name, view, threshold, box_grow,
                              max_scans, figures, bins, progress, frames)
        results[name] = ev
        if pooled is None:
            pooled = tally
        else:
            pooled.merge(tally)
    result = EvaluationSet(model=set_model, datasets=results, pooled=pooled.summary(),
                           definitions=DEFINITIONS)
    atomic_write_text(out / "metrics.json", result.model_dump_json(indent=1))
    _reliability_png(out / "reliability.png", result.pooled.calibration,
                     f"all pooled: {Path(set_model).name}")
    _thresholds_png(out / "thresholds.png", result.pooled.thresholds, threshold,
                    f"all pooled: {Path(set_model).name}")
    write_report(out, f"Evaluation of {Path(set_model).name} on {len(results)} "
                      f"{'folds' if per_fold else 'datasets'}", _set_sections(result))
    given_model = PER_FOLD if per_fold else next(iter(items.values()))[0]
    config = {**_options(given_model, format, backend, device, threshold, sensor, ordered,
                         box_grow, max_scans, threads, intensity_mean, figures, bins,
                         segments),
              "datasets": {k: str(d) for k, (_, d, _) in items.items()}, "view": view}
    if per_fold:
        config["folds"] = {k: {"model": str(m), "frames": str(f)}
                           for k, (m, _, f) in items.items()}
    save_config(out / "config.yaml", config)
    return result


# ----------------------------------------------------------------------------- tables

_IOU = "{:.3f}"


def _share(x: float | None) -> float | None:
    return None if x is None else 100 * x


#: what the pooled table's interval column is
_INTERVAL_NOTE = f"Dynamic 95 % (scans): {DEFINITIONS['interval']}."


def _interval_text(interval: IoUInterval | None) -> str | None:
    """'low–high' of the dynamic IoU's bootstrap interval; None: none."""
    if interval is None or None in interval.iou_dynamic:
        return None
    lo, hi = interval.iou_dynamic
    return f"{lo:.3f}–{hi:.3f}"


def pooled_table(rows: list[tuple[str, int | None, Breakdown | Evaluation]]) -> Table:
    """One row per (name, scans, results): pooled IoU, false-positive rate, ECE."""
    out = []
    for name, scans, r in rows:
        pooled = r.pooled if isinstance(r, Breakdown) else r
        cal = r.calibration
        out.append([name, scans, r.points_evaluated, pooled.iou_static, pooled.iou_dynamic,
                    _interval_text(r.interval), pooled.iou_mean,
                    _share(r.false_positive_rate), cal.ece, cal.brier])
    return Table(["data", "scans", "points", "IoU static", "IoU dynamic",
                  "dynamic 95 % (scans)", "IoU mean", "FP rate %", "ECE", "Brier"], out,
                 {"IoU static": _IOU, "IoU dynamic": _IOU, "IoU mean": _IOU,
                  "FP rate %": "{:.2f}", "ECE": _IOU, "Brier": _IOU})


def class_table(rows: list[ClassRecall], caption: str = "") -> Table:
    """Recall and object detection rate per class group or per type (with its group)."""
    types = any(r.name != r.group for r in rows)
    return Table(["class"] + (["group"] if types else []) + [
        "points", "found", "recall %", "miss %", "objects", "detected", "detection %"],
                 [[r.name] + ([r.group] if types else []) + [
                     r.points, r.found, _share(r.recall), _share(r.miss_rate), r.objects,
                     r.objects_detected, _share(r.detection_rate)] for r in rows],
                 {"recall %": "{:.1f}", "miss %": "{:.1f}", "detection %": "{:.0f}"},
                 caption)


def _group_table(header: str, rows: list[tuple[str, BandIoU | SectorIoU]]) -> Table:
    """IoU of named groups of points (distance bands, azimuth sectors), one row each."""
    return Table([header, "points", "dynamic points", "IoU static", "IoU dynamic", "IoU mean",
                  "FP", "FN"],
                 [[name, r.points, r.fn + r.tp, r.iou_static, r.iou_dynamic, r.iou_mean, r.fp,
                   r.fn] for name, r in rows],
                 {"IoU static": _IOU, "IoU dynamic": _IOU, "IoU mean": _IOU})


def band_table(rows: list[BandIoU]) -> Table:
    """IoU per distance band."""
    return _group_table("range", [(r.band, r) for r in rows])


def sector_table(rows: list[SectorIoU]) -> Table:
    """IoU per azimuth sector, sectors without labelled points left out."""
    return _group_table("sector", [(r.sector, r) for r in rows if r.points])


def scan_table(rows: list[ScanIoU]) -> Table:
    """IoU per scan."""
    return Table(["frame", "IoU static", "IoU dynamic", "IoU mean", "TN", "FP", "FN", "TP"],
                 [[r.frame_id, r.iou_static, r.iou_dynamic, r.iou_mean, r.tn, r.fp, r.fn, r.tp]
                  for r in rows],
                 {"IoU static": _IOU, "IoU dynamic": _IOU, "IoU mean": _IOU})


def _static_table(rows: list[StaticClassFP]) -> Table:
    rows = sorted(rows, key=lambda r: -r.false_positives)
    return Table(["static class", "points", "predicted dynamic", "FP rate %"],
                 [[r.name, r.points, r.false_positives, _share(r.false_positive_rate)]
                  for r in rows], {"FP rate %": "{:.2f}"})


def _object_table(rows: list[ObjectFound]) -> Table:
    rows = sorted(rows, key=lambda r: (r.group, r.range_m))
    return Table(["frame", "type", "range m", "points", "found %", "detected"],
                 [[r.frame_id, r.type, r.range_m, r.points, 100 * r.fraction_found,
                   "yes" if r.detected else "no"] for r in rows],
                 {"range m": "{:.1f}", "found %": "{:.0f}"})


def _calibration_text(cal: Calibration) -> str:
    ece = "–" if cal.ece is None else f"{cal.ece:.3f}"
    brier = "–" if cal.brier is None else f"{cal.brier:.3f}"
    return (f"ECE **{ece}**, Brier {brier}, over {cal.points:,} labelled points with a "
            f"prediction, {cal.bins} equal-width bins over p(dynamic), count-weighted.")


#: the thresholds the report's table shows (all of them are in metrics.json)
_REPORTED_THRESHOLDS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)


def threshold_table(sweep: ThresholdSweep) -> Table:
    """The pooled IoU at a few thresholds and at the best one of these frames."""
    marks = [(f"{t:.2f}", t) for t in _REPORTED_THRESHOLDS]
    if sweep.best_threshold is not None:
        marks.append((f"best here: {sweep.best_threshold:.2f}", sweep.best_threshold))
    rows = []
    for name, t in marks:
        k = sweep.index(t)
        rows.append([name, sweep.iou_static[k], sweep.iou_dynamic[k], sweep.iou_mean[k]])
    return Table(["threshold", "IoU static", "IoU dynamic", "IoU mean"], rows,
                 {"IoU static": _IOU, "IoU dynamic": _IOU, "IoU mean": _IOU})


def _breakdown_sections(r: Breakdown | Evaluation, prefix: str = "") -> list[Section]:
    out = [Section(f"{prefix}Per class", [DEFINITIONS["per_class"]],
                   [class_table(r.per_class), class_table(r.per_type, "Per type.")]),
           Section(f"{prefix}Per distance band", [DEFINITIONS["per_band"]],
                   [band_table(r.per_band)])]
    if r.per_sector:
        out.append(Section(f"{prefix}Per azimuth sector", [DEFINITIONS["per_sector"]],
                           [sector_table(r.per_sector)]))
    if r.thresholds is not None:
        out.append(Section(f"{prefix}IoU by decision threshold", [DEFINITIONS["thresholds"]],
                           [threshold_table(r.thresholds)],
                           figures=[("thresholds.png", "IoU against the threshold on p")]))
    if r.static_classes:
        out.append(Section(f"{prefix}False positives per static class",
                           [DEFINITIONS["static_classes"]], [_static_table(r.static_classes)]))
    return out


def _dataset_sections(ev: Evaluation) -> list[Section]:
    secs = [Section("Pooled", [
        f"`{ev.model}` ({ev.backend}, channels {', '.join(ev.channels)}) on `{ev.data}` "
        f"({ev.format}, {ev.view} view, labels from {ev.label_source}); "
        f"{ev.points_ignored:,} points ignored, {ev.points_without_pixel:,} labelled points "
        "without a pixel (counted static).", DEFINITIONS["pooled"], _INTERVAL_NOTE],
        [pooled_table([(ev.name, ev.scans, ev)])]),
        Section("Per frame", [], [scan_table(ev.per_scan)])]
    secs += _breakdown_sections(ev)
    secs.append(Section("Calibration", [_calibration_text(ev.calibration),
                                        DEFINITIONS["calibration"]],
                        figures=[("reliability.png", "Reliability diagram")]))
    if ev.objects:
        secs.append(Section("Objects", [DEFINITIONS["objects"]], [_object_table(ev.objects)]))
    if ev.figures:
        secs.append(Section("Pictures (the paper's Fig. 1)", figures=[
            (f, f"{Path(f).stem}: camera image with the points' p and truth (where present), "
                "range image, p, truth") for f in ev.figures]))
    return secs


def _set_sections(res: EvaluationSet) -> list[Section]:
    rows = [(n, e.scans, e) for n, e in res.datasets.items()]
    rows.append(("all (pooled)", sum(e.scans for e in res.datasets.values()), res.pooled))
    secs = [Section("Pooled", [f"`{res.model}`; every dataset's own report is in its folder.",
                               DEFINITIONS["pooled"], _INTERVAL_NOTE],
                    [pooled_table(rows)])]
    for name, ev in res.datasets.items():
        secs.append(Section(f"{name}: per class and band", [],
                            [class_table(ev.per_class), band_table(ev.per_band)]))
    secs += _breakdown_sections(res.pooled, "All pooled: ")
    secs.append(Section("All pooled: calibration", [_calibration_text(res.pooled.calibration)],
                        figures=[("reliability.png", "Reliability diagram, all pooled")]))
    return secs


def summary_tables(result: Evaluation | EvaluationSet) -> list[tuple[str, Table]]:
    """The short summary the CLI prints: pooled, per class, per band (titled tables)."""
    if isinstance(result, Evaluation):
        rows = [(result.name, result.scans, result)]
        detail = result
    else:
        rows = [(n, e.scans, e) for n, e in result.datasets.items()]
        rows.append(("all (pooled)", sum(e.scans for e in result.datasets.values()),
                     result.pooled))
        detail = result.pooled
    scope = "" if isinstance(result, Evaluation) else " (all pooled)"
    return [("pooled IoU, false-positive rate, calibration (ECE, 15 bins)", pooled_table(rows)),
            (f"per class{scope}: share of points found, objects >= 50 % found",
             class_table([r for r in detail.per_class if r.points])),
            (f"per distance band{scope}", band_table(detail.per_band))] + (
        [(f"per azimuth sector{scope}", sector_table(detail.per_sector))]
        if detail.per_sector else [])

