"""Road surfaces: dark and bright asphalt, repairs, cracks, manholes, markings (zebra
crossings, stop lines) and gutters, as :class:`~dynmap.sim.shapes.GroundPatch` lists, and
kerb stones.

Real roads are not one grey: new asphalt reads dark (about 0.15 reflectivity), worn asphalt
pale, repairs leave dark rectangles and sealed cracks dark lines, and the markings are
retroreflective. On top of the patches, every ground surface carries a smooth texture (see
:func:`dynmap.sim.shapes.ground_texture`).
"""

from __future__ import annotations

import math

import numpy as np

from dynmap.sim.materials import draw_rho, material_id
from dynmap.sim.shapes import GroundPatch, PrimitiveBuilder

ROAD, PARKING, SIDEWALK, LANE_MARKING = 40, 44, 48, 60
M = material_id


def asphalt_rho(rng: np.random.Generator) -> float:
    """A road's reflectivity: from new and dark (0.15) to worn and pale (0.38); KITTI's
    training scans read 0.19-0.31 on the ground near the car, frame by frame."""
    return float(np.clip(rng.normal(0.26, 0.045), 0.15, 0.38))


def zebra_crossing(rng: np.random.Generator, center: tuple[float, float], yaw: float,
                   road_width: float, depth: float = 3.0, stripe: float = 0.5,
                   gap: float = 0.5) -> list[GroundPatch]:
    """Stripes of a zebra crossing across a road running along ``yaw`` [rad]: each stripe
    ``depth`` long (along the road) and ``stripe`` wide, side by side across the width."""
    rho = draw_rho(rng, "road_paint")
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    v = -road_width / 2 + stripe / 2
    while v <= road_width / 2 - stripe / 2 + 1e-9:
        out.append(GroundPatch(LANE_MARKING, M("road_paint"), rho * float(rng.uniform(0.8, 1)),
                               (center[0] - s * v, center[1] + c * v), (depth, stripe), yaw))
        v += stripe + gap
    return out


def stop_line(rng: np.random.Generator, center: tuple[float, float], yaw: float,
              width: float) -> GroundPatch:
    """A stop line across a lane of ``width`` [m] (the road runs along ``yaw``)."""
    return GroundPatch(LANE_MARKING, M("road_paint"), draw_rho(rng, "road_paint"), center,
                       (0.4, width), yaw)


def surface_wear(rng: np.random.Generator, x0: float, x1: float, y0: float, y1: float,
                 sem: int = ROAD, per_100m2: float = 0.6) -> list[GroundPatch]:
    """Repairs (dark fresh asphalt), pale worn patches, sealed cracks (long dark lines) and
    manhole covers over the axis-aligned area x0..x1, y0..y1 [m]."""
    area = abs(x1 - x0) * abs(y1 - y0)
    out = []
    for _ in range(rng.poisson(per_100m2 * area / 100.0)):
        cx, cy = float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1))
        kind = rng.choice(4, p=[0.35, 0.2, 0.3, 0.15])
        yaw = float(rng.normal(0.0, 0.05) + rng.choice([0.0, math.pi / 2], p=[0.8, 0.2]))
        if kind == 0:  # a repair
            size = (float(rng.uniform(0.8, 6.0)), float(rng.uniform(0.6, 2.5)))
            out.append(GroundPatch(sem, M("fresh_asphalt"), draw_rho(rng, "fresh_asphalt"),
                                   (cx, cy), size, yaw))
        elif kind == 1:  # worn, pale
            size = (float(rng.uniform(1.0, 5.0)), float(rng.uniform(1.0, 3.0)))
            out.append(GroundPatch(sem, M("asphalt"), float(rng.uniform(0.3, 0.42)), (cx, cy),
                                   size, yaw))
        elif kind == 2:  # a sealed crack
            size = (float(rng.uniform(2.0, 8.0)), float(rng.uniform(0.04, 0.1)))
            out.append(GroundPatch(sem, M("fresh_asphalt"), float(rng.uniform(0.06, 0.12)),
                                   (cx, cy), size, float(rng.uniform(-math.pi, math.pi))))
        else:  # a manhole cover
            d = float(rng.uniform(0.6, 0.8))
            out.append(GroundPatch(sem, M("manhole"), draw_rho(rng, "manhole"), (cx, cy),
                                   (d, d), yaw))
    return out


def gutter(rng: np.random.Generator, x0: float, x1: float, y: float,
           width: float = 0.3) -> GroundPatch:
    """A gutter strip along x0..x1 at y [m] (next to a kerb): concrete, often darker."""
    rho = draw_rho(rng, "concrete") * float(rng.uniform(0.5, 1.0))
    return GroundPatch(ROAD, M("concrete"), rho, ((x0 + x1) / 2, y), (abs(x1 - x0), width))


def add_kerb(b: PrimitiveBuilder, rng: np.random.Generator, x0: float, y0: float, x1: float,
             y1: float, height: float, width: float = 0.18) -> None:
    """Kerb stones from (x0, y0) to (x1, y1) [m] (along x or along y), flush with a raised
    sidewalk of ``height`` (a hair higher, so their top is what a beam sees): a paler or
    darker band at the sidewalk's edge."""
    rho = float(np.clip(draw_rho(rng, "concrete") * rng.uniform(0.8, 1.3), 0.05, 0.9))
    if abs(y1 - y0) < 1e-9:
        lo, hi = (min(x0, x1), y0 - width / 2), (max(x0, x1), y0 + width / 2)
    elif abs(x1 - x0) < 1e-9:
        lo, hi = (x0 - width / 2, min(y0, y1)), (x0 + width / 2, max(y0, y1))
    else:
        raise ValueError("kerbs run along x or along y")
    b.add_box_between(lo[0], lo[1], 0.0, hi[0], hi[1], height + 0.005, sem=SIDEWALK,
                      material=M("concrete"), rho=rho)
