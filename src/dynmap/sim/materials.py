"""Surface materials: how a LiDAR return's reflectance and reliability depend on what it hit.

Two quantities per return at range r [m] on a surface of reflectivity rho hit at incidence
angle theta (between the beam and the surface normal):

* received power, a Lambertian proxy with some backscatter at grazing incidence:
  ``P = rho * (B + (1 - B) * cos(theta)) / r^2``. The beam is detected when P exceeds
  :data:`P_MIN` (soft edge), which reproduces the HDL-64E's data-sheet range (about 50 m for
  10 % and 120 m for 80 % reflectivity) and makes far grazing ground disappear. Weak returns
  (P below :data:`ZERO_POWER` times P_MIN) mostly report intensity 0, as on the real sensor.
* reported intensity (KITTI "reflectance", 0..1), nearly range-compensated out to ~30 m:
  ``I = rho * (k + (1 - k) * cos(theta) ** e) * g(r) * (1 + rel_noise * N(0, 1))`` with
  ``g(r) = 1 / (1 + (r / R_FALL) ** FALL_POWER)``, set to 0 with probability p_zero (dark
  or specular surfaces), passed through the laser's own response
  (:mod:`dynmap.sim.calibration`) and quantised to 0.01 like KITTI's files.

A beam that hits a surface also gets no return with probability p_drop (glass, black rubber).
The real ground reads almost the same at grazing incidence as at normal incidence, hence the
large ambient share k of rough surfaces. The constants were set against per-class and
per-range statistics of real SemanticKITTI scans (road ~0.21, sidewalk ~0.30, building ~0.43,
vegetation ~0.33, car ~0.15 with ~45 % zeros; flat to ~30 m, then falling, ground mostly 0
beyond ~35 m); lane markings read 0.45-0.65 on the KITTI object training scans (the top
percent of the ground's intensities 5-15 m away). People's fabric and skin are set so that
simulated pedestrians read like the points inside the training frames' pedestrian boxes
(median 0.36, 10th-90th percentile 0.15-0.59, 7 % zeros; with the earlier 0.28 they read
0.23, darker than real vegetation, which taught the network that real people are static);
``benchmarks/sim_vs_real.py`` prints both.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Material:
    """Reflectance model of one surface type.

    Attributes:
        name: identifier.
        rho: typical reflectivity in [0, 1]; scene builders draw per-object values around it.
        rho_spread: standard deviation of the per-object reflectivity draw.
        ambient: k in the intensity formula (share independent of incidence).
        exponent: e, how fast the return falls with incidence (1 Lambertian, >1 glossy).
        rel_noise: relative per-return intensity noise (speckle).
        p_zero: probability that a return reports intensity 0.
        p_drop: probability that a beam hitting the surface gives no return at all.
        roughness: mean extra range [m] of an exponential penetration (foliage; cut at 2.5
            means), 0 for hard surfaces.
        texture: for ground surfaces, how strongly the reflectivity varies over the ground
            (``rho * (1 + texture * noise)``, noise of standard deviation 0.25 on scales of
            0.7-9 m: stains, wear, repairs; :func:`dynmap.sim.shapes.ground_texture`).
    """

    name: str
    rho: float
    rho_spread: float = 0.03
    ambient: float = 0.3
    exponent: float = 1.0
    rel_noise: float = 0.25
    p_zero: float = 0.03
    p_drop: float = 0.0
    roughness: float = 0.0
    texture: float = 0.0


MATERIALS: tuple[Material, ...] = (
    Material("asphalt", 0.27, 0.05, ambient=0.85, rel_noise=0.3, p_zero=0.04, texture=0.6),
    Material("lot_asphalt", 0.37, 0.05, ambient=0.85, rel_noise=0.25, p_zero=0.02,
             texture=0.6),
    Material("road_paint", 0.58, 0.08, ambient=0.85, rel_noise=0.2, p_zero=0.02,
             texture=0.35),
    Material("concrete", 0.39, 0.04, ambient=0.85, rel_noise=0.22, p_zero=0.015,
             texture=0.35),
    Material("grass", 0.37, 0.04, ambient=0.8, rel_noise=0.3, p_zero=0.04, roughness=0.03,
             texture=0.8),
    Material("plaster", 0.50, 0.10, ambient=0.6, rel_noise=0.25, p_zero=0.02),
    Material("window", 0.35, 0.06, ambient=0.5, exponent=2.0, rel_noise=0.5, p_zero=0.08,
             p_drop=0.1),
    Material("foliage", 0.37, 0.04, ambient=0.7, rel_noise=0.35, p_zero=0.035, roughness=0.12),
    Material("bark", 0.38, 0.04, ambient=0.6, rel_noise=0.3, p_zero=0.06),
    Material("pole_metal", 0.33, 0.05, ambient=0.4, exponent=2.0, rel_noise=0.4, p_zero=0.25),
    Material("car_paint", 0.30, 0.12, ambient=0.45, exponent=2.0, rel_noise=0.35, p_zero=0.30),
    Material("car_glass", 0.05, 0.02, ambient=0.2, exponent=6.0, rel_noise=0.6, p_zero=0.75,
             p_drop=0.3),
    Material("tyre", 0.06, 0.02, ambient=0.5, rel_noise=0.5, p_zero=0.45, p_drop=0.05),
    Material("retroreflector", 0.85, 0.08, ambient=0.8, exponent=0.5, rel_noise=0.12,
             p_zero=0.0),
    Material("fabric", 0.42, 0.12, ambient=0.5, rel_noise=0.3, p_zero=0.05),
    Material("skin", 0.44, 0.05, ambient=0.5, rel_noise=0.25, p_zero=0.03),
    Material("bike_metal", 0.20, 0.05, ambient=0.3, exponent=2.0, rel_noise=0.4, p_zero=0.30),
    Material("fence", 0.30, 0.05, ambient=0.6, rel_noise=0.35, p_zero=0.05),
    Material("truck_body", 0.38, 0.10, ambient=0.45, exponent=1.5, rel_noise=0.3, p_zero=0.10),
    Material("car_trim", 0.09, 0.03, ambient=0.5, exponent=1.5, rel_noise=0.4, p_zero=0.4,
             p_drop=0.05),
    Material("rim", 0.30, 0.08, ambient=0.4, exponent=2.0, rel_noise=0.4, p_zero=0.2),
    Material("fresh_asphalt", 0.15, 0.03, ambient=0.85, rel_noise=0.35, p_zero=0.08,
             texture=0.4),
    Material("manhole", 0.25, 0.1, ambient=0.7, rel_noise=0.35, p_zero=0.05),
    Material("wood", 0.35, 0.08, ambient=0.6, rel_noise=0.3, p_zero=0.05),
    Material("plastic", 0.2, 0.08, ambient=0.5, exponent=1.5, rel_noise=0.35, p_zero=0.15),
    Material("galvanised", 0.45, 0.08, ambient=0.4, exponent=2.0, rel_noise=0.35,
             p_zero=0.1),
    Material("brick", 0.33, 0.06, ambient=0.6, rel_noise=0.3, p_zero=0.03),
)

MATERIAL_INDEX: dict[str, int] = {m.name: i for i, m in enumerate(MATERIALS)}


def material_id(name: str) -> int:
    """Index of the material called ``name`` (ValueError listing the known ones)."""
    try:
        return MATERIAL_INDEX[name]
    except KeyError:
        raise ValueError(f"unknown material {name!r}; known: "
                         + ", ".join(MATERIAL_INDEX)) from None


def material_table() -> dict[str, np.ndarray]:
    """Per-material parameters as (M,) float64 arrays keyed by field name (for vector use)."""
    fields = ("rho", "rho_spread", "ambient", "exponent", "rel_noise", "p_zero", "p_drop",
              "roughness", "texture")
    return {f: np.array([getattr(m, f) for m in MATERIALS], dtype=np.float64) for f in fields}


def draw_weighted(rng: np.random.Generator, weights: Mapping[str, float]) -> str:
    """One key of ``weights`` (name -> relative frequency, >= 0 with a positive sum), drawn
    with those frequencies (one ``rng.choice`` draw)."""
    names = list(weights)
    w = np.array([weights[k] for k in names], dtype=np.float64)
    return names[int(rng.choice(len(names), p=w / w.sum()))]


def draw_rho(rng: np.random.Generator, name: str, lo: float = 0.01, hi: float = 1.0) -> float:
    """A per-object reflectivity for material ``name``: normal around its typical value."""
    m = MATERIALS[material_id(name)]
    return float(np.clip(rng.normal(m.rho, m.rho_spread), lo, hi))


#: Range fall-off scale of the reported intensity [m] (g(r) in the module docstring).
R_FALL = 42.0
#: How sharply the reported intensity falls beyond R_FALL.
FALL_POWER = 4.0
#: Detection threshold of the received-power proxy: 10 % reflectivity at 45 m (KITTI sees
#: almost nothing beyond 80 m, less than the data sheet promises).
P_MIN = 0.1 / 45.0 ** 2
#: Share of the received power that does not depend on incidence (rough-surface backscatter).
BACKSCATTER = 0.3
#: Returns weaker than this many times P_MIN mostly read intensity 0.
ZERO_POWER = 2.0
#: Softness of the detection and zero thresholds, in natural-log units of power.
LOG_SOFTNESS = 0.25
