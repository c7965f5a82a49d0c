"""Composite objects built from primitives: vehicles, people, cyclists, and static structures.

Movable objects are :class:`ObjectModel` s described in their own frame: origin at the bottom
centre of their bounding box, x forward (length), y to the left (width), z up. Every part lies
inside the box ``[-l/2, l/2] x [-w/2, w/2] x [0, h]``, so the box is an exact label. People
and cyclists are animated: their parts depend on a gait phase [rad]. Shapes come from
:mod:`dynmap.sim.vehicles` (curved car bodies) and :mod:`dynmap.sim.people`.

To put an object into another scan: ``model, shape = object_shape("car", pose, rng)``, then
``hits = shape.cast(origins, dirs)`` and ``returns, sem, inst = measure_hits(hits, dirs,
shape.prims, ring, rng)`` (:func:`dynmap.sim.lidar.measure_hits`).

Static structures (buildings, trees, poles, signs, hedges, fences, raised sidewalks) are added
straight into a :class:`~dynmap.sim.shapes.PrimitiveBuilder` in world coordinates.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dynmap.sim import people as ppl
from dynmap.sim import vehicles as vh
from dynmap.sim.materials import draw_rho, material_id
from dynmap.sim.raycast import PlacedShape
from dynmap.sim.shapes import PrimitiveBuilder, PrimitiveSet
from dynmap.sim.vegetation import (  # noqa: F401  (the scenes' one place for static things)
    CROWN_CLEARANCE,
    add_bush,
    add_hedge,
    add_tree,
)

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


CAR_STYLES = ("small", "sedan", "hatchback", "estate", "suv")
CAR_STYLE_MIX = (0.22, 0.28, 0.24, 0.1, 0.16)


def _later(rng: np.random.Generator, build: Callable[[np.random.Generator], PrimitiveSet]
           ) -> Callable[[float], PrimitiveSet]:
    """Parts built on first use from a seed drawn now: the caller's random stream moves on
    by one draw whether or not the model is ever placed (scenes try many)."""
    seed = int(rng.integers(1 << 62))
    return lambda _phase: build(np.random.default_rng(seed))


def car_model(rng: np.random.Generator, style: str | None = None) -> ObjectModel:
    """A passenger car with a curved body (:mod:`dynmap.sim.vehicles`): ``style`` one of
    :data:`CAR_STYLES` (random when None)."""
    style = style or str(rng.choice(CAR_STYLES, p=CAR_STYLE_MIX))
    ln, w, h = (float(rng.uniform(*r)) for r in vh.SIZES[style])
    return ObjectModel("car", CAR, "Car", (ln, w, h),
                       _later(rng, lambda r: vh.car_parts(r, style, ln, w, h)))


def van_model(rng: np.random.Generator) -> ObjectModel:
    """A van: tall body, short bonnet, steep windscreen, glass only in the cab."""
    ln, w, h = (float(rng.uniform(*r)) for r in vh.SIZES["van"])
    return ObjectModel("van", CAR, "Van", (ln, w, h),
                       _later(rng, lambda r: vh.car_parts(r, "van", ln, w, h)))


def truck_model(rng: np.random.Generator) -> ObjectModel:
    """A box truck: lofted cab with windscreen, chassis, cargo box, three axles."""
    ln, w, h = float(rng.uniform(6.5, 10.0)), float(rng.uniform(2.3, 2.5)), float(
        rng.uniform(2.9, 3.6))
    return ObjectModel("truck", TRUCK, "Truck", (ln, w, h),
                       _later(rng, lambda r: vh.truck_parts(r, ln, w, h)))


# ----------------------------------------------------------------------------- people


def pedestrian_model(rng: np.random.Generator, height: float | None = None) -> ObjectModel:
    """A person (:mod:`dynmap.sim.people`: jointed limbs, adult or child, clothes, maybe a
    backpack or bag). At gait phase 0 the person stands in one of a few poses (standing
    people and walkers before they start); at any other phase they walk."""
    body = ppl.random_body(rng, height)
    s = body.height / 1.75

    def make(phase: float) -> PrimitiveSet:
        return ppl.pedestrian_parts(body, phase, walking=phase != 0.0)

    return ObjectModel("pedestrian", PERSON, "Pedestrian", ppl.pedestrian_box(body), make,
                       animated=True, stride=1.45 * s)


def cyclist_model(rng: np.random.Generator) -> ObjectModel:
    """A person riding a bicycle whose legs follow the pedals with the phase. The whole
    object is one SemanticKITTI bicyclist."""
    body = ppl.random_body(rng, float(np.clip(rng.normal(1.75, 0.06), 1.6, 1.9)))
    return ObjectModel("cyclist", BICYCLIST, "Cyclist", ppl.cyclist_box(body),
                       lambda phase: ppl.cyclist_parts(body, phase), animated=True,
                       stride=2.2 * 2.0)


#: Movable object classes :func:`make_object` builds.
OBJECT_CLASSES = ("car", "van", "truck", "pedestrian", "cyclist")


def make_object(category: str, rng: np.random.Generator, **kwargs) -> ObjectModel:
    """A random movable object of ``category`` (one of :data:`OBJECT_CLASSES`); keyword
    arguments go to its builder (``style`` for cars, ``height`` for pedestrians)."""
    builders = {"car": car_model, "van": van_model, "truck": truck_model,
                "pedestrian": pedestrian_model, "cyclist": cyclist_model}
    if category not in builders:
        raise ValueError(f"unknown object class {category!r}; known: "
                         + ", ".join(OBJECT_CLASSES))
    return builders[category](rng, **kwargs)


def object_shape(category: str, pose: np.ndarray, rng: np.random.Generator, *,
                 phase: float = 0.0, instance: int = 1, **kwargs
                 ) -> tuple[ObjectModel, PlacedShape]:
    """A random object of ``category`` at ``pose``, ready for the ray caster.

    This is how objects are put into other scans (real ones included): cast the scan's
    beams with ``shape.cast(origins, dirs)`` (:class:`~dynmap.sim.raycast.PlacedShape`) and
    turn the hits into what the sensor reports with :func:`dynmap.sim.lidar.measure_hits`.

    Args:
        category: one of :data:`OBJECT_CLASSES`.
        pose: (4, 4) rigid transform from the object's frame (origin at the bottom centre
            of its bounding box, x forward, z up) to the rays' frame, e.g. the sensor's.
        rng: draws the object (the same generator state gives the same object).
        phase: gait or pedal phase [rad] of people and cyclists (0: a person stands).
        instance: instance id written into every primitive.

    Returns:
        the :class:`ObjectModel` (``size`` (l, w, h) [m], ``kitti_type``, ``sem``: the
        SemanticKITTI class, static id) and the placed shape (its primitives labelled with
        ``model.sem`` and ``instance``; the bounding box is ``model.size`` about the origin
        of the object's frame, see :func:`object_box`).
    """
    model = make_object(category, rng, **kwargs)
    prims = model.shape(phase).with_labels(inst=instance)
    return model, PlacedShape.at(prims, pose)


def object_box(model: ObjectModel, pose: np.ndarray) -> np.ndarray:
    """(8,) BOX row ``cx, cy, cz, l/2, w/2, h/2, cos yaw, sin yaw`` of the object's bounding
    box in the pose's target frame (yaw from the pose's x axis; a label box, like KITTI's,
    keeps no pitch or roll)."""
    pose = np.asarray(pose, dtype=np.float64)
    ln, w, h = model.size
    c = pose[:3, :3] @ np.array([0.0, 0.0, h / 2]) + pose[:3, 3]
    yaw = math.atan2(pose[1, 0], pose[0, 0])
    return np.array([c[0], c[1], c[2], ln / 2, w / 2, h / 2, math.cos(yaw), math.sin(yaw)])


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


def add_traffic_light(b: PrimitiveBuilder, rng: np.random.Generator, x: float, y: float,
                      facing_yaw: float) -> None:
    """A traffic light: a pole and a signal head facing ``facing_yaw`` at 2.5-3.4 m."""
    rho = draw_rho(rng, "pole_metal")
    start = len(b)
    b.add_cylinder(x, y, 0.0, 3.4, 0.07, sem=POLE, material=M("pole_metal"), rho=rho)
    c, s = math.cos(facing_yaw), math.sin(facing_yaw)
    b.add_box((x + 0.2 * c, y + 0.2 * s, 2.95), (0.25, 0.35, 0.9), facing_yaw,
              sem=TRAFFIC_SIGN, material=M("plastic"), rho=draw_rho(rng, "plastic"))
    b.add_box((x + 0.335 * c, y + 0.335 * s, 2.95), (0.02, 0.2, 0.7), facing_yaw,
              sem=TRAFFIC_SIGN, material=M("retroreflector"), rho=0.5)
    b.group_from(start)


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
