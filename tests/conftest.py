"""Shared fixtures. Real KITTI samples are read from ``../shared/data`` beside the checkout
and every test that needs them is skipped where that folder is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("DYNMAP_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))


def _require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real sample data not present ({path.name})")
    return path


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Root of the real samples (``kitti_object/``, ``semantickitti/``); skips if absent."""
    return _require(SHARED_DATA)


@pytest.fixture(scope="session")
def kitti_object_dir(shared_data: Path) -> Path:
    """``kitti_object/training`` with velodyne/, label_2/, calib/, image_2/."""
    return _require(shared_data / "kitti_object" / "training")


@pytest.fixture(scope="session")
def semantickitti_seq(shared_data: Path) -> Path:
    """``semantickitti/sequences/00`` with velodyne/, labels/, poses.txt, calib.txt, times.txt."""
    return _require(shared_data / "semantickitti" / "sequences" / "00")


@pytest.fixture(scope="session")
def kitti_train_dir(shared_data: Path) -> Path:
    """``kitti_object_train/training``: the 18 real KITTI object frames for training."""
    return _require(shared_data / "kitti_object_train" / "training")
