"""Cell-key ordering (one int64 code per cell) against numpy's lexsort; block runs."""

from __future__ import annotations

import numpy as np
import pytest

from dynmap.mapping.cells import key_codes, key_order


def _lexsort(keys: np.ndarray) -> np.ndarray:
    return np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))


def _random_keys(seed: int, n: int, low: int, high: int, dtype=np.int64) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(low, high, (n, 3)).astype(dtype)


@pytest.mark.parametrize(("seed", "low", "high", "dtype"), [
    (0, -5, 5, np.int64),            # many duplicates: stability decides the order
    (1, -(1 << 20), 1 << 20, np.int64),
    (2, -(1 << 23), 1 << 23, np.int32),  # a GridPart's int32 keys
    (3, 0, 3, np.int32),
    (4, -(1 << 40), 1 << 40, np.int64),  # 3 x 41 bits: the lexsort fallback
])
def test_key_order_is_lexsort_on_random_keys(seed, low, high, dtype):
    keys = _random_keys(seed, 5000, low, high, dtype)
    assert np.array_equal(key_order(keys), _lexsort(keys))


def test_key_codes_order_like_the_keys():
    keys = _random_keys(5, 3000, -(1 << 20), 1 << 20)
    codes = key_codes(keys)
    assert codes is not None and codes.dtype == np.int64 and (codes >= 0).all()
    order = _lexsort(keys)
    sorted_codes = codes[order]
    sorted_keys = keys[order]
    equal_next = (sorted_keys[1:] == sorted_keys[:-1]).all(axis=1)
    # Strictly increasing between different cells, equal between equal ones.
    assert np.array_equal(sorted_codes[1:] == sorted_codes[:-1], equal_next)
    assert (np.diff(sorted_codes) >= 0).all()


@pytest.mark.parametrize("keys", [
    np.zeros((0, 3), np.int64),                                  # no cells
    np.array([[-3, 7, -1]]),                                     # one cell
    np.full((6, 3), -2, np.int64),                               # all the same cell
    np.array([[-1, 0, 0], [0, -1, 0], [0, 0, -1], [-1, -1, -1], [0, 0, 0]]),
    np.array([[1, 2, 3], [1, 2, 2], [1, 1, 9], [0, 9, 9]]),      # decided by each axis
    np.array([[np.iinfo(np.int64).min // 4, 0, 0], [np.iinfo(np.int64).max // 4, 0, 0],
              [0, 0, 0]]),                                       # x alone needs 63 bits
])
def test_key_order_edge_cases(keys):
    assert np.array_equal(key_order(keys), _lexsort(keys))


def test_key_codes_width_limit():
    # 21 bits per axis fill 63 bits exactly: still one code; 22 on one axis: fallback.
    edge = np.array([[0, 0, 0], [(1 << 21) - 1] * 3, [5, 3, (1 << 21) - 6]])
    codes = key_codes(edge)
    assert codes is not None and (codes >= 0).all()
    assert np.array_equal(np.argsort(codes, kind="stable"), _lexsort(edge))
    wide = edge.copy()
    wide[1, 0] = 1 << 21
    assert key_codes(wide) is None
    assert np.array_equal(key_order(wide), _lexsort(wide))


@pytest.mark.parametrize("seed", range(4))
def test_block_runs_equal_the_plain_runs(seed):
    """Runs of consecutive cells of one block against a loop over the cells: random cells
    (negative ones too) in block order and shuffled, int32 and int64, one cell, none."""
    from dynmap.mapping.cells import block_runs, pack_keys

    rng = np.random.default_rng(seed)
    n = [0, 1, 500, 5000][seed]
    cells = rng.integers(-40, 40, (n, 3))
    by_block = cells[np.lexsort((cells >> 3).T[::-1])]
    for keys in (by_block, cells):
        for dtype in (np.int64, np.int32):
            starts, blocks = block_runs(keys.astype(dtype), 3)
            want_starts, want_blocks = [], []
            for i, b in enumerate(pack_keys(keys >> 3)):
                if not want_blocks or b != want_blocks[-1]:
                    want_starts.append(i)
                    want_blocks.append(b)
            assert starts.tolist() == [*want_starts, n]
            assert blocks.tolist() == want_blocks
    with pytest.raises(ValueError, match="integer"):
        block_runs(np.zeros((2, 3)), 3)


def test_in_sorted_equals_isin():
    """Membership by binary search against np.isin: random codes, repeats, none on either side."""
    from dynmap.mapping.cells import in_sorted

    rng = np.random.default_rng(8)
    for n, m in ((0, 5), (5, 0), (300, 40), (2000, 2000)):
        codes = rng.integers(-50, 50, n)
        table = np.sort(rng.integers(-50, 50, m))
        assert np.array_equal(in_sorted(codes, table), np.isin(codes, table))
