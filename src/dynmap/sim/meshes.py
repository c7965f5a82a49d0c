"""Triangle meshes for the simulator's curved shapes: lofted bodies and wheels.

Vertices are (V, 3) float64 [m] in an object frame (x forward, y left, z up), faces (F, 3)
int64 vertex indices. :func:`add_mesh_patches` adds a mesh to a
:class:`~dynmap.sim.shapes.PrimitiveBuilder` as triangles, a :data:`~dynmap.sim.shapes.GROUP`
box around each patch of faces, so a ray only meets the few triangles near it.
"""

from __future__ import annotations

import numpy as np

from dynmap.sim.shapes import PrimitiveBuilder


def loft(sections: np.ndarray, cap: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed surface through K cross-sections of J points each.

    Args:
        sections: (K, J, 3) float64: section k's points in order around its loop (the loop
            closes from the last point back to the first).
        cap: close both ends with a fan of triangles from the end section's centroid.

    Returns:
        vertices (K * J (+ 2 centroids), 3), faces (F, 3), and (F, 2) int64 ``(k, j)`` of
        every face: side faces lie between sections k, k + 1 and loop points j, j + 1;
        end-cap faces have k = -1 (first section) or k = K - 1 (last section).
    """
    s = np.asarray(sections, dtype=np.float64)
    k_n, j_n = s.shape[:2]
    if s.ndim != 3 or s.shape[2] != 3 or k_n < 2 or j_n < 3:
        raise ValueError(f"sections must be (K >= 2, J >= 3, 3), got {s.shape}")
    vertices = [s.reshape(-1, 3)]
    k, j = np.meshgrid(np.arange(k_n - 1), np.arange(j_n), indexing="ij")
    k, j = k.ravel(), j.ravel()
    a = k * j_n + j
    b = (k + 1) * j_n + j
    c = (k + 1) * j_n + (j + 1) % j_n
    d = k * j_n + (j + 1) % j_n
    faces = [np.stack([a, b, c], 1), np.stack([a, c, d], 1)]
    where = [np.stack([k, j], 1)] * 2
    if cap:
        for end, tag in ((0, -1), (k_n - 1, k_n - 1)):
            centre = len(np.vstack(vertices))
            vertices.append(s[end].mean(axis=0, keepdims=True))
            jj = np.arange(j_n)
            faces.append(np.stack([np.full(j_n, centre), end * j_n + jj,
                                   end * j_n + (jj + 1) % j_n], 1))
            where.append(np.stack([np.full(j_n, tag), jj], 1))
    return np.vstack(vertices), np.vstack(faces).astype(np.int64), np.vstack(where)


def wheel(center: tuple[float, float, float], radius: float, width: float,
          rim_radius: float, sides: int = 10, outward: float = 1.0
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A wheel with its axle along y: a ``sides``-gon prism (the tread), the outer face as a
    tyre ring around a rim disc, and the inner face closed.

    Args:
        center: wheel centre [m]; radius, width: the tyre's; rim_radius: the rim's [m].
        outward: +1 if the outer face looks to +y (left wheels), -1 for right wheels.

    Returns:
        vertices, faces, and (F,) int64 part of every face: 0 tread and tyre wall, 1 rim.
    """
    cx, cy, cz = center
    ang = 2.0 * np.pi * (np.arange(sides) + 0.5) / sides
    ring = np.column_stack([np.cos(ang), np.sin(ang)])
    y_out, y_in = cy + outward * width / 2, cy - outward * width / 2

    def loop(r: float, y: float) -> np.ndarray:
        return np.column_stack([cx + r * ring[:, 0], np.full(sides, y), cz + r * ring[:, 1]])

    v = np.vstack([loop(radius, y_out), loop(radius, y_in), loop(rim_radius, y_out),
                   [[cx, y_out, cz]], [[cx, y_in, cz]]])
    i = np.arange(sides)
    n = (i + 1) % sides
    out, inn, rim, c_out, c_in = 0, sides, 2 * sides, 3 * sides, 3 * sides + 1
    faces = [np.stack([out + i, inn + i, inn + n], 1), np.stack([out + i, inn + n, out + n], 1),
             np.stack([out + i, out + n, rim + n], 1), np.stack([out + i, rim + n, rim + i], 1),
             np.stack([np.full(sides, c_in), inn + n, inn + i], 1),
             np.stack([np.full(sides, c_out), rim + i, rim + n], 1)]
    part = np.concatenate([np.zeros(4 * sides, np.int64), np.zeros(sides, np.int64),
                           np.ones(sides, np.int64)])
    return v, np.vstack(faces).astype(np.int64), part


def ring_strip(center: tuple[float, float, float], radius: float, band: float,
               sides: int = 14) -> tuple[np.ndarray, np.ndarray]:
    """A flat ring in the x-z plane (a bicycle wheel seen from the side): inner radius
    ``radius - band``, outer ``radius`` [m]."""
    cx, cy, cz = center
    ang = 2.0 * np.pi * np.arange(sides) / sides
    c, s = np.cos(ang), np.sin(ang)
    outer = np.column_stack([cx + radius * c, np.full(sides, cy), cz + radius * s])
    r_in = radius - band
    inner = np.column_stack([cx + r_in * c, np.full(sides, cy), cz + r_in * s])
    i = np.arange(sides)
    n = (i + 1) % sides
    faces = np.vstack([np.stack([i, n, sides + n], 1), np.stack([i, sides + n, sides + i], 1)])
    return np.vstack([outer, inner]), faces.astype(np.int64)


def tube(p0, p1, r0: float, r1: float, sides: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """A tapered tube (frustum) from ``p0`` (radius ``r0``) to ``p1`` (radius ``r1``) [m],
    its ends closed: vertices (2 sides + 2, 3), faces (4 sides, 3)."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    axis = p1 - p0
    length = np.linalg.norm(axis)
    if length < 1e-9:
        raise ValueError("a tube needs two distinct end points")
    axis /= length
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    ang = 2.0 * np.pi * np.arange(sides) / sides
    ring = np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v
    verts = np.vstack([p0 + r0 * ring, p1 + r1 * ring, p0[None], p1[None]])
    i = np.arange(sides)
    n = (i + 1) % sides
    faces = np.vstack([np.stack([i, sides + i, sides + n], 1), np.stack([i, sides + n, n], 1),
                       np.stack([np.full(sides, 2 * sides), n, i], 1),
                       np.stack([np.full(sides, 2 * sides + 1), sides + i, sides + n], 1)])
    return verts, faces.astype(np.int64)


def add_tube(b: PrimitiveBuilder, p0, p1, r0: float, r1: float, *, sem: int, material: int,
             rho: float, sides: int = 6) -> None:
    """A tube behind its own group box."""
    v, f = tube(p0, p1, r0, r1, sides)
    start = len(b)
    b.add_mesh(v, f, sem=sem, material=material, rho=rho)
    b.group_from(start)


def face_frames(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, 3) face centres and (F, 3) unit normals (right-hand order of the corners; zero
    for degenerate faces)."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return tri.mean(axis=1), np.where(norm > 0, n / np.maximum(norm, 1e-300), 0.0)


def add_mesh_patches(b: PrimitiveBuilder, vertices: np.ndarray, faces: np.ndarray,
                     patch: np.ndarray, *, sem: int, material: np.ndarray,
                     rho: np.ndarray, porosity: np.ndarray | float = 0.0) -> None:
    """Add a mesh's triangles, face by face with its own material, reflectivity and
    porosity, each run of faces with the same ``patch`` id behind its own GROUP box."""
    patch = np.asarray(patch)
    n = len(faces)
    mat = np.broadcast_to(np.asarray(material), (n,))
    rh = np.broadcast_to(np.asarray(rho, dtype=np.float64), (n,))
    por = np.broadcast_to(np.asarray(porosity, dtype=np.float64), (n,))
    for pid in np.unique(patch):
        sel = patch == pid
        start = len(b)
        b.add_mesh(vertices, faces[sel], sem=sem, material=mat[sel], rho=rh[sel],
                   porosity=por[sel])
        b.group_from(start)
