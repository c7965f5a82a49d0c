"""Atomic file writes: a killed job never leaves a half-written result behind."""

from __future__ import annotations

import os
from pathlib import Path


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file and rename, so readers never see half."""
    atomic_write_stream(path, lambda f: f.write(data))


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_write_stream(path: str | Path, write) -> None:
    """``write(f)`` into a binary temporary file beside ``path`` that replaces it once
    complete (removed if ``write`` fails)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            write(f)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def atomic_save_npz(path: str | Path, compress: bool = True, **arrays) -> None:
    """``np.savez_compressed`` (``compress`` off: ``np.savez``) to ``path`` atomically."""
    import numpy as np

    # streamed into the file: no second copy of the arrays in memory
    atomic_write_stream(path, lambda f: (np.savez_compressed if compress else np.savez)(
        f, **arrays))
