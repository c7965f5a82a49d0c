"""``dynmap predict``: per-point dynamic probabilities for every scan of a dataset.

Output folder::

    OUT/probabilities/NNNNNN.npy   (N_file,) float16 p(dynamic) in [0, 1], in the order of the
                                   scan file's points; NaN for points the reader dropped (NaN
                                   coordinates) and for points outside the image (beyond the
                                   vertical field of view) or outside the view's window
    OUT/labels/NNNNNN.label        (with labels=True) SemanticKITTI-style uint32 per point:
                                   ``dynamic_class`` where p > threshold, else ``static_class``
                                   (also for NaN), instance 0
    OUT/pictures/NNNNNN.png        (with png=True) range image above, probability below, like
                                   the paper's Fig. 1
    OUT/summary.json               model, backend, channels, sensor, view, scans, timing
    OUT/model.onnx                 only when --backend onnx had to export the checkpoint

The network sees the full 360° image by default (``view="full"``); ``view="camera"`` runs
only the forward window a KITTI-object model was trained on.
"""

from __future__ import annotations

import io
import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from dynmap.backprojection import KnnBackProjection
from dynmap.io.atomic import atomic_write_bytes, atomic_write_text
from dynmap.io.export import labels_from_probabilities
from dynmap.io.frame import Frame
from dynmap.io.kitti import write_semantic_label
from dynmap.io.readers import DatasetReader, detect_format, open_dataset
from dynmap.model.predictor import Predictor
from dynmap.model.resolve import LoadedModel
from dynmap.model.window import ViewInput, view_input
from dynmap.pipeline.beams import ORDERED_CHOICES, BeamOrder
from dynmap.pipeline.outdir import PREDICT_OUTPUTS, check_output_folder
from dynmap.pipeline.progress import SCANS_PER_S, progress_bar, short_label
from dynmap.segments import SegmentSmoothing
from dynmap.sensors import SensorModel
from dynmap.timing import StageTimer

log = logging.getLogger(__name__)


class MissingInputs:
    """Each scan's inputs checked against the model's channels
    (:meth:`Predictor.check_inputs`): an error naming the scan, or, where the run allows
    zeros for a missing intensity, one loud warning per run and a count."""

    def __init__(self, predictor: Predictor) -> None:
        self.predictor = predictor
        self.zero_filled = 0

    def check(self, frame: Frame) -> None:
        if self.predictor.check_inputs(frame.intensity, frame.source):
            return
        if self.zero_filled == 0:
            log.warning("%s: the scan has no intensity; the model %s takes an intensity "
                        "channel and is fed zeros (--missing-intensity zeros): its "
                        "probabilities will be wrong, far too many points dynamic",
                        frame.source or frame.frame_id, self.predictor.model.path.name)
        self.zero_filled += 1


def post_processing_record(predictor: Predictor) -> dict:
    """``{"segments": ..., "knn": ...}``: the predictor's segment averaging and kNN
    back-projection settings as plain dicts, None for a step that is off."""
    return {"segments": None if predictor.segments is None else asdict(predictor.segments),
            "knn": None if predictor.knn is None else asdict(predictor.knn)}


@dataclass
class InferenceSetup:
    """A predictor and a dataset opened together, agreeing on sensor and projection path."""

    predictor: Predictor
    reader: DatasetReader
    format: str
    beams: BeamOrder
    inputs: MissingInputs = field(init=False)

    def __post_init__(self) -> None:
        self.inputs = MissingInputs(self.predictor)

    @property
    def ordered(self) -> bool:
        """Scans are projected by their beams where these can be recovered."""
        return self.beams.ordered

    @property
    def model(self) -> LoadedModel:
        return self.predictor.model

    @property
    def segments(self) -> bool:
        """p is averaged over each scan's segments (:mod:`dynmap.segments`) and points take
        the mean p of their nearest pixels (:mod:`dynmap.backprojection`)."""
        return self.predictor.segments is not None

    @property
    def post_processing(self) -> dict:
        """The settings of the two steps after the network, as written next to results:
        ``{"segments": {angle_deg, ground_m, max_length_m, max_height_m} | None,
        "knn": {k, window, sigma, cutoff_m, everywhere} | None}`` (None: the step is off)."""
        return post_processing_record(self.predictor)

    @property
    def sensor(self) -> SensorModel:
        return self.predictor.sensor

    def run(self, frame: Frame, view: str) -> tuple[ViewInput, np.ndarray]:
        """Project ``frame`` and predict: the view input and (H', W') float32 p(dynamic)."""
        self.inputs.check(frame)
        return self.predictor.predict_view(frame.points, frame.intensity,
                                           self.beams.rings(frame), view=view)

    def point_values(self, frame: Frame, vi: ViewInput, p_win: np.ndarray) -> np.ndarray:
        """(N,) float32 p of every point of ``frame`` (NaN outside the window) from
        :meth:`run`'s output (:meth:`Predictor.view_point_values`)."""
        return self.predictor.view_point_values(vi, p_win, frame.points)


def open_inference(model: str | Path, data: str | Path, format: str = "auto",
                   backend: str = "auto", device: str = "cpu", sensor: str | None = None,
                   ordered: str = "auto", threads: int | None = None,
                   export_to: Path | None = None,
                   intensity_mean: float | str | None = None,
                   missing_intensity: str = "error", segments: bool = True) -> InferenceSetup:
    """Open ``model`` (name or path) and the dataset ``data`` for inference.

    The sensor is ``sensor`` if given, else the one the model was trained with, else the
    HDL-64E. ``ordered``: ``auto`` uses the beam order where the format has one.
    ``intensity_mean`` replaces the model's stored intensity mean (METHOD.md §1: reflectance
    scales differ between sensors): a number, or ``"auto"`` to recompute it on ``data``
    (:func:`data_channel_mean`). ``missing_intensity``: ``error`` (default) or ``zeros`` for
    scans without intensity (:class:`~dynmap.model.predictor.Predictor`). ``segments``:
    average p over each segment of a scan after the network (:mod:`dynmap.segments`) and give
    every point the mean p of its nearest pixels in range (:mod:`dynmap.backprojection`), the
    default; False gives the network's p pixel by pixel.
    """
    if ordered not in ORDERED_CHOICES:
        raise ValueError(f"ordered must be auto, yes or no, not {ordered!r}")
    predictor = Predictor(model, backend=backend, device=device, threads=threads,
                          sensor=sensor or None, export_to=export_to,
                          missing_intensity=missing_intensity,
                          segments=SegmentSmoothing() if segments else None,
                          knn=KnnBackProjection() if segments else None)
    fmt = detect_format(data) if format == "auto" else format
    reader = open_dataset(data, fmt, sensor=predictor.sensor)
    setup = InferenceSetup(predictor, reader, fmt,
                           BeamOrder(ordered, bool(reader.ordered), predictor.sensor))
    if intensity_mean is not None:
        if "intensity" not in predictor.channels:
            raise ValueError("--intensity-mean: the model takes no intensity channel")
        predictor.set_intensity_mean(data_channel_mean(setup, "intensity")
                                     if intensity_mean == "auto" else float(intensity_mean))
    return setup


def check_inference_options(*, view: str | None = None, threshold: float | None = None,
                            max_scans: int | None = None, threads: int | None = None,
                            ordered: str | None = None, views: tuple[str, ...] = (
                                "full", "camera")) -> None:
    """Refuse option values that make no sense, before any work (None: not checked).

    Raises:
        ValueError: naming the option and the values it takes.
    """
    if view is not None and view not in views:
        raise ValueError(f"view must be {', '.join(views[:-1])} or {views[-1]}, not {view!r}")
    if threshold is not None and not 0.0 <= threshold <= 1.0:
        raise ValueError(f"threshold {threshold} is not a probability (0 to 1)")
    if max_scans is not None and max_scans < 1:
        raise ValueError(f"max scans must be at least 1, got {max_scans}")
    if threads is not None and threads < 1:
        raise ValueError(f"threads must be at least 1, got {threads}")
    if ordered is not None and ordered not in ORDERED_CHOICES:
        raise ValueError(f"ordered must be auto, yes or no, not {ordered!r}")


def data_channel_mean(setup: InferenceSetup, channel: str, scans: int = 20) -> float:
    """Mean of ``channel`` over the valid pixels of up to ``scans`` evenly spread scans of
    the setup's dataset (full 360° images)."""
    n = len(setup.reader)
    picks = np.unique(np.linspace(0, n - 1, min(n, scans)).round().astype(int))
    total = count = 0.0
    for i in picks:
        frame = setup.reader[int(i)]
        setup.inputs.check(frame)
        vi = view_input(frame.points, frame.intensity, setup.sensor, (channel,), "full",
                        setup.beams.rings(frame))
        valid = vi.image.valid
        total += float(vi.image.channel(channel)[valid].astype(np.float64).sum())
        count += float(valid.sum())
    if count == 0:
        raise ValueError(f"no valid pixels in {setup.reader.root} to compute a {channel} mean")
    return total / count


def to_file_order(values: np.ndarray, frame: Frame, fill: float = np.nan) -> np.ndarray:
    """(N,) per kept point → (N_file,) in the file's order, ``fill`` where the reader dropped
    a point."""
    if frame.kept_mask is None:
        return values
    out = np.full(len(frame.kept_mask), fill, dtype=values.dtype)
    out[frame.kept_mask] = values
    return out


def save_npy(path: Path, array: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, array)
    atomic_write_bytes(path, buf.getvalue())


def predict_run(model: str | Path, data: str | Path, out: str | Path, format: str = "auto",
                labels: bool = False, png: bool = True, backend: str = "auto",
                device: str = "cpu", view: str = "full", threshold: float = 0.5,
                dynamic_class: int = 10, static_class: int = 0, sensor: str | None = None,
                ordered: str = "auto", max_scans: int | None = None, threads: int | None = None,
                intensity_mean: float | str | None = None, progress: bool = True,
                missing_intensity: str = "error", overwrite: bool = False,
                segments: bool = True) -> dict:
    """Predict every scan of ``data`` into ``out`` (module docstring); returns the summary.

    ``intensity_mean``, ``missing_intensity``, ``segments``: see :func:`open_inference`.
    ``overwrite``: replace the results of an earlier prediction in ``out`` (else refused).

    Raises:
        DataError: unreadable model or data, ``out`` unusable. ValueError: bad options.
    """
    check_inference_options(view=view, threshold=threshold, max_scans=max_scans,
                            threads=threads, ordered=ordered)
    for name, cid in (("dynamic", dynamic_class), ("static", static_class)):
        if not 0 <= cid < 1 << 16:
            raise ValueError(f"{name} class id {cid} does not fit 16 bits")
    out = check_output_folder(out, PREDICT_OUTPUTS, overwrite=overwrite)
    setup = open_inference(model, data, format, backend, device, sensor, ordered, threads,
                           export_to=out / "model.onnx", intensity_mean=intensity_mean,
                           missing_intensity=missing_intensity, segments=segments)
    reader = setup.reader
    n = len(reader) if max_scans is None else min(len(reader), max_scans)
    timer = StageTimer()
    nan_points = 0
    points = 0
    from dynmap.viz.range_image import save_range_and_probability_png

    def write_labels(frame: Frame, p: np.ndarray) -> None:
        cls = labels_from_probabilities(p, threshold, dynamic_id=dynamic_class,
                                        static_id=static_class, no_value_id=static_class)
        (out / "labels").mkdir(exist_ok=True)
        write_semantic_label(out / "labels" / f"{frame.frame_id}.label", cls)

    start = time.perf_counter()
    with progress_bar(progress, "[bold]predict[/] {task.description}", SCANS_PER_S) as bar:
        task = bar.add_task(short_label(data), total=n, rate=0.0)
        for i in range(n):
            frame, vi, p_win, p = predict_to_file(setup, i, view, out, timer,
                                                  write_labels if labels else None)
            nan_points += int(np.isnan(p).sum())
            points += len(p)
            fid = frame.frame_id
            if png:
                with timer("picture"):
                    (out / "pictures").mkdir(exist_ok=True)
                    crop = vi.crop
                    h, w = vi.image.shape[0], crop.width
                    save_range_and_probability_png(
                        out / "pictures" / f"{fid}.png", crop.apply(vi.image.range)[:h, :w],
                        p_win[:h, :w], crop.apply(vi.image.valid, False)[:h, :w],
                        title=f"{fid}:")
            bar.update(task, advance=1, rate=(i + 1) / (time.perf_counter() - start))
    summary = inference_summary(setup, view, n, points, nan_points, timer, threshold=threshold,
                                labels=labels, dynamic_class=dynamic_class,
                                static_class=static_class)
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1))
    return summary


def predict_to_file(setup: InferenceSetup, index: int, view: str, out: Path,
                    timer: StageTimer, also_write=None
                    ) -> tuple[Frame, ViewInput, np.ndarray, np.ndarray]:
    """Read scan ``index``, predict it in ``view`` and write ``probabilities/<id>.npy``
    (float16, file order, NaN where there is no prediction) and whatever
    ``also_write(frame, p)`` writes; stages ``read``, ``predict``, ``write``. Returns the
    frame, the view input, the window's p and the (N_file,) p."""
    with timer("read"):
        frame = setup.reader[index]
    with timer("predict"):
        vi, p_win = setup.run(frame, view)
    p = to_file_order(setup.point_values(frame, vi, p_win), frame)
    with timer("write"):
        save_npy(out / "probabilities" / f"{frame.frame_id}.npy", p.astype(np.float16))
        if also_write is not None:
            also_write(frame, p)
    return frame, vi, p_win, p


def inference_summary(setup: InferenceSetup, view: str, scans: int, points: int,
                      nan_points: int, timer: StageTimer, **extra) -> dict:
    """What ``summary.json`` of a prediction run says (``extra`` before the timing)."""
    return {
        "model": str(setup.model.path), "backend": setup.model.backend,
        "onnx": None if setup.model.onnx_path is None else str(setup.model.onnx_path),
        "channels": list(setup.model.channels), "means": setup.model.predictor.means,
        "intensity_mean_override": setup.model.meta.get("intensity_mean_override"),
        "sensor": setup.sensor.name, "segments": setup.segments,
        "post_processing": setup.post_processing, "ordered": setup.ordered,
        "unordered_fallback_scans": setup.beams.fallbacks,
        "scans_without_intensity": setup.inputs.zero_filled,
        "format": setup.format, "view": view, "scans": scans,
        "points": points, "points_without_probability": nan_points, **extra,
        "timing": timer.summary(),
    }
