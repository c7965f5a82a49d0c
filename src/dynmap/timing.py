"""Per-stage wall-clock timing of a streaming pipeline (pure bookkeeping, no I/O)."""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager, nullcontext

import numpy as np


class StageTimer:
    """Collects durations per named stage; one sample per scan per stage.

    >>> timer = StageTimer()
    >>> with timer("projection"):
    ...     pass
    >>> timer.summary()["projection"]["count"]
    1
    """

    def __init__(self) -> None:
        self.samples: dict[str, list[float]] = defaultdict(list)

    @contextmanager
    def __call__(self, stage: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.samples[stage].append(time.perf_counter() - start)

    def add(self, stage: str, seconds: float) -> None:
        self.samples[stage].append(float(seconds))

    def add_to_last(self, stage: str, seconds: float) -> None:
        """Charge ``seconds`` more to the latest sample of ``stage`` (work of the same scan
        done elsewhere); a new sample if there is none."""
        if self.samples[stage]:
            self.samples[stage][-1] += float(seconds)
        else:
            self.add(stage, seconds)

    def summary(self) -> dict[str, dict[str, float]]:
        """Per stage: count, median_ms, p95_ms, mean_ms, total_s."""
        out = {}
        for stage, values in self.samples.items():
            v = np.asarray(values) * 1e3
            out[stage] = {"count": int(v.size), "median_ms": float(np.median(v)),
                          "p95_ms": float(np.percentile(v, 95)), "mean_ms": float(v.mean()),
                          "total_s": float(v.sum() / 1e3)}
        return out

    def per_scan_total(self, stages: list[str] | None = None) -> np.ndarray:
        """(scans,) seconds summed over ``stages`` (default all) for each scan."""
        stages = list(self.samples) if stages is None else stages
        n = min(len(self.samples[s]) for s in stages) if stages else 0
        return np.sum([np.asarray(self.samples[s][:n]) for s in stages], axis=0) if n else \
            np.zeros(0)


def timed(timer: StageTimer | None, stage: str):
    """``timer(stage)``, or a context that records nothing when there is no timer."""
    return timer(stage) if timer is not None else nullcontext()
