"""What KITTI's HDL-64E does that a sensor model must copy: each laser's own intensity
response, and the recording car's self-occlusion.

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
:data:`KITTI_EGO_MASK` (the car's roof, mast and bonnet in the beams' way) was fitted on
the same frames with :func:`dynmap.sim.realism.fit_ego_mask`.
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


#: Where each laser's points lie [deg], top laser first: the median elevation of its points
#: in the 18 KITTI object training scans (the lasers sit at different heights and angles
#: in the head; the data sheet's +2 to -24.8 deg describes the fan only roughly).
KITTI_HDL64E_ELEVATIONS = (
    2.551, 2.189, 1.934, 1.481, 1.227, 0.810, 0.552, 0.185, -0.160, -0.565, -0.847,
    -1.175, -1.540, -1.878, -2.211, -2.554, -2.859, -3.216, -3.489, -3.851, -4.142,
    -4.466, -4.795, -5.119, -5.481, -5.800, -6.106, -6.374, -6.748, -7.100, -7.328,
    -7.692, -8.326, -8.853, -9.314, -9.711, -10.177, -10.775, -11.275, -11.703, -12.152,
    -12.578, -13.108, -13.624, -14.198, -14.635, -15.129, -15.492, -16.105, -16.626,
    -17.188, -17.648, -18.145, -18.551, -19.006, -19.550, -20.059, -20.655, -21.140,
    -21.541, -21.986, -22.618, -23.140, -23.622)


def elevations_for(sensor: SensorModel) -> tuple[float, ...] | None:
    """The measured beam elevations [deg] of ``sensor`` (KITTI's for the 64-beam
    ``hdl64e``), None where we have no real scans of it."""
    if sensor.name == "hdl64e" and sensor.rows == len(KITTI_HDL64E_ELEVATIONS):
        return KITTI_HDL64E_ELEVATIONS
    return None


def calibration_for(sensor: SensorModel) -> LaserCalibration | None:
    """The measured response of ``sensor``: KITTI's table for the 64-beam ``hdl64e``, None
    (every laser alike) for sensors we have no real scans of."""
    if sensor.name == "hdl64e" and sensor.rows == KITTI_HDL64E.rows:
        return KITTI_HDL64E
    return None


@dataclass(frozen=True)
class EgoBlock:
    """Beams with azimuth in [az_min, az_max] [deg] and elevation between el_min and el_max
    [deg] hit the ego vehicle (roof, antenna mast) and give no point."""

    az_min: float
    az_max: float
    el_max: float
    el_min: float = -90.0


#: Self-occlusion of KITTI's recording car (rear roof, GPS mast on the right, bonnet, roof
#: corners): azimuth runs that none of the 18 KITTI object training scans has a point in,
#: laser by laser from laser 36 down, runs that continue from laser to laser merged
#: (:func:`dynmap.sim.realism.fit_ego_mask`; printed by ``python benchmarks/sim_vs_real.py
#: --fit``), on the measured elevations :data:`KITTI_HDL64E_ELEVATIONS`.
KITTI_EGO_MASK: tuple[EgoBlock, ...] = (
    EgoBlock(158.03, 165.23, -12.84, -13.37), EgoBlock(-161.02, -153.81, -12.84,
    -13.37), EgoBlock(154.69, 163.12, -13.37, -13.91), EgoBlock(-164.36, -155.92,
    -13.37, -13.91), EgoBlock(156.62, 165.94, -13.91, -14.42), EgoBlock(-162.42,
    -153.11, -13.91, -14.42), EgoBlock(154.34, 162.77, -14.42, -14.88),
    EgoBlock(-164.36, -156.45, -14.42, -14.88), EgoBlock(158.55, 164.88, -14.88,
    -15.31), EgoBlock(157.68, 158.38, -14.88, -15.31), EgoBlock(-160.84, -154.51,
    -14.88, -15.31), EgoBlock(155.74, 161.19, -15.31, -15.80), EgoBlock(-72.77, -66.27,
    -15.31, -15.80), EgoBlock(-162.95, -158.20, -15.31, -15.80), EgoBlock(159.79,
    165.76, -15.80, -16.37), EgoBlock(-61.88, -58.71, -15.80, -16.37), EgoBlock(-72.07,
    -62.58, -15.80, -16.37), EgoBlock(-161.19, -155.92, -15.80, -16.37),
    EgoBlock(157.68, 163.30, -16.37, -16.91), EgoBlock(-80.51, -62.93, -16.37, -16.91),
    EgoBlock(-164.00, -159.08, -16.37, -16.91), EgoBlock(160.84, 165.23, -16.91,
    -17.42), EgoBlock(-65.21, -56.60, -16.91, -17.42), EgoBlock(-76.11, -65.57, -16.91,
    -17.42), EgoBlock(-162.07, -157.50, -16.91, -17.42), EgoBlock(158.55, 162.77,
    -17.42, -17.90), EgoBlock(-70.14, -61.70, -17.42, -17.90), EgoBlock(-83.14, -70.49,
    -17.42, -17.90), EgoBlock(-164.18, -160.49, -17.42, -17.90), EgoBlock(178.42,
    180.00, -17.90, -18.35), EgoBlock(172.79, 176.31, -17.90, -18.35), EgoBlock(171.04,
    171.91, -17.90, -18.35), EgoBlock(160.31, 164.71, -17.90, -18.35), EgoBlock(-61.88,
    -57.30, -17.90, -18.35), EgoBlock(-65.04, -62.05, -17.90, -18.35), EgoBlock(-78.75,
    -65.74, -17.90, -18.35), EgoBlock(-161.89, -157.85, -17.90, -18.35),
    EgoBlock(-173.14, -172.09, -17.90, -18.35), EgoBlock(-176.66, -175.43, -17.90,
    -18.35), EgoBlock(-180.00, -177.19, -17.90, -18.35), EgoBlock(169.80, 180.00,
    -18.35, -18.78), EgoBlock(161.89, 168.93, -18.35, -18.78), EgoBlock(157.32, 161.54,
    -18.35, -18.78), EgoBlock(-83.50, -61.88, -18.35, -18.78), EgoBlock(-166.46,
    -159.61, -18.35, -18.78), EgoBlock(-170.86, -169.28, -18.35, -18.78),
    EgoBlock(-180.00, -171.91, -18.35, -18.78), EgoBlock(159.96, 180.00, -18.78,
    -19.28), EgoBlock(-77.52, -55.20, -18.78, -19.28), EgoBlock(-164.71, -155.92,
    -18.78, -19.28), EgoBlock(-180.00, -167.52, -18.78, -19.28), EgoBlock(156.97,
    180.00, -19.28, -19.80), EgoBlock(127.44, 128.85, -19.28, -19.80), EgoBlock(-81.74,
    -60.47, -19.28, -19.80), EgoBlock(-129.55, -128.85, -19.28, -19.80),
    EgoBlock(-162.77, -158.03, -19.28, -19.80), EgoBlock(-180.00, -163.83, -19.28,
    -19.80), EgoBlock(158.20, 180.00, -19.80, -20.36), EgoBlock(129.73, 135.53, -19.80,
    -20.36), EgoBlock(-77.70, -56.25, -19.80, -20.36), EgoBlock(-128.85, -123.93,
    -19.80, -20.36), EgoBlock(-180.00, -154.86, -19.80, -20.36), EgoBlock(154.51,
    180.00, -20.36, -20.90), EgoBlock(125.33, 133.07, -20.36, -20.90), EgoBlock(1.58,
    9.49, -20.36, -20.90), EgoBlock(-7.91, 0.35, -20.36, -20.90), EgoBlock(-9.84, -8.09,
    -20.36, -20.90), EgoBlock(-81.74, -62.75, -20.36, -20.90), EgoBlock(-134.47,
    -126.91, -20.36, -20.90), EgoBlock(-161.54, -156.09, -20.36, -20.90),
    EgoBlock(-180.00, -164.00, -20.36, -20.90), EgoBlock(155.39, 180.00, -20.90,
    -21.34), EgoBlock(129.90, 136.76, -20.90, -21.34), EgoBlock(9.84, 14.77, -20.90,
    -21.34), EgoBlock(8.44, 9.14, -20.90, -21.34), EgoBlock(1.41, 8.09, -20.90, -21.34),
    EgoBlock(-1.76, -0.70, -20.90, -21.34), EgoBlock(-4.57, -3.34, -20.90, -21.34),
    EgoBlock(-13.54, -8.61, -20.90, -21.34), EgoBlock(-71.37, -57.13, -20.90, -21.34),
    EgoBlock(-77.52, -72.07, -20.90, -21.34), EgoBlock(-124.10, -123.05, -20.90,
    -21.34), EgoBlock(-131.66, -124.63, -20.90, -21.34), EgoBlock(-180.00, -152.58,
    -20.90, -21.34), EgoBlock(152.23, 180.00, -21.34, -21.76), EgoBlock(124.45, 133.42,
    -21.34, -21.76), EgoBlock(14.06, 15.47, -21.34, -21.76), EgoBlock(11.07, 13.89,
    -21.34, -21.76), EgoBlock(7.38, 8.61, -21.34, -21.76), EgoBlock(-4.92, 6.33, -21.34,
    -21.76), EgoBlock(-7.03, -5.45, -21.34, -21.76), EgoBlock(-10.37, -8.61, -21.34,
    -21.76), EgoBlock(-15.64, -12.48, -21.34, -21.76), EgoBlock(-82.44, -66.62, -21.34,
    -21.76), EgoBlock(-135.35, -126.21, -21.34, -21.76), EgoBlock(-161.19, -154.16,
    -21.34, -21.76), EgoBlock(-180.00, -163.12, -21.34, -21.76), EgoBlock(154.34,
    180.00, -21.76, -22.30), EgoBlock(135.53, 138.34, -21.76, -22.30), EgoBlock(129.20,
    135.18, -21.76, -22.30), EgoBlock(15.47, 16.70, -21.76, -22.30), EgoBlock(13.36,
    14.06, -21.76, -22.30), EgoBlock(-6.50, 11.07, -21.76, -22.30), EgoBlock(-16.17,
    -8.96, -21.76, -22.30), EgoBlock(-28.12, -24.96, -21.76, -22.30), EgoBlock(-35.86,
    -33.22, -21.76, -22.30), EgoBlock(-76.29, -62.58, -21.76, -22.30), EgoBlock(-123.05,
    -121.82, -21.76, -22.30), EgoBlock(-130.78, -123.22, -21.76, -22.30),
    EgoBlock(-180.00, -150.29, -21.76, -22.30), EgoBlock(150.47, 180.00, -22.30,
    -22.88), EgoBlock(136.93, 139.57, -22.30, -22.88), EgoBlock(133.24, 134.30, -22.30,
    -22.88), EgoBlock(132.01, 132.89, -22.30, -22.88), EgoBlock(127.27, 131.84, -22.30,
    -22.88), EgoBlock(125.33, 126.04, -22.30, -22.88), EgoBlock(33.93, 36.91, -22.30,
    -22.88), EgoBlock(25.66, 29.36, -22.30, -22.88), EgoBlock(-18.28, 18.46, -22.30,
    -22.88), EgoBlock(-32.17, -28.12, -22.30, -22.88), EgoBlock(-39.38, -35.51, -22.30,
    -22.88), EgoBlock(-72.07, -71.37, -22.30, -22.88), EgoBlock(-80.51, -72.60, -22.30,
    -22.88), EgoBlock(-134.30, -127.09, -22.30, -22.88), EgoBlock(-140.62, -139.92,
    -22.30, -22.88), EgoBlock(-180.00, -152.23, -22.30, -22.88), EgoBlock(152.23,
    180.00, -22.88, -23.38), EgoBlock(139.92, 145.02, -22.88, -23.38), EgoBlock(134.12,
    137.64, -22.88, -23.38), EgoBlock(132.19, 133.42, -22.88, -23.38), EgoBlock(130.08,
    131.84, -22.88, -23.38), EgoBlock(35.33, 40.08, -22.88, -23.38), EgoBlock(28.48,
    32.52, -22.88, -23.38), EgoBlock(-18.46, 20.39, -22.88, -23.38), EgoBlock(-29.71,
    -25.31, -22.88, -23.38), EgoBlock(-33.40, -32.34, -22.88, -23.38), EgoBlock(-37.09,
    -33.57, -22.88, -23.38), EgoBlock(-75.76, -68.20, -22.88, -23.38), EgoBlock(-127.09,
    -124.63, -22.88, -23.38), EgoBlock(-131.13, -127.79, -22.88, -23.38),
    EgoBlock(-138.16, -134.65, -22.88, -23.38), EgoBlock(-180.00, -148.36, -22.88,
    -23.38), EgoBlock(148.36, 180.00, -23.38, -24.62), EgoBlock(144.84, 147.66, -23.38,
    -24.62), EgoBlock(135.35, 142.03, -23.38, -24.62), EgoBlock(125.16, 134.65, -23.38,
    -24.62), EgoBlock(31.64, 37.44, -23.38, -24.62), EgoBlock(25.31, 29.53, -23.38,
    -24.62), EgoBlock(18.46, 20.21, -23.38, -24.62), EgoBlock(-17.05, 18.11, -23.38,
    -24.62), EgoBlock(-20.04, -18.81, -23.38, -24.62), EgoBlock(-33.93, -28.48, -23.38,
    -24.62), EgoBlock(-34.98, -34.28, -23.38, -24.62), EgoBlock(-39.55, -36.04, -23.38,
    -24.62), EgoBlock(-81.04, -76.82, -23.38, -24.62), EgoBlock(-136.05, -126.21,
    -23.38, -24.62), EgoBlock(-144.14, -137.99, -23.38, -24.62), EgoBlock(-180.00,
    -150.47, -23.38, -24.62),
)
