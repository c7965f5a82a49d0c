"""Map comparisons shared by the mapping and pipeline tests."""

from __future__ import annotations

import numpy as np


def assert_same_map(a, b, exact: bool):
    """Cell by cell: the same cells; α, β (and p sums) equal, or within float32 rounding."""
    np.testing.assert_array_equal(a.keys, b.keys)
    fields = ["alpha", "beta"] + (["sum_p", "end_count"] if a.sum_p is not None else [])
    for f in fields:
        x, y = getattr(a, f), getattr(b, f)
        if exact:
            np.testing.assert_array_equal(x, y, err_msg=f)
        else:
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-5, err_msg=f)
