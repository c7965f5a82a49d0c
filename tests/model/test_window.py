"""The network window: crop-and-pad round trips, point indices into the window, the forward
(camera) window."""

from __future__ import annotations

import numpy as np

from dynmap.model.window import CropPad
from dynmap.projection import project_scan
from dynmap.sensors import HDL64E
from test_projection import SMALL, random_scan


def test_crop_pad_roundtrip_and_point_indices():
    rng = np.random.default_rng(5)
    pts, inten = random_scan(rng, 2000, SMALL)
    ri = project_scan(pts, inten, SMALL)
    for start, width in [(8, 16), (24, 16), (0, 32), (30, 5)]:  # (24, 16) and (30, 5) wrap
        cp = CropPad.make(SMALL.shape, start, width)
        win = cp.apply(ri.range)
        assert win.shape == cp.out_shape
        assert all(s & (s - 1) == 0 for s in cp.out_shape)  # powers of two
        back = cp.invert(win)
        cols = cp.columns
        np.testing.assert_array_equal(back[:, cols], ri.range[:, cols])
        others = np.setdiff1d(np.arange(SMALL.cols), cols)
        assert (back[:, others] == 0).all()
        cpp = cp.crop_point_pixel(ri.point_pixel)
        inside = cpp >= 0
        np.testing.assert_array_equal(win.ravel()[cpp[inside]],
                                      ri.range.ravel()[ri.point_pixel[inside]])
        col_of_point = ri.point_pixel % SMALL.cols
        assert (inside == ((ri.point_pixel >= 0) & np.isin(col_of_point, cols))).all()


def test_forward_crop_is_centred_on_plus_x():
    cp = CropPad.forward(HDL64E, 512)
    assert cp.out_shape == (64, 512)
    assert cp.col_start == 768
    pts = np.array([[10, 0, -1]], np.float32)
    ri = project_scan(pts, None, HDL64E)
    assert cp.crop_point_pixel(ri.point_pixel)[0] % 512 == 256
