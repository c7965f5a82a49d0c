"""The base class of every dataset reader: an indexable, iterable sequence of
:class:`~dynmap.io.frame.Frame` objects (the readers themselves: :mod:`dynmap.io.readers`)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from pathlib import Path
from typing import ClassVar

from dynmap.errors import DataError
from dynmap.io.frame import Frame
from dynmap.sensors import HDL64E, SensorModel


def scan_files(folder: Path, suffix: str) -> list[Path]:
    """The ``suffix`` files of ``folder`` (hidden ones left out), sorted by name."""
    if not folder.is_dir():
        raise DataError(folder, "folder does not exist")
    files = sorted(p for p in folder.iterdir() if p.suffix == suffix and not p.name.startswith("."))
    return files


class DatasetReader(ABC):
    """A sequence of scans on disk. Indexable, iterable, with a length.

    Attributes:
        format: registry name of the layout.
        root: the folder given by the user.
        frame_ids: scan names in order, e.g. ``["000000", "000001", …]``.
        sensor: the sensor model assumed for range images (HDL-64E unless told).
        ordered: scans are stored beam by beam in KITTI order (the ordered projection path
            applies).
        has_poses: every frame carries a pose.
    """

    format: ClassVar[str]
    ordered: bool = False
    has_poses: bool = False

    def __init__(self, root: str | Path, sensor: SensorModel = HDL64E) -> None:
        self.root = Path(root)
        self.sensor = sensor
        self.frame_ids: list[str] = []

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __getitem__(self, index: int) -> Frame:
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"{self.root}: frame {index} out of range ({n} frames)")
        return self.read(index % n)

    def use_scans(self, folder: Path, suffix: str) -> list[Path]:
        """The ``suffix`` scan files of ``folder``, named in ``frame_ids``.

        Raises:
            DataError: the folder does not exist or holds no such scan.
        """
        scans = scan_files(folder, suffix)
        if not scans:
            raise DataError(folder, f"no {suffix} scans found")
        self.frame_ids = [p.stem for p in scans]
        return scans

    @abstractmethod
    def read(self, index: int) -> Frame:
        """Read frame ``index`` (0 ≤ index < len)."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.root)!r}, {len(self)} frames)"
