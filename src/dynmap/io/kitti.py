"""KITTI and SemanticKITTI file formats, read and written.

* ``velodyne/*.bin``: float32 x, y, z, reflectance per point, sensor frame [m].
* ``label_2/*.txt``: KITTI object labels, one object per line (15 fields, optional score).
* ``calib/*.txt`` (object) and ``calib.txt`` (odometry): ``KEY: v1 v2 ...`` lines.
* ``labels/*.label``: uint32 per point, lower 16 bits class, upper 16 bits instance.
* ``poses.txt``: 12 values per line, a 3x4 row-major matrix (camera-0 poses in KITTI odometry).
* ``times.txt``: one float per line [s].

Every reader raises :class:`dynmap.errors.DataError` naming the file and the problem.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from dynmap.errors import DataError
from dynmap.geometry import rotation_error
from dynmap.io.atomic import atomic_write_bytes, atomic_write_text

# ----------------------------------------------------------------------------- text files


def _text(path: Path, what: str, whole_lines: bool = True) -> str:
    """The contents of a text file (``what`` names it in errors).

    Args:
        whole_lines: refuse a file whose last line has no newline (a truncated table).

    Raises:
        DataError: missing, a folder, not text, or ending inside a line.
    """
    if not path.exists():
        raise DataError(path, f"{what} does not exist")
    if path.is_dir():
        raise DataError(path, f"is a folder, not a {what}")
    data = path.read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise DataError(path, f"not a text file (a {what} is text)") from None
    if "\x00" in text:
        raise DataError(path, f"not a text file (a {what} is text)")
    if whole_lines and text.strip() and not text.endswith("\n"):
        # KITTI's files and ours end every line: a file cut short ends inside one (where a
        # number cut in two still reads as a number)
        raise DataError(path, f"the {what} ends in the middle of a line: truncated? (end "
                              "the last line with a newline if it is complete)")
    return text


def _numbers(values: list[str], path: Path, where: str) -> np.ndarray:
    """float64 array of ``values``; DataError naming ``where`` for text or NaN / inf."""
    try:
        arr = np.array([float(v) for v in values], dtype=np.float64)
    except ValueError:
        raise DataError(path, f"{where}: non-numeric value") from None
    if not np.isfinite(arr).all():
        raise DataError(path, f"{where}: NaN or infinite value")
    return arr


# ----------------------------------------------------------------------------- scans


#: a LiDAR measures at most a few hundred metres: coordinates beyond this are not a scan's
MAX_PLAUSIBLE_COORDINATE = 1000.0
#: share of points allowed to break a layout's rules (a few corrupted records) before the
#: whole file is taken to have another layout
_MAX_IMPLAUSIBLE_SHARE = 1e-3


def _bin_records(path: Path, columns: int) -> np.ndarray:
    """(N, columns) float32 records of a headerless float32 scan file.

    Raises:
        DataError: missing, empty, or a size that is not a whole number of records.
    """
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise DataError(path, "scan file does not exist") from None
    if path.is_dir():
        raise DataError(path, "is a folder, not a scan file")
    if size == 0:
        raise DataError(path, "empty scan file (0 points): the copy is broken, or remove it")
    record = 4 * columns
    if size % record != 0:
        hint = ""
        if columns == 4 and size % 20 == 0:
            hint = " (its size fits 5 float32 per point: a nuScenes .pcd.bin scan? use " \
                   "--format nuscenes)"
        raise DataError(path, f"size {size} bytes is not a multiple of {record} ({columns} "
                              f"float32 per point): the file is truncated or not this kind "
                              f"of scan{hint}")
    return np.fromfile(path, dtype="<f4").reshape(-1, columns)


def bin_layout_problem(raw: np.ndarray, layout: str = "kitti") -> str | None:
    """Why the (N, C) float32 records ``raw`` cannot be scans of ``layout``, or None.

    ``kitti``: x, y, z [m], reflectance ≥ 0 (0–1 on KITTI). ``nuscenes``: x, y, z [m],
    intensity 0–255, ring index (a whole number 0–127). Coordinates must lie within
    :data:`MAX_PLAUSIBLE_COORDINATE`; most records must be finite. A file of another layout
    read as this one scrambles every point, which these rules catch (e.g. a 5-column file
    read as 4 columns puts coordinates, half of them negative, into the reflectance).
    """
    n = len(raw)
    if n == 0:
        return None
    raw = np.ascontiguousarray(raw, dtype=np.float32)
    n_finite, far, negative, over_kitti, over_255, bad_ring = (
        int(v) for v in _layout_counts(raw, MAX_PLAUSIBLE_COORDINATE, raw.shape[1] >= 5))
    if n_finite < 0.5 * n:
        return f"{100 * (1 - n_finite / n):.0f} % of the points hold NaN or infinite values"
    limit = max(1, int(_MAX_IMPLAUSIBLE_SHARE * n))
    if far > limit:
        return (f"{far} points have a coordinate beyond {MAX_PLAUSIBLE_COORDINATE:.0f} m, which "
                "no LiDAR measures")
    if negative > limit:
        return f"{negative} points have a negative reflectance"

    def inten_max() -> float:  # only for the message: the finite records' largest value
        return float(raw[np.isfinite(raw).all(axis=1), 3].max())

    if layout == "kitti":
        if over_kitti > limit:
            return f"reflectances up to {inten_max():.3g}, beyond any sensor's scale"
        return None
    if over_255 > limit:
        return f"intensities up to {inten_max():.3g}, beyond nuScenes' 0-255"
    if bad_ring > limit:
        return f"{bad_ring} ring indices are not whole numbers from 0 to 127"
    return None


@njit(cache=True, nogil=True)
def _layout_counts(raw, max_coordinate, has_ring):
    """One pass over (N, C) float32 records for :func:`bin_layout_problem`: finite records,
    and among them those with a coordinate beyond ``max_coordinate``, a negative value in
    column 3, one above 65535, one above 255, and (``has_ring``) a column 4 that is not a
    whole number from 0 to 127."""
    out = np.zeros(6, np.int64)
    for i in range(raw.shape[0]):
        ok = True
        for j in range(raw.shape[1]):
            if not np.isfinite(raw[i, j]):
                ok = False
                break
        if not ok:
            continue
        out[0] += 1
        if abs(raw[i, 0]) > max_coordinate or abs(raw[i, 1]) > max_coordinate or \
                abs(raw[i, 2]) > max_coordinate:
            out[1] += 1
        v = raw[i, 3]
        if v < 0:
            out[2] += 1
        if v > 65535:
            out[3] += 1
        if v > 255:
            out[4] += 1
        if has_ring:
            r = raw[i, 4]
            if r != np.round(r) or r < 0 or r > 127:
                out[5] += 1
    return out


def _check_layout(path: Path, raw: np.ndarray, layout: str) -> None:
    problem = bin_layout_problem(raw, layout)
    if problem is None:
        return
    what = {"kitti": "x, y, z, reflectance (KITTI .bin)",
            "nuscenes": "x, y, z, intensity, ring (nuScenes .pcd.bin)"}[layout]
    hint = ""
    if layout == "kitti" and raw.size % 5 == 0 and \
            bin_layout_problem(raw.reshape(-1, 5), "nuscenes") is None:
        hint = "; read as 5 float32 per point it is a plausible nuScenes scan: use --format " \
               "nuscenes (or name the files *.pcd.bin)"
    raise DataError(path, f"values are implausible for {what}: {problem}{hint}")


def read_bin(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a KITTI Velodyne ``.bin`` scan.

    Returns:
        points: (N, 3) float32 sensor frame [m], finite points only.
        intensity: (N,) float32 reflectance.
        kept: (N_file,) bool mask of the file's points that were kept; points with a NaN or
            infinite coordinate or reflectance are dropped (documented, counted by the caller).

    Raises:
        DataError: the file is missing or empty, its size is not a multiple of 16 bytes, or
            its values are implausible for the layout (:func:`bin_layout_problem`).
    """
    path = Path(path)
    raw = _bin_records(path, 4)
    _check_layout(path, raw, "kitti")
    kept = np.isfinite(raw).all(axis=1)
    if kept.all():
        return np.ascontiguousarray(raw[:, :3]), np.ascontiguousarray(raw[:, 3]), kept
    raw = raw[kept]
    return np.ascontiguousarray(raw[:, :3]), np.ascontiguousarray(raw[:, 3]), kept


def read_nuscenes_bin(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                   np.ndarray]:
    """Read a nuScenes ``.pcd.bin`` scan: float32 x, y, z, intensity (0–255), ring index.

    Returns:
        points: (N, 3) float32 sensor frame [m], finite points only.
        intensity: (N,) float32 in [0, 1] (the file's 0–255 divided by 255).
        ring: (N,) int16 the file's ring index (its order: see
            :func:`dynmap.io.rosbag.detect_ring_order`).
        kept: (N_file,) bool mask of the file's points that were kept.

    Raises:
        DataError: missing, empty or truncated file, or implausible values.
    """
    path = Path(path)
    raw = _bin_records(path, 5)
    _check_layout(path, raw, "nuscenes")
    kept = np.isfinite(raw).all(axis=1)
    raw = raw[kept]
    return (np.ascontiguousarray(raw[:, :3]),
            np.clip(raw[:, 3] / np.float32(255.0), 0.0, 1.0).astype(np.float32),
            raw[:, 4].astype(np.int16), kept)


def write_bin(path: str | Path, points: np.ndarray, intensity: np.ndarray) -> None:
    """Write (N, 3) points [m] and (N,) reflectance as a KITTI ``.bin`` (atomically)."""
    arr = np.empty((len(points), 4), dtype="<f4")
    arr[:, :3] = points
    arr[:, 3] = intensity
    atomic_write_bytes(path, arr.tobytes())


def read_semantic_label(path: str | Path, num_points: int | None = None) -> tuple[np.ndarray,
                                                                                 np.ndarray]:
    """Read a SemanticKITTI ``.label`` file.

    Returns:
        classes: (N,) uint16 semantic class ids (lower 16 bits).
        instances: (N,) uint16 instance ids (upper 16 bits).

    Raises:
        DataError: size not a multiple of 4 bytes, or ``num_points`` given and different.
    """
    path = Path(path)
    if not path.exists():
        raise DataError(path, "label file does not exist")
    size = path.stat().st_size
    if size % 4 != 0:
        raise DataError(path, f"size {size} bytes is not a multiple of 4 (one uint32 per point)")
    raw = np.fromfile(path, dtype="<u4")
    if num_points is not None and len(raw) != num_points:
        raise DataError(
            path, f"has {len(raw)} labels but the scan has {num_points} points"
        )
    return (raw & 0xFFFF).astype(np.uint16), (raw >> 16).astype(np.uint16)


def write_semantic_label(path: str | Path, classes: np.ndarray, instances: np.ndarray | None
                         = None) -> None:
    """Write a SemanticKITTI ``.label`` file from (N,) class ids and optional instance ids."""
    classes = np.asarray(classes).astype(np.uint32)
    inst = np.zeros_like(classes) if instances is None else np.asarray(instances).astype(np.uint32)
    atomic_write_bytes(path, ((inst << 16) | (classes & 0xFFFF)).astype("<u4").tobytes())


# ----------------------------------------------------------------------------- calib


def _read_key_values(path: Path) -> dict[str, np.ndarray]:
    values: dict[str, np.ndarray] = {}
    text = _text(path, "calibration file", whole_lines=False)
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        if ":" not in line:
            raise DataError(path, f"line {lineno}: expected 'KEY: values', got {line[:40]!r}")
        key, rest = line.split(":", 1)
        values[key.strip()] = _numbers(rest.split(), path, f"line {lineno} ({key.strip()})")
    return values


def _matrix(values: dict[str, np.ndarray], key: str, shape: tuple[int, int], path: Path,
            aliases: tuple[str, ...] = ()) -> np.ndarray:
    for k in (key, *aliases):
        if k in values:
            v = values[k]
            if v.size != shape[0] * shape[1]:
                raise DataError(path, f"{k} has {v.size} values, expected {shape[0] * shape[1]}")
            return v.reshape(shape)
    raise DataError(path, f"missing calibration key {key}")


def to_homogeneous(m: np.ndarray) -> np.ndarray:
    """Pad a 3x3 or 3x4 matrix to 4x4 (float64)."""
    out = np.eye(4)
    out[: m.shape[0], : m.shape[1]] = m
    return out


@dataclass(frozen=True, eq=False)
class KittiCalib:
    """KITTI object calibration. Matrices are float64.

    Attributes:
        P: (4, 3, 4) projection matrices P0..P3 (rectified camera i → image i pixels).
        R0_rect: (3, 3) rectifying rotation of camera 0.
        Tr_velo_to_cam: (3, 4) Velodyne → camera-0 (unrectified) transform.
        Tr_imu_to_velo: (3, 4) IMU → Velodyne transform, or None where absent.
    """

    P: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    Tr_imu_to_velo: np.ndarray | None = None

    @property
    def P2(self) -> np.ndarray:
        return self.P[2]

    def velo_to_rect(self) -> np.ndarray:
        """(4, 4) transform Velodyne frame → rectified camera-0 frame."""
        return to_homogeneous(self.R0_rect) @ to_homogeneous(self.Tr_velo_to_cam)

    def project_velo_to_image(self, points: np.ndarray, camera: int = 2) -> tuple[np.ndarray,
                                                                                 np.ndarray]:
        """Project (N, 3) Velodyne points into camera ``camera``'s image.

        Returns (N, 2) float64 pixel coordinates (u, v) and (N,) float64 depth [m] in the
        rectified camera frame (negative: behind the camera).
        """
        pts = np.asarray(points, dtype=np.float64)
        rect = pts @ self.velo_to_rect()[:3, :3].T + self.velo_to_rect()[:3, 3]
        hom = np.hstack([rect, np.ones((len(rect), 1))]) @ self.P[camera].T
        depth = hom[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = hom[:, :2] / depth[:, None]
        return uv, depth


def read_object_calib(path: str | Path) -> KittiCalib:
    """Read a KITTI object ``calib/NNNNNN.txt`` (P0-P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo)."""
    path = Path(path)
    v = _read_key_values(path)
    P = np.stack([_matrix(v, f"P{i}", (3, 4), path) for i in range(4)])
    r0 = _matrix(v, "R0_rect", (3, 3), path, aliases=("R_rect",))
    tr = _matrix(v, "Tr_velo_to_cam", (3, 4), path, aliases=("Tr_velo_cam",))
    imu = None
    if "Tr_imu_to_velo" in v or "Tr_imu_velo" in v:
        imu = _matrix(v, "Tr_imu_to_velo", (3, 4), path, aliases=("Tr_imu_velo",))
    return KittiCalib(P=P, R0_rect=r0, Tr_velo_to_cam=tr, Tr_imu_to_velo=imu)


def write_object_calib(path: str | Path, calib: KittiCalib) -> None:
    """Write a KITTI object calibration file."""
    def fmt(m: np.ndarray) -> str:
        return " ".join(f"{x:.12e}" for x in np.asarray(m).ravel())

    lines = [f"P{i}: {fmt(calib.P[i])}" for i in range(4)]
    lines += [f"R0_rect: {fmt(calib.R0_rect)}", f"Tr_velo_to_cam: {fmt(calib.Tr_velo_to_cam)}"]
    if calib.Tr_imu_to_velo is not None:
        lines.append(f"Tr_imu_to_velo: {fmt(calib.Tr_imu_to_velo)}")
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_odometry_calib(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a KITTI odometry ``calib.txt``.

    Returns:
        P: (4, 3, 4) float64 projection matrices P0..P3.
        Tr: (4, 4) float64 Velodyne → camera-0 transform.
    """
    path = Path(path)
    v = _read_key_values(path)
    P = np.stack([_matrix(v, f"P{i}", (3, 4), path) for i in range(4)])
    tr = to_homogeneous(_matrix(v, "Tr", (3, 4), path))
    return P, tr


def write_odometry_calib(path: str | Path, P: np.ndarray, Tr: np.ndarray) -> None:
    """Write a KITTI odometry ``calib.txt`` from (4, 3, 4) P and a 4x4 or 3x4 ``Tr``."""
    def fmt(m: np.ndarray) -> str:
        return " ".join(f"{x:.12e}" for x in np.asarray(m).ravel())

    lines = [f"P{i}: {fmt(P[i])}" for i in range(4)] + [f"Tr: {fmt(np.asarray(Tr)[:3, :4])}"]
    atomic_write_text(path, "\n".join(lines) + "\n")


# ----------------------------------------------------------------------------- poses, times


def check_rigid(T: np.ndarray, path: Path, line: int, tol: float = 1e-3) -> None:
    """Raise DataError unless the 3x3 block of ``T`` is a rotation (orthonormal, det +1)."""
    err, det = rotation_error(T)
    if not np.isfinite(T).all() or err > tol or det < 0:
        raise DataError(path, f"line {line}: pose is not a rigid transform "
                              f"(|R Rᵀ - I| = {err:.2g}, det R = {det:.3g})")


def read_poses(path: str | Path, expected: int | None = None) -> np.ndarray:
    """Read a KITTI-format poses file (12 values per line, 3x4 row-major).

    Args:
        expected: the number of scans; fewer pose lines than that is an error (more is allowed,
            extra lines are ignored by callers).

    Returns:
        (M, 4, 4) float64 poses.

    Raises:
        DataError: wrong number of values on a line, too few lines, or a non-rigid matrix.
    """
    path = Path(path)
    poses = []
    for lineno, line in enumerate(_text(path, "poses file").splitlines(), 1):
        if not line.strip():
            continue
        vals = _numbers(line.split(), path, f"line {lineno}")
        if vals.size != 12:
            raise DataError(path, f"line {lineno}: {vals.size} values, expected 12 (3x4 matrix)")
        T = to_homogeneous(vals.reshape(3, 4))
        check_rigid(T, path, lineno)
        poses.append(T)
    if expected is not None and len(poses) < expected:
        raise DataError(path, f"has {len(poses)} poses but there are {expected} scans")
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


def write_poses(path: str | Path, poses: np.ndarray) -> None:
    """Write (M, 4, 4) poses in KITTI format (12 values per line)."""
    lines = [" ".join(f"{x:.9e}" for x in T[:3, :4].ravel()) for T in np.asarray(poses)]
    atomic_write_text(path, "\n".join(lines) + "\n")


def camera_to_lidar_poses(cam_poses: np.ndarray, Tr: np.ndarray) -> np.ndarray:
    """Convert camera-0 poses (KITTI odometry ``poses.txt``) to LiDAR poses: ``inv(Tr) P Tr``.

    The result maps LiDAR points of scan i into the LiDAR frame of scan 0 (the world).
    """
    Tr_inv = np.linalg.inv(Tr)
    return Tr_inv[None] @ cam_poses @ Tr[None]


def lidar_to_camera_poses(lidar_poses: np.ndarray, Tr: np.ndarray) -> np.ndarray:
    """Inverse of :func:`camera_to_lidar_poses`: ``Tr L inv(Tr)``."""
    return Tr[None] @ lidar_poses @ np.linalg.inv(Tr)[None]


def read_times(path: str | Path, expected: int | None = None) -> np.ndarray:
    """Read ``times.txt``: (M,) float64 seconds. Raises DataError on too few lines."""
    path = Path(path)
    t = _numbers(_text(path, "times file").split(), path, "timestamps")
    if expected is not None and len(t) < expected:
        raise DataError(path, f"has {len(t)} timestamps but there are {expected} scans")
    return t


def write_times(path: str | Path, times: np.ndarray) -> None:
    atomic_write_text(path, "\n".join(f"{t:.6e}" for t in times) + "\n")


# ----------------------------------------------------------------------------- object labels


@dataclass(frozen=True)
class ObjectLabel:
    """One line of a KITTI ``label_2`` file.

    Attributes:
        type: object class, e.g. ``Car``, ``Pedestrian``, ``DontCare``.
        truncated: 0 (fully visible in the image) .. 1 (leaving the image).
        occluded: 0 visible, 1 partly, 2 largely occluded, 3 unknown.
        alpha: observation angle [rad], -pi..pi.
        bbox: (left, top, right, bottom) 2D box in image-2 pixels.
        dimensions: (h, w, l) [m].
        location: (x, y, z) bottom centre of the box, rectified camera frame [m].
        rotation_y: rotation about the camera's y axis [rad], -pi..pi.
        score: detection score (only in result files), else None.
    """

    type: str
    truncated: float
    occluded: int
    alpha: float
    bbox: tuple[float, float, float, float]
    dimensions: tuple[float, float, float]
    location: tuple[float, float, float]
    rotation_y: float
    score: float | None = None

    def to_line(self) -> str:
        vals = [self.type, f"{self.truncated:.2f}", str(int(self.occluded)), f"{self.alpha:.2f}",
                *(f"{v:.2f}" for v in self.bbox), *(f"{v:.2f}" for v in self.dimensions),
                *(f"{v:.2f}" for v in self.location), f"{self.rotation_y:.2f}"]
        if self.score is not None:
            vals.append(f"{self.score:.4f}")
        return " ".join(vals)


def read_object_labels(path: str | Path) -> tuple[ObjectLabel, ...]:
    """Read a KITTI ``label_2`` file (an empty file: a frame without objects).

    Raises:
        DataError: not text, a line without 15 (or 16) fields, a non-numeric or non-finite
            value.
    """
    path = Path(path)
    out = []
    for lineno, line in enumerate(_text(path, "label file").splitlines(), 1):
        f = line.split()
        if not f:
            continue
        if len(f) not in (15, 16):
            raise DataError(path, f"line {lineno}: {len(f)} fields, expected 15 (or 16 with score)")
        v = _numbers(f[1:], path, f"line {lineno}").tolist()
        out.append(ObjectLabel(
            type=f[0], truncated=v[0], occluded=int(v[1]), alpha=v[2], bbox=tuple(v[3:7]),
            dimensions=tuple(v[7:10]), location=tuple(v[10:13]), rotation_y=v[13],
            score=v[14] if len(v) == 15 else None))
    return tuple(out)


def write_object_labels(path: str | Path, objects: tuple[ObjectLabel, ...] | list) -> None:
    atomic_write_text(path, "".join(o.to_line() + "\n" for o in objects))
