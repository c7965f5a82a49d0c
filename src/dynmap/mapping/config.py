"""Settings of the counting grid map (METHOD.md §4): :class:`MapConfig` and its named
presets (:data:`MAP_PRESETS`, :func:`map_config`)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

__all__ = ["MAP_PRESETS", "MapConfig", "MapPreset", "map_config"]

#: the named map settings (:data:`MAP_PRESETS`)
MapPreset = Literal["dynmap", "paper"]


class MapConfig(BaseModel):
    """Settings of the counting grid map (METHOD.md §4); the `mapping` section of a run."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    voxel_size: float = Field(
        0.25, gt=0.0, description="Cell edge [m]; the paper uses 0.25 m.")
    block_size: int = Field(
        8, description="Cells per block edge (a power of two, 2 to 32); blocks of block_size^3 "
                       "cells are the unit of allocation and of sharding.")
    max_range: float = Field(
        120.0, gt=0.0, description="Maximum range [m] (HDL-64E: about 120 m). Beams longer "
                                   "than this are maximum-range beams, cut here; no-return "
                                   "directions are traversed to this range.")
    min_range: float = Field(
        0.0, ge=0.0, description="Points closer than this to the sensor origin [m] are dropped "
                                 "(e.g. hits on the ego vehicle); 0 keeps all.")
    far_points_as_max_range: bool = Field(
        True, description="Points farther than max_range are inserted as maximum-range beams "
                          "(traversed to max_range, no end-cell update); False drops them.")
    insert_no_return_beams: bool = Field(
        True, description="Insert the no-return directions a caller passes (e.g. empty range-"
                          "image pixels) as maximum-range beams; False ignores them.")
    no_return_range: float | None = Field(
        None, gt=0.0, description="Distance [m] no-return beams are traversed; None means "
                                  "max_range. Long no-return beams fan out over a large "
                                  "volume (sky): at 120 m they multiply the map's memory, "
                                  "so 30-50 m is a practical choice.")
    static_threshold: float = Field(
        0.5, ge=0.0, le=1.0, description="A cell is in the static map when its reflectance "
                                         "m = alpha / (alpha + beta) is at least this (eq. 1).")
    min_observations: int = Field(
        1, ge=1, description="A static cell needs at least this many beams touching it "
                             "(alpha + beta, i.e. ends plus traversals).")
    hit_precedence: bool = Field(
        False, description="Not in the paper (eq. 2 counts every pass): within one scan, a "
                           "cell that holds an end point of that scan gets no beta from the "
                           "scan's pass-throughs (OctoMap's rule). Keeps ground cells that "
                           "grazing beams cross; costs one bit per cell (a mask per block) and a "
                           "marking pass per scan.")
    hit_inflation: int = Field(
        0, ge=0, le=2, description="With hit_precedence: also protect the cells within this "
        "many cells of a hit (a cube) from the same scan's pass-throughs, as DUFOMap inflates "
        "hits; covers the gaps between beams on thin or curved surfaces. 0 = the hit cell "
        "only.")
    surface_margin: float = Field(
        0.0, ge=0.0, description="Not in the paper (eq. 2 counts every pass): a beam gives "
        "no beta to cells it enters within this distance [m] of the surface it hit, measured "
        "along the surface normal (so a grazing beam over the ground stops clearing well "
        "before its end point). 0 = off (the paper's exact update). Normals come with the "
        "scan (insert_scan(normals=...)); unknown ones are taken as horizontal.")
    track_probability: bool = Field(
        False, description="Also accumulate per cell the sum of p and the number of end "
                           "points (for the mean-probability picture, paper Fig. 4); costs two "
                           "more float32 per cell.")

    @field_validator("block_size")
    @classmethod
    def _power_of_two(cls, b: int) -> int:
        if b < 2 or b > 32 or b & (b - 1):
            raise ValueError(f"block_size must be a power of two from 2 to 32, got {b}")
        return b

    @model_validator(mode="after")
    def _ranges(self) -> MapConfig:
        if self.min_range >= self.max_range:
            raise ValueError(f"min_range ({self.min_range}) must be below max_range "
                             f"({self.max_range})")
        return self



#: Named settings. ``paper``: eqs. 2-4 exactly as published. ``dynmap`` (the command line's
#: default): the same counting, but a beam stops clearing 0.4 m (along the surface normal)
#: before the surface it hit, and a scan's hits (and the cells next to them) get no β from
#: the same scan's pass-throughs; no-return beams clear up to 30 m. On the synthetic parking
#: lot with ground-truth p this keeps 96 % of the static cells instead of 32 %, while still
#: removing every dynamic cell (see the README).
MAP_PRESETS: dict[str, dict] = {
    "paper": {},
    "dynmap": {"surface_margin": 0.4, "hit_precedence": True, "hit_inflation": 1,
               "no_return_range": 30.0},
}


def map_config(preset: str = "dynmap", **overrides) -> MapConfig:
    """A :class:`MapConfig` from a named preset (:data:`MAP_PRESETS`) and overrides."""
    if preset not in MAP_PRESETS:
        raise ValueError(f"unknown map preset {preset!r}; known: {', '.join(MAP_PRESETS)}")
    return MapConfig(**{**MAP_PRESETS[preset], **overrides})
