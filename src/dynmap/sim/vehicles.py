"""Vehicles with curved bodies: lofted triangle meshes (bonnet, windscreen, roof, rear
window, boot or hatch, wheel arches), wheels as tyres with rims, mirrors, lights, plates and
an interior behind glass that returns weakly or lets the beam through.

A body is lofted through cross-sections along the car (x forward, origin at the bottom
centre of its bounding box): each section has a flat underside, near-vertical sides up to
the beltline and a greenhouse that leans in (tumblehome) to a rounded roof; the side
profile (top line, beltline, ground clearance with the wheel arches cut out) comes from a
:class:`BodyStyle`. Faces are painted by where they lie: glass in the windscreen, the rear
window and the side windows (pillars in paint), paint elsewhere, dark trim underneath.
Every model's parts lie inside its bounding box ``[-l/2, l/2] x [-w/2, w/2] x [0, h]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynmap.sim.materials import draw_rho, material_id
from dynmap.sim.meshes import add_mesh_patches, face_frames, loft, wheel
from dynmap.sim.shapes import PrimitiveBuilder, PrimitiveSet

CAR, TRUCK = 10, 18
M = material_id

#: Loop segments of a body section (see :func:`body_sections`): underside, lower side,
#: greenhouse low and high, roof; mirrored on the left.
_UNDER, _SIDE, _GLASS_LOW, _GLASS_HIGH, _ROOF = 0, 1, 2, 3, 4
_SEGMENT = np.array([_UNDER, _SIDE, _GLASS_LOW, _GLASS_HIGH, _ROOF, _ROOF,
                     _ROOF, _ROOF, _GLASS_HIGH, _GLASS_LOW, _SIDE, _UNDER])


@dataclass(frozen=True)
class BodyStyle:
    """Side profile of a body, as fractions ``f`` of the length from the rear (0) to the
    front (1) and heights as fractions of the height.

    Attributes:
        top: (f, z/h) control points of the top line (boot, rear window, roof, windscreen,
            bonnet), piecewise linear.
        belt: (f, z/h) control points of the beltline (bottom of the windows).
        windscreen: (f_base, f_top) of the windscreen; rear_window: (f_top, f_base).
        side_windows: (f_rear, f_front) of the side glass; b_pillar: f of the B pillar.
        clearance: ground clearance [m]; bumper: height of the bumpers' lower edge [m].
        wheels: (f_rear, f_front) of the axles.
    """

    top: tuple[tuple[float, float], ...]
    belt: tuple[tuple[float, float], ...]
    windscreen: tuple[float, float]
    rear_window: tuple[float, float]
    side_windows: tuple[float, float]
    b_pillar: float
    clearance: float = 0.16
    bumper: float = 0.30
    wheels: tuple[float, float] = (0.18, 0.80)


#: Body styles of passenger cars and vans.
STYLES: dict[str, BodyStyle] = {
    "sedan": BodyStyle(
        top=((0.0, 0.64), (0.08, 0.69), (0.24, 0.71), (0.38, 1.0), (0.62, 0.99),
             (0.76, 0.67), (0.92, 0.61), (1.0, 0.50)),
        belt=((0.0, 0.62), (0.24, 0.66), (0.76, 0.63), (1.0, 0.48)),
        windscreen=(0.76, 0.60), rear_window=(0.39, 0.24), side_windows=(0.33, 0.70),
        b_pillar=0.52),
    "hatchback": BodyStyle(
        top=((0.0, 0.70), (0.04, 0.90), (0.10, 0.99), (0.60, 0.99), (0.74, 0.66),
             (0.92, 0.60), (1.0, 0.50)),
        belt=((0.0, 0.64), (0.10, 0.64), (0.74, 0.61), (1.0, 0.48)),
        windscreen=(0.74, 0.59), rear_window=(0.10, 0.03), side_windows=(0.12, 0.68),
        b_pillar=0.45, wheels=(0.16, 0.82)),
    "small": BodyStyle(
        top=((0.0, 0.70), (0.05, 0.92), (0.12, 1.0), (0.62, 0.99), (0.78, 0.66),
             (0.93, 0.60), (1.0, 0.52)),
        belt=((0.0, 0.64), (0.12, 0.64), (0.78, 0.61), (1.0, 0.50)),
        windscreen=(0.78, 0.63), rear_window=(0.12, 0.04), side_windows=(0.14, 0.72),
        b_pillar=0.46, wheels=(0.15, 0.84)),
    "suv": BodyStyle(
        top=((0.0, 0.80), (0.03, 0.95), (0.08, 1.0), (0.64, 0.99), (0.77, 0.70),
             (0.93, 0.66), (1.0, 0.58)),
        belt=((0.0, 0.66), (0.08, 0.66), (0.77, 0.64), (1.0, 0.55)),
        windscreen=(0.77, 0.64), rear_window=(0.08, 0.02), side_windows=(0.10, 0.70),
        b_pillar=0.44, clearance=0.21, bumper=0.38, wheels=(0.17, 0.81)),
    "estate": BodyStyle(
        top=((0.0, 0.72), (0.03, 0.93), (0.07, 0.99), (0.62, 0.99), (0.76, 0.67),
             (0.92, 0.61), (1.0, 0.50)),
        belt=((0.0, 0.64), (0.07, 0.65), (0.76, 0.63), (1.0, 0.48)),
        windscreen=(0.76, 0.61), rear_window=(0.07, 0.02), side_windows=(0.09, 0.70),
        b_pillar=0.48),
    "van": BodyStyle(
        top=((0.0, 0.97), (0.02, 1.0), (0.80, 1.0), (0.91, 0.60), (0.97, 0.55),
             (1.0, 0.48)),
        belt=((0.0, 0.46), (0.80, 0.46), (0.91, 0.47), (1.0, 0.45)),
        windscreen=(0.91, 0.80), rear_window=(0.02, 0.0), side_windows=(0.70, 0.86),
        b_pillar=0.78, clearance=0.20, bumper=0.36, wheels=(0.17, 0.84)),
}

#: Length, width (with mirrors) and height ranges [m] per style.
SIZES = {"small": ((3.4, 3.9), (1.65, 1.76), (1.42, 1.55)),
         "sedan": ((4.3, 4.95), (1.78, 1.9), (1.38, 1.5)),
         "hatchback": ((3.9, 4.4), (1.74, 1.85), (1.42, 1.55)),
         "estate": ((4.4, 4.95), (1.78, 1.9), (1.42, 1.55)),
         "suv": ((4.3, 4.95), (1.84, 1.98), (1.62, 1.82)),
         "van": ((4.8, 5.6), (1.9, 2.05), (1.9, 2.5))}

#: How far each mirror sticks out of the body [m].
MIRROR_REACH = 0.11


def _interp(points: tuple[tuple[float, float], ...], f: np.ndarray) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    return np.interp(f, pts[:, 0], pts[:, 1])


def station_positions(length: float, axles: tuple[float, float], arch_radius: float,
                      spacing: float = 0.45) -> np.ndarray:
    """(K,) sorted stations along x [m]: evenly spaced, plus five around each wheel arch so
    the arch's curve shows."""
    x = list(np.linspace(-length / 2, length / 2, max(3, int(round(length / spacing)) + 1)))
    for xw in axles:
        x += [xw + f * arch_radius for f in (-0.98, -0.7, 0.0, 0.7, 0.98)]
    x = np.sort(np.clip(x, -length / 2, length / 2))
    keep = np.r_[True, np.diff(x) > 0.06]
    keep[-1] = True
    out = x[keep]
    if out[-2] > length / 2 - 0.06:  # merged into the end: drop the near twin
        out = np.delete(out, -2)
    return out


def body_sections(style: BodyStyle, length: float, half_width: float, height: float,
                  axles: tuple[float, float], wheel_radius: float,
                  stations: np.ndarray) -> np.ndarray:
    """(K, 12, 3) cross-section loops of a body (object frame, [m]).

    Each loop: bottom centre, then on the right the underside edge, the beltline, the
    greenhouse's middle and top edge, the roof's shoulder, the top centre, and back down on
    the left. The plan view narrows towards the ends, the greenhouse leans in by up to a
    quarter of the width, and the underside rises into the wheel arches.
    """
    f = (stations + length / 2) / length
    top = _interp(style.top, f) * height
    belt = np.minimum(_interp(style.belt, f) * height, top - 0.02)
    # ground clearance: bumpers at the ends, arches over the wheels
    u = np.abs(2 * f - 1)
    bottom = style.clearance + (style.bumper - style.clearance) * np.clip((u - 0.8) / 0.2, 0,
                                                                          1)
    arch = wheel_radius + 0.06
    for xw in axles:
        d = np.abs(stations - xw)
        inside = d < arch
        bottom[inside] = np.maximum(bottom[inside],
                                    wheel_radius + np.sqrt(arch ** 2 - d[inside] ** 2))
    bottom = np.minimum(bottom, belt - 0.08)
    hw = half_width * (1.0 - 0.14 * np.clip((u - 0.72) / 0.28, 0, 1) ** 2)
    glass = np.clip((top - belt) / 0.35, 0.0, 1.0)  # 1 where a full greenhouse stands
    hw_top = hw * (0.94 - 0.2 * glass)
    rb = np.minimum(0.1, 0.3 * (belt - bottom))
    z_mid = belt + 0.5 * (top - belt)
    half = np.stack([
        np.stack([np.zeros_like(hw), bottom], 1),
        np.stack([hw, bottom + rb], 1),
        np.stack([0.99 * hw, belt], 1),
        np.stack([hw_top + 0.45 * (0.99 * hw - hw_top), z_mid], 1),
        np.stack([hw_top, top - 0.25 * (top - belt) - 0.005], 1),
        np.stack([0.55 * hw_top, top], 1),
        np.stack([np.zeros_like(hw), top], 1)], axis=1)  # (K, 7, 2): y, z
    order = [0, 1, 2, 3, 4, 5, 6, 5, 4, 3, 2, 1]
    sign = np.array([1, 1, 1, 1, 1, 1, 1, -1, -1, -1, -1, -1])
    loops = np.empty((len(stations), 12, 3))
    loops[:, :, 0] = stations[:, None]
    loops[:, :, 1] = half[:, order, 0] * sign[None, :]
    loops[:, :, 2] = half[:, order, 1]
    return loops


def _inside(f: np.ndarray, a: float, b: float) -> np.ndarray:
    lo, hi = min(a, b), max(a, b)
    return (f > lo) & (f < hi)


def body_materials(style: BodyStyle, length: float, where: np.ndarray,
                   centres: np.ndarray, *, paint: int, glass: int, trim: int) -> np.ndarray:
    """(F,) material per face of a lofted body (see the module docstring)."""
    k, j = where[:, 0], where[:, 1]
    f = (centres[:, 0] + length / 2) / length
    seg = _SEGMENT[j]
    cap = (k < 0) | (k == k.max())
    mat = np.full(len(where), paint, dtype=np.int64)
    pillar = 0.05 / length  # half width of a pillar, as a share of the length
    side = _inside(f, *style.side_windows) & (np.abs(f - style.b_pillar) > pillar)
    screens = _inside(f, *style.windscreen) | _inside(f, *style.rear_window)
    mat[((seg == _GLASS_LOW) | (seg == _GLASS_HIGH)) & side] = glass
    mat[(seg == _GLASS_HIGH) & screens] = glass  # the screens reach round the corners
    mat[(seg == _ROOF) & screens] = glass
    mat[seg == _UNDER] = trim
    mat[cap] = paint
    return mat


def _paint(rng: np.random.Generator) -> float:
    """Car paint reflectivity: dark, mid or light colours."""
    return float(np.clip(rng.choice([rng.uniform(0.08, 0.22), rng.uniform(0.22, 0.42),
                                     rng.uniform(0.42, 0.65)], p=[0.32, 0.43, 0.25]), 0, 1))


def add_body(b: PrimitiveBuilder, rng: np.random.Generator, style: BodyStyle, length: float,
             width: float, height: float, *, sem: int, paint: float, wheel_radius: float,
             x_centre: float = 0.0, wheels: bool = True, plates: tuple[bool, bool] = (True,
                                                                                      True)
             ) -> tuple[float, ...]:
    """Add a lofted body of bounding size (length, width incl. mirrors, height) centred at
    ``x_centre``: the body mesh (glass, paint, trim), the interior behind the glass, the
    mirrors, the wheels (if ``wheels``), and plates and lights at the (rear, front) ends
    (``plates``). Returns the axles' x [m]."""
    hw = width / 2 - MIRROR_REACH
    axles = tuple(x_centre - length / 2 + f * length for f in style.wheels)
    stations = station_positions(length, tuple(a - x_centre for a in axles),
                                 wheel_radius + 0.06)
    loops = body_sections(style, length, hw, height, tuple(a - x_centre for a in axles),
                          wheel_radius, stations)
    loops[:, :, 0] += x_centre
    v, faces, where = loft(loops)
    centres, _ = face_frames(v, faces)
    centres[:, 0] -= x_centre
    glass_rho = draw_rho(rng, "car_glass")
    trim_rho = draw_rho(rng, "car_trim") if rng.random() < 0.6 else paint
    mat = body_materials(style, length, where, centres, paint=M("car_paint"),
                         glass=M("car_glass"), trim=M("car_trim"))
    rho = np.where(mat == M("car_glass"), glass_rho,
                   np.where(mat == M("car_trim"), trim_rho, paint))
    porosity = np.where(mat == M("car_glass"), GLASS_POROSITY, 0.0)
    # patches of a few station gaps and one part of the section each (thin boxes along the
    # surface, so a beam meets few of them) keep the ray tests few
    k = where[:, 0]
    cap = (k < 0) | (k == k.max())
    patch = np.maximum(k, 0) // PATCH_STATIONS * 8 + np.where(cap, 7 + (k < 0),
                                                               _SIDE_PATCH[where[:, 1]])
    add_mesh_patches(b, v, faces, patch, sem=sem, material=mat, rho=rho, porosity=porosity)

    f_ws, f_rw = style.windscreen, style.rear_window
    x_front = x_centre - length / 2 + f_ws[0] * length
    x_rear = x_centre - length / 2 + f_rw[1] * length
    belt_mid = float(_interp(style.belt, np.array([0.5]))[0] * height)
    # interior: seats and dashboard behind the glass (beams through a window end here)
    if x_front - x_rear > 0.6:
        b.add_box(((x_front + x_rear) / 2, 0.0, belt_mid - 0.05),
                  (x_front - x_rear - 0.1, 1.4 * hw, 0.6), 0.0, sem=sem,
                  material=M("fabric"), rho=float(rng.uniform(0.06, 0.2)))
    # mirrors at the foot of the windscreen
    z_m = float(_interp(style.belt, np.array([f_ws[0]]))[0] * height) + 0.07
    for side in (-1, 1):
        b.add_box((x_front - 0.05, side * (hw + MIRROR_REACH / 2 - 0.005), z_m),
                  (0.09, MIRROR_REACH - 0.01, 0.11), 0.0, sem=sem, material=M("car_paint"),
                  rho=paint)
    if wheels:
        add_wheels(b, rng, axles, hw, wheel_radius, sem=sem)
    # plates and lights on the ends (retroreflective)
    retro = draw_rho(rng, "retroreflector")
    top_end = _interp(style.top, np.array([0.0, 1.0])) * height
    for sign, z_top, want in ((-1, top_end[0], plates[0]), (1, top_end[1], plates[1])):
        if not want:
            continue
        x = x_centre + sign * (length / 2 - 0.008)
        z_plate = 0.5 * (style.bumper + z_top) - 0.05
        b.add_box((x, 0.0, z_plate), (0.012, 0.52, 0.12), 0.0, sem=sem,
                  material=M("retroreflector"), rho=retro)
        for side in (-1, 1):
            b.add_box((x, side * (0.86 * hw - 0.12), z_top - 0.12), (0.012, 0.24, 0.1), 0.0,
                      sem=sem, material=M("retroreflector"), rho=0.8 * retro)
    return axles


def add_wheels(b: PrimitiveBuilder, rng: np.random.Generator, axles, half_width: float,
               radius: float, *, sem: int, width: float = 0.21) -> None:
    """Two wheels (tyre and rim meshes) per axle x [m], their outer faces just inside the
    body's side at ``half_width`` [m]."""
    tyre, rim = draw_rho(rng, "tyre"), draw_rho(rng, "rim")
    for xw in axles:
        for side in (-1, 1):
            wv, wf, part = wheel((xw, side * (half_width - 0.03 - width / 2), radius), radius,
                                 width, 0.62 * radius, outward=side)
            add_mesh_patches(b, wv, wf, np.zeros(len(wf)), sem=sem,
                             material=np.where(part == 1, M("rim"), M("tyre")),
                             rho=np.where(part == 1, rim, tyre))


#: Patch of a side face by loop segment: underside, right side, right upper greenhouse,
#: roof, left upper greenhouse, left side.
_SIDE_PATCH = np.array([0, 1, 1, 2, 3, 3, 3, 3, 4, 5, 5, 0])
#: Station gaps per patch.
PATCH_STATIONS = 3
#: Share of beams that pass through a car window (to the interior or beyond).
GLASS_POROSITY = 0.5


def car_parts(rng: np.random.Generator, style: str, length: float, width: float,
              height: float) -> PrimitiveSet:
    """The parts of a passenger car or van of the given style and bounding size [m]."""
    b = PrimitiveBuilder()
    rw = float(np.clip(0.30 + 0.08 * (height - 1.4) / 0.4, 0.29, 0.38))
    add_body(b, rng, STYLES[style], length, width, height, sem=CAR, paint=_paint(rng),
             wheel_radius=rw)
    return b.build()


#: The truck's cab: short bonnet, steep windscreen, flat roof; cargo box behind it.
CAB = BodyStyle(top=((0.0, 1.0), (0.62, 1.0), (0.88, 0.55), (1.0, 0.50)),
                belt=((0.0, 0.50), (1.0, 0.47)), windscreen=(0.88, 0.62),
                rear_window=(0.0, 0.0), side_windows=(0.35, 0.80), b_pillar=0.2,
                clearance=0.45, bumper=0.45, wheels=(0.45,))


def truck_parts(rng: np.random.Generator, length: float, width: float,
                height: float) -> PrimitiveSet:
    """A box truck: a lofted cab, chassis, cargo box and three axles."""
    b = PrimitiveBuilder()
    paint = draw_rho(rng, "truck_body")
    cargo = float(np.clip(rng.normal(0.45, 0.12), 0.1, 0.8))
    cab_len, cab_h = 2.1, min(height - 0.05, float(rng.uniform(2.6, 2.95)))
    rw = 0.48
    xf = length / 2
    add_body(b, rng, CAB, cab_len, width - 0.02, cab_h, sem=TRUCK, paint=paint,
             wheel_radius=rw, x_centre=xf - cab_len / 2, plates=(False, True))
    box_len = length - cab_len - 0.25
    b.add_box((-length / 2 + 0.02 + box_len / 2, 0.0, (1.05 + height) / 2),
              (box_len, width - 0.02, height - 1.05), 0.0, sem=TRUCK,
              material=M("truck_body"), rho=cargo)
    b.add_box((0.0, 0.0, 0.8), (length - 0.6, 1.0, 0.35), 0.0, sem=TRUCK,
              material=M("pole_metal"), rho=0.15)
    hw = width / 2 - MIRROR_REACH
    add_wheels(b, rng, [-length / 2 + 1.9, -length / 2 + 0.85], hw, rw, sem=TRUCK, width=0.3)
    retro = draw_rho(rng, "retroreflector")
    b.add_box((-length / 2 + 0.008, 0.0, 0.7), (0.012, 0.52, 0.12), 0.0, sem=TRUCK,
              material=M("retroreflector"), rho=retro)
    return b.build()
