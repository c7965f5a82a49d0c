"""Atomic writes: the file appears whole or not at all, and a failed write leaves nothing."""

from __future__ import annotations

import numpy as np
import pytest

from dynmap.io.atomic import atomic_save_npz, atomic_write_bytes, atomic_write_stream


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "sub" / "out.bin"
    atomic_write_bytes(path, b"old")

    def half(f):
        f.write(b"half of it")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError, match="killed"):
        atomic_write_stream(path, half)
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in path.parent.iterdir()) == ["out.bin"]


def test_streamed_npz_round_trips(tmp_path):
    for compress in (True, False):
        path = tmp_path / f"a{compress}.npz"
        atomic_save_npz(path, compress=compress, x=np.arange(5), y=np.ones((2, 3)))
        with np.load(path) as data:
            np.testing.assert_array_equal(data["x"], np.arange(5))
            np.testing.assert_array_equal(data["y"], np.ones((2, 3)))
