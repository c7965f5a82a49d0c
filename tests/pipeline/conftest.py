"""Tiny datasets and a tiny trained model shared by the train / evaluate / predict tests."""

from __future__ import annotations

import pytest

import tiny_lidar
from dynmap.pipeline.train import TrainRunConfig, train_run

#: a light net small enough to train in a second on 16 x 256 images
TINY_NET = {"widths": [8, 8, 16, 16]}


def tiny_run_config(data, fmt="semantickitti", **training) -> TrainRunConfig:
    # one thread: two threads were 100x slower whenever the other core was busy
    base = dict(model_kwargs=TINY_NET, channels=["rangediff", "intensity"], epochs=2, lr=3e-3,
                origin_shifts=1, augment_per_image=1, threads=1)
    return TrainRunConfig(data=str(data), format=fmt, sensor="vlp16",
                          training={**base, **training})


@pytest.fixture(scope="session")
def tiny_config():
    """``tiny_config(data, fmt="semantickitti", **training) -> TrainRunConfig``."""
    return tiny_run_config


@pytest.fixture(scope="session")
def tiny_kitti(tmp_path_factory):
    """KITTI object folder: 3 VLP-16 scans, boxes in front; frame 0 has 5 NaN points."""
    return tiny_lidar.write_kitti_object(tmp_path_factory.mktemp("kitti") / "training", 3,
                                         seed=2, nan_points=5)


@pytest.fixture(scope="session")
def tiny_seq(tmp_path_factory):
    """SemanticKITTI sequence: 4 VLP-16 scans; scan 0 has 5 NaN points."""
    return tiny_lidar.write_semantickitti(tmp_path_factory.mktemp("seq") / "00", 4, seed=4,
                                          nan_points=5)


@pytest.fixture(scope="session")
def tiny_model(tiny_seq, tmp_path_factory):
    """best.pt of a 2-epoch run on ``tiny_seq``."""
    out = tmp_path_factory.mktemp("run") / "run"
    train_run(tiny_run_config(tiny_seq), out, progress=False)
    return out / "best.pt"


@pytest.fixture(scope="session")
def tiny_model_noint(tiny_seq, tmp_path_factory):
    """best.pt of a 2-epoch run on ``tiny_seq`` whose channels exclude intensity."""
    out = tmp_path_factory.mktemp("run-noint") / "run"
    train_run(tiny_run_config(tiny_seq, channels=["rangediff", "height"]), out, progress=False)
    return out / "best.pt"


@pytest.fixture
def no_work(monkeypatch):
    """Opening a dataset or a model for inference fails the test: what a command checks
    first must fail before any of that."""
    import dynmap.pipeline.evaluate as evaluate
    import dynmap.pipeline.mapping.inputs as inputs
    import dynmap.pipeline.predict as predict

    def started(*args, **kwargs):
        raise AssertionError("work started before the checks")

    for module in (predict, evaluate):  # imported first: they keep their own names
        monkeypatch.setattr(module, "open_inference", started)
    monkeypatch.setattr(inputs, "open_reader", started)
