"""LiDAR odometry: deskewing and SE(3) maths against scipy's matrix exponential, drift
figures against hand-made trajectories, KISS-ICP on a ray-cast box world with known poses
(skewed sweeps included), and on the real SemanticKITTI sample (skipped without it)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from dynmap.io.readers import open_dataset
from dynmap.odometry import (
    azimuth_times,
    deskew_points,
    kiss_icp_poses,
    orthonormalize,
    rotation_angle_deg,
    se3_log,
    trajectory_drift,
)
from dynmap.sensors import HDL32E

pytest.importorskip("kiss_icp")

# ----------------------------------------------------------------------------- SE(3)


def twist_matrix(xi: np.ndarray) -> np.ndarray:
    v, w = xi[:3], xi[3:]
    M = np.zeros((4, 4))
    M[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    M[:3, 3] = v
    return M


def rigid(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


DELTAS = [
    rigid([0, 0, 0.05], [1.0, 0.1, 0.0]),
    rigid([0.3, -0.2, 0.9], [-2.0, 0.5, 1.0]),
    rigid([0, 0, 0], [0.8, 0, 0]),  # pure translation
    rigid([1e-10, 0, 0], [0.0, 0.0, 0.0]),  # (nearly) identity
    rigid([0, 0, 3.0], [0.1, 0.2, 0.3]),  # close to half a turn
]


@pytest.mark.parametrize("delta", DELTAS, ids=range(len(DELTAS)))
def test_se3_log_inverts_expm(delta):
    np.testing.assert_allclose(expm(twist_matrix(se3_log(delta))), delta, atol=1e-9)


@pytest.mark.parametrize("delta", DELTAS, ids=range(len(DELTAS)))
def test_deskew_matches_per_point_expm(delta):
    rng = np.random.default_rng(0)
    pts = rng.normal(scale=20, size=(40, 3))
    times = np.r_[0.0, 0.5, 1.0, rng.random(37)]
    xi = twist_matrix(se3_log(delta))
    for reference in (0.5, 1.0):
        out = deskew_points(pts, times, delta, reference)
        for p, t, q in zip(pts, times, out, strict=True):
            T = expm((t - reference) * xi)
            np.testing.assert_allclose(q, T[:3, :3] @ p + T[:3, 3], atol=1e-9)
    # the point measured at the reference time does not move
    np.testing.assert_allclose(deskew_points(pts[:1], [0.5], delta), pts[:1], atol=1e-12)


def test_azimuth_times_follow_the_range_image_columns():
    az = np.radians([179.9, 90.0, 0.0, -90.0, -179.9])
    pts = np.stack([np.cos(az), np.sin(az), np.zeros(5)], 1)
    np.testing.assert_allclose(azimuth_times(pts), [0.0, 0.25, 0.5, 0.75, 1.0], atol=1e-3)
    t = azimuth_times(np.random.default_rng(1).normal(size=(1000, 3)))
    assert t.min() >= 0 and t.max() < 1
    assert azimuth_times(np.array([[-1.0, 0.0, 0.0]]))[0] < 1.0  # exactly behind: wraps in


def test_orthonormalize():
    rng = np.random.default_rng(2)
    T = rigid(rng.normal(size=3), rng.normal(size=3))
    noisy = T + np.pad(rng.normal(scale=1e-6, size=(3, 3)), ((0, 1), (0, 1)))
    out = orthonormalize(noisy)
    R = out[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(out, T, atol=1e-5)
    np.testing.assert_array_equal(out[:3, 3], noisy[:3, 3])


# ----------------------------------------------------------------------------- drift


def test_drift_of_identical_and_offset_trajectories():
    gt = np.stack([rigid([0, 0, 0.02 * i], [i, 0.1 * i, 0]) for i in range(10)])
    d = trajectory_drift(gt, gt)
    assert d["final_position_error_m"] == 0 and d["max_rotation_error_deg"] == pytest.approx(0)
    assert d["num_poses"] == 10
    assert d["path_length_m"] == pytest.approx(9 * np.hypot(1, 0.1))
    # another world frame for the estimate: drift is measured after aligning first poses
    other = rigid([0.1, 0.2, 1.0], [5, -3, 2])[None] @ gt
    d2 = trajectory_drift(other, gt)
    assert d2["final_position_error_m"] == pytest.approx(0, abs=1e-9)
    assert d2["max_rotation_error_deg"] == pytest.approx(0, abs=1e-6)


def test_rotation_angle_of_tiny_known_rotations():
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(50, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-12, 1e-9, 1e-7, 1e-5], rng.uniform(0, np.pi, 45)])
    R = Rotation.from_rotvec(axes * angles[:, None]).as_matrix()
    got = np.radians(rotation_angle_deg(R))
    # a rotation matrix holds its angle to about 1e-16 absolute: the error is rounding only
    np.testing.assert_allclose(got, angles, rtol=1e-9, atol=1e-14)
    assert rotation_angle_deg(np.eye(3)) == 0.0
    assert rotation_angle_deg(np.diag([1.0, -1.0, -1.0])) == pytest.approx(180.0)


def test_drift_of_a_short_and_turned_estimate():
    gt = np.stack([rigid([0, 0, 0], [i, 0, 0]) for i in range(11)])  # 10 m straight
    est = gt.copy()
    est[:, :3, 3] *= 0.9  # 10 % short
    est[-1, :3, :3] = Rotation.from_euler("z", 2, degrees=True).as_matrix()
    d = trajectory_drift(est, gt)
    assert d["final_position_error_m"] == pytest.approx(1.0)
    assert d["drift_percent"] == pytest.approx(10.0)
    errs = 0.1 * np.arange(11)
    assert d["position_rmse_m"] == pytest.approx(np.sqrt(np.mean(errs ** 2)))
    assert d["max_position_error_m"] == pytest.approx(1.0)
    assert d["final_rotation_error_deg"] == pytest.approx(2.0)
    assert d["relative_translation_error_m"] == pytest.approx(0.1, rel=0.05)
    still = trajectory_drift(gt[:1], gt[:1])
    assert still["relative_translation_error_m"] == 0 and np.isnan(still["drift_percent"])
    with pytest.raises(ValueError, match="differ in length"):
        trajectory_drift(gt[:3], gt)
    with pytest.raises(ValueError, match=r"\(M, 4, 4\)"):
        trajectory_drift(np.eye(4), np.eye(4))


# ----------------------------------------------------------------------------- synthetic


def box_world(n: int = 60, seed: int = 0) -> np.ndarray:
    """(n, 6) axis-aligned boxes xmin xmax ymin ymax zmin zmax [m] beside a 12 m wide road
    along x: blocks, kiosks and posts of 1–8 m footprint and 1.5–10 m height."""
    rng = np.random.default_rng(seed)
    boxes = []
    while len(boxes) < n:
        cx, cy = rng.uniform(-40, 60), rng.uniform(-35, 35)
        if abs(cy) < 6:
            continue
        sx, sy, h = rng.uniform(1, 8), rng.uniform(1, 8), rng.uniform(1.5, 10)
        boxes.append((cx - sx / 2, cx + sx / 2, cy - sy / 2, cy + sy / 2, -1.73, h))
    return np.array(boxes)


def cast_boxes(origins: np.ndarray, dirs: np.ndarray, boxes: np.ndarray,
               max_range: float = 80.0) -> np.ndarray:
    """Range along each ray to the nearest box (slab test), NaN where nothing is hit."""
    inv = (1.0 / np.where(np.abs(dirs) < 1e-12, 1e-12, dirs)).astype(np.float32)
    o = origins.astype(np.float32)[:, None, :]
    lo = (boxes[:, [0, 2, 4]].astype(np.float32)[None] - o) * inv[:, None, :]
    hi = (boxes[:, [1, 3, 5]].astype(np.float32)[None] - o) * inv[:, None, :]
    near = np.minimum(lo, hi).max(-1)
    far = np.maximum(lo, hi).min(-1)
    t = np.where((far >= near) & (near > 0), near, np.inf).min(1).astype(np.float64)
    return np.where(t <= max_range, t, np.nan)


def path_pose(s: float, speed: float, curvature: float = 0.03, ramp: float = 3.0) -> np.ndarray:
    """Sensor pose (world frame, origin at 0) after ``s`` sweeps: starts from rest,
    accelerates for ``ramp`` sweeps to ``speed`` [m / sweep] along an arc of ``curvature``."""
    s = max(s, 0.0)
    a = speed / ramp
    d = 0.5 * a * s * s if s < ramp else 0.5 * a * ramp * ramp + speed * (s - ramp)
    yaw = curvature * d
    c, si = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -si], [si, c]]
    T[:2, 3] = [si / curvature, (1 - c) / curvature]
    return T


def sweep(i: int, boxes: np.ndarray, speed: float, skew: bool, n_az: int = 512) -> np.ndarray:
    """HDL-32E sweep ``i`` as measured: each point in the sensor frame of its own instant.
    With ``skew`` the sensor moves during the sweep (clockwise from the back, as
    :func:`azimuth_times`), else the whole sweep is taken at the sweep's middle."""
    el = np.radians(HDL32E.elevations_deg)
    az = (np.arange(n_az) + 0.5) / n_az * 2 * np.pi - np.pi
    E, A = (g.ravel() for g in np.meshgrid(el, az, indexing="ij"))
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], 1)
    tau = (np.pi - A) / (2 * np.pi) if skew else np.full(len(A), 0.5)
    uniq, inverse = np.unique(tau, return_inverse=True)
    T = np.stack([path_pose(i + t - 0.5, speed) for t in uniq])[inverse]
    r = cast_boxes(T[:, :3, 3], np.einsum("nij,nj->ni", T[:, :3, :3], d), boxes)
    ok = np.isfinite(r)
    return (d[ok] * r[ok, None]).astype(np.float32)


@pytest.fixture(scope="module")
def box_sequences():
    boxes = box_world()
    n = 14
    steady = [sweep(i, boxes, 1.0, skew=False) for i in range(n)]
    skewed = [sweep(i, boxes, 2.0, skew=True) for i in range(n)]
    gt_steady = np.stack([path_pose(i, 1.0) for i in range(n)])
    gt_skewed = np.stack([path_pose(i, 2.0) for i in range(n)])
    return steady, gt_steady, skewed, gt_skewed


def test_kiss_icp_follows_a_known_trajectory(box_sequences):
    scans, gt, _, _ = box_sequences
    est = kiss_icp_poses(scans, max_range=60.0, num_threads=1)
    assert est.shape == (len(scans), 4, 4) and est.dtype == np.float64
    np.testing.assert_allclose(est[0], np.eye(4))
    d = trajectory_drift(est, gt)
    assert d["path_length_m"] == pytest.approx(11.5, abs=0.01)  # 1.5 m ramp + 10 sweeps
    # measured: 0.10 m, 1.1 deg; inverted or transposed poses would be metres off
    assert d["final_position_error_m"] < 0.5
    assert d["final_rotation_error_deg"] < 2.5
    assert d["relative_translation_error_m"] < 0.05
    # the first pose may be given: everything is then expressed from it
    start = rigid([0, 0, 0.4], [10.0, -5.0, 1.73])
    moved = kiss_icp_poses(scans, max_range=60.0, num_threads=1, initial_pose=start)
    np.testing.assert_allclose(moved, start[None] @ est, atol=1e-9)


def test_deskew_helps_on_skewed_sweeps(box_sequences):
    _, _, scans, gt = box_sequences
    raw = trajectory_drift(kiss_icp_poses(scans, max_range=60.0, num_threads=1), gt)
    fixed = trajectory_drift(kiss_icp_poses(scans, max_range=60.0, num_threads=1, deskew=True),
                             gt)
    # measured: 0.57 -> 0.36 m final, 0.042 -> 0.028 m per sweep
    assert fixed["final_position_error_m"] < raw["final_position_error_m"]
    assert fixed["relative_translation_error_m"] < raw["relative_translation_error_m"]
    assert fixed["final_position_error_m"] < 0.5
    # given per-point times are used as given: the azimuth times reproduce the default
    times = [azimuth_times(s) for s in scans]
    same = kiss_icp_poses(scans, max_range=60.0, num_threads=1, deskew=True, point_times=times)
    np.testing.assert_allclose(trajectory_drift(same, gt)["final_position_error_m"],
                               fixed["final_position_error_m"], rtol=1e-6)


def test_kiss_icp_rejects_bad_input():
    with pytest.raises(ValueError, match="at least one scan"):
        kiss_icp_poses([])
    bad = np.zeros((10, 3))
    bad[3] = np.nan
    with pytest.raises(ValueError, match="scan 0: points must be finite"):
        kiss_icp_poses([bad])
    with pytest.raises(ValueError, match=r"must be \(N, 3\)"):
        kiss_icp_poses([np.zeros((10, 2))])
    with pytest.raises(ValueError, match="max_range > min_range"):
        kiss_icp_poses([np.ones((10, 3))], max_range=1.0, min_range=2.0)
    with pytest.raises(ValueError, match="point_times has shape"):
        kiss_icp_poses([np.ones((10, 3))], deskew=True, point_times=[np.zeros(3)])


# ----------------------------------------------------------------------------- real data


def pole_centroids(frame) -> np.ndarray:
    """(K, 2) xy centroids of thin vertical clusters (poles, trunks, signs) of a labelled
    scan: viewpoint-independent landmarks to check poses without trusting any pose source."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    p = frame.points[np.isin(frame.labels, (71, 80, 81))].astype(np.float64)
    pairs = cKDTree(p[:, :2]).query_pairs(0.3, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(p),) * 2)
    n, lab = connected_components(graph, directed=False)
    out = []
    for k in range(n):
        q = p[lab == k]
        if len(q) >= 15 and np.ptp(q[:, 2]) > 1.0 and np.ptp(q[:, :2], axis=0).max() < 0.6:
            out.append(q[:, :2].mean(0))
    return np.array(out)


@pytest.mark.realdata
def test_kiss_icp_on_the_real_sequence(semantickitti_seq):
    ds = open_dataset(semantickitti_seq, "semantickitti")
    frames = list(ds)
    est = kiss_icp_poses(frames, sensor=ds.sensor, max_range=100.0)
    d = trajectory_drift(est, ds.poses)
    # measured: 1.17 m after 12.9 m (9 %), 1.6 deg; KITTI's ground truth is part of it (the
    # poles below agree with KISS-ICP and miss by 0.35 m under the ground truth at scan 2)
    assert d["path_length_m"] == pytest.approx(12.9, abs=0.2)
    assert d["final_position_error_m"] < 1.6
    assert d["final_rotation_error_deg"] < 2.5
    assert d["relative_translation_error_m"] < 0.15
    # landmarks: poles of scan 2 moved by the estimated motion land on those of scan 0
    c0, c2 = pole_centroids(frames[0]), pole_centroids(frames[2])
    rel = np.linalg.inv(est[0]) @ est[2]
    moved = c2 @ rel[:2, :2].T + rel[:2, 3]
    dist, _ = cKDTree(c0).query(moved)
    assert (dist < 0.5).sum() >= 4
    assert np.median(dist[dist < 0.5]) < 0.2
