"""Every reader of the registry and every file parser fed broken files: truncated, empty,
NaN-filled, of another layout, and random bytes (seeded). Each case ends in a
:class:`~dynmap.errors.DataError` that names the file, or in a documented skip: points with
NaN coordinates are dropped and counted (``Frame.dropped_points``), and an empty KITTI
``label_2`` file is a frame without objects. Never another exception, never a silently
different answer."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

import tiny_lidar
from dynmap.errors import DataError
from dynmap.io import kitti
from dynmap.io.pointcloud import read_pcd, read_ply, write_pcd, write_ply
from dynmap.io.readers import READERS, open_dataset
from dynmap.io.rosbag import write_rosbag
from dynmap.sensors import VLP16

CORRUPTIONS = ("truncated", "empty", "nan", "wrong-layout", "random")
SEED = 20240612


def _scan(seed=0):
    pts, inten, _ = tiny_lidar.cast_scan(tiny_lidar.random_boxes(np.random.default_rng(seed)),
                                         VLP16, seed=seed)
    return pts, inten


# ----------------------------------------------------------------------------- datasets
# each builder writes a small valid dataset under ``root`` and returns the files to break


def _kitti_object(root: Path) -> list[Path]:
    data = tiny_lidar.write_kitti_object(root / "training", 1, seed=1)
    return [data / "velodyne" / "000000.bin", data / "label_2" / "000000.txt",
            data / "calib" / "000000.txt"]


def _semantickitti(root: Path) -> list[Path]:
    seq = tiny_lidar.write_semantickitti(root / "00", 2, seed=2)
    return [seq / "velodyne" / "000001.bin", seq / "labels" / "000001.label",
            seq / "poses.txt", seq / "calib.txt", seq / "times.txt"]


def _folder(root: Path) -> list[Path]:
    pts, inten = _scan(3)
    (root / "scans").mkdir(parents=True)
    write_pcd(root / "scans" / "000000.pcd", pts, {"intensity": inten})
    kitti.write_poses(root / "scans" / "poses.txt", np.eye(4)[None])
    return [root / "scans" / "000000.pcd", root / "scans" / "poses.txt"]


def _dmb(root: Path) -> list[Path]:
    pts, _ = _scan(4)
    (root / "dmb" / "pcd").mkdir(parents=True)
    write_pcd(root / "dmb" / "pcd" / "000000.pcd", pts,
              {"intensity": np.zeros(len(pts), np.float32)},
              viewpoint=(1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0))
    return [root / "dmb" / "pcd" / "000000.pcd"]


def _nuscenes(root: Path) -> list[Path]:
    pts, inten = _scan(5)
    ring = tiny_lidar_rings(pts)
    (root / "lidar").mkdir(parents=True)
    path = root / "lidar" / "a.pcd.bin"
    np.column_stack([pts, inten * 255, ring]).astype("<f4").tofile(path)
    return [path]


def tiny_lidar_rings(pts: np.ndarray) -> np.ndarray:
    from dynmap.projection import rings_from_scan_order

    return rings_from_scan_order(pts, VLP16)


def _rosbag(root: Path) -> list[Path]:
    pts, inten = _scan(6)
    root.mkdir(parents=True, exist_ok=True)
    path = write_rosbag(root / "s.bag", [{"points": pts, "intensity": inten,
                                           "pose": np.eye(4)}] * 2, odometry_topic="/odom")
    return [path]


DATASETS: dict[str, tuple[Callable[[Path], list[Path]], Callable[[Path], Path]]] = {
    # format: (builder, the dataset path given to open_dataset, from the first broken file)
    "kitti-object": (_kitti_object, lambda f: f.parents[1]),
    "semantickitti": (_semantickitti, lambda f: f.parent if f.suffix == ".txt"
                      else f.parents[1]),
    "folder": (_folder, lambda f: f.parent),
    "dmb": (_dmb, lambda f: f.parents[1]),
    "nuscenes": (_nuscenes, lambda f: f.parent),
    "rosbag": (_rosbag, lambda f: f),
}


def test_every_registered_reader_is_fuzzed():
    assert set(DATASETS) == set(READERS)


# ----------------------------------------------------------------------------- corruptions


def _other_layout(path: Path, rng: np.random.Generator) -> bytes:
    """Well-formed bytes of another format than ``path``'s."""
    name = path.name
    if name.endswith(".pcd.bin"):  # KITTI's 4 columns where 5 belong
        pts, inten = _scan(7)
        return np.column_stack([pts, inten]).astype("<f4").tobytes()
    if path.suffix == ".bin":  # nuScenes' 5 columns where 4 belong (a size of 16 k bytes)
        pts, inten = _scan(7)
        n = len(pts) - len(pts) % 4
        return np.column_stack([pts[:n], inten[:n] * 255, np.zeros(n)]).astype("<f4").tobytes()
    if path.suffix == ".label":  # float32 where uint32 class ids belong
        return rng.normal(size=path.stat().st_size // 4).astype("<f4").tobytes()
    if path.suffix in (".pcd", ".ply"):  # the other point-cloud format
        tmp = path.with_name("other" + (".ply" if path.suffix == ".pcd" else ".pcd"))
        (write_ply if tmp.suffix == ".ply" else write_pcd)(tmp, rng.normal(size=(10, 3)))
        data = tmp.read_bytes()
        tmp.unlink()
        return data
    if path.name == "poses.txt":  # 3x3 matrices (9 values a line)
        return "\n".join(" ".join(["1"] * 9) for _ in range(3)).encode()
    if path.name in ("calib.txt",) or path.parent.name == "calib":
        return b"P0: 1 2 3\nTr: 1 0 0 0\n"
    if path.parent.name == "label_2":
        return b"Car 0 0\n"
    if path.name == "times.txt":
        return b"0.0 0.1 zero\n"
    if path.suffix == ".bag":  # a ROS 2 SQLite file under a ROS 1 name
        return b"SQLite format 3\x00" + rng.bytes(4080)
    raise AssertionError(path)


def _with_nan(path: Path, data: bytes) -> bytes | None:
    """``path``'s data with NaN values written into it (None: the format has no numbers to
    replace in place)."""
    if path.suffix == ".bin":
        cols = 5 if path.name.endswith(".pcd.bin") else 4
        arr = np.frombuffer(data, "<f4").reshape(-1, cols).copy()
        arr[::7, :3] = np.nan
        return arr.tobytes()
    if path.suffix == ".txt":
        text = data.decode()
        return text.replace("1.000000000e+00", "nan", 1).replace("0.00", "nan", 1).encode()
    if path.suffix == ".pcd":
        fields, vp = read_pcd(path)
        xyz = np.stack([fields["x"], fields["y"], fields["z"]], 1)
        xyz[::5] = np.nan
        tmp = path.with_name("nan_" + path.name)
        write_pcd(tmp, xyz, {k: v for k, v in fields.items() if k not in "xyz"}, viewpoint=vp)
        out = tmp.read_bytes()
        tmp.unlink()
        return out
    return None


def corrupt(path: Path, how: str, rng: np.random.Generator) -> bool:
    """Break ``path`` in place; False where ``how`` does not apply to its format."""
    data = path.read_bytes()
    if how == "truncated":
        # binary: a record cut; text: the last 40 % gone, a line cut in the middle
        cut = int(0.6 * len(data)) if path.suffix == ".txt" else len(data) - 7
        new = data[:max(cut, 1)]
    elif how == "empty":
        new = b""
    elif how == "nan":
        new = _with_nan(path, data)
        if new is None or new == data:
            return False
    elif how == "wrong-layout":
        new = _other_layout(path, rng)
    else:
        new = rng.bytes(max(len(data), 64))
    path.write_bytes(new)
    return True


CASES = [(fmt, k, how) for fmt, (build, _) in DATASETS.items()
         for k in range({"kitti-object": 3, "semantickitti": 5, "folder": 2}.get(fmt, 1))
         for how in CORRUPTIONS]


def _read_everything(fmt: str, target: Path):
    reader = open_dataset(target, fmt)
    frames = [reader[i] for i in range(len(reader))]
    if fmt == "dmb":
        reader.gt_cloud() if (target / "gt_cloud.pcd").exists() else None
    return frames


@pytest.mark.parametrize(("fmt", "k", "how"), CASES,
                         ids=[f"{f}-{k}-{h}" for f, k, h in CASES])
def test_broken_dataset_file_gives_a_named_error_or_a_documented_skip(tmp_path, fmt, k, how):
    build, dataset_of = DATASETS[fmt]
    files = build(tmp_path / "d")
    victim = files[k]
    target = dataset_of(files[0])
    rng = np.random.default_rng([SEED, len(CASES), k, CORRUPTIONS.index(how)])
    if not corrupt(victim, how, rng):
        pytest.skip(f"{how} does not apply to {victim.name}")
    try:
        frames = _read_everything(fmt, target)
    except DataError as exc:
        named = {victim.name, victim.parent.name, target.name}
        assert any(n in str(exc) for n in named), f"{exc} names none of {named}"
        assert "\n" not in str(exc).strip(), "a one-line message"
        return
    if how == "empty" and victim.parent.name == "label_2":
        assert frames[0].objects == ()  # documented: a frame without objects
        return
    # the other accepted outcome without an error: NaN points dropped and counted
    assert how == "nan" and victim.suffix in (".bin", ".pcd"), \
        f"{how} {victim.name} was read without complaint"
    assert sum(f.dropped_points for f in frames) > 0


# ----------------------------------------------------------------------------- parsers

PARSERS: dict[str, tuple[Callable[[Path], object], Callable[[Path], None]]] = {
    "bin": (kitti.read_bin, lambda p: kitti.write_bin(p, *_scan(8))),
    "nuscenes-bin": (kitti.read_nuscenes_bin, lambda p: _nuscenes(p.parent / "n") and shutil.
                     copy(p.parent / "n" / "lidar" / "a.pcd.bin", p)),
    "pcd": (read_pcd, lambda p: write_pcd(p, _scan(9)[0])),
    "ply": (read_ply, lambda p: write_ply(p, _scan(9)[0])),
    "label": (lambda p: kitti.read_semantic_label(p, num_points=100),
              lambda p: kitti.write_semantic_label(p, np.full(100, 40))),
    "poses": (lambda p: kitti.read_poses(p, expected=3),
              lambda p: kitti.write_poses(p, np.repeat(np.eye(4)[None], 3, 0))),
    "object-calib": (kitti.read_object_calib,
                     lambda p: kitti.write_object_calib(p, tiny_lidar.CALIB)),
    "odometry-calib": (kitti.read_odometry_calib,
                       lambda p: kitti.write_odometry_calib(p, np.stack([tiny_lidar.P2] * 4),
                                                            tiny_lidar.TR)),
    "object-labels": (kitti.read_object_labels, lambda p: kitti.write_object_labels(
        p, [b.kitti_label() for b in tiny_lidar.random_boxes(np.random.default_rng(1),
                                                             front=True)])),
    "times": (lambda p: kitti.read_times(p, expected=3),
              lambda p: kitti.write_times(p, np.arange(3) / 10)),
}
NAMES = {"bin": "x.bin", "nuscenes-bin": "x.pcd.bin", "pcd": "x.pcd", "ply": "x.ply",
         "label": "x.label", "poses": "poses.txt", "object-calib": "calib/x.txt",
         "odometry-calib": "calib.txt", "object-labels": "label_2/x.txt", "times": "times.txt"}
PARSER_CASES = [(name, how) for name in PARSERS for how in CORRUPTIONS]
#: every uint32 is a syntactically valid label: the reader's class check refuses these
#: (the semantickitti cases above)
UNCHECKED_BY_THE_PARSER = {("label", "wrong-layout"), ("label", "random")}


@pytest.mark.parametrize(("name", "how"), PARSER_CASES,
                         ids=[f"{n}-{h}" for n, h in PARSER_CASES])
def test_broken_file_gives_the_parser_a_named_error(tmp_path, name, how):
    read, write = PARSERS[name]
    path = tmp_path / NAMES[name]
    path.parent.mkdir(parents=True, exist_ok=True)
    write(path)
    read(path)  # the valid file reads
    rng = np.random.default_rng([SEED, PARSER_CASES.index((name, how))])
    if not corrupt(path, how, rng):
        pytest.skip(f"{how} does not apply to {name}")
    try:
        result = read(path)
    except DataError as exc:
        assert str(path) in str(exc) and "\n" not in str(exc).strip()
        return
    if (name, how) in UNCHECKED_BY_THE_PARSER:
        return
    if (name, how) == ("object-labels", "empty"):
        assert result == ()  # documented: a frame without objects
        return
    assert how == "nan" and name in ("bin", "nuscenes-bin", "pcd"), \
        f"{how} {name} was read without complaint"
    kept = result[-1] if name in ("bin", "nuscenes-bin") else None
    if kept is not None:
        assert not kept.all()  # the NaN points were dropped (the documented skip)
