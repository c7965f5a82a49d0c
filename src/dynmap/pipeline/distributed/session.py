"""How a run is spread over Ray (:class:`RayOptions`) and the Ray session it runs in."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

__all__ = ["RayOptions", "default_chunk_size", "ray_module", "ray_session", "unwrap"]


def ray_module():
    """The ``ray`` package (ImportError with the pip command where it is missing)."""
    try:
        import ray
    except ImportError:  # pragma: no cover - ray is in the [ray] extra
        raise ImportError("Ray is not installed; install it with pip install 'dynmap[ray]'"
                          ) from None
    return ray


@dataclass(frozen=True)
class RayOptions:
    """How a run is spread over Ray.

    Attributes:
        address: Ray cluster address (``auto``, ``ray://head:10001``, ``host:6379``); None
            starts a local Ray with ``workers`` CPUs for the run (or uses the Ray this process
            already initialised).
        workers: chunk tasks in flight at once (and CPUs of a local Ray).
        chunk_size: scans per chunk task; None: :func:`default_chunk_size`.
        shards: split every map by block over this many reducers (1: one map, merged on the
            driver, written as ``maps/<method>.npz`` like a single-process run).
        fan_in: partials per merge task (2 or more).
        cpus_per_worker: CPUs each chunk task asks for (inference threads default to this).
        gpus_per_worker: GPUs each chunk task asks for (0: CPU only); with > 0 the network
            runs on ``cuda`` (the GPU Ray assigns) unless the run names another device.
        max_retries: times Ray redoes a task whose worker died.
    """

    address: str | None = None
    workers: int = 2
    chunk_size: int | None = None
    shards: int = 1
    fan_in: int = 4
    cpus_per_worker: float = 1.0
    gpus_per_worker: float = 0.0
    max_retries: int = 3

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ValueError(f"workers must be at least 1, got {self.workers}")
        if self.chunk_size is not None and self.chunk_size < 1:
            raise ValueError(f"chunk_size must be at least 1, got {self.chunk_size}")
        if self.shards < 1:
            raise ValueError(f"shards must be at least 1, got {self.shards}")
        if self.fan_in < 2:
            raise ValueError(f"fan_in must be at least 2, got {self.fan_in}")
        if self.cpus_per_worker <= 0 or self.gpus_per_worker < 0:
            raise ValueError("cpus_per_worker must be positive and gpus_per_worker >= 0")
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")


def default_chunk_size(scans: int, workers: int) -> int:
    """Scans per chunk: about four chunks per worker (so a slow or retried chunk does not
    hold the others up), at most 100 (a retry redoes at most that many scans), at least 1."""
    return max(1, min(100, math.ceil(scans / (4 * workers))))


class ray_session:
    """Context manager: connect to ``address`` or start a local Ray for the run.

    If this process already initialised Ray, that Ray is used and left running; a Ray
    started here is shut down on exit. ``address=None`` starts a new local instance
    (``num_cpus=num_cpus``), never joining a cluster someone else started on this machine.
    """

    def __init__(self, address: str | None = None, num_cpus: int | None = None,
                 **init_options: Any) -> None:
        self.address = address
        self.num_cpus = num_cpus
        self.init_options = init_options
        self.started = False

    def __enter__(self):
        ray = ray_module()
        if ray.is_initialized():
            return ray
        opts = {"include_dashboard": False, **self.init_options}
        if self.address is None:
            ray.init(address="local", num_cpus=self.num_cpus, **opts)
        else:
            ray.init(address=self.address, **opts)
        self.started = True
        return ray

    def __exit__(self, *exc) -> None:
        if self.started:
            ray_module().shutdown()


def unwrap(exc: Exception) -> Exception:
    """The user's exception inside a Ray task error (a DataError names the bad file)."""
    cause = getattr(exc, "cause", None)
    return cause if isinstance(cause, Exception) else exc
