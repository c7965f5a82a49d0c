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
    """The files of ``folder`` whose name ends in ``suffix`` (hidden ones left out), sorted
    by name."""
    if not folder.is_dir():
        raise DataError(folder, "folder does not exist" + layout_hint(folder.parent))
    files = sorted(p for p in folder.iterdir() if p.name.endswith(suffix)
                   and not p.name.startswith(".") and p.is_file())
    return files


def layout_hint(folder: Path) -> str:
    """A hint for a folder that holds no scans itself but a known layout below it."""
    for sub in ("training", "testing"):
        if (folder / sub / "velodyne").is_dir():
            return f"; it holds a KITTI object split: give {folder / sub}"
    seqs = folder / "sequences"
    if seqs.is_dir():
        names = sorted(p.name for p in seqs.iterdir() if (p / "velodyne").is_dir())
        if names:
            return f"; it holds SemanticKITTI sequences: give one, e.g. {seqs / names[0]}"
    if (folder / "samples" / "LIDAR_TOP").is_dir():
        return "; it looks like a nuScenes dataroot: use --format nuscenes"
    return ""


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
            raise DataError(folder, f"no {suffix} scans found" + layout_hint(folder))
        self.frame_ids = [p.stem for p in scans]
        return scans

    @abstractmethod
    def read(self, index: int) -> Frame:
        """Read frame ``index`` (0 ≤ index < len)."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.root)!r}, {len(self)} frames)"
