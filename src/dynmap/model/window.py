"""The network's window on a range image: which columns of the 360° image it sees (views),
how a window is cut and zero-padded to the network's input size (:class:`CropPad`), the
prepared input of one scan in one view (:func:`view_input`), and the channel names it takes.

Views: ``camera`` (the ``crop_width`` columns facing forward, KITTI's camera field of view),
``random`` (a window starting at a random column, wrapping around the 360° seam; training
only), ``full`` (all columns). Pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynmap.projection import CHANNELS, RangeImage, project_scan
from dynmap.sensors import SensorModel

__all__ = ["VIEWS", "CropPad", "ViewInput", "check_channels", "make_crop",
           "next_power_of_two", "parse_channels", "view_input"]

VIEWS = ("camera", "random", "full")


def check_channels(channels: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """Validate modality names; returns them as a tuple."""
    names = tuple(channels)
    if not names:
        raise ValueError("need at least one channel")
    bad = [c for c in names if c not in CHANNELS]
    if bad:
        raise ValueError(f"unknown channel(s) {', '.join(bad)}; known: {', '.join(CHANNELS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"channel listed twice in {', '.join(names)}")
    return names


def parse_channels(text: str) -> tuple[str, ...]:
    """``"rangediff,intensity,height"`` → validated tuple (case-insensitive, spaces allowed)."""
    return check_channels(tuple(c.strip().lower() for c in text.split(",") if c.strip()))


def next_power_of_two(n: int) -> int:
    return 1 << max(0, int(n - 1).bit_length())


@dataclass(frozen=True)
class CropPad:
    """A column window of a full range image, zero-padded to a power-of-two size.

    ``apply`` maps full images (…, H, W) to network inputs (…, out_h, out_w); ``invert`` maps
    network outputs back to full images (pixels outside the window get ``fill``); and
    ``crop_point_pixel`` maps the points' flat pixel indices into the padded window (−1 if a
    point lies outside it). The window may wrap around the 360° seam.

    Attributes:
        full_shape: (H, W) of the full image.
        col_start: first column of the window in the full image.
        width: window width in columns.
        out_shape: padded (H', W') with H' ≥ H, W' ≥ width; padding goes at the bottom and right.
    """

    full_shape: tuple[int, int]
    col_start: int
    width: int
    out_shape: tuple[int, int]

    @classmethod
    def make(cls, full_shape: tuple[int, int], col_start: int = 0, width: int | None = None,
             multiple: int | None = None) -> CropPad:
        """Window of ``width`` columns from ``col_start``, padded to powers of two (or, with
        ``multiple``, to the next multiple of it)."""
        h, w = full_shape
        width = w if width is None else width
        if not 0 < width <= w:
            raise ValueError(f"crop width {width} must be in (0, {w}]")
        if multiple:
            out = (-(-h // multiple) * multiple, -(-width // multiple) * multiple)
        else:
            out = (next_power_of_two(h), next_power_of_two(width))
        return cls((h, w), col_start % w, width, out)

    @classmethod
    def forward(cls, sensor: SensorModel, width: int = 512, shift: int = 0) -> CropPad:
        """The ``width`` columns facing forward (+x), centred on column cols/2: KITTI's camera
        field of view for width 512 of 2048 (90°); ``shift`` moves the window by that many
        columns (wrapping around the 360° seam)."""
        return cls.make(sensor.shape, sensor.cols // 2 - width // 2 + shift, width)

    @property
    def columns(self) -> np.ndarray:
        """(width,) int64 full-image columns of the window, in order."""
        return (self.col_start + np.arange(self.width)) % self.full_shape[1]

    def apply(self, image: np.ndarray, fill: float = 0) -> np.ndarray:
        """(…, H, W) → (…, out_h, out_w): the window, padded with ``fill``."""
        image = np.asarray(image)
        if image.shape[-2:] != self.full_shape:
            raise ValueError(f"image shape {image.shape[-2:]} does not match {self.full_shape}")
        out = np.full(image.shape[:-2] + self.out_shape, fill, dtype=image.dtype)
        out[..., : self.full_shape[0], : self.width] = image[..., self.columns]
        return out

    def invert(self, window: np.ndarray, fill: float = 0) -> np.ndarray:
        """(…, out_h, out_w) → (…, H, W): put the window back; other pixels get ``fill``."""
        window = np.asarray(window)
        if window.shape[-2:] != self.out_shape:
            raise ValueError(f"window shape {window.shape[-2:]} does not match {self.out_shape}")
        out = np.full(window.shape[:-2] + self.full_shape, fill, dtype=window.dtype)
        out[..., self.columns] = window[..., : self.full_shape[0], : self.width]
        return out

    def crop_point_pixel(self, point_pixel: np.ndarray) -> np.ndarray:
        """(N,) flat full-image indices → (N,) flat indices into the padded window, or −1."""
        point_pixel = np.asarray(point_pixel, dtype=np.int64)
        w_full = self.full_shape[1]
        row, col = np.divmod(point_pixel, w_full)
        rel = (col - self.col_start) % w_full
        inside = (point_pixel >= 0) & (rel < self.width)
        return np.where(inside, row * self.out_shape[1] + rel, -1)


def make_crop(view: str, sensor: SensorModel, width: int,
              rng: np.random.Generator | None = None, camera_shift: int = 0) -> CropPad:
    """The column window of ``view`` (random windows need ``rng``). ``camera_shift`` > 0
    (training only): the camera window moved by a whole number of columns drawn uniformly
    from [−camera_shift, camera_shift] (needs ``rng``; 0 draws nothing)."""
    if view == "camera":
        if camera_shift < 0:
            raise ValueError(f"camera_shift must be >= 0, got {camera_shift}")
        if camera_shift == 0:
            return CropPad.forward(sensor, width)
        if rng is None:
            raise ValueError("a shifted camera view needs a random generator")
        return CropPad.forward(sensor, width, int(rng.integers(-camera_shift,
                                                               camera_shift + 1)))
    if view == "random":
        if rng is None:
            raise ValueError("a random view needs a random generator")
        return CropPad.make(sensor.shape, int(rng.integers(sensor.cols)), width)
    if view == "full":
        return CropPad.make(sensor.shape)
    raise ValueError(f"unknown view {view!r}; known: {', '.join(VIEWS)}")


@dataclass(frozen=True, eq=False)
class ViewInput:
    """A scan prepared for the network in one view (validation, evaluation, prediction).

    Attributes:
        channels: (C, H', W') float32 raw modalities of the window, padded.
        crop: the window.
        point_pixel: (N,) int64 flat index of every point's pixel in the padded window (−1:
            the point is outside the window or the image).
        image: the full range image (for pictures; ``image.valid`` etc.).
    """

    channels: np.ndarray
    crop: CropPad
    point_pixel: np.ndarray
    image: RangeImage

    def point_values(self, window_values: np.ndarray, fill: float = np.nan) -> np.ndarray:
        """(H', W') per-pixel values of the window → (N,) float32 per point (``fill``
        where a point has no pixel in the window)."""
        flat = np.asarray(window_values, dtype=np.float32).reshape(-1)
        out = np.full(len(self.point_pixel), fill, dtype=np.float32)
        inside = self.point_pixel >= 0
        out[inside] = flat[self.point_pixel[inside]]
        return out


def view_input(points: np.ndarray, intensity: np.ndarray | None, sensor: SensorModel,
               channels: tuple[str, ...], view: str = "full", ring: np.ndarray | None = None,
               crop_width: int | None = None, fov_margin_deg: float = 5.0) -> ViewInput:
    """Project a scan from its own origin and cut the ``camera`` or ``full`` window."""
    if view == "random":
        raise ValueError("the random view is for training only; use camera or full")
    ri = project_scan(points, intensity, sensor, ring=ring, fov_margin_deg=fov_margin_deg)
    width = crop_width if crop_width is not None else max(1, sensor.cols // 4)
    crop = make_crop(view, sensor, width)
    return ViewInput(crop.apply(ri.channels(check_channels(channels)), 0.0), crop,
                     crop.crop_point_pixel(ri.point_pixel), ri)
