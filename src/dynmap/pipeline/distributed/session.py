"""How a run is spread over Ray (:class:`RayOptions`) and the Ray session it runs in."""

from __future__ import annotations

import math
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["RayOptions", "default_chunk_size", "ray_module", "ray_session", "unwrap"]


def ray_module():
    """The ``ray`` package (ImportError with the pip command where it is missing)."""
    try:
        import ray
    except ImportError:  # pragma: no cover - ray is in the [ray] extra
        raise ImportError("Ray is not installed; install it with pip install 'dynmap[ray]'"
                          ) from None
    return ray


class RayOptions(BaseModel):
    """How a run is spread over Ray (every value checked; a bad one is a ValueError)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    address: str | None = Field(None, description="Ray cluster address (auto, "
                                "ray://head:10001, host:6379); None starts a local Ray with "
                                "`workers` CPUs for the run (or uses the Ray this process "
                                "already initialised).")
    workers: int = Field(2, ge=1, description="Chunk tasks in flight at once (and CPUs of a "
                         "local Ray).")
    chunk_size: int | None = Field(None, ge=1, description="Scans per chunk task; None: "
                                   "default_chunk_size.")
    shards: int = Field(1, ge=1, description="Split every map by block over this many "
                        "reducers (1: one map, merged on the driver, written as "
                        "maps/<grid>.npz like a single-process run).")
    fan_in: int = Field(4, ge=2, description="Partials per merge task.")
    cpus_per_worker: float = Field(1.0, gt=0, description="CPUs each chunk task asks for "
                                   "(inference threads default to this).")
    gpus_per_worker: float = Field(0.0, ge=0, description="GPUs each chunk task asks for "
                                   "(0: CPU only); with > 0 the network runs on cuda (the GPU "
                                   "Ray assigns) unless the run names another device.")
    max_retries: int = Field(3, ge=0, description="Times Ray redoes a task whose worker died.")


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
