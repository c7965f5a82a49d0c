"""Geometric primitives of the simulated world, stored as flat arrays for the ray caster.

A :class:`PrimitiveSet` is a struct of arrays, one entry per primitive:

* ``kind`` (P,) int8: :data:`BOX`, :data:`CYLINDER`, :data:`ELLIPSOID`, :data:`TRIANGLE` or
  :data:`GROUP`.
* ``params`` (P, :data:`N_PARAMS`) float64, metres / unit yaw vector, meaning depends on
  ``kind`` (unused columns are 0):

  - BOX: ``cx, cy, cz, hx, hy, hz, cos(yaw), sin(yaw)`` (centre, half extents along the
    box's own x (length), y (width), z (height) axes, rotation about +z).
  - CYLINDER (vertical): ``cx, cy, z0, z1, radius``.
  - ELLIPSOID: ``cx, cy, cz, a, b, c, cos(yaw), sin(yaw)`` (semi-axes along its own x, y, z).
  - TRIANGLE (seen from both sides): ``v0x, v0y, v0z, e1x, e1y, e1z, e2x, e2y, e2z``, the
    corners ``v0``, ``v0 + e1``, ``v0 + e2``. Meshes (curved car bodies) are triangles.
  - GROUP: ``cx, cy, cz, hx, hy, hz, cos(yaw), sin(yaw), n``: a box around the next ``n``
    primitives (its *members*), which a ray is only tested against when it meets the box.
    A group is never hit itself. A member may be a group itself (its own members counted
    in ``n``), but no deeper: two levels, e.g. a car, and in it the patches of its body
    mesh and its wheels. This keeps objects of hundreds of parts (a car's mesh, a tree's
    leaf clusters) as cheap as one box for every ray that passes them by.

* ``sem`` (P,) uint16 SemanticKITTI class (the *static* id for movable objects; the moving
  id is chosen per scan from the object's motion), ``inst`` (P,) uint16 instance id (0 for
  stuff), ``material`` (P,) uint8 index into :data:`dynmap.sim.materials.MATERIALS`,
  ``rho`` (P,) float32 surface reflectivity in [0, 1], ``porosity`` (P,) float32 probability
  that a ray passes through the surface (foliage, chain-link fences), ``actor`` (P,) int32
  index of the moving/movable object that owns the primitive (-1 for the static world).

Frames: the world frame is metric, z up, the ground plane at z = 0. Object-local frames
(:mod:`dynmap.sim.objects`) have their origin at the object's bottom centre, x forward.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

BOX, CYLINDER, ELLIPSOID, TRIANGLE, GROUP = 0, 1, 2, 3, 4
KIND_NAMES = {BOX: "box", CYLINDER: "cylinder", ELLIPSOID: "ellipsoid", TRIANGLE: "triangle",
              GROUP: "group"}
#: Columns of ``PrimitiveSet.params``.
N_PARAMS = 12
#: Kinds whose columns 6, 7 hold a yaw vector (cos, sin).
_YAWED = (BOX, ELLIPSOID, GROUP)


@dataclass(frozen=True, eq=False)
class PrimitiveSet:
    """Struct of arrays describing P primitives (see the module docstring for the fields)."""

    kind: np.ndarray
    params: np.ndarray
    sem: np.ndarray
    inst: np.ndarray
    material: np.ndarray
    rho: np.ndarray
    porosity: np.ndarray
    actor: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.kind)
        if self.params.shape != (n, N_PARAMS):
            raise ValueError(f"params must be ({n}, {N_PARAMS}), got {self.params.shape}")
        for name in ("sem", "inst", "material", "rho", "porosity", "actor"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} has {len(getattr(self, name))} entries for {n} "
                                 "primitives")
        if n and (self.kind.min() < BOX or self.kind.max() > GROUP):
            raise ValueError(f"unknown primitive kind in {np.unique(self.kind).tolist()}")
        groups = np.nonzero(self.kind == GROUP)[0]
        if len(groups):
            m = self.params[groups, 8].astype(np.int64)
            bad = (m < 1) | (groups + m >= n)
            if bad.any():
                g = int(groups[bad][0])
                raise ValueError(f"group {g} must own 1 or more of the following primitives "
                                 f"(has {int(self.params[g, 8])} of {n - g - 1})")
            depth = _member_depth(n, groups, m)
            if (depth > 2).any() or (depth[groups] > 1).any():
                raise ValueError("groups nest at most two levels deep")

    def __len__(self) -> int:
        return len(self.kind)

    @staticmethod
    def empty() -> PrimitiveSet:
        return PrimitiveSet(np.zeros(0, np.int8), np.zeros((0, N_PARAMS)),
                            np.zeros(0, np.uint16), np.zeros(0, np.uint16),
                            np.zeros(0, np.uint8), np.zeros(0, np.float32),
                            np.zeros(0, np.float32), np.zeros(0, np.int32))

    @staticmethod
    def concat(sets: list[PrimitiveSet]) -> PrimitiveSet:
        sets = [s for s in sets if len(s)]
        if not sets:
            return PrimitiveSet.empty()
        return PrimitiveSet(*(np.concatenate([getattr(s, f) for s in sets])
                              for f in _FIELDS))

    def with_labels(self, *, sem: int | None = None, inst: int | None = None,
                    actor: int | None = None) -> PrimitiveSet:
        """Copy with every primitive's class, instance or actor index replaced."""
        def fill(old: np.ndarray, v: int | None) -> np.ndarray:
            return old.copy() if v is None else np.full_like(old, v)

        return PrimitiveSet(self.kind.copy(), self.params.copy(), fill(self.sem, sem),
                            fill(self.inst, inst), self.material.copy(), self.rho.copy(),
                            self.porosity.copy(), fill(self.actor, actor))

    def transformed(self, x: float, y: float, yaw: float, z: float = 0.0) -> PrimitiveSet:
        """Place an object-local set in the world: rotate by ``yaw`` about +z, then shift by
        (``x``, ``y``, ``z``)."""
        c, s = np.cos(yaw), np.sin(yaw)
        p = self.params.copy()

        def rot(i: int, j: int, mask: np.ndarray) -> None:
            a, b = p[mask, i].copy(), p[mask, j].copy()
            p[mask, i] = c * a - s * b
            p[mask, j] = s * a + c * b

        everything = np.ones(len(self), dtype=bool)
        rot(0, 1, everything)  # centres, axis points and first corners turn about the origin
        p[:, 0] += x
        p[:, 1] += y
        p[:, 2] += z
        cyl = self.kind == CYLINDER
        p[cyl, 3] += z  # a cylinder's top
        rot(6, 7, np.isin(self.kind, _YAWED))  # yaw vectors (cylinders are vertical)
        tri = self.kind == TRIANGLE
        rot(3, 4, tri)  # the triangles' edge vectors
        rot(6, 7, tri)
        return PrimitiveSet(self.kind, p, self.sem, self.inst, self.material, self.rho,
                            self.porosity, self.actor)

    def xy_bounds(self) -> np.ndarray:
        """(P, 4) float64 axis-aligned footprint ``xmin, ymin, xmax, ymax`` [m]."""
        p = self.params
        ex = np.zeros(len(self))
        ey = np.zeros(len(self))
        box = np.isin(self.kind, (BOX, GROUP))
        c, s = np.abs(p[:, 6]), np.abs(p[:, 7])
        ex[box] = c[box] * p[box, 3] + s[box] * p[box, 4]
        ey[box] = s[box] * p[box, 3] + c[box] * p[box, 4]
        cyl = self.kind == CYLINDER
        ex[cyl] = ey[cyl] = p[cyl, 4]
        ell = self.kind == ELLIPSOID
        ex[ell] = np.hypot(c[ell] * p[ell, 3], s[ell] * p[ell, 4])
        ey[ell] = np.hypot(s[ell] * p[ell, 3], c[ell] * p[ell, 4])
        out = np.stack([p[:, 0] - ex, p[:, 1] - ey, p[:, 0] + ex, p[:, 1] + ey], axis=1)
        tri = self.kind == TRIANGLE
        if tri.any():
            v = _corners(p[tri])
            out[tri] = np.column_stack([v[:, :, 0].min(1), v[:, :, 1].min(1),
                                        v[:, :, 0].max(1), v[:, :, 1].max(1)])
        return out

    def z_bounds(self) -> np.ndarray:
        """(P, 2) float64 ``zmin, zmax`` [m]."""
        p = self.params
        out = np.empty((len(self), 2))
        cyl = self.kind == CYLINDER
        out[cyl, 0], out[cyl, 1] = p[cyl, 2], p[cyl, 3]
        out[~cyl, 0] = p[~cyl, 2] - p[~cyl, 5]
        out[~cyl, 1] = p[~cyl, 2] + p[~cyl, 5]
        tri = self.kind == TRIANGLE
        if tri.any():
            v = _corners(p[tri])
            out[tri, 0], out[tri, 1] = v[:, :, 2].min(1), v[:, :, 2].max(1)
        return out

    def group_members(self) -> np.ndarray:
        """(P,) bool: which primitives belong to a group (and are reached through it)."""
        groups = np.nonzero(self.kind == GROUP)[0]
        return _member_depth(len(self), groups,
                             self.params[groups, 8].astype(np.int64)) > 0

    def as_group(self, sem: int = 0) -> PrimitiveSet:
        """This set behind one :data:`GROUP` box (axis-aligned in the set's own frame, so
        build it in the object frame and then place it). Groups inside stay, one level
        down (groups already two levels deep are flattened to one)."""
        inner = self if not _nested(self) else self._flattened()
        if not len(inner):
            return inner
        xy, z = inner.xy_bounds(), inner.z_bounds()
        lo = np.array([xy[:, 0].min(), xy[:, 1].min(), z[:, 0].min()])
        hi = np.array([xy[:, 2].max(), xy[:, 3].max(), z[:, 1].max()])
        q = np.zeros((1, N_PARAMS))
        q[0, :3], q[0, 3:6] = (lo + hi) / 2, (hi - lo) / 2 + 1e-6  # cover the surfaces
        q[0, 6], q[0, 8] = 1.0, len(inner)
        head = {"kind": np.array([GROUP], np.int8), "params": q,
                "sem": np.array([sem], np.uint16), "inst": inner.inst[:1],
                "material": np.zeros(1, np.uint8), "rho": np.zeros(1, np.float32),
                "porosity": np.zeros(1, np.float32), "actor": inner.actor[:1]}
        return PrimitiveSet(*(np.concatenate([head[f], getattr(inner, f)]) for f in _FIELDS))

    def _flattened(self) -> PrimitiveSet:
        """Without the groups that are members of other groups."""
        inner_group = (self.kind == GROUP) & self.group_members()
        out = self
        for g in np.nonzero(inner_group)[0][::-1]:  # drop inner groups, fix the counts
            keep = np.ones(len(out), dtype=bool)
            keep[g] = False
            params = out.params.copy()
            for h in np.nonzero(out.kind == GROUP)[0]:
                if h < g <= h + int(params[h, 8]):
                    params[h, 8] -= 1
            out = PrimitiveSet(*(params[keep] if f == "params" else getattr(out, f)[keep]
                                 for f in _FIELDS))
        return out

    def ungrouped(self) -> PrimitiveSet:
        """The set without its :data:`GROUP` entries (members kept)."""
        keep = self.kind != GROUP
        if keep.all():
            return self
        return PrimitiveSet(*(getattr(self, f)[keep] for f in _FIELDS))


def _member_depth(n: int, groups: np.ndarray, count: np.ndarray) -> np.ndarray:
    """(n,) int64: in how many groups (starting at ``groups``, owning ``count`` primitives
    each) every primitive is a member."""
    diff = np.zeros(n + 1, dtype=np.int64)
    np.add.at(diff, groups + 1, 1)
    np.add.at(diff, np.minimum(groups + 1 + count, n), -1)
    return np.cumsum(diff[:n])


def _nested(prims: PrimitiveSet) -> bool:
    """Whether some group of ``prims`` is a member of another."""
    return bool(((prims.kind == GROUP) & prims.group_members()).any())


def _corners(q: np.ndarray) -> np.ndarray:
    """(T, 3, 3) corners of TRIANGLE parameter rows (T, N_PARAMS)."""
    v0 = q[:, 0:3]
    return np.stack([v0, v0 + q[:, 3:6], v0 + q[:, 6:9]], axis=1)


_FIELDS = ("kind", "params", "sem", "inst", "material", "rho", "porosity", "actor")


class PrimitiveBuilder:
    """Collects primitives one by one (scene and object builders use it).

    Every ``add_*`` takes the SemanticKITTI class ``sem``, the material index and the
    reflectivity ``rho``; ``inst`` and ``actor`` are usually set later for whole objects.
    :meth:`group_from` puts the primitives added since a mark behind one :data:`GROUP` box.
    """

    def __init__(self) -> None:
        self._kind: list[int] = []
        self._params: list[tuple] = []
        self._sem: list[int] = []
        self._mat: list[int] = []
        self._rho: list[float] = []
        self._por: list[float] = []
        self._inst: list[int] = []

    def __len__(self) -> int:
        return len(self._kind)

    def _add(self, kind: int, params: tuple, sem: int, material: int, rho: float,
             porosity: float, inst: int) -> None:
        if not 0.0 <= rho <= 1.0:
            raise ValueError(f"reflectivity must lie in [0, 1], got {rho}")
        if not 0.0 <= porosity < 1.0:
            raise ValueError(f"porosity must lie in [0, 1), got {porosity}")
        row = tuple(float(v) for v in params)
        self._kind.append(kind)
        self._params.append(row + (0.0,) * (N_PARAMS - len(row)))
        self._sem.append(sem)
        self._mat.append(material)
        self._rho.append(rho)
        self._por.append(porosity)
        self._inst.append(inst)

    def add_box(self, center: tuple[float, float, float], size: tuple[float, float, float],
                yaw: float, *, sem: int, material: int, rho: float, porosity: float = 0.0,
                inst: int = 0) -> None:
        """Box of full ``size`` (length along its x, width along y, height) [m] at ``center``."""
        lx, ly, lz = size
        if min(size) <= 0:
            raise ValueError(f"box size must be positive, got {size}")
        self._add(BOX, (*center, lx / 2, ly / 2, lz / 2, np.cos(yaw), np.sin(yaw)), sem,
                  material, rho, porosity, inst)

    def add_box_between(self, x0: float, y0: float, z0: float, x1: float, y1: float, z1: float,
                        *, sem: int, material: int, rho: float, porosity: float = 0.0,
                        inst: int = 0) -> None:
        """Axis-aligned box from corner (x0, y0, z0) to (x1, y1, z1)."""
        lo = np.minimum([x0, y0, z0], [x1, y1, z1])
        hi = np.maximum([x0, y0, z0], [x1, y1, z1])
        self.add_box(tuple((lo + hi) / 2), tuple(hi - lo), 0.0, sem=sem, material=material,
                     rho=rho, porosity=porosity, inst=inst)

    def add_cylinder(self, cx: float, cy: float, z0: float, z1: float, radius: float, *,
                     sem: int, material: int, rho: float, porosity: float = 0.0,
                     inst: int = 0) -> None:
        if radius <= 0 or z1 <= z0:
            raise ValueError(f"cylinder needs radius > 0 and z1 > z0, got {radius}, {z0}, {z1}")
        self._add(CYLINDER, (cx, cy, z0, z1, radius), sem, material, rho, porosity, inst)

    def add_ellipsoid(self, center: tuple[float, float, float],
                      radii: tuple[float, float, float], yaw: float = 0.0, *, sem: int,
                      material: int, rho: float, porosity: float = 0.0, inst: int = 0) -> None:
        if min(radii) <= 0:
            raise ValueError(f"ellipsoid radii must be positive, got {radii}")
        self._add(ELLIPSOID, (*center, *radii, np.cos(yaw), np.sin(yaw)), sem, material, rho,
                  porosity, inst)

    def add_triangle(self, a, b, c, *, sem: int, material: int, rho: float,
                     porosity: float = 0.0, inst: int = 0) -> None:
        """Triangle with corners ``a``, ``b``, ``c`` (3 floats each) [m]; degenerate ones
        (area below 1e-10 m^2) are skipped."""
        a, b, c = (np.asarray(v, dtype=np.float64) for v in (a, b, c))
        e1, e2 = b - a, c - a
        if np.linalg.norm(np.cross(e1, e2)) < 2e-10:
            return
        self._add(TRIANGLE, (*a, *e1, *e2), sem, material, rho, porosity, inst)

    def add_mesh(self, vertices: np.ndarray, faces: np.ndarray, *, sem: int,
                 material: np.ndarray | int, rho: np.ndarray | float,
                 porosity: np.ndarray | float = 0.0, inst: int = 0) -> None:
        """Triangles ``faces`` (F, 3) int indexing ``vertices`` (V, 3) [m], with one
        material, reflectivity and porosity per face or one for all; degenerate faces (area
        below 1e-10 m^2) are skipped."""
        faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        n = len(faces)
        mat = np.broadcast_to(np.asarray(material, dtype=np.int64), (n,))
        rh = np.broadcast_to(np.asarray(rho, dtype=np.float64), (n,))
        por = np.broadcast_to(np.asarray(porosity, dtype=np.float64), (n,))
        if n and (rh.min() < 0 or rh.max() > 1):
            raise ValueError("reflectivity must lie in [0, 1]")
        if n and (por.min() < 0 or por.max() >= 1):
            raise ValueError("porosity must lie in [0, 1)")
        v = np.asarray(vertices, dtype=np.float64)[faces]
        e1, e2 = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
        ok = np.linalg.norm(np.cross(e1, e2), axis=1) >= 2e-10
        rows = np.zeros((int(ok.sum()), N_PARAMS))
        rows[:, 0:3], rows[:, 3:6], rows[:, 6:9] = v[ok, 0], e1[ok], e2[ok]
        k = len(rows)
        self._kind.extend([TRIANGLE] * k)
        self._params.extend(map(tuple, rows.tolist()))
        self._sem.extend([sem] * k)
        self._mat.extend(mat[ok].tolist())
        self._rho.extend(rh[ok].tolist())
        self._por.extend(por[ok].tolist())
        self._inst.extend([inst] * k)

    def group_from(self, start: int, pad: float = 1e-6) -> None:
        """Put the primitives added since ``start`` (an earlier ``len(builder)``) behind one
        axis-aligned :data:`GROUP` box; nothing happens for fewer than two."""
        n = len(self) - start
        if n < 2:
            return
        members = PrimitiveSet(np.array(self._kind[start:], np.int8),
                               np.array(self._params[start:], np.float64),
                               np.zeros(n, np.uint16), np.zeros(n, np.uint16),
                               np.zeros(n, np.uint8), np.zeros(n, np.float32),
                               np.zeros(n, np.float32), np.zeros(n, np.int32))
        if _nested(members):
            raise ValueError("groups nest at most two levels deep")
        xy, z = members.xy_bounds(), members.z_bounds()
        lo = np.array([xy[:, 0].min(), xy[:, 1].min(), z[:, 0].min()]) - pad
        hi = np.array([xy[:, 2].max(), xy[:, 3].max(), z[:, 1].max()]) + pad
        row = (*((lo + hi) / 2), *((hi - lo) / 2), 1.0, 0.0, float(n), 0.0, 0.0, 0.0)
        for lst, v in ((self._kind, GROUP), (self._params, row), (self._sem, self._sem[start]),
                       (self._mat, 0), (self._rho, 0.0), (self._por, 0.0),
                       (self._inst, self._inst[start])):
            lst.insert(start, v)

    def build(self) -> PrimitiveSet:
        n = len(self._kind)
        return PrimitiveSet(
            kind=np.array(self._kind, dtype=np.int8),
            params=np.array(self._params, dtype=np.float64).reshape(n, N_PARAMS),
            sem=np.array(self._sem, dtype=np.uint16),
            inst=np.array(self._inst, dtype=np.uint16),
            material=np.array(self._mat, dtype=np.uint8),
            rho=np.array(self._rho, dtype=np.float32),
            porosity=np.array(self._por, dtype=np.float32),
            actor=np.full(n, -1, dtype=np.int32),
        )


@dataclass(frozen=True)
class GroundPatch:
    """A painted or surfaced region of the ground plane z = 0 (oriented rectangle).

    Later patches in a list override earlier ones where they overlap.

    Attributes:
        sem: SemanticKITTI class of the ground there (road 40, parking 44, sidewalk 48,
            lane-marking 60, terrain 72, ...).
        material: material index.
        rho: reflectivity.
        center: (x, y) [m]; size: (length along the patch's x, width) [m]; yaw [rad].
    """

    sem: int
    material: int
    rho: float
    center: tuple[float, float]
    size: tuple[float, float]
    yaw: float = 0.0

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """(N,) bool: which of the (N, 2) world points lie inside the patch."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        dx = xy[:, 0] - self.center[0]
        dy = xy[:, 1] - self.center[1]
        u = c * dx + s * dy
        v = -s * dx + c * dy
        return (np.abs(u) <= self.size[0] / 2) & (np.abs(v) <= self.size[1] / 2)


#: Cell edge [m] of the grid that finds the ground patches under a point.
_PATCH_CELL = 4.0


@njit(cache=True)
def _patch_grid_kernel(bounds, x0, y0, cell, nx, ny):
    counts = np.zeros(nx * ny + 1, dtype=np.int64)
    for k in range(bounds.shape[0]):
        for iy in range(int((bounds[k, 1] - y0) // cell), int((bounds[k, 3] - y0) // cell) + 1):
            for ix in range(int((bounds[k, 0] - x0) // cell),
                            int((bounds[k, 2] - x0) // cell) + 1):
                counts[iy * nx + ix + 1] += 1
    start = np.cumsum(counts)
    fill = start[:-1].copy()
    items = np.empty(start[-1], dtype=np.int64)
    for k in range(bounds.shape[0]):  # in patch order, so a cell lists later patches last
        for iy in range(int((bounds[k, 1] - y0) // cell), int((bounds[k, 3] - y0) // cell) + 1):
            for ix in range(int((bounds[k, 0] - x0) // cell),
                            int((bounds[k, 2] - x0) // cell) + 1):
                c = iy * nx + ix
                items[fill[c]] = k
                fill[c] += 1
    return start, items


@njit(cache=True)
def _ground_kernel(xy, rects, x0, y0, cell, nx, ny, start, items, out_idx):
    for i in range(xy.shape[0]):
        x, y = xy[i, 0], xy[i, 1]
        ix, iy = int((x - x0) // cell), int((y - y0) // cell)
        if ix < 0 or iy < 0 or ix >= nx or iy >= ny:
            continue
        c = iy * nx + ix
        for j in range(start[c + 1] - 1, start[c] - 1, -1):  # the last patch containing it
            k = items[j]
            dx, dy = x - rects[k, 0], y - rects[k, 1]
            u = rects[k, 4] * dx + rects[k, 5] * dy
            v = -rects[k, 5] * dx + rects[k, 4] * dy
            if abs(u) <= rects[k, 2] and abs(v) <= rects[k, 3]:
                out_idx[i] = k
                break


def ground_properties(patches: list[GroundPatch] | tuple[GroundPatch, ...], xy: np.ndarray,
                      default: GroundPatch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Class, material and reflectivity of the ground at (N, 2) world points.

    Returns (N,) uint16 class, (N,) uint8 material, (N,) float32 reflectivity; points outside
    every patch get ``default``'s values; where patches overlap, the later one wins.
    """
    xy = np.ascontiguousarray(xy, dtype=np.float64).reshape(-1, 2)
    rects = np.array([(p.center[0], p.center[1], p.size[0] / 2, p.size[1] / 2, np.cos(p.yaw),
                       np.sin(p.yaw)) for p in patches], dtype=np.float64).reshape(-1, 6)
    idx = np.full(len(xy), -1, dtype=np.int64)
    if len(rects) and len(xy):
        ex = np.abs(rects[:, 4]) * rects[:, 2] + np.abs(rects[:, 5]) * rects[:, 3]
        ey = np.abs(rects[:, 5]) * rects[:, 2] + np.abs(rects[:, 4]) * rects[:, 3]
        bounds = np.column_stack([rects[:, 0] - ex, rects[:, 1] - ey, rects[:, 0] + ex,
                                  rects[:, 1] + ey])
        cell = _PATCH_CELL
        x0 = float(np.floor(bounds[:, 0].min() / cell) * cell) - cell
        y0 = float(np.floor(bounds[:, 1].min() / cell) * cell) - cell
        nx = int((bounds[:, 2].max() - x0) // cell) + 2
        ny = int((bounds[:, 3].max() - y0) // cell) + 2
        start, items = _patch_grid_kernel(bounds, x0, y0, cell, nx, ny)
        _ground_kernel(xy, rects, x0, y0, cell, nx, ny, start, items, idx)
    table = list(patches) + [default]  # index -1 picks the default
    sem = np.array([p.sem for p in table], dtype=np.uint16)[idx]
    mat = np.array([p.material for p in table], dtype=np.uint8)[idx]
    rho = np.array([p.rho for p in table], dtype=np.float32)[idx]
    return sem, mat, rho


def ground_properties_reference(patches, xy: np.ndarray, default: GroundPatch) -> tuple:
    """Plain numpy twin of :func:`ground_properties` (later patches paint over earlier)."""
    n = len(xy)
    sem = np.full(n, default.sem, dtype=np.uint16)
    mat = np.full(n, default.material, dtype=np.uint8)
    rho = np.full(n, default.rho, dtype=np.float32)
    for p in patches:
        m = p.contains(xy)
        sem[m] = p.sem
        mat[m] = p.material
        rho[m] = p.rho
    return sem, mat, rho


@njit(cache=True, inline="always")
def _lattice(ix, iy, seed):
    """Uniform [-1, 1) value at lattice point (ix, iy) from a hash of (seed, ix, iy)."""
    h = (np.uint64(seed) * np.uint64(0x9E3779B97F4A7C15)
         + np.uint64(ix & 0xFFFFFFFF) * np.uint64(0xBF58476D1CE4E5B9)
         + np.uint64(iy & 0xFFFFFFFF) * np.uint64(0x94D049BB133111EB))
    h ^= h >> np.uint64(31)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(29)
    return float(h >> np.uint64(11)) * (2.0 / 9007199254740992.0) - 1.0


@njit(cache=True)
def _noise_kernel(xy, seed, scales, weights, out):
    for i in range(xy.shape[0]):
        acc = 0.0
        for o in range(scales.shape[0]):
            fx, fy = xy[i, 0] / scales[o], xy[i, 1] / scales[o]
            ix, iy = int(np.floor(fx)), int(np.floor(fy))
            tx, ty = fx - ix, fy - iy
            sx, sy = tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty)
            s_o = seed + np.uint64(o)
            a = _lattice(ix, iy, s_o) + sx * (_lattice(ix + 1, iy, s_o) - _lattice(ix, iy, s_o))
            b = _lattice(ix, iy + 1, s_o) + sx * (_lattice(ix + 1, iy + 1, s_o)
                                                  - _lattice(ix, iy + 1, s_o))
            acc += weights[o] * (a + sy * (b - a))
        out[i] = acc


#: Scales [m] and weights of the ground texture's octaves (stains, wear, patches of repair).
TEXTURE_SCALES = (0.7, 2.5, 9.0)
TEXTURE_WEIGHTS = (0.3, 0.4, 0.5)


def ground_texture(xy: np.ndarray, seed: int) -> np.ndarray:
    """(N,) float64 smooth value noise at (N, 2) world points [m], mean 0, within about
    [-1, 1]: fixed in the world (every scan sees the same stains), different per ``seed``."""
    xy = np.ascontiguousarray(xy, dtype=np.float64).reshape(-1, 2)
    out = np.empty(len(xy))
    _noise_kernel(xy, np.uint64(seed % (1 << 63)), np.asarray(TEXTURE_SCALES),
                  np.asarray(TEXTURE_WEIGHTS) / np.sum(TEXTURE_WEIGHTS), out)
    return out


def ground_texture_reference(xy: np.ndarray, seed: int) -> np.ndarray:
    """Plain-Python twin of :func:`ground_texture`."""
    m = (1 << 64) - 1

    def lattice(ix: int, iy: int, s: int) -> float:
        h = (s * 0x9E3779B97F4A7C15 + (ix & 0xFFFFFFFF) * 0xBF58476D1CE4E5B9
             + (iy & 0xFFFFFFFF) * 0x94D049BB133111EB) & m
        h ^= h >> 31
        h = (h * 0xBF58476D1CE4E5B9) & m
        h ^= h >> 29
        return (h >> 11) * (2.0 / 9007199254740992.0) - 1.0

    weights = np.asarray(TEXTURE_WEIGHTS) / np.sum(TEXTURE_WEIGHTS)
    out = []
    for x, y in np.asarray(xy, dtype=np.float64).reshape(-1, 2):
        acc = 0.0
        for o, (scale, w) in enumerate(zip(TEXTURE_SCALES, weights, strict=True)):
            fx, fy = x / scale, y / scale
            ix, iy = int(np.floor(fx)), int(np.floor(fy))
            tx, ty = fx - ix, fy - iy
            sx, sy = tx * tx * (3 - 2 * tx), ty * ty * (3 - 2 * ty)
            s_o = (seed % (1 << 63)) + o
            a = lattice(ix, iy, s_o) + sx * (lattice(ix + 1, iy, s_o) - lattice(ix, iy, s_o))
            b = lattice(ix, iy + 1, s_o) + sx * (lattice(ix + 1, iy + 1, s_o)
                                                 - lattice(ix, iy + 1, s_o))
            acc += w * (a + sy * (b - a))
        out.append(acc)
    return np.array(out)
