"""What a mapping run reads: the dataset (with estimated poses where asked), the predictor,
the sensor and the beam order, opened in one way for every engine (:func:`open_inputs`);
the scans it uses (:func:`selected_positions`); each scan's ground truth under each
objective (:func:`frame_truth`) and given probabilities (:func:`probability_file`)."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dynmap.backprojection import KnnBackProjection
from dynmap.classes import semantickitti_to_moving
from dynmap.errors import DataError
from dynmap.io.dataset import DatasetReader
from dynmap.io.frame import Frame
from dynmap.io.readers import detect_format, open_dataset
from dynmap.model.predictor import Predictor
from dynmap.pipeline.beams import BeamOrder
from dynmap.pipeline.mapping.config import MapRunConfig
from dynmap.pipeline.mapping.methods import REGISTRY
from dynmap.segments import SegmentSmoothing
from dynmap.sensors import SensorModel, get_sensor

__all__ = ["PosedReader", "RunInputs", "choose_model", "frame_truth", "has_intensity",
           "open_inputs", "open_reader", "probability_file", "selected_positions",
           "with_kiss_icp_poses"]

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
        model: the network opened (after :func:`choose_model`), or None.
        notices: what the choice of the model told the user.
    """

    reader: Any
    predictor: Predictor | None
    sensor: SensorModel
    beams: BeamOrder
    model: str | None = None
    notices: list[str] = dataclasses.field(default_factory=list)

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
    model, notices = cfg.model, []
    if network and predictor is None:
        if cfg.model is None:
            raise ValueError("methods dynmap/paper need --model or --probabilities")

        def open_predictor(name: str) -> Predictor:
            return Predictor(name, backend=cfg.backend,
                             device=cfg.device if device is None else device,
                             threads=cfg.threads if threads is None else threads,
                             sensor=sensor, missing_intensity=cfg.missing_intensity,
                             segments=SegmentSmoothing() if cfg.segments else None,
                             knn=KnnBackProjection() if cfg.segments else None)

        predictor = open_predictor(cfg.model)
        if "intensity" in predictor.channels:
            model, notices = choose_model(cfg, reader)
            if model != cfg.model:
                predictor = open_predictor(model)
                if "intensity" in predictor.channels:
                    raise DataError(Path(model), "the model for inputs without intensity "
                                                 "takes an intensity channel itself")
    sensor = sensor or (predictor.sensor if predictor else reader.sensor)
    if cfg.poses == "kiss-icp":
        reader = with_kiss_icp_poses(reader, sensor, Path(out) / "poses_kiss_icp.txt")
    elif not reader.has_poses:
        note = getattr(reader, "pose_note", None)
        raise DataError(reader.root, "the scans have no poses" + (f" ({note})" if note else "")
                        + "; a map needs them: give a poses file (poses.txt of LiDAR poses "
                        "in the folder, KITTI format) or use --poses kiss-icp")
    beams = BeamOrder(cfg.ordered, bool(reader.ordered), sensor)
    return RunInputs(reader, predictor if network else None, sensor, beams,
                     model if network else None, notices)


def has_intensity(frame: Frame) -> bool:
    """The frame carries reflectance: an intensity field that is not one constant value
    (a benchmark PCD's label field is read as a label, never as intensity)."""
    i = frame.intensity
    return i is not None and len(i) > 0 and bool(np.ptp(i) > 0)


def choose_model(cfg: MapRunConfig, reader: Any) -> tuple[str, list[str]]:
    """The network for a run whose model takes intensity: the model itself where the
    frames carry intensity; for frames without it (checked on the first selected scan),
    ``cfg.model_without_intensity`` or the shipped counterpart whose channels exclude
    intensity (:func:`dynmap.model.resolve.model_without_intensity`), with a notice.
    Where there is none (or ``same`` keeps the model), the model itself: scans with no
    intensity field then follow ``cfg.missing_intensity`` (refused with an error naming
    the scan, or fed zeros with a warning; :meth:`Predictor.check_inputs`), and scans whose
    field holds one constant value go through with a loud warning.

    Returns:
        the model to open, and the notices (also logged).
    """
    from dynmap.model.resolve import model_without_intensity

    positions = selected_positions(cfg, len(reader))
    if not positions:
        return cfg.model, []
    first = reader[positions[0]]
    if has_intensity(first):
        return cfg.model, []
    other = (None if cfg.model_without_intensity == "same" else
             model_without_intensity(cfg.model, cfg.model_without_intensity))
    if other is not None:
        note = (f"the scans carry no intensity: using the model {other!r} (channels without "
                f"intensity) instead of {cfg.model!r}")
        log.info(note)
        return other, [note]
    if first.intensity is None:
        if cfg.missing_intensity == "error":
            return cfg.model, []  # the first scan's check refuses it, naming the scan
        note = (f"WARNING: the scans carry no intensity; the model {cfg.model!r} takes an "
                "intensity channel and is fed zeros (--missing-intensity zeros): its "
                "probabilities will be poor")
        return cfg.model, [note]  # MissingInputs logs it once per run
    note = (f"WARNING: the scans' intensity is one constant value, but the model "
            f"{cfg.model!r} takes an intensity channel and no model without one is "
            "installed: its probabilities will be poor. Give --model-without-intensity "
            "CKPT (a model trained with --channels rangediff,height), or install the "
            "shipped light-noint.")
    log.warning(note)
    return cfg.model, [note]


def selected_positions(cfg: MapRunConfig, n: int) -> list[int]:
    """Reader indices of the scans a run uses (``first_scan``, ``stride``, ``max_scans``)."""
    idx = list(range(cfg.first_scan, n, cfg.stride))
    return idx[: cfg.max_scans] if cfg.max_scans else idx


def frame_truth(frame: Frame) -> dict[str, np.ndarray]:
    """The frame's per-point 0/1/2 ground truth under each objective it has labels for
    (:mod:`dynmap.classes`):

    * ``movable``: SemanticKITTI labels (movable classes), or KITTI boxes (points outside the
      camera image ignored);
    * ``moving``: what the format gives (a benchmark sequence's PCD labels), else derived from
      SemanticKITTI labels by the benchmark's rule (moving classes and ego points; beyond
      50 m ignored).
    """
    truth: dict[str, np.ndarray] = {}
    if frame.dynamic is not None:
        truth["movable"] = np.asarray(frame.dynamic, dtype=np.uint8)
    elif frame.objects is not None and frame.calib is not None:
        from dynmap.model.samples import point_labels

        truth["movable"] = point_labels(frame)
    if frame.moving is not None:
        truth["moving"] = np.asarray(frame.moving, dtype=np.uint8)
    elif frame.labels is not None:
        ranges = np.linalg.norm(frame.points.astype(np.float64), axis=1)
        truth["moving"] = semantickitti_to_moving(frame.labels, ranges)
    return truth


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
