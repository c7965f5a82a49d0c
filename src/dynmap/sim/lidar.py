"""A spinning multi-beam LiDAR (HDL-64E by default) scanning a :class:`~dynmap.sim.world.World`.

Per scan: every beam of the :class:`~dynmap.sensors.SensorModel` fires once per azimuth step
(one column of the range image, with a small per-column azimuth jitter), is cast against the
world at that instant, and gives

* a return (a point) with Gaussian range noise, an intensity from the material model
  (:mod:`dynmap.sim.materials`) passed through the laser's own response
  (:mod:`dynmap.sim.calibration`: per-laser gain and offset, the two HDL-64E blocks) and
  the hit's SemanticKITTI class and instance;
* or no return: the beam hit nothing within ``max_range`` (a *maximum-range* beam, whose
  direction the map can still use), was dropped (glass, dark rubber, random dropouts), was
  blocked by the ego vehicle itself, or hit something closer than ``min_range``.

Points come out in KITTI order: beam by beam from the top beam (ring 0), each ring starting
just left of straight ahead (azimuth ~0) and sweeping counter-clockwise through +-180 deg back
to ~0, as in KITTI's ``.bin`` files.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynmap.sensors import HDL64E, SensorModel
from dynmap.sim import materials as mt
from dynmap.sim.calibration import (
    KITTI_EGO_MASK,
    EgoBlock,
    LaserCalibration,
    calibration_for,
    elevations_for,
)
from dynmap.sim.raycast import HIT_NONE, RayHits, build_grid, cast_rays
from dynmap.sim.shapes import PrimitiveSet
from dynmap.sim.world import World

PIXEL_RETURN, PIXEL_NO_HIT, PIXEL_DROPOUT, PIXEL_BLOCKED, PIXEL_TOO_CLOSE = 0, 1, 2, 3, 4
PIXEL_STATES = {PIXEL_RETURN: "return", PIXEL_NO_HIT: "no hit within max range (max-range beam)",
                PIXEL_DROPOUT: "hit but no return (dropout)",
                PIXEL_BLOCKED: "blocked by the ego vehicle", PIXEL_TOO_CLOSE: "below min range"}


@dataclass(frozen=True)
class LidarConfig:
    """Sensor imperfections.

    Attributes:
        range_noise: standard deviation of the range error [m].
        dropout: probability that any beam gives no return.
        detection: lose returns whose received power is below the detection threshold
            (:data:`dynmap.sim.materials.P_MIN`): dark, far or grazing surfaces.
        azimuth_jitter: uniform azimuth jitter of each column's firing, in columns (< 0.5
            keeps every beam inside its own column).
        ego_mask: self-occlusion blocks.
        intensity_step: reported intensities are multiples of this (KITTI: 0.01).
        laser_response: each laser's intensity response: ``"measured"`` (the sensor's
            measured table, :func:`dynmap.sim.calibration.calibration_for`; KITTI's for the
            HDL-64E), a :class:`~dynmap.sim.calibration.LaserCalibration`, or None (all
            lasers alike).
        beam_elevations: ``"measured"`` (the sensor's lasers where real scans put them,
            :func:`dynmap.sim.calibration.elevations_for`, else its nominal table), or
            None (always the nominal table of the :class:`~dynmap.sensors.SensorModel`).
        tilt_deg: mean (pitch, roll) of the sensor against the ground [deg]; pitch > 0 tips
            its x axis down, roll > 0 its y axis (left) up. On KITTI's 18 object training
            scans the ground plane fitted in the sensor frame rises 0.5 deg ahead and falls
            0.45 deg to the left on average (the car's mount, its load, the road's camber).
        tilt_spread_deg: standard deviation of each recording's (pitch, roll) around the
            mean [deg] (seeded by the recording's seed; KITTI's scans: 0.4, 0.7 with the
            sway).
        sway_deg: amplitude of the slow pitch and roll motion during a drive [deg].
    """

    range_noise: float = 0.02
    dropout: float = 0.004
    detection: bool = True
    azimuth_jitter: float = 0.2
    ego_mask: tuple[EgoBlock, ...] = KITTI_EGO_MASK
    intensity_step: float = 0.01
    laser_response: str | LaserCalibration | None = "measured"
    beam_elevations: str | None = "measured"
    tilt_deg: tuple[float, float] = (0.5, 0.45)
    tilt_spread_deg: tuple[float, float] = (0.4, 0.65)
    sway_deg: float = 0.15

    def __post_init__(self) -> None:
        if not 0 <= self.azimuth_jitter < 0.5:
            raise ValueError(f"azimuth_jitter must lie in [0, 0.5) columns, got "
                             f"{self.azimuth_jitter}")
        if self.range_noise < 0 or not 0 <= self.dropout < 1:
            raise ValueError("range_noise must be >= 0 and dropout in [0, 1)")
        if self.beam_elevations not in ("measured", None):
            raise ValueError(f"beam_elevations must be 'measured' or None, got "
                             f"{self.beam_elevations!r}")
        if isinstance(self.laser_response, str) and self.laser_response != "measured":
            raise ValueError(f"laser_response must be 'measured', a LaserCalibration or None, "
                             f"got {self.laser_response!r}")

    def tilt_at(self, t: float, seed: int) -> tuple[float, float]:
        """(pitch, roll) [rad] of the sensor at time ``t`` [s] of the recording ``seed``:
        the recording's own tilt plus a slow sway (periods of 3-9 s)."""
        rng = np.random.default_rng([int(seed), 4099])
        base = np.asarray(self.tilt_deg) + np.asarray(self.tilt_spread_deg) * rng.normal(
            size=2)
        period = rng.uniform(3.0, 9.0, 2)
        phase = rng.uniform(0.0, 2.0 * np.pi, 2)
        ang = base + self.sway_deg * np.sin(2.0 * np.pi * t / period + phase)
        return float(np.radians(ang[0])), float(np.radians(ang[1]))

    def elevations_rad(self, sensor: SensorModel) -> np.ndarray:
        """(H,) float64 beam elevations [rad] to simulate ``sensor`` with."""
        measured = elevations_for(sensor) if self.beam_elevations == "measured" else None
        return sensor.elevations_rad if measured is None else np.radians(np.asarray(measured))

    def response_for(self, sensor: SensorModel) -> LaserCalibration | None:
        """The laser response to use with ``sensor`` (checked against its beam count)."""
        cal = calibration_for(sensor) if self.laser_response == "measured" \
            else self.laser_response
        if cal is not None and cal.rows != sensor.rows:
            raise ValueError(f"laser response has {cal.rows} lasers, sensor {sensor.name} "
                             f"{sensor.rows}")
        return cal


@dataclass(frozen=True, eq=False)
class SimScan:
    """One simulated revolution (N returns of H x W beams).

    Attributes:
        index: scan number; time: seconds since the first scan.
        points: (N, 3) float32, sensor frame [m], KITTI order.
        intensity: (N,) float32 reflectance in [0, 1], multiples of 0.01.
        ring: (N,) int16 beam (row) index, 0 = top beam.
        column: (N,) int32 range-image column of the beam (``SensorModel`` convention).
        labels: (N,) uint16 SemanticKITTI class (moving-* ids for objects moving now).
        instances: (N,) uint16 instance id (0 for the static world).
        pose: (4, 4) float64 exact LiDAR-to-scene transform (with the sensor's tilt).
        pixel_state: (H, W) uint8, ``PIXEL_*`` code of every beam.
        pixel_range: (H, W) float32 measured range [m] of returns, NaN elsewhere.
        true_range: (H, W) float32 exact distance to the first surface [m] (inf: nothing
            within max range or blocked).
        pixel_labels: (H, W) uint16 class of the first surface (0 where none).
        pixel_instances: (H, W) uint16 instance of the first surface (0 where none).
        column_azimuth: (W,) float64 azimuth [rad] each column fired at; with the sensor's
            elevations it gives every beam's direction (:meth:`ray_directions`).
        elevations: (H,) float64 beam elevations [rad].
    """

    index: int
    time: float
    points: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray
    column: np.ndarray
    labels: np.ndarray
    instances: np.ndarray
    pose: np.ndarray
    pixel_state: np.ndarray
    pixel_range: np.ndarray
    true_range: np.ndarray
    pixel_labels: np.ndarray
    pixel_instances: np.ndarray
    column_azimuth: np.ndarray
    elevations: np.ndarray

    @property
    def num_points(self) -> int:
        return len(self.points)

    def ray_directions(self) -> np.ndarray:
        """(H, W, 3) float64 unit direction of every beam, sensor frame."""
        return beam_directions(self.elevations, self.column_azimuth)

    def max_range_mask(self) -> np.ndarray:
        """(H, W) bool: beams without return that the map may treat as maximum-range beams
        (nothing hit, or a dropout: on real data the two look the same)."""
        return (self.pixel_state == PIXEL_NO_HIT) | (self.pixel_state == PIXEL_DROPOUT)

    def world_points(self) -> np.ndarray:
        """(N, 3) float64 points in the scene frame."""
        return self.points.astype(np.float64) @ self.pose[:3, :3].T + self.pose[:3, 3]


def beam_directions(elevations: np.ndarray, azimuths: np.ndarray) -> np.ndarray:
    """(H, W, 3) float64 unit vectors for (H,) elevations and (W,) azimuths [rad]."""
    ce = np.cos(elevations)[:, None]
    out = np.empty((len(elevations), len(azimuths), 3))
    out[..., 0] = ce * np.cos(azimuths)[None, :]
    out[..., 1] = ce * np.sin(azimuths)[None, :]
    out[..., 2] = np.sin(elevations)[:, None]
    return out


def ego_blocked(elevations: np.ndarray, azimuths: np.ndarray,
                blocks: tuple[EgoBlock, ...]) -> np.ndarray:
    """(H, W) bool: beams that hit the ego vehicle."""
    el = np.degrees(elevations)[:, None]
    az = np.degrees(azimuths)[None, :]
    out = np.zeros((len(elevations), len(azimuths)), dtype=bool)
    for b in blocks:
        out |= (az >= b.az_min) & (az <= b.az_max) & (el < b.el_max) & (el > b.el_min)
    return out


def tilt_matrix(pitch: float, roll: float) -> np.ndarray:
    """(4, 4) rotation of a sensor pitched by ``pitch`` (x axis down) and rolled by ``roll``
    (y axis up) [rad]: ``Ry(pitch) @ Rx(roll)``."""
    cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    T = np.eye(4)
    T[:3, :3] = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]]) @ np.array(
        [[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return T


def kitti_column_order(column_azimuth: np.ndarray) -> np.ndarray:
    """(W,) column indices in KITTI's firing order: azimuth from 0 up through +-180 to 0."""
    return np.argsort(np.mod(column_azimuth, 2.0 * np.pi), kind="stable")


def received_power(rho: np.ndarray, cos_incidence: np.ndarray,
                   ranges: np.ndarray) -> np.ndarray:
    """(N,) float64 received-power proxy ``rho (B + (1 - B) cos) / r^2`` (see
    :mod:`dynmap.sim.materials`)."""
    b = mt.BACKSCATTER
    cos = np.clip(cos_incidence, 0.0, 1.0)
    return rho * (b + (1.0 - b) * cos) / np.maximum(ranges, 1.0) ** 2


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(x, -50.0, 50.0)))


def intensity_model(rho: np.ndarray, material: np.ndarray, cos_incidence: np.ndarray,
                    ranges: np.ndarray, rng: np.random.Generator, step: float = 0.01,
                    ring: np.ndarray | None = None,
                    response: LaserCalibration | None = None) -> np.ndarray:
    """(N,) float32 reported intensities (see :mod:`dynmap.sim.materials`); with ``ring``
    (N,) and a laser ``response``, each return goes through its laser's gain and offset
    (:mod:`dynmap.sim.calibration`) before clipping to [0, 1] and quantising."""
    tab = mt.material_table()
    k, e = tab["ambient"][material], tab["exponent"][material]
    shade = k + (1.0 - k) * np.clip(cos_incidence, 0.0, 1.0) ** e
    fall = 1.0 / (1.0 + (ranges / mt.R_FALL) ** mt.FALL_POWER)
    speckle = 1.0 + tab["rel_noise"][material] * rng.standard_normal(len(rho))
    value = rho * shade * fall * speckle
    if response is not None and ring is not None:
        value = response.apply(value, ring)
    power = received_power(rho, cos_incidence, ranges)
    p_weak = _sigmoid((np.log(mt.ZERO_POWER * mt.P_MIN) - np.log(np.maximum(power, 1e-300)))
                      / mt.LOG_SOFTNESS)
    p_zero = 1.0 - (1.0 - tab["p_zero"][material]) * (1.0 - p_weak)
    value[rng.random(len(rho)) < p_zero] = 0.0
    value = np.clip(value, 0.0, 1.0)
    if step > 0:
        value = np.round(value / step) * step
    return value.astype(np.float32)


@dataclass(frozen=True, eq=False)
class Returns:
    """What the sensor reports for N beams that reached a surface.

    Attributes:
        state: (N,) uint8 ``PIXEL_*`` code (return, dropout, too close, beyond max range).
        range: (N,) float64 measured range [m], NaN where there is no return.
        intensity: (N,) float32 reported intensity, 0 where there is no return.
    """

    state: np.ndarray
    range: np.ndarray
    intensity: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        """(N,) bool, which beams gave a return."""
        return self.state == PIXEL_RETURN


def sensor_returns(true_range: np.ndarray, cos_incidence: np.ndarray, rho: np.ndarray,
                   material: np.ndarray, ring: np.ndarray, rng: np.random.Generator, *,
                   sensor: SensorModel = HDL64E, config: LidarConfig | None = None) -> Returns:
    """The measurement model for beams that hit a surface: range noise, penetration into
    rough surfaces (foliage), dropouts (random, per material, and below the detection
    threshold for dark, far or grazing surfaces), the range limits and the intensity.

    Args:
        true_range: (N,) exact distance to the surface [m].
        cos_incidence: (N,) |cos| of the angle between beam and surface normal.
        rho: (N,) surface reflectivity; material: (N,) int material index.
        ring: (N,) int laser (row) index of each beam, for the laser's response.
        rng: the random draws (same generator state, same result).
        sensor, config: the sensor and its imperfections.
    """
    cfg = config or LidarConfig()
    tab = mt.material_table()
    n = len(true_range)
    r_meas = true_range + cfg.range_noise * rng.standard_normal(n)
    rough = tab["roughness"][material]
    has_rough = rough > 0
    # exponential penetration, cut at 2.5 means so a point stays out of the next object
    depth = np.minimum(rng.exponential(1.0, int(has_rough.sum())), 2.5)
    r_meas[has_rough] += depth * rough[has_rough]
    p_drop = 1.0 - (1.0 - cfg.dropout) * (1.0 - tab["p_drop"][material])
    if cfg.detection:
        power = received_power(rho, cos_incidence, true_range)
        p_seen = _sigmoid((np.log(np.maximum(power, 1e-300)) - np.log(mt.P_MIN))
                          / mt.LOG_SOFTNESS)
        p_drop = 1.0 - (1.0 - p_drop) * p_seen
    dropped = rng.random(n) < p_drop
    too_close = r_meas < sensor.min_range
    beyond = r_meas > sensor.max_range
    ok = ~dropped & ~too_close & ~beyond
    state = np.where(dropped, PIXEL_DROPOUT, np.where(too_close, PIXEL_TOO_CLOSE,
                                                      np.where(beyond, PIXEL_NO_HIT,
                                                               PIXEL_RETURN))).astype(np.uint8)
    intensity = np.zeros(n, dtype=np.float32)
    intensity[ok] = intensity_model(rho[ok], material[ok], cos_incidence[ok], r_meas[ok], rng,
                                    cfg.intensity_step, ring=np.asarray(ring)[ok],
                                    response=cfg.response_for(sensor))
    return Returns(state, np.where(ok, r_meas, np.nan), intensity)


def measure_hits(hits: RayHits, dirs: np.ndarray, prims: PrimitiveSet, ring: np.ndarray,
                 rng: np.random.Generator, *, sensor: SensorModel = HDL64E,
                 config: LidarConfig | None = None) -> tuple[Returns, np.ndarray, np.ndarray]:
    """What the sensor reports for beams cast with :func:`~dynmap.sim.raycast.cast_rays`
    against ``prims`` (e.g. one object shape, without ground): the entry point for putting
    simulated objects into other scans.

    Args:
        hits: (R,) the cast's result (``hits.hit`` primitive index, or < 0 for none/ground).
        dirs: (R, 3) the unit ray directions the hits came from (any frame, the same as the
            normals').
        prims: the primitives ``hits`` indexes into.
        ring: (R,) laser index of every ray (for the per-laser intensity response).

    Returns:
        ``Returns`` for the R rays (state :data:`PIXEL_NO_HIT` where no primitive was hit),
        (R,) uint16 SemanticKITTI class (0 where none) and (R,) uint16 instance id. Classes
        are the static ids (a moving object's points need the moving-* ids, see
        :data:`dynmap.classes.SEMANTICKITTI_MOVING_OF`).
    """
    dirs = np.asarray(dirs, dtype=np.float64)
    ring = np.asarray(ring, dtype=np.int64)
    n = len(hits.t)
    if dirs.shape != (n, 3) or ring.shape != (n,):
        raise ValueError(f"dirs must be ({n}, 3) and ring ({n},), got {dirs.shape} and "
                         f"{ring.shape}")
    on = hits.hit >= 0
    idx = hits.hit[on]
    cos_inc = np.abs(np.einsum("ij,ij->i", hits.normal[on], dirs[on]))
    got = sensor_returns(hits.t[on], cos_inc, prims.rho[idx].astype(np.float64),
                         prims.material[idx].astype(np.int64), ring[on], rng, sensor=sensor,
                         config=config)
    state = np.full(n, PIXEL_NO_HIT, dtype=np.uint8)
    state[on] = got.state
    rng_out = np.full(n, np.nan)
    rng_out[on] = got.range
    inten = np.zeros(n, dtype=np.float32)
    inten[on] = got.intensity
    sem = np.zeros(n, dtype=np.uint16)
    sem[on] = prims.sem[idx]
    inst = np.zeros(n, dtype=np.uint16)
    inst[on] = prims.inst[idx]
    return Returns(state, rng_out, inten), sem, inst


def simulate_scan(world: World, t: float, *, index: int = 0, seed: int = 0,
                  sensor: SensorModel = HDL64E, config: LidarConfig | None = None) -> SimScan:
    """Simulate the revolution at time ``t`` [s] (instantaneous: no motion during a sweep).

    The random draws depend only on (``seed``, ``index``), so any scan can be simulated alone
    and the result is the same byte for byte.
    """
    cfg = config or LidarConfig()
    rng = np.random.default_rng([int(seed), 7919, int(index)])
    H, W = sensor.rows, sensor.cols
    el = cfg.elevations_rad(sensor)
    jitter = rng.uniform(-cfg.azimuth_jitter, cfg.azimuth_jitter, W)
    col_az = sensor.azimuth_of_column(np.arange(W) + jitter)
    dirs = beam_directions(el, col_az)
    blocked = ego_blocked(el, col_az, cfg.ego_mask)
    pose = world.sensor_pose(t, sensor.mount_height) @ tilt_matrix(*cfg.tilt_at(t, seed))
    R, origin = pose[:3, :3], pose[:3, 3]

    prims = world.primitives_at(t)
    grid = build_grid(prims, cell=2.0)
    cast = ~blocked.ravel()
    dirs_world = dirs.reshape(-1, 3)[cast] @ R.T
    hits = cast_rays(origin, dirs_world, prims, grid=grid, t_max=sensor.max_range,
                     seed=(int(seed) * 1_000_003 + int(index)) % (1 << 63))

    n_pix = H * W
    state = np.full(n_pix, PIXEL_BLOCKED, dtype=np.uint8)
    true_range = np.full(n_pix, np.inf, dtype=np.float64)
    true_range[cast] = hits.t
    hit = np.full(n_pix, HIT_NONE, dtype=np.int64)
    hit[cast] = hits.hit
    normal = np.zeros((n_pix, 3))
    normal[cast] = hits.normal
    surface = hit != HIT_NONE
    state[cast & ~surface] = PIXEL_NO_HIT

    # what was hit: class, instance, material, reflectivity
    idx = np.nonzero(surface)[0]
    d_world = np.zeros((n_pix, 3))
    d_world[cast] = dirs_world
    hit_xyz = origin + d_world[idx] * true_range[idx, None]
    moving = world.moving_at(t)
    sem, inst, mat, rho = world.surface_properties(hit[idx], prims, moving, hit_xyz[:, :2])
    pixel_labels = np.zeros(n_pix, dtype=np.uint16)
    pixel_labels[idx] = sem
    pixel_instances = np.zeros(n_pix, dtype=np.uint16)
    pixel_instances[idx] = inst

    # measurement: noise, penetration into foliage, dropouts, range limits, intensity
    cos_inc = np.abs(np.einsum("ij,ij->i", normal[idx], d_world[idx]))
    got = sensor_returns(true_range[idx], cos_inc, rho, mat, idx // W, rng, sensor=sensor,
                         config=cfg)
    state[idx] = got.state
    ok = got.ok
    r_meas = got.range
    intensity = got.intensity[ok]
    pixel_range = np.full(n_pix, np.nan, dtype=np.float32)
    pixel_range[idx[ok]] = r_meas[ok]

    # KITTI order: ring by ring, each ring sweeping azimuth 0 -> +180 -> -180 -> 0
    col_order = kitti_column_order(col_az)
    order_pix = (np.arange(H)[:, None] * W + col_order[None, :]).ravel()
    ret_pix = idx[ok]
    pos = np.empty(n_pix, dtype=np.int64)
    pos[order_pix] = np.arange(n_pix)
    sort = np.argsort(pos[ret_pix], kind="stable")
    ret_pix = ret_pix[sort]
    d_sensor = dirs.reshape(-1, 3)[ret_pix]
    points = (d_sensor * r_meas[ok][sort, None]).astype(np.float32)
    return SimScan(
        index=int(index), time=float(t), points=points, intensity=intensity[sort],
        ring=(ret_pix // W).astype(np.int16), column=(ret_pix % W).astype(np.int32),
        labels=sem[ok][sort], instances=inst[ok][sort], pose=pose,
        pixel_state=state.reshape(H, W), pixel_range=pixel_range.reshape(H, W),
        true_range=true_range.reshape(H, W).astype(np.float32),
        pixel_labels=pixel_labels.reshape(H, W),
        pixel_instances=pixel_instances.reshape(H, W), column_azimuth=col_az, elevations=el)
