"""The simulated world: static primitives, painted ground, movable actors and the ego motion.

Frames: the *scene frame* is metric, z up, ground at z = 0 (the frame scene builders use).
Actor boxes are ``(cx, cy, cz, l/2, w/2, h/2, cos yaw, sin yaw)`` rows, i.e. BOX primitive
parameters, in the scene frame. An actor counts as *moving* at time t when its speed exceeds
:data:`MOVING_SPEED`; its points then carry the SemanticKITTI moving-* class.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from dynmap.classes import SEMANTICKITTI_MOVING_OF
from dynmap.sim.materials import material_table
from dynmap.sim.objects import ObjectModel
from dynmap.sim.shapes import (
    CYLINDER,
    TRIANGLE,
    GroundPatch,
    PrimitiveSet,
    ground_properties,
    ground_texture,
)
from dynmap.sim.trajectory import Motion, Stationary, pose_matrix

#: Speed [m/s] above which an actor is labelled moving.
MOVING_SPEED = 0.1
#: Footprint of the ego vehicle around the sensor (length, width) [m], for collision checks.
EGO_FOOTPRINT = (4.6, 1.9)

#: Roles an actor can play (used for pictures and the summary).
ROLES = ("parked", "standing", "moving", "parks", "leaves", "stops")


@dataclass(frozen=True, eq=False)
class Actor:
    """A movable object with its shape and motion.

    Attributes:
        instance: instance id (>= 1), unique in the world.
        model: its shape.
        motion: its ground-plane motion.
        role: one of :data:`ROLES` (``parked``/``standing`` never move; ``parks`` drives
            and stops, ``leaves`` starts moving, ``stops`` walks then stands).
        z: height of the surface it stands on [m] (0.13 on a raised sidewalk).
        name: human-readable label.
    """

    instance: int
    model: ObjectModel
    motion: Motion
    role: str
    z: float = 0.0
    name: str = ""
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def state(self, t: float) -> tuple[float, float, float, float]:
        """(x, y, yaw, speed) at time ``t`` [s]."""
        x, y, yaw = self.motion.pose(t)
        return float(x), float(y), float(yaw), float(self.motion.speed(t))

    def is_moving(self, t: float) -> bool:
        return float(self.motion.speed(t)) > MOVING_SPEED

    def box(self, t: float) -> np.ndarray:
        """(8,) BOX parameters of the bounding box at time ``t``, scene frame."""
        x, y, yaw = (float(v) for v in self.motion.pose(t))
        ln, w, h = self.model.size
        return np.array([x, y, self.z + h / 2, ln / 2, w / 2, h / 2, math.cos(yaw),
                         math.sin(yaw)])

    def parts_at(self, t: float, actor_index: int) -> PrimitiveSet:
        """The actor's primitives placed in the scene at time ``t`` (kept for objects that
        neither move nor change shape: most of a scene's cars)."""
        rigid = isinstance(self.motion, Stationary) and not self.model.animated
        key = ("placed", actor_index)
        if rigid and key in self._cache:
            return self._cache[key]
        x, y, yaw = (float(v) for v in self.motion.pose(t))
        phase = 0.0
        if self.model.animated:
            phase = 2.0 * math.pi * float(self.motion.distance(t)) / self.model.stride
        parts = self.model.shape(phase).with_labels(inst=self.instance, actor=actor_index)
        placed = parts.transformed(x, y, yaw, self.z)
        if rigid:
            self._cache[key] = placed
        return placed


@dataclass(frozen=True, eq=False)
class World:
    """Everything a scan is simulated from.

    Attributes:
        name: scene name.
        static: the static world's primitives (actor -1).
        ground: painted ground patches, later ones on top.
        ground_default: the ground's class/material outside every patch.
        actors: movable objects.
        ego: the sensor's motion (x, y, yaw of the LiDAR; its height is the sensor's
            mount height).
        duration: recording length [s].
        raised: (K, 5) raised ground areas ``x0, y0, x1, y1, height`` (sidewalks) [m].
        texture_seed: seed of the ground's reflectivity texture (stains, wear).
    """

    name: str
    static: PrimitiveSet
    ground: tuple[GroundPatch, ...]
    ground_default: GroundPatch
    actors: tuple[Actor, ...]
    ego: Motion
    duration: float
    raised: np.ndarray
    texture_seed: int = 0
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        ids = [a.instance for a in self.actors]
        if len(set(ids)) != len(ids) or (ids and min(ids) < 1):
            raise ValueError("actor instance ids must be unique and >= 1")

    def primitives_at(self, t: float) -> PrimitiveSet:
        """Static world plus every actor placed at time ``t`` (``actor`` = the actor's
        position in :attr:`actors`): the static world and the actors that never move or
        change shape first (assembled once), then the others."""
        rigid = [isinstance(a.motion, Stationary) and not a.model.animated
                 for a in self.actors]
        if "fixed" not in self._cache:
            self._cache["fixed"] = PrimitiveSet.concat(
                [self.static] + [a.parts_at(0.0, k) for k, a in enumerate(self.actors)
                                 if rigid[k]])
        return PrimitiveSet.concat([self._cache["fixed"]] + [
            a.parts_at(t, k) for k, a in enumerate(self.actors) if not rigid[k]])

    def boxes_at(self, t: float) -> np.ndarray:
        """(A, 8) float64 actor bounding boxes (BOX parameters) at time ``t``, scene frame."""
        if not self.actors:
            return np.zeros((0, 8))
        return np.stack([a.box(t) for a in self.actors])

    def moving_at(self, t: float) -> np.ndarray:
        """(A,) bool, which actors move at time ``t``."""
        return np.array([a.is_moving(t) for a in self.actors], dtype=bool)

    def sensor_pose(self, t: float, mount_height: float) -> np.ndarray:
        """(4, 4) float64 LiDAR-to-scene transform at time ``t``."""
        x, y, yaw = (float(v) for v in self.ego.pose(t))
        return pose_matrix(x, y, mount_height, yaw)

    def ground_labels(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Class, material, reflectivity of the ground plane at (N, 2) scene points (the
        reflectivity with the surface's texture, see :func:`ground_texture`)."""
        sem, mat, rho = ground_properties(self.ground, xy, self.ground_default)
        amp = material_table()["texture"][mat]
        if (amp > 0).any():
            rho = np.clip(rho * (1.0 + amp * ground_texture(xy, self.texture_seed)), 0.01,
                          1.0).astype(np.float32)
        return sem, mat, rho

    def surface_properties(self, hit: np.ndarray, prims: PrimitiveSet, moving: np.ndarray,
                           hit_xy: np.ndarray) -> tuple[np.ndarray, ...]:
        """What each ray hit: SemanticKITTI class, instance, material and reflectivity.

        Args:
            hit: (N,) primitive index or -2 (ground); no -1 entries.
            prims: the primitives the hits index into.
            moving: (A,) bool moving flags of the actors at this time.
            hit_xy: (N, 2) scene xy of the hits (used for ground hits).

        Returns:
            (N,) uint16 class (moving-* ids for moving actors), (N,) uint16 instance,
            (N,) int64 material, (N,) float64 reflectivity.
        """
        n = len(hit)
        sem = np.zeros(n, dtype=np.uint16)
        inst = np.zeros(n, dtype=np.uint16)
        mat = np.zeros(n, dtype=np.int64)
        rho = np.zeros(n, dtype=np.float64)
        on_prim = hit >= 0
        idx = hit[on_prim]
        sem[on_prim] = prims.sem[idx]
        inst[on_prim] = prims.inst[idx]
        mat[on_prim] = prims.material[idx]
        rho[on_prim] = prims.rho[idx]
        actor = prims.actor[idx]
        if len(moving):
            mov = np.zeros(len(idx), dtype=bool)
            mov[actor >= 0] = moving[actor[actor >= 0]]
            if mov.any():
                s = sem[on_prim]
                s[mov] = _MOVING_LUT[s[mov]]
                sem[on_prim] = s
        ground = hit == -2
        if ground.any():
            gs, gm, gr = self.ground_labels(hit_xy[ground])
            sem[ground], mat[ground], rho[ground] = gs, gm, gr
        return sem, inst, mat, rho


_MOVING_LUT = np.arange(1 << 16, dtype=np.uint16)
for _k, _v in SEMANTICKITTI_MOVING_OF.items():
    _MOVING_LUT[_k] = _v


# ----------------------------------------------------------------------------- overlap tests


def _corners_many(boxes: np.ndarray, grow: float) -> np.ndarray:
    """(K, 4, 2) footprint corners of (K, 8) BOX rows grown by ``grow`` on every side."""
    hx, hy = boxes[:, 3] + grow, boxes[:, 4] + grow
    c, s = boxes[:, 6], boxes[:, 7]
    u = np.stack([c * hx, s * hx], axis=1)
    v = np.stack([-s * hy, c * hy], axis=1)
    ctr = boxes[:, :2]
    return np.stack([ctr + u + v, ctr - u + v, ctr - u - v, ctr + u - v], axis=1)


def footprints_overlap_many(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(K,) bool: whether footprints of BOX rows ``a[k]`` (grown by ``margin`` on every side,
    so the two must stay ``margin`` apart) and ``b[k]`` overlap (separating-axis test)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 8)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 8)
    ca, cb = _corners_many(a, margin), _corners_many(b, 0.0)
    sep = np.zeros(len(a), dtype=bool)
    for box in (a, b):
        c, s = box[:, 6], box[:, 7]
        for axis in (np.stack([c, s], 1), np.stack([-s, c], 1)):
            pa = np.einsum("kij,kj->ki", ca, axis)
            pb = np.einsum("kij,kj->ki", cb, axis)
            sep |= (pa.max(1) < pb.min(1)) | (pb.max(1) < pa.min(1))
    return ~sep


def boxes_overlap_3d_many(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(K,) bool: 3D overlap of BOX rows (footprint test plus the z intervals)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 8)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 8)
    z_ok = ((a[:, 2] - a[:, 5] - margin < b[:, 2] + b[:, 5])
            & (b[:, 2] - b[:, 5] < a[:, 2] + a[:, 5] + margin))
    out = np.zeros(len(a), dtype=bool)
    if z_ok.any():
        out[z_ok] = footprints_overlap_many(a[z_ok], b[z_ok], margin)
    return out


def footprints_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
    """Whether two BOX rows' footprints overlap once ``a`` is grown by ``margin``."""
    return bool(footprints_overlap_many(a, b, margin)[0])


def boxes_overlap_3d(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
    """Whether two BOX rows overlap in 3D once ``a`` is grown by ``margin``."""
    return bool(boxes_overlap_3d_many(a, b, margin)[0])


def primitive_boxes(prims: PrimitiveSet) -> np.ndarray:
    """(P, 8) conservative BOX rows around every primitive (yawed for boxes, ellipsoids and
    groups; axis-aligned for cylinders and triangles)."""
    out = prims.params[:, :8].copy()
    cyl = prims.kind == CYLINDER
    z0, z1, r = out[cyl, 2].copy(), out[cyl, 3].copy(), out[cyl, 4].copy()
    out[cyl, 2], out[cyl, 5] = (z0 + z1) / 2, (z1 - z0) / 2
    out[cyl, 3] = out[cyl, 4] = r
    out[cyl, 6], out[cyl, 7] = 1.0, 0.0
    tri = prims.kind == TRIANGLE
    if tri.any():
        xy, z = prims.xy_bounds()[tri], prims.z_bounds()[tri]
        out[tri, 0], out[tri, 1] = (xy[:, 0] + xy[:, 2]) / 2, (xy[:, 1] + xy[:, 3]) / 2
        out[tri, 2] = (z[:, 0] + z[:, 1]) / 2
        out[tri, 3], out[tri, 4] = (xy[:, 2] - xy[:, 0]) / 2, (xy[:, 3] - xy[:, 1]) / 2
        out[tri, 5] = (z[:, 1] - z[:, 0]) / 2
        out[tri, 6], out[tri, 7] = 1.0, 0.0
    return out


def static_conflicts(boxes: np.ndarray, z: float, sboxes: np.ndarray, sbounds: np.ndarray,
                     skip_below: np.ndarray | None = None, margin: float = 0.0) -> np.ndarray:
    """(T,) bool: which of the (T, 8) boxes of one object (standing at height ``z``) overlap a
    static primitive; primitives whose top is at or below ``z`` (the surface it stands on) are
    ignored when ``skip_below`` gives the primitives' tops."""
    r = np.hypot(boxes[:, 3], boxes[:, 4])[:, None] + margin
    near = ((sbounds[None, :, 0] <= boxes[:, None, 0] + r)
            & (sbounds[None, :, 2] >= boxes[:, None, 0] - r)
            & (sbounds[None, :, 1] <= boxes[:, None, 1] + r)
            & (sbounds[None, :, 3] >= boxes[:, None, 1] - r))
    if skip_below is not None:
        near &= (skip_below > z + 1e-6)[None, :]
    ti, pi = np.nonzero(near)
    hit = boxes_overlap_3d_many(boxes[ti], sboxes[pi], margin)
    out = np.zeros(len(boxes), dtype=bool)
    out[ti[hit]] = True
    return out


def find_overlaps(world: World, times: np.ndarray, margin: float = 0.0,
                  mount_height: float = 1.73) -> list[tuple[str, str, float]]:
    """Every (thing, thing, time) whose volumes overlap: actors against the static world
    (raised sidewalks they stand on excepted), against each other, and against the ego.

    A check for scene builders and tests: objects must not interpenetrate, or the boxes
    would no longer be exact labels.
    """
    found: list[tuple[str, str, float]] = []
    times = np.asarray(times, dtype=np.float64)
    solid = world.static.ungrouped()  # group boxes are not surfaces
    sboxes = primitive_boxes(solid)
    sbounds = solid.xy_bounds()
    tops = sboxes[:, 2] + sboxes[:, 5]
    ego_l, ego_w = EGO_FOOTPRINT
    ex, ey, eyaw = (np.asarray(v, dtype=np.float64) for v in world.ego.pose(times))
    ex, ey, eyaw = (np.broadcast_to(v, times.shape) for v in (ex, ey, eyaw))
    ego = np.stack([ex, ey, np.full(times.shape, mount_height / 2),
                    np.full(times.shape, ego_l / 2), np.full(times.shape, ego_w / 2),
                    np.full(times.shape, mount_height / 2), np.cos(eyaw), np.sin(eyaw)], 1)
    boxes = np.stack([np.stack([a.box(float(t)) for t in times]) for a in world.actors]) \
        if world.actors else np.zeros((0, len(times), 8))
    names = [a.name or f"actor {a.instance}" for a in world.actors]
    for k, a in enumerate(world.actors):
        for t in times[static_conflicts(boxes[k], a.z, sboxes, sbounds, tops, margin)]:
            found.append((names[k], "static world", float(t)))
        for t in times[footprints_overlap_many(boxes[k], ego, margin)]:
            found.append((names[k], "ego vehicle", float(t)))
        for j in range(k + 1, len(world.actors)):
            for t in times[boxes_overlap_3d_many(boxes[k], boxes[j], margin)]:
                found.append((names[k], names[j], float(t)))
    return found
