"""What a mapping run reads: the dataset (with estimated poses where asked), the predictor,
the sensor and the beam order, opened in one way for every engine (:func:`open_inputs`);
the scans it uses (:func:`selected_positions`); each scan's ground truth
(:func:`frame_labels`) and given probabilities (:func:`probability_file`)."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dynmap.errors import DataError
from dynmap.io.dataset import DatasetReader
from dynmap.io.frame import Frame
from dynmap.io.readers import detect_format, open_dataset
from dynmap.model.predictor import Predictor
from dynmap.pipeline.beams import BeamOrder
from dynmap.pipeline.mapping.config import MapRunConfig
from dynmap.pipeline.mapping.methods import REGISTRY
from dynmap.sensors import SensorModel, get_sensor

__all__ = ["PosedReader", "RunInputs", "frame_labels", "open_inputs", "open_reader",
           "probability_file", "selected_positions", "with_kiss_icp_poses"]

log = logging.getLogger(__name__)


def open_reader(cfg: MapRunConfig, sensor: SensorModel | None = None) -> DatasetReader:
    """The dataset of a run, with the options its format takes."""
    fmt = detect_format(cfg.data) if cfg.format == "auto" else cfg.format
    options: dict[str, Any] = {}
    if sensor is not None:
        options["sensor"] = sensor
    if fmt == "rosbag" and cfg.topic:
        options["topic"] = cfg.topic
    elif cfg.topic:
        raise ValueError("--topic is for ROS bags only")
    return open_dataset(cfg.data, fmt, **options)


class PosedReader:
    """A reader whose frames get poses from elsewhere (e.g. LiDAR odometry)."""

    def __init__(self, reader: DatasetReader, poses: np.ndarray) -> None:
        self.reader = reader
        self.poses = poses
        self.root, self.sensor, self.ordered = reader.root, reader.sensor, reader.ordered
        self.has_poses = True

    def __len__(self) -> int:
        return len(self.reader)

    def __getitem__(self, index: int) -> Frame:
        frame = self.reader[index]
        return dataclasses.replace(frame, pose=self.poses[index % len(self)])


def with_kiss_icp_poses(reader: DatasetReader, sensor: SensorModel, path: Path) -> PosedReader:
    """Estimate every scan's pose with KISS-ICP (written to ``path``, KITTI format, LiDAR
    poses with the first scan at the identity; read back from there if it exists) and
    return a reader that carries them."""
    from dynmap.io.export import write_trajectory_kitti
    from dynmap.odometry import kiss_icp_poses

    if path.exists():
        from dynmap.io.kitti import read_poses

        poses = read_poses(path, expected=len(reader))[: len(reader)]
        log.info("poses from %s", path)
    else:
        log.info("estimating poses with KISS-ICP over %d scans …", len(reader))
        poses = kiss_icp_poses((reader[i] for i in range(len(reader))), sensor=sensor)
        write_trajectory_kitti(path, poses)
    return PosedReader(reader, poses)


@dataclass
class RunInputs:
    """A run's inputs, agreeing on the sensor.

    Attributes:
        reader: the frames (``reader[i]``, ``len(reader)``).
        predictor: the network, or None where no method needs it (or p comes from files).
        sensor: the sensor of the range images: the run's, else the one the data's ring
            field shows, else the model's, else the reader's.
        beams: each scan's beams (``cfg.ordered``; :class:`~dynmap.pipeline.beams.BeamOrder`).
    """

    reader: Any
    predictor: Predictor | None
    sensor: SensorModel
    beams: BeamOrder

    @property
    def ordered(self) -> bool:
        """Scans are projected by their beams where these can be recovered."""
        return self.beams.ordered


def needs_network(cfg: MapRunConfig) -> bool:
    """The run's methods need p and no probability files give it."""
    return any(REGISTRY[m].needs_p for m in cfg.methods) and cfg.probabilities is None


def open_inputs(cfg: MapRunConfig, out: Path, *, network: bool | None = None,
                device: str | None = None, threads: int | None = None,
                reader: Any = None, predictor: Predictor | None = None) -> RunInputs:
    """Open a run's inputs, the same way in every process of every engine.

    Args:
        out: the results folder (KISS-ICP poses are read from / written to
            ``out/poses_kiss_icp.txt``).
        network: open the predictor (default: when :func:`needs_network`); a run that uses
            the network opens it also where only the sensor it implies is wanted.
        device, threads: for the predictor (default the config's).
        reader, predictor: already opened ones to use instead.

    Raises:
        ValueError: the methods need a model and none is given.
    """
    network = needs_network(cfg) if network is None else network
    sensor = get_sensor(cfg.sensor) if cfg.sensor else None
    if reader is None:
        reader = open_reader(cfg, sensor)
    if sensor is None and getattr(reader, "sensor_source", None) == "ring":
        sensor = reader.sensor  # detected from the data's ring field: it beats the model's
    if network and predictor is None:
        if cfg.model is None:
            raise ValueError("methods dynmap/paper need --model or --probabilities")
        predictor = Predictor(cfg.model, backend=cfg.backend,
                              device=cfg.device if device is None else device,
                              threads=cfg.threads if threads is None else threads,
                              sensor=sensor, missing_intensity=cfg.missing_intensity)
    sensor = sensor or (predictor.sensor if predictor else reader.sensor)
    if cfg.poses == "kiss-icp":
        reader = with_kiss_icp_poses(reader, sensor, Path(out) / "poses_kiss_icp.txt")
    elif not reader.has_poses:
        note = getattr(reader, "pose_note", None)
        raise DataError(reader.root, "the scans have no poses" + (f" ({note})" if note else "")
                        + "; a map needs them: give a poses file (poses.txt of LiDAR poses "
                        "in the folder, KITTI format) or use --poses kiss-icp")
    beams = BeamOrder(cfg.ordered, bool(reader.ordered), sensor)
    return RunInputs(reader, predictor if network else None, sensor, beams)


def selected_positions(cfg: MapRunConfig, n: int) -> list[int]:
    """Reader indices of the scans a run uses (``first_scan``, ``stride``, ``max_scans``)."""
    idx = list(range(cfg.first_scan, n, cfg.stride))
    return idx[: cfg.max_scans] if cfg.max_scans else idx


def frame_labels(frame: Frame) -> np.ndarray | None:
    """Per-point 0/1/2 ground truth for evaluation: SemanticKITTI/DMB labels, or KITTI
    boxes (points outside the camera image ignored); None for unlabelled frames."""
    if frame.dynamic is not None:
        return np.asarray(frame.dynamic, dtype=np.uint8)
    if frame.objects is not None and frame.calib is not None:
        from dynmap.model.samples import point_labels

        return point_labels(frame)
    return None


def probability_file(folder: Path, frame: Frame) -> np.ndarray:
    """(N,) float32 p of a frame's kept points from ``folder/<frame_id>.npy`` (file order,
    as ``dynmap predict`` writes it; NaN read as 0).

    Raises:
        DataError: no file, wrong length, values outside [0, 1].
    """
    path = folder / f"{frame.frame_id}.npy"
    if not path.exists():
        raise DataError(path, "no probabilities for this scan")
    p = np.load(path).astype(np.float32)
    n_file = len(frame.kept_mask) if frame.kept_mask is not None else frame.num_points
    if p.shape != (n_file,):
        raise DataError(path, f"holds {p.shape[0] if p.ndim else 0} values but the scan has "
                              f"{n_file} points")
    if frame.kept_mask is not None:
        p = p[frame.kept_mask]
    p = np.nan_to_num(p, nan=0.0)
    if p.min() < 0 or p.max() > 1:
        raise DataError(path, "probabilities outside [0, 1]")
    return p
