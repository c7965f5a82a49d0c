"""Rigid transforms: poses, quaternions and rotation checks, on scipy's ``Rotation``.

Every rotation conversion of dynmap goes through here, so there is one quaternion
convention per call site and one implementation. Conventions:

* poses are (4, 4) float64 homogeneous transforms, ``sensor → world`` unless named otherwise;
* quaternions are ``x y z w`` (ROS, scipy) unless ``scalar_first`` (``w x y z``, the PCD
  ``VIEWPOINT``); conversions to quaternions return ``w ≥ 0``;
* a *rigid* rotation block is orthonormal with determinant +1, to a tolerance.

Pure: arrays in, arrays out. scipy is imported inside the functions that need it, so
importing this module (e.g. from the mapping kernels' pose check) stays cheap.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "matrix_to_quat",
    "orthonormalize",
    "pose_from_viewpoint",
    "quat_to_matrix",
    "rigid",
    "rotation_error",
    "rotation_from_euler",
    "rotation_from_rotvec",
    "rotvec_from_rotation",
    "slerp",
    "viewpoint_from_pose",
]


def _rotation():
    from scipy.spatial.transform import Rotation

    return Rotation


def _xyzw(q: np.ndarray, scalar_first: bool) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1) if scalar_first else q


def quat_to_matrix(q: np.ndarray, scalar_first: bool = False) -> np.ndarray:
    """(…, 4) quaternions (any length, normalised here) → (…, 3, 3) float64 rotations.

    ``scalar_first``: the quaternions are ``w x y z`` instead of ``x y z w``.
    """
    q = _xyzw(q, scalar_first)
    mats = _rotation().from_quat(q.reshape(-1, 4)).as_matrix()
    return mats.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R: np.ndarray, scalar_first: bool = False) -> np.ndarray:
    """(…, 3, 3) rotations → (…, 4) float64 unit quaternions with w ≥ 0 (``x y z w``, or
    ``w x y z`` with ``scalar_first``)."""
    R = np.asarray(R, dtype=np.float64)
    q = _rotation().from_matrix(R.reshape(-1, 3, 3)).as_quat().reshape(R.shape[:-2] + (4,))
    q = np.where(q[..., 3:4] < 0, -q, q)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1) if scalar_first else q


def slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Spherical interpolation, the short way round, of (M, 4) quaternions ``x y z w`` at
    fractions (M,) in [0, 1] (0 gives ``q0``, 1 gives ``q1``); (M, 4) unit quaternions.

    Pairwise, as scipy's ``Slerp`` interpolates between two neighbouring key rotations:
    ``q0 · exp(s · log(q0⁻¹ q1))``."""
    rot = _rotation()
    r0 = rot.from_quat(np.asarray(q0, dtype=np.float64).reshape(-1, 4))
    r1 = rot.from_quat(np.asarray(q1, dtype=np.float64).reshape(-1, 4))
    step = (r0.inv() * r1).as_rotvec()  # angle in [0, π]: the short way
    s = np.asarray(s, dtype=np.float64).reshape(-1, 1)
    return (r0 * rot.from_rotvec(step * s)).as_quat()


def rigid(t: np.ndarray, q: np.ndarray, scalar_first: bool = False) -> np.ndarray:
    """(…, 4, 4) float64 transforms from (…, 3) translations and (…, 4) quaternions."""
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(t.shape[:-1] + (4, 4))
    T[..., :3, :3] = quat_to_matrix(q, scalar_first)
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def rotation_from_euler(rx: float, ry: float, rz: float) -> np.ndarray:
    """(3, 3) float64 ``Rz(rz) · Ry(ry) · Rx(rx)`` (angles [rad] about the fixed x, y, z axes,
    applied in that order; scipy's ``from_euler("ZYX", [rz, ry, rx])``).

    Composed from the three elementary rotations rather than through scipy's quaternions,
    whose last bits differ: the simulator's calibration is built with it, and the same seed
    must keep giving the same bytes."""
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), \
        np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def rotation_from_rotvec(w: np.ndarray) -> np.ndarray:
    """(…, 3, 3) float64 rotations of (…, 3) rotation vectors (axis · angle [rad])."""
    w = np.asarray(w, dtype=np.float64)
    return _rotation().from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(w.shape[:-1] + (3, 3))


def rotvec_from_rotation(R: np.ndarray) -> np.ndarray:
    """(…, 3) float64 rotation vectors (angle in [0, π]) of (…, 3, 3) rotations."""
    R = np.asarray(R, dtype=np.float64)
    return _rotation().from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def rotation_error(T: np.ndarray) -> tuple[float, float]:
    """How far the (3, 3) rotation block of ``T`` ((3, 3) or (4, 4)) is from a rotation:
    (max |R Rᵀ − I|, det R); a rotation gives (≈0, 1). NaN entries give NaN."""
    R = np.asarray(T, dtype=np.float64)[:3, :3]
    return float(np.abs(R @ R.T - np.eye(3)).max()), float(np.linalg.det(R))


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """(…, 4, 4) rigid transforms with the rotation block projected onto SO(3) (SVD).
    KISS-ICP (Sophus) rejects rotations that are orthogonal only to file precision."""
    T = np.array(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[..., :3, :3])
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, 2] *= d[..., None]
    T[..., :3, :3] = U @ Vt
    return T


def pose_from_viewpoint(vp: np.ndarray) -> np.ndarray:
    """(4, 4) float64 pose from a PCD ``VIEWPOINT`` ``tx ty tz qw qx qy qz``."""
    vp = np.asarray(vp, dtype=np.float64)
    return rigid(vp[:3], vp[3:], scalar_first=True)


def viewpoint_from_pose(T: np.ndarray) -> np.ndarray:
    """(7,) ``tx ty tz qw qx qy qz`` (w ≥ 0) from a (4, 4) rigid pose."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[:3, 3], matrix_to_quat(T[:3, :3], scalar_first=True)])
