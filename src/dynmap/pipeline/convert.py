"""``dynmap convert``: a labelled, posed sequence in the Dynamic Map Benchmark's layout, so
that dynmap and the benchmark's own methods run on the same files and are scored alike.

The conversion is the benchmark's own (KTH-RPL/DynamicMap_Benchmark,
``scripts/py/data/extract_semkitti.py``); see :func:`dynmap.io.export.write_dmb_sequence`
for what is written and :func:`dynmap.classes.semantickitti_to_moving` for the labels.
"""

from __future__ import annotations

from pathlib import Path

from dynmap.errors import DataError
from dynmap.io.readers import open_dataset

__all__ = ["convert_to_dmb"]


def convert_to_dmb(data: str | Path, out: str | Path, *, format: str = "auto",
                   first_scan: int = 0, max_scans: int | None = None,
                   max_range: float = 50.0, ego_range: float = 3.0,
                   labels: bool = True) -> dict[str, int]:
    """Write the labelled scans of ``data`` (a SemanticKITTI sequence, or any reader whose
    frames have SemanticKITTI labels and poses) to ``out`` in the benchmark's layout.

    Args:
        first_scan, max_scans: the scans to convert (the benchmark itself uses a frame range
            per sequence, e.g. 4390–4530 of KITTI 00).
        max_range, ego_range: the benchmark's 50 m cut and 3 m ego radius.
        labels: also write ``labels/`` (the movable ground truth; the benchmark ignores it).

    Returns:
        what :func:`~dynmap.io.export.write_dmb_sequence` returns.

    Raises:
        DataError: no labelled scan with a pose among the selected ones, or ``out`` already
            holds a benchmark sequence.
    """
    from dynmap.io.export import write_dmb_sequence

    reader = open_dataset(data, format)
    out = Path(out)
    if (out / "gt_cloud.pcd").exists() or (out / "pcd").is_dir():
        raise DataError(out, "already holds a Dynamic Map Benchmark sequence (pcd/ or "
                             "gt_cloud.pcd); choose an empty folder")
    if not getattr(reader, "has_poses", False):
        raise DataError(reader.root, "has no poses; the benchmark's scans are in the world "
                                     "frame, so conversion needs poses")
    stop = len(reader) if max_scans is None else min(len(reader), first_scan + max_scans)
    try:
        stats = write_dmb_sequence(out, (reader[i] for i in range(first_scan, stop)),
                                   max_range=max_range, ego_range=ego_range, labels=labels)
    except ValueError as exc:
        raise DataError(reader.root, str(exc)) from None
    if not stats["scans"]:
        raise DataError(reader.root, "no labelled scans among the selected ones (the "
                                     "benchmark needs ground truth)")
    return stats
