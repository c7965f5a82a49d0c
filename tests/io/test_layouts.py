"""Files whose layout is not what the reader assumes: nuScenes' 5-column ``.pcd.bin`` (read
properly, and refused when read as KITTI's 4 columns), empty and truncated files, garbled
PCD headers, a DMB VIEWPOINT that is no pose, a ``--data`` that is a file or the folder
above a dataset."""

from __future__ import annotations

import math

import numpy as np
import pytest

import tiny_lidar
from dynmap.errors import DataError
from dynmap.io import kitti
from dynmap.io.pointcloud import read_pcd, write_pcd
from dynmap.io.readers import (
    DmbReader,
    FolderReader,
    NuScenesReader,
    detect_format,
    open_dataset,
)
from dynmap.sensors import HDL32E


def _nuscenes_scan(seed=0, bottom_first=True):
    """An HDL-32E scan as nuScenes stores it: x, y, z, intensity 0-255, ring (0 = the bottom
    beam when ``bottom_first``), float32; returns the records and the top-first beams."""
    rng = np.random.default_rng(seed)
    pts, top_first = [], []
    for beam, el_deg in enumerate(HDL32E.elevations_deg):
        az = rng.uniform(-math.pi, math.pi, 150)
        r = rng.uniform(3, 40, 150)
        el = math.radians(el_deg)
        xyz = np.stack([r * math.cos(el) * np.cos(az), r * math.cos(el) * np.sin(az),
                        r * math.sin(el) * np.ones(150)], 1)
        ring = (HDL32E.rows - 1 - beam) if bottom_first else beam
        pts.append(np.column_stack([xyz, rng.integers(0, 256, 150), np.full(150, ring)]))
        top_first.append(np.full(150, beam))
    return np.concatenate(pts).astype("<f4"), np.concatenate(top_first)


@pytest.mark.parametrize("bottom_first", [True, False])
def test_nuscenes_scans_read_with_ring_and_scaled_intensity(tmp_path, bottom_first):
    records, beams = _nuscenes_scan(bottom_first=bottom_first)
    records.tofile(tmp_path / "n008__LIDAR_TOP__1533151603547590.pcd.bin")
    records.tofile(tmp_path / "n008__LIDAR_TOP__1533151603597590.pcd.bin")
    assert detect_format(tmp_path) == "nuscenes"
    reader = open_dataset(tmp_path)
    assert isinstance(reader, NuScenesReader) and reader.sensor is HDL32E
    assert reader.frame_ids[0] == "n008__LIDAR_TOP__1533151603547590"
    frame = reader[0]
    np.testing.assert_array_equal(frame.points, records[:, :3])
    np.testing.assert_allclose(frame.intensity, records[:, 3] / 255.0, rtol=1e-6)
    assert frame.intensity.max() <= 1.0
    np.testing.assert_array_equal(frame.ring, beams)  # 0 = the top beam, as dynmap's
    assert reader.ring_order == ("bottom-first" if bottom_first else "top-first")
    assert not reader.ordered  # the ring field gives the beams, not the point order


def test_nuscenes_dataroot_and_folder_reader(tmp_path):
    records, beams = _nuscenes_scan()
    lidar = tmp_path / "samples" / "LIDAR_TOP"
    lidar.mkdir(parents=True)
    records.tofile(lidar / "a.pcd.bin")
    assert detect_format(tmp_path) == "nuscenes"
    np.testing.assert_array_equal(open_dataset(tmp_path)[0].ring, beams)
    # a plain folder of .pcd.bin files reads them the same way
    frame = FolderReader(lidar, sensor=HDL32E)[0]
    np.testing.assert_array_equal(frame.ring, beams)


def test_five_columns_read_as_four_are_refused_with_a_hint(tmp_path):
    records, _ = _nuscenes_scan()
    assert len(records) % 4 == 0  # the size fits 16 bytes per point: no size error
    path = tmp_path / "000000.bin"
    records.tofile(path)
    with pytest.raises(DataError, match="implausible.*negative reflectance.*nuscenes") as e:
        kitti.read_bin(path)
    assert str(path) in str(e.value)
    records[:-1].tofile(path)  # a size that is no multiple of 16 but of 20
    with pytest.raises(DataError, match="5 float32 per point.*nuscenes"):
        kitti.read_bin(path)


def test_implausible_bins_are_refused(tmp_path):
    path = tmp_path / "x.bin"
    rng = np.random.default_rng(3)
    far = np.column_stack([rng.normal(0, 1e5, (1000, 3)), rng.random(1000)]).astype("<f4")
    far.tofile(path)
    with pytest.raises(DataError, match="beyond 1000 m"):
        kitti.read_bin(path)
    np.full((100, 4), np.nan, "<f4").tofile(path)
    with pytest.raises(DataError, match="NaN"):
        kitti.read_bin(path)
    ok = np.column_stack([rng.normal(0, 10, (1000, 3)), rng.random(1000)]).astype("<f4")
    ok[0, 3] = -1.0  # one odd record in a thousand does not condemn the file
    ok.tofile(path)
    assert len(kitti.read_bin(path)[0]) == 1000
    ok[:3, 3] = -1.0  # but three do: no reflectance is negative
    ok.tofile(path)
    with pytest.raises(DataError, match="3 points have a negative reflectance"):
        kitti.read_bin(path)
    bad_ring = np.column_stack([ok[:, :3], rng.integers(0, 255, 1000),
                                rng.random(1000) * 31]).astype("<f4")
    bad_ring.tofile(tmp_path / "y.pcd.bin")
    with pytest.raises(DataError, match="ring indices"):
        kitti.read_nuscenes_bin(tmp_path / "y.pcd.bin")


def test_empty_scan_in_a_run_is_an_error_naming_it(tmp_path):
    seq = tiny_lidar.write_semantickitti(tmp_path / "00", 2, seed=1)
    (seq / "velodyne" / "000001.bin").write_bytes(b"")
    (seq / "labels" / "000001.label").write_bytes(b"")
    reader = open_dataset(seq)
    reader[0]
    with pytest.raises(DataError, match="000001.bin: empty scan file"):
        reader[1]
    write_pcd(tmp_path / "pcds" / "e.pcd", np.zeros((0, 3)))
    with pytest.raises(DataError, match="e.pcd: scan holds no points"):
        FolderReader(tmp_path / "pcds")[0]


def _pcd_bytes(n=50, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 3)).astype(np.float32), rng.random(n).astype(np.float32)


def test_truncated_binary_pcd_is_refused(tmp_path):
    pts, inten = _pcd_bytes(1000)
    write_pcd(tmp_path / "a.pcd", pts, {"intensity": inten})
    raw = (tmp_path / "a.pcd").read_bytes()
    body = raw.index(b"DATA binary\n") + len(b"DATA binary\n")
    (tmp_path / "t.pcd").write_bytes(raw[:body + 16 * 31])
    with pytest.raises(DataError, match="t.pcd: truncated PCD file: the header says 1,000 "
                                        "points .* holds 31"):
        read_pcd(tmp_path / "t.pcd")
    write_pcd(tmp_path / "b.pcd", pts[:5], encoding="ascii")
    text = (tmp_path / "b.pcd").read_text().splitlines()
    (tmp_path / "u.pcd").write_text("\n".join(text[:-2]) + "\n")
    with pytest.raises(DataError, match="truncated PCD file: the header says 5 points but "
                                        "the file holds 3"):
        read_pcd(tmp_path / "u.pcd")


HEADER = ("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\n"
          "HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n1 2 3\n4 5 6\n")


@pytest.mark.parametrize(("header", "problem"), [
    (HEADER.replace("SIZE 4 4 4", "SIZE 4 4"), "2 SIZE entries for 3 FIELDS"),
    (HEADER.replace("FIELDS x y z", "FIELDS"), "names no FIELDS"),
    (HEADER.replace("TYPE F F F\n", ""), "lacks TYPE"),
    (HEADER.replace("WIDTH 2", "WIDTH two"), "whole numbers"),
    (HEADER.replace("POINTS 2", "POINTS 3"), "POINTS 3 is not WIDTH 2"),
    (HEADER.replace("TYPE F F F", "TYPE F F Q"), "not a valid PCD type"),
    (HEADER.replace("VIEWPOINT 0 0 0 1 0 0 0", "VIEWPOINT 0 0 1"), "VIEWPOINT must be 7"),
    (HEADER.replace("DATA ascii", "DATA zip"), "unknown DATA"),
    ("hello world\n", "not a PCD file"),
    ("", "empty PCD file"),
])
def test_garbled_pcd_headers_give_one_line(tmp_path, header, problem):
    path = tmp_path / "g.pcd"
    path.write_text(header)
    with pytest.raises(DataError, match=problem) as e:
        read_pcd(path)
    assert "\n" not in str(e.value) and str(e.value).startswith(str(path))


def test_dmb_zero_quaternion_names_the_file(tmp_path):
    (tmp_path / "pcd").mkdir()
    write_pcd(tmp_path / "pcd" / "000000.pcd", np.ones((4, 3)),
              viewpoint=(1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(DataError, match=r"000000.pcd: VIEWPOINT 1 2 3 0 0 0 0 is not a pose"):
        DmbReader(tmp_path)[0]


def test_data_that_is_a_file_or_above_the_dataset(tmp_path):
    seq = tiny_lidar.write_kitti_object(tmp_path / "kitti_object" / "training", 1)
    with pytest.raises(DataError, match="is a file, not a dataset folder"):
        detect_format(seq / "velodyne" / "000000.bin")
    with pytest.raises(DataError, match="is a file, not a dataset folder"):
        open_dataset(seq / "velodyne" / "000000.bin", "kitti-object")
    with pytest.raises(DataError, match=r"KITTI object split: give .*kitti_object/training"):
        open_dataset(tmp_path / "kitti_object")
    with pytest.raises(DataError, match=r"give .*kitti_object/training"):
        open_dataset(tmp_path / "kitti_object", "kitti-object")
    sk = tiny_lidar.write_semantickitti(tmp_path / "sk" / "sequences" / "00", 1)
    with pytest.raises(DataError, match=r"SemanticKITTI sequences: give one, e.g. .*00"):
        open_dataset(sk.parent.parent)
