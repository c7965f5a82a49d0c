"""The one inference path: a scan's points → beams → range image → network → per-point
dynamic probability.

:class:`Predictor` opens a model (:func:`~dynmap.model.resolve.open_model`) and runs it on
scans, for every caller: the mapping pipeline and the Python API on whole 360° images
(:meth:`Predictor.predict`, points outside the image get p = 0), ``dynmap predict`` /
``evaluate`` in a view of the image (:meth:`Predictor.predict_view`, points outside the
window get NaN). Beams are recovered in one place (:func:`dynmap.projection.scan_rings`).
After the network, p is averaged over each segment of the scan (:mod:`dynmap.segments`) and
every point takes the mean p of its nearest pixels in range (:mod:`dynmap.backprojection`);
both can be switched off. No file is written here; the model file is read once.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dynmap.backprojection import KnnBackProjection, knn_back_project
from dynmap.model.window import ViewInput, view_input
from dynmap.projection import (
    RangeImage,
    back_project,
    no_return_directions,
    point_normals,
    project_scan,
    scan_rings,
)
from dynmap.segments import SegmentSmoothing, smooth_probabilities
from dynmap.sensors import HDL64E, SensorModel, get_sensor
from dynmap.timing import StageTimer, timed

__all__ = ["Predictor", "ScanResult", "back_project_probability"]


@dataclass
class ScanResult:
    """What one scan turned into.

    Attributes:
        p: (N,) float32 dynamic probability per point (0 for points outside the image, and
            for every point when no predictor is used).
        image: the scan's range image (sensor frame, from the sensor's own origin).
        p_image: (H, W) float32 per-pixel probability, or None without a predictor.
        normals: (N, 3) float32 point normals from the range image, once computed.
        no_return: (K, 3) directions of beams without a return, once computed (None: not
            inserted).
    """

    p: np.ndarray
    image: RangeImage
    p_image: np.ndarray | None = None
    normals: np.ndarray | None = None
    no_return: np.ndarray | None = None

    def add_geometry(self, no_return_beams: bool) -> None:
        """Compute the point normals and (with ``no_return_beams``) the no-return directions
        the map update uses (:func:`~dynmap.projection.point_normals`,
        :func:`~dynmap.projection.no_return_directions`)."""
        self.normals = point_normals(self.image)
        self.no_return = no_return_directions(self.image) if no_return_beams else None


def back_project_probability(p_image: np.ndarray, image: RangeImage) -> np.ndarray:
    """(N,) float32 probability of every point from its pixel; 0 outside the image."""
    return back_project(p_image.astype(np.float32, copy=False), image.point_pixel, fill=0.0)


class Predictor:
    """Per-point probability that a point belongs to a movable object, from one scan.

    Args:
        model: ``"light"`` (ships with dynmap), ``"adapnet"`` (if installed), or a path to a
            checkpoint (``.pt``), an ONNX file or a training run folder.
        backend: ``auto`` (ONNX Runtime on the CPU where an ONNX file exists), ``onnx`` or
            ``torch``.
        device: torch device for the torch backend.
        threads: intra-op threads (None: the backend's default).
        sensor: sensor model name or object; default: the one the model was trained with,
            else the HDL-64E.
        intensity_mean: replace the model's stored intensity mean (another sensor's
            reflectance scale, METHOD.md §1).
        export_to: with ``backend="onnx"`` and a checkpoint without an ``.onnx`` beside it,
            export one here first.
        missing_intensity: a scan without intensity for a model that takes it: ``error``
            (:class:`~dynmap.errors.MissingChannelError`, the default) or ``zeros`` (run
            with intensity 0, as a scan of black surfaces: p is off; the caller should say
            so).
        segments: average p over each segment of the scan after the network
            (:mod:`dynmap.segments`; by default with its default settings), or None for the
            network's p pixel by pixel.
        knn: how points take their p from the pixels (:mod:`dynmap.backprojection`: the mean
            of the nearest pixels in range, by default RangeNet++'s settings), or None for
            each point its own pixel's p.
    """

    def __init__(self, model: str | Path = "light", *, backend: str = "auto",
                 device: str = "cpu", threads: int | None = None,
                 sensor: str | SensorModel | None = None,
                 intensity_mean: float | None = None,
                 export_to: str | Path | None = None,
                 missing_intensity: str = "error",
                 segments: SegmentSmoothing | None = SegmentSmoothing(),
                 knn: KnnBackProjection | None = KnnBackProjection()) -> None:
        from dynmap.model.resolve import open_model

        if missing_intensity not in ("error", "zeros"):
            raise ValueError(f"missing_intensity must be error or zeros, not "
                             f"{missing_intensity!r}")
        self.model = open_model(model, backend, device, threads, export_to)
        self.channels = self.model.channels
        self.missing_intensity = missing_intensity
        if segments is not None and not isinstance(segments, SegmentSmoothing):
            raise TypeError(f"segments must be SegmentSmoothing settings or None, not "
                            f"{type(segments).__name__}")
        self.segments = segments
        if knn is not None and not isinstance(knn, KnnBackProjection):
            raise TypeError(f"knn must be KnnBackProjection settings or None, not "
                            f"{type(knn).__name__}")
        self.knn = knn
        if isinstance(sensor, str):
            sensor = get_sensor(sensor)
        self.sensor: SensorModel = sensor or self.model.sensor or HDL64E
        if intensity_mean is not None:
            self.set_intensity_mean(intensity_mean)

    @property
    def backend(self) -> str:
        return self.model.backend

    @property
    def means(self) -> list[float] | None:
        """Per-channel means the network's input is normalised with."""
        return self.model.predictor.means

    @property
    def crop_width(self) -> int | None:
        """Columns of the camera window the model was trained on (None: a quarter)."""
        return self.model.meta.get("crop_width")

    def set_intensity_mean(self, value: float) -> None:
        """Normalise the intensity channel with ``value`` instead of the stored mean.

        Raises:
            ValueError: the model takes no intensity channel.
        """
        if "intensity" not in self.channels:
            raise ValueError("intensity mean given, but the model takes no intensity channel")
        pred = self.model.predictor
        means = list(pred.means if pred.means is not None else [0.0] * len(self.channels))
        means[self.channels.index("intensity")] = float(value)
        pred.means = means  # both backends normalise with this attribute
        self.model.meta = {**self.model.meta, "means": means,
                           "intensity_mean_override": float(value)}

    def check_inputs(self, intensity: np.ndarray | None, source: str | Path | None = None
                     ) -> bool:
        """Whether a scan with ``intensity`` (None: the format has none) can go through the
        model; False where an intensity channel is fed zeros (``missing_intensity="zeros"``).

        Raises:
            MissingChannelError: the model takes intensity, the scan has none, and
                ``missing_intensity`` is ``error`` (naming ``source``, the channel and what
                to do instead).
        """
        if intensity is not None or "intensity" not in self.channels:
            return True
        if self.missing_intensity == "zeros":
            return False
        from dynmap.errors import MissingChannelError
        from dynmap.model.resolve import shipped_models_without

        others = shipped_models_without("intensity")
        offer = (f"use a model without intensity ({', '.join(others)}) or " if others else
                 "use a model trained without intensity (dynmap train --channels "
                 "rangediff,height) or ")
        raise MissingChannelError(
            source, f"the scan has no intensity, but the model {self.model.path.name} takes an "
            f"intensity channel ({', '.join(self.channels)}); fed zeros, it flags far too many "
            f"points dynamic. {offer[0].upper()}{offer[1:]}pass --missing-intensity zeros to "
            "run anyway", channel="intensity")

    # -- range images

    def rings(self, points: np.ndarray, ring: np.ndarray | None = None,
              ordered: bool | str = False) -> np.ndarray | None:
        """Beam index per point (``ring``, or recovered from a KITTI-ordered scan), or None.

        ``ordered``: True / ``"yes"`` recovers the beams from the point order, ``"auto"``
        too but falls back to None (the unordered projection) where they fail
        :func:`~dynmap.projection.ring_problem`, False / ``"no"`` gives None."""
        return scan_rings(points, self.sensor, ring, ordered)

    def project(self, points: np.ndarray, intensity: np.ndarray | None = None,
                ring: np.ndarray | None = None, ordered: bool | str = False) -> RangeImage:
        """The range image the predictor works on (ordered path with ``ring`` or, for a
        KITTI-ordered scan, ``ordered=True``)."""
        return project_scan(points, intensity, self.sensor, ring=self.rings(points, ring,
                                                                            ordered))

    # -- prediction

    def predict_image(self, image: RangeImage) -> np.ndarray:
        """(H, W) float32 p(dynamic) of the network for a full range image (fully
        convolutional, so the whole 360° image goes through at once), before any segment
        averaging (:meth:`smooth`)."""
        return np.asarray(self.model.predictor(image.channels(self.channels)), np.float32)

    def smooth(self, p_image: np.ndarray, image: RangeImage) -> np.ndarray:
        """(H, W) float32 ``p_image`` averaged over the segments of ``image``
        (:func:`dynmap.segments.smooth_probabilities`); unchanged without ``segments``."""
        if self.segments is None:
            return p_image
        return smooth_probabilities(p_image, image, self.sensor.mount_height, self.segments)

    def predict(self, points: np.ndarray, intensity: np.ndarray | None = None,
                ring: np.ndarray | None = None, ordered: bool | str = False,
                timer: StageTimer | None = None) -> ScanResult:
        """Probabilities for one scan, on its whole range image.

        Args:
            points: (N, 3) float32, sensor frame [m].
            intensity: (N,) reflectance in [0, 1] (KITTI scale).
            ring: (N,) beam index (0 = top beam), or None.
            ordered: the scan is in KITTI beam order (recover beams from it; ``"auto"``:
                where the recovered beams pass the check, see :meth:`rings`).
            timer: optional :class:`~dynmap.timing.StageTimer` (stages ``projection``,
                ``inference``, ``segments``, ``back-projection``).
        """
        self.check_inputs(intensity)
        with timed(timer, "projection"):
            image = self.project(points, intensity, ring, ordered)
        with timed(timer, "inference"):
            p_image = self.predict_image(image)
        if self.segments is not None:
            with timed(timer, "segments"):
                p_image = self.smooth(p_image, image)
        with timed(timer, "back-projection"):
            p = self.point_values(p_image, image, points)
        return ScanResult(p, image, p_image)

    def point_values(self, p_image: np.ndarray, image: RangeImage,
                     points: np.ndarray) -> np.ndarray:
        """(N,) float32 p of every point of ``image`` from the (H, W) ``p_image``: the kNN
        back-projection (:func:`dynmap.backprojection.knn_back_project`), or each point its
        own pixel's p without ``knn``; 0 outside the image."""
        if self.knn is None:
            return back_project_probability(p_image, image)
        return knn_back_project(p_image, image, points, self.knn, fill=0.0)

    def view_point_values(self, vi: ViewInput, p_win: np.ndarray,
                          points: np.ndarray) -> np.ndarray:
        """(N,) float32 p of every point from the (H', W') ``p_win`` of
        :meth:`predict_view` (NaN outside the window): :meth:`point_values` on the whole
        image, the pixels outside the window taking no part."""
        if self.knn is None:
            return vi.point_values(p_win)
        full = vi.crop.invert(np.asarray(p_win, np.float32), np.nan)
        p = knn_back_project(full, vi.image, points, self.knn, fill=np.nan)
        p[vi.point_pixel < 0] = np.nan
        return p

    def predict_view(self, points: np.ndarray, intensity: np.ndarray | None = None,
                     ring: np.ndarray | None = None, ordered: bool | str = False,
                     view: str = "full") -> tuple[ViewInput, np.ndarray]:
        """Probabilities in one view (``full`` or ``camera``) of the scan's image, as the
        network was validated: the view input and the (H', W') float32 p(dynamic) of its
        padded window (:meth:`ViewInput.point_values` gives them per point, NaN outside).
        With ``segments``, p is averaged over the segments of the whole image, the pixels
        outside the window taking no part (padding gets 0)."""
        self.check_inputs(intensity)
        vi = view_input(points, intensity, self.sensor, self.channels, view,
                        self.rings(points, ring, ordered), self.crop_width)
        p_win = np.asarray(self.model.predictor(vi.channels), dtype=np.float32)
        if self.segments is not None:
            full = self.smooth(vi.crop.invert(p_win, np.nan), vi.image)
            p_win = vi.crop.apply(full, 0.0)
        return vi, p_win
