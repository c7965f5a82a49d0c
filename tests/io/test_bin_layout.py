"""The one-pass layout counts behind ``bin_layout_problem`` against plain numpy, on random
records with NaN, infinite, far, negative, large and fractional values."""

from __future__ import annotations

import numpy as np
import pytest

from dynmap.io.kitti import MAX_PLAUSIBLE_COORDINATE, _layout_counts, bin_layout_problem


def plain_counts(raw, max_coordinate):
    finite = np.isfinite(raw).all(axis=1)
    ok = raw[finite]
    out = [int(finite.sum()),
           int((np.abs(ok[:, :3]) > max_coordinate).any(axis=1).sum()),
           int((ok[:, 3] < 0).sum()), int((ok[:, 3] > 65535).sum()),
           int((ok[:, 3] > 255).sum()), 0]
    if raw.shape[1] >= 5:
        ring = ok[:, 4]
        out[5] = int(((ring != np.round(ring)) | (ring < 0) | (ring > 127)).sum())
    return out


@pytest.mark.parametrize("columns", [4, 5])
@pytest.mark.parametrize("seed", range(4))
def test_counts_match_plain_numpy(columns, seed):
    rng = np.random.default_rng(seed)
    raw = rng.normal(0, 30, (2000, columns)).astype(np.float32)
    raw[:, 3] = rng.choice([-1.0, 0.5, 200.0, 300.0, 7e4], 2000)
    if columns == 5:
        raw[:, 4] = rng.choice([0.0, 5.0, 63.0, 127.0, 128.0, 2.5, -1.0], 2000)
    for value in (np.nan, np.inf, -np.inf, 2e3, -5e3):
        raw[rng.integers(0, 2000, 30), rng.integers(0, columns, 30)] = value
    got = _layout_counts(raw, MAX_PLAUSIBLE_COORDINATE, columns >= 5)
    assert list(got) == plain_counts(raw, MAX_PLAUSIBLE_COORDINATE)


def test_problems_are_named():
    good = np.zeros((100, 4), np.float32)
    assert bin_layout_problem(good) is None
    assert bin_layout_problem(np.zeros((0, 4), np.float32)) is None
    nan = good.copy()
    nan[:60] = np.nan
    assert "NaN" in bin_layout_problem(nan)
    neg = good.copy()
    neg[:5, 3] = -1
    assert "negative reflectance" in bin_layout_problem(neg)
    big = good.copy()
    big[:5, 3] = 1e5
    assert "up to 1e+05" in bin_layout_problem(big)
    ring = np.zeros((100, 5), np.float32)
    ring[:5, 4] = 0.5
    assert "ring indices" in bin_layout_problem(ring, "nuscenes")
