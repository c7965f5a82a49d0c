"""The configuration of a map-building run (``dynmap map``/``compare``/``run``/``demo``),
written as ``config.yaml`` beside its results and read back by ``--config FILE``."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import Field, field_validator

from dynmap.config import Strict, load_yaml
from dynmap.errors import DataError
from dynmap.mapping.config import MapConfig, map_config

__all__ = ["METHOD_KEYS", "MapRunConfig", "check_method_keys", "load_run_config",
           "make_run_config"]


class MapRunConfig(Strict):
    """Everything a map-building run needs; written as ``config.yaml`` beside the results."""

    data: str = Field(..., description="Dataset folder.")
    format: str = Field("auto", description="Dataset format (see dynmap.io.readers).")
    methods: list[str] = Field(["dynmap"], description="Maps to build (registry keys: "
                               "dynmap, all-static, em, oracle, paper, paper-static, octomap, "
                               "dufomap; see dynmap.pipeline.mapping.methods).")
    model: str | None = Field("light", description="Network for the predicted p: light, "
                              "adapnet, or a checkpoint / ONNX path.")
    probabilities: str | None = Field(
        None, description="Folder of per-scan probabilities (NNNNNN.npy, file order, as "
        "dynmap predict writes them) to use instead of the network.")
    backend: str = Field("auto", description="Inference backend: auto, onnx, torch.")
    device: str = Field("cpu", description="Torch device for the torch backend.")
    threads: int | None = Field(None, description="Inference threads (None: default).")
    insert_threads: int | None = Field(
        None, ge=1, le=2, description="Threads one scan's map insertion uses, 1 or 2 (None: "
        "2 where the process may use 2 cores); the maps are the same bit for bit.")
    sensor: str | None = Field(None, description="Sensor model; default the model's or "
                               "HDL-64E.")
    ordered: Literal["auto", "yes", "no"] = Field(
        "auto", description="Beam order of KITTI .bin scans for the projection.")
    preset: str = Field("dynmap", description="Map update preset: dynmap or paper.")
    mapping: MapConfig = Field(default_factory=map_config,
                               description="Counting grid settings (from the preset).")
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
    em_max_iterations: int = Field(100, ge=1, description="EM iteration limit.")
    overlap: bool = Field(True, description="Insert scan k into the maps in a second "
                          "thread while the network works on scan k+1 (same order, so the "
                          "same maps as a sequential run).")
    mixed_cells: Literal["exclude", "majority", "any_dynamic"] = Field(
        "exclude", description="Ground truth of cells holding static and dynamic points.")
    poses: Literal["data", "kiss-icp"] = Field(
        "data", description="Scan poses: from the dataset, or estimated with KISS-ICP "
        "(written to poses_kiss_icp.txt in KITTI format).")
    topic: str | None = Field(None, description="ROS bag: the PointCloud2 topic.")
    exports: list[Literal["labels", "pcd", "dmb"]] = Field(
        [], description="Extra outputs: per-scan SemanticKITTI .label files (labels/), "
        "per-scan PCD with a p_dynamic field (pcd/), and the static map's kept points in "
        "the Dynamic Map Benchmark's layout (<method>_output.pcd).")


    @field_validator("methods")
    @classmethod
    def _registered(cls, methods: list[str]) -> list[str]:
        return check_method_keys(methods)


#: the keys of the method registry (:data:`dynmap.pipeline.mapping.methods.REGISTRY`, which
#: checks that it registers exactly these); a new method adds its key here and its class there
METHOD_KEYS = ("dynmap", "all-static", "em", "oracle", "paper", "paper-static", "octomap",
               "dufomap")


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
    if "mapping" not in kw or kw["mapping"] is None:
        kw["mapping"] = map_config(kw.get("preset", "dynmap"))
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
