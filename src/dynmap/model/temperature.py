"""Temperature scaling of p(dynamic) (Guo et al., "On Calibration of Modern Neural Networks",
ICML 2017).

A network trained on few real scans is over-confident on the real world: its p(dynamic) near
1 is right far less often than p says. Temperature scaling divides the logits by one scalar
``T`` fitted on held-out labelled points (minimum negative log-likelihood); it changes no
decision at the 0.5 threshold (the sign of the logit difference stays), so IoU is untouched,
only p moves towards or away from 0.5.

For two classes, softmax(z / T) gives ``p' = σ(logit(p) / T)`` with ``logit(p) = z₁ − z₀``.
The NLL is convex in ``1 / T``, so a golden-section search over ``log T`` finds its minimum.

Pure: arrays (and a torch module) in, arrays out. The fitted T is folded into the network's
last linear layer (:func:`scale_logits`), so every backend (torch, ONNX) applies it without
knowing it exists.
"""

from __future__ import annotations

import math

import numpy as np
from torch import nn

from dynmap.classes import DYNAMIC, IGNORE, STATIC

#: p is clipped to [EPS, 1 − EPS] before taking its logit (softmax outputs of float32 nets
#: reach exactly 0 and 1).
EPS = 1e-7


def _labelled(p: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(p, dtype=np.float64).ravel()
    y = np.asarray(labels).ravel()
    if p.shape != y.shape:
        raise ValueError(f"p {p.shape} and labels {y.shape} differ in shape")
    if y.size and not np.isin(y, (STATIC, DYNAMIC, IGNORE)).all():
        raise ValueError("labels must be 0, 1 or 2")
    keep = (y != IGNORE) & np.isfinite(p)
    if np.any((p[keep] < 0) | (p[keep] > 1)):
        raise ValueError("p must lie in [0, 1]")
    return p[keep], (y[keep] == DYNAMIC).astype(np.float64)


def logit(p: np.ndarray) -> np.ndarray:
    """(N,) float64 ``log(p / (1 − p))`` with p clipped to [EPS, 1 − EPS]."""
    q = np.clip(np.asarray(p, dtype=np.float64), EPS, 1.0 - EPS)
    return np.log(q) - np.log1p(-q)


def scaled_p(p: np.ndarray, temperature: float) -> np.ndarray:
    """p after dividing the logits by ``temperature``: ``σ(logit(p) / T)``."""
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    return 1.0 / (1.0 + np.exp(-logit(p) / temperature))


def nll(p: np.ndarray, labels: np.ndarray, temperature: float = 1.0) -> float:
    """Mean negative log-likelihood of the labelled points (label 0/1; 2 and NaN p left out)
    at ``temperature``; NaN with no labelled point."""
    q, y = _labelled(p, labels)
    if not len(q):
        return float("nan")
    d = logit(q) / temperature
    # -log σ(d) = softplus(-d), -log(1 - σ(d)) = softplus(d), written stably
    return float(np.mean(np.logaddexp(0.0, np.where(y > 0, -d, d))))


def fit_temperature(p: np.ndarray, labels: np.ndarray, t_min: float = 0.05,
                    t_max: float = 20.0, iterations: int = 80) -> float:
    """The temperature in [t_min, t_max] that minimises :func:`nll` on labelled points.

    Args:
        p: (N,) p(dynamic) in [0, 1] (NaN: no prediction, left out).
        labels: (N,) 0 static / 1 dynamic / 2 ignore.

    Returns:
        T (1.0 when no point is labelled, or only one class is: nothing to fit).

    Raises:
        ValueError: shapes differ, labels outside 0–2, p outside [0, 1], bad bounds.
    """
    if not 0 < t_min < t_max:
        raise ValueError(f"need 0 < t_min < t_max, got {t_min}, {t_max}")
    q, y = _labelled(p, labels)
    if not len(q) or y.min() == y.max():
        return 1.0
    d = logit(q)
    sign = np.where(y > 0, -1.0, 1.0)

    def loss(log_t: float) -> float:
        return float(np.mean(np.logaddexp(0.0, sign * d / math.exp(log_t))))

    lo, hi = math.log(t_min), math.log(t_max)
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    fa, fb = loss(a), loss(b)
    for _ in range(iterations):
        if fa <= fb:
            hi, b, fb = b, a, fa
            a = hi - ratio * (hi - lo)
            fa = loss(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + ratio * (hi - lo)
            fb = loss(b)
    return float(math.exp((lo + hi) / 2.0))


def logit_layer(net: nn.Module) -> nn.Module:
    """The last layer of a dynmap network whose output are the logits, with nothing but
    reshaping after it: ``classifier`` (a 1x1 conv) of ``light``, the batch norm closing
    ``up8`` of ``adapnet``."""
    if hasattr(net, "classifier") and isinstance(net.classifier, nn.Conv2d):
        return net.classifier
    up8 = getattr(net, "up8", None)
    if isinstance(up8, nn.Sequential) and isinstance(up8[-1], nn.BatchNorm2d):
        return up8[-1]
    raise ValueError(f"do not know the logit layer of {type(net).__name__}")


def scale_logits(net: nn.Module, factor: float) -> None:
    """Multiply ``net``'s logits by ``factor`` (1 / T) by scaling its last layer in place.

    The layer is affine per output channel (a convolution, or a batch norm in eval mode:
    ``w · x̂ + b``), so scaling its weight and bias scales its output exactly.
    """
    if not factor > 0:
        raise ValueError(f"factor must be > 0, got {factor}")
    layer = logit_layer(net)
    with_grad = [p for p in (layer.weight, layer.bias) if p is not None]
    for param in with_grad:
        param.data.mul_(factor)
