"""Seeded scene builders: ``parking-lot`` (the paper's mapping experiment), ``street`` and a
small ``demo`` courtyard.

Every builder takes a seed and the recording's length and returns a
:class:`~dynmap.sim.world.World`; the same arguments give the same world. Moving objects are
scheduled so that nothing interpenetrates at any scan time: each candidate motion is tried
with a few start times and dropped if none is free of collisions with the static world, the
ego vehicle and the objects already placed.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from dynmap.sim import clutter as cl
from dynmap.sim import objects as ob
from dynmap.sim import roads as ro
from dynmap.sim.materials import draw_rho, material_id
from dynmap.sim.objects import ObjectModel
from dynmap.sim.shapes import GroundPatch, PrimitiveBuilder, PrimitiveSet
from dynmap.sim.trajectory import ChainMotion, Cruise, Motion, Path, PathMotion, Stationary
from dynmap.sim.world import (
    EGO_FOOTPRINT,
    Actor,
    World,
    boxes_overlap_3d_many,
    footprints_overlap_many,
    primitive_boxes,
    static_conflicts,
)

SCENES = ("parking-lot", "street", "demo")
SIDEWALK_HEIGHT = 0.13
M = material_id


class SceneBuilder:
    """Accumulates a world: static geometry first (:meth:`freeze_static`), then actors.

    Actors are only accepted when they do not collide (checked at every scan time, with a
    safety ``margin`` in metres, ``static_margin`` against the static world) with the static
    world, the ego vehicle or earlier actors.
    """

    def __init__(self, name: str, seed: int, duration: float, rate_hz: float = 10.0,
                 ego: Motion | None = None, margin: float = 0.25, static_margin: float = 0.05,
                 mount_height: float = 1.73) -> None:
        self.name = name
        self.seed = int(seed)
        self.rng = np.random.default_rng([seed, sum(map(ord, name))])
        self.duration = float(duration)
        self.times = np.arange(max(1, int(round(duration * rate_hz)))) / rate_hz
        self.b = PrimitiveBuilder()
        self.patches: list[GroundPatch] = []
        self.raised: list[tuple[float, float, float, float, float]] = []
        self.actors: list[Actor] = []
        self.ego = ego
        self.margin = margin
        self.static_margin = static_margin
        self.mount_height = mount_height
        self._static: PrimitiveSet | None = None
        self._boxes: list[np.ndarray] = []  # per actor: (T, 8) boxes at the scan times

    # --------------------------------------------------------------------- static world

    def patch(self, sem: int, material: str, center, size, yaw: float = 0.0,
              rho: float | None = None) -> None:
        rho = draw_rho(self.rng, material) if rho is None else rho
        self.patches.append(GroundPatch(sem, M(material), rho, tuple(center), tuple(size), yaw))

    def sidewalk(self, x0: float, y0: float, x1: float, y1: float,
                 height: float = SIDEWALK_HEIGHT) -> None:
        ob.add_sidewalk(self.b, self.rng, x0, y0, x1, y1, height)
        self.raised.append((min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1), height))

    def freeze_static(self) -> None:
        self._static = self.b.build()
        solid = self._static.ungrouped()  # group boxes are not surfaces: people walk under trees
        self._sboxes = primitive_boxes(solid)
        self._sbounds = solid.xy_bounds()
        self._stop = self._sboxes[:, 2] + self._sboxes[:, 5]
        if self.ego is not None:
            ex, ey, eyaw = self.ego.pose(self.times)
            hl, hw = EGO_FOOTPRINT[0] / 2, EGO_FOOTPRINT[1] / 2
            h = self.mount_height
            self._ego = np.stack([ex, ey, np.full_like(ex, h / 2), np.full_like(ex, hl),
                                  np.full_like(ex, hw), np.full_like(ex, h / 2), np.cos(eyaw),
                                  np.sin(eyaw)], axis=1)
        else:
            self._ego = np.zeros((0, 8))

    # --------------------------------------------------------------------- actors

    def _boxes_of(self, model: ObjectModel, motion: Motion, z: float) -> np.ndarray:
        x, y, yaw = motion.pose(self.times)
        ln, w, h = model.size
        n = len(self.times)
        return np.stack([np.asarray(x, float), np.asarray(y, float), np.full(n, z + h / 2),
                         np.full(n, ln / 2), np.full(n, w / 2), np.full(n, h / 2),
                         np.cos(yaw), np.sin(yaw)], axis=1)

    def _collides(self, boxes: np.ndarray, z: float, static_only_once: bool) -> bool:
        rows = boxes[:1] if static_only_once else boxes
        if static_conflicts(rows, z, self._sboxes, self._sbounds, self._stop,
                            self.static_margin).any():
            return True
        if len(self._ego) and footprints_overlap_many(boxes, self._ego, self.margin).any():
            return True
        if self._boxes:
            placed = np.stack(self._boxes)  # (A, T, 8)
            reach = placed[:, :, 3] + boxes[None, :, 3] + 2 * self.margin + 0.5
            near = ((np.abs(placed[:, :, 0] - boxes[None, :, 0]) < reach)
                    & (np.abs(placed[:, :, 1] - boxes[None, :, 1]) < reach))
            ai, ti = np.nonzero(near)
            if len(ai) and boxes_overlap_3d_many(boxes[ti], placed[ai, ti], self.margin).any():
                return True
        return False

    def add_actor(self, model: ObjectModel, motion: Motion, role: str, z: float = 0.0,
                  name: str = "") -> Actor | None:
        """Place an actor if it collides with nothing; returns it, or None if rejected."""
        if self._static is None:
            raise RuntimeError("call freeze_static() before adding actors")
        boxes = self._boxes_of(model, motion, z)
        if self._collides(boxes, z, static_only_once=isinstance(motion, Stationary)):
            return None
        actor = Actor(len(self.actors) + 1, model, motion, role, z, name or role)
        self.actors.append(actor)
        self._boxes.append(boxes)
        return actor

    def add_scheduled(self, model: ObjectModel, make_motion: Callable[[float], Motion],
                      role: str, start_times, z: float = 0.0, name: str = "") -> Actor | None:
        """Try ``make_motion(t0)`` for each start time in turn; keep the first that fits."""
        for t0 in start_times:
            actor = self.add_actor(model, make_motion(float(t0)), role, z, name)
            if actor is not None:
                return actor
        return None

    def build(self, ground_default: GroundPatch) -> World:
        if self._static is None:
            self.freeze_static()
        raised = np.array(self.raised, dtype=np.float64).reshape(-1, 5)
        return World(self.name, self._static, tuple(self.patches), ground_default,
                     tuple(self.actors), self.ego, self.duration, raised,
                     texture_seed=self.seed * 7919 + sum(map(ord, self.name)))


def _dashed_line(sb: SceneBuilder, x0: float, x1: float, y: float, dash: float = 3.0,
                 gap: float = 6.0, width: float = 0.12) -> None:
    x = x0
    while x + dash <= x1:
        sb.patch(ob.LANE_MARKING, "road_paint", (x + dash / 2, y), (dash, width))
        x += dash + gap


def _buildings_along(sb: SceneBuilder, x0: float, x1: float, y_front: float, side: int,
                     depth: tuple[float, float], height: tuple[float, float],
                     gap: tuple[float, float] = (0.0, 8.0), length: tuple[float, float] = (12,
                                                                                          32),
                     keep_out: list[tuple[float, float]] | None = None) -> None:
    """A row of buildings whose facades lie on y = y_front, extending away on ``side``,
    none across the ``keep_out`` x intervals."""
    rng = sb.rng
    x = x0 + rng.uniform(0, gap[1])
    while x < x1:
        ln = float(rng.uniform(*length))
        d = float(rng.uniform(*depth))
        h = float(rng.uniform(*height))
        yc = y_front + side * d / 2
        if keep_out and not _outside(x, x + ln, keep_out):
            x += 4.0
            continue
        ob.add_building(sb.b, rng, (x + ln / 2, yc), (ln, d), h)
        x += ln + float(rng.choice([0.0, rng.uniform(*gap)], p=[0.35, 0.65]))


# ----------------------------------------------------------------------------- parking lot

#: Parking-lot layout [m]: stalls along x, aisles along x at y = 0 and y = 17.
STALL_W, STALL_D, N_STALLS = 2.6, 5.0, 24
ROWS = {"S": (-9.0, -4.0), "M1": (4.0, 9.0), "M2": (10.5, 15.5), "N": (23.5, 28.5)}
AISLE_Y = (0.0, 19.5)
ISLAND = (9.0, 10.5)  # planted strip with a low hedge and the light poles between M1 and M2
LOT = (-9.0, -10.0, 71.4, 29.5)
X_WEST, X_EAST = -4.5, 66.0


def _stall_pose(row: str, k: int, model: ObjectModel, rng: np.random.Generator,
                nose_to_aisle: bool | None = None) -> tuple[float, float, float]:
    """Pose of a car parked in stall ``k`` of ``row`` (front near the aisle or the back)."""
    y0, y1 = ROWS[row]
    aisle_side = {"S": 1, "M1": -1, "M2": 1, "N": -1}[row]  # direction of the aisle in y
    ln = model.size[0]
    x = (k + 0.5) * STALL_W + rng.uniform(-0.12, 0.12)
    # keep the end away from the aisle 0.1-0.35 m inside the stall
    back = y0 if aisle_side > 0 else y1
    y = back + aisle_side * (ln / 2 + rng.uniform(0.1, 0.25))
    if nose_to_aisle is None:
        nose_to_aisle = bool(rng.random() < 0.3)
    yaw = (math.pi / 2 if aisle_side > 0 else -math.pi / 2)
    if not nose_to_aisle:
        yaw += math.pi
    yaw += math.radians(rng.uniform(-2.5, 2.5))
    return x, y, (yaw + math.pi) % (2 * math.pi) - math.pi


def parking_lot_ego(speed: float = 3.5) -> Motion:
    """The ego's loop through the lot: east along aisle 1, north, west along aisle 2."""
    path = Path.through([(5.0, 0.0), (X_EAST, 0.0), (X_EAST, AISLE_Y[1]),
                         (X_WEST + 0.5, AISLE_Y[1]), (X_WEST + 0.5, 0.0)], radius=5.0,
                        closed=True)
    return Cruise(path, speed)


def build_parking_lot(seed: int = 0, duration: float = 20.0, rate_hz: float = 10.0,
                      ego_speed: float = 3.5) -> World:
    """A campus parking lot: four rows of stalls with parked cars and vans, two aisles, a
    truck at the edge, cars that arrive and park or leave, pedestrians and a cyclist, kerbs
    and raised sidewalks, light poles, hedges, trees, a fence and buildings all around."""
    sb = SceneBuilder("parking-lot", seed, duration, rate_hz, ego=parking_lot_ego(ego_speed))
    rng = sb.rng
    x0, y0, x1, y1 = LOT
    # ground: lot asphalt (worn, repaired), stall lines, access road with its markings
    sb.patch(ob.PARKING, "lot_asphalt", ((x0 + x1) / 2, (y0 + y1) / 2), (x1 - x0, y1 - y0),
             rho=ro.asphalt_rho(rng) + 0.1)  # the lot's asphalt is paler than the road's
    sb.patches.extend(ro.surface_wear(rng, x0, x1, y0, y1, sem=ob.PARKING, per_100m2=0.3))
    for row, (ya, yb) in ROWS.items():
        for k in range(N_STALLS + 1):
            sb.patch(ob.LANE_MARKING, "road_paint", (k * STALL_W, (ya + yb) / 2),
                     (0.12, STALL_D))
        if row in ("S", "N"):
            yl = ya if row == "N" else yb
            sb.patch(ob.LANE_MARKING, "road_paint", (N_STALLS * STALL_W / 2, yl),
                     (N_STALLS * STALL_W, 0.1))
    sb.patch(ob.ROAD, "asphalt", (-50.0, 0.0), (82.0, 7.0), rho=ro.asphalt_rho(rng))
    sb.patches.extend(ro.surface_wear(rng, -90.0, -10.0, -3.5, 3.5))
    _dashed_line(sb, -90.0, -11.0, 0.0)
    sb.patches.extend(ro.zebra_crossing(rng, (-20.0, 0.0), 0.0, 7.0))
    # raised sidewalks around the lot (gap for the access road) and along the road
    sw = 3.0
    sb.sidewalk(x0 - sw, y0 - sw, x1 + sw, y0)
    sb.sidewalk(x0 - sw, y1, x1 + sw, y1 + sw)
    sb.sidewalk(x1, y0, x1 + sw, y1)
    sb.sidewalk(x0 - sw, y0, x0, -3.5)
    sb.sidewalk(x0 - sw, 3.5, x0, y1)
    sb.sidewalk(-90.0, 3.5, x0 - sw, 6.0)
    sb.sidewalk(-90.0, -6.0, x0 - sw, -3.5)
    for ya, yb in ((x0 - sw, x1 + sw), ):  # kerb stones where the sidewalks meet the lot
        ro.add_kerb(sb.b, rng, ya, y0, yb, y0, SIDEWALK_HEIGHT)
        ro.add_kerb(sb.b, rng, ya, y1, yb, y1, SIDEWALK_HEIGHT)
    ro.add_kerb(sb.b, rng, x1, y0, x1, y1, SIDEWALK_HEIGHT)
    for side in (-1, 1):
        ro.add_kerb(sb.b, rng, -90.0, side * 3.5, x0, side * 3.5, SIDEWALK_HEIGHT)
    # the island between the double rows: kerbed strip, low hedge with gaps, light poles
    yi = 0.5 * (ISLAND[0] + ISLAND[1])
    sb.sidewalk(0.0, ISLAND[0], N_STALLS * STALL_W, ISLAND[1])
    for xa_, xb_ in ((0.5, 12.0), (14.0, 25.0), (27.0, 38.0), (40.0, 51.0), (53.0, 61.9)):
        ob.add_hedge(sb.b, rng, xa_, yi, xb_, yi, height=float(rng.uniform(0.9, 1.3)),
                     thickness=0.8)
    for k in (5, 10, 15, 20):
        ob.add_lamp_post(sb.b, rng, k * STALL_W, yi, height=8.0, arm_yaw=math.pi / 2)
    for x in np.arange(-5.0, 72.0, 18.0):
        ob.add_lamp_post(sb.b, rng, float(x), y0 - 0.6, height=7.0, arm_yaw=math.pi / 2)
        ob.add_lamp_post(sb.b, rng, float(x) + 9.0, y1 + 0.6, height=7.0, arm_yaw=-math.pi / 2)
    for x in (-30.0, -55.0, -80.0):
        ob.add_lamp_post(sb.b, rng, x, 4.2, height=7.0, arm_yaw=-math.pi / 2)
    ob.add_sign(sb.b, rng, x0 - 1.0, -4.3, 0.0)
    ob.add_sign(sb.b, rng, x0 - 1.0, 4.3, math.pi)
    # hedges along the south, fence along the east, trees around
    # tall hedges close the lot to the north and south (and catch the upper beams)
    for xa, xb in ((x0 - sw, 18.0), (22.0, 48.0), (52.0, x1 + sw)):
        ob.add_hedge(sb.b, rng, xa, y0 - sw - 0.8, xb, y0 - sw - 0.8, height=float(
            rng.uniform(2.2, 3.2)), thickness=1.2)
        ob.add_hedge(sb.b, rng, xa, y1 + sw + 0.8, xb, y1 + sw + 0.8, height=float(
            rng.uniform(2.2, 3.2)), thickness=1.2)
    for side in (-1, 1):  # and line the access road
        ob.add_hedge(sb.b, rng, -90.0, side * 7.0, x0 - sw - 1.0, side * 7.0,
                     height=float(rng.uniform(1.8, 2.8)), thickness=1.0)
    ob.add_fence(sb.b, rng, x1 + sw + 3.0, y0 - 6.0, x1 + sw + 3.0, y1 + 6.0, height=3.0,
                 porosity=0.25)
    for x in np.arange(-8.0, 74.0, 9.0):
        if rng.random() < 0.8:
            ob.add_tree(sb.b, rng, float(x + rng.uniform(-1.5, 1.5)),
                        float(y1 + sw + rng.uniform(2.5, 4.5)))
    for y in np.arange(y0 - 4.0, y1 + 4.0, 3.5):  # and along the fence in the east
        if rng.random() < 0.7:
            ob.add_bush(sb.b, rng, float(x1 + sw + rng.uniform(1.0, 2.0)), float(y))
    for x in np.arange(-85.0, -14.0, 11.0):
        for side in (-1, 1):
            if rng.random() < 0.7:
                ob.add_tree(sb.b, rng, float(x + rng.uniform(-2, 2)),
                            float(side * rng.uniform(8.0, 10.5)))
    for _ in range(12):
        x, y = float(rng.uniform(-20, 85)), float(rng.choice([-1, 1]) * rng.uniform(0, 1))
        y = float(rng.uniform(-24.0, -17.0)) if y < 0 else float(rng.uniform(32.0, 37.0))
        ob.add_tree(sb.b, rng, x, y)
    # street furniture on the sidewalks (clear of the walkers' lines), bollards at the
    # entrance, a guard rail and poles along the access road, low walls before buildings
    for y_c, yaw in ((y1 + 2.55, -math.pi / 2), (y0 - 2.6, math.pi / 2)):
        for x in np.arange(x0 + rng.uniform(0, 6), x1, float(rng.uniform(7, 12))):
            if rng.random() < 0.7:
                cl.add_clutter(sb.b, rng, float(x), y_c, yaw, str(rng.choice(
                    ["wheelie_bin", "litter_bin", "bollard", "bench", "cabinet",
                     "bike_stand"])))
    for side in (-1, 1):
        for k in range(int(rng.integers(2, 5))):
            cl.add_bollard(sb.b, rng, x0 - 0.6 - 1.2 * k, side * 4.1)
    cl.add_guard_rail(sb.b, rng, -85.0, -6.3, float(rng.uniform(-50, -30)), -6.3)
    for x in np.arange(-84.0, -20.0, float(rng.uniform(25, 40))):
        cl.add_utility_pole(sb.b, rng, float(x), 6.3)
    for xa_ in np.arange(-8.0, 70.0, 20.0):
        if rng.random() < 0.4:
            cl.add_low_wall(sb.b, rng, float(xa_), y1 + sw + 5.0, float(xa_) + float(
                rng.uniform(6, 15)), y1 + sw + 5.0)
    # buildings: north, south and east bands, two blocks to the west
    _buildings_along(sb, -40.0, 100.0, y1 + sw + 6.0, 1, (12, 25), (8, 20))
    _buildings_along(sb, -40.0, 100.0, y0 - sw - 12.0, -1, (12, 25), (8, 18))
    for yc in (-12.0, 12.0, 32.0):
        ob.add_building(sb.b, rng, (x1 + sw + 16.0, yc), (12.0, float(rng.uniform(14, 19))),
                        float(rng.uniform(9, 16)))
    ob.add_building(sb.b, rng, (-32.0, 24.0), (24.0, 18.0), float(rng.uniform(8, 14)))
    ob.add_building(sb.b, rng, (-35.0, -24.0), (26.0, 18.0), float(rng.uniform(8, 14)))
    sb.freeze_static()

    # --- who is parked where; keep a few stalls free for arrivals and crossings
    stalls = [(row, k) for row in ROWS for k in range(N_STALLS)]
    free = set()
    target_row_n = int(rng.integers(5, 12))  # the arriving car's stall in row N
    free.update({("N", target_row_n), ("N", target_row_n - 1), ("N", target_row_n + 1)})
    leave_k = int(rng.integers(6, 16))  # the leaving car's stall in row M1
    cross_k = int(rng.integers(10, 20))  # a pedestrian walks through this empty stall in S
    free.update({("S", cross_k)})
    n = 0
    for row, k in stalls:
        if (row, k) in free or (row == "M1" and k == leave_k) or rng.random() > 0.7:
            continue
        model = ob.vehicle_model(rng, mix=(0.86, 0.14, 0.0))
        while model.size[0] > 4.95:  # must fit the stall
            model = ob.vehicle_model(rng, mix=(0.86, 0.14, 0.0))
        if sb.add_actor(model, Stationary(*_stall_pose(row, k, model, rng)), "parked",
                        name=f"parked {model.category} {row}{k}") is not None:
            n += 1
    truck = ob.truck_model(rng)
    sb.add_actor(truck, Stationary(x1 - truck.size[1] / 2 - 0.3, y0 + truck.size[0] / 2 + 0.3,
                                   math.pi / 2), "parked", name="parked truck")

    # --- the leaving car: parked in M1, backs out into aisle 1, drives west out of the lot
    car = ob.car_model(rng)
    px, py, _ = _stall_pose("M1", leave_k, car, rng, nose_to_aisle=False)

    def leaving(t0: float) -> Motion:
        back = Path.through([(px, py), (px, 2.0), (px + 5.0, 1.2)], radius=3.5)
        out = Path.through([(px + 5.0, 1.2), (px, 1.7), (x0, 1.75), (-95.0, 1.75)],
                           radius=4.0)
        return ChainMotion.sequence(t0, [(back, 1.2, True), (out, 5.0, False)], pause=1.0)

    sb.add_scheduled(car, leaving, "leaves", sb.rng.permutation(np.arange(1.0, 16.0, 1.0)),
                     name="leaving car")

    # --- the arriving car: from the access road, up the west cross aisle, parks in row N
    car = ob.car_model(rng)
    xk = (target_row_n + 0.5) * STALL_W
    y_stop = ROWS["N"][0] + car.size[0] / 2 + 0.3

    def arriving(t0: float) -> Motion:
        lane = AISLE_Y[1] - 1.5
        path = Path.through([(-32.0, -1.75), (X_WEST - 1.5, -1.75), (X_WEST - 1.5, lane),
                             (xk, lane), (xk, y_stop)], radius=4.5)
        return PathMotion(path, 5.0, t_start=t0, accel=1.5)

    sb.add_scheduled(car, arriving, "parks", [0.0, 1.0, 2.0, 3.0, 4.0, 6.0],
                     name="arriving car")

    # --- a car passing along the access road (seen from the lot)
    car = ob.vehicle_model(rng, mix=(0.7, 0.3, 0.0))
    sb.add_scheduled(car, lambda t0: Cruise(Path.through([(-12.0, 1.75), (-95.0, 1.75)]), 8.0,
                                            t_start=t0),
                     "moving", [3.0, 6.0, 9.0, 1.0], name="passing car")

    # --- pedestrians
    def walker(points, speed, t0, stop=None):
        path = Path.through(points, radius=1.0)
        return PathMotion(path, speed, t_start=t0, accel=1.0, s_stop=stop)

    s_edge = ROWS["S"][1] + 0.85
    for i, (pts, z, role) in enumerate([
        ([(-8.0, y1 + 1.5), (72.0, y1 + 1.5)], SIDEWALK_HEIGHT, "moving"),
        ([(70.0, y0 - 1.6), (-10.0, y0 - 1.6)], SIDEWALK_HEIGHT, "moving"),
        ([(58.0, s_edge), (2.0, s_edge)], 0.0, "moving"),
        ([(10.0, AISLE_Y[1] - 2.65), (60.0, AISLE_Y[1] - 2.65)], 0.0, "moving"),
        ([(-60.0, 4.8), (-12.0, 4.8)], SIDEWALK_HEIGHT, "moving"),
    ]):
        if rng.random() < 0.5:
            pts = pts[::-1]
        ped = ob.pedestrian_model(rng)
        speed = float(rng.uniform(1.1, 1.6))
        sb.add_scheduled(ped, lambda t0, p=pts, v=speed: walker(p, v, t0), role,
                         rng.permutation(np.arange(0.0, 12.0, 1.5)), z=z,
                         name=f"pedestrian {i}")
    # one walks out of a free stall in row S, crosses aisle 1 and stops by a car
    xc = (cross_k + 0.5) * STALL_W
    ped = ob.pedestrian_model(rng)
    cross = [(xc, ROWS["S"][0] + 1.0), (xc, s_edge), (xc + 1.0, ROWS["M1"][0] - 0.85),
             (xc + 9.0, ROWS["M1"][0] - 0.85)]
    path_len = Path.through(cross, radius=1.0).length
    sb.add_scheduled(ped, lambda t0: walker(cross, 1.3, t0, stop=path_len - 0.5), "stops",
                     rng.permutation(np.arange(0.0, 14.0, 1.0)), name="crossing pedestrian")
    # people standing around
    for x, y, z in ((X_WEST - 3.8, 10.0, 0.0), (30.0, y1 + 1.2, SIDEWALK_HEIGHT),
                    (-40.0, -4.9, SIDEWALK_HEIGHT)):
        ped = ob.pedestrian_model(rng)
        sb.add_actor(ped, Stationary(x, y, float(rng.uniform(-math.pi, math.pi))), "standing",
                     z=z, name="standing pedestrian")

    # --- a cyclist along aisle 2, down the west cross aisle, out along the access road
    bike = ob.cyclist_model(rng)
    route = [(69.3, AISLE_Y[1] + 1.0), (X_WEST - 1.8, AISLE_Y[1] + 1.0), (X_WEST - 1.8, 1.75),
             (-95.0, 1.75)]
    sb.add_scheduled(bike, lambda t0: PathMotion(Path.through(route, radius=4.0), 4.5,
                                                 t_start=t0, accel=1.0),
                     "moving", [0.0, 2.0, 4.0, 7.0, 10.0], name="cyclist")
    return sb.build(GroundPatch(ob.TERRAIN, M("grass"), 0.31, (0.0, 0.0), (1.0, 1.0)))


# ----------------------------------------------------------------------------- street

EGO_LANE_Y = -1.75
#: Street cross-section, |y| [m]: road to 3.5, bike lane to 5.3, parking lane to 7.6,
#: sidewalk to 11.6, facades at 11.8.
ROAD_HALF, BIKE_EDGE, PARK_EDGE, WALK_EDGE, FACADE = 3.5, 5.3, 7.6, 11.6, 11.8


#: Half width of a cross street's road [m] (a parking strip and a lane each way) and of
#: its sidewalks' outer edge.
CROSS_HALF, CROSS_WALK = 4.0, 6.5


def _outside(x0: float, x1: float, keep_out: list[tuple[float, float]]) -> bool:
    """Whether the interval x0..x1 misses every keep-out interval."""
    return all(x1 < a or x0 > b for a, b in keep_out)


def _street_frontage(sb: SceneBuilder, x0: float, x1: float, side: int,
                     keep_out: list[tuple[float, float]]) -> None:
    """Buildings along one side of the street: some right at the sidewalk, some set back
    behind front gardens (a hedge, a low wall or a fence at the sidewalk; bushes, bins,
    planters inside); gaps now and then; none across the cross streets."""
    rng = sb.rng
    x = x0
    while x < x1:
        ln = float(rng.uniform(12, 30))
        if not _outside(x, x + ln, keep_out):
            x += 4.0
            continue
        setback = 0.0 if rng.random() < 0.45 else float(rng.uniform(3.0, 9.0))
        depth, height = float(rng.uniform(12, 22)), float(rng.uniform(8, 22))
        y_front = side * (FACADE + setback)
        ob.add_building(sb.b, rng, (x + ln / 2, y_front + side * depth / 2), (ln, depth), height)
        if setback > 0:
            y_edge = side * (WALK_EDGE + 0.6)
            edge = rng.choice(4, p=[0.55, 0.2, 0.15, 0.1])
            if edge == 0:
                ob.add_hedge(sb.b, rng, x + 0.5, y_edge, x + ln - 0.5, y_edge,
                             height=float(rng.uniform(0.8, 1.7)),
                             thickness=float(rng.uniform(0.6, 1.0)))
            elif edge == 1:
                cl.add_low_wall(sb.b, rng, x + 0.3, y_edge, x + ln - 0.3, y_edge)
            elif edge == 2:
                ob.add_fence(sb.b, rng, x + 0.3, y_edge, x + ln - 0.3, y_edge,
                             height=float(rng.uniform(0.9, 1.6)), porosity=0.5)
            for _ in range(int(rng.integers(1, 4))):
                ob.add_bush(sb.b, rng, float(x + rng.uniform(1.5, ln - 1.5)),
                            side * float(WALK_EDGE + 1.5 + rng.uniform(0.0, setback - 1.0)))
            if setback > 3.5 and rng.random() < 0.5:  # bins in the front garden
                xb_ = float(x + rng.uniform(1.0, ln - 3.0))
                for k in range(int(rng.integers(1, 4))):
                    cl.add_wheelie_bin(sb.b, rng, xb_ + 0.75 * k, side * (WALK_EDGE + 1.4),
                                       -side * math.pi / 2)
        x += ln + float(rng.choice([rng.uniform(1.0, 5.0), rng.uniform(8.0, 16.0)],
                                   p=[0.7, 0.3]))


def _sidewalk_clutter(sb: SceneBuilder, x0: float, x1: float, side: int,
                      taken: list[float]) -> None:
    """Street furniture between the kerb and the trees (bollards, bins, benches, cabinets,
    bicycle stands, poles), clear of the trees, lamps and signs at ``taken`` x [m]."""
    rng = sb.rng
    x = x0 + float(rng.uniform(0, 8))
    taken_arr = np.asarray(taken) if taken else np.zeros(1) + 1e9
    while x < x1:
        if np.abs(taken_arr - x).min() > 1.6:
            if rng.random() < 0.25:  # bollards come in rows
                for k in range(int(rng.integers(2, 6))):
                    cl.add_bollard(sb.b, rng, x + 1.5 * k, side * (PARK_EDGE + 0.45))
                x += 9.0
                continue
            y = side * (PARK_EDGE + float(rng.uniform(0.75, 0.95)))
            cl.add_clutter(sb.b, rng, x, y, -side * math.pi / 2)  # its front to the road
        x += float(rng.uniform(6.0, 16.0))


def _cross_street(sb: SceneBuilder, xc: float, side: int, reach: float = 80.0) -> None:
    """The static part of a cross street at x = ``xc`` leaving the main street to ``side``:
    road with its own surface, centre line, sidewalks with kerbs, trees, a traffic light and
    a stop line at the junction."""
    rng = sb.rng
    y0, y1 = side * WALK_EDGE, side * (WALK_EDGE + reach)
    ym = (y0 + y1) / 2
    sb.patch(ob.ROAD, "asphalt", (xc, ym), (2 * CROSS_HALF, reach), rho=ro.asphalt_rho(rng))
    for k in np.arange(2.0, reach - 3.0, 9.0):
        sb.patch(ob.LANE_MARKING, "road_paint", (xc, y0 + side * (k + 1.5)), (0.12, 3.0))
    sb.patches.append(ro.stop_line(rng, (xc + side * CROSS_HALF / 2, y0 + side * 1.5),
                                   math.pi / 2, CROSS_HALF))
    sb.patches.extend(ro.surface_wear(rng, xc - CROSS_HALF, xc + CROSS_HALF, min(y0, y1),
                                      max(y0, y1)))
    for sx in (-1, 1):
        xa_, xb_ = xc + sx * CROSS_HALF, xc + sx * CROSS_WALK
        sb.sidewalk(min(xa_, xb_), min(y0, y1), max(xa_, xb_), max(y0, y1))
        ro.add_kerb(sb.b, rng, xa_, min(y0, y1), xa_, max(y0, y1), SIDEWALK_HEIGHT)
        for y in np.arange(WALK_EDGE + 6.0, WALK_EDGE + reach - 2.0, float(rng.uniform(9, 14))):
            if rng.random() < 0.7:
                ob.add_tree(sb.b, rng, xc + sx * (CROSS_HALF + 1.4), side * float(y),
                            float(rng.uniform(6.0, 10.0)), max_crown=2.0)
    ob.add_traffic_light(sb.b, rng, xc - side * (CROSS_HALF + 0.5), side * (WALK_EDGE + 0.6),
                         -side * math.pi / 2)


def _cross_traffic(sb: SceneBuilder, xc: float, side: int, reach: float = 80.0) -> None:
    """Cars parked along a cross street (from 15 m to its far end: many 20-60 m from the
    sensor), and a few driving in or out (stopping at the line before the junction)."""
    rng = sb.rng
    for sx in (-1, 1):
        y = WALK_EDGE + 4.0
        while y < WALK_EDGE + reach - 6.0:
            model = ob.vehicle_model(rng, mix=(0.85, 0.15, 0.0))
            ln = model.size[0]
            if rng.random() < 0.7:
                yaw = (math.pi / 2 if sx > 0 else -math.pi / 2) + math.radians(
                    rng.uniform(-3, 3))
                sb.add_actor(model, Stationary(xc + sx * 3.0, side * (y + ln / 2), yaw),
                             "parked", name=f"parked {model.category} (cross street)")
                y += ln + float(rng.uniform(0.8, 2.5))
            else:
                y += float(rng.uniform(3.0, 8.0))
    y_stop = side * (WALK_EDGE + 3.5)
    y_far = side * (WALK_EDGE + reach + 40.0)
    for k in range(int(rng.integers(1, 4))):
        model = ob.vehicle_model(rng, mix=(0.8, 0.15, 0.05))
        inbound = rng.random() < 0.5
        lane = xc + (side if inbound else -side) * 1.0  # keep right
        if inbound:  # towards the junction, stopping at the line
            path = Path.through([(lane, y_far), (lane, y_stop + side * model.size[0] / 2)])
        else:  # leaving the junction
            path = Path.through([(lane, y_stop + side * 6.0), (lane, y_far)])
        speed = float(rng.uniform(5, 9))
        sb.add_scheduled(model, lambda t0, p=path, v=speed: PathMotion(p, v, t_start=t0,
                                                                       accel=2.0),
                         "moving", [0.0, 2.0, 5.0, 9.0, 14.0],
                         name=f"{model.category} on a cross street {k}")


def build_street(seed: int = 0, duration: float = 20.0, rate_hz: float = 10.0,
                 ego_speed: float = 8.0) -> World:
    """A straight urban street: two lanes, bike lanes, parking lanes with parked cars and
    vans, raised sidewalks with kerbs, trees, street lights, signs and street furniture,
    zebra crossings, worn and repaired asphalt, rows of buildings and front gardens on both
    sides, cross streets with parked cars and traffic (objects 20-60 m away), traffic in
    both directions, cyclists and pedestrians."""
    length = ego_speed * duration
    xa, xb = -80.0, length + 130.0
    ego = Cruise(Path.through([(0.0, EGO_LANE_Y), (xb + 200.0, EGO_LANE_Y)]), ego_speed)
    sb = SceneBuilder("street", seed, duration, rate_hz, ego=ego)
    rng = sb.rng
    xm, lx = (xa + xb) / 2, xb - xa
    sb.patch(ob.ROAD, "asphalt", (xm, 0.0), (lx, 2 * BIKE_EDGE), rho=ro.asphalt_rho(rng))
    for side in (-1, 1):
        sb.patch(ob.PARKING, "lot_asphalt", (xm, side * (BIKE_EDGE + PARK_EDGE) / 2),
                 (lx, PARK_EDGE - BIKE_EDGE), rho=ro.asphalt_rho(rng) + 0.05)
    sb.patches.extend(ro.surface_wear(rng, xa, xb, -PARK_EDGE, PARK_EDGE))
    for side in (-1, 1):
        for y in (ROAD_HALF, BIKE_EDGE - 0.1):
            sb.patch(ob.LANE_MARKING, "road_paint", (xm, side * y), (lx, 0.12))
        sb.patches.append(ro.gutter(rng, xa, xb, side * (PARK_EDGE - 0.15)))
    _dashed_line(sb, xa, xb, 0.0)
    # cross streets: one side or both, every 110-170 m
    crossings: list[tuple[float, tuple[int, ...]]] = []
    x = float(rng.uniform(40.0, 80.0))
    while x < xb - 20.0:
        sides = (-1, 1) if rng.random() < 0.5 else (int(rng.choice([-1, 1])),)
        crossings.append((x, sides))
        x += float(rng.uniform(110.0, 170.0))
    for xc, _ in crossings:  # a zebra crossing just before each junction
        sb.patches.extend(ro.zebra_crossing(rng, (xc - CROSS_WALK - 3.0, 0.0), 0.0,
                                            2 * BIKE_EDGE))
    sb.sidewalk(xa, PARK_EDGE, xb, WALK_EDGE)
    sb.sidewalk(xa, -WALK_EDGE, xb, -PARK_EDGE)
    for side in (-1, 1):
        ro.add_kerb(sb.b, rng, xa, side * (PARK_EDGE + 0.09), xb, side * (PARK_EDGE + 0.09),
                    SIDEWALK_HEIGHT)
    for xc, sides in crossings:
        for side in sides:
            _cross_street(sb, xc, side)
    for side in (-1, 1):
        keep_out = [(xc - CROSS_WALK - 1.0, xc + CROSS_WALK + 1.0) for xc, sides in crossings
                    if side in sides]
        taken: list[float] = []
        x = xa + rng.uniform(0, 10)
        while x < xb:
            if rng.random() < 0.75:
                ob.add_tree(sb.b, rng, float(x), side * (PARK_EDGE + 1.6),
                            float(rng.uniform(6.0, 10.0)), max_crown=2.0)
                taken.append(float(x))
            x += float(rng.uniform(9.0, 15.0))
        for x in np.arange(xa + rng.uniform(0, 20), xb, 28.0):
            ob.add_lamp_post(sb.b, rng, float(x), side * (PARK_EDGE + 0.4), height=7.5,
                             arm_yaw=-side * math.pi / 2)
            taken.append(float(x))
        for x in np.arange(xa + rng.uniform(0, 60), xb, 70.0):
            ob.add_sign(sb.b, rng, float(x), side * (PARK_EDGE + 0.35),
                        0.0 if side < 0 else math.pi)
            taken.append(float(x))
        _sidewalk_clutter(sb, xa, xb, side, taken)
        _street_frontage(sb, xa - 20, xb + 20, side, keep_out)
        _buildings_along(sb, xa - 20, xb + 20, side * 40.0, side, (15, 30), (10, 30),
                         keep_out=[(a - 3.0, b + 3.0) for a, b in keep_out])
    sb.freeze_static()

    for xc, sides in crossings:
        for side in sides:
            _cross_traffic(sb, xc, side)
    # parked cars and vans on both parking lanes, facing the traffic direction
    y_park = (BIKE_EDGE + PARK_EDGE) / 2
    for side in (-1, 1):
        x = xa + 2.0
        while x < xb - 6:
            model = ob.vehicle_model(rng, mix=(0.82, 0.18, 0.0))
            ln = model.size[0]
            at_junction = any(abs(x + ln / 2 - xc) < CROSS_WALK + 2.0 + ln / 2
                              for xc, sides in crossings if side in sides)
            if rng.random() < 0.65 and not at_junction:
                yaw = 0.0 if side < 0 else math.pi
                pose = (x + ln / 2, side * (y_park + rng.uniform(-0.1, 0.1)),
                        yaw + math.radians(rng.uniform(-2, 2)))
                sb.add_actor(model, Stationary(*pose), "parked", name=f"parked {model.category}")
                x += ln + float(rng.uniform(0.8, 2.5))
            else:
                x += float(rng.uniform(3.0, 9.0))
    # traffic: same direction (ahead faster, behind slower), oncoming, cyclists
    lane = Path.through([(xa - 400.0, EGO_LANE_Y), (xb + 400.0, EGO_LANE_Y)])
    onc = Path.through([(xb + 400.0, -EGO_LANE_Y), (xa - 400.0, -EGO_LANE_Y)])
    for x_start, dv in ((float(rng.uniform(22, 35)), float(rng.uniform(0.2, 1.5))),
                        (float(rng.uniform(-30, -18)), -float(rng.uniform(0.3, 1.5)))):
        model = ob.vehicle_model(rng, mix=(0.75, 0.15, 0.1))
        sb.add_actor(model, Cruise(lane, ego_speed + dv, s0=x_start - (xa - 400.0)), "moving",
                     name="car in our lane")
    for i in range(int(rng.integers(5, 9))):
        model = ob.vehicle_model(rng, mix=(0.75, 0.15, 0.1))
        v = float(rng.uniform(7.0, 11.0))
        x_meet = float(rng.uniform(0.0, length + 60.0))
        t_meet = float(rng.uniform(0.0, duration))
        x_start = x_meet + v * t_meet  # where it must be at t = 0 to meet us at t_meet
        sb.add_actor(model, Cruise(onc, v, s0=(xb + 400.0) - x_start), "moving",
                     name=f"oncoming {model.category} {i}")
    y_bike = (ROAD_HALF + BIKE_EDGE) / 2
    for side, v in ((-1, 4.5), (1, 4.0), (-1, 5.0)):
        bike = ob.cyclist_model(rng)
        y = side * y_bike
        if side < 0:
            path = Path.through([(xa - 400.0, y), (xb + 400.0, y)])
            s0 = float(rng.uniform(15.0, 80.0)) - (xa - 400.0)
        else:
            path = Path.through([(xb + 400.0, y), (xa - 400.0, y)])
            s0 = (xb + 400.0) - float(rng.uniform(30.0, length + 40.0))
        sb.add_actor(bike, Cruise(path, v, s0=s0), "moving", name="cyclist")
    # pedestrians on the sidewalks, walking or standing
    for i in range(int(rng.integers(12, 20))):
        ped = ob.pedestrian_model(rng)
        side = float(rng.choice([-1, 1]))
        d = float(rng.choice([-1, 1]))
        # keep right on the sidewalk, so people walking towards each other pass
        lane_in, lane_out = (PARK_EDGE + 2.3, PARK_EDGE + 2.8), (PARK_EDGE + 3.1, PARK_EDGE + 3.6)
        y = side * float(rng.uniform(*lane_in) if d * side < 0 else rng.uniform(*lane_out))
        xs = float(rng.uniform(xa + 20, xb - 20))
        if rng.random() < 0.25:
            sb.add_actor(ped, Stationary(xs, y, float(rng.uniform(-math.pi, math.pi))),
                         "standing", z=SIDEWALK_HEIGHT, name=f"standing pedestrian {i}")
            continue
        path = Path.through([(xs, y), (xs + d * 200.0, y)])
        sb.add_actor(ped, Cruise(path, float(rng.uniform(1.1, 1.6))), "moving",
                     z=SIDEWALK_HEIGHT, name=f"pedestrian {i}")
    return sb.build(GroundPatch(ob.TERRAIN, M("grass"), 0.31, (0.0, 0.0), (1.0, 1.0)))


# ----------------------------------------------------------------------------- demo


def build_demo(seed: int = 0, duration: float = 0.1, rate_hz: float = 10.0) -> World:
    """A small courtyard for the packaged demo scan: ground, walls, a few cars, a person,
    a cyclist, a tree and a pole. The sensor stands still at the origin facing +x."""
    ego = Stationary(0.0, 0.0, 0.0)
    sb = SceneBuilder("demo", seed, duration, rate_hz, ego=ego)
    rng = sb.rng
    sb.patch(ob.PARKING, "lot_asphalt", (5.0, 0.0), (60.0, 30.0))
    sb.patch(ob.ROAD, "asphalt", (5.0, 0.0), (60.0, 7.0))
    _dashed_line(sb, -25.0, 35.0, 0.0)
    sb.sidewalk(-25.0, 9.0, 35.0, 12.0)
    sb.sidewalk(-25.0, -12.0, 35.0, -9.0)
    ob.add_building(sb.b, rng, (5.0, 19.0), (60.0, 14.0), 12.0)
    ob.add_building(sb.b, rng, (5.0, -19.0), (60.0, 14.0), 9.0)
    ob.add_building(sb.b, rng, (42.0, 0.0), (14.0, 52.0), 15.0)
    ob.add_building(sb.b, rng, (-32.0, 0.0), (14.0, 52.0), 10.0)
    ob.add_tree(sb.b, rng, 14.0, 10.5, 8.0)
    ob.add_tree(sb.b, rng, -9.0, -10.5, 7.0)
    ob.add_lamp_post(sb.b, rng, 6.0, -9.6, 7.0, math.pi / 2)
    ob.add_sign(sb.b, rng, 22.0, -9.5, math.pi)
    for side in (-1, 1):
        ro.add_kerb(sb.b, rng, -25.0, side * 9.0, 35.0, side * 9.0, SIDEWALK_HEIGHT)
    ob.add_hedge(sb.b, rng, -20.0, 11.2, -10.0, 11.2, height=1.2, thickness=0.8)
    ob.add_bush(sb.b, rng, 28.0, 10.8)
    cl.add_bench(sb.b, rng, -4.0, -10.6, math.pi / 2)
    cl.add_wheelie_bin(sb.b, rng, 18.0, 11.1, -math.pi / 2)
    for k in range(3):
        cl.add_bollard(sb.b, rng, 30.0 + 1.5 * k, -9.5)
    sb.patches.extend(ro.surface_wear(rng, -25.0, 35.0, -9.0, 9.0))
    sb.freeze_static()
    for x, y, yaw in ((8.0, 5.6, 0.0), (14.5, 5.5, 0.05), (-6.0, 5.7, math.pi),
                      (10.0, -5.8, math.pi), (25.0, -5.5, 0.0), (-12.0, -5.6, 0.0)):
        model = ob.vehicle_model(rng, mix=(0.8, 0.2, 0.0))
        sb.add_actor(model, Stationary(x, y, yaw), "parked", name=f"parked {model.category}")
    sb.add_actor(ob.truck_model(rng), Stationary(24.0, 5.4, math.pi), "parked",
                 name="parked truck")
    sb.add_actor(ob.pedestrian_model(rng), Stationary(6.0, -2.6, 1.2), "standing",
                 name="pedestrian")
    sb.add_actor(ob.pedestrian_model(rng), Stationary(3.0, 10.5, 0.0), "standing",
                 z=SIDEWALK_HEIGHT, name="pedestrian on the sidewalk")
    sb.add_actor(ob.cyclist_model(rng), Stationary(-8.0, 2.0, math.pi), "standing",
                 name="cyclist")
    return sb.build(GroundPatch(ob.TERRAIN, M("grass"), 0.31, (0.0, 0.0), (1.0, 1.0)))


def build_scene(name: str, seed: int = 0, duration: float = 20.0,
                rate_hz: float = 10.0) -> World:
    """Build scene ``name`` (one of :data:`SCENES`)."""
    if name == "parking-lot":
        return build_parking_lot(seed, duration, rate_hz)
    if name == "street":
        return build_street(seed, duration, rate_hz)
    if name == "demo":
        return build_demo(seed, duration, rate_hz)
    raise ValueError(f"unknown scene {name!r}; known: {', '.join(SCENES)}")
