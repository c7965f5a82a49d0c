"""The one record every reader returns."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dynmap.io.kitti import KittiCalib, ObjectLabel


@dataclass(frozen=True, eq=False)
class Frame:
    """One LiDAR scan with whatever the dataset provides beside it.

    Missing information is ``None``, never a shorter tuple. Points are always in the sensor
    frame (readers of world-frame formats transform them back with the pose).

    Attributes:
        index: position of the scan in its sequence (0-based).
        frame_id: the scan's name in the dataset, e.g. ``"000042"``.
        points: (N, 3) float32, sensor frame [m]; non-finite points have been dropped.
        intensity: (N,) float32 reflectance in [0, 1], or None.
        ring: (N,) int16 beam index (0 = top beam), or None where the format has none.
        labels: (N,) uint16 SemanticKITTI class ids, or None (no label file for this scan).
        instances: (N,) uint16 instance ids, or None.
        dynamic: (N,) uint8 ground truth of the *movable* objective (the paper's: parked
            or moving objects), 0 static / 1 dynamic / 2 ignore, derived from ``labels``; or
            None. KITTI object boxes are turned into point labels by
            :mod:`dynmap.model.labels`, not by the reader.
        moving: (N,) uint8 ground truth of the *moving* objective as the format gives it
            (the Dynamic Map Benchmark's PCDs: 1 on points that moved), or None; where it is
            None but ``labels`` exist, it follows from them
            (:func:`dynmap.classes.semantickitti_to_moving`).
        pose: (4, 4) float64 sensor-to-world transform, or None.
        timestamp: seconds since the first scan, or None.
        objects: KITTI object labels (camera frame boxes), or None.
        calib: KITTI camera calibration, or None.
        image_path: path of the camera image (pictures only), or None.
        source: path of the scan file.
        dropped_points: how many non-finite points the reader removed.
        kept_mask: (N_file,) bool, which of the file's points were kept (None if all were);
            per-point outputs can be scattered back to the file's order with it.
    """

    index: int
    frame_id: str
    points: np.ndarray
    intensity: np.ndarray | None = None
    ring: np.ndarray | None = None
    labels: np.ndarray | None = None
    instances: np.ndarray | None = None
    dynamic: np.ndarray | None = None
    moving: np.ndarray | None = None
    pose: np.ndarray | None = None
    timestamp: float | None = None
    objects: tuple[ObjectLabel, ...] | None = None
    calib: KittiCalib | None = None
    image_path: Path | None = None
    source: Path | None = None
    dropped_points: int = 0
    kept_mask: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        n = len(self.points)
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise ValueError(f"{self.source}: points must be (N, 3), got {self.points.shape}")
        for name in ("intensity", "ring", "labels", "instances", "dynamic", "moving"):
            arr = getattr(self, name)
            if arr is not None and len(arr) != n:
                raise ValueError(f"{self.source}: {name} has {len(arr)} entries for {n} points")
        # Frames are shared between stages; freeze the arrays so nobody edits them in place.
        for name in ("points", "intensity", "ring", "labels", "instances", "dynamic", "moving",
                     "pose", "kept_mask"):
            arr = getattr(self, name)
            if isinstance(arr, np.ndarray):
                arr.flags.writeable = False

    @property
    def num_points(self) -> int:
        return len(self.points)

    def world_points(self) -> np.ndarray:
        """(N, 3) float64 points in the world frame; requires a pose."""
        if self.pose is None:
            raise ValueError(f"{self.source}: frame {self.frame_id} has no pose")
        # Written out per axis: BLAS's matmul of an (N, 3) by a 3x3 was 10x slower here
        # (OpenBLAS threads spin on small products) and its rounding depends on the machine.
        p = self.points.astype(np.float64)
        R, t = self.pose[:3, :3], self.pose[:3, 3]
        out = np.empty_like(p)
        for i in range(3):
            out[:, i] = p[:, 0] * R[i, 0] + p[:, 1] * R[i, 1] + p[:, 2] * R[i, 2] + t[i]
        return out
