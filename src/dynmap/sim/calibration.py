"""Per-laser intensity response of a multi-beam LiDAR, and the one fitted to KITTI's HDL-64E.

Every laser of a real spinning LiDAR has its own gain and offset: on KITTI's HDL-64E the same
asphalt reads 0.33 on one laser and 0.16 on the next (lasers 35, 36, 42 and 51, counted from
the top, are dark ones; they hit the road 5-10 m ahead), and the upper block of 32 lasers
reads about 1.23 times brighter than the lower block (a step in the ground's intensity at
11.8 m, where the blocks meet). The simulator's material model gives a *calibrated*
intensity x; a laser reports ``clip(gain * x + offset, 0, 1)``, so dark lasers also report
more zeros, as the real ones do.

:data:`KITTI_HDL64E` was fitted with :func:`dynmap.sim.realism.fit_laser_response` and
:func:`~dynmap.sim.realism.fit_block_gain` on whole real scans (intensity histograms per
laser, the ground next to the seam; no labels) of the 18 KITTI object *training* frames
(``python benchmarks/sim_vs_real.py --fit`` prints the table). The validation frames give
the same pattern (correlation of the offsets 0.98-0.99) but were not used.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynmap.sensors import SensorModel


@dataclass(frozen=True)
class LaserCalibration:
    """Response ``reported = gain[ring] * x + offset[ring]`` (then clipped to [0, 1]).

    Attributes:
        gain: (H,) multiplicative gain per laser (row 0 = top beam).
        offset: (H,) additive offset per laser (intensity units).
    """

    gain: tuple[float, ...]
    offset: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.gain) != len(self.offset) or not self.gain:
            raise ValueError(f"gain and offset need one entry per laser, got {len(self.gain)} "
                             f"and {len(self.offset)}")
        if min(self.gain) <= 0:
            raise ValueError("laser gains must be positive")

    @property
    def rows(self) -> int:
        return len(self.gain)

    def apply(self, x: np.ndarray, ring: np.ndarray) -> np.ndarray:
        """(N,) float64 reported intensity (not yet clipped) of calibrated ``x`` (N,) seen
        by lasers ``ring`` (N,) int."""
        ring = np.asarray(ring, dtype=np.int64)
        if len(ring) and (ring.min() < 0 or ring.max() >= self.rows):
            raise ValueError(f"ring indices must lie in [0, {self.rows}), got "
                             f"{ring.min()}..{ring.max()}")
        return (np.asarray(self.gain)[ring] * np.asarray(x, dtype=np.float64)
                + np.asarray(self.offset)[ring])

    @staticmethod
    def from_fit(gain: np.ndarray, offset: np.ndarray, block_gain: float = 1.0,
                 block: int = 32) -> LaserCalibration:
        """From per-laser ``gain``/``offset`` (relative to their block) and the upper block's
        intensity ratio to the lower one, split evenly (upper x sqrt, lower / sqrt) so the
        scan's overall level stays where the materials put it."""
        g = np.asarray(gain, dtype=np.float64).copy()
        f = np.sqrt(block_gain)
        g[:block] *= f
        g[block:] /= f
        return LaserCalibration(tuple(round(float(v), 4) for v in g),
                                tuple(round(float(v), 4) for v in offset))


#: Fitted on the KITTI object training frames (see the module docstring).
KITTI_HDL64E_BLOCK_GAIN = 1.231
KITTI_HDL64E_GAIN = (
    1.051, 0.917, 0.946, 0.998, 1.121, 0.932, 1.026, 0.950, 1.027, 0.940, 0.958, 0.986,
    1.104, 1.069, 0.959, 0.977, 0.974, 0.992, 1.058, 0.982, 0.939, 1.000, 1.001, 1.054,
    0.977, 0.962, 0.959, 0.991, 0.981, 1.015, 1.018, 0.972, 1.057, 0.978, 0.992, 1.008,
    1.080, 0.947, 1.025, 0.952, 0.978, 0.952, 1.125, 0.967, 0.963, 0.957, 0.983, 0.997,
    1.008, 0.945, 0.930, 1.208, 0.935, 0.997, 1.026, 0.946, 0.894, 0.921, 1.076, 1.064,
    1.102, 0.860, 0.911, 0.910)
KITTI_HDL64E_OFFSET = (
    0.054, 0.040, -0.007, -0.066, -0.042, 0.003, 0.045, 0.011, 0.031, -0.048, -0.002,
    0.028, 0.015, -0.019, 0.001, -0.033, 0.002, -0.000, 0.027, -0.013, 0.044, -0.100,
    0.017, 0.033, -0.016, -0.001, 0.030, 0.021, 0.011, -0.082, 0.019, 0.037, 0.012,
    0.044, 0.050, -0.083, -0.181, 0.029, 0.077, 0.078, -0.028, 0.006, -0.163, 0.029,
    0.026, 0.038, 0.019, -0.035, -0.052, 0.060, 0.106, -0.209, 0.031, -0.042, -0.061,
    0.028, 0.072, 0.118, -0.089, -0.105, -0.141, 0.088, 0.108, 0.063)
KITTI_HDL64E = LaserCalibration.from_fit(np.array(KITTI_HDL64E_GAIN),
                                         np.array(KITTI_HDL64E_OFFSET),
                                         KITTI_HDL64E_BLOCK_GAIN)


def calibration_for(sensor: SensorModel) -> LaserCalibration | None:
    """The measured response of ``sensor``: KITTI's table for the 64-beam ``hdl64e``, None
    (every laser alike) for sensors we have no real scans of."""
    if sensor.name == "hdl64e" and sensor.rows == KITTI_HDL64E.rows:
        return KITTI_HDL64E
    return None
