"""The 20 training images per scan: counts, label alignment, origins, views, seeding."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import tiny_lidar
from dynmap.io.readers import open_dataset
from dynmap.model.augment import warp
from dynmap.model.labels import pixel_labels
from dynmap.model.samples import (
    SampleConfig,
    channel_sums,
    label_kind,
    make_crop,
    matched_sensor,
    means_stds,
    parse_channels,
    png_size,
    point_labels,
    scan_samples,
    shifted_origins,
    view_for,
    view_input,
)
from dynmap.projection import project_scan, scan_rings
from dynmap.sensors import VLP16


@pytest.fixture(scope="module")
def scan():
    rng = np.random.default_rng(3)
    pts, inten, cls = tiny_lidar.cast_scan(tiny_lidar.random_boxes(rng), VLP16, seed=3)
    labels = np.where(np.isin(cls, [10, 30]), 1, 0).astype(np.uint8)
    labels[::97] = 2  # a few ignored points
    ring = scan_rings(pts, VLP16, ordered=True)
    return pts, inten, labels, ring


def _samples(scan, view="random", seed=0, **kw):
    pts, inten, labels, ring = scan
    return scan_samples(pts, inten, labels, VLP16, view, SampleConfig(**kw),
                        np.random.default_rng(seed), ring)


def test_twenty_images_four_unaugmented(scan):
    out = _samples(scan)
    assert SampleConfig().images_per_scan == 20 and len(out) == 20
    plain = [i for i, s in enumerate(out) if not s.augmented]
    assert plain == [0, 5, 10, 15]
    assert [s.shift_index for s in out] == [k for k in range(4) for _ in range(5)]
    for s in out:
        assert s.channels.shape == (3, 16, 256) and s.channels.dtype == np.float32
        assert s.labels.shape == s.valid.shape == (16, 256) and s.labels.dtype == np.uint8
        assert (s.pixel_point is None) == s.augmented
        assert s.augmented == bool(s.params and s.params.chosen())
    # shifted images share the shift of their un-augmented image; the original is at 0
    assert np.all(out[0].origin == 0) and not np.all(out[5].origin == 0)
    for k in range(4):
        assert all(np.array_equal(out[5 * k].origin, out[5 * k + a].origin) for a in range(5))


def test_counts_follow_the_config(scan):
    assert len(_samples(scan, origin_shifts=1, augment_per_image=2)) == 6
    assert len(_samples(scan, origin_shifts=0, augment_per_image=0)) == 1


def test_labels_come_from_the_point_giving_the_range(scan):
    pts, _, labels, _ = scan
    for s in _samples(scan, channels=("range", "z")):
        if s.augmented:
            continue
        pp = s.pixel_point
        has = pp >= 0
        assert np.array_equal(has, s.valid)
        assert np.array_equal(s.labels[has], labels[pp[has]])
        assert (s.labels[~has] == 2).all()
        # the pixel's range is that point's distance from the (shifted) origin
        rel = pts[pp[has]].astype(np.float64) - s.origin
        assert np.abs(s.channels[0][has] - np.linalg.norm(rel, axis=1)).max() < 1e-4
        assert np.abs(s.channels[1][has] - rel[:, 2]).max() < 1e-5


def test_augmented_labels_move_with_the_pixels(scan):
    pts, inten, labels, ring = scan
    for s in _samples(scan):
        if not s.augmented:
            continue
        # rebuild the un-augmented window this image was made from (its own random crop)
        if s.shift_index == 0:
            ri = project_scan(pts, inten, VLP16, ring=ring)
        else:
            ri = project_scan(pts, inten, matched_sensor(pts, ring, VLP16), origin=s.origin)
        pp0 = s.crop.apply(ri.pixel_point, -1)
        ch0 = s.crop.apply(ri.channels(("rangediff", "intensity", "height")), 0.0)
        valid0 = pp0 >= 0
        lab0 = np.where(valid0, labels[np.maximum(pp0, 0)], 2).astype(np.uint8)
        m = s.params.matrix(*pp0.shape)
        # warping the point index with the same parameters names every pixel's point
        pp = np.rint(warp(pp0[None].astype(np.float64), valid0, lab0, m)[0][0]).astype(int)
        has = s.valid
        assert has.sum() > 0.3 * has.size
        assert np.array_equal(s.labels[has], labels[pp[has]])
        assert (s.labels[~has] == 2).all()
        assert np.array_equal(s.channels, warp(ch0, valid0, lab0, m)[0])


def test_channels_are_chosen_by_name(scan):
    pts, inten, _, ring = scan
    s = _samples(scan, view="full", channels=("intensity", "range"))[0]
    ri = project_scan(pts, inten, VLP16, ring=ring)
    assert np.array_equal(s.channels[0], ri.intensity) and np.array_equal(s.channels[1],
                                                                          ri.range)
    assert parse_channels(" RangeDiff, intensity ") == ("rangediff", "intensity")
    with pytest.raises(ValueError, match="unknown channel"):
        parse_channels("range,colour")
    with pytest.raises(ValueError, match="twice"):
        SampleConfig(channels=("range", "range"))


def test_seeded_determinism(scan):
    a, b, c = _samples(scan, seed=5), _samples(scan, seed=5), _samples(scan, seed=6)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.channels, y.channels) and np.array_equal(x.labels, y.labels)
    assert not all(np.array_equal(x.channels, y.channels) for x, y in zip(a, c, strict=True))


def test_origin_shifts_stay_within_one_metre_horizontally():
    o = shifted_origins(np.random.default_rng(0), 20000, 1.0)
    r = np.hypot(o[:, 0], o[:, 1])
    assert (r <= 1.0).all() and (o[:, 2] == 0).all()
    # uniform over the disc: a quarter of the points within half the radius
    assert abs((r < 0.5).mean() - 0.25) < 0.02
    assert abs(o[:, 0].mean()) < 0.02 and abs(o[:, 1].mean()) < 0.02


def test_views_and_crops(scan):
    cam = _samples(scan, view="camera")
    assert all(s.crop.col_start == 512 - 128 and s.crop.width == 256 for s in cam)
    rnd = _samples(scan, view="random", seed=1)
    assert len({s.crop.col_start for s in rnd}) > 10  # every image draws its own window
    full = _samples(scan, view="full")
    assert full[0].channels.shape == (3, 16, 1024)
    assert view_for("boxes", True) == view_for("boxes", False) == "camera"
    assert view_for("semantic", True) == "random" and view_for("semantic", False) == "full"
    # wrap-around: a window over the seam shows the last and the first columns
    pts, inten, _, ring = scan
    w = [s for s in rnd if s.crop.col_start + 256 > 1024]
    if w:
        s = w[0]
        ri = project_scan(pts, inten, VLP16, ring=ring, origin=s.origin)
        n_end = 1024 - s.crop.col_start
        assert np.array_equal(s.channels[0][:, n_end:], ri.rangediff[:, : 256 - n_end]) \
            or s.augmented


def test_shifted_camera_window(scan):
    # VLP16 here: 1024 columns, a 256-column camera window starting at 384
    plain = _samples(scan, view="camera", seed=3)
    same = _samples(scan, view="camera", seed=3, camera_shift=0)
    for x, y in zip(plain, same, strict=True):  # 0 draws nothing: the images are unchanged
        assert x.crop == y.crop and np.array_equal(x.channels, y.channels)
    shifted = _samples(scan, view="camera", seed=3, camera_shift=100)
    starts = np.array([s.crop.col_start for s in shifted])
    assert ((starts >= 384 - 100) & (starts <= 384 + 100)).all()
    assert len(set(starts.tolist())) > 10  # every image draws its own shift
    assert all(s.crop.width == 256 for s in shifted)
    # the window shows the full image's columns from its start: labels follow their points
    pts, inten, labels, ring = scan
    s = shifted[0]  # un-augmented, from the sensor origin, the ordered path
    ri = project_scan(pts, inten, VLP16, ring=ring)
    lab = pixel_labels(labels, ri.pixel_point)
    np.testing.assert_array_equal(s.labels[:16, :256], lab[:, s.crop.columns])
    rnd = _samples(scan, view="random", seed=1)
    rnd_shift = _samples(scan, view="random", seed=1, camera_shift=100)
    assert [s.crop for s in rnd] == [s.crop for s in rnd_shift]  # other views: unchanged
    with pytest.raises(ValueError, match="camera_shift"):
        SampleConfig(camera_shift=-1)
    with pytest.raises(ValueError, match="random generator"):
        make_crop("camera", VLP16, 256, None, camera_shift=5)


def test_view_input_back_projects_to_points(scan):
    pts, inten, labels, ring = scan
    vi = view_input(pts, inten, VLP16, ("range",), "camera", ring)
    assert vi.channels.shape == (1, 16, 256)
    p = vi.point_values(vi.channels[0])
    inside = vi.point_pixel >= 0
    # each point gets its pixel's range; the pixel's range is that of its closest point
    d = np.linalg.norm(pts, axis=1)
    assert (p[inside] <= d[inside] + 1e-4).all()
    assert np.isnan(p[~inside]).all() and 0 < inside.mean() < 0.5


def test_means_and_stds_over_valid_pixels():
    ch = np.array([[[1.0, 2.0], [3.0, 100.0]], [[5.0, 5.0], [5.0, 0.0]]])
    valid = np.array([[True, True], [True, False]])
    mean, std = means_stds(channel_sums(ch, valid) * 2)  # summing two scans changes nothing
    assert np.allclose(mean, [2.0, 5.0]) and np.allclose(std, [np.std([1, 2, 3]), 1.0])


def test_point_labels_of_both_formats(tmp_path):
    obj = tiny_lidar.write_kitti_object(tmp_path / "obj", 1)
    seq = tiny_lidar.write_semantickitti(tmp_path / "seq", 1)
    f_obj = open_dataset(obj, "kitti-object")[0]
    f_seq = open_dataset(seq, "semantickitti")[0]
    assert label_kind(f_obj) == "boxes" and label_kind(f_seq) == "semantic"
    lo = point_labels(f_obj)
    ls = point_labels(f_seq)
    assert set(np.unique(lo)) == {0, 1, 2} and set(np.unique(ls)) <= {0, 1}
    # box labels: behind the camera is ignore, cars in front are dynamic
    assert (lo[f_obj.points[:, 0] < 0] == 2).all()
    assert np.array_equal(ls, np.isin(f_seq.labels, [10, 30]).astype(np.uint8))
    png = tmp_path / "a.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00\x00\x00\rIHDR" + (1242).to_bytes(4, "big")
                    + (375).to_bytes(4, "big"))
    assert png_size(png) == (1242, 375)


def test_shifted_images_use_the_scans_own_elevation_table():
    """A unit whose beams sit 1.5° above the nominal table (KITTI's sits 0.8° above): from an
    origin shifted by 0 m, the unordered image must still match the beam-ordered one."""
    true = dataclasses.replace(VLP16, elevations_deg=tuple(e + 1.5 for e in
                                                            VLP16.elevations_deg))
    rng = np.random.default_rng(0)
    pts, inten, _ = tiny_lidar.cast_scan(tiny_lidar.random_boxes(rng), true, seed=0)
    labels = np.zeros(len(pts), np.uint8)
    ring = scan_rings(pts, VLP16, ordered=True)
    cfg = SampleConfig(channels=("range",), origin_shifts=1, shift_radius=0.0,
                       augment_per_image=0)
    plain, shifted = scan_samples(pts, inten, labels, VLP16, "full", cfg,
                                  np.random.default_rng(0), ring)
    assert np.array_equal(plain.pixel_point, shifted.pixel_point)
    nominal = scan_samples(pts, inten, labels, VLP16, "full",
                           dataclasses.replace(cfg, match_table=False),
                           np.random.default_rng(0), ring)[1]
    assert (nominal.pixel_point != plain.pixel_point).mean() > 0.5  # what it would have been
    est = matched_sensor(pts, ring, VLP16).elevations_deg
    assert np.allclose(est, true.elevations_deg, atol=1e-3)
