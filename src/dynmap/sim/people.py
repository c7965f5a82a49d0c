"""People and cyclists with jointed limbs: thighs, shins, upper arms and forearms are
tapered tubes (triangle meshes) that tilt with the pose, torso and head are ellipsoids.

Walking people swing their legs and arms with the gait phase (hips flex, knees bend in the
swing, the arms counter-swing); standing people keep one of a few poses (arms hanging, a
hand at the face as with a phone, hands in the pockets) with their feet a little apart.
Adults and children, slim and broad, some with a backpack or a bag. A cyclist's legs follow
the pedals round the crank, the torso leans to the handlebar, the bicycle has thin ring
wheels and a tube frame. Object frame as in :mod:`dynmap.sim.objects`: origin at the bottom
centre of the bounding box, x forward; every part stays inside the box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dynmap.sim.materials import draw_rho, material_id
from dynmap.sim.meshes import add_tube, ring_strip
from dynmap.sim.shapes import PrimitiveBuilder, PrimitiveSet

PERSON, BICYCLIST = 30, 31
M = material_id


def _knee(hip: np.ndarray, foot: np.ndarray, thigh: float, shin: float) -> np.ndarray:
    """Knee of a two-segment leg from ``hip`` to ``foot`` [m], bent forward (+x) in the
    x-z plane (a stretched leg is straight)."""
    dx, dz = foot[0] - hip[0], foot[2] - hip[2]
    dist = math.hypot(dx, dz)
    ux, uz = dx / dist, dz / dist
    d = min(max(dist, abs(thigh - shin) + 1e-6), thigh + shin - 1e-6)
    a = math.acos(float(np.clip((thigh ** 2 + d ** 2 - shin ** 2) / (2 * thigh * d), -1, 1)))
    best = None
    for sgn in (1.0, -1.0):
        c, s = math.cos(sgn * a), math.sin(sgn * a)
        kx, kz = c * ux - s * uz, s * ux + c * uz
        if best is None or kx > best[0]:
            best = (kx, kz)
    return np.array([hip[0] + thigh * best[0], 0.5 * (hip[1] + foot[1]),
                     hip[2] + thigh * best[1]])


@dataclass(frozen=True)
class Body:
    """Proportions and looks of one person [m]."""

    height: float
    shoulder: float  # half width at the shoulders
    hip: float  # half width at the hips
    limb: float  # thigh radius
    cloth_low: float
    cloth_up: float
    skin: float
    hair: float
    backpack: bool
    bag: bool
    coat: bool
    pose: str  # standing pose: "hang", "phone", "pockets"


def random_body(rng: np.random.Generator, height: float | None = None) -> Body:
    """An adult (90 %) or a child; slim or broad; clothes, backpack, bag or coat."""
    if height is None:
        child = rng.random() < 0.1
        height = float(rng.uniform(1.05, 1.45) if child else np.clip(rng.normal(1.73, 0.09),
                                                                     1.5, 1.98))
    s = height / 1.75
    broad = float(rng.uniform(0.9, 1.15))
    return Body(height=float(height), shoulder=0.2 * s * broad, hip=0.16 * s * broad,
                limb=0.075 * s * broad, cloth_low=draw_rho(rng, "fabric"),
                cloth_up=draw_rho(rng, "fabric"), skin=draw_rho(rng, "skin"),
                hair=float(np.clip(rng.normal(0.15, 0.05), 0.03, 0.4)),
                backpack=bool(rng.random() < 0.2), bag=bool(rng.random() < 0.2),
                coat=bool(rng.random() < 0.3),
                pose=str(rng.choice(["hang", "phone", "pockets"], p=[0.6, 0.2, 0.2])))


def pedestrian_parts(body: Body, phase: float, walking: bool) -> PrimitiveSet:
    """A person at gait ``phase`` [rad] (``walking``) or standing in ``body.pose``."""
    h = body.height
    s = h / 1.75
    b = PrimitiveBuilder()
    fab, skin = M("fabric"), M("skin")
    hip_z, thigh, shin = 0.53 * h, 0.245 * h, 0.25 * h
    sh_z = 0.815 * h
    up_arm, fore = 0.17 * h, 0.16 * h
    for side, sign in ((1, 1.0), (-1, -1.0)):  # left leg leads at phase pi/2
        y = side * 0.09 * s
        if walking:
            swing = math.sin(phase) * sign
            foot = np.array([0.24 * s * swing, y, 0.05])
            lift = max(0.0, math.cos(phase) * sign) * 0.08 * s  # the swinging foot lifts
            foot[2] += lift
        else:
            foot = np.array([0.0, side * 0.13 * s, 0.05])
        hip = np.array([0.0, y, hip_z])
        knee = _knee(hip, foot, thigh, shin)
        add_tube(b, hip, knee, body.limb, 0.82 * body.limb, sem=PERSON, material=fab,
                 rho=body.cloth_low)
        add_tube(b, knee, foot, 0.8 * body.limb, 0.55 * body.limb, sem=PERSON, material=fab,
                 rho=body.cloth_low)
        b.add_box((foot[0] + 0.04 * s, foot[1], 0.04 + (lift if walking else 0.0)),
                  (0.2 * s, 0.09 * s, 0.08), 0.0, sem=PERSON, material=fab, rho=0.1)
        # arms: counter-swing when walking, the standing pose otherwise
        shoulder = np.array([0.0, side * (body.shoulder + 0.03), sh_z])
        if walking:
            a = -0.35 * math.sin(phase) * sign
            elbow = shoulder + up_arm * np.array([math.sin(a), 0.0, -math.cos(a)])
            hand = elbow + fore * np.array([math.sin(a + 0.3), 0.0, -math.cos(a + 0.3)])
        elif body.pose == "phone" and side == 1:
            elbow = shoulder + np.array([0.06, 0.0, -up_arm])
            hand = np.array([0.12 * s, 0.08 * s, sh_z + 0.12 * s])
        elif body.pose == "pockets":
            elbow = shoulder + np.array([-0.05, side * 0.06, -up_arm])
            hand = np.array([0.05, side * (body.hip + 0.04), hip_z + 0.02])
        else:
            elbow = shoulder + np.array([0.0, side * 0.03, -up_arm])
            hand = elbow + np.array([0.03, 0.0, -fore])
        arm_r = 0.55 * body.limb
        add_tube(b, shoulder, elbow, arm_r, 0.85 * arm_r, sem=PERSON, material=fab,
                 rho=body.cloth_up)
        add_tube(b, elbow, hand, 0.8 * arm_r, 0.6 * arm_r, sem=PERSON, material=skin,
                 rho=body.skin)
    # torso: pelvis and chest, a coat reaches down over the thighs
    b.add_ellipsoid((0.0, 0.0, hip_z + 0.05 * h), (0.12 * s, body.hip + 0.02, 0.09 * h),
                    sem=PERSON, material=fab, rho=body.cloth_low)
    b.add_ellipsoid((0.0, 0.0, 0.7 * h), (0.13 * s, body.shoulder, 0.14 * h), sem=PERSON,
                    material=fab, rho=body.cloth_up)
    if body.coat:
        b.add_ellipsoid((0.0, 0.0, 0.56 * h), (0.14 * s, body.hip + 0.05, 0.16 * h),
                        sem=PERSON, material=fab, rho=body.cloth_up)
    b.add_cylinder(0.0, 0.0, 0.83 * h, 0.885 * h, 0.05 * s, sem=PERSON, material=skin,
                   rho=body.skin)
    b.add_ellipsoid((0.01, 0.0, h - 0.11 * s), (0.1 * s, 0.085 * s, 0.11 * s), sem=PERSON,
                    material=skin, rho=body.skin)
    b.add_ellipsoid((-0.02, 0.0, h - 0.075 * s), (0.09 * s, 0.08 * s, 0.075 * s),
                    sem=PERSON, material=fab, rho=body.hair)
    if body.backpack:
        b.add_box((-0.2 * s, 0.0, 0.66 * h), (0.16 * s, 0.3 * s, 0.36 * s), 0.0, sem=PERSON,
                  material=fab, rho=body.cloth_low)
    if body.bag:
        b.add_box((0.0, -(body.hip + 0.1), hip_z), (0.26 * s, 0.1, 0.24 * s), 0.0,
                  sem=PERSON, material=fab, rho=float(np.clip(body.cloth_up * 0.7, 0, 1)))
    return b.build()


def pedestrian_box(body: Body) -> tuple[float, float, float]:
    """(length, width, height) [m] of the box that holds a person in every pose."""
    s = body.height / 1.75
    return (float(np.clip(0.9 * s, 0.6, 1.0)), float(np.clip(0.72 * s, 0.5, 0.8)),
            body.height)


def cyclist_parts(body: Body, phase: float) -> PrimitiveSet:
    """A person riding a bicycle, the pedals at crank angle ``phase`` [rad]."""
    h = body.height
    s = h / 1.75
    b = PrimitiveBuilder()
    fab, skin = M("fabric"), M("skin")
    metal, tyre = M("bike_metal"), M("tyre")
    rw = 0.34
    metal_rho = float(np.clip(body.cloth_up * 0.8 + 0.05, 0.05, 0.6))
    for x in (-0.52, 0.52):
        v, f = ring_strip((x, 0.0, rw), rw, 0.05)
        start = len(b)
        b.add_mesh(v, f, sem=BICYCLIST, material=tyre, rho=0.06)
        b.group_from(start)
    crank = np.array([0.0, 0.0, 0.3])
    seat = np.array([-0.18, 0.0, 0.86])
    bar = np.array([0.42, 0.0, 1.0])
    for p0, p1 in ((crank, seat), (crank, [0.38, 0.0, 0.72]), (seat + [0.02, 0, -0.06],
                                                                  [0.38, 0.0, 0.8]),
                   ([0.38, 0.0, 0.8], [0.52, 0.0, rw]), (crank, [-0.52, 0.0, rw]),
                   (seat + [0.0, 0, -0.04], [-0.52, 0.0, rw]), ([0.38, 0.0, 0.8], bar)):
        add_tube(b, p0, p1, 0.02, 0.02, sem=BICYCLIST, material=metal, rho=metal_rho, sides=4)
    b.add_box((bar[0], 0.0, bar[2] + 0.02), (0.05, 0.56, 0.04), 0.0, sem=BICYCLIST,
              material=metal, rho=metal_rho)
    b.add_box((seat[0], 0.0, seat[2] + 0.03), (0.25, 0.14, 0.05), 0.0, sem=BICYCLIST,
              material=fab, rho=0.1)
    # rider: hips over the seat, feet on the pedals, torso leaning to the bar
    hip_z = seat[2] + 0.08
    thigh, shin = 0.245 * h, 0.25 * h
    for side, sign in ((1, 0.0), (-1, math.pi)):
        a = phase + sign
        pedal = crank + np.array([0.17 * math.cos(a), side * 0.12, 0.17 * math.sin(a)])
        hip = np.array([seat[0], side * 0.1, hip_z])
        reach = min(np.linalg.norm(pedal - hip), thigh + shin - 0.01)
        foot = hip + (pedal - hip) / np.linalg.norm(pedal - hip) * reach
        knee = _knee(hip, foot, thigh, shin)
        add_tube(b, hip, knee, body.limb, 0.8 * body.limb, sem=BICYCLIST, material=fab,
                 rho=body.cloth_low)
        add_tube(b, knee, foot, 0.75 * body.limb, 0.5 * body.limb, sem=BICYCLIST,
                 material=fab, rho=body.cloth_low)
        shoulder = np.array([0.12, side * body.shoulder, hip_z + 0.5 * s])
        hand = np.array([bar[0] - 0.02, side * 0.24, bar[2] + 0.04])
        elbow = 0.5 * (shoulder + hand) + np.array([-0.02, side * 0.02, 0.05])
        add_tube(b, shoulder, elbow, 0.045 * s, 0.04 * s, sem=BICYCLIST, material=fab,
                 rho=body.cloth_up)
        add_tube(b, elbow, hand, 0.04 * s, 0.03 * s, sem=BICYCLIST, material=skin,
                 rho=body.skin)
    neck = np.array([0.16, 0.0, hip_z + 0.56 * s])
    add_tube(b, [seat[0] + 0.02, 0.0, hip_z + 0.02], neck, 0.13 * s, 0.15 * s,
             sem=BICYCLIST, material=fab, rho=body.cloth_up, sides=8)
    head_z = min(neck[2] + 0.17 * s, h - 0.11 * s)
    b.add_ellipsoid((neck[0] + 0.06, 0.0, head_z), (0.11 * s, 0.09 * s, 0.11 * s),
                    sem=BICYCLIST, material=skin, rho=body.skin)
    if body.backpack:
        b.add_box((-0.12, 0.0, hip_z + 0.32 * s), (0.14, 0.28 * s, 0.3 * s), 0.0,
                  sem=BICYCLIST, material=fab, rho=body.cloth_low)
    return b.build()


def cyclist_box(body: Body) -> tuple[float, float, float]:
    """(length, width, height) [m] of a cyclist's box: the head's top while riding."""
    return 1.8, 0.64, 0.94 + 0.84 * body.height / 1.75
