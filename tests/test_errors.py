"""DataError keeps its file and problem through pickling (worker processes send it back)."""

from __future__ import annotations

import pickle
from pathlib import Path

from dynmap.errors import DataError


def test_data_error_pickles_with_path_and_problem():
    err = pickle.loads(pickle.dumps(DataError(Path("seq/velodyne/000001.bin"), "size 17")))
    assert isinstance(err, DataError)
    assert err.path == Path("seq/velodyne/000001.bin") and err.problem == "size 17"
    assert str(err) == "seq/velodyne/000001.bin: size 17"


def test_data_error_without_path_pickles():
    err = pickle.loads(pickle.dumps(DataError(None, "no scans selected")))
    assert err.path is None and str(err) == "no scans selected"


def test_missing_channel_error_pickles_with_its_channel():
    from dynmap.errors import MissingChannelError

    err = pickle.loads(pickle.dumps(MissingChannelError(Path("a.pcd"), "no intensity",
                                                        channel="intensity")))
    assert isinstance(err, DataError) and err.channel == "intensity"
    assert str(err) == "a.pcd: no intensity"
