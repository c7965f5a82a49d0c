"""Street furniture that is not movable: hard negatives for the network (things of a car's,
a person's or a bush's size and height that must stay in the map).

Wheelie bins and litter bins, bollards, benches, low walls, guard rails on posts, utility
poles, electrical cabinets, planters with a bush, bicycle stands, wall faces (garage doors,
gates, facade segments); signs, lamp posts and fences are in :mod:`dynmap.sim.objects`. Each
is added straight into a :class:`~dynmap.sim.shapes.PrimitiveBuilder` in world coordinates
(``yaw`` turns its front, its local +x, about +z) with a SemanticKITTI static class:
other-object (99) for bins, benches, cabinets and stands, pole (80) for bollards and poles, fence
(51) for guard rails, other-structure (52) for walls and planters.
"""

from __future__ import annotations

import math

import numpy as np

from dynmap.sim.materials import draw_rho, draw_weighted, material_id
from dynmap.sim.shapes import PrimitiveBuilder, PrimitiveSet
from dynmap.sim.vegetation import add_bush

FENCE, OTHER_STRUCTURE, POLE, OTHER_OBJECT = 51, 52, 80, 99
M = material_id

#: What :func:`add_clutter` can place, with how often it picks each.
CLUTTER_KINDS = {"wheelie_bin": 0.2, "litter_bin": 0.12, "bollard": 0.2, "bench": 0.12,
                 "cabinet": 0.1, "planter": 0.1, "bike_stand": 0.08, "utility_pole": 0.08}


def _at(x: float, y: float, yaw: float, u: float, v: float) -> tuple[float, float]:
    """World (x, y) of the point (u, v) in a frame at (x, y) turned by ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    return x + c * u - s * v, y + s * u + c * v


def add_wheelie_bin(b: PrimitiveBuilder, rng: np.random.Generator, x: float, y: float,
                    yaw: float = 0.0) -> None:
    """A wheelie bin (0.6 x 0.7 x 1.05 m): body, lid, two wheels at the back."""
    rho = draw_rho(rng, "plastic")
    start = len(b)
    b.add_box((x, y, 0.52), (0.58, 0.68, 0.96), yaw, sem=OTHER_OBJECT, material=M("plastic"),
              rho=rho)
    lx, ly = _at(x, y, yaw, 0.03, 0.0)
    b.add_box((lx, ly, 1.02), (0.66, 0.72, 0.05), yaw, sem=OTHER_OBJECT,
              material=M("plastic"), rho=rho)
    for side in (-1, 1):
        wx, wy = _at(x, y, yaw, -0.3, side * 0.25)
        b.add_ellipsoid((wx, wy, 0.1), (0.1, 0.03, 0.1), yaw, sem=OTHER_OBJECT,
                        material=M("tyre"), rho=draw_rho(rng, "tyre"))
    b.group_from(start)


def add_litter_bin(b: PrimitiveBuilder, rng: np.random.Generator, x: float, y: float) -> None:
    """A round litter bin on a post."""
    start = len(b)
    b.add_cylinder(x, y, 0.0, 0.5, 0.04, sem=OTHER_OBJECT, material=M("pole_metal"),
                   rho=draw_rho(rng, "pole_metal"))
    b.add_cylinder(x, y, 0.45, 1.0, float(rng.uniform(0.2, 0.3)), sem=OTHER_OBJECT,
                   material=M("galvanised"), rho=draw_rho(rng, "galvanised"))
    b.group_from(start)


def add_bollard(b: PrimitiveBuilder, rng: np.random.Generator, x: float, y: float) -> None:
    """A bollard (0.7-1.1 m, some with a retroreflective band near the top)."""
    h = float(rng.uniform(0.7, 1.1))
    r = float(rng.uniform(0.06, 0.12))
    start = len(b)
    b.add_cylinder(x, y, 0.0, h, r, sem=POLE, material=M("galvanised"),
                   rho=draw_rho(rng, "galvanised"))
    if rng.random() < 0.4:
        b.add_cylinder(x, y, h - 0.16, h - 0.08, r + 0.004, sem=POLE,
                       material=M("retroreflector"), rho=draw_rho(rng, "retroreflector"))
    b.group_from(start)


def add_bench(b: PrimitiveBuilder, rng: np.random.Generator, x: float, y: float,
              yaw: float = 0.0) -> None:
    """A park bench (1.8 m): seat, backrest and two leg frames."""
    wood, metal = draw_rho(rng, "wood"), draw_rho(rng, "pole_metal")
    start = len(b)
    sx, sy = _at(x, y, yaw, 0.05, 0.0)
    b.add_box((sx, sy, 0.45), (0.42, 1.8, 0.05), yaw, sem=OTHER_OBJECT, material=M("wood"),
              rho=wood)
    bx, by = _at(x, y, yaw, -0.2, 0.0)
    b.add_box((bx, by, 0.72), (0.05, 1.8, 0.35), yaw, sem=OTHER_OBJECT, material=M("wood"),
              rho=wood)
    for side in (-1, 1):
        lx, ly = _at(x, y, yaw, 0.0, side * 0.75)
        b.add_box((lx, ly, 0.22), (0.45, 0.06, 0.44), yaw, sem=OTHER_OBJECT,
                  material=M("pole_metal"), rho=metal)
    b.group_from(start)


def add_cabinet(b: PrimitiveBuilder, rng: np.random.Generator, x: float, y: float,
                yaw: float = 0.0) -> None:
    """An electrical (or telecom) cabinet, about a car's height."""
    size = (float(rng.uniform(0.35, 0.6)), float(rng.uniform(0.6, 1.4)),
            float(rng.uniform(1.0, 1.6)))
    b.add_box((x, y, size[2] / 2), size, yaw, sem=OTHER_OBJECT, material=M("galvanised"),
              rho=draw_rho(rng, "galvanised"))


def add_planter(b: PrimitiveBuilder, rng: np.random.Generator, x: float, y: float,
                yaw: float = 0.0) -> None:
    """A concrete planter box with a bush in it."""
    size = (float(rng.uniform(0.8, 1.6)), float(rng.uniform(0.8, 1.6)),
            float(rng.uniform(0.4, 0.7)))
    b.add_box((x, y, size[2] / 2), size, yaw, sem=OTHER_STRUCTURE, material=M("concrete"),
              rho=draw_rho(rng, "concrete"))
    add_bush(b, rng, x, y, radius=0.4 * min(size[:2]), z0=size[2] - 0.05)  # in the soil


def add_bike_stand(b: PrimitiveBuilder, rng: np.random.Generator, x: float, y: float,
                   yaw: float = 0.0, loops: int = 3) -> None:
    """A row of bent-tube bicycle stands (inverted U, 0.8 m high)."""
    rho = draw_rho(rng, "galvanised")
    start = len(b)
    for k in range(loops):
        for side in (-1, 1):
            px, py = _at(x, y, yaw, side * 0.35, (k - (loops - 1) / 2) * 0.9)
            b.add_cylinder(px, py, 0.0, 0.8, 0.025, sem=OTHER_OBJECT,
                           material=M("galvanised"), rho=rho)
        tx, ty = _at(x, y, yaw, 0.0, (k - (loops - 1) / 2) * 0.9)
        b.add_box((tx, ty, 0.8), (0.74, 0.05, 0.05), yaw, sem=OTHER_OBJECT,
                  material=M("galvanised"), rho=rho)
    b.group_from(start)


def add_utility_pole(b: PrimitiveBuilder, rng: np.random.Generator, x: float, y: float,
                     yaw: float = 0.0) -> None:
    """A wooden or concrete utility pole (7-10 m) with a cross-arm."""
    h = float(rng.uniform(7.0, 10.0))
    mat = "wood" if rng.random() < 0.6 else "concrete"
    rho = draw_rho(rng, mat)
    start = len(b)
    b.add_cylinder(x, y, 0.0, h, float(rng.uniform(0.1, 0.16)), sem=POLE, material=M(mat),
                   rho=rho)
    b.add_box((x, y, h - 0.5), (0.1, 1.6, 0.1), yaw, sem=POLE, material=M(mat), rho=rho)
    b.group_from(start)


def add_low_wall(b: PrimitiveBuilder, rng: np.random.Generator, x0: float, y0: float,
                 x1: float, y1: float, height: float | None = None) -> None:
    """A low garden or retaining wall (0.4-1.2 m) of brick or concrete, with a coping."""
    length = math.hypot(x1 - x0, y1 - y0)
    if length < 0.3:
        return
    h = float(height if height is not None else rng.uniform(0.4, 1.2))
    t = float(rng.uniform(0.2, 0.4))
    mat = "brick" if rng.random() < 0.5 else "concrete"
    yaw = math.atan2(y1 - y0, x1 - x0)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    start = len(b)
    b.add_box((cx, cy, h / 2), (length, t, h), yaw, sem=OTHER_STRUCTURE, material=M(mat),
              rho=draw_rho(rng, mat))
    b.add_box((cx, cy, h + 0.03), (length, t + 0.06, 0.06), yaw, sem=OTHER_STRUCTURE,
              material=M("concrete"), rho=draw_rho(rng, "concrete"))
    b.group_from(start)


def add_guard_rail(b: PrimitiveBuilder, rng: np.random.Generator, x0: float, y0: float,
                   x1: float, y1: float, post_every: float = 2.0) -> None:
    """A W-beam guard rail (galvanised, its beam at 0.5-0.8 m) on posts every
    ``post_every`` metres; each 10 m section behind its own group box."""
    length = math.hypot(x1 - x0, y1 - y0)
    if length < 0.5:
        return
    ux, uy = (x1 - x0) / length, (y1 - y0) / length
    yaw = math.atan2(uy, ux)
    rho = draw_rho(rng, "galvanised")
    pos = 0.0
    while pos < length - 1e-6:
        seg = min(10.0, length - pos)
        start = len(b)
        cx, cy = x0 + ux * (pos + seg / 2), y0 + uy * (pos + seg / 2)
        b.add_box((cx, cy, 0.65), (seg, 0.06, 0.32), yaw, sem=FENCE,
                  material=M("galvanised"), rho=rho)
        s = pos + 0.1
        while s < pos + seg:
            b.add_box((x0 + ux * s - uy * 0.1, y0 + uy * s + ux * 0.1, 0.4),
                      (0.08, 0.12, 0.8), yaw, sem=FENCE, material=M("galvanised"),
                      rho=rho * float(rng.uniform(0.8, 1.0)))
            s += post_every
        b.group_from(start)
        pos += seg


#: Materials of a wall face and how often each is drawn: rendered and bare walls, and the
#: dark metal, wood and plastic of garage doors and gates.
WALL_MATERIALS = {"plaster": 0.25, "concrete": 0.2, "brick": 0.15, "galvanised": 0.15,
                  "wood": 0.1, "plastic": 0.15}


def add_wall_face(b: PrimitiveBuilder, rng: np.random.Generator, x0: float, y0: float,
                  x1: float, y1: float, height: float | None = None) -> None:
    """A flat vertical face from (x0, y0) to (x1, y1), 1.8-3.2 m high and 0.15-0.4 m thick:
    a garage front, a gate or a stretch of facade. Half of them carry a door panel of
    another material (a garage or gate door, 2.2-3 m wide, 1.9-2.3 m high) on both sides:
    at a car's distance the side of a car and such a face differ mostly in height and
    length."""
    length = math.hypot(x1 - x0, y1 - y0)
    if length < 0.3:
        return
    h = float(height if height is not None else rng.uniform(1.8, 3.2))
    t = float(rng.uniform(0.15, 0.4))
    mat = draw_weighted(rng, WALL_MATERIALS)
    yaw = math.atan2(y1 - y0, x1 - x0)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    start = len(b)
    b.add_box((cx, cy, h / 2), (length, t, h), yaw, sem=OTHER_STRUCTURE, material=M(mat),
              rho=draw_rho(rng, mat))
    if rng.random() < 0.5 and length > 2.6:
        door = str(rng.choice(["galvanised", "wood", "plastic"]))
        dw = float(min(rng.uniform(2.2, 3.0), length - 0.4))
        dh = float(min(rng.uniform(1.9, 2.3), h - 0.1))
        slack = max((length - dw) / 2 - 0.2, 0.0)  # the door stays 0.2 m from each end
        u = float(rng.uniform(-slack, slack))
        dx, dy = _at(cx, cy, yaw, u, 0.0)
        b.add_box((dx, dy, dh / 2), (dw, t + 0.04, dh), yaw, sem=OTHER_STRUCTURE,
                  material=M(door), rho=draw_rho(rng, door))
    b.group_from(start)


#: What :func:`clutter_model` builds: every :data:`CLUTTER_KINDS` piece, low walls and wall
#: faces.
STATIC_KINDS = ("wall_face", "low_wall", *CLUTTER_KINDS)


def clutter_model(kind: str, rng: np.random.Generator
                  ) -> tuple[PrimitiveSet, tuple[float, float, float]]:
    """One static piece of :data:`STATIC_KINDS` on its own, in its object frame (centred on
    the origin, its base on z = 0, facing +x; a wall runs along x, 2-7 m long, a low wall
    1.5-5 m), and the (length along x, width, height) [m] of a box around it centred on
    the origin: a hard negative to insert into a scan."""
    b = PrimitiveBuilder()
    if kind == "wall_face":
        half = float(rng.uniform(2.0, 7.0)) / 2
        add_wall_face(b, rng, -half, 0.0, half, 0.0)
    elif kind == "low_wall":
        half = float(rng.uniform(1.5, 5.0)) / 2
        add_low_wall(b, rng, -half, 0.0, half, 0.0)
    else:
        add_clutter(b, rng, 0.0, 0.0, 0.0, kind)
    prims = b.build()
    xy, z = prims.xy_bounds(), prims.z_bounds()
    size = (2 * float(np.abs(xy[:, [0, 2]]).max()), 2 * float(np.abs(xy[:, [1, 3]]).max()),
            float(z[:, 1].max()))
    return prims, size


def add_clutter(b: PrimitiveBuilder, rng: np.random.Generator, x: float, y: float,
                yaw: float = 0.0, kind: str | None = None) -> str:
    """One piece of street furniture at (x, y), facing ``yaw`` (``kind`` one of
    :data:`CLUTTER_KINDS`, random when None); returns the kind placed."""
    if kind is None:
        kind = draw_weighted(rng, CLUTTER_KINDS)
    if kind == "wheelie_bin":
        add_wheelie_bin(b, rng, x, y, yaw)
    elif kind == "litter_bin":
        add_litter_bin(b, rng, x, y)
    elif kind == "bollard":
        add_bollard(b, rng, x, y)
    elif kind == "bench":
        add_bench(b, rng, x, y, yaw)
    elif kind == "cabinet":
        add_cabinet(b, rng, x, y, yaw)
    elif kind == "planter":
        add_planter(b, rng, x, y, yaw)
    elif kind == "bike_stand":
        add_bike_stand(b, rng, x, y, yaw)
    elif kind == "utility_pole":
        add_utility_pole(b, rng, x, y, yaw)
    else:
        raise ValueError(f"unknown clutter kind {kind!r}; known: {', '.join(CLUTTER_KINDS)}")
    return kind
