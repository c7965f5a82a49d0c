"""Training and evaluation images from one scan (METHOD.md §1–2, the paper's section IV-A).

Pure: arrays (or a :class:`~dynmap.io.frame.Frame`) in, arrays out.

**The 20 images per scan.** A scan gives ``1 + origin_shifts`` range images: the original,
projected from the sensor origin, and ``origin_shifts`` (3) more with the origin moved to a
point drawn uniformly from the disc of radius ``shift_radius`` (1 m) in the horizontal plane;
points are re-projected relative to the new origin by the *unordered* path (row from the
elevation angle, since beam indices belong to the real origin). The original uses the ordered
path where the scan is ordered (ring field or KITTI order). Decision: where beam indices are
known, the shifted images use an elevation table estimated from the scan itself
(:func:`dynmap.projection.estimate_elevation_table`) instead of the sensor's nominal one. On
real KITTI scans the nominal HDL-64E table puts 89 % of the points 1–3 rows away from their
beam's row (the unit's table sits about 0.8° higher); the estimated table leaves no
systematic offset (73 % on the same row, the rest ±1), so shifted and un-shifted training
images, and the ordered images seen at inference, agree. Each of these images is kept as it
is and also augmented ``augment_per_image`` (4) times with :func:`dynmap.model.augment.augment`
(the paper's six image augmentations, at least one per image): (1 + 3) · (1 + 4) = 20 images.
They come in this order: image 0 is the original, 1–4 its augmentations, 5 the first shifted
image, 6–9 its augmentations, and so on (so 0, 5, 10, 15 are the un-augmented ones).

Pixel labels come from the point that gives the pixel its range (``pixel_point``): 0 static,
1 dynamic, 2 ignore; empty pixels, padding and pixels uncovered by an augmentation are 2.

**Views** (which columns of the 360° image a sample shows):

* ``camera``: the ``crop_width`` columns facing forward (512 of 2048 = 90°, KITTI's camera
  field of view) — for box-labelled KITTI object data, whose labels exist only there; with
  ``camera_shift`` > 0 each image's window is moved by its own random whole number of columns
  in [−camera_shift, camera_shift], so the labelled view sits anywhere in the window and the
  rest shows the scan's real sides (ignore, but for objects inserted there);
* ``random``: a window of ``crop_width`` columns starting at a random column, wrapping around
  the 360° seam — training on 360°-labelled data (SemanticKITTI, the simulator); every one of
  the 20 images draws its own window;
* ``full``: all columns — validation and inference where labels cover 360°.

Windows are zero-padded (labels 2) to powers of two as in the paper
(:class:`~dynmap.model.window.CropPad`; the windows live in :mod:`dynmap.model.window`).

**Decision: crop before augmenting.** The paper trains on 512 × 64 crops; augmenting the crop
keeps the augmentations' pixel parameters (translate ±50 columns, crop 0.8–0.9 of each side)
at the scale the paper used them, and costs a quarter of augmenting the 2048-wide image.
Pixels an augmentation uncovers at the window's edges become *ignore*, not data from beyond
the window.

**Inserted objects** (optional, :mod:`dynmap.model.insert`): given an
:class:`~dynmap.model.insert.Insertion`, the scan's points first get synthetic and real
objects ray-cast into them along the scan's own beams (with their labels, and rings where the
scan has them), and all 20 images are made from the augmented scan. Its random generator is
drawn from the one passed in, so a scan's insertion is as reproducible as its images.

**Seeding.** Everything random comes from the ``numpy.random.Generator`` passed in; the
training loop seeds one per (seed, epoch, scan), so a scan's 20 images do not depend on the
order scans are visited in, the number of data-loader workers, or the number of GPUs.
"""

from __future__ import annotations

import dataclasses
import struct
from collections.abc import Hashable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dynmap.io.frame import Frame
from dynmap.model.augment import AugmentConfig, AugmentParams, augment
from dynmap.model.labels import (
    KITTI_IMAGE_SIZE,
    kitti_point_labels,
    pixel_labels,
    semantickitti_point_labels,
)
from dynmap.model.window import (
    VIEWS,
    CropPad,
    ViewInput,
    check_channels,
    make_crop,
    parse_channels,
    view_input,
)
from dynmap.projection import RangeImage, estimate_elevation_table, project_scan
from dynmap.sensors import SensorModel

if TYPE_CHECKING:
    from dynmap.model.insert import Insertion

__all__ = ["LABEL_KINDS", "VIEWS", "Sample", "SampleConfig", "ViewInput", "channel_sums",
           "check_channels", "label_kind", "make_crop", "matched_sensor", "means_stds",
           "parse_channels", "png_size", "point_labels", "scan_samples", "shifted_origins",
           "view_for", "view_input"]

#: Label sources: KITTI object boxes (camera field of view only) or per-point classes (360°).
LABEL_KINDS = ("boxes", "semantic")


@dataclass(frozen=True)
class SampleConfig:
    """How a scan becomes training images.

    Attributes:
        channels: modality names (:data:`dynmap.projection.CHANNELS`), in network order.
        origin_shifts: extra range images per scan from shifted origins (paper: 3).
        shift_radius: radius of the disc the shifted origins are drawn from [m] (paper: 1).
        augment_per_image: augmented copies of every range image (paper: 4); 0 = none.
        augment: probabilities and ranges of the image augmentations.
        crop_width: columns of the camera and random views; None = a quarter of the sensor's
            columns (512 of 2048, KITTI's 90° camera field of view).
        use_rings: project the original (un-shifted) image by the ordered path when the scan
            has beam indices.
        match_table: with beam indices, project shifted images with the scan's own estimated
            elevation table (module docstring) instead of the sensor's.
        fov_margin_deg: see :func:`dynmap.projection.project_scan`.
        camera_shift: the ``camera`` view's window moved by a random whole number of columns
            in [−camera_shift, camera_shift] per image (0: always the forward window).
    """

    channels: tuple[str, ...] = ("rangediff", "intensity", "height")
    origin_shifts: int = 3
    shift_radius: float = 1.0
    augment_per_image: int = 4
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    crop_width: int | None = None
    use_rings: bool = True
    match_table: bool = True
    fov_margin_deg: float = 5.0
    camera_shift: int = 0

    def __post_init__(self) -> None:
        check_channels(self.channels)
        if self.camera_shift < 0:
            raise ValueError(f"camera_shift must be >= 0, got {self.camera_shift}")
        if self.origin_shifts < 0 or self.augment_per_image < 0:
            raise ValueError(f"origin_shifts and augment_per_image must be >= 0, got "
                             f"{self.origin_shifts}, {self.augment_per_image}")
        if self.shift_radius < 0:
            raise ValueError(f"shift_radius must be >= 0, got {self.shift_radius}")
        if self.crop_width is not None and self.crop_width < 1:
            raise ValueError(f"crop_width must be >= 1, got {self.crop_width}")

    @property
    def images_per_scan(self) -> int:
        """(1 + origin_shifts) · (1 + augment_per_image): 20 with the paper's settings."""
        return (1 + self.origin_shifts) * (1 + self.augment_per_image)

    def width(self, sensor: SensorModel) -> int:
        """Columns of the camera / random views for ``sensor``."""
        w = self.crop_width if self.crop_width is not None else max(1, sensor.cols // 4)
        if w > sensor.cols:
            raise ValueError(f"crop width {w} exceeds the sensor's {sensor.cols} columns")
        return w


@dataclass(frozen=True, eq=False)
class Sample:
    """One training image.

    Attributes:
        channels: (C, H, W) float32 raw (un-normalised) modalities; H, W padded to powers of 2.
        labels: (H, W) uint8 0 static / 1 dynamic / 2 ignore.
        valid: (H, W) bool, the pixel holds a point.
        origin: (3,) float64 projection origin in the scan frame [m].
        shift_index: 0 for the original origin, 1 … origin_shifts for shifted ones.
        params: the augmentation applied, or None for an un-augmented image.
        crop: the column window (of the full image) the sample shows, before augmentation.
        pixel_point: (H, W) int64 index of the point giving each pixel its range (−1: empty
            or padding) for un-augmented samples; None for augmented ones.
    """

    channels: np.ndarray
    labels: np.ndarray
    valid: np.ndarray
    origin: np.ndarray
    shift_index: int
    params: AugmentParams | None
    crop: CropPad
    pixel_point: np.ndarray | None

    @property
    def augmented(self) -> bool:
        return self.params is not None


# ----------------------------------------------------------------------------- labels


def label_kind(frame: Frame) -> str | None:
    """``"boxes"`` (KITTI object labels), ``"semantic"`` (per-point classes) or None."""
    if frame.objects is not None:
        return "boxes"
    if frame.dynamic is not None or frame.labels is not None:
        return "semantic"
    return None


def point_labels(frame: Frame, image_size: tuple[int, int] = KITTI_IMAGE_SIZE,
                 grow: float = 0.4, region: str = "image",
                 uncertain: str = "static") -> np.ndarray:
    """(N,) uint8 per-point labels 0/1/2 of a frame.

    KITTI object frames: grown movable boxes are dynamic, points outside the camera image
    ``image_size`` (width, height) ignore; ``region`` and ``uncertain`` as in
    :func:`dynmap.model.labels.kitti_point_labels`.
    SemanticKITTI frames: the reader's ``dynamic`` labels (movable classes 1, 0/1 ignore).

    Raises:
        ValueError: the frame carries no labels (or boxes without calibration).
    """
    kind = label_kind(frame)
    if kind == "boxes":
        if frame.calib is None:
            raise ValueError(f"{frame.source}: object labels without a calibration")
        return kitti_point_labels(frame.points, frame.objects, frame.calib, image_size, grow,
                                  region=region, uncertain=uncertain)
    if kind == "semantic":
        if frame.dynamic is not None:
            return np.asarray(frame.dynamic, dtype=np.uint8)
        return semantickitti_point_labels(frame.labels)
    raise ValueError(f"{frame.source}: frame {frame.frame_id} has no labels (no label_2/ or "
                     "labels/ file for it)")


def png_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of a PNG from its header (the camera image's size for KITTI labels)."""
    with open(path, "rb") as fh:
        head = fh.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError(f"{path}: not a PNG file")
    return struct.unpack(">II", head[16:24])


def view_for(kind: str, training: bool) -> str:
    """The view a label kind is trained / evaluated on (see the module docstring)."""
    if kind not in LABEL_KINDS:
        raise ValueError(f"unknown label kind {kind!r}; known: {', '.join(LABEL_KINDS)}")
    if kind == "boxes":
        return "camera"
    return "random" if training else "full"


# ----------------------------------------------------------------------------- geometry


def matched_sensor(points: np.ndarray, ring: np.ndarray, sensor: SensorModel) -> SensorModel:
    """``sensor`` with the elevation table estimated from an ordered scan (same name and
    columns); ``sensor`` itself where the estimate is unusable (beams not strictly ordered)."""
    try:
        table = estimate_elevation_table(points, ring, sensor.rows)
        return dataclasses.replace(sensor, elevations_deg=tuple(float(e) for e in table))
    except ValueError:
        return sensor


def shifted_origins(rng: np.random.Generator, n: int, radius: float = 1.0) -> np.ndarray:
    """(n, 3) float64 origins uniform in the horizontal disc of ``radius`` [m], z = 0."""
    r = radius * np.sqrt(rng.random(n))
    a = rng.uniform(0.0, 2 * np.pi, n)
    return np.stack([r * np.cos(a), r * np.sin(a), np.zeros(n)], 1)


def _crop_sample(ri: RangeImage, channels: tuple[str, ...], labels_full: np.ndarray,
                 crop: CropPad) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return (crop.apply(ri.channels(channels), 0.0), crop.apply(labels_full, 2),
            crop.apply(ri.valid, False), crop.apply(ri.pixel_point, -1))


# ----------------------------------------------------------------------------- samples


def scan_samples(points: np.ndarray, intensity: np.ndarray | None, labels: np.ndarray,
                 sensor: SensorModel, view: str, config: SampleConfig,
                 rng: np.random.Generator, ring: np.ndarray | None = None,
                 insertion: Insertion | None = None, scan_key: Hashable = None) -> list[Sample]:
    """The ``config.images_per_scan`` training images of one scan (module docstring).

    Args:
        points: (N, 3) float32 sensor frame [m], finite.
        intensity: (N,) float32 reflectance or None.
        labels: (N,) uint8 per-point labels 0/1/2 (:func:`point_labels`).
        sensor: image geometry.
        view: ``camera``, ``random`` or ``full``.
        rng: the only source of randomness (origins, windows, augmentations, insertions).
        ring: (N,) beam indices for the ordered path of the original image, or None.
        insertion: objects to insert into the scan before projecting it, or None.
        scan_key: the scan's key in the insertion's bank (its own objects are not used).
    """
    labels = np.asarray(labels)
    if labels.shape != (len(points),):
        raise ValueError(f"labels must be ({len(points)},), got {labels.shape}")
    if insertion is not None:
        ins = insertion.apply(points, intensity, ring, labels, sensor,
                              np.random.default_rng(int(rng.integers(1 << 63))), scan_key)
        points, intensity, ring, labels = ins.points, ins.intensity, ins.ring, ins.labels
    width = config.width(sensor)
    origins = np.concatenate([np.zeros((1, 3)), shifted_origins(
        rng, config.origin_shifts, config.shift_radius)])
    shift_sensor = sensor
    if ring is not None and config.origin_shifts > 0 and config.match_table:
        shift_sensor = matched_sensor(points, ring, sensor)
    out: list[Sample] = []
    for k, origin in enumerate(origins):
        ordered = k == 0 and config.use_rings and ring is not None
        ri = project_scan(points, intensity, sensor if ordered or k == 0 else shift_sensor,
                          ring=ring if ordered else None, origin=origin,
                          fov_margin_deg=config.fov_margin_deg)
        lab_full = pixel_labels(labels, ri.pixel_point)
        for a in range(1 + config.augment_per_image):
            crop = make_crop(view, sensor, width, rng, config.camera_shift)
            ch, lab, valid, pp = _crop_sample(ri, config.channels, lab_full, crop)
            if a == 0:
                out.append(Sample(ch, lab, valid, origin, k, None, crop, pp))
            else:
                aug = augment(ch, valid, lab, rng, config.augment)
                out.append(Sample(aug.channels, aug.labels, aug.valid, origin, k, aug.params,
                                  crop, None))
    return out


def channel_sums(sample_channels: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(C, 3) float64 [count, sum, sum of squares] of each channel over valid pixels."""
    ch = np.asarray(sample_channels, dtype=np.float64)
    v = np.asarray(valid, dtype=bool)
    sel = ch[:, v]
    return np.stack([np.full(len(ch), sel.shape[1], dtype=np.float64), sel.sum(1),
                     (sel * sel).sum(1)], 1)


def means_stds(sums: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(C,) means and (C,) stds from summed :func:`channel_sums`; a channel with no spread
    (or no pixels) gets std 1 so dividing by it changes nothing."""
    sums = np.asarray(sums, dtype=np.float64)
    n = np.maximum(sums[:, 0], 1.0)
    mean = sums[:, 1] / n
    var = np.maximum(sums[:, 2] / n - mean * mean, 0.0)
    std = np.sqrt(var)
    std = np.where(std > 1e-6 * np.maximum(1.0, np.abs(mean)), std, 1.0)
    return mean, std
