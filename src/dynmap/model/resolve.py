"""Find a trained model by name or path and open it with an inference backend.

Names: ``light`` is the model that ships inside the package (``dynmap/data/light.pt`` and its
export ``light.onnx``); ``light-noint`` its counterpart without the intensity channel (where
installed), which :func:`model_without_intensity` picks for inputs without intensity;
``adapnet`` is ``dynmap/data/adapnet.pt`` where a user has put it (the
weights, about 94 MB in float32, are too large to ship; train them with ``dynmap train
--model adapnet``). Anything else is a path to a checkpoint (``.pt``, e.g. a run's
``best.pt``) or an ONNX file.

Backends: ``onnx`` (onnxruntime, CPU) and ``torch``. ``auto`` picks ONNX for an ``.onnx``
path, or when an ``.onnx`` file of the same name sits beside the checkpoint, the device is
the CPU, and that file is the checkpoint's export: for a shipped model by name, for a
checkpoint named by its path only where the ONNX file records the checkpoint's SHA-256
(``dynmap export`` writes it), so a stale ``.onnx`` beside a retrained ``best.pt`` never
replaces it; torch otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

from dynmap.errors import DataError
from dynmap.resources import data_path
from dynmap.sensors import SENSORS, SensorModel, get_sensor

__all__ = ["BACKENDS", "SHIPPED", "WITHOUT_INTENSITY", "Backend", "LoadedModel",
           "model_without_intensity", "open_model", "resolve_checkpoint", "resolve_model",
           "sensor_from_meta", "shipped_models_without"]

#: Model names and the file each one means in ``dynmap/data``.
SHIPPED = {"light": "light.pt", "adapnet": "adapnet.pt", "light-noint": "light-noint.pt"}
#: a shipped model's counterpart whose channels exclude intensity, for inputs that have
#: none (the Dynamic Map Benchmark's PCDs, whose intensity field holds labels; many bags)
WITHOUT_INTENSITY = {"light": "light-noint"}
#: inference backends (see the module docstring)
Backend = Literal["auto", "onnx", "torch"]
BACKENDS: tuple[str, ...] = get_args(Backend)

TRAIN_HINT = {
    "light": "python scripts/train_shipped_model.py --out runs/shipped --kitti "
             "KITTI/object/training --install (README: How the shipped model was made)",
    "light-noint": "python scripts/train_shipped_model.py --out runs/shipped --name "
                   "light-noint --channels rangediff,height --kitti KITTI/object/training "
                   "--install (README: How the shipped model was made)",
    "adapnet": "dynmap train --data KITTI/object/training --format kitti-object --model "
               "adapnet --device cuda --out runs/adapnet, then copy runs/adapnet/best.pt to "
               "{path} (or pass --model runs/adapnet/best.pt)",
}


def resolve_model(name_or_path: str | Path) -> Path:
    """``light`` / ``adapnet`` / a path → the model file's path.

    Raises:
        DataError: the file does not exist (for names: with how to make it).
    """
    key = str(name_or_path)
    if key in SHIPPED:
        path = data_path(SHIPPED[key])
        if not path.exists():
            raise DataError(path, f"the {key!r} model is not installed. Make it with: "
                                  + TRAIN_HINT[key].format(path=path))
        return path
    path = Path(name_or_path)
    if not path.exists():
        raise DataError(path, "model file does not exist (give a checkpoint .pt, an .onnx "
                              f"file, or one of the names {', '.join(SHIPPED)})")
    if path.is_dir():
        for cand in ("best.pt", "last.pt"):
            if (path / cand).exists():
                return path / cand
        raise DataError(path, "is a folder without best.pt or last.pt")
    return path


def resolve_checkpoint(name_or_path: str | Path) -> Path:
    """As :func:`resolve_model`, for a trainable ``.pt`` checkpoint (to fine-tune from).

    Raises:
        DataError: the file does not exist, or is an ONNX export (no trainable weights).
    """
    path = resolve_model(name_or_path)
    if path.suffix == ".onnx":
        raise DataError(path, "an ONNX export holds no trainable weights; start from its .pt "
                              "checkpoint")
    return path


def shipped_models_without(channel: str) -> list[str]:
    """Names of the installed shipped models (:data:`SHIPPED`) that do not take ``channel``
    (e.g. a model for scans without intensity). Opens each installed one; unreadable ones
    are left out."""
    names = []
    for name in SHIPPED:
        if not data_path(SHIPPED[name]).exists():
            continue
        try:
            if channel not in open_model(name).channels:
                names.append(name)
        except (DataError, ValueError, ImportError):
            continue
    return names


def sensor_from_meta(meta: dict[str, Any]) -> SensorModel | None:
    """The sensor a model was trained with (None if the meta does not say)."""
    s = meta.get("sensor")
    if not s:
        return None
    if isinstance(s, str):
        return get_sensor(s)
    known = SENSORS.get(s.get("name"))
    elev = tuple(float(e) for e in s["elevations_deg"])
    if known is not None and tuple(known.elevations_deg) == elev and known.cols == s["cols"]:
        return known
    kw = {k: s[k] for k in ("mount_height", "max_range", "min_range") if k in s}
    return SensorModel(s.get("name", "custom"), elev, cols=int(s["cols"]), **kw)


@dataclass
class LoadedModel:
    """An opened model: ``predictor(channels) -> p`` plus what inference needs to know.

    Attributes:
        predictor: :class:`~dynmap.model.predict.TorchPredictor` or
            :class:`~dynmap.model.inference.OnnxPredictor`.
        meta: the stored meta (channels, means, stds, sensor, label_kind, crop_width, ...).
        backend: ``onnx`` or ``torch``.
        path: the file given (checkpoint or ONNX).
        onnx_path: the ONNX file run, if any.
    """

    predictor: Any
    meta: dict[str, Any]
    backend: str
    path: Path
    onnx_path: Path | None = None

    @property
    def channels(self) -> tuple[str, ...]:
        ch = self.meta.get("channels")
        if not ch:
            raise DataError(self.path, "the model does not say which channels it takes "
                                       "(no 'channels' in its meta)")
        return tuple(ch)

    @property
    def sensor(self) -> SensorModel | None:
        return sensor_from_meta(self.meta)


def open_model(name_or_path: str | Path, backend: str = "auto", device: str = "cpu",
               threads: int | None = None, export_to: str | Path | None = None) -> LoadedModel:
    """Resolve and open a model.

    Args:
        backend: ``auto``, ``onnx`` or ``torch`` (see the module docstring).
        device: torch device for the torch backend (ONNX runs on the CPU).
        threads: intra-op threads (None: the backend's default).
        export_to: with ``backend="onnx"`` and a checkpoint that has no ``.onnx`` beside it,
            export one here first; None: refuse.

    Raises:
        DataError: missing or unreadable files. ValueError: bad backend.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; use {', '.join(BACKENDS)}")
    path = resolve_model(name_or_path)
    is_onnx = path.suffix == ".onnx"
    if is_onnx and backend == "torch":
        raise ValueError(f"{path} is an ONNX file; the torch backend needs a .pt checkpoint")
    sibling = path.with_suffix(".onnx")
    if backend == "auto":
        exported = sibling.exists() and str(device) == "cpu" and (
            str(name_or_path) in SHIPPED or exported_from(sibling, path))
        backend = "onnx" if is_onnx or exported else "torch"
    if backend == "torch":
        from dynmap.model.checkpoint import load_checkpoint
        from dynmap.model.predict import TorchPredictor

        model, meta = load_checkpoint(path, device=device)
        pred = TorchPredictor(model, meta.get("means"), meta.get("stds"), device, threads)
        return LoadedModel(pred, meta, "torch", path)
    from dynmap.model.inference import OnnxPredictor

    onnx_path = path if is_onnx else sibling
    if not onnx_path.exists():
        if export_to is None:
            raise DataError(onnx_path, "no ONNX file beside the checkpoint; make one with "
                                       f"`dynmap export --model {path} --out {onnx_path}` or "
                                       "use --backend torch")
        from dynmap.model.checkpoint import load_checkpoint
        from dynmap.model.export import export_onnx

        model, meta = load_checkpoint(path)
        onnx_path = export_onnx(model, export_to, height=_example_height(model, meta),
                                meta={**meta, SOURCE_KEY: file_sha256(path)})
    pred = OnnxPredictor(onnx_path, threads=threads)
    return LoadedModel(pred, dict(pred.info.get("meta", {})), "onnx", path, onnx_path)


#: the key of an ONNX file's meta that records the checkpoint it was exported from
SOURCE_KEY = "checkpoint_sha256"


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def exported_from(onnx_path: Path, checkpoint: Path) -> bool:
    """The ONNX file records ``checkpoint``'s SHA-256 (it is that checkpoint's export)."""
    import json

    try:
        import onnx

        from dynmap.model.predict import ONNX_META_KEY

        model = onnx.load(str(onnx_path), load_external_data=False)
        props = {p.key: p.value for p in model.metadata_props}
        recorded = json.loads(props.get(ONNX_META_KEY, "{}")).get("meta", {}).get(SOURCE_KEY)
    except Exception:  # an unreadable ONNX file is no export of anything
        return False
    return recorded is not None and recorded == file_sha256(checkpoint)


def _example_height(model: Any, meta: dict[str, Any]) -> int:
    """A tracing height that is a multiple of the model's size multiple (rows of its sensor,
    rounded up)."""
    sensor = sensor_from_meta(meta)
    m = tuple(getattr(model, "size_multiple", (16, 16)))[0]
    rows = sensor.rows if sensor is not None else 64
    return max(m, -(-rows // m) * m)


def model_without_intensity(name_or_path: str | Path, alternative: str | None = None
                            ) -> str | None:
    """The model to use instead of ``name_or_path`` for inputs that carry no intensity.

    Args:
        name_or_path: the model asked for (it takes an intensity channel).
        alternative: the user's choice for such inputs; None: the shipped counterpart
            (:data:`WITHOUT_INTENSITY`) where it is installed.

    Returns:
        the name or path to open, or None when there is none (the caller warns).
    """
    if alternative is not None:
        return str(alternative)
    counterpart = WITHOUT_INTENSITY.get(str(name_or_path))
    if counterpart is not None and data_path(SHIPPED[counterpart]).exists():
        return counterpart
    return None
