"""Output paths, checked before any work: a results folder is a writable folder that holds no
earlier results unless the caller asks to replace them (``overwrite``) or to continue them
(``resume``), so two runs never mix in one folder; a single output file has a writable
folder to go to.

Each command names the entries it writes (``owned``, glob patterns relative to the folder):
those are what counts as earlier results and what ``overwrite`` removes; anything else in
the folder is left alone.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterable
from pathlib import Path

from dynmap.errors import DataError

__all__ = ["EVALUATE_OUTPUTS", "MAP_RUN_OUTPUTS", "PREDICT_OUTPUTS", "check_output_file",
           "check_output_folder", "earlier_results"]

#: what ``dynmap map`` / ``compare`` / ``run`` write
MAP_RUN_OUTPUTS = ("config.yaml", "metrics.json", "comparison.md", "comparison.csv",
                   "report.md", "report.html", "maps", "pictures", "probabilities", "labels",
                   "pcd", "static_map.ply", "static_map.pcd", "*_output.pcd", "checkpoint",
                   "poses_kiss_icp.txt")
#: what ``dynmap predict`` writes
PREDICT_OUTPUTS = ("probabilities", "labels", "pictures", "summary.json", "model.onnx")
#: what ``dynmap evaluate`` writes (with several datasets also one folder per dataset)
EVALUATE_OUTPUTS = ("metrics.json", "report.md", "report.html", "reliability.png",
                    "thresholds.png", "figures", "config.yaml", "model.onnx")


def _check_writable(folder: Path, what: str) -> None:
    """Create ``folder`` if needed and write (and remove) a scratch file in it."""
    if folder.exists() and not folder.is_dir():
        raise DataError(folder, f"{what} exists and is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".dynmap-write-test-"):
            pass
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise DataError(folder, f"cannot write the {what} ({reason.lower()})") from None


def earlier_results(out: Path, owned: Iterable[str]) -> list[Path]:
    """The entries of ``out`` that match ``owned`` (sorted)."""
    if not out.is_dir():
        return []
    found = {p for pattern in owned for p in out.glob(pattern)}
    return sorted(p for p in found if not p.name.startswith(".dynmap-write-test-"))


def check_output_folder(out: str | Path, owned: Iterable[str], *, overwrite: bool = False,
                        resume: bool = False) -> Path:
    """Make sure ``out`` can take a command's results, before the command does any work.

    Args:
        owned: glob patterns of what the command writes (module docstring).
        overwrite: remove earlier results (the ``owned`` entries) first.
        resume: the command continues earlier results: they stay.

    Returns:
        ``out`` as a Path, created.

    Raises:
        DataError: ``out`` is a file, cannot be created or written, or holds earlier results
            and neither ``overwrite`` nor ``resume`` is given.
    """
    out = Path(out)
    owned = tuple(owned)
    _check_writable(out, "output folder")
    earlier = earlier_results(out, owned)
    if earlier and not resume:
        if not overwrite:
            names = ", ".join(p.name for p in earlier[:5]) + (", …" if len(earlier) > 5 else "")
            raise DataError(out, f"output folder already holds results ({names}); pass "
                                 "--overwrite to replace them, --resume to continue a killed "
                                 "run, or choose another --out")
        for path in earlier:
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            else:
                path.unlink()
    return out


def check_output_file(path: str | Path, what: str = "output file") -> Path:
    """Make sure ``path`` can be written (its folder created and writable, ``path`` itself
    not a folder) before any work.

    Raises:
        DataError: naming the path and the problem.
    """
    path = Path(path)
    if path.is_dir():
        raise DataError(path, f"the {what} is a folder; give a file name")
    parent = path.parent
    for up in (parent, *parent.parents):
        if up.exists():
            if not up.is_dir():
                raise DataError(path, f"cannot write the {what}: {up} is a file, not a folder")
            break
    _check_writable(parent, f"folder of the {what}")
    if path.exists() and not os.access(path, os.W_OK):
        raise DataError(path, f"the {what} exists and is not writable")
    return path
