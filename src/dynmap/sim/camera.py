"""A KITTI-like camera rig on the simulated car, and KITTI ``label_2`` boxes for a scan.

The calibration imitates KITTI's (focal length ~721 px, 1242 x 375 images, cameras 0-3 on a
stereo bar about 0.27 m in front of and 0.08 m below the Velodyne, small rectifying rotation),
with round numbers of our own. Camera 0 looks along +x of the LiDAR (x right, y down, z
forward in the camera frame).

Boxes: every movable object whose 3D box is (partly) inside image 2, at most ``max_distance``
metres away and hit by at least ``min_points`` LiDAR returns gets an
:class:`~dynmap.io.kitti.ObjectLabel` with KITTI's conventions: dimensions (h, w, l), location
= bottom centre in the rectified camera-0 frame, ``rotation_y`` about the camera's y axis,
``alpha = rotation_y - atan2(x, z)``, the 2D box of the projected 3D box clipped to the image,
truncation = share of the projected box outside the image, occlusion from the share of the
object's LiDAR beams that reach it rather than something in front (0 >= 85 %, 1 >= 40 %,
2 below).
"""

from __future__ import annotations

import math

import numpy as np

from dynmap.geometry import rotation_from_euler
from dynmap.io.kitti import KittiCalib, ObjectLabel
from dynmap.sim.lidar import PIXEL_BLOCKED, SimScan
from dynmap.sim.raycast import count_rays_through_boxes
from dynmap.sim.world import World

IMAGE_SIZE = (1242, 375)  # width, height [px]


def kitti_like_calib() -> KittiCalib:
    """Calibration of the simulated rig (deterministic constants)."""
    f, cx, cy = 721.5, 609.6, 172.9
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])

    def proj(t: tuple[float, float, float]) -> np.ndarray:
        # camera i sits at t (rectified camera-0 frame); P_i = K [I | -t]
        return np.hstack([K, K @ -np.asarray(t, dtype=np.float64)[:, None]])

    P = np.stack([proj((0.0, 0.0, 0.0)), proj((0.537, 0.0, 0.0)),
                  proj((-0.06, -0.0003, -0.0027)), proj((0.47, -0.003, -0.0035))])
    deg = math.radians
    R0 = rotation_from_euler(deg(0.23), deg(-0.49), deg(0.58))
    velo_axes = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    R = rotation_from_euler(deg(0.17), deg(0.40), deg(-0.07)) @ velo_axes
    Tr = np.hstack([R, np.array([[-0.0040], [-0.0760], [-0.2720]])])
    Ti = np.hstack([rotation_from_euler(deg(0.85), deg(-0.12), deg(0.04)),
                    np.array([[-0.8087], [0.3196], [-0.7997]])])
    return KittiCalib(P=P, R0_rect=R0, Tr_velo_to_cam=Tr, Tr_imu_to_velo=Ti)


def odometry_calib(calib: KittiCalib) -> tuple[np.ndarray, np.ndarray]:
    """(P (4, 3, 4), Tr (4, 4)) for a KITTI odometry ``calib.txt``: as in KITTI odometry,
    ``Tr`` maps the Velodyne to the *rectified* camera-0 frame."""
    return calib.P.copy(), calib.velo_to_rect()


def box_corners(box: np.ndarray) -> np.ndarray:
    """(8, 3) corners of a BOX row (cx, cy, cz, hx, hy, hz, cos, sin)."""
    cx, cy, cz, hx, hy, hz, c, s = box
    sx = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * hx
    sy = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * hy
    sz = np.array([-1, -1, -1, -1, 1, 1, 1, 1]) * hz
    return np.stack([cx + c * sx - s * sy, cy + s * sx + c * sy, cz + sz], axis=1)


def points_in_box(points: np.ndarray, box: np.ndarray, grow: float = 0.0,
                  grow_z: float | None = None) -> np.ndarray:
    """(N,) bool: which (N, 3) points lie inside a BOX row grown by ``grow`` [m] on every
    side (``grow_z`` vertically, default ``grow``; negative values shrink)."""
    cx, cy, cz, hx, hy, hz, c, s = box
    gz = grow if grow_z is None else grow_z
    dx, dy = points[:, 0] - cx, points[:, 1] - cy
    u = c * dx + s * dy
    v = -s * dx + c * dy
    return ((np.abs(u) <= hx + grow) & (np.abs(v) <= hy + grow)
            & (np.abs(points[:, 2] - cz) <= hz + gz))


def boxes_to_sensor(boxes: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(A, 8) BOX rows from the scene frame into the frame of a sensor at ``pose`` (4x4)."""
    inv = np.linalg.inv(pose)
    out = boxes.copy()
    out[:, :3] = boxes[:, :3] @ inv[:3, :3].T + inv[:3, 3]
    head = np.stack([boxes[:, 6], boxes[:, 7], np.zeros(len(boxes))], 1) @ inv[:3, :3].T
    norm = np.linalg.norm(head[:, :2], axis=1)
    out[:, 6], out[:, 7] = head[:, 0] / norm, head[:, 1] / norm
    return out


def _edge_samples(box: np.ndarray, per_edge: int = 16) -> np.ndarray:
    """(12 * per_edge, 3) points along the 12 edges of a box."""
    cn = box_corners(box)
    edges = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5),
             (2, 6), (3, 7)]
    f = np.linspace(0.0, 1.0, per_edge)[:, None]
    return np.concatenate([cn[a] + f * (cn[b] - cn[a]) for a, b in edges])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def box_to_label(box: np.ndarray, kitti_type: str, calib: KittiCalib,
                 image_size: tuple[int, int] = IMAGE_SIZE, occluded: int = 0,
                 near: float = 0.1) -> ObjectLabel | None:
    """KITTI label of a BOX row in the Velodyne frame, or None if it is not in image 2."""
    T = calib.velo_to_rect()
    cx, cy, cz, hx, hy, hz, c, s = box
    bottom = T[:3, :3] @ np.array([cx, cy, cz - hz]) + T[:3, 3]
    if bottom[2] <= near:
        return None
    head = T[:3, :3] @ np.array([c, s, 0.0])
    ry = _wrap(math.atan2(-head[2], head[0]))
    samples = _edge_samples(box)
    uv, depth = calib.project_velo_to_image(samples, camera=2)
    front = depth > near
    if not front.any():
        return None
    u, v = uv[front, 0], uv[front, 1]
    full = (u.min(), v.min(), u.max(), v.max())
    w, h = image_size
    clipped = (max(full[0], 0.0), max(full[1], 0.0), min(full[2], w - 1.0),
               min(full[3], h - 1.0))
    if clipped[2] <= clipped[0] or clipped[3] <= clipped[1]:
        return None
    area_full = (full[2] - full[0]) * (full[3] - full[1])
    area_clip = (clipped[2] - clipped[0]) * (clipped[3] - clipped[1])
    trunc = 1.0 - area_clip / max(area_full, 1e-9)
    trunc = max(trunc, 1.0 - front.mean())  # parts behind the camera count as truncated
    alpha = _wrap(ry - math.atan2(bottom[0], bottom[2]))
    return ObjectLabel(type=kitti_type, truncated=float(np.clip(trunc, 0.0, 1.0)),
                       occluded=int(occluded), alpha=alpha,
                       bbox=tuple(float(x) for x in clipped),
                       dimensions=(2 * hz, 2 * hy, 2 * hx),
                       location=tuple(float(x) for x in bottom), rotation_y=ry)


def label_to_box(label: ObjectLabel, calib: KittiCalib) -> np.ndarray:
    """Inverse of :func:`box_to_label`: the (8,) BOX row of a label in the Velodyne frame."""
    T = np.linalg.inv(calib.velo_to_rect())
    h, w, ln = label.dimensions
    bottom = T[:3, :3] @ np.asarray(label.location) + T[:3, 3]
    head_rect = np.array([math.cos(label.rotation_y), 0.0, -math.sin(label.rotation_y)])
    head = T[:3, :3] @ head_rect
    yaw = math.atan2(head[1], head[0])
    return np.array([bottom[0], bottom[1], bottom[2] + h / 2, ln / 2, w / 2, h / 2,
                     math.cos(yaw), math.sin(yaw)])


def visibility(scan: SimScan, boxes_sensor: np.ndarray) -> np.ndarray:
    """(A,) share of each object's beams that reach it: beams ending inside its box over
    those ending inside or in front of it (NaN where neither happens)."""
    if len(boxes_sensor) == 0:
        return np.zeros(0)
    usable = scan.pixel_state.ravel() != PIXEL_BLOCKED  # beams our own car blocks say nothing
    dirs = scan.ray_directions().reshape(-1, 3)[usable]
    rng_true = scan.true_range.ravel()[usable].astype(np.float64)
    _, seen, blocked = count_rays_through_boxes(np.zeros(3), dirs, boxes_sensor, t_max=200.0,
                                                hit_range=rng_true, grow=0.05)
    total = seen + blocked
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, seen / np.maximum(total, 1), np.nan)


def occlusion_level(vis: float) -> int:
    """KITTI occlusion code from a visible share: 0 fully visible, 1 partly, 2 largely."""
    if not np.isfinite(vis):
        return 3
    return 0 if vis >= 0.85 else (1 if vis >= 0.4 else 2)


def scan_object_labels(scan: SimScan, world: World, calib: KittiCalib, *,
                       image_size: tuple[int, int] = IMAGE_SIZE, max_distance: float = 80.0,
                       min_points: int = 1) -> list[ObjectLabel]:
    """KITTI ``label_2`` entries of every movable object in camera 2's view for ``scan``."""
    if not world.actors:
        return []
    boxes = boxes_to_sensor(world.boxes_at(scan.time), scan.pose)
    counts = np.bincount(scan.instances, minlength=max(a.instance for a in world.actors) + 1)
    cand = []
    for k, a in enumerate(world.actors):
        b = boxes[k]
        if b[0] <= 0 or math.hypot(b[0], b[1]) > max_distance or counts[a.instance] < min_points:
            continue
        cand.append(k)
    if not cand:
        return []
    vis = visibility(scan, boxes[cand])
    labels = []
    for k, v in zip(cand, vis, strict=True):
        lab = box_to_label(boxes[k], world.actors[k].model.kitti_type, calib, image_size,
                           occlusion_level(float(v)))
        if lab is not None:
            labels.append(lab)
    return labels

