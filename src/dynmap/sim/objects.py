"""Composite objects built from primitives: vehicles, people, cyclists, and static structures.

Movable objects are :class:`ObjectModel` s described in their own frame: origin at the bottom
centre of their bounding box, x forward (length), y to the left (width), z up. Every part lies
inside the box ``[-l/2, l/2] x [-w/2, w/2] x [0, h]``, so the box is an exact label. People
and cyclists are animated: their parts depend on a gait phase [rad].

Static structures (buildings, trees, poles, signs, hedges, fences, raised sidewalks) are added
straight into a :class:`~dynmap.sim.shapes.PrimitiveBuilder` in world coordinates.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dynmap.sim.materials import draw_rho, material_id
from dynmap.sim.shapes import PrimitiveBuilder, PrimitiveSet

# SemanticKITTI ids used here
CAR, TRUCK, PERSON, BICYCLIST = 10, 18, 30, 31
ROAD, PARKING, SIDEWALK, OTHER_GROUND, BUILDING, FENCE = 40, 44, 48, 49, 50, 51
LANE_MARKING, VEGETATION, TRUNK, TERRAIN, POLE, TRAFFIC_SIGN = 60, 70, 71, 72, 80, 81

M = material_id


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """A movable object's shape.

    Attributes:
        category: ``car``, ``van``, ``truck``, ``pedestrian`` or ``cyclist``.
        sem: SemanticKITTI class when not moving (10 car, 18 truck, 30 person, 31 bicyclist).
        kitti_type: KITTI label_2 type (Car, Van, Truck, Pedestrian, Cyclist).
        size: (length, width, height) of the bounding box [m].
        make_parts: gait phase [rad] -> parts in the object frame (inst/actor not yet set).
        animated: whether the parts depend on the phase.
        stride: distance [m] per gait cycle (2 pi of phase) for animated objects.
    """

    category: str
    sem: int
    kitti_type: str
    size: tuple[float, float, float]
    make_parts: Callable[[float], PrimitiveSet]
    animated: bool = False
    stride: float = 1.4
    _cache: dict = field(default_factory=dict, repr=False)

    def parts(self, phase: float = 0.0) -> PrimitiveSet:
        """Parts in the object frame for gait ``phase`` (cached for rigid objects)."""
        if not self.animated:
            if "rigid" not in self._cache:
                self._cache["rigid"] = self.make_parts(0.0)
            return self._cache["rigid"]
        return self.make_parts(phase)

    def shape(self, phase: float = 0.0) -> PrimitiveSet:
        """The parts behind one :data:`~dynmap.sim.shapes.GROUP` box, object frame: what
        the ray caster should get (rays that miss the box cost one box test)."""
        if not self.animated:
            if "shape" not in self._cache:
                self._cache["shape"] = self.parts().as_group(self.sem)
            return self._cache["shape"]
        return self.make_parts(phase).as_group(self.sem)


# ----------------------------------------------------------------------------- vehicles


def _wheels(b: PrimitiveBuilder, xs: list[float], half_track: float, radius: float,
            thickness: float, rho: float) -> None:
    for x in xs:
        for side in (-1, 1):
            b.add_ellipsoid((x, side * half_track, radius), (radius, thickness / 2, radius),
                            sem=CAR, material=M("tyre"), rho=rho)


def _plates_and_lights(b: PrimitiveBuilder, ln: float, w: float, z: float, rho_r: float,
                       sem: int) -> None:
    """Licence plates front and back, tail lights and headlights (retroreflective)."""
    x_face = ln / 2 - 0.02
    for sign in (-1, 1):
        b.add_box((sign * (x_face + 0.005), 0.0, z), (0.01, 0.52, 0.12), 0.0, sem=sem,
                  material=M("retroreflector"), rho=rho_r)
        for side in (-1, 1):
            b.add_box((sign * (x_face + 0.005), side * (w / 2 - 0.2), z + 0.1),
                      (0.01, 0.22, 0.1), 0.0, sem=sem, material=M("retroreflector"),
                      rho=rho_r * 0.8)


def car_model(rng: np.random.Generator, style: str | None = None) -> ObjectModel:
    """A passenger car: body, glass cabin with a painted roof, four wheels, plates, lights.

    ``style``: ``small``, ``sedan``, ``hatchback`` or ``suv`` (random when None).
    """
    style = style or str(rng.choice(["small", "sedan", "hatchback", "suv"], p=[.25, .35, .25,
                                                                               .15]))
    dims = {"small": ((3.4, 3.8), (1.6, 1.7), (1.40, 1.50)),
            "sedan": ((4.3, 4.9), (1.75, 1.85), (1.40, 1.50)),
            "hatchback": ((3.9, 4.4), (1.7, 1.8), (1.45, 1.55)),
            "suv": ((4.4, 4.9), (1.8, 1.95), (1.65, 1.80))}[style]
    ln, w, h = (float(rng.uniform(*r)) for r in dims)
    # dark, mid and light paint
    paint = float(np.clip(rng.choice([rng.uniform(0.1, 0.25), rng.uniform(0.25, 0.45),
                                      rng.uniform(0.45, 0.65)], p=[0.3, 0.45, 0.25]), 0, 1))
    tyre = draw_rho(rng, "tyre")
    glass = draw_rho(rng, "car_glass")
    retro = draw_rho(rng, "retroreflector")
    rw = 0.30 + 0.06 * (h - 1.4) / 0.4
    clear = 0.9 * rw if style != "suv" else 1.0 * rw
    hb = clear + 0.40 * (h - clear) + 0.12
    if style == "sedan":
        cab_len, cab_x = 0.48 * ln, -0.04 * ln
    elif style == "small":
        cab_len, cab_x = 0.55 * ln, -0.08 * ln
    else:  # hatchback and SUV: cabin reaches the rear
        cab_len = 0.62 * ln
        cab_x = (ln / 2 - 0.08) - cab_len / 2 - 0.05 * ln
    wheelbase_x = ln / 2 - 0.75 - 0.1 * (ln - 3.4)

    def make(_phase: float) -> PrimitiveSet:
        b = PrimitiveBuilder()
        b.add_box((0.0, 0.0, (clear + hb) / 2), (ln - 0.04, w - 0.06, hb - clear), 0.0,
                  sem=CAR, material=M("car_paint"), rho=paint)
        b.add_box((cab_x, 0.0, (hb + h - 0.05) / 2), (cab_len, w - 0.22, h - 0.05 - hb), 0.0,
                  sem=CAR, material=M("car_glass"), rho=glass)
        b.add_box((cab_x - 0.04 * ln, 0.0, h - 0.03), (cab_len - 0.25, w - 0.3, 0.06), 0.0,
                  sem=CAR, material=M("car_paint"), rho=paint)
        _wheels(b, [-wheelbase_x, wheelbase_x], w / 2 - 0.14, rw, 0.22, tyre)
        _plates_and_lights(b, ln, w, clear + 0.5 * (hb - clear), retro, CAR)
        return b.build()

    return ObjectModel("car", CAR, "Car", (ln, w, h), make)


def van_model(rng: np.random.Generator) -> ObjectModel:
    """A van: tall box body, windscreen at the front, side windows, four wheels."""
    ln, w, h = float(rng.uniform(4.8, 5.6)), float(rng.uniform(1.9, 2.05)), float(
        rng.uniform(1.9, 2.5))
    paint = float(np.clip(rng.normal(0.32, 0.1), 0.05, 0.5))
    tyre, glass, retro = (draw_rho(rng, n) for n in ("tyre", "car_glass", "retroreflector"))
    rw, clear = 0.34, 0.33
    hb = 1.05

    def make(_phase: float) -> PrimitiveSet:
        b = PrimitiveBuilder()
        b.add_box((0.0, 0.0, (clear + hb) / 2), (ln - 0.04, w - 0.06, hb - clear), 0.0,
                  sem=CAR, material=M("car_paint"), rho=paint)
        front = 1.1  # glazed cab at the front
        b.add_box((ln / 2 - 0.15 - front / 2, 0.0, (hb + h - 0.02) / 2),
                  (front, w - 0.12, h - 0.02 - hb), 0.0, sem=CAR, material=M("car_glass"),
                  rho=glass)
        rear_len = ln - 0.2 - front
        b.add_box((-ln / 2 + 0.05 + rear_len / 2, 0.0, (hb + h) / 2), (rear_len, w - 0.08,
                                                                       h - hb), 0.0,
                  sem=CAR, material=M("car_paint"), rho=paint)
        _wheels(b, [-(ln / 2 - 0.95), ln / 2 - 0.85], w / 2 - 0.14, rw, 0.22, tyre)
        _plates_and_lights(b, ln, w, clear + 0.4 * (hb - clear), retro, CAR)
        return b.build()

    return ObjectModel("van", CAR, "Van", (ln, w, h), make)


def truck_model(rng: np.random.Generator) -> ObjectModel:
    """A box truck: cab with windscreen, chassis, cargo box, three axles."""
    ln, w, h = float(rng.uniform(6.5, 10.0)), float(rng.uniform(2.3, 2.5)), float(
        rng.uniform(2.9, 3.6))
    paint = draw_rho(rng, "truck_body")
    cargo = float(np.clip(rng.normal(0.45, 0.12), 0.1, 0.8))
    tyre, glass, retro = (draw_rho(rng, n) for n in ("tyre", "car_glass", "retroreflector"))
    rw = 0.48
    cab = 2.1

    def make(_phase: float) -> PrimitiveSet:
        b = PrimitiveBuilder()
        xf = ln / 2 - 0.02
        b.add_box((xf - cab / 2, 0.0, 0.55 + (1.6 - 0.55) / 2), (cab, w - 0.1, 1.05), 0.0,
                  sem=TRUCK, material=M("truck_body"), rho=paint)
        top = min(h - 0.3, 2.75)
        b.add_box((xf - cab / 2 - 0.05, 0.0, (1.6 + top) / 2), (cab - 0.1, w - 0.14, top - 1.6),
                  0.0, sem=TRUCK, material=M("car_glass"), rho=glass)
        b.add_box((xf - cab / 2 - 0.1, 0.0, top + 0.04), (cab - 0.3, w - 0.2, 0.08), 0.0,
                  sem=TRUCK, material=M("truck_body"), rho=paint)
        box_len = ln - cab - 0.25
        b.add_box((-ln / 2 + 0.02 + box_len / 2, 0.0, (1.05 + h) / 2), (box_len, w - 0.02,
                                                                        h - 1.05), 0.0,
                  sem=TRUCK, material=M("truck_body"), rho=cargo)
        b.add_box((0.0, 0.0, 0.8), (ln - 0.6, 1.0, 0.35), 0.0, sem=TRUCK,
                  material=M("pole_metal"), rho=0.15)
        _wheels(b, [xf - 1.1, -ln / 2 + 1.9, -ln / 2 + 0.85], w / 2 - 0.18, rw, 0.3, tyre)
        _plates_and_lights(b, ln, w, 0.7, retro, TRUCK)
        return b.build().with_labels(sem=TRUCK)

    return ObjectModel("truck", TRUCK, "Truck", (ln, w, h), make)


# ----------------------------------------------------------------------------- people


def pedestrian_model(rng: np.random.Generator, height: float | None = None) -> ObjectModel:
    """A walking person: two legs, torso, two arms and a head; legs and arms swing with the
    gait phase (amplitude 0 at phase 0 and pi: standing people use phase 0)."""
    h = float(height if height is not None else np.clip(rng.normal(1.74, 0.09), 1.5, 1.98))
    s = h / 1.75
    cloth_low, cloth_up = draw_rho(rng, "fabric"), draw_rho(rng, "fabric")
    skin = draw_rho(rng, "skin")
    hair = float(np.clip(rng.normal(0.15, 0.05), 0.03, 0.4))
    leg_len, torso_top = 0.47 * h, 0.80 * h
    half_w = 0.19 * s
    ln, w = 0.8, max(0.6, 2 * (half_w + 0.1) + 0.02)
    swing = 0.2 * s

    def make(phase: float) -> PrimitiveSet:
        a = swing * math.sin(phase)
        b = PrimitiveBuilder()
        for side, sign in ((-1, 1), (1, -1)):
            b.add_box((sign * a, side * 0.09 * s, leg_len / 2), (0.14 * s, 0.13 * s, leg_len),
                      0.0, sem=PERSON, material=M("fabric"), rho=cloth_low)
            b.add_box((-0.6 * sign * a, side * (half_w + 0.05), (0.47 * h + torso_top) / 2),
                      (0.09, 0.09, torso_top - 0.47 * h - 0.02), 0.0, sem=PERSON,
                      material=M("fabric"), rho=cloth_up)
        b.add_box((0.0, 0.0, (leg_len + torso_top) / 2), (0.24 * s, 2 * half_w,
                                                          torso_top - leg_len), 0.0,
                  sem=PERSON, material=M("fabric"), rho=cloth_up)
        b.add_cylinder(0.0, 0.0, torso_top, h - 0.2 * s, 0.05 * s, sem=PERSON,
                       material=M("skin"), rho=skin)
        b.add_ellipsoid((0.01, 0.0, h - 0.115 * s), (0.1 * s, 0.085 * s, 0.115 * s),
                        sem=PERSON, material=M("skin"), rho=skin)
        b.add_ellipsoid((-0.02, 0.0, h - 0.08 * s), (0.09 * s, 0.08 * s, 0.08 * s),
                        sem=PERSON, material=M("fabric"), rho=hair)
        return b.build()

    return ObjectModel("pedestrian", PERSON, "Pedestrian", (ln, w, h), make, animated=True,
                       stride=1.45 * s)


def cyclist_model(rng: np.random.Generator) -> ObjectModel:
    """A person riding a bicycle: two thin wheels, frame, handlebar, seat, and a rider whose
    legs pedal with the phase. The whole object is one SemanticKITTI bicyclist."""
    h = float(np.clip(rng.normal(1.75, 0.06), 1.6, 1.9))
    ln, w = 1.8, 0.62
    metal = draw_rho(rng, "bike_metal")
    tyre = draw_rho(rng, "tyre")
    cloth_low, cloth_up = draw_rho(rng, "fabric"), draw_rho(rng, "fabric")
    skin = draw_rho(rng, "skin")
    rw = 0.34

    def make(phase: float) -> PrimitiveSet:
        b = PrimitiveBuilder()
        for x in (-0.52, 0.52):
            b.add_ellipsoid((x, 0.0, rw), (rw, 0.025, rw), sem=BICYCLIST, material=M("tyre"),
                            rho=tyre)
        b.add_box((0.0, 0.0, 0.62), (0.95, 0.04, 0.05), 0.0, sem=BICYCLIST,
                  material=M("bike_metal"), rho=metal)
        b.add_box((0.12, 0.0, 0.48), (0.55, 0.04, 0.05), 0.0, sem=BICYCLIST,
                  material=M("bike_metal"), rho=metal)
        b.add_box((-0.18, 0.0, 0.85), (0.25, 0.14, 0.06), 0.0, sem=BICYCLIST,
                  material=M("fabric"), rho=0.1)
        b.add_cylinder(0.45, 0.0, 0.6, 1.0, 0.02, sem=BICYCLIST, material=M("bike_metal"),
                       rho=metal)
        b.add_box((0.45, 0.0, 1.02), (0.05, 0.56, 0.04), 0.0, sem=BICYCLIST,
                  material=M("bike_metal"), rho=metal)
        # rider: legs pedal (vertical offsets), torso leans forward (offset box), arms reach
        for side, sign in ((-1, 1), (1, -1)):
            lift = 0.1 * math.sin(phase) * sign
            b.add_box((-0.05 + 0.08 * sign * math.cos(phase), side * 0.11, 0.62 + lift / 2),
                      (0.13, 0.12, 0.5 - abs(lift)), 0.0, sem=BICYCLIST,
                      material=M("fabric"), rho=cloth_low)
            b.add_box((0.25, side * 0.2, 1.2), (0.42, 0.08, 0.08), 0.0, sem=BICYCLIST,
                      material=M("fabric"), rho=cloth_up)
        b.add_box((-0.02, 0.0, 0.88 + (h - 0.3 - 0.88) / 2), (0.3, 0.36, h - 0.3 - 0.88), 0.0,
                  sem=BICYCLIST, material=M("fabric"), rho=cloth_up)
        b.add_ellipsoid((0.12, 0.0, h - 0.12), (0.11, 0.09, 0.12), sem=BICYCLIST,
                        material=M("skin"), rho=skin)
        return b.build()

    return ObjectModel("cyclist", BICYCLIST, "Cyclist", (ln, w, h), make, animated=True,
                       stride=2.2 * 2.0)


def vehicle_model(rng: np.random.Generator, mix: tuple[float, float, float] = (0.8, 0.15, 0.05)
                  ) -> ObjectModel:
    """A random car, van or truck with probabilities ``mix``."""
    k = rng.choice(3, p=np.asarray(mix) / np.sum(mix))
    return (car_model, van_model, truck_model)[int(k)](rng)


# ----------------------------------------------------------------------------- static stuff


def add_building(b: PrimitiveBuilder, rng: np.random.Generator, center: tuple[float, float],
                 size: tuple[float, float], height: float, yaw: float = 0.0,
                 floor_height: float = 3.2) -> None:
    """A building: a box, on most buildings with a band of windows per floor on every facade
    (glass returns less and sometimes nothing); shops have no band on the ground floor."""
    wall = draw_rho(rng, "plaster")
    glass = draw_rho(rng, "window")
    lx, ly = size
    b.add_box((center[0], center[1], height / 2), (lx, ly, height), yaw, sem=BUILDING,
              material=M("plaster"), rho=wall)
    if rng.random() < 0.3:
        return
    c, s = math.cos(yaw), math.sin(yaw)
    n_floors = int(height // floor_height)
    first = int(rng.random() < 0.5)
    band_h = 0.25 * floor_height
    for f in range(first, n_floors):
        zc = f * floor_height + 0.5 * floor_height + band_h / 2
        if zc + band_h / 2 > height - 0.3:
            break
        for ax, half, other in ((0, lx / 2, ly), (1, ly / 2, lx)):
            for sign in (-1, 1):
                off = sign * (half + 0.01)
                ox, oy = (off, 0.0) if ax == 0 else (0.0, off)
                cx = center[0] + c * ox - s * oy
                cy = center[1] + s * ox + c * oy
                dims = (0.02, other - 1.0, band_h) if ax == 0 else (other - 1.0, 0.02, band_h)
                b.add_box((cx, cy, zc), dims, yaw, sem=BUILDING, material=M("window"),
                          rho=glass)


#: Tree crowns start at least this high [m], above every movable object but trucks.
CROWN_CLEARANCE = 2.6


def add_tree(b: PrimitiveBuilder, rng: np.random.Generator, x: float, y: float,
             height: float | None = None, max_crown: float = 4.0) -> None:
    """A tree: trunk cylinder and one or two porous ellipsoid crowns whose lowest point is
    at least :data:`CROWN_CLEARANCE` above the ground."""
    h = float(height if height is not None else rng.uniform(5.5, 11.0))
    h = max(h, CROWN_CLEARANCE + 2.0)
    crown_r = min(float(rng.uniform(0.22, 0.35) * h), (h - CROWN_CLEARANCE) / 2, max_crown)
    trunk_top = h - 1.6 * crown_r
    b.add_cylinder(x, y, 0.0, max(trunk_top + 0.4 * crown_r, 1.2),
                   float(rng.uniform(0.12, 0.3)), sem=TRUNK, material=M("bark"),
                   rho=draw_rho(rng, "bark"))
    leaf = draw_rho(rng, "foliage")
    zc = h - crown_r
    b.add_ellipsoid((x, y, zc), (crown_r, crown_r * rng.uniform(0.8, 1.0), crown_r),
                    float(rng.uniform(0, np.pi)), sem=VEGETATION, material=M("foliage"),
                    rho=leaf, porosity=0.3)
    if rng.random() < 0.6:
        r2 = crown_r * rng.uniform(0.5, 0.75)
        ang = rng.uniform(0, 2 * np.pi)
        b.add_ellipsoid((x + 0.6 * crown_r * np.cos(ang), y + 0.6 * crown_r * np.sin(ang),
                         zc - 0.2 * crown_r), (r2, r2, r2 * 0.9), sem=VEGETATION,
                        material=M("foliage"), rho=leaf, porosity=0.3)


def add_hedge(b: PrimitiveBuilder, rng: np.random.Generator, x0: float, y0: float, x1: float,
              y1: float, height: float = 1.3, thickness: float = 1.0) -> None:
    """A hedge along the segment (x0, y0)-(x1, y1)."""
    length = math.hypot(x1 - x0, y1 - y0)
    yaw = math.atan2(y1 - y0, x1 - x0)
    b.add_box(((x0 + x1) / 2, (y0 + y1) / 2, height / 2), (length, thickness, height), yaw,
              sem=VEGETATION, material=M("foliage"), rho=draw_rho(rng, "foliage"),
              porosity=0.1)


def add_bush(b: PrimitiveBuilder, rng: np.random.Generator, x: float, y: float,
             radius: float | None = None) -> None:
    """A bush: a porous ellipsoid sitting on the ground."""
    r = float(radius if radius is not None else rng.uniform(0.5, 1.4))
    h = r * float(rng.uniform(0.7, 1.1))
    b.add_ellipsoid((x, y, h * 0.9), (r, r * float(rng.uniform(0.7, 1.0)), h),
                    float(rng.uniform(0, np.pi)), sem=VEGETATION, material=M("foliage"),
                    rho=draw_rho(rng, "foliage"), porosity=0.15)


def add_lamp_post(b: PrimitiveBuilder, rng: np.random.Generator, x: float, y: float,
                  height: float = 7.0, arm_yaw: float = 0.0) -> None:
    """A street light: a pole and a lamp head on an arm."""
    rho = draw_rho(rng, "pole_metal")
    b.add_cylinder(x, y, 0.0, height, 0.09, sem=POLE, material=M("pole_metal"), rho=rho)
    c, s = math.cos(arm_yaw), math.sin(arm_yaw)
    b.add_box((x + 0.7 * c, y + 0.7 * s, height - 0.1), (1.4, 0.12, 0.1), arm_yaw, sem=POLE,
              material=M("pole_metal"), rho=rho)
    b.add_box((x + 1.3 * c, y + 1.3 * s, height - 0.25), (0.6, 0.3, 0.2), arm_yaw, sem=POLE,
              material=M("pole_metal"), rho=rho)


def add_sign(b: PrimitiveBuilder, rng: np.random.Generator, x: float, y: float,
             facing_yaw: float) -> None:
    """A traffic sign: a thin pole and a retroreflective plate facing ``facing_yaw``."""
    b.add_cylinder(x, y, 0.0, 2.6, 0.035, sem=POLE, material=M("pole_metal"),
                   rho=draw_rho(rng, "pole_metal"))
    b.add_box((x + 0.05 * math.cos(facing_yaw), y + 0.05 * math.sin(facing_yaw), 2.35),
              (0.03, 0.65, 0.65), facing_yaw, sem=TRAFFIC_SIGN, material=M("retroreflector"),
              rho=draw_rho(rng, "retroreflector"))


def add_fence(b: PrimitiveBuilder, rng: np.random.Generator, x0: float, y0: float, x1: float,
              y1: float, height: float = 1.8, porosity: float = 0.6) -> None:
    """A (porous) fence with posts every 3 m."""
    length = math.hypot(x1 - x0, y1 - y0)
    yaw = math.atan2(y1 - y0, x1 - x0)
    b.add_box(((x0 + x1) / 2, (y0 + y1) / 2, height / 2), (length, 0.04, height), yaw,
              sem=FENCE, material=M("fence"), rho=draw_rho(rng, "fence"), porosity=porosity)
    for k in range(int(length // 3.0) + 1):
        f = min(1.0, k * 3.0 / length)
        b.add_cylinder(x0 + f * (x1 - x0), y0 + f * (y1 - y0), 0.0, height, 0.04, sem=FENCE,
                       material=M("pole_metal"), rho=draw_rho(rng, "pole_metal"))


def add_sidewalk(b: PrimitiveBuilder, rng: np.random.Generator, x0: float, y0: float,
                 x1: float, y1: float, height: float = 0.13) -> None:
    """A raised sidewalk (its sides are the kerbs) over the axis-aligned rectangle."""
    b.add_box_between(x0, y0, 0.0, x1, y1, height, sem=SIDEWALK, material=M("concrete"),
                      rho=draw_rho(rng, "concrete"))
