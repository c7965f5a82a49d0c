"""How much a pooled IoU depends on which scans were measured: a percentile bootstrap over
scans.

A pooled IoU over a handful of scans rests on a few objects; a second set of scans from the
same kind of data would give another figure. The bootstrap draws ``S`` scans with
replacement from the ``S`` measured ones, ``resamples`` times, adds up the drawn scans'
confusion matrices (a scan drawn twice counts twice) and takes the IoU of each sum; the
interval is the ``(1 − confidence) / 2`` and ``(1 + confidence) / 2`` percentiles of those
IoUs (Efron & Tibshirani 1993, ch. 13). Scans are the unit because the points of one scan are
not independent (one object is thousands of points). With few scans the interval is itself
rough (4 scans have 35 distinct resamples) and tends to be too narrow; with one scan it is
that scan's figure.
"""

from __future__ import annotations

import numpy as np

from dynmap.evaluation.iou import iou_arrays

#: Defaults of :func:`bootstrap_iou`.
DEFAULT_RESAMPLES = 2000
DEFAULT_CONFIDENCE = 0.95


def resampled_ious(confusions: np.ndarray, draws: np.ndarray) -> dict[str, np.ndarray]:
    """The IoUs of resampled scan sets.

    Args:
        confusions: (S, 2, 2) int per-scan confusion matrices [[TN, FP], [FN, TP]].
        draws: (R, S) int, how often each scan is drawn in each resample.

    Returns:
        ``iou_static``, ``iou_dynamic``, ``iou_mean``: (R,) float64, NaN where undefined.
    """
    cms = np.asarray(confusions, np.int64)
    if cms.ndim != 3 or cms.shape[1:] != (2, 2):
        raise ValueError(f"confusions must be (S, 2, 2), got {cms.shape}")
    w = np.asarray(draws, np.int64)
    if w.ndim != 2 or w.shape[1] != len(cms):
        raise ValueError(f"draws must be (R, {len(cms)}), got {w.shape}")
    return iou_arrays((w @ cms.reshape(len(cms), 4)).reshape(len(w), 2, 2))


def bootstrap_iou(confusions: np.ndarray, resamples: int = DEFAULT_RESAMPLES,
                  confidence: float = DEFAULT_CONFIDENCE, seed: int = 0
                  ) -> dict[str, tuple[float, float]]:
    """Percentile-bootstrap intervals of the pooled IoUs over scans (module docstring).

    Args:
        confusions: (S, 2, 2) int per-scan confusion matrices, S ≥ 1.
        resamples: number of resamples R ≥ 1.
        confidence: in (0, 1), e.g. 0.95.
        seed: of the generator (the same counts give the same interval).

    Returns:
        ``iou_static``, ``iou_dynamic``, ``iou_mean`` → (low, high), NaN where the IoU is
        undefined in every resample.
    """
    cms = np.asarray(confusions, np.int64)
    if len(cms) < 1:
        raise ValueError("no scans to resample")
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    rng = np.random.default_rng(seed)
    s = len(cms)
    draws = rng.multinomial(s, np.full(s, 1.0 / s), size=resamples)
    q = 100 * np.array([(1 - confidence) / 2, (1 + confidence) / 2])
    out = {}
    for name, values in resampled_ious(cms, draws).items():
        ok = values[~np.isnan(values)]
        lo, hi = np.percentile(ok, q) if ok.size else (np.nan, np.nan)
        out[name] = (float(lo), float(hi))
    return out
