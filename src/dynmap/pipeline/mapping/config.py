"""The configuration of a map-building run (``dynmap map``/``compare``/``run``/``demo``),
written as ``config.yaml`` beside its results and read back by ``--config FILE``."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, get_args

import yaml
from pydantic import Field, field_validator, model_validator

from dynmap.config import Strict, load_yaml
from dynmap.errors import DataError
from dynmap.io.readers import DatasetFormat
from dynmap.mapping.config import MAP_PRESETS, MapConfig, MapPreset, map_config
from dynmap.model.resolve import Backend
from dynmap.sensors import SensorName

__all__ = ["METHOD_KEYS", "MapRunConfig", "MethodKey", "check_method_keys", "load_run_config",
           "make_run_config"]

#: the keys of the method registry (:data:`dynmap.pipeline.mapping.methods.REGISTRY`, which
#: checks that it registers exactly these); a new method adds its key here and its class there
MethodKey = Literal["dynmap", "all-static", "em", "fused", "oracle", "paper", "paper-static",
                    "octomap", "dufomap"]
METHOD_KEYS: tuple[str, ...] = get_args(MethodKey)


class MapRunConfig(Strict):
    """Everything a map-building run needs; written as ``config.yaml`` beside the results.

    ``mapping`` follows ``preset`` unless given: the preset's settings with the options a
    user changed on top (:meth:`preset_overrides` lists those)."""

    data: str = Field(..., description="Dataset folder.")
    format: DatasetFormat = Field("auto", description="Dataset format (see dynmap.io.readers).")
    methods: list[str] = Field(["dynmap"], description="Maps to build (registry keys: "
                               "dynmap, all-static, em, fused, oracle, paper, paper-static, "
                               "octomap, dufomap; see dynmap.pipeline.mapping.methods).")
    model: str | None = Field("light", description="Network for the predicted p: light, "
                              "adapnet, or a checkpoint / ONNX path.")
    model_without_intensity: str | None = Field(
        None, description="Network for scans without intensity (none, or one constant value; "
        "the benchmark's PCDs hold labels there) when --model takes intensity: a checkpoint "
        "/ ONNX path, or 'same' to keep --model; default the shipped counterpart (light -> "
        "light-noint) where installed. Without one, missing_intensity decides.")
    probabilities: str | None = Field(
        None, description="Folder of per-scan probabilities (NNNNNN.npy, file order, as "
        "dynmap predict writes them) to use instead of the network.")
    segments: bool = Field(True, description="Average the network's p over each segment of "
                           "a scan (ground removed, split at depth jumps; dynmap.segments) "
                           "and give every point the mean p of its nearest pixels in range "
                           "(dynmap.backprojection) before it goes into the maps; off: each "
                           "point its pixel's p.")
    backend: Backend = Field("auto", description="Inference backend: auto, onnx, torch.")
    device: str = Field("cpu", description="Torch device for the torch backend.")
    threads: int | None = Field(None, ge=1, description="Inference threads (None: default).")
    insert_threads: int | None = Field(
        None, ge=1, le=2, description="Threads one scan's map insertion uses, 1 or 2 (None: "
        "2 where it has 2 cores to itself: 4 cores with overlap, 2 without); the maps are "
        "the same bit for bit.")
    sensor: SensorName | None = Field(None, description="Sensor model; default the model's "
                                      "or HDL-64E.")
    ordered: Literal["auto", "yes", "no"] = Field(
        "auto", description="Rows of the range images: from the ring field or the point "
        "order of KITTI .bin scans (yes), from the elevation angles (no), or auto: the beams "
        "where they can be recovered, checked per scan (a scan cropped to the camera's view "
        "takes the elevation angles).")
    preset: MapPreset = Field("dynmap", description="Map update preset: dynmap or paper.")
    mapping: MapConfig = Field(default_factory=map_config, description="Counting grid "
                               "settings: the preset's unless given.")
    mean_probability_maps: bool = Field(
        True, description="Track the mean p per cell in the maps built from probabilities "
        "(dynmap, oracle) for the mean-probability picture (paper Fig. 4), whatever "
        "mapping.track_probability says for the other maps; costs two float32 per cell.")
    no_return_beams: bool = Field(True, description="Insert empty range-image pixels above "
                                  "the horizon as maximum-range beams.")
    first_scan: int = Field(0, ge=0, description="First scan to use.")
    max_scans: int | None = Field(None, ge=1, description="Use at most this many scans.")
    stride: int = Field(1, ge=1, description="Use every stride-th scan.")
    checkpoint_every: int = Field(50, ge=1, description="Checkpoint the maps every N scans.")
    save_probabilities: bool = Field(False, description="Write probabilities/NNNNNN.npy "
                                     "(float16, file order).")
    figure_scans: int = Field(2, ge=0, description="Fig. 1 pictures for this many scans.")
    em_prior: float = Field(0.1, gt=0, lt=1, description="EM prior of a dynamic beam.")
    em_tolerance: float = Field(1e-4, gt=0, description="EM convergence tolerance.")
    em_max_iterations: int = Field(100, ge=1, description="EM iteration limit (EM and "
                                   "fused).")
    fused_movable_prior: float = Field(
        0.5, gt=0, lt=1, description="Fused map: the EM prior of a beam on a point the "
        "network calls movable (p = 1); p = 0 gets em_prior, p in between the mix.")
    overlap: bool = Field(True, description="Insert scan k into the maps in a second "
                          "thread while the network works on scan k+1 (same order, so the "
                          "same maps as a sequential run).")
    mixed_cells: Literal["exclude", "majority", "any_dynamic"] = Field(
        "exclude", description="Ground truth of cells holding static and dynamic points.")
    poses: Literal["data", "kiss-icp"] = Field(
        "data", description="Scan poses: from the dataset, or estimated with KISS-ICP "
        "(written to poses_kiss_icp.txt in KITTI format).")
    topic: str | None = Field(None, description="ROS bag: the PointCloud2 topic.")
    missing_intensity: Literal["error", "zeros"] = Field(
        "error", description="Scans without intensity for a model that takes it: error, or "
        "zeros to run anyway (with a warning: p is off, far too many points dynamic).")
    exports: list[Literal["labels", "pcd", "dmb"]] = Field(
        [], description="Extra outputs: per-scan SemanticKITTI .label files (labels/), "
        "per-scan PCD with a p_dynamic field (pcd/), and every method's kept scan points "
        "as the Dynamic Map Benchmark's <name>_output.pcd (dynmap_output.pcd, "
        "dynmap-<method>_output.pcd for the others).")
    dmb_folder: str | None = Field(
        None, description="Folder for the dmb export (default: beside gt_cloud.pcd when "
        "the data is a benchmark sequence, else the output folder).")
    point_threshold: float | None = Field(
        0.05, ge=0, description="The Dynamic Map Benchmark's point rule: a labelled point "
        "is kept when a kept point of the map lies within this distance [m]; None skips "
        "the point rule (the cell rule is always scored).")


    @model_validator(mode="before")
    @classmethod
    def _mapping_from_preset(cls, data: Any) -> Any:
        # one source of truth: without a mapping section, the preset's settings are the map's
        if isinstance(data, dict) and data.get("mapping") is None:
            preset = data.get("preset", "dynmap")
            data = {k: v for k, v in data.items() if k != "mapping"}
            if preset in MAP_PRESETS:  # an unknown one fails as the preset field
                data["mapping"] = map_config(preset)
        return data

    @field_validator("methods")
    @classmethod
    def _registered(cls, methods: list[str]) -> list[str]:
        return check_method_keys(methods)

    def preset_overrides(self) -> dict[str, Any]:
        """The ``mapping`` settings that differ from the preset's (empty: the preset as
        it is)."""
        base = map_config(self.preset).model_dump()
        return {k: v for k, v in self.mapping.model_dump().items() if base[k] != v}

    def describe_preset(self) -> str:
        """``paper``, or ``dynmap with voxel_size 0.5`` where settings were changed."""
        changed = self.preset_overrides()
        if not changed:
            return self.preset
        return f"{self.preset} with " + ", ".join(f"{k} {v}" for k, v in changed.items())


def check_method_keys(keys) -> list[str]:
    """``keys`` as a list if every one is a method key. Raises ValueError naming the unknown
    ones."""
    keys = list(keys)
    unknown = [k for k in keys if k not in METHOD_KEYS]
    if unknown:
        raise ValueError(f"unknown method(s) {', '.join(unknown)}; known: "
                         f"{', '.join(METHOD_KEYS)}")
    return keys


def make_run_config(**kw: Any) -> MapRunConfig:
    """A :class:`MapRunConfig` whose ``mapping`` follows ``preset`` unless given.

    Raises:
        ValueError: unknown method keys or invalid settings (pydantic's ValidationError).
    """
    return MapRunConfig(**kw)


def load_run_config(path: str | Path, **overrides: Any) -> MapRunConfig:
    """The configuration a previous run wrote (its ``config.yaml``), with ``overrides``
    (e.g. another ``data`` folder) applied on top.

    Raises:
        DataError: the file is missing or not a mapping-run configuration.
    """
    from pydantic import ValidationError

    path = Path(path)
    if not path.exists():
        raise DataError(path, "configuration file does not exist")
    try:
        data = load_yaml(path)
        if not isinstance(data, dict):
            raise TypeError("not a YAML mapping")
        return MapRunConfig(**{**data, **overrides})
    except (ValidationError, TypeError, yaml.YAMLError) as exc:
        raise DataError(path, f"not a dynmap map/compare/run configuration: {exc}") from None
