"""How a run finds each scan's beams (the rows of its range image): ``--ordered``.

``yes``: from the scan's point order (KITTI ``.bin`` scans are stored beam by beam) or its
ring field, trusted. ``no``: from each point's elevation angle and the sensor's table (the
unordered projection). ``auto`` (the default): the ring field where the data has one; for a
format stored in beam order the beams recovered from the order, checked per scan with
:func:`dynmap.projection.ring_problem` (a scan cropped to the camera's view never sweeps
the full circle, so the order gives one beam); a scan that fails the check takes the
unordered projection, and the run says so once.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from dynmap.io.frame import Frame
from dynmap.projection import ring_problem, rings_from_scan_order
from dynmap.sensors import SensorModel

__all__ = ["ORDERED_CHOICES", "BeamOrder", "Ordered"]

log = logging.getLogger(__name__)

Ordered = Literal["auto", "yes", "no"]
ORDERED_CHOICES: tuple[str, ...] = ("auto", "yes", "no")


@dataclass
class BeamOrder:
    """The beams of every scan of one run.

    Args:
        mode: ``auto``, ``yes`` or ``no`` (module docstring).
        stored_in_order: the reader's format keeps points in beam order (KITTI ``.bin``).
        sensor: the sensor of the range images.

    Attributes:
        fallbacks: how many scans ``auto`` sent to the unordered projection.
    """

    mode: Ordered
    stored_in_order: bool
    sensor: SensorModel
    fallbacks: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        if self.mode not in ORDERED_CHOICES:
            raise ValueError(f"ordered must be auto, yes or no, not {self.mode!r}")

    @property
    def ordered(self) -> bool:
        """Scans are projected by their beams (where they can be recovered)."""
        return self.mode == "yes" or (self.mode == "auto" and self.stored_in_order)

    def rings(self, frame: Frame) -> np.ndarray | None:
        """(N,) beam index per point of ``frame`` (0 = top beam), or None for the unordered
        projection."""
        if self.mode == "no" or len(frame.points) == 0:
            return None
        if frame.ring is not None:
            return np.asarray(frame.ring)
        if not self.ordered:
            return None
        rings = rings_from_scan_order(frame.points, self.sensor)
        if self.mode == "yes":
            return rings
        problem = ring_problem(frame.points, rings, self.sensor)
        if problem is None:
            return rings
        if self.fallbacks == 0:
            log.warning("%s: the beams cannot be recovered from the point order (%s); such "
                        "scans use the unordered projection (elevation angles). "
                        "--ordered yes forces the point order, --ordered no always uses the "
                        "elevations.", frame.source or frame.frame_id, problem)
        self.fallbacks += 1
        return None
