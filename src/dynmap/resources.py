"""Files that ship inside the package (the embedded demo scan and the trained model), and
the CPU cores this process may use."""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path


def data_path(name: str) -> Path:
    """Path of a file in ``dynmap/data`` (the package's embedded data)."""
    return Path(str(resources.files("dynmap") / "data" / name))


def embedded_scan_path() -> Path:
    """The synthetic HDL-64E scan (KITTI ``.bin``) used by the demo and the tests."""
    path = data_path("demo_scan.bin")
    if not path.exists():
        raise FileNotFoundError(f"embedded scan missing: {path} (regenerate it with "
                                "`python scripts/make_demo_scan.py`)")
    return path


def available_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1
