"""Temperature scaling: the fit against a brute-force search, and the folded network."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dynmap.model import build_model
from dynmap.model.temperature import fit_temperature, logit, nll, scale_logits, scaled_p


def _overconfident(n, seed, t_true=2.5):
    """Points whose true p is σ(d), reported as σ(d · t_true): over-confident by t_true."""
    rng = np.random.default_rng(seed)
    d = rng.normal(0.0, 2.0, n)
    y = (rng.random(n) < 1 / (1 + np.exp(-d))).astype(np.uint8)
    return 1 / (1 + np.exp(-d * t_true)), y


def _brute(p, y):
    grid = np.exp(np.linspace(np.log(0.05), np.log(20), 4001))
    return grid[np.argmin([nll(p, y, t) for t in grid])]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fit_matches_a_brute_force_search_and_recovers_the_overconfidence(seed):
    p, y = _overconfident(20000, seed)
    t = fit_temperature(p, y)
    assert t == pytest.approx(_brute(p, y), rel=2e-3)  # the grid's step is 1.5e-3
    assert t == pytest.approx(2.5, rel=0.1)  # sampling noise of 20k points
    assert nll(p, y, t) <= nll(p, y, 1.0)


def test_ignored_and_missing_points_are_left_out_and_degenerate_inputs():
    p, y = _overconfident(5000, 3)
    t = fit_temperature(p, y)
    p2 = np.concatenate([p, [0.99, np.nan, 0.3]])
    y2 = np.concatenate([y, [2, 1, 2]]).astype(np.uint8)
    assert fit_temperature(p2, y2) == t
    assert fit_temperature(np.array([0.2, 0.9]), np.array([1, 1], np.uint8)) == 1.0
    assert fit_temperature(np.zeros(0), np.zeros(0, np.uint8)) == 1.0
    assert np.isnan(nll(np.zeros(0), np.zeros(0, np.uint8)))
    with pytest.raises(ValueError, match="differ"):
        fit_temperature(np.zeros(3), np.zeros(2, np.uint8))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        fit_temperature(np.array([1.5]), np.array([1], np.uint8))
    with pytest.raises(ValueError, match="0, 1 or 2"):
        fit_temperature(np.array([0.5]), np.array([3], np.uint8))
    # p of exactly 0 and 1 (float32 softmax) stay finite
    assert np.isfinite(logit(np.array([0.0, 1.0]))).all()
    assert scaled_p(np.array([0.5]), 3.0)[0] == pytest.approx(0.5)


@pytest.mark.parametrize("name,kwargs", [("light", {"widths": [8, 8, 16, 16]}),
                                         ("light", {"widths": [8, 8, 16, 16],
                                                    "full_channels": 4}),
                                         ("adapnet", {})])
def test_scaling_the_last_layer_divides_the_logits(name, kwargs):
    net = build_model(name, 2, seed=1, **kwargs).eval()
    x = torch.randn(1, 2, 16, 32, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        before = net(x)
        scale_logits(net, 1 / 3.0)
        after = net(x)
    torch.testing.assert_close(after, before / 3.0, rtol=1e-4, atol=1e-5)
    # p from the folded net is σ((z₁ − z₀) / T) of the original logits (float32 softmax)
    d = (before[:, 1] - before[:, 0]).double().numpy().ravel()
    p1 = torch.softmax(after, 1)[:, 1].double().numpy().ravel()
    np.testing.assert_allclose(p1, 1 / (1 + np.exp(-d / 3.0)), atol=1e-6)
    with pytest.raises(ValueError, match="> 0"):
        scale_logits(net, 0.0)
