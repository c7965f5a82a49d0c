"""The two objectives' labels: the benchmark's moving rule against a plain per-point loop."""

from __future__ import annotations

import numpy as np
import pytest

from dynmap.classes import (
    IGNORE,
    SEMANTICKITTI_CLASSES,
    SEMANTICKITTI_MOVING,
    semantickitti_to_dynamic,
    semantickitti_to_moving,
)


def reference_moving(classes, ranges, max_range=50.0, ego_range=3.0):
    out = []
    for c, r in zip(classes, ranges, strict=True):
        if not r < max_range:
            out.append(IGNORE)
        elif 252 <= c <= 259 or (r < ego_range and c in (0, 1)):
            out.append(1)
        else:
            out.append(0)
    return np.array(out, np.uint8)


def test_moving_labels_follow_the_benchmark():
    rng = np.random.default_rng(0)
    ids = np.array(sorted(SEMANTICKITTI_CLASSES))
    classes = rng.choice(ids, 2000).astype(np.uint16)
    ranges = rng.uniform(0, 70, 2000)
    ranges[:20] = [0, 2.999, 3.0, 3.001, 49.999, 50.0, 50.001] + [1.0] * 13  # the edges
    classes[:20] = [0, 1, 0, 1, 252, 259, 40, 10, 30, 252, 0, 1, 40, 99, 253, 254, 255, 256,
                    257, 258]
    got = semantickitti_to_moving(classes, ranges)
    np.testing.assert_array_equal(got, reference_moving(classes.tolist(), ranges.tolist()))
    # parked cars are dynamic for the movable objective only
    parked = (classes == 10) & (ranges < 50)
    assert (got[parked] == 0).all() and (semantickitti_to_dynamic(classes)[parked] == 1).all()
    assert SEMANTICKITTI_MOVING == frozenset(range(252, 260))
    with pytest.raises(ValueError, match="differ"):
        semantickitti_to_moving(classes, ranges[:5])
