"""Poses for scans that come without them: LiDAR odometry with KISS-ICP, and drift figures.

The paper's probabilities need only single scans, but a map needs poses. Where a dataset has
none (a bag without TF, a folder of scans), :func:`kiss_icp_poses` estimates them with
KISS-ICP (Vizzo et al., RA-L 2023; ``pip install kiss-icp``), imported only when called.
:func:`trajectory_drift` compares a trajectory with ground truth. Pure: arrays in, arrays out
(writing a trajectory is :func:`dynmap.io.export.write_trajectory_kitti`).

Poses are (4, 4) float64 sensor → world transforms; KISS-ICP's world is the first scan's
sensor frame (its pose is the identity), or ``initial_pose`` when given.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from dynmap.geometry import orthonormalize, rotation_from_rotvec, rotvec_from_rotation
from dynmap.io.frame import Frame
from dynmap.sensors import SensorModel


def _scan_points(item: Any, index: int) -> np.ndarray:
    pts = item.points if isinstance(item, Frame) else np.asarray(item)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"scan {index}: points must be (N, 3) (or (N, 4) with intensity), "
                         f"got {pts.shape}")
    pts = np.ascontiguousarray(pts[:, :3], dtype=np.float64)
    if not np.isfinite(pts).all():
        raise ValueError(f"scan {index}: points must be finite (drop NaN / inf first)")
    return pts


def azimuth_times(points: np.ndarray) -> np.ndarray:
    """(N,) float64 per-point time within the sweep in [0, 1) from the azimuth, for a sensor
    spinning clockwise seen from above and starting behind itself (Velodyne; KITTI): the
    range-image column fraction, ``(π − atan2(y, x)) / 2π``."""
    p = np.asarray(points, dtype=np.float64)
    t = (np.pi - np.arctan2(p[:, 1], p[:, 0])) / (2 * np.pi)
    return np.minimum(t, np.nextafter(1.0, 0.0))


def se3_log(T: np.ndarray) -> np.ndarray:
    """(6,) twist ``(v, ω)`` of a (4, 4) rigid transform: ``T = exp([v, ω])``."""
    T = orthonormalize(T)
    w = rotvec_from_rotation(T[:3, :3])
    theta = float(np.linalg.norm(w))
    W = _skew(w)
    if theta < 1e-8:
        V_inv = np.eye(3) - 0.5 * W + W @ W / 12.0
    else:
        half = 0.5 * theta
        V_inv = (np.eye(3) - 0.5 * W
                 + (1.0 - half * np.cos(half) / np.sin(half)) / theta ** 2 * (W @ W))
    return np.concatenate([V_inv @ T[:3, 3], w])


def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def deskew_points(points: np.ndarray, times: np.ndarray, delta: np.ndarray,
                  reference: float = 0.5) -> np.ndarray:
    """Motion-compensate one sweep under constant velocity.

    A point measured at sweep time ``τ`` (``times``, fractions of the sweep) in the sensor
    frame of that instant is moved to the sensor frame at ``reference``:
    ``p' = exp((τ − reference) ξ) p``, where ``ξ = log(delta)`` is the motion over one sweep.

    Args:
        points: (N, 3) sensor frame [m].
        times: (N,) in [0, 1].
        delta: (4, 4) pose of the sensor at the end of a sweep in the frame at its start
            (the scan-to-scan motion, e.g. ``inv(P[i-1]) @ P[i]``).

    Returns:
        (N, 3) float64 points in the frame at ``reference``.
    """
    p = np.asarray(points, dtype=np.float64)
    s = np.asarray(times, dtype=np.float64) - reference
    v, w = np.split(se3_log(delta), 2)
    theta = float(np.linalg.norm(w))
    R = rotation_from_rotvec(s[:, None] * w[None, :])
    W = _skew(w)
    Wv, WWv = W @ v, W @ (W @ v)
    if theta < 1e-8:  # series of (1 − cos sθ)/θ² and (sθ − sin sθ)/θ³
        a, b = s ** 2 / 2.0, s ** 3 / 6.0
    else:
        a = (1.0 - np.cos(s * theta)) / theta ** 2
        b = (s * theta - np.sin(s * theta)) / theta ** 3
    t = s[:, None] * v + a[:, None] * Wv + b[:, None] * WWv
    return np.einsum("nij,nj->ni", R, p) + t


def kiss_icp_poses(
    scans: Iterable[Frame | np.ndarray],
    *,
    sensor: SensorModel | None = None,
    max_range: float | None = None,
    min_range: float = 0.0,
    voxel_size: float | None = None,
    max_points_per_voxel: int = 20,
    deskew: bool = False,
    point_times: Sequence[np.ndarray] | None = None,
    initial_threshold: float = 2.0,
    min_motion_th: float = 0.1,
    max_iterations: int = 500,
    num_threads: int = 0,
    initial_pose: np.ndarray | None = None,
) -> np.ndarray:
    """Estimate the sensor pose of every scan with KISS-ICP.

    Args:
        scans: :class:`Frame` objects or (N, 3) / (N, 4) arrays, sensor frame [m], in order
            (read once, one at a time: a reader streams through).
        sensor: gives ``max_range`` when that is None (else 100 m, KISS-ICP's default).
        max_range, min_range: points outside are ignored [m].
        voxel_size: map voxel [m]; None: ``max_range / 100`` (KISS-ICP's rule, 1 m at 100 m).
            Registration runs on points thinned to 1.5 voxels, so larger is faster.
        max_points_per_voxel: map density.
        deskew: motion-compensate each scan to the middle of its sweep with the
            constant-velocity model (:func:`deskew_points`, the motion between the previous
            two poses) before registering it. Done here rather than by KISS-ICP, whose own
            deskewing refers each pose to the *end* of its sweep; this way every pose is a
            mid-sweep pose, the one that fits the raw points best. Per-point times:
            ``point_times[i]`` (N_i,) in [0, 1], else :func:`azimuth_times`.
        initial_threshold, min_motion_th: KISS-ICP's adaptive threshold settings.
        max_iterations: ICP iterations per scan.
        num_threads: registration threads (0: all cores).
        initial_pose: (4, 4) pose of the first scan (default identity).

    Returns:
        (M, 4, 4) float64 sensor → world poses.

    Raises:
        ValueError: no scans, bad shapes or non-finite points.
        ImportError: kiss-icp is not installed (``pip install kiss-icp``).
    """
    try:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP
    except ImportError as exc:
        raise ImportError("kiss_icp_poses needs kiss-icp: pip install kiss-icp") from exc

    if max_range is None:
        max_range = float(sensor.max_range) if sensor is not None else 100.0
    if not max_range > min_range >= 0:
        raise ValueError(f"need max_range > min_range >= 0, got {max_range} and {min_range}")
    if voxel_size is None:
        voxel_size = max_range / 100.0
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    config = KISSConfig()
    config.data.max_range = float(max_range)
    config.data.min_range = float(min_range)
    config.data.deskew = False  # see deskew above
    config.mapping.voxel_size = float(voxel_size)
    config.mapping.max_points_per_voxel = int(max_points_per_voxel)
    config.adaptive_threshold.initial_threshold = float(initial_threshold)
    config.adaptive_threshold.min_motion_th = float(min_motion_th)
    config.registration.max_num_iterations = int(max_iterations)
    config.registration.max_num_threads = int(num_threads)
    odometry = KissICP(config)
    start = np.eye(4) if initial_pose is None else orthonormalize(initial_pose)
    poses = []
    no_times = np.zeros(0, dtype=np.float64)
    for i, item in enumerate(scans):
        pts = _scan_points(item, i)
        times = no_times
        if deskew:
            times = azimuth_times(pts) if point_times is None else \
                np.ascontiguousarray(point_times[i], dtype=np.float64)
            if times.shape != (len(pts),):
                raise ValueError(f"scan {i}: point_times has shape {times.shape}, expected "
                                 f"({len(pts)},)")
            if not np.allclose(odometry.last_delta, np.eye(4)):  # first scans: no velocity
                pts = deskew_points(pts, times, odometry.last_delta)
        odometry.register_frame(pts, no_times)
        poses.append(start @ odometry.last_pose)
    if not poses:
        raise ValueError("kiss_icp_poses needs at least one scan")
    return np.stack(poses).astype(np.float64)


def _check_trajectory(poses: np.ndarray, name: str) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise ValueError(f"{name} must be (M, 4, 4) with M >= 1, got {poses.shape}")
    if not np.isfinite(poses).all():
        raise ValueError(f"{name} holds non-finite values")
    return poses


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle [deg] of (..., 3, 3) rotation matrices, exact for tiny angles too."""
    # the rotation vector's length, not arccos((tr R - 1) / 2): arccos near 1 turns one ulp
    # of the trace into ~1e-6 degrees
    return np.degrees(np.linalg.norm(rotvec_from_rotation(R), axis=-1))


def trajectory_drift(estimated: np.ndarray, ground_truth: np.ndarray) -> dict[str, float]:
    """How far an estimated trajectory drifts from ground truth.

    Both trajectories are first expressed relative to their own first pose (so the first
    poses coincide); no other alignment is made, which is what odometry drift means.

    Args:
        estimated, ground_truth: (M, 4, 4) sensor → world poses of the same scans.

    Returns:
        ``final_position_error_m``: distance between the last positions [m];
        ``position_rmse_m`` and ``max_position_error_m`` over all scans [m];
        ``path_length_m``: distance travelled along the ground truth [m];
        ``drift_percent``: final position error per metre travelled × 100 (NaN if the
        ground truth does not move);
        ``final_rotation_error_deg``, ``max_rotation_error_deg``: angle of ``R_estᵀ R_gt``;
        ``relative_translation_error_m``: mean error of the scan-to-scan translations [m]
        (0 for a single scan);
        ``num_poses``.
    """
    est = _check_trajectory(estimated, "estimated")
    gt = _check_trajectory(ground_truth, "ground_truth")
    if est.shape != gt.shape:
        raise ValueError(f"estimated {est.shape} and ground_truth {gt.shape} differ in length")
    est = np.linalg.inv(est[0])[None] @ est
    gt = np.linalg.inv(gt[0])[None] @ gt
    err = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    path = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
    rot = rotation_angle_deg(np.swapaxes(est[:, :3, :3], -1, -2) @ gt[:, :3, :3])
    if len(est) > 1:
        d_est = np.linalg.inv(est[:-1]) @ est[1:]
        d_gt = np.linalg.inv(gt[:-1]) @ gt[1:]
        rte = float(np.linalg.norm(d_est[:, :3, 3] - d_gt[:, :3, 3], axis=1).mean())
    else:
        rte = 0.0
    return {
        "num_poses": float(len(est)),
        "final_position_error_m": float(err[-1]),
        "position_rmse_m": float(np.sqrt(np.mean(err ** 2))),
        "max_position_error_m": float(err.max()),
        "path_length_m": path,
        "drift_percent": float(100.0 * err[-1] / path) if path > 0 else float("nan"),
        "final_rotation_error_deg": float(rot[-1]),
        "max_rotation_error_deg": float(rot.max()),
        "relative_translation_error_m": rte,
    }
