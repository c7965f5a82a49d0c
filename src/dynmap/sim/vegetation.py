"""Vegetation as irregular, porous clusters: tree crowns of many small leaf clusters with
gaps between them, ragged hedges, bushes.

Every leafy part is a small porous ellipsoid (a *blob*); blobs overlap, leave holes, and
let a share of the beams through (their porosity), which then end on blobs deeper inside,
on the trunk or branches, or beyond. Crowns are deciduous (blobs in a rounded envelope,
denser towards its shell) or conifers (a cone of blob tiers). Trees keep their lowest leaves
at least :data:`CROWN_CLEARANCE` above the ground, so that people and cars can pass under
them. Parts are added straight into a :class:`~dynmap.sim.shapes.PrimitiveBuilder` in world
coordinates, behind group boxes (a tree, a hedge's few metres, a bush).
"""

from __future__ import annotations

import math

import numpy as np

from dynmap.sim.materials import draw_rho, material_id
from dynmap.sim.meshes import add_tube
from dynmap.sim.shapes import PrimitiveBuilder

VEGETATION, TRUNK = 70, 71
M = material_id

#: Tree crowns start at least this high [m], above every movable object but trucks.
CROWN_CLEARANCE = 2.6


def _blob(b: PrimitiveBuilder, rng: np.random.Generator, c, r: float, leaf: float,
          porosity: float) -> None:
    """One porous leaf cluster of radius about ``r`` [m] centred at ``c``."""
    radii = (r * float(rng.uniform(0.8, 1.2)), r * float(rng.uniform(0.8, 1.2)),
             r * float(rng.uniform(0.65, 1.0)))
    b.add_ellipsoid(tuple(float(v) for v in c), radii, float(rng.uniform(0, np.pi)),
                    sem=VEGETATION, material=M("foliage"),
                    rho=float(np.clip(leaf * rng.uniform(0.85, 1.15), 0.02, 1.0)),
                    porosity=porosity)


def _crown_points(rng: np.random.Generator, n: int, radii: np.ndarray,
                  shell: float) -> np.ndarray:
    """(n, 3) points in an ellipsoid of ``radii``, pushed towards its surface by ``shell``
    in [0, 1] (leaves grow where the light is)."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    u = rng.random(n) ** (1.0 / (3.0 + 6.0 * shell))
    return d * u[:, None] * radii


def add_tree(b: PrimitiveBuilder, rng: np.random.Generator, x: float, y: float,
             height: float | None = None, max_crown: float = 4.0) -> None:
    """A tree at (x, y): trunk, a few branches into the crown, and a crown of leaf clusters
    with gaps (a conifer one time in seven)."""
    h = float(height if height is not None else rng.uniform(5.5, 11.0))
    h = max(h, CROWN_CLEARANCE + 2.0)
    conifer = rng.random() < 1 / 7
    crown_r = min(float(rng.uniform(0.22, 0.35) * h), (h - CROWN_CLEARANCE) / 2, max_crown)
    start = len(b)
    bark = draw_rho(rng, "bark")
    trunk_r = float(rng.uniform(0.1, 0.28))
    leaf = draw_rho(rng, "foliage")
    porosity = float(rng.uniform(0.3, 0.55))
    if conifer:
        b.add_cylinder(x, y, 0.0, h - 0.3, trunk_r, sem=TRUNK, material=M("bark"), rho=bark)
        z0 = max(CROWN_CLEARANCE + 0.4, h - 2.6 * crown_r * 1.4)
        tiers = max(3, int((h - z0) / 0.7))
        for k in range(tiers):
            z = z0 + (h - 0.4 - z0) * k / max(tiers - 1, 1)
            rr = crown_r * (1.0 - 0.85 * k / tiers)
            n = max(3, int(7 * rr))
            ang = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(n) / n
            for a in ang:
                d = rr * float(rng.uniform(0.35, 0.8))
                r_b = max(0.25, 0.45 * rr)
                _blob(b, rng, (x + d * math.cos(a), y + d * math.sin(a),
                               max(z, CROWN_CLEARANCE + r_b)), r_b, leaf, porosity)
        b.group_from(start)
        return
    zc = h - crown_r
    radii = np.array([crown_r, crown_r * float(rng.uniform(0.8, 1.0)), crown_r * float(
        rng.uniform(0.8, 1.05))])
    trunk_top = zc - 0.3 * crown_r
    b.add_cylinder(x, y, 0.0, max(trunk_top, 1.2), trunk_r, sem=TRUNK, material=M("bark"),
                   rho=bark)
    # branches from the top of the trunk out into the crown
    for a in rng.uniform(0, 2 * np.pi, int(rng.integers(2, 5))):
        reach = crown_r * float(rng.uniform(0.4, 0.75))
        tip = (x + reach * math.cos(a), y + reach * math.sin(a),
               trunk_top + crown_r * float(rng.uniform(0.4, 0.9)))
        add_tube(b, (x, y, trunk_top - 0.2), tip, 0.6 * trunk_r, 0.25 * trunk_r, sem=TRUNK,
                 material=M("bark"), rho=bark, sides=5)
    n = int(np.clip(2.2 * crown_r ** 2 * 3.0, 10, 80))
    r_blob = float(np.clip(0.3 + 0.12 * crown_r, 0.35, 0.85))
    pts = _crown_points(rng, n, radii - r_blob * 0.5, shell=float(rng.uniform(0.3, 0.9)))
    # gaps: leave out the clusters in a few random directions
    holes = rng.normal(size=(int(rng.integers(1, 4)), 3))
    holes /= np.linalg.norm(holes, axis=1, keepdims=True)
    dirs = pts / np.maximum(np.linalg.norm(pts, axis=1, keepdims=True), 1e-9)
    keep = (dirs @ holes.T).max(axis=1) < float(rng.uniform(0.75, 0.92))
    for p in pts[keep]:
        z = max(zc + p[2], CROWN_CLEARANCE + r_blob)
        _blob(b, rng, (x + p[0], y + p[1], z), r_blob * float(rng.uniform(0.75, 1.2)), leaf,
              porosity)
    b.group_from(start)


def add_hedge(b: PrimitiveBuilder, rng: np.random.Generator, x0: float, y0: float, x1: float,
              y1: float, height: float = 1.3, thickness: float = 1.0) -> None:
    """A hedge along the segment (x0, y0)-(x1, y1): a porous core and two ragged rows of
    leaf clusters whose tops wander about ``height`` [m], with now and then a gap. Each
    3-4 m section has its own group box."""
    length = math.hypot(x1 - x0, y1 - y0)
    if length < 0.2:
        return
    ux, uy = (x1 - x0) / length, (y1 - y0) / length
    nx, ny = -uy, ux
    yaw = math.atan2(uy, ux)
    leaf = draw_rho(rng, "foliage")
    porosity = float(rng.uniform(0.2, 0.4))
    section = float(rng.uniform(3.0, 4.0))
    r = min(0.5 * thickness, 0.35 + 0.15 * height)
    pos = 0.0
    while pos < length - 1e-6:
        seg = min(section, length - pos)
        start = len(b)
        # the core stops the beams that find no gap between the clusters
        core_h = height * float(rng.uniform(0.7, 0.85))
        cx, cy = x0 + ux * (pos + seg / 2), y0 + uy * (pos + seg / 2)
        b.add_box((cx, cy, core_h / 2 + 0.08), (seg, 0.45 * thickness, core_h), yaw,
                  sem=VEGETATION, material=M("foliage"), rho=leaf, porosity=0.5)
        s = pos + float(rng.uniform(0.0, 0.3))
        while s < pos + seg:
            if rng.random() > 0.06:  # a gap now and then
                for row in (-1, 1):
                    off = row * (0.5 * thickness - r) * float(rng.uniform(0.6, 1.0))
                    top = height * float(rng.uniform(0.85, 1.12))
                    zc = max(r * 0.8, top - r * 0.8)
                    _blob(b, rng, (x0 + ux * s + nx * off, y0 + uy * s + ny * off, zc), r,
                          leaf, porosity)
                    if zc - r * 0.8 > 0.5:  # tall hedges: a lower tier
                        _blob(b, rng, (x0 + ux * s + nx * off, y0 + uy * s + ny * off,
                                       max(r * 0.8, zc - 1.1 * r)), r, leaf, porosity)
            s += float(rng.uniform(0.45, 0.7)) * r / 0.5
        b.group_from(start)
        pos += seg


def add_bush(b: PrimitiveBuilder, rng: np.random.Generator, x: float, y: float,
             radius: float | None = None, z0: float = 0.0) -> None:
    """A bush at (x, y): 5-15 porous leaf clusters piled within about ``radius`` [m] on the
    ground (or on soil at height ``z0`` [m], in a planter)."""
    rad = float(radius if radius is not None else rng.uniform(0.5, 1.4))
    h = rad * float(rng.uniform(0.8, 1.3))
    leaf = draw_rho(rng, "foliage")
    porosity = float(rng.uniform(0.2, 0.45))
    n = int(np.clip(6 * rad, 5, 15))
    start = len(b)
    r_b = max(0.2, 0.45 * rad)
    for p in _crown_points(rng, n, np.array([rad - 0.5 * r_b, rad - 0.5 * r_b, 0.5 * h]),
                           shell=0.5):
        z = z0 + max(r_b * 0.7, 0.5 * h + p[2])
        _blob(b, rng, (x + p[0], y + p[1], z), r_b * float(rng.uniform(0.8, 1.2)), leaf,
              porosity)
    b.group_from(start)
