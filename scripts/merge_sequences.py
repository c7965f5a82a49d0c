"""Merge SemanticKITTI sequence folders into one training folder (symbolic links).

    python scripts/merge_sequences.py OUT SEQ [SEQ ...] [--every N]

Scans (velodyne/*.bin with their labels/*.label) are renumbered 000000, 000001, … in the
order given, every N-th scan of each sequence. Poses are left out: training needs none.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def merge(out: Path, sequences: list[Path], every: int = 1) -> int:
    """Link every ``every``-th labelled scan of ``sequences`` into ``out``; returns the count."""
    for sub in ("velodyne", "labels"):
        (out / sub).mkdir(parents=True, exist_ok=False)
    k = 0
    for seq in sequences:
        for scan in sorted((seq / "velodyne").glob("*.bin"))[::every]:
            label = seq / "labels" / f"{scan.stem}.label"
            if not label.exists():
                continue
            os.symlink(scan.resolve(), out / "velodyne" / f"{k:06d}.bin")
            os.symlink(label.resolve(), out / "labels" / f"{k:06d}.label")
            k += 1
    return k


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("sequences", type=Path, nargs="+")
    ap.add_argument("--every", type=int, default=1)
    args = ap.parse_args()
    k = merge(args.out, args.sequences, args.every)
    print(f"{k} scans linked into {args.out}")


if __name__ == "__main__":
    main()
