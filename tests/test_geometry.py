"""Rigid-transform helpers against scipy and against the plain formulas they replaced."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from dynmap.geometry import (
    matrix_to_quat,
    orthonormalize,
    pose_from_viewpoint,
    quat_to_matrix,
    rigid,
    rotation_error,
    rotation_from_euler,
    rotation_from_rotvec,
    rotvec_from_rotation,
    slerp,
    viewpoint_from_pose,
)


def test_quaternions_and_slerp_match_scipy():
    rng = np.random.default_rng(1)
    R = Rotation.random(50, random_state=rng)
    np.testing.assert_allclose(quat_to_matrix(R.as_quat()), R.as_matrix(), atol=1e-12)
    q = matrix_to_quat(R.as_matrix())
    assert (q[:, 3] >= 0).all()
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), R.as_matrix(), atol=1e-12)
    R2 = Rotation.random(50, random_state=rng)
    s = rng.random(50)
    s[:3] = [0.0, 1.0, 0.5]
    out = slerp(R.as_quat(), R2.as_quat(), s)
    for i in range(50):
        ref = Slerp([0, 1], Rotation.concatenate([R[i], R2[i]]))(s[i])
        np.testing.assert_allclose(quat_to_matrix(out[i]), ref.as_matrix(), atol=1e-9)
    same = slerp(R.as_quat()[:1], R.as_quat()[:1], np.array([0.3]))  # zero angle
    np.testing.assert_allclose(quat_to_matrix(same[0]), R[0].as_matrix(), atol=1e-12)


def _plain_quat_matrix(x, y, z, w):
    """The textbook matrix of a unit quaternion."""
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_scalar_first_quaternions_and_viewpoints():
    rng = np.random.default_rng(2)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        np.testing.assert_allclose(quat_to_matrix(q), _plain_quat_matrix(*q), atol=1e-12)
        wxyz = np.r_[q[3], q[:3]]
        np.testing.assert_allclose(quat_to_matrix(wxyz, scalar_first=True),
                                   _plain_quat_matrix(*q), atol=1e-12)
        back = matrix_to_quat(_plain_quat_matrix(*q), scalar_first=True)
        assert back[0] >= 0
        np.testing.assert_allclose(np.abs(back @ wxyz), 1.0, atol=1e-12)  # ±q: one rotation
        t = rng.normal(size=3)
        T = rigid(t, q)
        np.testing.assert_allclose(T[:3, 3], t)
        np.testing.assert_allclose(T[3], [0, 0, 0, 1])
        vp = viewpoint_from_pose(T)
        np.testing.assert_allclose(pose_from_viewpoint(vp), T, atol=1e-12)


def test_euler_and_rotation_vectors_match_the_plain_formulas():
    rng = np.random.default_rng(3)
    for rx, ry, rz in rng.uniform(-math.pi, math.pi, (10, 3)):
        cx, sx, cy, sy, cz, sz = (math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry),
                                  math.cos(rz), math.sin(rz))
        Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
        Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
        np.testing.assert_allclose(rotation_from_euler(rx, ry, rz), Rz @ Ry @ Rx, atol=1e-12)
        ref = Rotation.from_euler("ZYX", [rz, ry, rx]).as_matrix()
        np.testing.assert_allclose(rotation_from_euler(rx, ry, rz), ref, atol=1e-12)
    for w in rng.normal(0, 1, (10, 3)):
        theta = np.linalg.norm(w)
        k = w / theta
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        rodrigues = np.eye(3) + math.sin(theta) * K + (1 - math.cos(theta)) * K @ K
        np.testing.assert_allclose(rotation_from_rotvec(w), rodrigues, atol=1e-12)
        if theta < math.pi:
            np.testing.assert_allclose(rotvec_from_rotation(rodrigues), w, atol=1e-9)
    np.testing.assert_array_equal(rotation_from_rotvec(np.zeros(3)), np.eye(3))


def test_rotation_error_and_orthonormalize():
    R = Rotation.random(random_state=4).as_matrix()
    err, det = rotation_error(R)
    assert err < 1e-12 and abs(det - 1) < 1e-12
    mirror = R @ np.diag([1.0, 1.0, -1.0])
    assert rotation_error(mirror)[1] < 0
    noisy = np.eye(4)
    noisy[:3, :3] = R + 1e-4 * np.random.default_rng(5).normal(size=(3, 3))
    assert rotation_error(noisy)[0] > 1e-5
    fixed = orthonormalize(noisy)
    assert rotation_error(fixed)[0] < 1e-12 and abs(rotation_error(fixed)[1] - 1) < 1e-12
    np.testing.assert_allclose(fixed[:3, :3], R, atol=1e-3)
