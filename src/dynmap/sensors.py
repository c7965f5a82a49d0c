"""Spinning-LiDAR sensor models: beam elevation tables and range-image geometry.

A :class:`SensorModel` fixes the shape of the range image (one row per beam, ``cols`` azimuth
bins per revolution) and how a direction maps to a pixel. Rows run top (highest elevation) to
bottom; column 0 looks backwards (azimuth +180°), column ``cols // 2`` looks forward along +x,
and azimuth grows to the left (counter-clockwise seen from above), so the image reads left to
right as a driver would see it. Everything here is pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np


@dataclass(frozen=True)
class SensorModel:
    """Geometry of a spinning multi-beam LiDAR.

    Attributes:
        name: short identifier, e.g. ``"hdl64e"``.
        elevations_deg: beam elevation angles [deg], one per row, strictly decreasing
            (row 0 is the top beam).
        cols: azimuth bins per full revolution (range-image width).
        mount_height: height of the sensor above the ground [m] (used by the simulator and
            for ground-relative heights).
        max_range: largest range the sensor reports [m]; farther returns are missing.
        min_range: returns closer than this are discarded by the sensor [m].
        rate_hz: revolutions per second.
    """

    name: str
    elevations_deg: tuple[float, ...]
    cols: int = 2048
    mount_height: float = 1.73
    max_range: float = 120.0
    min_range: float = 0.9
    rate_hz: float = 10.0

    def __post_init__(self) -> None:
        elev = np.asarray(self.elevations_deg, dtype=np.float64)
        if elev.ndim != 1 or elev.size < 1:
            raise ValueError(f"sensor {self.name!r}: elevations_deg must be a non-empty 1-D table")
        if elev.size > 1 and not np.all(np.diff(elev) < 0):
            raise ValueError(
                f"sensor {self.name!r}: elevations_deg must be strictly decreasing (top beam first)"
            )
        if self.cols < 1:
            raise ValueError(f"sensor {self.name!r}: cols must be positive, got {self.cols}")

    @property
    def rows(self) -> int:
        """Number of beams, i.e. range-image height."""
        return len(self.elevations_deg)

    @property
    def shape(self) -> tuple[int, int]:
        """Range-image shape ``(rows, cols)``."""
        return (self.rows, self.cols)

    @property
    def elevations_rad(self) -> np.ndarray:
        """(rows,) float64 beam elevations [rad], decreasing."""
        return np.radians(np.asarray(self.elevations_deg, dtype=np.float64))

    def row_boundaries_rad(self) -> np.ndarray:
        """(rows + 1,) float64 elevation boundaries [rad] between rows, decreasing.

        Inner boundaries lie half-way between neighbouring beams; the outer ones are half a
        neighbouring spacing beyond the top and bottom beam, so every row owns the elevations
        nearest to its beam.
        """
        elev = self.elevations_rad
        if elev.size == 1:
            half = np.radians(0.5)
            return np.array([elev[0] + half, elev[0] - half])
        mid = 0.5 * (elev[:-1] + elev[1:])
        top = elev[0] + 0.5 * (elev[0] - elev[1])
        bottom = elev[-1] - 0.5 * (elev[-2] - elev[-1])
        return np.concatenate([[top], mid, [bottom]])

    def azimuth_of_column(self, col: np.ndarray | int) -> np.ndarray:
        """Azimuth [rad] of the centre of column ``col`` (inverse of the column mapping)."""
        col = np.asarray(col, dtype=np.float64)
        return np.pi * (1.0 - 2.0 * (col + 0.5) / self.cols)

    def pixel_directions(self) -> np.ndarray:
        """(rows, cols, 3) float64 unit vectors of every pixel centre, sensor frame."""
        az = self.azimuth_of_column(np.arange(self.cols))
        el = self.elevations_rad
        cos_el = np.cos(el)[:, None]
        dirs = np.empty((self.rows, self.cols, 3), dtype=np.float64)
        dirs[..., 0] = cos_el * np.cos(az)[None, :]
        dirs[..., 1] = cos_el * np.sin(az)[None, :]
        dirs[..., 2] = np.sin(el)[:, None]
        return dirs


def _two_blocks(top: float, split_hi: float, split_lo: float, bottom: float, n: int) -> tuple:
    upper = np.linspace(top, split_hi, n // 2)
    lower = np.linspace(split_lo, bottom, n - n // 2)
    return tuple(float(round(v, 4)) for v in np.concatenate([upper, lower]))


def _uniform(top: float, bottom: float, n: int) -> tuple:
    return tuple(float(round(v, 4)) for v in np.linspace(top, bottom, n))


#: Velodyne HDL-64E (S2, as on KITTI): an upper block of 32 beams at about 1/3° spacing and a
#: denser-at-the-horizon lower block of 32 beams at about 1/2° spacing, +2° to -24.8°.
HDL64E = SensorModel("hdl64e", _two_blocks(2.0, -8.33, -8.83, -24.8, 64), cols=2048)
#: Velodyne HDL-32E: 32 beams, +10.67° to -30.67° in 1.33° steps.
HDL32E = SensorModel("hdl32e", _uniform(10.67, -30.67, 32), cols=2048, max_range=100.0)
#: Velodyne VLP-16 (Puck): 16 beams, +15° to -15° in 2° steps.
VLP16 = SensorModel("vlp16", _uniform(15.0, -15.0, 16), cols=1024, max_range=100.0)
#: Ouster OS1-128: 128 beams uniformly over 45° (+22.5° to -22.5°).
OS1_128 = SensorModel("os1-128", _uniform(22.5, -22.5, 128), cols=2048, max_range=120.0)

SENSORS: dict[str, SensorModel] = {s.name: s for s in (HDL64E, HDL32E, VLP16, OS1_128)}
#: the registered sensor names, as a type for configuration fields (the keys of SENSORS)
SensorName = Literal["hdl64e", "hdl32e", "vlp16", "os1-128"]


def get_sensor(name: str) -> SensorModel:
    """Look up a sensor model by name (``hdl64e``, ``hdl32e``, ``vlp16``, ``os1-128``)."""
    try:
        return SENSORS[name.lower()]
    except KeyError:
        raise ValueError(f"unknown sensor {name!r}; known: {', '.join(sorted(SENSORS))}") from None


def sensor_for_beams(n_beams: int) -> SensorModel:
    """The registered sensor with ``n_beams`` beams (e.g. detected from a ring field)."""
    for s in SENSORS.values():
        if s.rows == n_beams:
            return s
    raise ValueError(f"no registered sensor has {n_beams} beams; known: "
                     + ", ".join(f"{s.name} ({s.rows})" for s in SENSORS.values()))
