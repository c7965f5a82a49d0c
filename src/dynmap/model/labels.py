"""Training labels per point and per pixel: 0 static, 1 dynamic, 2 ignore (METHOD.md §2).

From KITTI object labels: a point is dynamic when it lies in the 3D box of a movable object
(:data:`dynmap.classes.KITTI_MOVABLE_TYPES`; DontCare and Misc are not movable), with every box
grown by ``grow`` metres in length and in width (``grow / 2`` on each side; not in height),
and *ignore* when its projection with P2 falls outside the camera image or it lies behind the
camera: the object labels exist only where the camera sees.

Box geometry (KITTI devkit): points go to the rectified camera frame by
``x_rect = R0_rect . Tr_velo_to_cam . x_velo`` (x right, y down, z forward); the box location
is its bottom centre; in the box frame (rotated by ``rotation_y`` about the camera's y axis)
the length runs along x, the width along z, and the height from y = 0 up to y = -h.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dynmap.classes import DYNAMIC, IGNORE, STATIC, kitti_type_is_movable, semantickitti_to_dynamic
from dynmap.io.kitti import KittiCalib, ObjectLabel

#: Image-2 size (width, height) of most KITTI object frames [pixels].
KITTI_IMAGE_SIZE = (1242, 375)


def _points(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError("points contain NaN or infinite coordinates")
    return pts.astype(np.float64, copy=False)


def velo_to_rect(points: np.ndarray, calib: KittiCalib) -> np.ndarray:
    """(N, 3) Velodyne-frame points [m] -> (N, 3) float64 rectified camera-0 frame [m]."""
    t = calib.velo_to_rect()
    return _points(points) @ t[:3, :3].T + t[:3, 3]


def in_box(points_rect: np.ndarray, obj: ObjectLabel, grow: float = 0.4) -> np.ndarray:
    """(N,) bool: which rectified-frame points lie in ``obj``'s box grown horizontally.

    Length and width each grow by ``grow`` [m] in total; the height does not grow.
    """
    h, w, length = obj.dimensions
    d = np.asarray(points_rect, dtype=np.float64) - np.asarray(obj.location, dtype=np.float64)
    c, s = np.cos(obj.rotation_y), np.sin(obj.rotation_y)
    # box frame = R_y(ry)^T (x - location)
    lx = c * d[:, 0] - s * d[:, 2]
    lz = s * d[:, 0] + c * d[:, 2]
    ly = d[:, 1]
    return ((np.abs(lx) <= (length + grow) / 2) & (np.abs(lz) <= (w + grow) / 2)
            & (ly <= 0) & (ly >= -h))


def in_camera_image(points: np.ndarray, calib: KittiCalib,
                    image_size: tuple[int, int] = KITTI_IMAGE_SIZE, camera: int = 2) -> np.ndarray:
    """(N,) bool: the point is in front of the camera and projects inside the image.

    Args:
        points: (N, 3) Velodyne frame [m].
        image_size: (width, height) [pixels]; a pixel (u, v) is inside for 0 <= u < width,
            0 <= v < height.
    """
    uv, depth = calib.project_velo_to_image(_points(points), camera=camera)
    width, height = image_size
    with np.errstate(invalid="ignore"):
        return ((depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < width)
                & (uv[:, 1] >= 0) & (uv[:, 1] < height))


#: Which points KITTI box labels cover: ``image`` (those projecting into the camera image,
#: the paper's rule) or ``columns`` (into the image's columns, any row: see
#: :func:`kitti_point_labels`).
BOX_REGIONS = ("image", "columns")
#: What Misc boxes and DontCare regions are: ``static`` (the paper: not movable) or
#: ``ignore`` (unknown: left out of the loss).
UNCERTAIN_LABELS = ("static", "ignore")


def in_camera_columns(points: np.ndarray, calib: KittiCalib,
                      image_size: tuple[int, int] = KITTI_IMAGE_SIZE,
                      camera: int = 2) -> np.ndarray:
    """(N,) bool: the point is in front of the camera and projects between the image's left
    and right edges (at any height, below or above the image too)."""
    uv, depth = calib.project_velo_to_image(_points(points), camera=camera)
    with np.errstate(invalid="ignore"):
        return (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < image_size[0])


def in_image_box(points: np.ndarray, calib: KittiCalib, bbox: tuple[float, float, float, float],
                 camera: int = 2) -> np.ndarray:
    """(N,) bool: the point is in front of the camera and projects into the 2D ``bbox``
    (left, top, right, bottom) [pixels] (a DontCare region has only this box)."""
    uv, depth = calib.project_velo_to_image(_points(points), camera=camera)
    left, top, right, bottom = bbox
    with np.errstate(invalid="ignore"):
        return ((depth > 0) & (uv[:, 0] >= left) & (uv[:, 0] <= right) & (uv[:, 1] >= top)
                & (uv[:, 1] <= bottom))


def kitti_point_labels(points: np.ndarray, objects: Sequence[ObjectLabel], calib: KittiCalib,
                       image_size: tuple[int, int] = KITTI_IMAGE_SIZE, grow: float = 0.4,
                       camera: int = 2, region: str = "image",
                       uncertain: str = "static") -> np.ndarray:
    """Per-point labels from KITTI object boxes.

    ``region="columns"`` also labels the points below the image's bottom edge that lie
    between its left and right edges (the ground 3.7–6.4 m ahead, which the HDL-64E's lower
    beams see and the camera, looking level from 1.65 m, does not). The labels hold there
    too: every object with a point there also shows in the image (an object below the image
    at 4 m would have to be lower than 0.6 m), is labelled with its 3D box, and the box
    reaches down to the ground. ``uncertain="ignore"`` leaves Misc boxes (grown as movable
    ones) and the points projecting into DontCare 2D regions (unlabelled objects, often far
    cars) out of the loss instead of calling them static.

    Args:
        points: (N, 3) float32 Velodyne frame [m].
        objects: the frame's ``label_2`` objects (:func:`dynmap.io.kitti.read_object_labels`).
        calib: the frame's calibration.
        image_size: (width, height) of the camera image [pixels].
        grow: horizontal growth of length and width [m] (0.2 m each side by default).
        region: :data:`BOX_REGIONS`.
        uncertain: :data:`UNCERTAIN_LABELS`.

    Returns:
        (N,) uint8: 1 in a grown movable box, 2 outside the region or behind the camera (and
        in uncertain areas with ``uncertain="ignore"``), else 0.

    Raises:
        ValueError: bad point array, an unknown object type, region or uncertain value.
    """
    if region not in BOX_REGIONS:
        raise ValueError(f"region must be one of {BOX_REGIONS}, got {region!r}")
    if uncertain not in UNCERTAIN_LABELS:
        raise ValueError(f"uncertain must be one of {UNCERTAIN_LABELS}, got {uncertain!r}")
    pts = _points(points)
    labels = np.full(len(pts), STATIC, dtype=np.uint8)
    movable = [o for o in objects if kitti_type_is_movable(o.type)]
    rect = velo_to_rect(pts, calib) if objects else None
    if uncertain == "ignore":
        unknown = np.zeros(len(pts), dtype=bool)
        for obj in objects:
            if obj.type == "Misc":
                unknown |= in_box(rect, obj, grow)
            elif obj.type == "DontCare":
                unknown |= in_image_box(pts, calib, obj.bbox, camera)
        labels[unknown] = IGNORE
    if movable:
        dynamic = np.zeros(len(pts), dtype=bool)
        for obj in movable:
            dynamic |= in_box(rect, obj, grow)
        labels[dynamic] = DYNAMIC
    inside = (in_camera_image(pts, calib, image_size, camera) if region == "image"
              else in_camera_columns(pts, calib, image_size, camera))
    labels[~inside] = IGNORE
    return labels


def semantickitti_point_labels(classes: np.ndarray, unknown: str = "error") -> np.ndarray:
    """(N,) SemanticKITTI class ids -> (N,) uint8 labels (movable 1, 0/1 ignore 2, else 0)."""
    return semantickitti_to_dynamic(classes, unknown=unknown)


def pixel_labels(point_labels: np.ndarray, pixel_point: np.ndarray) -> np.ndarray:
    """Per-pixel labels from per-point labels.

    Args:
        point_labels: (N,) integer labels 0/1/2.
        pixel_point: (H, W) int64, index of the point that gives each pixel its range,
            -1 for an empty pixel (index 0 is a real point).

    Returns:
        (H, W) uint8: the label of the pixel's point; empty pixels 2 (ignore).
    """
    lab = np.asarray(point_labels)
    pp = np.asarray(pixel_point)
    if lab.ndim != 1 or not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"point_labels must be (N,) integer, got {lab.dtype} {lab.shape}")
    if pp.ndim != 2 or not np.issubdtype(pp.dtype, np.integer):
        raise ValueError(f"pixel_point must be (H, W) integer, got {pp.dtype} {pp.shape}")
    if pp.size and (pp.min() < -1 or pp.max() >= len(lab)):
        raise ValueError(f"pixel_point holds indices in [{pp.min()}, {pp.max()}] but there are "
                         f"{len(lab)} points (-1 = empty)")
    empty = pp < 0
    out = lab[np.where(empty, 0, pp)] if len(lab) else np.zeros(pp.shape, dtype=np.uint8)
    return np.where(empty, IGNORE, out).astype(np.uint8)
