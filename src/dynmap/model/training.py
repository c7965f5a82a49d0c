"""Training loop for the dynamic-probability networks (METHOD.md §1–3, paper section IV-A.4).

One idea in one module although it reaches 600 lines: the loop, its data stream and its
distributed bookkeeping share the trainer's state.

No file I/O: the pipeline (:mod:`dynmap.pipeline.train`) reads scans through a
:class:`ScanSet`, and receives checkpoints as plain dicts in its ``on_epoch_end`` callback.

* **Optimiser:** Adam with L2 weight decay (5e-4, added to the gradient as the AdapNet
  reference adds an L2 loss), learning rate decayed polynomially per iteration,
  ``lr · (1 − it / total)^0.9``.
* **Loss:** cross entropy over pixels, label 2 ignored, optional class weights (``none``,
  ``auto`` = inverse frequency ``n / (2 n_c)`` over the training set's labelled pixels, or two
  given numbers), optionally the dynamic pixels' weight shared out among each image's
  objects (``object_balance``, :func:`object_pixel_weights`); the mean is over labelled
  pixels (weighted), so a batch without any labelled pixel contributes 0 instead of NaN.
* **Normalisation:** per-channel means over the valid pixels of the training scans (the
  un-shifted, un-augmented images in the evaluation view: the camera window for box labels,
  the full 360° image otherwise), subtracted from every pixel, empty ones included (METHOD.md
  §1). Standard deviations are stored too and, with ``normalize="mean-std"`` (the default),
  divided by. Decision: the channels' scales differ by orders of magnitude (rangeDiff in m²
  reaches hundreds, intensity stays in [0, 1]), and the first convolution mixes them before
  any batch norm; unit variance lets each channel start with the same weight. Use
  ``normalize="mean"`` for the paper's zero-mean-only inputs. Both are stored with the model
  and applied by :class:`~dynmap.model.predict.TorchPredictor` / ``OnnxPredictor``.
* **Data:** :class:`ScanImages`, an ``IterableDataset`` that yields each scan's 20 images
  (:func:`dynmap.model.samples.scan_samples`), generated on the fly and seeded by (seed,
  epoch, scan), mixed across scans by a small shuffle buffer. With ``insert.enabled``
  objects are inserted into the scans first (:mod:`dynmap.model.insert`; real ones from a
  bank cut out of the training scans, :func:`scan_set_bank`). Scans are split between
  processes exactly as ``DistributedSampler`` splits them (it is used to draw the order) and
  then between data-loader workers.
* **Validation:** per-class IoU on *points* after back-projection (every point gets its
  pixel's probability; points without a pixel count as static), label 2 left out, every
  ``val_every`` epochs.
* **Multi-GPU:** under ``torchrun`` (``WORLD_SIZE`` > 1) the model is wrapped in
  DistributedDataParallel (NCCL on CUDA, gloo on CPU); each process takes ``batch_size``
  images per step; statistics, losses and confusion matrices are summed over processes;
  only rank 0 should write (:attr:`Trainer.is_main`). Batch norm statistics are per process.
* **Resume guarantee:** a checkpoint taken at the end of epoch k (model, optimiser and
  scheduler state, history, best value, torch RNG states) continues with epoch k + 1 exactly
  as an uninterrupted run would (every random draw of the data comes from generators keyed
  by epoch and scan; dropout uses the restored torch RNG), on the same device type and
  thread count. Work done after the last checkpoint is repeated.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import Field, field_validator, model_validator
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler, IterableDataset, get_worker_info

from dynmap.config import Strict
from dynmap.evaluation.iou import IoUAccumulator
from dynmap.io.frame import Frame
from dynmap.model import build_model
from dynmap.model.augment import AugmentConfig
from dynmap.model.checkpoint import FORMAT, VERSION, load_checkpoint, to_plain
from dynmap.model.insert import InsertConfig, Insertion
from dynmap.model.labels import pixel_labels
from dynmap.model.object_bank import ObjectBank, build_object_bank, labelled_scan_from_frame
from dynmap.model.predict import TorchPredictor, normalize_channels
from dynmap.model.resolve import resolve_checkpoint
from dynmap.model.samples import (
    SampleConfig,
    channel_sums,
    check_channels,
    means_stds,
    scan_samples,
    view_for,
)
from dynmap.model.window import view_input
from dynmap.projection import scan_rings
from dynmap.sensors import SensorModel


class TrainConfig(Strict):
    """Hyper-parameters of one training run (saved with the run and in every checkpoint)."""

    model: Literal["light", "adapnet"] = Field("light", description="Network: light or adapnet.")
    model_kwargs: dict[str, Any] = Field(
        default_factory=dict, description="Extra constructor arguments, e.g. widths for light.")
    channels: list[str] = Field(["rangediff", "intensity", "height"],
                                description="Input modalities, in order.")
    epochs: int = Field(30, ge=1, description="Passes over the training scans.")
    batch_size: int = Field(8, ge=1, description="Images per step (per process).")
    lr: float = Field(1e-3, gt=0, description="Initial learning rate of Adam.")
    lr_power: float = Field(0.9, ge=0, description="Power of the polynomial decay.")
    weight_decay: float = Field(5e-4, ge=0, description="L2 weight decay.")
    class_weights: str = Field("none", description="none, auto (inverse frequency) or w0,w1.")
    object_balance: float = Field(
        0.0, ge=0, le=1, description="Share the dynamic pixels' loss weight out among the "
        "objects of each image as size^-object_balance (0: per pixel, the paper; 1: every "
        "object alike), so small and far objects are not drowned by near cars (see "
        "object_pixel_weights).")
    object_weight_cap: float = Field(20.0, ge=1, description="Largest loss weight one pixel "
                                     "gets from object_balance.")
    channel_dropout: dict[str, float] = Field(
        default_factory=dict, description="Modality dropout: channel name -> probability "
        "that a training image shows that channel as its mean on every valid pixel, so the "
        "network cannot lean on one channel alone (e.g. {intensity: 0.3}).")
    column_mix: float = Field(
        0.0, ge=0, le=1, description="Chance that a training image gets one span of columns "
        "(an azimuth sector) from an image of another scan, channels and labels alike (the "
        "azimuth form of RangeFormer's RangeMix, Kong et al. 2023; PolarMix's scene swap in "
        "the range image): objects are then seen beside the surroundings of other places, "
        "against a network that judges an object by the scene around it. 0: off (no random "
        "draw is made).")
    column_mix_width: tuple[int, int] = Field(
        (64, 256), description="Fewest and most columns of the swapped span (uniform; "
        "clipped to the image): 64–256 of a 512-column window is 11–45°.")
    camera_shift: int = Field(
        0, ge=0, description="Box-labelled scans (labels in the camera's view only): each "
        "training image's window is the camera's columns moved by a random whole number of "
        "columns in [−camera_shift, camera_shift], so the labelled pixels sit anywhere in "
        "the window beside real, unlabelled (ignored) surroundings of the scan's sides, as "
        "the whole 360° image shows them at inference; with insert.labelled_ground_only "
        "off, objects inserted there are labelled. 0: always the forward window (no random "
        "draw is made).")
    seed: int = Field(0, description="Seed of the weights, data order and augmentations.")
    device: str = Field("cpu", pattern=r"^(cpu|auto|cuda(:\d+)?)$",
                        description="cpu, cuda, cuda:N or auto.")
    workers: int = Field(0, ge=0, description="Data-loader worker processes.")
    threads: int | None = Field(None, ge=1, description="Torch CPU threads (None: torch's "
                                "default, one per core).")
    normalize: Literal["mean", "mean-std"] = Field(
        "mean-std", description="Subtract the channel means (mean) and also divide by the "
                                "standard deviations (mean-std).")
    augment: bool = Field(True, description="Origin shifts and image augmentations.")
    origin_shifts: int = Field(3, ge=0, description="Shifted-origin images per scan.")
    shift_radius: float = Field(1.0, ge=0, description="Radius of the origin shifts [m].")
    augment_per_image: int = Field(4, ge=0, description="Augmented copies per range image.")
    crop_width: int | None = Field(None, ge=1, description="Columns of the training window; "
                                   "default a quarter of the sensor's columns (512 of 2048).")
    shuffle_buffer: int = Field(40, ge=0, description="Images mixed across scans.")
    val_every: int = Field(1, ge=1, description="Validate every n epochs (and after the last).")
    insert: InsertConfig = Field(default_factory=InsertConfig,
                                 description="Objects inserted into the training scans "
                                             "(off unless insert.enabled).")
    loss: Literal["cross-entropy", "cross-entropy+lovasz"] = Field(
        "cross-entropy", description="Cross entropy over labelled pixels (the paper), or plus "
        "the Lovász-softmax loss, a convex surrogate of 1 − IoU (Berman et al. 2018) that "
        "weighs the rare dynamic class by what it does to its IoU.")
    init_from: str | None = Field(
        None, description="A checkpoint whose weights and channel normalisation start this "
        "run (fine-tuning: the shipped model on one's own labelled scans, or a model "
        "pretrained on the synthetic world): a shipped model's name (light, light-noint), a "
        "run folder (its best.pt) or a .pt file; its network, network arguments, channels "
        "and normalisation must be this run's.")

    @field_validator("channels")
    @classmethod
    def _channels(cls, v: list[str]) -> list[str]:
        return list(check_channels(v))

    @field_validator("column_mix_width")
    @classmethod
    def _mix_width(cls, v: tuple[int, int]) -> tuple[int, int]:
        if not 1 <= v[0] <= v[1]:
            raise ValueError(f"column_mix_width needs 1 <= fewest <= most, got {v}")
        return v

    @model_validator(mode="after")
    def _dropout(self) -> TrainConfig:
        for name, q in self.channel_dropout.items():
            if name not in self.channels:
                raise ValueError(f"channel_dropout names {name!r}, not one of the channels "
                                 f"{self.channels}")
            if not 0.0 <= q <= 1.0:
                raise ValueError(f"channel_dropout[{name!r}] must lie in [0, 1], got {q}")
        return self

    @field_validator("class_weights")
    @classmethod
    def _weights(cls, v: str) -> str:
        parse_class_weights(v, None)
        return v

    def sample_config(self, use_rings: bool) -> SampleConfig:
        """The :class:`SampleConfig` these settings describe (no augmentation: 1 image)."""
        return SampleConfig(
            channels=tuple(self.channels),
            origin_shifts=self.origin_shifts if self.augment else 0,
            shift_radius=self.shift_radius,
            augment_per_image=self.augment_per_image if self.augment else 0,
            augment=AugmentConfig(), crop_width=self.crop_width, use_rings=use_rings,
            camera_shift=self.camera_shift)


def parse_class_weights(text: str, counts: np.ndarray | None) -> np.ndarray | None:
    """``none`` → None; ``auto`` → inverse frequency from (2,) pixel ``counts``; ``w0,w1``.

    Raises:
        ValueError: anything else, or non-positive weights.
    """
    t = text.strip().lower()
    if t == "none":
        return None
    if t == "auto":
        if counts is None:
            return None
        c = np.asarray(counts, dtype=np.float64)[:2]
        if (c <= 0).any():
            return None  # a class never occurs: weighting cannot help
        return (c.sum() / (2.0 * c)).astype(np.float32)
    try:
        w = np.array([float(x) for x in t.split(",")], dtype=np.float32)
    except ValueError:
        raise ValueError(f"class weights must be none, auto or two numbers 'w0,w1', got "
                         f"{text!r}") from None
    if w.shape != (2,) or not (w > 0).all():
        raise ValueError(f"class weights need two positive numbers, got {text!r}")
    return w


# ----------------------------------------------------------------------------- data


@dataclass
class ScanSet:
    """Labelled scans for training or validation.

    Attributes:
        frames: anything with ``len()`` and ``[i] -> Frame`` (a dataset reader).
        labeler: ``Frame -> (N,) uint8`` per-point labels 0/1/2.
        sensor: image geometry.
        kind: ``"boxes"`` (camera view) or ``"semantic"`` (360°).
        ordered: the scans are in KITTI beam order (the ordered path applies).
        indices: which of ``frames`` belong to the set (default all).
        verify_rings: beams recovered from the point order that look wrong (a scan cropped
            to the camera's view) fall back to the unordered path
            (:func:`dynmap.projection.ring_problem`).
        name: how the set is called in logs and checkpoints (e.g. its folder).
        bank: its labelled objects join the bank of real objects for insertion.
    """

    frames: Sequence
    labeler: Callable[[Frame], np.ndarray]
    sensor: SensorModel
    kind: str
    ordered: bool = False
    indices: list[int] | None = None
    verify_rings: bool = True
    name: str = ""
    bank: bool = True

    def __post_init__(self) -> None:
        if self.indices is None:
            self.indices = list(range(len(self.frames)))
        view_for(self.kind, True)  # validates kind

    def __len__(self) -> int:
        return len(self.indices)

    def load(self, k: int, use_rings: bool = True
             ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray]:
        """Scan ``k`` of the set: points (N, 3), intensity (N,) or None, ring (N,) or None,
        labels (N,) uint8."""
        frame = self.frames[self.indices[k]]
        labels = np.asarray(self.labeler(frame), dtype=np.uint8)
        ring = scan_rings(frame.points, self.sensor, frame.ring, self.ordered,
                          self.verify_rings) if use_rings else None
        return frame.points, frame.intensity, ring, labels


@dataclass
class TrainingScans:
    """The training scans of a run: one or more :class:`ScanSet` sources mixed per epoch.

    A source with share ``None`` contributes every scan to every epoch (the real labelled
    data, usually); a source with share ``r`` contributes ``round(r · n)`` scans per epoch,
    where ``n`` is the number of scans of the every-epoch sources, walking through the
    source in seeded random order across the epochs (so a large synthetic set is seen
    evenly, a little each epoch, and every scan before any repeats). Each source keeps its
    own labels and view (camera window for boxes, random windows for 360° labels).

    Attributes:
        sources: the scan sets; the first one's sensor, kind and ordering describe the model.
        shares: per source, None or the ratio above (> 0).
    """

    sources: list[ScanSet]
    shares: list[float | None]

    def __post_init__(self) -> None:
        if not self.sources or len(self.sources) != len(self.shares):
            raise ValueError("need one share (None or a ratio) per training source")
        if self.shares[0] is not None:
            raise ValueError("the first training source contributes every scan (share None)")
        for src, share in zip(self.sources, self.shares, strict=True):
            if share is not None and not share > 0:
                raise ValueError(f"a mixing ratio must be > 0, got {share}")
            if len(src) == 0:
                raise ValueError(f"training source {src.name or '?'} holds no scans")

    @classmethod
    def single(cls, scans: ScanSet) -> TrainingScans:
        return cls([scans], [None])

    @property
    def main(self) -> ScanSet:
        return self.sources[0]

    def per_epoch(self) -> list[int]:
        """Scans each source contributes to one epoch."""
        n = sum(len(s) for s, r in zip(self.sources, self.shares, strict=True) if r is None)
        return [len(s) if r is None else max(1, round(r * n))
                for s, r in zip(self.sources, self.shares, strict=True)]

    def epoch_items(self, seed: int, epoch: int) -> list[tuple[int, int, int]]:
        """(source, position in the source, occurrence) of the scans of ``epoch``, grouped by
        source; occurrence counts how often that scan came earlier in the same epoch."""
        items: list[tuple[int, int, int]] = []
        for j, (src, share, count) in enumerate(zip(self.sources, self.shares,
                                                    self.per_epoch(), strict=True)):
            if share is None:
                items += [(j, k, 0) for k in range(len(src))]
                continue
            n, start = len(src), epoch * count
            seen: dict[int, int] = {}
            for pos in range(start, start + count):
                cycle, at = divmod(pos, n)
                k = int(np.random.default_rng([seed, 7, j, cycle]).permutation(n)[at])
                items.append((j, k, seen.get(k, 0)))
                seen[k] = seen.get(k, 0) + 1
        return items

    def __len__(self) -> int:
        return sum(self.per_epoch())

    def describe(self) -> list[dict]:
        """Plain description of the sources (for checkpoints and logs)."""
        return [{"name": s.name, "kind": s.kind, "scans": len(s), "share": r,
                 "per_epoch": c}
                for s, r, c in zip(self.sources, self.shares, self.per_epoch(), strict=True)]


def scan_key(source: int, index: int) -> Hashable:
    """The identity of a training scan: its frame index in the main source, (source, frame
    index) in a mixed-in one (so a scan never receives its own objects from the bank)."""
    return index if source == 0 else (source, index)


def scan_set_bank(scans: ScanSet | TrainingScans, config: InsertConfig) -> ObjectBank:
    """The bank of real objects of the training scans: every source whose ``bank`` flag is
    set (simulated sources are left out: their objects come in as synthetic insertions)."""
    if isinstance(scans, ScanSet):
        scans = TrainingScans.single(scans)
    items = []
    for j, src in enumerate(scans.sources):
        if not src.bank:
            continue
        for k in range(len(src)):
            points, intensity, ring, labels = src.load(k, True)
            frame = src.frames[src.indices[k]]
            items.append(labelled_scan_from_frame(frame, labels, ring,
                                                  key=scan_key(j, src.indices[k])))
    return build_object_bank(items, scans.main.sensor, **config.bank_options())


class ScanImages(IterableDataset):
    """Yields ``(channels, labels)``: (C, H, W) float32 normalised, (H, W) int64 tensors.

    Every scan contributes ``config.images_per_scan`` images seeded by (seed, epoch, scan);
    call :meth:`set_epoch` before iterating. Scans are split between ``world`` processes by
    ``DistributedSampler`` (padded so every process gets as many) and then between the
    data-loader workers; a shuffle buffer of ``shuffle_buffer`` images mixes scans.
    """

    def __init__(self, scans: ScanSet | TrainingScans, config: SampleConfig, seed: int,
                 means: np.ndarray | None, stds: np.ndarray | None, rank: int = 0,
                 world: int = 1, shuffle_buffer: int = 40,
                 insertion: Insertion | None = None,
                 channel_dropout: dict[str, float] | None = None,
                 column_mix: float = 0.0, column_mix_width: tuple[int, int] = (64, 256)
                 ) -> None:
        """``channel_dropout``: channel name → probability that an image shows that channel
        as its training mean on every valid pixel (modality dropout; drawn from the scan's
        generator after its images, so no draw is made without it). ``column_mix``: chance
        that an image leaving the shuffle buffer takes a span of ``column_mix_width``
        columns from another scan's image still in it (:func:`mix_columns`; drawn from a
        generator of its own, so the images come in the same order with or without it)."""
        super().__init__()
        if not 0.0 <= column_mix <= 1.0:
            raise ValueError(f"column_mix must lie in [0, 1], got {column_mix}")
        self.column_mix, self.column_mix_width = float(column_mix), tuple(column_mix_width)
        self.dropout = [(config.channels.index(c), float(q))
                        for c, q in (channel_dropout or {}).items() if q > 0]
        if self.dropout and means is None:
            raise ValueError("channel dropout needs the channel means")
        if isinstance(scans, ScanSet):
            scans = TrainingScans.single(scans)
        self.scans, self.config, self.seed = scans, config, int(seed)
        self.insertion = insertion
        self.means, self.stds = means, stds
        self.rank, self.world = rank, world
        self.shuffle_buffer = shuffle_buffer
        self.views = [view_for(s.kind, training=True) for s in scans.sources]
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def scan_order(self) -> list[tuple[int, int, int]]:
        """This process's scans (source, position, occurrence) for the current epoch."""
        items = self.scans.epoch_items(self.seed, self.epoch)
        sampler = DistributedSampler(range(len(items)), num_replicas=self.world,
                                     rank=self.rank, shuffle=True, seed=self.seed)
        sampler.set_epoch(self.epoch)
        return [items[i] for i in sampler]

    def scan_rng(self, source: int, k: int, occurrence: int) -> np.random.Generator:
        """The generator of one scan's images: keyed by (seed, epoch, frame index), plus the
        source and occurrence for mixed-in sources (the main source's key is unchanged)."""
        index = self.scans.sources[source].indices[k]
        key = [self.seed, self.epoch, index]
        if source or occurrence:
            key += [source, occurrence]
        return np.random.default_rng(key)

    def batches(self, batch_size: int, workers: int) -> int:
        """Number of batches a DataLoader with ``workers`` yields per epoch."""
        n = math.ceil(len(self.scans) / self.world)
        per = self.config.images_per_scan
        if workers <= 1:
            return math.ceil(n * per / batch_size)
        return sum(math.ceil(len(range(w, n, workers)) * per / batch_size)
                   for w in range(workers))

    def __iter__(self):
        order = self.scan_order()
        info = get_worker_info()
        wid = 0
        if info is not None and info.num_workers > 1:
            wid = info.id
            order = order[info.id::info.num_workers]
        mix = np.random.default_rng([self.seed, self.epoch, self.rank, wid, 99])
        # its own generator: the column mix leaves the order of the images as it was
        swap = np.random.default_rng([self.seed, self.epoch, self.rank, wid, 98])
        # (channels, labels, which scan of the order): the scan tells a partner for the
        # column mix apart from the image's own siblings
        buf: list[tuple[torch.Tensor, torch.Tensor, int]] = []
        for n, (j, k, occurrence) in enumerate(order):
            source = self.scans.sources[j]
            points, intensity, ring, labels = source.load(k, self.config.use_rings)
            rng = self.scan_rng(j, k, occurrence)
            for s in scan_samples(points, intensity, labels, source.sensor, self.views[j],
                                  self.config, rng, ring, self.insertion,
                                  scan_key(j, source.indices[k])):
                channels = s.channels
                dropped = [c for c, q in self.dropout if rng.random() < q]
                if dropped:  # the image without these channels' information
                    channels = channels.copy()
                    for c in dropped:
                        channels[c][s.valid] = self.means[c]
                x = normalize_channels(channels, self.means, self.stds)
                buf.append((torch.from_numpy(np.ascontiguousarray(x)),
                            torch.from_numpy(s.labels.astype(np.int64)), n))
            while len(buf) > self.shuffle_buffer:
                j = int(mix.integers(len(buf)))
                buf[j], buf[-1] = buf[-1], buf[j]
                yield self._mixed(buf.pop(), buf, swap)
        mix.shuffle(buf)
        while buf:
            yield self._mixed(buf.pop(0), buf, swap)

    def _mixed(self, item: tuple[torch.Tensor, torch.Tensor, int],
               others: list[tuple[torch.Tensor, torch.Tensor, int]],
               rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """The image leaving the buffer, with ``column_mix`` a span of columns from an image
        of another scan among ``others`` (unchanged); none there: the image as it is."""
        x, y, scan = item
        if self.column_mix <= 0 or rng.random() >= self.column_mix:
            return x, y
        partners = [i for i, other in enumerate(others)
                    if other[2] != scan and other[0].shape == x.shape]
        if not partners:
            return x, y
        x2, y2, _ = others[partners[int(rng.integers(len(partners)))]]
        cols = x.shape[-1]
        lo, hi = (min(v, cols) for v in self.column_mix_width)
        width = int(rng.integers(lo, hi + 1))
        start = int(rng.integers(0, cols - width + 1))
        return mix_columns(x, y, x2, y2, start, width)


def mix_columns(channels: torch.Tensor, labels: torch.Tensor, other_channels: torch.Tensor,
                other_labels: torch.Tensor, start: int, width: int
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Columns ``start … start + width − 1`` of one image replaced by another image's.

    Args:
        channels, other_channels: (C, H, W) float32 normalised inputs.
        labels, other_labels: (H, W) int64 labels 0/1/2.
        start, width: the span (clipped to the W columns).

    Returns:
        New (C, H, W) and (H, W) tensors (the inputs are not modified). The images' columns
        are azimuths of scans from the same sensor, so the span is a sector of the other
        scan turned about the sensor's axis: every row keeps its elevation, and what lies
        in the sector takes the other scan's labels (its ignore pixels too).
    """
    if channels.shape != other_channels.shape or labels.shape != other_labels.shape:
        raise ValueError(f"images to mix must have one shape, got {tuple(channels.shape)} "
                         f"and {tuple(other_channels.shape)}")
    if width < 0:
        raise ValueError(f"span width must be >= 0, got {width}")
    a = max(0, int(start))
    b = min(channels.shape[-1], int(start) + int(width))
    x, y = channels.clone(), labels.clone()
    if b > a:
        x[..., a:b] = other_channels[..., a:b]
        y[..., a:b] = other_labels[..., a:b]
    return x, y


def training_statistics(scans: TrainingScans, channels: Sequence[str], seed: int,
                        crop_width: int | None = None, rank: int = 0, world: int = 1
                        ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`scan_statistics` over the scans of the first epoch (every source in its
    share), this process's part (every ``world``-th scan from ``rank``)."""
    sums = np.zeros((len(channels), 3))
    counts = np.zeros(3, dtype=np.int64)
    items = scans.epoch_items(seed, 0)[rank::world]
    for j, src in enumerate(scans.sources):
        positions = [k for s, k, occurrence in items if s == j and occurrence == 0]
        if positions:
            a, b = scan_statistics(src, channels, crop_width, True, positions)
            sums, counts = sums + a, counts + b
    return sums, counts


def scan_statistics(scans: ScanSet, channels: Sequence[str], crop_width: int | None = None,
                    use_rings: bool = True, positions: Sequence[int] | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Sums for the normalisation and the class weights over the given scans.

    Each scan is projected once from its own origin and cut to its evaluation view.

    Returns:
        sums: (C, 3) float64 [count, sum, sum of squares] over valid pixels per channel.
        counts: (3,) int64 pixels labelled 0, 1, 2 in the view (padding left out).
    """
    view = view_for(scans.kind, training=False)
    sums = np.zeros((len(channels), 3))
    counts = np.zeros(3, dtype=np.int64)
    if not len(scans):
        return sums, counts
    for k in (range(len(scans)) if positions is None else positions):
        points, intensity, ring, labels = scans.load(k, use_rings)
        vi = view_input(points, intensity, scans.sensor, tuple(channels), view, ring,
                        crop_width)
        valid = vi.crop.apply(vi.image.valid, False)
        sums += channel_sums(vi.channels, valid)
        lab = vi.crop.apply(pixel_labels(labels, vi.image.pixel_point), 255)  # 255: padding
        counts += np.bincount(lab[lab != 255].astype(np.int64), minlength=3)[:3]
    return sums, counts


# ----------------------------------------------------------------------------- distributed


@dataclass(frozen=True)
class DistContext:
    """This process's place in a (possibly single-process) run."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1


def init_distributed(device: str = "cpu") -> DistContext:
    """Join the process group ``torchrun`` set up (env ``WORLD_SIZE`` > 1), else single.

    Backend: NCCL for CUDA devices, gloo for CPU.
    """
    import os

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext()
    import torch.distributed as dist

    rank = int(os.environ["RANK"])
    local = int(os.environ.get("LOCAL_RANK", "0"))
    cuda = resolve_device(device).type == "cuda"
    if cuda:
        torch.cuda.set_device(local)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if cuda else "gloo")
    return DistContext(rank, world, local)


def shutdown_distributed() -> None:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def resolve_device(name: str, ctx: DistContext | None = None) -> torch.device:
    """``cpu``, ``cuda``, ``cuda:N`` or ``auto`` → a torch device (``cuda`` under torchrun
    means this process's local GPU)."""
    name = name.strip().lower()
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError("--device cuda was asked for but this torch build sees no GPU "
                             "(use --device cpu)")
        if name == "cuda" and ctx is not None:
            return torch.device("cuda", ctx.local_rank)
        return torch.device(name)
    if name != "cpu":
        raise ValueError(f"unknown device {name!r}; use cpu, cuda, cuda:N or auto")
    return torch.device("cpu")


def _all_sum(values: np.ndarray, ctx: DistContext, device: torch.device) -> np.ndarray:
    """Sum a numpy array over all processes (identity in a single process)."""
    if not ctx.distributed:
        return values
    import torch.distributed as dist

    t = torch.as_tensor(np.asarray(values, dtype=np.float64), device=device)
    dist.all_reduce(t)
    return t.cpu().numpy().astype(np.asarray(values).dtype)


# ----------------------------------------------------------------------------- trainer


def masked_cross_entropy(logits: torch.Tensor, target: torch.Tensor,
                         weight: torch.Tensor | None = None, ignore: int = 2,
                         pixel_weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean cross entropy over pixels whose label is not ``ignore`` (weighted mean with the
    class weights ``weight`` (C,) times the per-pixel weights ``pixel_weight`` (N, H, W));
    0 (with a gradient path) when no pixel is labelled."""
    keep = target != ignore
    if pixel_weight is None:
        total = F.cross_entropy(logits, target, weight=weight, ignore_index=ignore,
                                reduction="sum")
        if weight is None:
            denom = keep.sum().to(total.dtype)
        else:
            denom = weight[target[keep]].sum()
        return total / denom.clamp_min(1e-12)
    per_pixel = F.cross_entropy(logits, target, weight=weight, ignore_index=ignore,
                                reduction="none")  # class weight included, 0 where ignored
    w = pixel_weight.to(per_pixel.dtype)
    total = (per_pixel * w).sum()
    class_w = 1.0 if weight is None else weight[target.clamp(0, len(weight) - 1)]
    denom = (w * class_w * keep).sum()
    return total / denom.clamp_min(1e-12)


def object_pixel_weights(target: np.ndarray, exponent: float, cap: float,
                         dynamic: int = 1) -> np.ndarray:
    """Per-pixel loss weights that balance the movable objects of each image.

    Pooled over pixels, one car beside the sensor outweighs every pedestrian and distant car
    of the training set together (thousands of pixels against tens), so a network can leave
    the small ones static at almost no cost. Here, per image, the dynamic pixels are split
    into 8-connected components (each ≈ one object, or a few that touch in the image); a
    component of n pixels gets the weight ∝ n^-exponent, scaled so the image's dynamic pixels
    keep their total weight (the static/dynamic balance is unchanged, only shared out among
    the objects differently), then capped at ``cap``. Other pixels weigh 1.

    Args:
        target: (N, H, W) integer labels (``dynamic`` marks movable pixels; others any value).
        exponent: 0 = every pixel alike (all weights 1), 1 = every object alike.
        cap: largest weight a pixel may get (≥ 1).
    Returns:
        (N, H, W) float32 weights.
    """
    from scipy import ndimage

    weights = np.ones(target.shape, np.float32)
    if exponent == 0:
        return weights
    eight = np.ones((3, 3), bool)
    for i in range(target.shape[0]):
        components, count = ndimage.label(target[i] == dynamic, structure=eight)
        if count < 2:
            continue  # one object (or none): nothing to share out
        sizes = np.bincount(components.ravel())[1:].astype(np.float64)
        raw = sizes ** -exponent
        per_pixel = raw * sizes.sum() / (raw * sizes).sum()
        lookup = np.concatenate([[1.0], np.minimum(per_pixel, cap)]).astype(np.float32)
        weights[i] = lookup[components]
    return weights


def _lovasz_grad(gt_sorted: torch.Tensor) -> torch.Tensor:
    """Gradient of the Lovász extension of the Jaccard loss w.r.t. sorted errors (Berman et
    al. 2018, Alg. 1): the Jaccard loss increments along the sorted ground truth."""
    gts = gt_sorted.sum()
    intersection = gts - gt_sorted.cumsum(0)
    union = gts + (1.0 - gt_sorted).cumsum(0)
    jaccard = 1.0 - intersection / union
    if len(jaccard) > 1:
        jaccard[1:] = jaccard[1:] - jaccard[:-1]
    return jaccard


def lovasz_softmax(logits: torch.Tensor, target: torch.Tensor, ignore: int = 2) -> torch.Tensor:
    """Lovász-softmax loss over the labelled pixels of a batch (Berman, Rannen Triki and
    Blaschko, CVPR 2018): the convex surrogate of 1 − IoU, per class, averaged over the
    classes present. For one-hot probabilities it equals the mean of 1 − IoU_c exactly.

    Args:
        logits: (N, C, H, W); target: (N, H, W) int64 labels, ``ignore`` left out.
    """
    probs = torch.softmax(logits, 1).permute(0, 2, 3, 1).reshape(-1, logits.shape[1])
    labels = target.reshape(-1)
    keep = labels != ignore
    probs, labels = probs[keep], labels[keep]
    losses = []
    for c in range(probs.shape[1]):
        fg = (labels == c).to(probs.dtype)
        if fg.sum() == 0:
            continue
        errors = (fg - probs[:, c]).abs()
        errors_sorted, order = torch.sort(errors, descending=True)
        losses.append(torch.dot(errors_sorted, _lovasz_grad(fg[order])))
    if not losses:
        return logits.sum() * 0.0
    return torch.stack(losses).mean()


@dataclass
class EpochRecord:
    """What one epoch did (plain numbers, for the history)."""

    epoch: int
    loss: float
    lr: float
    images: int
    seconds: float
    images_per_s: float
    val: dict | None = None

    def to_dict(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k != "val"}
        if self.val is not None:
            d.update({f"val_{k}": v for k, v in self.val.items()})
        return d


#: ``on_batch(trainer, batch_index, batches, loss, images_per_s)``
BatchCallback = Callable[["Trainer", int, int, float, float], None]
#: ``on_epoch_end(trainer, record)``
EpochCallback = Callable[["Trainer", EpochRecord], None]


class Trainer:
    """Trains one network on a :class:`ScanSet`.

    Args:
        config: hyper-parameters.
        train: training scans.
        val: validation scans, or None.
        ctx: distributed context (default: a single process).
        state: a checkpoint from :meth:`checkpoint` to resume from (its statistics are reused;
            the configuration must be the one it was trained with).
        bank: real objects for ``config.insert`` (default: built from ``train`` when
            insertion is on and takes bank objects).
    """

    def __init__(self, config: TrainConfig, train: ScanSet | TrainingScans,
                 val: ScanSet | None = None, ctx: DistContext | None = None,
                 state: dict | None = None, bank: ObjectBank | None = None) -> None:
        if isinstance(train, ScanSet):
            train = TrainingScans.single(train)
        self.config = config
        self.ctx = ctx or DistContext()
        self.device = resolve_device(config.device, self.ctx)
        if config.threads is not None:
            torch.set_num_threads(config.threads)
        self.train_set, self.val_set = train, val
        self.channels = tuple(config.channels)
        self.sample_config = config.sample_config(use_rings=True)
        torch.manual_seed(config.seed)
        kwargs = {"seed": config.seed, **config.model_kwargs}
        self.net = build_model(config.model, len(self.channels), **kwargs).to(self.device)
        init_meta = None
        if config.init_from is not None and state is None:
            init_meta = self._init_from(config.init_from)
        self.model: nn.Module = self.net
        if self.ctx.distributed:
            from torch.nn.parallel import DistributedDataParallel

            ids = [self.device.index] if self.device.type == "cuda" else None
            self.model = DistributedDataParallel(self.net, device_ids=ids)
        self.epoch = 0
        self.history: list[dict] = []
        self.best = -math.inf
        self.best_epoch = 0
        if state is not None:
            meta = state["meta"]
            self.means = np.asarray(meta["means"], dtype=np.float64)
            self.stds = np.asarray(meta["stds"], dtype=np.float64) if meta.get("stds") \
                else None
            self.raw_stds = np.asarray(meta["channel_stds"], dtype=np.float64)
            self.class_counts = np.asarray(meta["class_counts"], dtype=np.int64)
        else:
            self._compute_statistics()
            if init_meta is not None:  # the pretrained weights expect their normalisation
                self.means = np.asarray(init_meta["means"], dtype=np.float64)
                self.raw_stds = np.asarray(init_meta["channel_stds"], dtype=np.float64)
                self.stds = (np.asarray(init_meta["stds"], dtype=np.float64)
                             if init_meta.get("stds") else None)
        w = parse_class_weights(config.class_weights, self.class_counts)
        self.class_weights = None if w is None else torch.as_tensor(w, device=self.device)
        self.insertion = None
        if config.insert.enabled:
            if bank is None and config.insert.synthetic_share < 1:
                bank = scan_set_bank(train, config.insert)
            self.insertion = Insertion(config.insert, bank)
        self.data = ScanImages(train, self.sample_config, config.seed, self.means, self.stds,
                               self.ctx.rank, self.ctx.world, config.shuffle_buffer,
                               self.insertion, config.channel_dropout, config.column_mix,
                               config.column_mix_width)
        self.batches_per_epoch = self.data.batches(config.batch_size, config.workers)
        self.total_iters = max(1, config.epochs * self.batches_per_epoch)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=config.lr,
                                          weight_decay=config.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.PolynomialLR(
            self.optimizer, total_iters=self.total_iters, power=config.lr_power)
        if state is not None:
            self._load(state)

    def _init_from(self, name_or_path: str) -> dict:
        """Copy the weights of checkpoint ``name_or_path`` (a shipped model's name, a run
        folder or a ``.pt`` file; :func:`~dynmap.model.resolve.resolve_checkpoint`) into the
        network; returns its meta."""
        path = resolve_checkpoint(name_or_path)
        net, meta = load_checkpoint(path)
        mine = {k: v for k, v in self.net.model_kwargs.items() if k != "seed"}
        theirs = {k: v for k, v in net.model_kwargs.items() if k != "seed"}
        if net.model_name != self.config.model or mine != theirs:
            raise ValueError(f"init_from {path}: a {net.model_name} {theirs} network, this run "
                             f"trains {self.config.model} {mine}")
        if list(meta.get("channels", [])) != list(self.channels):
            raise ValueError(f"init_from {path}: channels {meta.get('channels')}, this run "
                             f"{list(self.channels)}")
        if (meta.get("stds") is None) != (self.config.normalize == "mean"):
            raise ValueError(f"init_from {path}: normalised otherwise than this run "
                             f"({self.config.normalize})")
        self.net.load_state_dict(net.state_dict())
        return meta

    # -- statistics

    def _compute_statistics(self) -> None:
        sums, counts = training_statistics(self.train_set, self.channels, self.config.seed,
                                           self.config.crop_width, self.ctx.rank,
                                           self.ctx.world)
        sums = _all_sum(sums, self.ctx, self.device)
        counts = _all_sum(counts, self.ctx, self.device)
        mean, std = means_stds(sums)
        self.means = mean
        self.raw_stds = std
        self.stds = std if self.config.normalize == "mean-std" else None
        self.class_counts = counts

    @property
    def is_main(self) -> bool:
        return self.ctx.is_main

    # -- one epoch

    def train_epoch(self, on_batch: BatchCallback | None = None) -> EpochRecord:
        """Train one pass over the scans (epoch number ``self.epoch``)."""
        cfg = self.config
        self.data.set_epoch(self.epoch)
        loader = DataLoader(self.data, batch_size=cfg.batch_size, num_workers=cfg.workers,
                            pin_memory=self.device.type == "cuda",
                            persistent_workers=False)
        self.model.train()
        start = time.perf_counter()
        loss_sum = np.zeros(2)  # [sum of batch loss · images, images]
        lr = self.optimizer.param_groups[0]["lr"]
        for b, (x, y) in enumerate(loader):
            pixel_weight = None
            if cfg.object_balance > 0:  # from the loader's CPU labels
                pixel_weight = torch.from_numpy(object_pixel_weights(
                    y.numpy(), cfg.object_balance, cfg.object_weight_cap)).to(self.device)
            x = x.to(self.device, non_blocking=True)
            y = y.to(self.device, non_blocking=True)
            logits = self.model(x)
            loss = masked_cross_entropy(logits, y, self.class_weights,
                                        pixel_weight=pixel_weight)
            if self.config.loss == "cross-entropy+lovasz":
                loss = loss + lovasz_softmax(logits, y)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            self.scheduler.step()
            value = float(loss.detach())
            loss_sum += (value * len(x), len(x))
            if on_batch is not None:
                rate = loss_sum[1] * self.ctx.world / max(time.perf_counter() - start, 1e-9)
                on_batch(self, b + 1, self.batches_per_epoch, value, rate)
        seconds = time.perf_counter() - start
        loss_sum = _all_sum(loss_sum, self.ctx, self.device)
        images = int(loss_sum[1])
        return EpochRecord(epoch=self.epoch + 1, loss=float(loss_sum[0] / max(images, 1)),
                           lr=float(lr), images=images, seconds=seconds,
                           images_per_s=images / max(seconds, 1e-9))

    def validate(self) -> dict:
        """IoU on the validation scans' points (see the module docstring)."""
        if self.val_set is None:
            return {}
        view = view_for(self.val_set.kind, training=False)
        predictor = TorchPredictor(self.net, self.means, self.stds, self.device)
        acc = IoUAccumulator()
        missing = 0
        try:
            for k in range(self.ctx.rank, len(self.val_set), self.ctx.world):
                points, intensity, ring, labels = self.val_set.load(k, True)
                vi = view_input(points, intensity, self.val_set.sensor, self.channels, view,
                                ring, self.config.crop_width)
                p = vi.point_values(predictor(vi.channels), fill=np.nan)
                lost = np.isnan(p)
                missing += int((lost & (labels != 2)).sum())
                acc.add(labels, np.where(lost, 0.0, p))
        finally:
            self.model.train()
        cm = _all_sum(acc.confusion, self.ctx, self.device)
        missing = int(_all_sum(np.array([missing]), self.ctx, self.device)[0])
        acc.confusion = cm.astype(np.int64)
        out = acc.as_dict()
        out["points_without_pixel"] = missing
        return out

    def fit(self, on_epoch_end: EpochCallback | None = None,
            on_batch: BatchCallback | None = None) -> list[dict]:
        """Train from ``self.epoch`` to ``config.epochs``; returns the history."""
        while self.epoch < self.config.epochs:
            rec = self.train_epoch(on_batch)
            last = rec.epoch == self.config.epochs
            if self.val_set is not None and (rec.epoch % self.config.val_every == 0 or last):
                rec.val = self.validate()
            self.epoch = rec.epoch
            score = rec.val["iou_mean"] if rec.val else -rec.loss
            if rec.val is None and self.val_set is not None:
                score = -math.inf  # not validated this epoch: never the best
            if not math.isnan(score) and score > self.best:
                self.best, self.best_epoch = float(score), rec.epoch
            self.history.append(rec.to_dict())
            if on_epoch_end is not None:
                on_epoch_end(self, rec)
        return self.history

    # -- checkpoints

    def meta(self) -> dict:
        """What inference needs beside the weights (plain values)."""
        main = self.train_set.main
        s = main.sensor
        return {
            "channels": list(self.channels), "means": self.means.tolist(),
            "stds": None if self.stds is None else self.stds.tolist(),
            "channel_stds": self.raw_stds.tolist(), "normalize": self.config.normalize,
            "sensor": {"name": s.name, "elevations_deg": list(map(float, s.elevations_deg)),
                       "cols": s.cols, "mount_height": s.mount_height,
                       "max_range": s.max_range, "min_range": s.min_range},
            "ordered": bool(main.ordered), "label_kind": main.kind,
            "training_sources": self.train_set.describe(),
            "crop_width": self.sample_config.width(s),
            "class_counts": self.class_counts.tolist(),
            "class_weights": None if self.class_weights is None
            else self.class_weights.cpu().tolist(),
            "train_config": self.config.model_dump(mode="json"), "epoch": self.epoch,
            "init_from": self.config.init_from,
            "best_epoch": self.best_epoch,
            "last": self.history[-1] if self.history else None,
        }

    def checkpoint(self, training_state: bool = True) -> dict:
        """A dict for ``torch.save``, loadable by :func:`dynmap.model.checkpoint.
        load_checkpoint`; with ``training_state`` also what :class:`Trainer` resumes from."""
        payload: dict[str, Any] = {
            "format": FORMAT, "version": VERSION, "model_name": self.net.model_name,
            "model_kwargs": to_plain(dict(self.net.model_kwargs), "model_kwargs"),
            "state_dict": {k: v.detach().cpu().clone() for k, v in self.net.state_dict().items()},
            "weights_dtype": "float32", "meta": to_plain(self.meta(), "meta"),
        }
        if training_state:
            payload["training"] = {
                "epoch": self.epoch, "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(),
                "history": to_plain(self.history, "history"), "best": self.best,
                "best_epoch": self.best_epoch, "torch_rng": torch.get_rng_state(),
                "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
            }
        return payload

    def _load(self, state: dict) -> None:
        tr = state.get("training")
        if tr is None:
            raise ValueError("checkpoint holds no training state (it is a model-only file); "
                             "resume from last.pt")
        self.net.load_state_dict({k: v.to(self.device) for k, v in state["state_dict"].items()})
        self.optimizer.load_state_dict(tr["optimizer"])
        self.scheduler.load_state_dict(tr["scheduler"])
        self.epoch = int(tr["epoch"])
        self.history = list(tr["history"])
        self.best, self.best_epoch = float(tr["best"]), int(tr["best_epoch"])
        torch.set_rng_state(tr["torch_rng"])
        if tr["cuda_rng"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(tr["cuda_rng"])
